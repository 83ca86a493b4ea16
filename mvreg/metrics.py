"""Pose-error metrics (mm, degrees) between true and estimated camera poses ``T_world_from_cam``.

Named as ``method.md`` §5 asks: **3D mTRE** (landmarks moved by both poses, mm) is the headline here; the
reprojection error on the detector (mRPE, mm) is the quantity the paper's "mTRE" scales by 0.194.

The paper-compatible figure: the paper's formula multiplies a reprojection error by a "pixel spacing factor"
λ = 0.194, and DiffPose's evaluator applies that factor to an error already in mm (its maintainers acknowledged
this), so the published numbers are very likely ``mRPE (mm) × 0.194``. :func:`paper_compatible_mtre` computes
exactly that, **labelled as such**, only so results can be set beside the published tables; it is not a
distance. SMRSR (sub-millimetre registration success rate) is the percentage of images under 1 mm of a named
metric (:func:`smrsr`).
"""

from __future__ import annotations

import math

import torch

from . import se3

__all__ = [
    "PAPER_SPACING_FACTOR",
    "box_points",
    "mtre_3d",
    "paper_compatible_mtre",
    "pose_errors",
    "project_points",
    "reprojection_error_mm",
    "rotation_error_deg",
    "smrsr",
    "summarize",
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


#: The paper's "pixel spacing factor" λ (DeepFluoro's 0.194 mm pixels), applied to an error already in mm.
PAPER_SPACING_FACTOR = 0.194


def paper_compatible_mtre(mrpe_mm, factor: float = PAPER_SPACING_FACTOR):
    """The paper- (and DiffPose-) compatible "mTRE": the mean reprojection error in mm × 0.194 (module docstring).
    Not a distance; report it only beside the published tables, labelled so."""
    return mrpe_mm * factor


def smrsr(errors_mm, threshold_mm: float = 1.0) -> float:
    """Sub-millimetre registration success rate: the percentage (0–100) of ``errors_mm`` (one per image)
    strictly below ``threshold_mm``; NaN for no images."""
    e = torch.as_tensor(errors_mm, dtype=torch.float64).reshape(-1)
    if e.numel() == 0:
        return float("nan")
    return float((e < threshold_mm).double().mean() * 100.0)


def summarize(values) -> dict[str, float]:
    """``{"n", "mean", "std", "median", "min", "max"}`` of a 1-D collection (population std, as ``numpy.std``;
    NaN entries for an empty one)."""
    v = torch.as_tensor(values, dtype=torch.float64).reshape(-1)
    if v.numel() == 0:
        nan = float("nan")
        return {"n": 0, "mean": nan, "std": nan, "median": nan, "min": nan, "max": nan}
    return {
        "n": int(v.numel()),
        "mean": float(v.mean()),
        "std": float(v.std(unbiased=False)),
        "median": float(torch.quantile(v, 0.5)),  # the mean of the middle two for an even count
        "min": float(v.min()),
        "max": float(v.max()),
    }


def pose_errors(T: torch.Tensor, T_hat: torch.Tensor, points: torch.Tensor, K: torch.Tensor, spacing) -> dict:
    """All per-view errors between true and estimated poses ``(..., 4, 4)`` for world points ``(P, 3)`` mm seen
    through intrinsics ``K (3, 3)`` with pixel ``spacing = (row, col)`` mm.

    Returns:
        ``{"mtre_3d_mm", "mrpe_mm", "paper_mtre", "rot_deg", "trans_mm"}``, each a ``(...)`` float64 tensor;
        ``paper_mtre`` is :func:`paper_compatible_mtre` of ``mrpe_mm`` (mRPE × 0.194, labelled as such).
    """
    T = torch.as_tensor(T, dtype=torch.float64)
    T_hat = torch.as_tensor(T_hat, dtype=torch.float64).to(T.device)
    mrpe = reprojection_error_mm(T, T_hat, points, K, spacing)
    return {
        "mtre_3d_mm": mtre_3d(T, T_hat, points),
        "mrpe_mm": mrpe,
        "paper_mtre": paper_compatible_mtre(mrpe),
        "rot_deg": rotation_error_deg(T, T_hat),
        "trans_mm": translation_error_mm(T, T_hat),
    }
