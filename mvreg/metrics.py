"""Pose-error metrics (mm, degrees) between true and estimated camera poses ``T_world_from_cam``.

Three landmark figures, each named for what it is:

- **3D mTRE** (:func:`mtre_3d`, mm): the landmarks moved by the true and the estimated pose — the headline.
- **mean projection distance** (:func:`reprojection_error_mm`, mm on the detector): the landmarks projected by
  both poses, pixel distances times the pixel spacing.
- **DiffPose evaluator (×0.194)** (:func:`diffpose_error`): the figure DiffPose's evaluator computes, from which
  the paper's and DiffPose's published "mTRE" come. It projects the landmarks to pixels with each pose, puts the
  pixels back on the detector plane *of that pose* and moves them to the world with it, so it mixes the 2D
  error with the motion of the detector plane itself; then it multiplies the mean distance (already mm) by
  DeepFluoro's pixel spacing 0.194. Not a distance: it is only for setting results beside the published tables.

SMRSR (sub-millimetre registration success rate, :func:`smrsr`) is the percentage of images under 1 of a named
figure; every table gives it for each figure, labelled.
"""

from __future__ import annotations

import math

import torch

from . import se3

__all__ = [
    "PAPER_SPACING_FACTOR",
    "box_points",
    "detector_points",
    "diffpose_error",
    "mtre_3d",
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
    """Mean projection distance on the detector (mm): the landmarks projected by both poses, pixel distances
    scaled by ``spacing = (row, col)`` mm (xvr's "mean projection distance").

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


#: DeepFluoro's pixel spacing (mm), by which DiffPose's evaluator multiplies a mean distance already in mm.
PAPER_SPACING_FACTOR = 0.194


def detector_points(T: torch.Tensor, points: torch.Tensor, detector) -> torch.Tensor:
    """World positions ``(..., P, 3)`` (mm) of the detector points where poses ``T (..., 4, 4)`` project world
    ``points (P, 3)``: project to pixels ``(u, v)``, un-project onto the detector plane ``x = sdd · K⁻¹ [u, v, 1]ᵀ``
    (camera mm, on ``z = sdd``), then ``T_world_from_cam · x`` — each pose carries its own detector plane."""
    K = detector.K.to(T)
    uv = project_points(T, K, points)
    ones = torch.ones_like(uv[..., :1])
    x = float(detector.sdd) * (torch.cat([uv, ones], -1) @ torch.linalg.inv(K).transpose(-1, -2))
    return se3.transform_points(T, x)


def diffpose_error(T_true: torch.Tensor, T_est: torch.Tensor, landmarks: torch.Tensor, detector, factor: float = PAPER_SPACING_FACTOR) -> torch.Tensor:
    """DiffPose's evaluator figure: ``factor × mean_p ‖D(T_true, p) − D(T_est, p)‖`` with ``D`` the
    :func:`detector_points` (module docstring).

    DiffPose un-projects with ``−f · K⁻¹`` because DeepFluoro's detector lies at ``z = −f``; ours lies at
    ``z = +sdd``, hence ``+sdd`` here. Its fixed frame changes (DiffDRR's flips and centring) are rigid maps of the
    world applied to both poses alike, so they do not change the distances (tested).

    Args:
        T_true, T_est: ``(..., 4, 4)`` ``T_world_from_cam`` (mm).
        landmarks: ``(P, 3)`` world mm.
        detector: a ``warp_drr.Detector`` (``K``, ``sdd``).
        factor: the evaluator's 0.194.

    Returns:
        ``(...)`` in "mm × 0.194" — not a distance.
    """
    a = detector_points(T_true, landmarks, detector)
    b = detector_points(T_est, landmarks, detector)
    return (a - b).norm(dim=-1).mean(-1) * factor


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


def pose_errors(T: torch.Tensor, T_hat: torch.Tensor, points: torch.Tensor, detector) -> dict:
    """All per-view errors between true and estimated poses ``(..., 4, 4)`` for world points ``(P, 3)`` mm seen
    by a ``warp_drr.Detector`` (intrinsics ``K``, pixel spacing, ``sdd``).

    Returns:
        ``{"mtre_3d_mm", "mrpe_mm", "diffpose_error", "rot_deg", "trans_mm"}``, each a ``(...)`` float64 tensor:
        3D mTRE (mm), mean projection distance on the detector (mm), DiffPose's evaluator figure (×0.194, not a
        distance), rotation (deg) and source-position (mm) errors.
    """
    T = torch.as_tensor(T, dtype=torch.float64)
    T_hat = torch.as_tensor(T_hat, dtype=torch.float64).to(T.device)
    return {
        "mtre_3d_mm": mtre_3d(T, T_hat, points),
        "mrpe_mm": reprojection_error_mm(T, T_hat, points, detector.K, (detector.row_spacing, detector.col_spacing)),
        "diffpose_error": diffpose_error(T, T_hat, points, detector),
        "rot_deg": rotation_error_deg(T, T_hat),
        "trans_mm": translation_error_mm(T, T_hat),
    }


#: A view whose true pose shows the body on less than this share of the detector is "out of the field":
#: evaluations report it apart (on the chest CT's temporal pairs of docs/results.md such views showed noise or a
#: sliver of the body's edge; 0.1 is the share below which no view there was registered).
IN_FIELD_COVERAGE = 0.1

def in_field(record: dict) -> bool:
    """Whether an evaluation record's view shows the patient on at least :data:`IN_FIELD_COVERAGE` of the
    detector at its true pose (``record["body_coverage"]``; a record without the measure counts as in the field)."""
    coverage = record.get("body_coverage")
    return (1.0 if coverage is None else coverage) >= IN_FIELD_COVERAGE


#: The body: voxels above this HU (air is −1000, lung about −850 to −500 only in part, soft tissue about 0).
BODY_HU = -500.0


def body_coverage(
    hu: torch.Tensor, affine: torch.Tensor, detector, T: torch.Tensor, *, size: int = 64, min_mm: float = 10.0
) -> torch.Tensor:
    """The share of the detector on which the patient shows: pixels whose ray crosses at least ``min_mm`` of
    body (voxels above :data:`BODY_HU`), at pose ``T``.

    A view whose true pose shows the body on a small share of the detector (the CT at its edge, or out of the
    field) cannot be registered from its image, whatever the method: evaluations report such views apart.

    Args:
        hu: ``(X, Y, Z)`` the CT (HU). affine: ``(4, 4)`` voxel → world (mm). detector: a ``warp_drr.Detector``.
        T: ``(..., 4, 4)`` ``T_world_from_cam`` (mm). size: the pixels per side it is measured at (the
            detector resized, same field). min_mm: path length through the body (mm) for a pixel to count.

    Returns:
        ``(...)`` float64 shares in [0, 1].
    """
    import warp_drr

    from .preprocess import resize_detector

    body = (hu > BODY_HU).float()
    det = resize_detector(detector, size, size)
    drr = warp_drr.DRR(body, affine.to(body.device), det, check=False)
    flat = T.reshape(-1, 4, 4)
    with torch.no_grad():
        length = torch.cat([drr(flat[s : s + 64].to(body.device).float()) for s in range(0, flat.shape[0], 64)])
    return (length[:, 0] >= min_mm).double().mean((-1, -2)).cpu().reshape(T.shape[:-2])
