"""warp_drr.pose: twists against mvreg.se3, Euler conventions against their definitions (and scipy), C-arm
angles against mvreg.carm and closed forms, look-at, unbatched poses in DRR, and a render's gradient in six
twist parameters (float64 gradcheck)."""

import math

import pytest
import torch

import warp_drr
from mvreg import carm, se3
from warp_drr import pose as P

from .helpers import smooth_volume

F64 = torch.float64


def _rx(a):
    c, s = math.cos(a), math.sin(a)
    return torch.tensor([[1.0, 0.0, 0.0], [0.0, c, -s], [0.0, s, c]], dtype=F64)


def _ry(a):
    c, s = math.cos(a), math.sin(a)
    return torch.tensor([[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]], dtype=F64)


def _rz(a):
    c, s = math.cos(a), math.sin(a)
    return torch.tensor([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]], dtype=F64)


ELEMENTARY = {"X": _rx, "Y": _ry, "Z": _rz}


def _random_twists(n, seed=0, rot=1.0, trans=100.0):
    g = torch.Generator().manual_seed(seed)
    return torch.randn(n, 6, generator=g, dtype=F64) * torch.tensor([rot] * 3 + [trans] * 3, dtype=F64)


# ----------------------------------------------------------------------------------------------------------
# twists
# ----------------------------------------------------------------------------------------------------------


def test_twists_agree_with_mvreg_se3():
    xi = _random_twists(200)
    xi[:10, :3] *= 1e-7  # the series branch
    xi[10:20, :3] = 0.0
    torch.testing.assert_close(P.pose_from_twist(xi), se3.se3_exp(xi), rtol=0, atol=1e-12)
    T = se3.se3_exp(xi)
    torch.testing.assert_close(P.twist_from_pose(T), se3.se3_log(T), rtol=0, atol=1e-9)


def test_twist_round_trip_near_zero_and_near_a_half_turn():
    xi = _random_twists(50, seed=1)
    axis = xi[:, :3] / xi[:, :3].norm(dim=-1, keepdim=True)
    for angle in (0.0, 1e-9, 1e-4, 0.09, 0.11, 2.0, math.pi - 1e-6):
        xi_a = torch.cat([axis * angle, xi[:, 3:]], dim=-1)
        torch.testing.assert_close(P.twist_from_pose(P.pose_from_twist(xi_a)), xi_a, rtol=0, atol=1e-8)
    assert P.pose_from_twist(xi.reshape(5, 10, 6)).shape == (5, 10, 4, 4)
    assert P.twist_from_pose(P.pose_from_twist(xi.float())).dtype == torch.float32


def test_twist_closed_forms():
    # a pure translation, a pure rotation about z, and a screw along its own axis
    T = P.pose_from_twist([0.0, 0.0, 0.0, 1.0, -2.0, 3.0])
    torch.testing.assert_close(T[:3, :3], torch.eye(3, dtype=F64))
    torch.testing.assert_close(T[:3, 3], torch.tensor([1.0, -2.0, 3.0], dtype=F64))
    T = P.pose_from_twist([0.0, 0.0, 0.7, 0.0, 0.0, 0.0])
    torch.testing.assert_close(T[:3, :3], _rz(0.7))
    torch.testing.assert_close(T[:3, 3], torch.zeros(3, dtype=F64))
    T = P.pose_from_twist([0.0, 0.0, 0.7, 0.0, 0.0, 5.0])
    torch.testing.assert_close(T[:3, 3], torch.tensor([0.0, 0.0, 5.0], dtype=F64))
    # a quarter turn about z with v along x: t = V v = (sin θ/θ, (1 − cos θ)/θ, 0) · |v|
    theta = math.pi / 2
    T = P.pose_from_twist([0.0, 0.0, theta, 2.0, 0.0, 0.0])
    expected = torch.tensor([2 * math.sin(theta) / theta, 2 * (1 - math.cos(theta)) / theta, 0.0], dtype=F64)
    torch.testing.assert_close(T[:3, 3], expected)
    torch.testing.assert_close(T[3], torch.tensor([0.0, 0.0, 0.0, 1.0], dtype=F64))


