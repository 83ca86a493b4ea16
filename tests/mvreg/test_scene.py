"""The training scene: sync-free contrast volumes equal warp_drr's conversions; renderer and metrics agree."""

import pytest
import torch

import warp_drr
from mvreg import metrics, sampling
from mvreg.data import make_phantom
from mvreg.scene import ContrastVolume, build_scene, intensity_volume


@pytest.fixture(scope="module")
def phantom():
    return make_phantom((32, 32, 32), seed=1)


@pytest.mark.parametrize("m", [0.5, 1.0, 2.5, 10.0])
def test_contrast_volume_equals_diffdrr_density(phantom, m):
    cv = ContrastVolume(phantom.hu, "diffdrr")
    ref = warp_drr.hu_to_diffdrr_density(phantom.hu, bone_attenuation_multiplier=m)
    torch.testing.assert_close(cv(m), ref, atol=1e-6, rtol=0)
    torch.testing.assert_close(intensity_volume(phantom.hu, "diffdrr", m), ref)


def test_contrast_volume_mu(phantom):
    cv = ContrastVolume(phantom.hu, "mu")
    mu = warp_drr.hu_to_mu(phantom.hu)
    out = cv(3.0)
    bone = phantom.hu > 350
    torch.testing.assert_close(out[bone], 3.0 * mu[bone])
    torch.testing.assert_close(out[~bone], mu[~bone])
    with pytest.raises(ValueError, match="positive"):
        cv(0.0)
    with pytest.raises(ValueError, match="intensity"):
        ContrastVolume(phantom.hu, "hu")


def _scene(**kw):
    args = {
        "volume": None,
        "landmarks": None,
        "world": "RAS",
        "phantom_shape": (32, 32, 32),
        "phantom_fov_mm": (360.0, 280.0, 320.0),
        "phantom_seed": 1,
        "detector_size": 32,
        "sdd": 1020.0,
        "detector_extent_mm": 278.6,
        "sod": 760.0,
        "intensity": "diffdrr",
        "method": "siddon",
        "device": torch.device("cpu"),
    }
    args.update(kw)
    return build_scene(**args)


def test_scene_projection_matches_the_renderer():
    scene = _scene()
    assert scene.point_names[0] == "ASIS-l" and scene.points.shape == (14, 3)
    eps = torch.tensor([[0.1, -0.05, 0.2, 5.0, -8.0, 20.0]], dtype=torch.float64)
    T = scene.poses(eps)
    uv_drr = scene.drr.project_points(T.float(), scene.points.float()).double()
    uv = metrics.project_points(T, scene.detector.K, scene.points)
    torch.testing.assert_close(uv, uv_drr, atol=2e-3, rtol=0)
    # at the reference view the landmarks lie on the detector (the iliac spines at its edges: the 207 mm field
    # at the isocentre is narrower than the pelvis), the patient's right toward larger columns, the head up
    T0 = scene.poses(torch.zeros(1, 6, dtype=torch.float64))
    uv0 = metrics.project_points(T0, scene.detector.K, scene.points)[0]
    lm = dict(zip(scene.point_names, uv0))
    inner = torch.stack([v for k, v in lm.items() if not k.startswith("ASIS")])
    assert ((inner > -0.5) & (inner < 31.5)).all()
    assert ((uv0 > -2) & (uv0 < 33.5)).all()
    for pair in ("ASIS", "FH", "IOF"):
        assert lm[f"{pair}-l"][0] < 16 < lm[f"{pair}-r"][0]
    assert lm["ASIS-l"][1] < lm["FH-l"][1] < lm["IPS-l"][1]
    img = scene.render(T0)
    assert img.shape == (1, 1, 32, 32) and img.min() > 0


def test_scene_contrast_changes_the_render():
    scene = _scene()
    T0 = scene.poses(torch.zeros(1, 6))
    scene.set_contrast(1.0)
    a = scene.render(T0)
    scene.set_contrast(8.0)
    b = scene.render(T0)
    assert (a - b).abs().max() > 1e-3
    ref_t = sampling.pa_reference((32, 32, 32), scene.affine, sod=760.0)
    torch.testing.assert_close(scene.T_world_from_iso, ref_t[0])


def test_a_new_bone_contrast_per_batch_does_not_keep_old_volumes_alive():
    """Training sets a new contrast every step; the renderer caches a kernel argument per tensor address and the
    cached argument holds its tensor, so a fresh CT-sized volume per step stayed resident (the memory growth of
    a 512 x 512 x 133 CT). The contrast is now written into one tensor: live volume storages stay constant."""
    import gc

    scene = _scene()
    n = scene.hu.numel()

    def live_volumes():
        import warnings

        gc.collect()
        with warnings.catch_warnings():  # isinstance on deprecated torch module attributes warns
            warnings.simplefilter("ignore", FutureWarning)
            return {
                t.untyped_storage().data_ptr()
                for t in gc.get_objects()
                if isinstance(t, torch.Tensor) and t.dtype == torch.float32 and t.numel() == n
            }

    T = scene.poses(torch.zeros(2, 6, dtype=torch.float64)).float()
    counts = []
    for m in (1.0, 2.0, 3.0, 4.0, 5.0):
        scene.set_contrast(m)
        pose = T.clone().requires_grad_(True)
        scene.drr(pose).sum().backward()
        counts.append(len(live_volumes()))
    assert counts[-1] == counts[1], counts
    torch.testing.assert_close(scene.drr.volume, scene.contrast(5.0))  # the buffer holds the latest contrast
