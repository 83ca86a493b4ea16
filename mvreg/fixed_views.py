"""Fixed multi-view geometry (the paper's §3C): PA and LAT views related by a known rotation about the CT centre.

The paper writes ``T_LAT = T_trans · T_PA`` with ``T_trans`` a rotation by ``θ`` (π/2 for a lateral view) "about
an axis through the CT volume centre", but its matrix spells the centring translation loosely (its general form
lacks the ``1 − cos θ`` factors; it is right only at ``θ = ±π/2``). Derived properly, a rotation ``R`` about an
axis through the point ``c`` is *translate c to the origin, rotate, translate back*::

    T_trans = Tr(c) · [R, 0] · Tr(−c) = [[R, c − R c], [0, 1]]

(:func:`rotation_about_axis`), which fixes ``c`` and every point of the axis. All poses are
``T_world_from_cam`` (mm), so ``T_trans`` acts in the world (CT) frame: it swings the whole C-arm about the axis.

Shared patient pose
-------------------
For two fixed views the unknown is one patient pose (the C-arm pair is a rigid rig). In the sampling frames of
:mod:`mvreg.sampling` (isocentre frame ``iso`` at the CT centre)::

    T_world_from_cam_i = T_world_from_iso · Exp(ε) · T_iso_from_cam_ref_i,
    T_iso_from_cam_ref_i = T_iso_from_world · T_trans(θ_i) · T_world_from_iso · T_iso_from_cam_ref

(:func:`fixed_view_references`), one twist ``ε`` for every view. At ``ε = 0`` this is exactly the paper's
``T_LAT = T_trans · T_PA``; for ``ε ≠ 0`` both cameras move together, so their relative pose
``T_PA⁻¹ · T_LAT`` stays constant — which is what "fixed views" means (the literal ``T_trans · T_PA(ε)`` would
rotate about the CT centre's *world* position even after the patient moved, changing the rig). In the paper's
notation this is the §3B construction with ``ΔT_ε = T_trans``: the known inter-view transform enters through
the per-view references, and the twist between the views' perturbations is zero.
"""

from __future__ import annotations

import math

import torch

from . import se3

__all__ = [
    "SUPERIOR_AXIS",
    "fixed_view_references",
    "lat_from_pa",
    "paper_T_trans",
    "rotation_about_axis",
]

#: World direction of the patient's long axis (toward the head) in both RAS and LPS frames: the axis the C-arm
#: turns about to go from PA to LAT.
SUPERIOR_AXIS = (0.0, 0.0, 1.0)


def _unit(axis) -> torch.Tensor:
    a = torch.as_tensor(axis, dtype=torch.float64).reshape(-1)
    if a.shape != (3,) or not torch.isfinite(a).all():
        raise ValueError(f"axis must be 3 finite numbers, got {axis!r}")
    n = float(a.norm())
    if n < 1e-12:
        raise ValueError("axis must be a non-zero vector")
    return a / n


def rotation_about_axis(theta: float, axis=SUPERIOR_AXIS, center=(0.0, 0.0, 0.0)) -> torch.Tensor:
    """The rigid transform rotating by ``theta`` (rad, right-hand rule about ``axis``) about the line through
    ``center`` along ``axis``: ``Tr(c) · R · Tr(−c) = [[R, c − R c], [0, 1]]``.

    Args:
        theta: rotation angle, rad.
        axis: ``(3,)`` axis direction (normalised here), in the frame ``center`` is given in.
        center: ``(3,)`` a point of the axis, mm (e.g. the CT centre in world mm).

    Returns:
        ``(4, 4)`` float64 transform.
    """
    theta = float(theta)
    if not math.isfinite(theta):
        raise ValueError(f"theta must be finite, got {theta}")
    a = _unit(axis)
    c = torch.as_tensor(center, dtype=torch.float64).reshape(-1)
    if c.shape != (3,) or not torch.isfinite(c).all():
        raise ValueError(f"center must be 3 finite numbers (mm), got {center!r}")
    R = se3.so3_exp(a * theta)
    return se3.make_transform(R, c - R @ c)


