"""warp_drr's rays as an ASTRA Toolbox ``cone_vec`` geometry: pure numpy, no ASTRA import (tested on the CPU by
tests/test_astra_geometry.py; the adapter that runs ASTRA is ``_renderers.AstraRenderer``).

ASTRA's conventions used here (ASTRA 2.x: docs/geom3d.rst, ``CConeVecProjectionGeometry3D``, ``cuda/3d/cone_fp.cu``,
``create_vol_geom``):

* A 3D volume is a C-contiguous float32 array ``(slices, rows, cols)``; ``x`` runs along columns (the fastest axis),
  ``y`` along rows, ``z`` along slices. ``create_vol_geom(rows, cols, slices, minx, maxx, miny, maxy, minz, maxz)``
  spans ``[minx, maxx] x [miny, maxy] x [minz, maxz]``; voxel ``(slice s, row r, col c)`` is the box whose centre is
  ``(minx + (c + 1/2) lx, miny + (r + 1/2) ly, minz + (s + 1/2) lz)`` with ``lx = (maxx - minx) / cols`` etc. (the
  CUDA projectors sample the volume at texture coordinate ``index + 1/2``, index increasing with the coordinate on
  every axis). Anisotropic voxels are allowed for the forward projector (not for FDK); the projection is then in
  the window's length units.
* A ``cone_vec`` row is ``(src, d, u, v)``, 12 numbers: the source, the centre of the detector, the vector from
  detector pixel ``(0, 0)`` to ``(0, 1)`` (one column) and from ``(0, 0)`` to ``(1, 0)`` (one row). ``d`` is the centre
  of the pixel grid: ASTRA stores the corner ``d - cols/2 u - rows/2 v`` and traces pixel ``(r, c)`` to
  ``corner + (c + 1/2) u + (r + 1/2) v = d + (c - (cols - 1)/2) u + (r - (rows - 1)/2) v``.
* Projection data is ``(rows, views, cols)``.

The frame chosen here ("astra frame"):

* Our volume tensor ``(X, Y, Z)``, C-contiguous, *is* ASTRA's ``(slices, rows, cols)`` array with ``slices = X``,
  ``rows = Y``, ``cols = Z`` — no transpose copy. So ASTRA ``x`` = our axis 2 (``k``), ``y`` = axis 1 (``j``),
  ``z`` = axis 0 (``i``).
* ``units="mm"`` (default): the window is in millimetres, centred on the volume centre, each axis ``count x
  spacing`` long, spacing = the norm of the affine's column for that axis. ASTRA point ``(x, y, z)`` is voxel index
  ``(i, j, k) = (z / s_i + (X - 1)/2, y / s_j + (Y - 1)/2, x / s_k + (Z - 1)/2)``, world ``affine @ (i, j, k, 1)``.
  This is a rigid map (rotation or reflection + translation) from the astra frame to the world only when the
  affine's columns are orthogonal (any spacing, flips, axis permutations — every NIfTI/DICOM CT without shear), so
  lengths are millimetres and ASTRA's projection is the line integral in volume units x mm, like warp_drr's.
  Sheared affines are refused in this mode.
* ``units="voxel"``: ASTRA's default window (voxels of side 1, centred): any invertible affine maps exactly, but a
  projection is then the line integral in voxel units (per ray a different factor from mm when the voxels are
  anisotropic); compare by correlation.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

UNITS = ("mm", "voxel")


@dataclass(frozen=True)
class AstraFrame:
    """The astra frame of a volume ``(X, Y, Z)`` with voxel -> world ``affine``.

    ``vol_geom_args``: the 9 arguments of ``astra.create_vol_geom(rows, cols, slices, minx, maxx, miny, maxy,
    minz, maxz)``; ``astra_from_world``: ``(4, 4)`` world mm -> astra frame; ``link_dims``: ``(x, y, z)`` of
    ``astra.data3d.GPULink`` for our C-contiguous ``(X, Y, Z)`` float32 tensor (its pitch is ``x * 4`` bytes).
    """

    shape: tuple[int, int, int]
    units: str
    scale: tuple[float, float, float]  # astra-frame length of one voxel step along ASTRA x, y, z
    vol_geom_args: tuple
    astra_from_world: np.ndarray
    link_dims: tuple[int, int, int]

    def points(self, p_world: np.ndarray) -> np.ndarray:
        """World points ``(..., 3)`` -> astra frame ``(..., 3)``."""
        M = self.astra_from_world
        return np.asarray(p_world, dtype=np.float64) @ M[:3, :3].T + M[:3, 3]

    def vectors(self, v_world: np.ndarray) -> np.ndarray:
        """World displacement vectors ``(..., 3)`` -> astra frame (no translation)."""
        return np.asarray(v_world, dtype=np.float64) @ self.astra_from_world[:3, :3].T


def orthogonal_columns(affine: np.ndarray, rtol: float = 1e-9) -> bool:
    """Whether the affine's 3 x 3 columns are mutually orthogonal (no shear)."""
    A = np.asarray(affine, dtype=np.float64)[:3, :3]
    G = A.T @ A
    off = G - np.diag(np.diag(G))
    return bool(np.abs(off).max() <= rtol * np.diag(G).max())


