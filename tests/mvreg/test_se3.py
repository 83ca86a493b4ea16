"""SE(3) maps: agreement with the matrix exponential, round trips near 0 and π, geodesics, bad input."""

import math

import pytest
import torch

from mvreg import se3

DTYPES = [torch.float32, torch.float64]
# Round-trip tolerances per dtype (rotation entries are O(1); translations of O(100) mm scale with them).
TOL = {torch.float32: 2e-5, torch.float64: 1e-11}


def _twist_matrix(xi):
    X = torch.zeros(*xi.shape[:-1], 4, 4, dtype=xi.dtype)
    X[..., :3, :3] = se3.hat(xi[..., :3])
    X[..., :3, 3] = xi[..., 3:]
    return X


def _random_twists(n, max_angle, dtype, seed=0, trans_scale=100.0):
    g = torch.Generator().manual_seed(seed)
    axis = torch.nn.functional.normalize(torch.randn(n, 3, generator=g, dtype=torch.float64), dim=-1)
    angle = torch.rand(n, 1, generator=g, dtype=torch.float64) * max_angle
    v = torch.randn(n, 3, generator=g, dtype=torch.float64) * trans_scale
    return torch.cat([axis * angle, v], -1).to(dtype)


@pytest.mark.parametrize("dtype", DTYPES)
def test_exp_matches_matrix_exponential(dtype):
    xi = _random_twists(200, math.pi, torch.float64, trans_scale=50.0)
    xi = torch.cat([xi, torch.zeros(1, 6, dtype=torch.float64), xi[:5] * 1e-7])  # include 0 and tiny angles
    ref = torch.linalg.matrix_exp(_twist_matrix(xi))
    T = se3.se3_exp(xi.to(dtype))
    assert T.dtype == dtype
    scale = ref.abs().amax().item()
    torch.testing.assert_close(T.double(), ref, atol=TOL[dtype] * scale, rtol=0)


def test_exp_known_rotation():
    xi = torch.tensor([0.0, 0.0, math.pi / 2, 1.0, 2.0, 3.0], dtype=torch.float64)
    T = se3.se3_exp(xi)
    R_ref = torch.tensor([[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]], dtype=torch.float64)
    torch.testing.assert_close(T[:3, :3], R_ref, atol=1e-15, rtol=0)
    # translation V(ω) v for a rotation about z: z component untouched, xy rotated / scaled
    assert T[2, 3].item() == pytest.approx(3.0, abs=1e-14)
    torch.testing.assert_close(T[3], torch.tensor([0.0, 0.0, 0.0, 1.0], dtype=torch.float64))


@pytest.mark.parametrize("dtype", DTYPES)
@pytest.mark.parametrize("max_angle", [1e-8, 1e-4, 0.09, 0.11, 1.0, math.pi - 1e-3])
def test_log_inverts_exp(dtype, max_angle):
    xi = _random_twists(100, max_angle, torch.float64, seed=1)
    back = se3.se3_log(se3.se3_exp(xi.to(dtype))).double()
    # near π the rotation vector is ill-conditioned in float32 (∂ω/∂R ~ 1/sin θ): looser there
    tol = TOL[dtype] * (50 if (dtype == torch.float32 and max_angle > 3) else 1)
    torch.testing.assert_close(back[:, :3], xi[:, :3], atol=tol, rtol=0)
    torch.testing.assert_close(back[:, 3:], xi[:, 3:], atol=tol * 200, rtol=0)


@pytest.mark.parametrize("dtype", DTYPES)
def test_exp_inverts_log_everywhere_including_pi(dtype):
    xi = _random_twists(100, math.pi, torch.float64, seed=2)
    axes = torch.nn.functional.normalize(
        torch.randn(4, 3, generator=torch.Generator().manual_seed(3), dtype=torch.float64), dim=-1
    )
    at_pi = torch.cat([axes * math.pi, torch.randn(4, 3, dtype=torch.float64)], -1)
    near_pi = torch.cat([axes * (math.pi - 1e-7), torch.randn(4, 3, dtype=torch.float64)], -1)
    T = se3.se3_exp(torch.cat([xi, at_pi, near_pi]))
    T2 = se3.se3_exp(se3.se3_log(T.to(dtype))).double()
    torch.testing.assert_close(T2, T, atol=TOL[dtype] * 200, rtol=0)
    theta = se3.so3_log(T[:, :3, :3].to(dtype)).double().norm(dim=-1)
    assert (theta <= math.pi + 1e-6).all()


def test_log_of_half_turn_has_angle_pi():
    R = torch.diag(torch.tensor([1.0, -1.0, -1.0], dtype=torch.float64))  # π about x
    w = se3.so3_log(R)
    assert w.norm().item() == pytest.approx(math.pi, abs=1e-12)
    assert abs(w[0].item()) == pytest.approx(math.pi, abs=1e-12)


def test_log_of_identity_is_zero():
    for dtype in DTYPES:
        assert se3.se3_log(torch.eye(4, dtype=dtype)).abs().max().item() == 0.0


