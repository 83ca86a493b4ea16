"""Closed-form answers: a block of ones gives the segment's length inside it; a sphere gives its chord."""

import math

import pytest
import torch

import warp_drr

from .helpers import box_chord, diagonal_affine, oblique_affine, rotation, sphere_volume, voxel_to_world

SHAPE = (12, 10, 8)
BLOCK = (slice(2, 6), slice(3, 7), slice(1, 5))  # voxels 2..5, 3..6, 1..4
BOX_LO = (1.5, 2.5, 0.5)  # the block's cell boundaries in (unshifted) index space
BOX_HI = (5.5, 6.5, 4.5)


def block_volume(dtype=torch.float32):
    vol = torch.zeros(SHAPE, dtype=dtype)
    vol[BLOCK] = 1.0
    return vol


# Spacings are powers of two so that plane positions are exact in binary floating point.
AXIS_AFFINE = diagonal_affine((1.0, 0.5, 2.0), (-3.0, 4.0, 1.0))
SP = (1.0, 0.5, 2.0)

# (start index, end index, expected length in mm): hand-computed from the block's cell boundaries.
AXIS_CASES = {
    "through along x": ((-3.0, 4.2, 2.7), (14.0, 4.2, 2.7), 4 * SP[0]),
    "through along y": ((3.3, -2.0, 2.7), (3.3, 12.0, 2.7), 4 * SP[1]),
    "parallel to planes along z": ((3.3, 5.6, -4.0), (3.3, 5.6, 9.0), 4 * SP[2]),
    "misses the block": ((-3.0, 8.3, 2.7), (14.0, 8.3, 2.7), 0.0),
    "misses the volume": ((-3.0, 14.0, 2.7), (14.0, 14.0, 2.7), 0.0),
    "starts inside": ((3.0, 4.2, 2.7), (14.0, 4.2, 2.7), 2.5 * SP[0]),
    "ends inside": ((-5.0, 4.2, 2.7), (4.0, 4.2, 2.7), 2.5 * SP[0]),
    "starts and ends inside": ((2.0, 4.2, 2.7), (3.0, 4.2, 2.7), 1.0 * SP[0]),
    "stops before the volume": ((-9.0, 4.2, 2.7), (-2.0, 4.2, 2.7), 0.0),
    # Half-open cells: a ray exactly on a plane belongs to the voxel on the higher-index side.
    "grazes the upper x face (outside)": ((5.5, -2.0, 2.7), (5.5, 12.0, 2.7), 0.0),
    "grazes the lower x face (inside)": ((1.5, -2.0, 2.7), (1.5, 12.0, 2.7), 4 * SP[1]),
    "along a block edge, upper": ((5.5, 6.5, -4.0), (5.5, 6.5, 9.0), 0.0),
    "diagonal through a corner": ((1.5 - 3, 2.5 + 3, 2.7), (1.5 + 3, 2.5 - 3, 2.7), 0.0),
}


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
@pytest.mark.parametrize("case", list(AXIS_CASES))
def test_block_axis_aligned_siddon(case, dtype):
    s_idx, t_idx, expected = AXIS_CASES[case]
    s = voxel_to_world(AXIS_AFFINE, s_idx).to(dtype)[None]
    t = voxel_to_world(AXIS_AFFINE, t_idx).to(dtype)[None]
    got = warp_drr.project(block_volume(dtype), AXIS_AFFINE, s, t)
    tol = 1e-5 if dtype == torch.float32 else 1e-12
    assert got.shape == (1,)
    assert abs(float(got[0]) - expected) <= tol * max(1.0, expected), (case, float(got[0]), expected)


@pytest.mark.parametrize("case", ["through along x", "through along y", "parallel to planes along z"])
def test_block_trilinear_converges_to_the_block_length(case):
    # On a line through voxel centres the interpolant ramps symmetrically across each face of the block, so its
    # integral is the block's length; the midpoint rule approaches it as the sampling density grows.
    s_idx, t_idx, expected = AXIS_CASES[case]
    fixed = [abs(a - b) < 1e-9 for a, b in zip(s_idx, t_idx)]
    s_idx = tuple(float(round(c)) if f else c for c, f in zip(s_idx, fixed))
    t_idx = tuple(float(round(c)) if f else c for c, f in zip(t_idx, fixed))
    s = voxel_to_world(AXIS_AFFINE, s_idx)[None]
    t = voxel_to_world(AXIS_AFFINE, t_idx)[None]
    errors = [
        abs(float(warp_drr.project(block_volume(torch.float64), AXIS_AFFINE, s, t, method="trilinear",
                                   samples_per_voxel=spv)) - expected)
        for spv in (1.0, 8.0, 64.0)
    ]
    assert errors[2] < 2e-3 * expected
    assert errors[2] <= errors[0] + 1e-12


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_block_oblique_affine_random_segments(dtype):
    affine = oblique_affine()
    gen = torch.Generator().manual_seed(3)
    lo = torch.tensor(BOX_LO, dtype=torch.float64)
    hi = torch.tensor(BOX_HI, dtype=torch.float64)
    # Segments through a random point of the block (40 of them end there), plus 40 random ones that mostly miss.
    inner = lo + torch.rand(200, 3, generator=gen, dtype=torch.float64) * (hi - lo)
    direction = torch.nn.functional.normalize(torch.randn(200, 3, generator=gen, dtype=torch.float64), dim=1)
    a = inner - direction * (2 + 10 * torch.rand(200, 1, generator=gen, dtype=torch.float64))
    b = inner + direction * (2 + 10 * torch.rand(200, 1, generator=gen, dtype=torch.float64))
    b[:40] = inner[:40]
    a[160:] = (torch.rand(40, 3, generator=gen, dtype=torch.float64) - 0.3) * 25
    s, t = voxel_to_world(affine, a), voxel_to_world(affine, b)
    expected = box_chord(affine, BOX_LO, BOX_HI, s, t)
    got = warp_drr.project(block_volume(dtype), affine, s.to(dtype), t.to(dtype))
    assert (expected > 0).sum() > 100  # the test exercises real chords
    tol = 2e-5 if dtype == torch.float32 else 1e-9
    torch.testing.assert_close(got.double(), expected, atol=tol * 30, rtol=tol)