def test_twist_gradients_are_finite_and_right_at_zero():
    zero = torch.zeros(6, dtype=F64, requires_grad=True)
    assert torch.autograd.gradcheck(P.pose_from_twist, (zero,))
    xi = _random_twists(3, rot=0.5, trans=3.0).requires_grad_()
    assert torch.autograd.gradcheck(P.pose_from_twist, (xi,))
    T = P.pose_from_twist(_random_twists(3, seed=2, rot=0.5, trans=3.0)).requires_grad_()
    assert torch.autograd.gradcheck(P.twist_from_pose, (T,))
    # d Exp(ξ)/dξ at 0 is the se(3) generator: ∂R/∂ω_z = [e_z]×, ∂t/∂v = I
    jac = torch.autograd.functional.jacobian(P.pose_from_twist, torch.zeros(6, dtype=F64))
    torch.testing.assert_close(jac[:3, :3, 2], se3.hat(torch.tensor([0.0, 0.0, 1.0], dtype=F64)))
    torch.testing.assert_close(jac[:3, 3, 3:], torch.eye(3, dtype=F64))


# ----------------------------------------------------------------------------------------------------------
# Euler angles
# ----------------------------------------------------------------------------------------------------------


def _definition(angles, convention):
    """The convention's matrix by its definition, from elementary rotations."""
    axes = convention.upper()
    mats = [ELEMENTARY[a](float(t)) for a, t in zip(axes, angles)]
    if convention.isupper():  # intrinsic: R_a(θ0) R_b(θ1) R_c(θ2)
        return mats[0] @ mats[1] @ mats[2]
    return mats[2] @ mats[1] @ mats[0]  # extrinsic: about the fixed axes in the order written


def test_there_are_24_conventions():
    assert len(P.EULER_CONVENTIONS) == 24 and len(set(P.EULER_CONVENTIONS)) == 24
    assert {"ZYX", "ZXY", "XYZ", "ZXZ", "zyx", "xyz", "zxz"} <= set(P.EULER_CONVENTIONS)


@pytest.mark.parametrize("convention", P.EULER_CONVENTIONS)
def test_euler_matches_its_definition_and_round_trips(convention):
    g = torch.Generator().manual_seed(sum(map(ord, convention)))
    angles = (torch.rand(40, 3, generator=g, dtype=F64) * 2 - 1) * torch.tensor([3.0, 1.4, 3.0], dtype=F64)
    if convention[0].upper() == convention[2].upper():
        angles[:, 1] = angles[:, 1].abs() * 2.2 + 0.05  # a proper Euler convention's middle angle: (0, π)
    R = P.rotation_from_euler(angles, convention)
    for k in range(0, 40, 7):
        torch.testing.assert_close(R[k], _definition(angles[k], convention), rtol=0, atol=1e-14)
    back = P.euler_from_rotation(R, convention)
    torch.testing.assert_close(back, angles, rtol=0, atol=1e-12)  # inside the ranges: the same angles
    deg = P.euler_from_rotation(R, convention, degrees=True)
    torch.testing.assert_close(P.rotation_from_euler(deg, convention, degrees=True), R, rtol=0, atol=1e-14)


@pytest.mark.parametrize("convention", P.EULER_CONVENTIONS)
def test_euler_in_gimbal_lock_rebuilds_the_matrix_and_zeroes_the_third_angle(convention):
    proper = convention[0].upper() == convention[2].upper()
    g = torch.Generator().manual_seed(7)
    for middle in ((0.0, math.pi) if proper else (math.pi / 2, -math.pi / 2)):
        for offset in (0.0, 1e-10, 1e-7, 1e-4):  # at the lock, and next to it (the angles still rebuild R)
            angles = torch.rand(10, 3, generator=g, dtype=F64) * 4 - 2
            angles[:, 1] = middle + (offset if middle <= 0 else -offset)
            R = P.rotation_from_euler(angles, convention)
            back = P.euler_from_rotation(R, convention)
            torch.testing.assert_close(P.rotation_from_euler(back, convention), R, rtol=0, atol=1e-14)
            if offset == 0.0:
                assert back[:, 2].abs().max() == 0.0
            if offset >= 1e-7:
                torch.testing.assert_close(back, angles, rtol=0, atol=1e-7)