def paper_T_trans(theta: float, x: float, y: float) -> torch.Tensor:
    """The paper's ``T_trans`` matrix written literally (rotation about z; ``x``, ``y`` the centre's coordinates):
    ``[[cos θ, −sin θ, 0, x + y sin θ], [sin θ, cos θ, 0, y − x sin θ], [0, 0, 1, 0], [0, 0, 0, 1]]``.

    It equals :func:`rotation_about_axis` ``(θ, z, (x, y, ·))`` only where ``cos θ = 0`` (e.g. the lateral
    ``θ = π/2``); kept to document and test the difference, never used for registration.
    """
    c, s = math.cos(theta), math.sin(theta)
    return torch.tensor(
        [[c, -s, 0.0, x + y * s], [s, c, 0.0, y - x * s], [0.0, 0.0, 1.0, 0.0], [0.0, 0.0, 0.0, 1.0]],
        dtype=torch.float64,
    )


def lat_from_pa(
    T_world_from_cam_pa: torch.Tensor, theta: float = math.pi / 2, axis=SUPERIOR_AXIS, center=(0.0, 0.0, 0.0)
) -> torch.Tensor:
    """``T_LAT = T_trans · T_PA``: the second fixed view from the first (``(..., 4, 4)`` mm → same shape).

    ``theta`` (rad) about ``axis`` (world) through ``center`` (world mm, the CT centre). With the source
    posterior of the patient and ``axis`` superior, ``θ = +π/2`` moves the source to the patient's right in a
    RAS world (left in LPS: the right-hand rule about +z turns −y into +x).
    """
    T = torch.as_tensor(T_world_from_cam_pa)
    return rotation_about_axis(theta, axis, center).to(T) @ T


def fixed_view_references(
    T_world_from_iso: torch.Tensor,
    T_iso_from_cam_ref: torch.Tensor,
    thetas=(0.0, math.pi / 2),
    *,
    axis=SUPERIOR_AXIS,
    center=None,
) -> torch.Tensor:
    """Per-view reference cameras of a fixed-view rig, in the isocentre frame.

    View ``i`` is the reference view turned by ``thetas[i]`` about ``axis`` (world) through ``center``
    (world mm; default the isocentre origin, which :func:`mvreg.sampling.pa_reference` puts at the CT centre)::

        T_iso_from_cam_ref_i = T_iso_from_world · T_trans(θ_i) · T_world_from_iso · T_iso_from_cam_ref

    so that ``T_world_from_iso · Exp(ε) · T_iso_from_cam_ref_i`` gives every view's pose for one shared patient
    twist ``ε`` (module docstring), and at ``ε = 0`` view ``i`` is ``T_trans(θ_i) · T_PA``.

    Args:
        T_world_from_iso: ``(4, 4)`` isocentre frame (mm).
        T_iso_from_cam_ref: ``(4, 4)`` reference (PA) camera in the isocentre frame.
        thetas: per-view angles, rad (default PA and LAT: ``(0, π/2)``).
        axis: world axis direction (default superior).
        center: world point of the axis, mm (default ``T_world_from_iso``'s origin).

    Returns:
        ``(N, 4, 4)`` float64 ``T_iso_from_cam_ref_i``.
    """
    A = torch.as_tensor(T_world_from_iso, dtype=torch.float64).cpu()
    B = torch.as_tensor(T_iso_from_cam_ref, dtype=torch.float64).cpu()
    se3.check_transform(A, "T_world_from_iso")
    se3.check_transform(B, "T_iso_from_cam_ref")
    thetas = [float(t) for t in thetas]
    if not thetas:
        raise ValueError("thetas must hold at least one angle")
    c = A[:3, 3] if center is None else torch.as_tensor(center, dtype=torch.float64)
    A_inv = se3.inverse(A)
    return torch.stack([A_inv @ rotation_about_axis(t, axis, c) @ A @ B for t in thetas])