def test_constant_volume_is_chord_of_the_whole_box_both_methods():
    affine = oblique_affine()
    shape = (7, 9, 6)
    vol = torch.full(shape, 2.5, dtype=torch.float64)
    gen = torch.Generator().manual_seed(5)
    a = (torch.rand(64, 3, generator=gen, dtype=torch.float64) - 0.3) * 20
    b = (torch.rand(64, 3, generator=gen, dtype=torch.float64) - 0.3) * 20
    s, t = voxel_to_world(affine, a), voxel_to_world(affine, b)
    lo, hi = (-0.5,) * 3, tuple(n - 0.5 for n in shape)
    expected = 2.5 * box_chord(affine, lo, hi, s, t)
    for method in warp_drr.METHODS:
        got = warp_drr.project(vol, affine, s, t, method=method)
        torch.testing.assert_close(got, expected, atol=1e-9, rtol=1e-9)


def test_zero_length_segment_is_zero_with_finite_gradient():
    vol = block_volume(torch.float64).requires_grad_()
    p = voxel_to_world(AXIS_AFFINE, (3.0, 4.0, 2.0))[None]
    for method in warp_drr.METHODS:
        s = p.clone().requires_grad_()
        t = p.clone().requires_grad_()
        out = warp_drr.project(vol, AXIS_AFFINE, s, t, method=method)
        out.sum().backward()
        assert float(out.detach()) == 0.0
        for g in (s.grad, t.grad, vol.grad):
            assert torch.isfinite(g).all()


def test_broadcasting_shapes_match_materialised_rays():
    vol = block_volume()
    gen = torch.Generator().manual_seed(0)
    src = voxel_to_world(AXIS_AFFINE, torch.tensor([-3.0, 4.2, 2.7]) + torch.rand(5, 1, 3, generator=gen)).float()
    tgt = voxel_to_world(AXIS_AFFINE, torch.tensor([14.0, 4.2, 2.7]) + 3 * torch.rand(1, 4, 3, generator=gen)).float()
    expected = warp_drr.project(vol, AXIS_AFFINE, *[x.expand(5, 4, 3).contiguous() for x in (src, tgt)])
    assert expected.abs().sum() > 0
    for s, t in [(src, tgt), (src, tgt[0]), (src.expand(5, 4, 3), tgt), (src.transpose(0, 1).expand(4, 5, 3).transpose(0, 1), tgt)]:
        out = warp_drr.project(vol, AXIS_AFFINE, s, t)
        assert out.shape == (5, 4)
        torch.testing.assert_close(out, expected)


def test_sphere_chord_converges():
    """Mean |I - 2 sqrt(r^2 - d^2)| over random oblique rays shrinks with the voxel size."""
    radius = 20.0
    gen = torch.Generator().manual_seed(1)
    direction = torch.nn.functional.normalize(torch.randn(40, 3, generator=gen, dtype=torch.float64), dim=1)
    offset = torch.nn.functional.normalize(torch.randn(40, 3, generator=gen, dtype=torch.float64), dim=1)
    offset = offset - (offset * direction).sum(1, keepdim=True) * direction  # perpendicular to the ray
    offset = torch.nn.functional.normalize(offset, dim=1) * radius * 0.8 * torch.rand(40, 1, generator=gen, dtype=torch.float64)
    chord = 2 * torch.sqrt(radius**2 - (offset**2).sum(1))
    mean_error, max_error = [], []
    for spacing in (2.0, 1.0, 0.5):
        vol, affine = sphere_volume(radius, spacing)
        got = warp_drr.project(vol, affine, (offset - 40 * direction).float(), (offset + 40 * direction).float())
        err = (got.double() - chord).abs()
        mean_error.append(float(err.mean()))
        max_error.append(float(err.max()))
    assert mean_error[2] < mean_error[0] / 2, mean_error
    assert mean_error[2] < 0.3 and max_error[2] < 1.5, (mean_error, max_error)