def test_euler_closed_forms_and_ranges():
    q = math.pi / 2
    # "ZYX" (yaw, pitch, roll): a yaw of 90° maps x to y
    R = P.rotation_from_euler([q, 0.0, 0.0], "ZYX")
    x, y = torch.eye(3, dtype=F64)[:2]
    torch.testing.assert_close(R @ x, y)
    # intrinsic "ZYX" is extrinsic "xyz" with the angles reversed
    a = torch.tensor([0.3, -0.4, 1.1], dtype=F64)
    torch.testing.assert_close(P.rotation_from_euler(a, "ZYX"), P.rotation_from_euler(a.flip(-1), "xyz"))
    torch.testing.assert_close(P.rotation_from_euler(a, "ZYX"), _rz(0.3) @ _ry(-0.4) @ _rx(1.1))
    in_degrees = P.rotation_from_euler(torch.rad2deg(a), "ZYX", degrees=True)
    torch.testing.assert_close(in_degrees, _rz(0.3) @ _ry(-0.4) @ _rx(1.1))
    # the ranges: Tait–Bryan middle in [−π/2, π/2], proper Euler middle in [0, π], the others in (−π, π]
    R = P.pose_from_twist(_random_twists(500, seed=3, rot=2.0))[:, :3, :3]
    for convention in ("ZYX", "xzy", "ZXZ", "yxy"):
        ang = P.euler_from_rotation(R, convention)
        mid = ang[:, 1]
        lo, hi = (0.0, math.pi) if convention[0].upper() == convention[2].upper() else (-q, q)
        assert (mid >= lo).all() and (mid <= hi).all()
        assert (ang[:, [0, 2]].abs() <= math.pi).all()


def test_euler_matches_diffdrr_conventions():
    """DiffDRR's (pytorch3d's) euler_angles are the upper-case, intrinsic conventions (interop's too)."""
    angles = torch.tensor([[0.1, -0.2, 0.15], [1.0, 0.5, -2.0]], dtype=F64)
    for convention in ("ZXY", "ZYX", "XYZ", "ZXZ"):
        expected = warp_drr.interop.diffdrr_rotation_matrix(angles, "euler_angles", convention)
        torch.testing.assert_close(P.rotation_from_euler(angles, convention), expected)


def test_euler_matches_scipy():
    Rotation = pytest.importorskip("scipy.spatial.transform").Rotation
    R = P.pose_from_twist(_random_twists(100, seed=4, rot=2.0))[:, :3, :3]
    for convention in P.EULER_CONVENTIONS:
        expected = torch.from_numpy(Rotation.from_matrix(R.numpy()).as_euler(convention))
        torch.testing.assert_close(P.euler_from_rotation(R, convention), expected, rtol=0, atol=1e-10)
        angles = torch.rand(5, 3, dtype=F64)
        expected = torch.from_numpy(Rotation.from_euler(convention, angles.numpy()).as_matrix())
        torch.testing.assert_close(P.rotation_from_euler(angles, convention), expected, rtol=0, atol=1e-14)


def test_pose_from_euler_round_trip():
    angles = torch.tensor([[0.2, -0.3, 0.4]], dtype=F64)
    source = torch.tensor([[1.0, -600.0, 20.0]], dtype=F64)
    T = P.pose_from_euler(angles, source, "ZXY")
    torch.testing.assert_close(T[:, :3, :3], P.rotation_from_euler(angles, "ZXY"))
    torch.testing.assert_close(T[:, :3, 3], source)
    back, t = P.euler_from_pose(T, "ZXY")
    torch.testing.assert_close(back, angles)
    torch.testing.assert_close(t, source)
    assert P.pose_from_euler([10.0, 20.0, 30.0], [0.0, 0.0, 0.0], "zyx", degrees=True).shape == (4, 4)


