"""T_trans for fixed PA + LAT views: a rotation about an axis through the CT centre, derived properly."""

import math

import pytest
import torch

from mvreg import training_config as C
from mvreg import fixed_views as fv
from mvreg import sampling, se3
from mvreg.scene import build_scene_from_config


def test_rotation_about_axis_fixes_the_axis_and_rotates_by_theta():
    c = torch.tensor([12.0, -40.0, 7.5], dtype=torch.float64)
    axis = torch.tensor([0.3, -0.2, 0.9], dtype=torch.float64)
    theta = 0.7
    T = fv.rotation_about_axis(theta, axis, c)
    se3.check_transform(T)
    a = axis / axis.norm()
    for s in (-50.0, 0.0, 80.0):  # every point of the axis is fixed
        p = c + s * a
        torch.testing.assert_close(se3.transform_points(T, p[None])[0], p)
    assert se3.rotation_angle(T[:3, :3]).item() == pytest.approx(theta, abs=1e-12)
    # a point off the axis keeps its distance to the axis and turns by θ around it (right-hand rule)
    q = c + torch.tensor([10.0, 5.0, -3.0], dtype=torch.float64)
    r0 = (q - c) - ((q - c) @ a) * a
    q1 = se3.transform_points(T, q[None])[0]
    r1 = (q1 - c) - ((q1 - c) @ a) * a
    assert r1.norm().item() == pytest.approx(r0.norm().item(), rel=1e-12)
    cos = (r0 @ r1) / (r0.norm() * r1.norm())
    sin = (torch.linalg.cross(r0, r1) @ a) / (r0.norm() * r1.norm())
    assert math.atan2(sin.item(), cos.item()) == pytest.approx(theta, abs=1e-12)
    # the translation is exactly c − R c (translate the centre to the origin, rotate, translate back)
    torch.testing.assert_close(T[:3, 3], c - T[:3, :3] @ c)


def test_paper_matrix_matches_only_at_a_quarter_turn():
    x, y = 37.0, -12.0
    c = (x, y, 5.0)
    for theta in (math.pi / 2, -math.pi / 2):
        torch.testing.assert_close(fv.paper_T_trans(theta, x, y), fv.rotation_about_axis(theta, (0, 0, 1), c))
    # hand-computed: θ = π/2 about z through (37, −12): translation (x + y, y − x) = (25, −49)
    torch.testing.assert_close(
        fv.rotation_about_axis(math.pi / 2, (0, 0, 1), c)[:3, 3],
        torch.tensor([25.0, -49.0, 0.0], dtype=torch.float64),
    )
    # elsewhere the paper's matrix misses the (1 − cos θ) terms and moves the centre
    P = fv.paper_T_trans(math.pi / 3, x, y)
    centre = torch.tensor([x, y, 0.0], dtype=torch.float64)
    assert (se3.transform_points(P, centre[None])[0] - centre).norm() > 10
    T = fv.rotation_about_axis(math.pi / 3, (0, 0, 1), c)
    torch.testing.assert_close(se3.transform_points(T, centre[None])[0], centre)


def test_lat_from_pa_swings_the_source_about_the_ct_centre():
    shape, affine = (40, 30, 36), torch.diag(torch.tensor([2.0, 2.5, 3.0, 1.0], dtype=torch.float64))
    affine[:3, 3] = torch.tensor([-10.0, 20.0, 30.0], dtype=torch.float64)
    A, B = sampling.pa_reference(shape, affine, sod=700.0)
    T_pa = A @ B
    centre = sampling.volume_center(shape, affine)
    T_lat = fv.lat_from_pa(T_pa, math.pi / 2, fv.SUPERIOR_AXIS, centre)
    se3.check_transform(T_lat)
    src_pa, src_lat = T_pa[:3, 3] - centre, T_lat[:3, 3] - centre
    assert src_lat.norm().item() == pytest.approx(700.0, rel=1e-12)  # still 700 mm from the centre
    assert (src_pa @ src_lat).item() == pytest.approx(0.0, abs=1e-9)  # a quarter turn
    # RAS: the PA source is posterior (−y); +π/2 about superior (+z) takes it to the patient's right (+x)
    torch.testing.assert_close(
        src_lat / 700.0, torch.tensor([1.0, 0.0, 0.0], dtype=torch.float64), atol=1e-12, rtol=0
    )
    # the LAT camera still looks through the centre, rows still toward the feet
    torch.testing.assert_close(
        T_lat[:3, :3] @ torch.tensor([0.0, 0.0, 1.0], dtype=torch.float64), -src_lat / 700.0
    )
    torch.testing.assert_close(T_lat[:3, 1], T_pa[:3, 1])


def test_fixed_view_references_share_one_patient_twist():
    shape, affine = (32, 32, 32), torch.eye(4, dtype=torch.float64) * 3
    affine[3, 3] = 1
    A, B = sampling.pa_reference(shape, affine)
    refs = fv.fixed_view_references(A, B, (0.0, math.pi / 2))
    assert refs.shape == (2, 4, 4)
    T_pa, T_lat = A @ refs[0], A @ refs[1]
    centre = sampling.volume_center(shape, affine)
    torch.testing.assert_close(
        T_lat, fv.lat_from_pa(T_pa, math.pi / 2, center=centre)
    )  # the paper's relation
    # a shared patient twist moves both cameras rigidly together: their relative pose is unchanged
    eps = torch.tensor([0.1, -0.2, 0.15, 20.0, -30.0, 40.0], dtype=torch.float64)
    P = A @ se3.se3_exp(eps) @ refs[0]
    L = A @ se3.se3_exp(eps) @ refs[1]
    torch.testing.assert_close(se3.inverse(P) @ L, se3.inverse(T_pa) @ T_lat)


def test_fixed_mode_scene_sampling_and_config():
    cfg = C.preset("cpu")
    cfg.data.phantom_shape = (16, 16, 16)
    cfg.detector.size = 16
    cfg.sampling.mode = "fixed"
    cfg.validate()
    assert cfg.sampling.view_angles() == (0.0, math.pi / 2)
    assert cfg.sampling.distribution().twist_variance_factor == 0.0
    scene = build_scene_from_config(cfg, torch.device("cpu"))
    eps = sampling.sample_twists(
        3, 2, cfg.sampling.distribution(), generator=torch.Generator().manual_seed(0)
    )
    assert torch.equal(eps[:, 0], eps[:, 1])
    T = scene.poses(eps.double())
    rel = se3.inverse(T[:, 0]) @ T[:, 1]
    torch.testing.assert_close(rel, rel[:1].expand_as(rel))  # one rig for every sample
    assert se3.rotation_angle(rel[0, :3, :3]).item() == pytest.approx(math.pi / 2, abs=1e-9)
    with pytest.raises(ValueError, match="view on axis 1"):
        scene.poses(eps[:, 0].double())
    bad = C.preset("cpu")
    bad.sampling.mode, bad.sampling.views = "fixed", 3
    with pytest.raises(C.ConfigError, match="views = 2"):
        bad.validate()


def test_bad_axis_and_angle():
    with pytest.raises(ValueError, match="non-zero"):
        fv.rotation_about_axis(1.0, (0, 0, 0))
    with pytest.raises(ValueError, match="finite"):
        fv.rotation_about_axis(float("nan"))
