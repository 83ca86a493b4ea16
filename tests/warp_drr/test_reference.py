"""The Warp kernels against the slow pure-torch reference (written from the math), values and gradients."""

import pytest
import torch

import warp_drr
from warp_drr._reference import siddon_reference, trilinear_reference

from .helpers import oblique_affine, random_rays, smooth_volume

SHAPE = (7, 9, 6)


def _reference(method, volume, affine, s, t, spv=2.0):
    if method == "siddon":
        return siddon_reference(volume, affine, s, t)
    return trilinear_reference(volume, affine, s, t, spv)


def _inputs(dtype, seed, count=60, smooth=False):
    gen = torch.Generator().manual_seed(seed)
    affine = oblique_affine()
    vol = smooth_volume(SHAPE, dtype) if smooth else torch.rand(SHAPE, generator=gen, dtype=torch.float64).to(dtype)
    s, t = random_rays(affine, SHAPE, count, gen, dtype=dtype)
    return vol, affine, s, t


@pytest.mark.parametrize("method", warp_drr.METHODS)
@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_forward_matches_reference(method, dtype):
    vol, affine, s, t = _inputs(dtype, seed=11)
    got = warp_drr.project(vol, affine, s, t, method=method)
    ref = _reference(method, vol.double(), affine, s.double(), t.double())
    assert (ref > 0).sum() > 20
    tol = 1e-10 if dtype == torch.float64 else 2e-5
    torch.testing.assert_close(got.double(), ref, rtol=tol, atol=tol * float(ref.abs().max()))


@pytest.mark.parametrize("method", warp_drr.METHODS)
def test_gradients_match_reference_autograd(method):
    vol, affine, s, t = _inputs(torch.float64, seed=12, count=40)
    weights = torch.rand(s.shape[0], dtype=torch.float64, generator=torch.Generator().manual_seed(0))
    grads = {}
    for name, fn in (("warp", lambda *a: warp_drr.project(*a, method=method)),
                     ("reference", lambda *a: _reference(method, *a))):
        v = vol.clone().requires_grad_()
        ss = s.clone().requires_grad_()
        tt = t.clone().requires_grad_()
        (fn(v, affine, ss, tt) * weights).sum().backward()
        grads[name] = (v.grad, ss.grad, tt.grad)
    for g_warp, g_ref, what in zip(grads["warp"], grads["reference"], ("volume", "sources", "targets")):
        scale = float(g_ref.abs().max())
        assert scale > 0, what
        torch.testing.assert_close(g_warp, g_ref, rtol=1e-8, atol=1e-9 * scale, msg=lambda m: f"{what}: {m}")


def test_half_precision_storage_accumulates_in_float32():
    vol, affine, s, t = _inputs(torch.float32, seed=13)
    full = warp_drr.project(vol, affine, s, t)
    half = warp_drr.project(vol.half(), affine, s, t)
    exact_half = warp_drr.project(vol.half().float(), affine, s, t)
    assert half.dtype == torch.float32
    torch.testing.assert_close(half, exact_half, rtol=1e-5, atol=1e-5)  # only storage is rounded
    torch.testing.assert_close(half, full, rtol=2e-3, atol=2e-3)


@pytest.mark.parametrize("method", warp_drr.METHODS)
def test_strided_volume_equals_contiguous(method):
    """Kernels address voxels by the tensor's strides: a permuted or sliced view needs no copy."""
    vol, affine, s, t = _inputs(torch.float32, seed=14)
    base = torch.rand(SHAPE[2], SHAPE[0], SHAPE[1] * 2, generator=torch.Generator().manual_seed(1))
    view = base.permute(1, 2, 0)[:, ::2, :]  # shape SHAPE, non-contiguous
    assert view.shape == SHAPE and not view.is_contiguous()
    torch.testing.assert_close(
        warp_drr.project(view, affine, s, t, method=method),
        warp_drr.project(view.contiguous(), affine, s, t, method=method),
    )