@pytest.mark.parametrize("bad", ["XXY", "XyZ", "ABC", "XY", "ZYXZ", 3, None, "zzx"])
def test_bad_euler_conventions_are_named(bad):
    with pytest.raises(ValueError, match="Euler convention"):
        P.rotation_from_euler([0.0, 0.0, 0.0], bad)
    with pytest.raises(ValueError, match="Euler convention"):
        P.euler_from_rotation(torch.eye(3, dtype=F64), bad)


def test_bad_shapes_are_named():
    with pytest.raises(ValueError, match=r"angles must have shape \(\.\.\., 3\)"):
        P.rotation_from_euler([0.0, 0.0], "ZYX")
    with pytest.raises(ValueError, match=r"twist must have shape \(\.\.\., 6\)"):
        P.pose_from_twist(torch.zeros(5, dtype=F64))
    with pytest.raises(ValueError, match=r"T must have shape \(\.\.\., 4, 4\)"):
        P.twist_from_pose(torch.eye(3, dtype=F64))
    with pytest.raises(TypeError, match="floating-point"):
        P.twist_from_pose(torch.eye(4, dtype=torch.int64))
    with pytest.raises(ValueError, match=r"isocenter must have shape \(\.\.\., 3\)"):
        P.carm_pose(0.0, 0.0, 700.0, [0.0, 0.0])


# ----------------------------------------------------------------------------------------------------------
# look-at and C-arm angles
# ----------------------------------------------------------------------------------------------------------


def _is_rigid(T):
    R = T[..., :3, :3]
    eye = torch.eye(3, dtype=T.dtype).expand_as(R)
    return torch.allclose(R.transpose(-1, -2) @ R, eye, atol=1e-12) and bool((torch.linalg.det(R) > 0).all())


def test_look_at_closed_form():
    # source 600 mm above the origin looking down, up = world +y: x → +x, y (rows) → −y, z → −z
    T = P.look_at([0.0, 0.0, 600.0], [0.0, 0.0, 0.0], up=[0.0, 1.0, 0.0])
    expected = torch.diag(torch.tensor([1.0, -1.0, -1.0, 1.0], dtype=F64))
    expected[2, 3] = 600.0
    torch.testing.assert_close(T, expected)
    # a batch: the camera z points at the target, the image's up is the up direction's side, rigid
    g = torch.Generator().manual_seed(5)
    src = torch.randn(20, 3, generator=g, dtype=F64) * 500
    tgt = torch.randn(20, 3, generator=g, dtype=F64) * 50
    T = P.look_at(src, tgt)
    assert T.shape == (20, 4, 4) and _is_rigid(T)
    torch.testing.assert_close(T[:, :3, 2], (tgt - src) / (tgt - src).norm(dim=-1, keepdim=True))
    torch.testing.assert_close(T[:, :3, 3], src)
    assert (T[:, 2, 1] < 0).all()  # rows run against up = +z
    assert T[:, :3, 0].matmul(torch.tensor([0.0, 0.0, 1.0], dtype=F64)).abs().max() < 1e-12  # columns level


def test_look_at_refuses_degenerate_input():
    with pytest.raises(ValueError, match="coincide"):
        P.look_at([1.0, 2.0, 3.0], [1.0, 2.0, 3.0])
    with pytest.raises(ValueError, match="parallel"):
        P.look_at([0.0, 0.0, 600.0], [0.0, 0.0, 0.0])  # up = +z along the beam


