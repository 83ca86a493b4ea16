"""State that cannot go stale and inputs that cannot overflow: derived geometry follows its source, module casts
keep geometry precise, sampling and addressing limits are enforced, and autograd refuses what it cannot do."""

import math

import pytest
import torch

import warp_drr
from warp_drr import functional

from .helpers import rotation, smooth_volume

SHAPE = (12, 14, 10)


def _affine(origin=(-11.0, -9.75, -11.25), spacing=(2.0, 1.5, 2.5)):
    A = torch.diag(torch.tensor([*spacing, 1.0], dtype=torch.float64))
    A[:3, 3] = torch.tensor(origin, dtype=torch.float64)
    return A


def _det(size=(9, 8), **kw):
    return warp_drr.Detector(size[0], size[1], sdd=300.0, row_spacing=5.0, col_spacing=4.5, **kw)


def _pose(angle=0.2, dtype=torch.float32):
    T = torch.eye(4, dtype=torch.float64)
    T[:3, :3] = rotation((0.1, 0.3, 1.0), angle)
    T[:3, 3] = torch.tensor([1.0, -2.0, -150.0], dtype=torch.float64)
    return T.to(dtype)[None]


def _drr(vol=None, affine=None, det=None, **kw):
    vol = smooth_volume(SHAPE, torch.float32) if vol is None else vol
    return warp_drr.DRR(vol, _affine() if affine is None else affine, det or _det(), **kw)


# ---- derived geometry follows its source -------------------------------------------------------------------


def test_load_state_dict_with_another_affine_renders_the_new_geometry():
    moved = _affine(origin=(-4.0, -12.0, -6.0), spacing=(1.7, 1.5, 2.9))
    a, b = _drr(), _drr(affine=moved)
    T = _pose()
    assert not torch.allclose(a(T), b(T))
    a.load_state_dict(b.state_dict())
    torch.testing.assert_close(a(T), b(T))
    assert a.rays(T)[1].shape == b.rays(T)[1].shape


def test_in_place_affine_change_renders_the_new_geometry():
    drr, T = _drr(), _pose()
    before = drr(T)
    with torch.no_grad():
        drr.affine[:3, 3] += torch.tensor([3.0, -2.0, 1.0], dtype=torch.float64)
    fresh = _drr(affine=drr.affine.clone())
    torch.testing.assert_close(drr(T), fresh(T))
    assert not torch.allclose(drr(T), before)


def test_load_state_dict_with_a_volume_of_another_shape():
    other = smooth_volume((9, 16, 11), torch.float32) * 1.5
    a, b = _drr(), _drr(vol=other)
    a.load_state_dict(b.state_dict())
    assert a.volume.shape == other.shape
    torch.testing.assert_close(a(_pose()), b(_pose()))


def test_set_volume_with_a_new_shape_matches_a_fresh_module():
    other = smooth_volume((7, 20, 13), torch.float32)
    drr = _drr()
    drr(_pose())
    drr.set_volume(other)
    torch.testing.assert_close(drr(_pose()), _drr(vol=other)(_pose()))


def test_a_new_detector_changes_the_intrinsics():
    drr = _drr()
    drr(_pose())
    det2 = _det((7, 11), cx=4.0, cy=2.5)
    drr.detector = det2
    expected = _drr(det=det2)
    torch.testing.assert_close(drr(_pose()), expected(_pose()))
    torch.testing.assert_close(drr.K, det2.K)
    T = _pose(dtype=torch.float64)
    torch.testing.assert_close(drr.rays(T)[1], expected.rays(T)[1])


@pytest.mark.parametrize("cast", ["half", "to_float16", "float"])
def test_module_casts_keep_geometry_in_float64(cast):
    vol = smooth_volume(SHAPE, torch.float32)
    drr = _drr(vol=vol)
    drr = drr.half() if cast == "half" else drr.to(torch.float16) if cast == "to_float16" else drr.float()
    assert drr.affine.dtype == torch.float64 and drr.K.dtype == torch.float64
    assert drr.volume.dtype == (torch.float32 if cast == "float" else torch.float16)
    reference = _drr(vol=drr.volume.clone())  # built from the cast volume: float64 geometry from the start
    torch.testing.assert_close(drr(_pose()), reference(_pose()), rtol=0, atol=0)
    torch.testing.assert_close(drr.affine, _affine(), rtol=0, atol=0)


