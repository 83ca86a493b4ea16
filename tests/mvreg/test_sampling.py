"""View sampling: distribution statistics, determinism, the PA reference view and pose construction."""

import math

import pytest
import torch

from mvreg import metrics, sampling, se3


def test_first_view_and_twist_statistics():
    dist = sampling.PoseDistribution(
        rot_mean=(0.1, -0.2, 0.0),
        rot_std=(0.2, 0.1, 0.25),
        trans_mean=(10.0, 5.0, -3.0),
        trans_std=(70.0, 50.0, 90.0),
        twist_variance_factor=2.0,
    )
    eps = sampling.sample_twists(
        100_000, 3, dist, generator=torch.Generator().manual_seed(0), dtype=torch.float64
    )
    assert eps.shape == (100_000, 3, 6)
    mu, sigma = dist.mean(torch.float64), dist.std(torch.float64)
    n = eps.shape[0]
    # ε_1 ~ N(μ, σ²): mean within 5 standard errors, std within 2 %
    assert ((eps[:, 0].mean(0) - mu).abs() < 5 * sigma / math.sqrt(n)).all()
    torch.testing.assert_close(eps[:, 0].std(0), sigma, rtol=0.02, atol=0)
    # twists ε_i − ε_1 ~ N(0, 2σ²) for every further view, independent of ε_1 and of each other
    for i in (1, 2):
        tw = eps[:, i] - eps[:, 0]
        assert (tw.mean(0).abs() < 5 * math.sqrt(2) * sigma / math.sqrt(n)).all()
        torch.testing.assert_close(tw.std(0), math.sqrt(2) * sigma, rtol=0.02, atol=0)
        corr = torch.corrcoef(torch.stack([tw[:, 3], eps[:, 0, 3]]))[0, 1]
        assert abs(corr.item()) < 0.02
    t1, t2 = eps[:, 1] - eps[:, 0], eps[:, 2] - eps[:, 0]
    assert abs(torch.corrcoef(torch.stack([t1[:, 0], t2[:, 0]]))[0, 1].item()) < 0.02


def test_twist_factor_zero_gives_identical_views():
    dist = sampling.PoseDistribution(twist_variance_factor=0.0)
    eps = sampling.sample_twists(10, 2, dist, generator=torch.Generator().manual_seed(1))
    torch.testing.assert_close(eps[:, 0], eps[:, 1], atol=0, rtol=0)


def test_sampling_is_deterministic_for_a_seed():
    dist = sampling.PoseDistribution()
    a = sampling.sample_twists(4, 2, dist, generator=torch.Generator().manual_seed(7))
    b = sampling.sample_twists(4, 2, dist, generator=torch.Generator().manual_seed(7))
    c = sampling.sample_twists(4, 2, dist, generator=torch.Generator().manual_seed(8))
    assert torch.equal(a, b) and not torch.equal(a, c)


def test_bad_distribution_and_sizes():
    with pytest.raises(ValueError, match="rot_std"):
        sampling.PoseDistribution(rot_std=(0.1, -0.1, 0.1))
    with pytest.raises(ValueError, match="3 numbers"):
        sampling.PoseDistribution(trans_mean=(1.0, 2.0))
    with pytest.raises(ValueError, match="n_views"):
        sampling.sample_twists(2, 0, sampling.PoseDistribution())
    with pytest.raises(ValueError, match="n_samples"):
        sampling.sample_twists(0, 2, sampling.PoseDistribution())


def test_pairwise_twists():
    eps = torch.arange(18, dtype=torch.float64).reshape(1, 3, 6)
    d = sampling.pairwise_twists(eps)
    assert d.shape == (1, 3, 3, 6)
    torch.testing.assert_close(d[0, 0, 1], eps[0, 1] - eps[0, 0])
    torch.testing.assert_close(d[0, 2, 0], eps[0, 0] - eps[0, 2])


@pytest.mark.parametrize("world", ["RAS", "LPS"])
def test_pa_reference_geometry(world):
    shape = (40, 50, 30)
    affine = torch.tensor(
        [[1.5, 0, 0, -20.0], [0, 1.2, 0, 35.0], [0, 0, 2.0, 100.0], [0, 0, 0, 1]], dtype=torch.float64
    )
    T_wi, T_ic = sampling.pa_reference(shape, affine, sod=700.0, world=world)
    T = T_wi @ T_ic
    se3.check_transform(T)
    center = sampling.volume_center(shape, affine)
    anterior = torch.tensor([0.0, 1.0, 0.0] if world == "RAS" else [0.0, -1.0, 0.0], dtype=torch.float64)
    superior = torch.tensor([0.0, 0.0, 1.0], dtype=torch.float64)
    # beam (camera +z) points anterior, rows (+y) run inferior, source 700 mm posterior of the centre
    torch.testing.assert_close(T[:3, 2], anterior)
    torch.testing.assert_close(T[:3, 1], -superior)
    torch.testing.assert_close(T[:3, 3], center - 700.0 * anterior)
    # the centre projects onto the principal point
    K = torch.tensor([[1000.0, 0, 31.5], [0, 1000.0, 31.5], [0, 0, 1]], dtype=torch.float64)
    uv = metrics.project_points(T, K, center[None])
    torch.testing.assert_close(uv, torch.tensor([[31.5, 31.5]], dtype=torch.float64), atol=1e-9, rtol=0)