@pytest.mark.parametrize("world", ["RAS", "LPS"])
def test_carm_pose_agrees_with_mvreg_carm(world):
    iso = torch.tensor([10.0, -20.0, 30.0], dtype=F64)
    for primary in (-120.0, -90.0, -30.0, 0.0, 25.5, 90.0, 180.0):
        for secondary in (-90.0, -45.0, -12.0, 0.0, 30.0, 90.0):
            expected = carm.pose_from_carm(primary, secondary, 765.0, iso, world=world)
            got = P.carm_pose(primary, secondary, 765.0, iso, world=world, degrees=True)
            torch.testing.assert_close(got, expected, rtol=0, atol=1e-12)
            rad = P.carm_pose(math.radians(primary), math.radians(secondary), 765.0, iso, world=world)
            torch.testing.assert_close(rad, expected, rtol=0, atol=1e-12)


def test_carm_pose_closed_forms():
    iso = torch.tensor([10.0, -20.0, 30.0], dtype=F64)
    sod = 700.0
    # RAS: +x the patient's right, +y anterior, +z superior
    for primary, secondary, offset in [
        (0.0, 0.0, (0.0, -1.0, 0.0)),  # frontal: the source posterior
        (90.0, 0.0, (1.0, 0.0, 0.0)),  # LAO 90: detector at the patient's left, source at the right
        (-90.0, 0.0, (-1.0, 0.0, 0.0)),  # RAO 90
        (0.0, 90.0, (0.0, 0.0, -1.0)),  # CRA 90: detector above the head
        (0.0, -30.0, (0.0, -math.cos(math.pi / 6), 0.5)),  # CAU 30: the source tilts up
    ]:
        T = P.carm_pose(primary, secondary, sod, iso, degrees=True)
        torch.testing.assert_close(T[:3, 3], iso + sod * torch.tensor(offset, dtype=F64))
        torch.testing.assert_close(T[:3, 2], -torch.tensor(offset, dtype=F64))  # the beam through the iso
        assert _is_rigid(T)
    T = P.carm_pose(0.0, 0.0, sod, iso)
    torch.testing.assert_close(T[:3, 0], torch.tensor([1.0, 0.0, 0.0], dtype=F64))  # columns → the right
    torch.testing.assert_close(T[:3, 1], torch.tensor([0.0, 0.0, -1.0], dtype=F64))  # rows → the feet


def test_carm_pose_is_look_at_with_superior_up():
    iso = torch.tensor([1.0, 2.0, 3.0], dtype=F64)
    primary = torch.linspace(-3.0, 3.0, 13, dtype=F64)[:, None]
    secondary = torch.linspace(-1.5, 1.5, 7, dtype=F64)
    T = P.carm_pose(primary, secondary, 800.0, iso)  # broadcast: (13, 7, 4, 4)
    assert T.shape == (13, 7, 4, 4)
    torch.testing.assert_close(T, P.look_at(T[..., :3, 3], iso, up=[0.0, 0.0, 1.0]))


def test_carm_pose_is_differentiable_and_batched():
    alpha = torch.tensor([0.2, -0.4], dtype=F64, requires_grad=True)
    T = P.carm_pose(alpha, 0.0, 700.0, [0.0, 0.0, 0.0])
    # the RAS source is iso − sod · (−sin α, cos α, 0) at β = 0, so d(source_x)/dα = sod · cos α
    T[:, 0, 3].sum().backward()
    torch.testing.assert_close(alpha.grad, 700.0 * torch.cos(alpha.detach()))
    f32 = P.carm_pose(torch.tensor(0.1), 0.2, 700.0, [0.0, 0.0, 0.0])
    assert f32.dtype == torch.float32 and f32.shape == (4, 4)
    with pytest.raises(ValueError, match="positive"):
        P.carm_pose(0.0, 0.0, -1.0, [0.0, 0.0, 0.0])
    with pytest.raises(ValueError, match="world"):
        P.carm_pose(0.0, 0.0, 700.0, [0.0, 0.0, 0.0], world="RAI")


# ----------------------------------------------------------------------------------------------------------
# the renderer: unbatched poses, the C-arm view's image axes, gradients in six parameters
# ----------------------------------------------------------------------------------------------------------