def test_cached_inverse_follows_an_affine_changed_in_place():
    """project()'s inverse cache is keyed by the affine's values: an in-place edit cannot hit a stale entry."""
    vol = smooth_volume(SHAPE, torch.float32)
    affine = _affine()
    s = torch.tensor([[0.0, 0.0, -100.0], [3.0, 1.0, -100.0]])
    t = torch.tensor([[0.0, 0.0, 100.0], [-2.0, 2.0, 100.0]])
    first = warp_drr.project(vol, affine, s, t)
    inv = functional.world_to_index(affine, torch.device("cpu"), torch.float32)
    assert functional.world_to_index(affine.clone(), torch.device("cpu"), torch.float32) is inv  # cache hit
    affine[:3, 3] += 4.0
    moved = warp_drr.project(vol, affine, s, t)
    torch.testing.assert_close(moved, warp_drr.project(vol, affine.clone(), s, t))
    assert not torch.allclose(first, moved)
    torch.testing.assert_close(
        functional.world_to_index(affine, torch.device("cpu"), torch.float64), torch.linalg.inv(affine)
    )


# ---- sampling and addressing limits ------------------------------------------------------------------------


@pytest.mark.parametrize("bad", [float("inf"), float("nan"), 0.0, -1.0, 1e6])
def test_samples_per_voxel_is_validated_alike_by_both_entry_points(bad):
    vol = smooth_volume(SHAPE, torch.float32)
    match = "exceeds" if bad == 1e6 else "finite positive"
    with pytest.raises(ValueError, match=f"samples_per_voxel.*{match}"):
        _drr(method="trilinear", samples_per_voxel=bad)
    s, t = torch.zeros(1, 3), torch.ones(1, 3)
    with pytest.raises(ValueError, match=f"samples_per_voxel.*{match}"):
        warp_drr.project(vol, _affine(), s, t, method="trilinear", samples_per_voxel=bad)


def test_samples_per_voxel_rejects_non_numbers():
    with pytest.raises(TypeError, match="samples_per_voxel must be a number"):
        _drr(samples_per_voxel=True)
    with pytest.raises(TypeError, match="samples_per_voxel must be a number"):
        _drr(samples_per_voxel="2")


def _meta_volume(shape, strides=None):
    """A volume that is never allocated (meta device): only its shape and strides exist."""
    v = torch.empty(0, device="meta")
    return v.as_strided(shape, strides) if strides is not None else torch.empty(shape, device="meta")


@pytest.mark.parametrize(
    "shape, strides, refused",
    [
        ((2048, 1024, 1024), None, True),  # 2**31 voxels: one past the last 32-bit offset
        ((2047, 1024, 1024), None, False),
        ((3, 1, 1), (2**30, 1, 1), True),  # 3 voxels spread over 2**31 + 1 storage elements
        ((2, 1, 1), (2**30, 1, 1), False),
    ],
)
def test_volumes_beyond_32_bit_offsets_are_refused(shape, strides, refused):
    vol = _meta_volume(shape, strides)
    s, t = torch.zeros(1, 3), torch.ones(1, 3)
    if refused:
        with pytest.raises(ValueError, match="32-bit offsets"):
            warp_drr.project(vol, torch.eye(4, dtype=torch.float64), s, t)
        with pytest.raises(ValueError, match="32-bit offsets"):
            _drr().set_volume(vol, check=False)
    else:  # addressable: it gets as far as the device check (meta is no compute device)
        with pytest.raises(ValueError, match="one device"):
            warp_drr.project(vol, torch.eye(4, dtype=torch.float64), s, t)


def test_addressing_limit_is_exact():
    limit = 2**31 - 1
    assert warp_drr._checks.addressing_problem((limit, 1, 1), (1, 1, 1)) is None
    assert warp_drr._checks.addressing_problem((limit + 1, 1, 1), (1, 1, 1)) is not None
    assert warp_drr._checks.addressing_problem((2, 1, 1), (limit - 1, 1, 1)) is None  # span = limit
    assert warp_drr._checks.addressing_problem((2, 1, 1), (limit, 1, 1)) is not None


# ---- float16 volume gradients ------------------------------------------------------------------------------


def test_half_volume_gradient_is_float16_and_rounded_once():
    vol = smooth_volume(SHAPE, torch.float32)
    half = _drr(vol=vol.half())
    full = _drr(vol=vol.half().float())
    half.volume.requires_grad_()
    full.volume.requires_grad_()
    w = torch.rand(1, 1, 9, 8, generator=torch.Generator().manual_seed(1))
    (half(_pose()) * w).sum().backward()
    (full(_pose()) * w).sum().backward()
    assert half.volume.grad.dtype == torch.float16
    # Accumulated in float32, then rounded once: exactly the float32 gradient rounded to float16.
    torch.testing.assert_close(half.volume.grad, full.volume.grad.half(), rtol=0, atol=0)


