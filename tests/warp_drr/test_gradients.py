"""Gradients: float64 finite differences on smooth volumes, the adjoint identity, and a descent step."""

import pytest
import torch

import warp_drr

from .helpers import ncc, oblique_affine, random_rays, smooth_volume

SHAPE = (10, 12, 9)


@pytest.mark.parametrize("method", warp_drr.METHODS)
def test_finite_differences_sources_and_targets(method):
    gen = torch.Generator().manual_seed(21)
    affine = oblique_affine()
    vol = smooth_volume(SHAPE)
    s, t = random_rays(affine, SHAPE, 12, gen)
    s.requires_grad_()
    t.requires_grad_()

    def fn(s_, t_):
        return warp_drr.project(vol, affine, s_, t_, method=method, samples_per_voxel=3.0)

    assert (fn(s, t) > 0).sum() >= 6
    assert torch.autograd.gradcheck(fn, (s, t), eps=1e-6, atol=1e-5, rtol=1e-4, nondet_tol=0.0)


@pytest.mark.parametrize("method", warp_drr.METHODS)
def test_volume_gradient_is_the_adjoint(method):
    """project is linear in the volume: <w, A dV> must equal <A^T w, dV> with A^T w from backward."""
    gen = torch.Generator().manual_seed(22)
    affine = oblique_affine()
    s, t = random_rays(affine, SHAPE, 80, gen)
    w = torch.randn(80, generator=gen, dtype=torch.float64)
    dV = torch.randn(SHAPE, generator=gen, dtype=torch.float64)
    V = torch.rand(SHAPE, generator=gen, dtype=torch.float64).requires_grad_()
    (w * warp_drr.project(V, affine, s, t, method=method)).sum().backward()
    lhs = (w * warp_drr.project(dV, affine, s, t, method=method)).sum()
    rhs = (V.grad * dV).sum()
    assert abs(float(lhs)) > 1e-3
    torch.testing.assert_close(lhs, rhs, rtol=1e-10, atol=1e-10)


def test_needs_input_grad_subsets():
    gen = torch.Generator().manual_seed(23)
    affine = oblique_affine()
    s, t = random_rays(affine, SHAPE, 10, gen)
    vol = smooth_volume(SHAPE)
    for wants in [(True, False, False), (False, True, False), (False, False, True), (True, True, True)]:
        v, ss, tt = (x.clone().requires_grad_(w) for x, w in zip((vol, s, t), wants))
        warp_drr.project(v, affine, ss, tt).sum().backward()
        for x, w in zip((v, ss, tt), wants):
            assert (x.grad is not None) == w


@pytest.mark.parametrize("method", warp_drr.METHODS)
def test_descent_step_lowers_ncc_loss(method):
    """A small step against the pose gradient of 1 - NCC(DRR(T), target) lowers the loss."""
    vol = smooth_volume((24, 24, 24), torch.float32)
    affine = torch.diag(torch.tensor([2.0, 2.0, 2.0, 1.0], dtype=torch.float64))
    affine[:3, 3] = -23.0
    det = warp_drr.Detector(32, 32, sdd=400.0, row_spacing=3.0, col_spacing=3.0)
    drr = warp_drr.DRR(vol, affine, det, method=method)

    def pose(rotvec, trans):
        K = torch.zeros(3, 3)
        K[0, 1], K[0, 2], K[1, 2] = -rotvec[2], rotvec[1], -rotvec[0]
        R = torch.linalg.matrix_exp(K - K.T)
        T = torch.cat([torch.cat([R, trans[:, None]], 1), torch.tensor([[0.0, 0.0, 0.0, 1.0]])], 0)
        return T[None]

    # Source 200 mm in front of the volume, looking along +z.
    rot_true, trans_true = torch.zeros(3), torch.tensor([0.0, 0.0, -200.0])
    target = drr(pose(rot_true, trans_true)).detach()
    rot = torch.tensor([0.04, -0.03, 0.02], requires_grad=True)
    trans = torch.tensor([4.0, -3.0, -195.0], requires_grad=True)
    loss0 = 1 - ncc(drr(pose(rot, trans)), target)
    loss0.backward()
    with torch.no_grad():
        step_rot = rot - 1e-3 * rot.grad / rot.grad.abs().max()
        step_trans = trans - 1e-1 * trans.grad / trans.grad.abs().max()
        loss1 = 1 - ncc(drr(pose(step_rot, step_trans)), target)
    assert torch.isfinite(rot.grad).all() and torch.isfinite(trans.grad).all()
    assert loss1 < loss0
