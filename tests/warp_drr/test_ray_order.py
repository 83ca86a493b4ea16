"""project() orders its rays by locality inside the launch: the order changes speed, never a result."""

import contextlib

import pytest
import torch

import warp_drr
from warp_drr import _autograd, functional

from .helpers import oblique_affine, random_rays, smooth_volume

SHAPE = (14, 17, 12)


@pytest.fixture
def order_setting():
    with contextlib.ExitStack() as scopes:  # every override ends with the test
        yield lambda value: scopes.enter_context(warp_drr.settings.override(order_rays=value))


def _inputs(count, dtype=torch.float64, seed=3):
    gen = torch.Generator().manual_seed(seed)
    affine = oblique_affine()
    s, t = random_rays(affine, SHAPE, count, gen, dtype=dtype)
    return smooth_volume(SHAPE, dtype), affine, s, t


def _grads(order, method, order_setting):
    order_setting(order)
    vol, affine, s, t = _inputs(3000)
    v, ss, tt = (x.clone().requires_grad_() for x in (vol, s, t))
    out = warp_drr.project(v, affine, ss, tt, method=method)
    w = torch.linspace(0.5, 1.5, out.numel(), dtype=out.dtype)
    (out * w).sum().backward()
    return out.detach(), v.grad, ss.grad, tt.grad


@pytest.mark.parametrize("method", warp_drr.METHODS)
def test_ordered_and_unordered_launches_agree(method, order_setting):
    assert 3000 >= _autograd._ORDER_MIN_RAYS
    ordered = _grads("always", method, order_setting)
    plain = _grads("never", method, order_setting)
    for a, b in zip(ordered, plain):
        torch.testing.assert_close(a, b, rtol=1e-12, atol=1e-12)


def test_locality_order_is_a_permutation_that_walks_the_fast_axis():
    """Parallel rays along y on a grid of (x, z): consecutive ordered rays step along z, the fastest axis."""
    vol = torch.zeros(10, 12, 8)  # contiguous: z has stride 1
    affine = torch.eye(4, dtype=torch.float64)
    x, z = torch.meshgrid(torch.arange(10.0), torch.arange(8.0), indexing="ij")
    grid = torch.stack([x, torch.full_like(x, -5.0), z], -1).reshape(-1, 3)
    perm = torch.randperm(grid.shape[0], generator=torch.Generator().manual_seed(0))
    s = grid[perm]
    t = s + torch.tensor([0.0, 30.0, 0.0])
    inv = functional.world_to_index(affine, torch.device("cpu"), torch.float32)
    plan = _autograd.RayPlan(s.shape[0], 1, s.shape[0], 1, s.shape[0], "siddon", 2.0)
    order = _autograd.locality_order(vol, inv, s, t, plan).long()
    assert torch.equal(order.sort().values, torch.arange(s.shape[0]))
    walked = s[order]
    torch.testing.assert_close(walked[:, 0], x.reshape(-1))  # x major
    torch.testing.assert_close(walked[:, 2], z.reshape(-1))  # z minor: neighbours in memory
