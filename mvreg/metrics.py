"""Pose-error metrics (mm, degrees) between true and estimated camera poses ``T_world_from_cam``.

Named as ``method.md`` §5 asks: **3D mTRE** (landmarks moved by both poses, mm) is the headline here; the
reprojection error on the detector (mRPE, mm) is the quantity the paper's "mTRE" scales by 0.194.
"""

from __future__ import annotations

import math

import torch

from . import se3

__all__ = [
    "box_points",
    "mtre_3d",
    "project_points",
    "reprojection_error_mm",
    "rotation_error_deg",
    "translation_error_mm",
]


def _points(points: torch.Tensor, like: torch.Tensor) -> torch.Tensor:
    points = torch.as_tensor(points)
    if points.ndim != 2 or points.shape[-1] != 3 or points.shape[0] == 0:
        raise ValueError(f"points must be (P, 3) world mm with P >= 1, got {tuple(points.shape)}")
    return points.to(dtype=like.dtype, device=like.device)


def mtre_3d(T: torch.Tensor, T_hat: torch.Tensor, points: torch.Tensor) -> torch.Tensor:
    """3D mean target registration error (mm).

    A pose places the world (CT) points in the camera frame; the error of a point is the distance between
    where the true and the estimated pose put it, ``‖T⁻¹ p − T̂⁻¹ p‖`` (equal to ``‖p − T T̂⁻¹ p‖``).

    Args:
        T, T_hat: ``(..., 4, 4)`` true and estimated ``T_world_from_cam`` (mm).
        points: ``(P, 3)`` world points (mm), e.g. landmarks.

    Returns:
        ``(...)`` mean over the points, mm.
    """
    p = _points(points, T)
    a = se3.transform_points(se3.inverse(T), p)
    b = se3.transform_points(se3.inverse(T_hat), p)
    return (a - b).norm(dim=-1).mean(-1)


def rotation_error_deg(T: torch.Tensor, T_hat: torch.Tensor) -> torch.Tensor:
    """Geodesic angle between the rotations (degrees), ``(...)``."""
    return se3.geodesic_rotation(T, T_hat) * (180.0 / math.pi)


def translation_error_mm(T: torch.Tensor, T_hat: torch.Tensor) -> torch.Tensor:
    """Distance between the true and estimated source positions ``‖t − t̂‖`` (mm), ``(...)``."""
    return (T[..., :3, 3] - T_hat[..., :3, 3]).norm(dim=-1)


def project_points(T: torch.Tensor, K: torch.Tensor, points: torch.Tensor) -> torch.Tensor:
    """Pixel coordinates ``(..., P, 2)`` (u = column, v = row) of world points ``(P, 3)`` seen by poses
    ``T (..., 4, 4)`` through intrinsics ``K (3, 3)`` (pixels; docs/conventions.md)."""
    p = _points(points, T)
    cam = se3.transform_points(se3.inverse(T), p)
    uvw = cam @ K.to(T).transpose(-1, -2)
    return uvw[..., :2] / uvw[..., 2:3]


def reprojection_error_mm(
    T: torch.Tensor, T_hat: torch.Tensor, points: torch.Tensor, K: torch.Tensor, spacing: tuple[float, float]
) -> torch.Tensor:
    """Mean reprojection error on the detector (mm): pixel distances scaled by ``spacing = (row, col)`` mm.

    Returns:
        ``(...)`` mean over the points, mm.
    """
    du = project_points(T, K, points) - project_points(T_hat, K, points)
    row_mm, col_mm = (float(s) for s in spacing)
    return torch.sqrt((du[..., 0] * col_mm) ** 2 + (du[..., 1] * row_mm) ** 2).mean(-1)


def box_points(shape, affine: torch.Tensor) -> torch.Tensor:
    """The 8 corners (world mm, ``(8, 3)`` float64) of the central half of a volume's index box: the default
    mTRE targets for a CT without landmarks."""
    affine = torch.as_tensor(affine, dtype=torch.float64)
    c = torch.tensor([(n - 1) / 2 for n in shape], dtype=torch.float64)
    half = torch.tensor([n / 4 for n in shape], dtype=torch.float64)
    signs = torch.tensor(
        [[sx, sy, sz] for sx in (-1, 1) for sy in (-1, 1) for sz in (-1, 1)], dtype=torch.float64
    )
    idx = c + signs * half
    return idx @ affine[:3, :3].T + affine[:3, 3]
