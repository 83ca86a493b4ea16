"""Shared builders for the renderer tests: affines, phantoms, random rays."""

import math

import torch


def rotation(axis, angle, dtype=torch.float64):
    axis = torch.as_tensor(axis, dtype=dtype)
    axis = axis / axis.norm()
    K = torch.zeros(3, 3, dtype=dtype)
    K[0, 1], K[0, 2], K[1, 2] = -axis[2], axis[1], -axis[0]
    K = K - K.T
    return torch.linalg.matrix_exp(angle * K)


def diagonal_affine(spacing, origin, dtype=torch.float64):
    A = torch.eye(4, dtype=dtype)
    A[:3, :3] = torch.diag(torch.as_tensor(spacing, dtype=dtype))
    A[:3, 3] = torch.as_tensor(origin, dtype=dtype)
    return A


def oblique_affine(spacing=(1.3, 0.9, 2.1), origin=(-7.0, 3.0, 11.0), dtype=torch.float64):
    """Rotation x shear x anisotropic scaling: a parallelepiped voxel grid."""
    shear = torch.eye(3, dtype=dtype)
    shear[0, 1], shear[1, 2] = 0.25, -0.15
    A = torch.eye(4, dtype=dtype)
    A[:3, :3] = rotation((0.3, -0.5, 0.8), 0.7, dtype) @ shear @ torch.diag(torch.as_tensor(spacing, dtype=dtype))
    A[:3, 3] = torch.as_tensor(origin, dtype=dtype)
    return A


def voxel_to_world(affine, ijk):
    ijk = torch.as_tensor(ijk, dtype=affine.dtype)
    return ijk @ affine[:3, :3].T + affine[:3, 3]


def smooth_volume(shape, dtype=torch.float64):
    """A smooth positive blob sampled at voxel centres (finite differences converge on it)."""
    axes = [torch.linspace(-1.0, 1.0, n, dtype=dtype) for n in shape]
    x, y, z = torch.meshgrid(*axes, indexing="ij")
    return 0.2 + torch.exp(-((x - 0.2) ** 2 + (y + 0.1) ** 2 * 1.5 + (z - 0.05) ** 2 * 0.8) * 2.0) + 0.3 * x * y


def random_rays(affine, shape, count, generator, inside_fraction=0.25, dtype=torch.float64):
    """Segments between random points around (and some inside) the volume, in world mm."""
    n = torch.as_tensor(shape, dtype=dtype)
    lo, hi = -0.5 - 0.6 * n, n - 0.5 + 0.6 * n
    u = torch.rand(count, 3, generator=generator, dtype=dtype)
    v = torch.rand(count, 3, generator=generator, dtype=dtype)
    s_idx = lo + u * (hi - lo)
    t_idx = lo + v * (hi - lo)
    k = int(count * inside_fraction)
    s_idx[:k] = -0.5 + u[:k] * n  # start inside
    return voxel_to_world(affine, s_idx).to(dtype), voxel_to_world(affine, t_idx).to(dtype)


def box_chord(affine, box_lo, box_hi, s_world, t_world):
    """Length (mm) of the part of each segment inside an index-space box [lo, hi] (slab clipping, float64)."""
    inv = torch.linalg.inv(affine.double())
    s = s_world.double() @ inv[:3, :3].T + inv[:3, 3]
    t = t_world.double() @ inv[:3, :3].T + inv[:3, 3]
    out = []
    for si, ti, sw, tw in zip(s, t, s_world.double(), t_world.double()):
        a0, a1 = 0.0, 1.0
        for ax in range(3):
            d = float(ti[ax] - si[ax])
            if abs(d) < 1e-15:
                if not (box_lo[ax] <= float(si[ax]) <= box_hi[ax]):
                    a0, a1 = 1.0, 0.0
                continue
            p, q = (box_lo[ax] - float(si[ax])) / d, (box_hi[ax] - float(si[ax])) / d
            a0, a1 = max(a0, min(p, q)), min(a1, max(p, q))
        out.append(max(a1 - a0, 0.0) * float(torch.linalg.norm(tw - sw)))
    return torch.tensor(out, dtype=torch.float64)


def ncc(a, b):
    a = (a - a.mean()) / a.std()
    b = (b - b.mean()) / b.std()
    return (a * b).mean()


def sphere_volume(radius, spacing, dtype=torch.float32):
    n = int(math.ceil(2 * radius / spacing)) + 4
    centre = (n - 1) / 2.0
    idx = torch.arange(n, dtype=torch.float64)
    x, y, z = torch.meshgrid(idx, idx, idx, indexing="ij")
    r2 = ((x - centre) ** 2 + (y - centre) ** 2 + (z - centre) ** 2) * spacing**2
    vol = (r2 <= radius**2).to(dtype)
    affine = diagonal_affine((spacing,) * 3, (-centre * spacing,) * 3)  # sphere centred at the world origin
    return vol, affine
