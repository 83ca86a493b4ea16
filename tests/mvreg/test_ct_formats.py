"""One synthetic CT saved as NIfTI, NRRD, MHA, MHD and a DICOM series loads to the same ``(hu, affine)`` (RAS+,
mm), and a landmark projects to the same pixel through every format. The non-NIfTI formats need SimpleITK
(the ``formats`` extra): those tests skip without it."""

import locale

import nibabel as nib
import numpy as np
import pytest
import torch

from mvreg import metrics as M
from mvreg.data import load_ct
from mvreg.data.itk import ct_format
from mvreg.scene import build_scene
from tests._extras import require

SHAPE = (12, 10, 8)
# RAS+ affine: a proper rotation (x → y, y → −x), anisotropic spacing, an off-centre origin; all exact in binary
# and in DICOM's decimal strings
R = np.array([[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]])
AFFINE = np.eye(4)
AFFINE[:3, :3] = R @ np.diag([1.5, 2.0, 2.5])
AFFINE[:3, 3] = [12.5, -8.0, -10.0]
LPS = np.diag([-1.0, -1.0, 1.0, 1.0])
MARK = {"apex": [3.25, 4.5, -1.0]}  # RAS mm, inside the volume


def _volume():
    rng = np.random.default_rng(0)
    hu = rng.integers(-1000, 1500, SHAPE).astype(np.float32)  # integers: exact in DICOM's int16
    hu[3:7, 2:6, 1:5] = 1200.0
    return hu


def _itk_image(hu):
    sitk = require("SimpleITK")
    img = sitk.GetImageFromArray(np.transpose(hu, (2, 1, 0)).copy())  # numpy (k, j, i)
    lps = LPS @ AFFINE
    spacing = np.linalg.norm(lps[:3, :3], axis=0)
    img.SetSpacing(spacing.tolist())
    img.SetDirection((lps[:3, :3] / spacing).flatten().tolist())
    img.SetOrigin(lps[:3, 3].tolist())
    return sitk, img


def _write(fmt, folder, hu):
    if fmt == "nifti":
        path = folder / "ct.nii.gz"
        nib.save(nib.Nifti1Image(hu, AFFINE), str(path))
        return path
    sitk, img = _itk_image(hu)
    if fmt == "dicom":
        return _write_dicom_series(sitk, img, folder / "series")
    path = folder / {"nrrd": "ct.nrrd", "mha": "ct.mha", "mhd": "ct.mhd"}[fmt]
    sitk.WriteImage(img, str(path))
    return path


def _write_dicom_series(sitk, img, folder):
    """One CT slice per file with the geometry tags a scanner writes (after SimpleITK's DICOM series example)."""
    folder.mkdir()
    img = sitk.Cast(img, sitk.sitkInt16)
    direction = img.GetDirection()
    series = "1.2.826.0.1.3680043.2.1125.1.1"
    writer = sitk.ImageFileWriter()
    writer.KeepOriginalImageUIDOn()
    for k in range(img.GetDepth()):
        sl = img[:, :, k]
        tags = {
            "0008|0060": "CT",
            "0008|0016": "1.2.840.10008.5.1.4.1.1.2",
            "0008|0018": f"{series}.{k + 1}",
            "0020|000d": series + ".0",
            "0020|000e": series,
            "0020|0013": str(k + 1),
            "0020|0037": "\\".join(str(v) for v in (*direction[0:7:3], *direction[1:8:3])),
            "0020|0032": "\\".join(str(v) for v in img.TransformIndexToPhysicalPoint((0, 0, k))),
            "0028|1052": "0",
            "0028|1053": "1",
        }
        for tag, value in tags.items():
            sl.SetMetaData(tag, value)
        writer.SetFileName(str(folder / f"slice{k:03d}.dcm"))
        ctype = locale.setlocale(locale.LC_CTYPE)
        writer.Execute(sl)
        # GDCM's writer sets the process's locale to "C" (ASCII as Python's default text encoding from then on,
        # for every later test in this process): put it back
        locale.setlocale(locale.LC_CTYPE, ctype)
    return folder