def test_gradients_finite_at_identity_and_correct_nearby():
    xi = torch.zeros(6, dtype=torch.float64, requires_grad=True)
    se3.se3_exp(xi).sum().backward()
    assert torch.isfinite(xi.grad).all()
    # gradcheck through Exp and Log in float64 at small, medium and near-π angles
    for max_angle in (1e-6, 0.05, 1.0, 3.0):
        x = _random_twists(3, max_angle, torch.float64, seed=4, trans_scale=2.0).requires_grad_()
        assert torch.autograd.gradcheck(se3.se3_exp, (x,), eps=1e-7, atol=1e-6)
        T = se3.se3_exp(x.detach()).requires_grad_()
        assert torch.autograd.gradcheck(se3.se3_log, (T,), eps=1e-7, atol=1e-5)


def test_compose_inverse():
    T = se3.se3_exp(_random_twists(10, 2.0, torch.float64, seed=5))
    eye = torch.eye(4, dtype=torch.float64).expand(10, 4, 4)
    torch.testing.assert_close(se3.compose(T, se3.inverse(T)), eye, atol=1e-12, rtol=0)
    torch.testing.assert_close(se3.inverse(T), torch.linalg.inv(T), atol=1e-10, rtol=0)
    # composition of twists about one axis adds the angles
    a = torch.tensor([0.0, 0.3, 0.0, 0, 0, 0], dtype=torch.float64)
    b = torch.tensor([0.0, 0.5, 0.0, 0, 0, 0], dtype=torch.float64)
    torch.testing.assert_close(
        se3.compose(se3.se3_exp(a), se3.se3_exp(b)), se3.se3_exp(a + b), atol=1e-14, rtol=0
    )


@pytest.mark.parametrize("dtype", DTYPES)
def test_rotation_angle_and_geodesics(dtype):
    xi = _random_twists(50, math.pi, torch.float64, seed=6)
    T = se3.se3_exp(xi)
    theta = se3.rotation_angle(T[:, :3, :3].to(dtype)).double()
    torch.testing.assert_close(theta, xi[:, :3].norm(dim=-1), atol=TOL[dtype] * 50, rtol=0)
    # double geodesic, hand-computed: rotation 0.1 rad about x and a (3, 4, 0) mm shift, f = 1000 mm
    T1 = torch.eye(4, dtype=dtype)
    T2 = se3.se3_exp(torch.tensor([0.1, 0, 0, 0, 0, 0], dtype=dtype)).clone()
    T2[:3, 3] = torch.tensor([3.0, 4.0, 0.0], dtype=dtype)
    expected = math.sqrt((1000 / 2 * 0.1) ** 2 + 25.0)
    assert se3.double_geodesic(T1, T2, 1000.0).item() == pytest.approx(expected, rel=1e-5)
    # ‖Log(T1⁻¹ T2)‖ of a pure translation is its length
    T3 = torch.eye(4, dtype=dtype).clone()
    T3[:3, 3] = torch.tensor([3.0, 0.0, 4.0], dtype=dtype)
    assert se3.log_geodesic(T1, T3).item() == pytest.approx(5.0, rel=1e-6)
    # geodesic between T and T is 0 with a finite gradient
    x = torch.tensor([0.2, -0.1, 0.3, 5, 6, 7], dtype=torch.float64, requires_grad=True)
    d = se3.double_geodesic(se3.se3_exp(x), se3.se3_exp(x.detach()), 1020.0) + se3.log_geodesic(
        se3.se3_exp(x), se3.se3_exp(x.detach())
    )
    d.backward()
    assert d.item() < 1e-6 and torch.isfinite(x.grad).all()


def test_geodesic_rotation_is_the_relative_angle():
    a = se3.se3_exp(torch.tensor([0.0, 0.0, 0.4, 0, 0, 0], dtype=torch.float64))
    b = se3.se3_exp(torch.tensor([0.0, 0.0, -0.3, 0, 0, 0], dtype=torch.float64))
    assert se3.geodesic_rotation(a, b).item() == pytest.approx(0.7, abs=1e-12)


def test_bad_input():
    with pytest.raises(ValueError, match=r"\(\.\.\., 6\)"):
        se3.se3_exp(torch.zeros(3, 5))
    with pytest.raises(ValueError, match=r"4, 4"):
        se3.se3_log(torch.zeros(3, 3))
    with pytest.raises(TypeError, match="floating"):
        se3.se3_exp(torch.zeros(6, dtype=torch.int64))
    with pytest.raises(TypeError):
        se3.se3_exp([0.0] * 6)


def test_check_transform_rejects_reflections_and_non_rigid():
    T = torch.eye(4, dtype=torch.float64)
    se3.check_transform(T)
    refl = T.clone()
    refl[0, 0] = -1
    with pytest.raises(ValueError, match="reflection"):
        se3.check_transform(refl)
    scaled = T.clone()
    scaled[1, 1] = 2
    with pytest.raises(ValueError, match="orthonormal"):
        se3.check_transform(scaled)
    nan = T.clone()
    nan[0, 3] = float("nan")
    with pytest.raises(ValueError, match="NaN"):
        se3.check_transform(nan)