def test_zero_twist_is_the_reference_and_rotations_turn_about_the_isocentre():
    affine = torch.eye(4, dtype=torch.float64)
    T_wi, T_ic = sampling.pa_reference((64, 64, 64), affine, sod=760.0)
    center = sampling.volume_center((64, 64, 64), affine)
    P0 = sampling.poses_from_twists(torch.zeros(6, dtype=torch.float64), T_wi, T_ic)
    torch.testing.assert_close(P0, T_wi @ T_ic)
    # a pure rotation twist keeps the source at 760 mm from the centre and the centre on the principal ray
    eps = torch.tensor([[0.3, -0.2, 0.5, 0, 0, 0]], dtype=torch.float64)
    P = sampling.poses_from_twists(eps, T_wi, T_ic)[0]
    assert (P[:3, 3] - center).norm().item() == pytest.approx(760.0, rel=1e-12)
    cam_center = se3.transform_points(se3.inverse(P), center[None])[0]
    torch.testing.assert_close(
        cam_center, torch.tensor([0.0, 0.0, 760.0], dtype=torch.float64), atol=1e-9, rtol=0
    )
    # a pure translation twist moves the camera by v in reference-camera axes
    eps = torch.tensor([[0, 0, 0, 10.0, -20.0, 30.0]], dtype=torch.float64)
    P = sampling.poses_from_twists(eps, T_wi, T_ic)[0]
    shift_in_ref = T_wi[:3, :3].T @ (P[:3, 3] - P0[:3, 3])
    torch.testing.assert_close(shift_in_ref, torch.tensor([10.0, -20.0, 30.0], dtype=torch.float64))


def test_pa_reference_bad_input():
    with pytest.raises(ValueError, match="world"):
        sampling.pa_reference((8, 8, 8), torch.eye(4), world="XYZ")
    with pytest.raises(ValueError, match="sod"):
        sampling.pa_reference((8, 8, 8), torch.eye(4), sod=-1.0)


@pytest.mark.parametrize("world", ["RAS", "LPS"])
def test_default_spreads_fall_on_the_anatomical_axes_diffpose_gives_them(world):
    """DiffPose: σ 0.25 rad about the patient's long axis, 0.1 rad about the viewing axis, 0.2 rad about
    left–right, and the 90 mm depth spread — measured on sampled cameras, in world (patient) axes."""
    shape, affine = (64, 64, 64), torch.eye(4, dtype=torch.float64)
    T_wi, T_ic = sampling.pa_reference(shape, affine, world=world)
    eps = sampling.sample_twists(
        20_000, 1, sampling.PoseDistribution(), generator=torch.Generator().manual_seed(3), dtype=torch.float64
    )[:, 0]
    T = sampling.poses_from_twists(eps, T_wi, T_ic)
    R_ref = (T_wi @ T_ic)[:3, :3]
    # the camera's rotation relative to the reference, as a rotation vector in world axes
    rel = torch.zeros(T.shape[0], 4, 4, dtype=torch.float64)
    rel[:, :3, :3] = T[:, :3, :3] @ R_ref.T
    rel[:, 3, 3] = 1.0
    omega = se3.se3_log(rel)[:, :3]
    sign = 1.0 if world == "RAS" else -1.0
    long_axis = torch.tensor([0.0, 0.0, 1.0], dtype=torch.float64)  # superior
    view_axis = torch.tensor([0.0, sign, 0.0], dtype=torch.float64)  # anterior: the PA beam
    lr_axis = torch.tensor([sign, 0.0, 0.0], dtype=torch.float64)  # right
    assert (omega @ long_axis).std().item() == pytest.approx(0.25, rel=0.03)
    assert (omega @ view_axis).std().item() == pytest.approx(0.10, rel=0.03)
    assert (omega @ lr_axis).std().item() == pytest.approx(0.20, rel=0.03)
    # the source's depth: the volume centre's distance from the source along the beam (camera z), mean 760 mm
    # and σ 90 mm; in-plane the centre's offsets σ 70 mm (columns, left–right) and 50 mm (rows, long axis).
    # Rotations turn the camera about the centre, so they move it only through Exp's second-order coupling.
    center = sampling.volume_center(shape, affine)
    c_cam = se3.transform_points(se3.inverse(T), center[None])[:, 0]
    assert c_cam[:, 2].mean().item() == pytest.approx(760.0, abs=3.0)
    assert c_cam[:, 2].std().item() == pytest.approx(90.0, rel=0.03)
    assert c_cam[:, 0].std().item() == pytest.approx(70.0, rel=0.03)
    assert c_cam[:, 1].std().item() == pytest.approx(50.0, rel=0.03)


def test_diffpose_axes_map_rotations_and_translations_alike():
    assert sampling.from_diffpose_axes((1.0, 2.0, 3.0)) == (1.0, 3.0, 2.0)
    d = sampling.PoseDistribution()
    assert d.rot_std == sampling.from_diffpose_axes(sampling.DIFFPOSE_ROT_STD) == (0.2, 0.25, 0.1)
    assert d.trans_std == sampling.from_diffpose_axes(sampling.DIFFPOSE_TRANS_STD) == (70.0, 50.0, 90.0)
    assert d.trans_mean == (10.0, 5.0, 0.0)  # the 250 mm depth mean lives in DIFFPOSE_SOD_MM = 510 + 250
    assert sampling.DIFFPOSE_SOD_MM == 510.0 + sampling.DIFFPOSE_TRANS_MEAN[1]