def _landmark_pixel(path, tmp_path):
    lm = tmp_path / f"lm_{path.name}.csv"
    lm.write_text("".join(f"{n},{','.join(map(str, p))}\n" for n, p in MARK.items()))
    scene = build_scene(
        volume=str(path), landmarks=str(lm), world="RAS", phantom_shape=(8, 8, 8), phantom_fov_mm=(1, 1, 1),
        phantom_seed=0, detector_size=32, sdd=1020.0, detector_extent_mm=300.0, sod=700.0,
        intensity="mu", method="siddon", device=torch.device("cpu"),
    )  # fmt: skip
    T = scene.poses(torch.tensor([[0.05, -0.1, 0.02, 4.0, -3.0, 6.0]], dtype=torch.float64)).double()
    return M.project_points(T, scene.detector.K.double(), scene.points.double())


@pytest.mark.extras
@pytest.mark.parametrize("fmt", ["nrrd", "mha", "mhd", "dicom"])
def test_every_format_loads_to_the_same_volume_and_frame(fmt, tmp_path):
    hu = _volume()
    ref_path = _write("nifti", tmp_path, hu)
    ref_hu, ref_aff = load_ct(ref_path)
    np.testing.assert_array_equal(ref_hu.numpy(), hu)
    np.testing.assert_allclose(ref_aff.numpy(), AFFINE, atol=1e-6)
    ctype = locale.setlocale(locale.LC_CTYPE)
    path = _write(fmt, tmp_path, hu)
    assert locale.setlocale(locale.LC_CTYPE) == ctype
    got_hu, got_aff = load_ct(path)
    assert locale.setlocale(locale.LC_CTYPE) == ctype  # reading leaves the process's locale as it was
    assert got_hu.shape == SHAPE and got_hu.dtype == torch.float32 and got_aff.dtype == torch.float64
    np.testing.assert_array_equal(got_hu.numpy(), ref_hu.numpy())
    np.testing.assert_allclose(got_aff.numpy(), ref_aff.numpy(), rtol=0, atol=1e-5)
    uv_ref, uv = _landmark_pixel(ref_path, tmp_path), _landmark_pixel(path, tmp_path)
    assert torch.isfinite(uv).all()
    torch.testing.assert_close(uv, uv_ref, rtol=0, atol=1e-4)  # pixels


@pytest.mark.extras
def test_itk_format_errors(tmp_path):
    require("SimpleITK")
    bad = tmp_path / "bad.nrrd"
    bad.write_bytes(b"NRRD0004\ngarbage\n")
    with pytest.raises(ValueError, match="bad.nrrd"):
        load_ct(bad)
    empty = tmp_path / "empty"
    empty.mkdir()
    with pytest.raises(ValueError, match="no DICOM series"):
        load_ct(empty)
    hu = _volume()
    sitk, img = _itk_image(hu)
    two = tmp_path / "two"
    two.mkdir()
    for name in ("a", "b"):  # two series in one folder
        s = _write_dicom_series(sitk, img, tmp_path / name)
        for f in s.iterdir():
            data = f.read_bytes().replace(b"1.2.826.0.1.3680043.2.1125.1.1", b"1.2.826.0.1.3680043.2.1125.1." + (b"2" if name == "b" else b"1"))
            (two / f"{name}_{f.name}").write_bytes(data)
    with pytest.raises(ValueError, match="2 DICOM series"):
        load_ct(two)


def test_format_by_name_and_missing_simpleitk(tmp_path, monkeypatch):
    assert ct_format(tmp_path) == "dicom-series"
    assert ct_format("a.nii.gz") == ct_format("a.NII") == "nifti"
    assert ct_format("a.mha") == ct_format("b.nrrd") == ct_format("c.mhd") == "itk"
    with pytest.raises(ValueError, match="unsupported CT format"):
        ct_format("ct.vtk")
    import builtins

    real = builtins.__import__

    def no_sitk(name, *a, **k):
        if name == "SimpleITK":
            raise ImportError(name)
        return real(name, *a, **k)

    monkeypatch.setattr(builtins, "__import__", no_sitk)
    (tmp_path / "x.mha").write_bytes(b"x")
    with pytest.raises(ImportError, match=r"mvreg\[formats\]"):
        load_ct(tmp_path / "x.mha")
