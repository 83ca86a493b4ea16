"""Slow pure-torch twins of the kernels, written from the math (for tests; differentiable by torch autograd).

They share no code with the Warp path. Siddon follows the paper's formula directly: all plane crossings of each
ray, sorted, and the voxel at each segment's midpoint. Trilinear samples the same clamped interpolant the kernel
does, ray by ray.
"""

import math

import torch

__all__ = ["siddon_reference", "trilinear_reference"]


def _index_space(volume, affine, sources, targets):
    dtype = sources.dtype
    inv = torch.linalg.inv(torch.as_tensor(affine, dtype=torch.float64)).to(dtype)
    s_w, t_w = torch.broadcast_tensors(sources, targets)
    s_w, t_w = s_w.reshape(-1, 3), t_w.reshape(-1, 3)
    # Shifted index space: voxel i fills [i, i + 1).
    s = s_w @ inv[:3, :3].T + inv[:3, 3] + 0.5
    t = t_w @ inv[:3, :3].T + inv[:3, 3] + 0.5
    return s, t, torch.linalg.norm(t_w - s_w, dim=-1)


def siddon_reference(volume, affine, sources, targets) -> torch.Tensor:
    """``|g - s| Σ_m (α_{m+1} - α_m) V[s + (α_{m+1} + α_m)/2 (g - s)]`` for each ray; broadcast shape."""
    shape = torch.broadcast_shapes(sources.shape[:-1], targets.shape[:-1])
    s, t, length = _index_space(volume, affine, sources, targets)
    d = t - s
    sizes = volume.shape
    alphas = [torch.zeros_like(length)[:, None], torch.ones_like(length)[:, None]]
    for axis in range(3):
        planes = torch.arange(sizes[axis] + 1, dtype=s.dtype, device=s.device)
        usable = d[:, axis].abs() > 0
        safe = torch.where(usable, d[:, axis], torch.ones_like(d[:, axis]))
        a = (planes[None, :] - s[:, axis, None]) / safe[:, None]
        alphas.append(torch.where(usable[:, None], a, torch.full_like(a, 2.0)))
    alpha = torch.cat(alphas, dim=1).clamp(0.0, 1.0)
    alpha, _ = torch.sort(alpha, dim=1)
    mid = 0.5 * (alpha[:, 1:] + alpha[:, :-1])
    points = s[:, None, :] + mid[..., None] * d[:, None, :]
    idx = torch.floor(points.detach()).long()
    inside = torch.ones_like(mid, dtype=torch.bool)
    for axis in range(3):
        inside &= (idx[..., axis] >= 0) & (idx[..., axis] < sizes[axis])
    safe_idx = [idx[..., a].clamp(0, sizes[a] - 1) for a in range(3)]
    values = volume.to(s.dtype)[safe_idx[0], safe_idx[1], safe_idx[2]] * inside
    total = ((alpha[:, 1:] - alpha[:, :-1]) * values).sum(dim=1)
    return (length * total).reshape(shape)


def _clip(s, d, sizes):
    lo, hi = 0.0, 1.0
    for axis in range(3):
        if abs(float(d[axis].detach())) < 1e-12:
            if not (0.0 <= float(s[axis].detach()) < sizes[axis]):
                return None
            continue
        a0 = (0.0 - s[axis]) / d[axis]
        a1 = (sizes[axis] - s[axis]) / d[axis]
        lo = torch.maximum(torch.as_tensor(lo, dtype=s.dtype), torch.minimum(a0, a1))
        hi = torch.minimum(torch.as_tensor(hi, dtype=s.dtype), torch.maximum(a0, a1))
    lo, hi = torch.as_tensor(lo, dtype=s.dtype), torch.as_tensor(hi, dtype=s.dtype)
    return None if lo >= hi else (lo, hi)


def _interpolate(volume, c):
    """Trilinear interpolation of ``volume`` at index coordinates ``c`` (K, 3), clamped to the border voxels."""
    sizes = volume.shape
    parts = []
    for axis in range(3):
        top = sizes[axis] - 1
        cc = c[:, axis].clamp(0.0, float(top))
        i0 = torch.floor(cc.detach()).long().clamp(max=max(top - 1, 0))
        parts.append((i0, (i0 + 1).clamp(max=top), cc - i0.to(cc.dtype)))
    (i0, i1, fx), (j0, j1, fy), (k0, k1, fz) = parts
    v = volume.to(c.dtype)
    out = 0.0
    for ii, wx in ((i0, 1 - fx), (i1, fx)):
        for jj, wy in ((j0, 1 - fy), (j1, fy)):
            for kk, wz in ((k0, 1 - fz), (k1, fz)):
                out = out + wx * wy * wz * v[ii, jj, kk]
    return out


def trilinear_reference(volume, affine, sources, targets, samples_per_voxel: float = 2.0) -> torch.Tensor:
    """Midpoint-rule integral of the clamped trilinear interpolant over each ray's in-volume range."""
    shape = torch.broadcast_shapes(sources.shape[:-1], targets.shape[:-1])
    s, t, length = _index_space(volume, affine, sources, targets)
    d = t - s
    out = []
    for r in range(s.shape[0]):
        clipped = _clip(s[r], d[r], volume.shape) if float(length[r].detach()) > 0 else None
        if clipped is None:
            out.append(torch.zeros((), dtype=s.dtype) + 0.0 * s[r].sum() + 0.0 * t[r].sum())
            continue
        lo, hi = clipped
        count = max(int(math.ceil(samples_per_voxel * float((hi - lo).detach()) * float(torch.linalg.norm(d[r].detach())))), 1)
        h = (hi - lo) / count
        m = torch.arange(count, dtype=s.dtype)
        a = lo + (m + 0.5) * h
        c = s[r][None, :] + a[:, None] * d[r][None, :] - 0.5
        out.append(length[r] * h * _interpolate(volume, c).sum())
    return torch.stack(out).reshape(shape)