def _scene(method="siddon", dtype=F64):
    vol = smooth_volume((12, 14, 10), dtype)
    affine = torch.diag(torch.tensor([2.0, 1.5, 2.5, 1.0], dtype=F64))
    affine[:3, 3] = torch.tensor([-11.0, -9.75, -11.25], dtype=F64)
    det = warp_drr.Detector(6, 5, sdd=300.0, row_spacing=6.0, col_spacing=7.0, cx=2.2, cy=2.6)
    return warp_drr.DRR(vol, affine, det, method=method)


def test_an_unbatched_pose_renders_an_unbatched_image():
    drr = _scene()
    T = P.carm_pose(0.3, -0.2, 150.0, [0.5, -1.0, 0.0])
    image = drr(T)
    assert image.shape == (1, 6, 5)
    torch.testing.assert_close(image, drr(T[None])[0], rtol=0, atol=0)
    K = drr.detector.K.clone()
    K[0, 2] += 0.5
    torch.testing.assert_close(drr(T, K=K), drr(T[None], K=K[None])[0], rtol=0, atol=0)
    points = torch.tensor([[0.0, 0.0, 0.0], [3.0, -2.0, 1.0]], dtype=F64)
    uv = drr.project_points(T, points)
    assert uv.shape == (2, 2)
    torch.testing.assert_close(uv, drr.project_points(T[None], points)[0])
    sources, targets = drr.rays(T)
    assert sources.shape == (1, 1, 3) and targets.shape == (6, 5, 3)
    labels = torch.zeros(12, 14, 10, dtype=torch.uint8)
    labels[6:] = 1
    labelled = warp_drr.DRR(drr.volume, drr.affine, drr.detector, labels=labels)
    assert labelled(T).shape == (2, 6, 5)
    with pytest.raises(ValueError, match=r"\(B, 4, 4\) or \(4, 4\)"):
        drr(T[None, None])


def test_the_frontal_carm_view_shows_right_to_the_right_and_head_up():
    """A point at the patient's right lands right of the image centre, a superior one above it (RAS world)."""
    drr = _scene()
    iso = torch.zeros(3, dtype=F64)
    T = P.carm_pose(0.0, 0.0, 150.0, iso)
    det = drr.detector
    uv = drr.project_points(T, torch.tensor([[0.0, 0.0, 0.0], [5.0, 0.0, 0.0], [0.0, 0.0, 5.0]], dtype=F64))
    torch.testing.assert_close(uv[0], torch.tensor([det.cx, det.cy], dtype=F64))
    assert uv[1, 0] > det.cx and abs(float(uv[1, 1]) - det.cy) < 1e-9  # patient's right (RAS +x): columns up
    assert uv[2, 1] < det.cy and abs(float(uv[2, 0]) - det.cx) < 1e-9  # superior: rows down, so image up


@pytest.mark.parametrize("method", ["siddon", "trilinear"])
def test_render_gradient_in_six_twist_parameters(method):
    """float64 gradcheck of a render w.r.t. a twist ξ perturbing a C-arm pose in the camera frame."""
    drr = _scene(method)
    T0 = P.carm_pose(0.2, -0.1, 150.0, [1.0, -2.0, 0.5])
    xi = torch.tensor([0.01, -0.02, 0.015, 0.5, -0.3, 1.0], dtype=F64, requires_grad=True)
    render = lambda x: drr(T0 @ P.pose_from_twist(x))  # noqa: E731
    assert torch.autograd.gradcheck(render, (xi,), eps=1e-6, atol=1e-5, rtol=1e-4)
    # the same gradient through mvreg.se3 (the same parameterisation)
    w = torch.rand(1, 6, 5, dtype=F64, generator=torch.Generator().manual_seed(0))
    (drr(T0 @ P.pose_from_twist(xi)) * w).sum().backward()
    xi2 = xi.detach().clone().requires_grad_()
    (drr(T0 @ se3.se3_exp(xi2)) * w).sum().backward()
    torch.testing.assert_close(xi.grad, xi2.grad, rtol=1e-10, atol=1e-12)
    assert xi.grad.abs().sum() > 0