def test_half_volume_gradient_beyond_float16_range_raises():
    vol = smooth_volume(SHAPE, torch.float16)
    drr = _drr(vol=vol)
    drr.volume.requires_grad_()
    with pytest.raises(FloatingPointError, match="float16"):
        (drr(_pose()) * 1e6).sum().backward()
    v = vol.clone().requires_grad_()
    s = torch.tensor([[-30.0, 0.0, 0.0]])
    t = torch.tensor([[30.0, 0.0, 0.0]])
    with pytest.raises(FloatingPointError, match="float16"):
        (warp_drr.project(v, _affine(), s, t) * 1e6).sum().backward()


# ---- autograd: no double backward, determinism -------------------------------------------------------------


def test_double_backward_fails_with_a_clear_message():
    vol = smooth_volume(SHAPE, torch.float64)
    drr = _drr(vol=vol)
    T = _pose(dtype=torch.float64).requires_grad_()
    (g,) = torch.autograd.grad(drr(T).square().sum(), T, create_graph=True)
    with pytest.raises(RuntimeError, match="once_differentiable"):
        g.sum().backward()
    s = torch.tensor([[-30.0, 0.5, 0.0]], dtype=torch.float64, requires_grad=True)
    t = torch.tensor([[30.0, 0.0, 1.0]], dtype=torch.float64)
    (gs,) = torch.autograd.grad(warp_drr.project(vol, _affine(), s, t).square().sum(), s, create_graph=True)
    with pytest.raises(RuntimeError, match="once_differentiable"):
        gs.sum().backward()


@pytest.mark.parametrize("method", warp_drr.METHODS)
def test_cpu_volume_gradient_is_deterministic_under_deterministic_algorithms(method):
    vol = smooth_volume(SHAPE, torch.float32)
    det = warp_drr.Detector(70, 70, sdd=300.0, row_spacing=0.7, col_spacing=0.7)  # > one CPU chunk of rays
    drr = _drr(vol=vol, det=det, method=method)
    drr.volume.requires_grad_()
    previous = torch.are_deterministic_algorithms_enabled()
    torch.use_deterministic_algorithms(True)
    try:
        grads = []
        for _ in range(2):
            drr.volume.grad = None
            drr(_pose()).square().sum().backward()
            grads.append(drr.volume.grad.clone())
    finally:
        torch.use_deterministic_algorithms(previous)
    assert torch.equal(grads[0], grads[1])


def test_nondeterministic_scatter_is_refused_or_warned_on_cuda_devices():
    from warp_drr import _autograd

    cuda = torch.device("cuda", 0)
    previous = torch.are_deterministic_algorithms_enabled()
    try:
        torch.use_deterministic_algorithms(True)
        with pytest.raises(RuntimeError, match="use_deterministic_algorithms"):
            _autograd.alert_nondeterministic_volume_grad(cuda)
        _autograd.alert_nondeterministic_volume_grad(torch.device("cpu"))  # CPU scatters on one thread
        torch.use_deterministic_algorithms(True, warn_only=True)
        with pytest.warns(UserWarning, match="use_deterministic_algorithms"):
            _autograd.alert_nondeterministic_volume_grad(cuda)
        torch.use_deterministic_algorithms(False)
        _autograd.alert_nondeterministic_volume_grad(cuda)
    finally:
        torch.use_deterministic_algorithms(previous)


def test_math_of_the_sample_cap_message():
    with pytest.raises(ValueError, match=r"32-bit count"):
        warp_drr._checks.check_sample_count(1024.0, (2**21, 1, 1))
    warp_drr._checks.check_sample_count(1024.0, (512, 512, 512))
    assert math.isclose(warp_drr._checks.check_samples_per_voxel(1024), 1024.0)


def test_closed_form_affine_inverse_matches_linalg():
    from .helpers import oblique_affine

    for A in (oblique_affine(), _affine(), oblique_affine(spacing=(0.3, 7.0, 1.1), origin=(100.0, -50.0, 3.0))):
        torch.testing.assert_close(functional.affine_inverse(A), torch.linalg.inv(A), rtol=1e-12, atol=1e-12)
