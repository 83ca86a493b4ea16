"""The built-in phantom: determinism, landmarks on bone inside the volume, asymmetry, HU ranges."""

import pytest
import torch

from mvreg.data import DEEPFLUORO_LANDMARKS, make_phantom
from mvreg.data.landmarks import inside_volume


@pytest.fixture(scope="module")
def phantom():
    return make_phantom((96, 80, 88), seed=0, center_mm=(12.0, -30.0, 45.0))


def test_deterministic_per_seed():
    a = make_phantom((32, 32, 32), seed=3)
    b = make_phantom((32, 32, 32), seed=3)
    c = make_phantom((32, 32, 32), seed=4)
    assert torch.equal(a.hu, b.hu)
    assert all(torch.equal(a.landmarks[k], b.landmarks[k]) for k in a.landmarks)
    assert not torch.equal(a.hu, c.hu)
    assert any((a.landmarks[k] - c.landmarks[k]).norm() > 0.1 for k in a.landmarks)


def test_landmarks_named_ordered_inside_and_on_bone(phantom):
    assert tuple(phantom.landmarks) == DEEPFLUORO_LANDMARKS
    pts = phantom.landmark_array()
    assert pts.shape == (14, 3) and pts.dtype == torch.float64
    assert inside_volume(pts, phantom.hu.shape, phantom.affine).all()
    inv = torch.linalg.inv(phantom.affine)
    idx = (pts @ inv[:3, :3].T + inv[:3, 3]).round().long()
    hu_at = phantom.hu[idx[:, 0], idx[:, 1], idx[:, 2]]
    assert (hu_at > 200).all(), dict(zip(DEEPFLUORO_LANDMARKS, hu_at.tolist()))
    # left landmarks on the patient's left (RAS: x below the centre), right ones on the right
    cx = 12.0
    for name, p in phantom.landmarks.items():
        assert (p[0].item() < cx) == name.endswith("-l"), name


def test_affine_and_hu_ranges(phantom):
    A = phantom.affine
    assert A.dtype == torch.float64 and A.shape == (4, 4)
    centre_idx = torch.tensor([(n - 1) / 2 for n in phantom.hu.shape] + [1.0], dtype=torch.float64)
    torch.testing.assert_close((A @ centre_idx)[:3], torch.tensor([12.0, -30.0, 45.0], dtype=torch.float64))
    hu = phantom.hu
    assert hu.dtype == torch.float32 and torch.isfinite(hu).all()
    assert hu.min().item() == pytest.approx(-1000.0)
    assert 1000 < hu.max().item() <= 1300.5
    assert hu[0, 0, :].max().item() == pytest.approx(-1000.0)  # corners are air
    bone_fraction = (hu > 350).float().mean().item()
    assert 0.01 < bone_fraction < 0.2


def test_asymmetric_under_mirrors(phantom):
    bone = (phantom.hu > 350).float()
    for dim in range(3):
        flipped = bone.flip(dim)
        mismatch = (bone - flipped).abs().sum() / bone.sum()
        assert mismatch > 0.1, f"phantom nearly mirror-symmetric along axis {dim}"
    # even the left-right mirror, the closest to a symmetry of a pelvis, leaves a clear difference
    lr = (phantom.hu - phantom.hu.flip(0)).abs().mean().item()
    assert lr > 5.0


def test_bad_input():
    with pytest.raises(ValueError, match="shape"):
        make_phantom((4, 32, 32))
    with pytest.raises(ValueError, match="fov_mm"):
        make_phantom((16, 16, 16), fov_mm=(100.0, -1.0, 100.0))


@pytest.mark.cuda
def test_phantom_on_cuda_matches_cpu():
    cpu = make_phantom((48, 40, 44), seed=2)
    gpu = make_phantom((48, 40, 44), seed=2, device="cuda")
    assert gpu.hu.is_cuda
    torch.testing.assert_close(gpu.hu.cpu(), cpu.hu, atol=0.5, rtol=0)
    assert all(torch.equal(gpu.landmarks[k], cpu.landmarks[k]) for k in cpu.landmarks)