def astra_frame(affine, shape, units: str = "mm") -> AstraFrame:
    """The astra frame for a volume of ``shape`` ``(X, Y, Z)`` and voxel -> world ``affine`` ``(4, 4)`` (mm)."""
    if units not in UNITS:
        raise ValueError(f"units must be one of {UNITS}, got {units!r}")
    affine = np.asarray(affine, dtype=np.float64)
    if affine.shape != (4, 4):
        raise ValueError(f"affine must be (4, 4), got {affine.shape}")
    X, Y, Z = (int(n) for n in shape)
    if units == "mm":
        if not orthogonal_columns(affine):
            raise ValueError(
                "units='mm' needs an affine with orthogonal columns (no shear): ASTRA's volume is an axis-aligned "
                "box; use units='voxel' (line integrals in voxel units) for a sheared affine"
            )
        s_i, s_j, s_k = (float(s) for s in np.linalg.norm(affine[:3, :3], axis=0))
    else:
        s_i = s_j = s_k = 1.0
    sx, sy, sz = s_k, s_j, s_i  # ASTRA x = our k, y = j, z = i
    # (x, y, z, 1) = P @ (i, j, k, 1)
    P = np.array(
        [
            [0.0, 0.0, sx, -sx * (Z - 1) / 2],
            [0.0, sy, 0.0, -sy * (Y - 1) / 2],
            [sz, 0.0, 0.0, -sz * (X - 1) / 2],
            [0.0, 0.0, 0.0, 1.0],
        ]
    )
    astra_from_world = P @ np.linalg.inv(affine)
    hx, hy, hz = Z * sx / 2, Y * sy / 2, X * sz / 2
    vol_geom_args = (Y, Z, X, -hx, hx, -hy, hy, -hz, hz)
    return AstraFrame((X, Y, Z), units, (sx, sy, sz), vol_geom_args, astra_from_world, (Z, Y, X))


def cone_vec_rows(sources, targets, frame: AstraFrame, check: bool = True) -> np.ndarray:
    """``cone_vec`` rows ``(B, 12)`` (float64) of warp_drr's rays.

    ``sources`` ``(B, 3)`` (or ``(B, 1, 1, 3)``) and ``targets`` ``(B, H, W, 3)``: world mm, as ``DRR.rays(T)`` gives
    them (pixel ``(row, col)``'s ray runs from the source to ``targets[b, row, col]``). The detector's pixel steps are
    read from the corner pixels (``H, W >= 2``): ``u = (t[0, W-1] - t[0, 0]) / (W - 1)``, ``v = (t[H-1, 0] - t[0, 0]) /
    (H - 1)``, the centre ``d = t[0, 0] + (W - 1)/2 u + (H - 1)/2 v``; then the source, ``d``, ``u`` and ``v`` are
    mapped into the astra frame (points through ``astra_from_world``, vectors through its linear part).
    ``check``: verify the grid is that regular one (the far corner and the centre pixel, to 1e-6 of the
    detector's size) — it is for every ``DRR``; a principal point off the centre is fine (``d`` is the grid's
    centre, not the principal point).
    """
    s = np.asarray(sources, dtype=np.float64).reshape(-1, 3)
    t = np.asarray(targets, dtype=np.float64)
    if t.ndim != 4 or t.shape[-1] != 3 or t.shape[0] != s.shape[0]:
        raise ValueError(f"targets must be (B, H, W, 3) with B = {s.shape[0]}, got {t.shape}")
    B, H, W, _ = t.shape
    if H < 2 or W < 2:
        raise ValueError(f"the detector needs at least 2 x 2 pixels to define its steps, got {H} x {W}")
    t00 = t[:, 0, 0]
    u = (t[:, 0, W - 1] - t00) / (W - 1)
    v = (t[:, H - 1, 0] - t00) / (H - 1)
    d = t00 + (W - 1) / 2 * u + (H - 1) / 2 * v
    if check:
        size = np.linalg.norm(t[:, H - 1, W - 1] - t00, axis=-1).max()
        r, c = H // 2, W // 2
        for got, want in ((t[:, H - 1, W - 1], t00 + (W - 1) * u + (H - 1) * v), (t[:, r, c], t00 + c * u + r * v)):
            if np.abs(got - want).max() > 1e-6 * max(size, 1.0):
                raise ValueError("targets are not a regular planar pixel grid: no cone_vec detector describes them")
    return np.concatenate([frame.points(s), frame.points(d), frame.vectors(u), frame.vectors(v)], axis=1)


def image_from_projection(proj):
    """ASTRA's projection data ``(rows, views, cols)`` as images ``(views, 1, rows, cols)`` (a view, no copy; numpy
    arrays and torch tensors alike)."""
    if hasattr(proj, "permute"):
        return proj.permute(1, 0, 2).unsqueeze(1)
    return np.asarray(proj).transpose(1, 0, 2)[:, None]
