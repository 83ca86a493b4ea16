"""Plausibility warnings for registered views whose similarity looks fine: what a user cannot see from the
similarity alone. A view that did not fail gets ``status = "warning"`` and the reasons when its pose moved the
CT further from the initial pose than the prior allows (``Checks.max_move_mm``), or when the CT left
most of the detector's field (less than ``min_field_fraction`` of the share of the CT that projected onto it at
the start). :func:`flag_blank` warns of the views whose X-ray shows no structure (``Checks.min_structure``):
they missed the patient, and no stage searches them again (:func:`blank_views`)."""

from __future__ import annotations

import torch

__all__ = ["blank_views", "field_fraction", "flag_blank", "warn_implausible"]


def _ct_grid(shape, affine, n: int = 5) -> torch.Tensor:
    """``(n³, 3)`` world points (mm) on a regular grid spanning the CT's voxel box."""
    affine = torch.as_tensor(affine, dtype=torch.float64).cpu()
    axes = [torch.linspace(-0.5, s - 0.5, n, dtype=torch.float64) for s in shape]
    idx = torch.stack(torch.meshgrid(*axes, indexing="ij"), -1).reshape(-1, 3)
    return idx @ affine[:3, :3].T + affine[:3, 3]


def field_fraction(T: torch.Tensor, shape, affine, detector) -> torch.Tensor:
    """The share of the CT (a 5³ grid over its box) that projects onto the detector, in front of the source.

    Args:
        T: ``(..., 4, 4)`` ``T_world_from_cam`` (mm). shape: the CT's ``(X, Y, Z)``; affine: ``(4, 4)`` voxel →
            world (mm); detector: a ``warp_drr.Detector``.

    Returns:
        ``(...)`` float64 fractions in [0, 1].
    """
    p = _ct_grid(tuple(shape), affine)
    T = T.double().cpu()
    R, s = T[..., :3, :3], T[..., :3, 3]
    cam = torch.einsum("...ji,...pj->...pi", R, p - s[..., None, :])  # Rᵀ (p − s)
    K = detector.K.double().cpu()
    z = cam[..., 2]
    uvw = cam @ K.T
    uv = uvw[..., :2] / uvw[..., 2:].clamp_min(1e-9)
    inside = (
        (z > 1e-6)
        & (uv[..., 0] >= -0.5)
        & (uv[..., 0] <= detector.width - 0.5)
        & (uv[..., 1] >= -0.5)
        & (uv[..., 1] <= detector.height - 0.5)
    )
    return inside.double().mean(-1)


def _moved_mm(T0: torch.Tensor, T1: torch.Tensor, points: torch.Tensor) -> torch.Tensor:
    """``(...)`` mean distance (mm) by which the change from pose ``T0`` to ``T1`` moves ``points`` ``(P, 3)``
    in the camera frame (the mTRE between the two poses)."""
    from ..metrics import mtre_3d

    return mtre_3d(T0.double().cpu(), T1.double().cpu(), points.double().cpu())


def warn_implausible(status, reasons, T_initial, T_end, shape, affine, detector, checks) -> None:
    """Turn ``"ok"`` views into ``"warning"`` (in place) with their reasons: ``status`` / ``reasons`` per group,
    per view; ``T_initial``, ``T_end`` ``(G, N, 4, 4)`` (mm); the CT's ``shape`` and ``affine``; ``checks`` a
    :class:`~.config.Checks` (``max_move_mm``, ``min_field_fraction``; 0 turns a check off)."""
    from ..metrics import box_points

    moved = _moved_mm(T_initial, T_end, box_points(tuple(shape), affine))
    f0 = field_fraction(T_initial, shape, affine, detector)
    f1 = field_fraction(T_end, shape, affine, detector)
    for g, row in enumerate(status):
        for i, st in enumerate(row):
            if st != "ok":
                continue
            why = []
            m = float(moved[g, i])
            if checks.max_move_mm and m > checks.max_move_mm:
                why.append(
                    f"the pose moved the CT {m:.0f} mm from the initial pose (more than max_move_mm = "
                    f"{checks.max_move_mm:g}): the similarity may have found another structure"
                )
            a, b = float(f0[g, i]), float(f1[g, i])
            if checks.min_field_fraction and b < checks.min_field_fraction * a:
                why.append(
                    f"the CT left most of the field: {100 * b:.0f} % of it projects onto the detector, "
                    f"{100 * a:.0f} % did at the start"
                )
            if why:
                row[i] = "warning"
                reasons[g][i] = "; ".join(why)


def blank_views(problem, checks) -> torch.Tensor:
    """``(G, N)`` bool on the CPU: the views of ``problem`` (a :class:`~.problem.RegistrationProblem`) whose
    X-ray shows no structure, below ``checks.min_structure`` (none when it is 0)."""
    return problem.structure() < checks.min_structure


def flag_blank(res, problem, checks) -> None:
    """Record each view's structure share (``res.structure``) and, with ``checks.min_structure``, turn the
    views that show no structure and did not fail into ``"warning"``s whose reason includes ``"no structure"``
    (in place): nothing in them can be registered, whatever their similarity."""
    blank = blank_views(problem, checks)
    res.structure = share = problem.structure()
    for g, i in blank.nonzero().tolist():
        if res.status[g][i] == "failed":
            continue
        why = (
            f"no structure: the X-ray keeps {float(share[g, i]):.2f} of its variance over cells of 1/16 of "
            f"its side, below checks.min_structure = {checks.min_structure:g} (noise keeps little, anatomy "
            f"nearly all); it may have missed the patient (no later stage ran for it)"
        )
        res.status[g][i] = "warning"
        res.reasons[g][i] = f"{res.reasons[g][i]}; {why}" if res.reasons[g][i] else why
