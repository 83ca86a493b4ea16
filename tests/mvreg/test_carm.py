"""Initial poses from C-arm angles and distances: the documented convention at known angles (pure math), the
DICOM tags (pydicom), and mvreg.register --init-from-dicom end to end."""

import json
import math

import numpy as np
import pytest
import torch

from mvreg import carm
from mvreg import register as R
from mvreg.sampling import volume_center
from tests._extras import require

ISO_RAS = torch.tensor([10.0, -20.0, 30.0], dtype=torch.float64)


def _source(T):
    return T[:3, 3]


@pytest.mark.parametrize(
    "primary,secondary,offset_ras",
    [
        (0.0, 0.0, [0.0, -1.0, 0.0]),  # frontal: source posterior (RAS −y)
        (90.0, 0.0, [1.0, 0.0, 0.0]),  # LAO 90: detector at the patient's left, source at the right (RAS +x)
        (-90.0, 0.0, [-1.0, 0.0, 0.0]),  # RAO 90: source at the patient's left
        (0.0, 90.0, [0.0, 0.0, -1.0]),  # CRA 90: detector above the head, source below the feet
        (0.0, -30.0, [0.0, -math.cos(math.radians(30)), math.sin(math.radians(30))]),  # CAU 30: source tilts up
    ],
)
def test_source_positions_at_known_angles(primary, secondary, offset_ras):
    sod = 700.0
    T = carm.pose_from_carm(primary, secondary, sod, ISO_RAS)
    expected = ISO_RAS + sod * torch.tensor(offset_ras, dtype=torch.float64)
    torch.testing.assert_close(_source(T), expected, atol=1e-9, rtol=0)
    # proper rotation, camera z from the source through the isocentre
    torch.testing.assert_close(torch.linalg.det(T[:3, :3]), torch.tensor(1.0, dtype=torch.float64))
    torch.testing.assert_close(T[:3, 2], (ISO_RAS - _source(T)) / sod, atol=1e-12, rtol=0)
    # the same pose in LPS is the RAS one reflected in x and y
    F = torch.diag(torch.tensor([-1.0, -1.0, 1.0, 1.0], dtype=torch.float64))
    torch.testing.assert_close(carm.pose_from_carm(primary, secondary, sod, F[:3, :3] @ ISO_RAS, world="LPS"), F @ T)


def test_image_axes_of_the_frontal_view():
    T = carm.pose_from_carm(0.0, 0.0, 700.0, ISO_RAS)
    torch.testing.assert_close(T[:3, 1], torch.tensor([0.0, 0.0, -1.0], dtype=torch.float64))  # rows → feet
    torch.testing.assert_close(T[:3, 0], torch.tensor([1.0, 0.0, 0.0], dtype=torch.float64))  # cols → right (RAS +x)
    with pytest.raises(ValueError, match="positive"):
        carm.pose_from_carm(0.0, 0.0, -5.0, ISO_RAS)
    with pytest.raises(ValueError, match="finite"):
        carm.pose_from_carm(float("nan"), 0.0, 700.0, ISO_RAS)


@pytest.mark.extras
def test_carm_tags_from_dicom(tmp_path):
    require("pydicom")
    from tests.mvreg.dicom_fixture import write_xray

    img = np.zeros((8, 8), dtype=np.uint16)
    f = write_xray(tmp_path / "a.dcm", img, sdd=1020.0, sod=760.0, primary_deg=-25.5, secondary_deg=12.0)
    assert carm.carm_from_dicom(f) == {"primary_deg": -25.5, "secondary_deg": 12.0, "sod_mm": 760.0, "sdd_mm": 1020.0}
    g = write_xray(tmp_path / "b.dcm", img, sdd=1020.0, primary_deg=0.0, secondary_deg=0.0)
    with pytest.raises(ValueError, match="DistanceSourceToPatient"):
        carm.carm_from_dicom(g)
    h = write_xray(tmp_path / "c.dcm", img, sdd=700.0, sod=760.0, primary_deg=0.0, secondary_deg=0.0)
    with pytest.raises(ValueError, match="not shorter"):
        carm.carm_from_dicom(h)


@pytest.mark.extras
def test_register_from_dicom_tags(tmp_path):
    require("pydicom")
    import warp_drr

    from mvreg.scene import build_scene, intensity_volume
    from tests.mvreg.dicom_fixture import write_xray

    scene = build_scene(
        volume=None, landmarks=None, world="RAS", phantom_shape=(32, 32, 32), phantom_fov_mm=(360.0, 280.0, 320.0),
        phantom_seed=0, detector_size=32, sdd=1020.0, detector_extent_mm=278.6, sod=760.0, intensity="mu",
        method="siddon", device=torch.device("cpu"),
    )  # fmt: skip
    iso = volume_center(tuple(scene.hu.shape), scene.affine)
    angles = [(20.0, -10.0), (-70.0, 5.0)]
    T_tags = torch.stack([carm.pose_from_carm(a, b, 760.0, iso) for a, b in angles])
    # the X-rays were taken 1 degree / 4 mm away from what the tags say
    twist = torch.tensor([0.015, -0.01, 0.01, 4.0, -3.0, 2.0], dtype=torch.float64)
    T_true = R.PoseModel.independent(T_tags[None], iso).poses(twist.expand(1, 2, 6))[0]
    det = scene.detector
    with torch.no_grad():
        L = warp_drr.DRR(intensity_volume(scene.hu, "mu", 1.0), scene.affine, det)(T_true.float())[:, 0]
    files = []
    for i, (a, b) in enumerate(angles):
        assert float(L[i].max()) < 60.0  # fits 16 bits at 1e-3 per step
        img = np.round(L[i].numpy() * 1e3).astype(np.uint16)  # line integrals × 1e3, rescale slope 1e-3
        files.append(str(write_xray(tmp_path / f"v{i}.dcm", img, sdd=1020.0, sod=760.0, primary_deg=a,
                                    secondary_deg=b, spacing=(det.row_spacing, det.col_spacing), slope=1e-3)))  # fmt: skip
    (tmp_path / "truth.json").write_text(json.dumps({"T_world_from_cam": T_true.tolist()}))
    out = tmp_path / "r.json"
    # the best iterate: at the paper's constant rate the last iterate sits on Adam's limit cycle, and where on it
    # the run ends changes with the gradient's float32 rounding (see docs/registration.md)
    rc = R.main(["--images", *files, "--init-from-dicom", "--phantom-shape", "32", "--true-poses",
                 str(tmp_path / "truth.json"), "--intensity", "mu", "--bone-multiplier", "1",
                 "--iterations", "60", "--set", "register.local.return_best=true", "--device", "cpu", "--out", str(out)])  # fmt: skip
    doc = json.loads(out.read_text())
    assert rc == 0 and doc["initialisation"].startswith("DICOM")
    for i, v in enumerate(doc["views"]):
        np.testing.assert_allclose(v["T_world_from_cam_initial"], T_tags[i].numpy(), atol=1e-9)
        assert v["errors"]["mtre_3d_mm"] < v["errors_initial"]["mtre_3d_mm"]
    # without the tags: a clear error naming them
    bare = write_xray(tmp_path / "bare.dcm", np.zeros((32, 32), np.uint16), sdd=1020.0, spacing=(8.7, 8.7))
    assert R.main(["--images", str(bare), str(bare), "--init-from-dicom", "--phantom-shape", "32", "--device", "cpu",
                   "--out", str(out)]) == 2  # fmt: skip
