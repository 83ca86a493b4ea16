"""DiffDRR 0.6 interop: its geometry and poses as warp_drr's ``(volume, affine, Detector, T_world_from_cam)`` and
back, so that both render the same image of the same pose (docs/conventions.md, "Moving over from DiffDRR").

DiffDRR's conventions, as this module reads them:

- **World**: the subject's ``density.affine`` (torchio's RAS+ mm; ``diffdrr.data.read(center_volume=True)``
  moves the volume centre to the origin, so that frame is the CT's own only up to that shift). warp_drr renders
  in exactly the frame of the affine it is given: pass DiffDRR's affine to render in DiffDRR's world.
- **Pose**: a ``RigidTransform`` ``E`` (4 × 4, column vectors) from ``rotation`` in one of DiffDRR's
  parameterisations and ``translation`` (mm) as ``diffdrr.pose.convert`` builds it: ``E = [[R, R · t], [0, 1]]``
  — DiffDRR's ``translation`` is expressed in the rotated axes (:func:`diffdrr_pose_matrix`). DiffDRR's
  detector applies ``reorient`` (the subject's ``orientation``: ``"AP"`` a rotation, ``"PA"`` a reflection, or
  none) before the pose: the source and detector points of its camera frame go to world by ``E · reorient``.
- **Pixels**: with ``reverse_x_axis=True`` (DiffDRR's default) pixel ``(row, col)`` of its ``(B, C, H, W)``
  image lies at camera ``((W/2 − col − ½)·delx, (H/2 − row − ½)·dely, sdd)`` — warp_drr's camera turned a half
  turn about ``z`` (``diag(−1, −1, 1)``, a proper rotation), so images match pixel for pixel, no flip:

      T_world_from_cam = E · reorient · diag(−1, −1, 1, 1)

  ``reorient = "PA"`` makes ``T_world_from_cam`` a reflection, which warp_drr refuses: render DiffDRR's PA
  subjects by reflecting the *volume* instead (not provided here). ``reverse_x_axis=False`` and non-zero
  principal-point offsets ``x0, y0`` are refused for the same reason: their pixel grids are not reproduced.

Conversions take and return float64 torch tensors; batch dimensions are kept.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch

from .camera import Detector

__all__ = [
    "CAM_DIFFDRR_FROM_WARP",
    "REORIENT",
    "DiffDRRGeometry",
    "detector_from_diffdrr",
    "diffdrr_detector_kwargs",
    "diffdrr_from_warp_pose",
    "diffdrr_pose_matrix",
    "diffdrr_rotation_matrix",
    "diffdrr_translation",
    "from_diffdrr",
    "warp_pose_from_diffdrr",
]

_F64 = torch.float64

#: DiffDRR's ``reorient`` per subject ``orientation`` (``diffdrr.data.read``): 4 × 4, applied before the pose.
REORIENT = {
    "AP": torch.tensor([[1, 0, 0, 0], [0, 0, -1, 0], [0, 1, 0, 0], [0, 0, 0, 1]], dtype=_F64),
    "PA": torch.tensor([[1, 0, 0, 0], [0, 0, 1, 0], [0, 1, 0, 0], [0, 0, 0, 1]], dtype=_F64),
    None: torch.eye(4, dtype=_F64),
}

#: DiffDRR's camera (``reverse_x_axis=True``) from warp_drr's: the half turn about the camera z axis.
CAM_DIFFDRR_FROM_WARP = torch.diag(torch.tensor([-1.0, -1.0, 1.0, 1.0], dtype=_F64))


def _reorient(reorient) -> torch.Tensor:
    if reorient is None or isinstance(reorient, str):
        key = reorient.upper() if isinstance(reorient, str) else None
        if key not in REORIENT:
            raise ValueError(f"orientation must be 'AP', 'PA' or None, got {reorient!r}")
        return REORIENT[key]
    R = torch.as_tensor(getattr(reorient, "matrix", reorient), dtype=_F64).reshape(-1, 4, 4)[0]
    if not torch.allclose(R[3], torch.tensor([0.0, 0.0, 0.0, 1.0], dtype=_F64)):
        raise ValueError(f"reorient must be a 4 x 4 affine, got {R.tolist()}")
    return R


def _axis_rotation(axis: str, angle: torch.Tensor) -> torch.Tensor:
    c, s = torch.cos(angle), torch.sin(angle)
    o, z = torch.ones_like(angle), torch.zeros_like(angle)
    rows = {
        "X": ((o, z, z), (z, c, -s), (z, s, c)),
        "Y": ((c, z, s), (z, o, z), (-s, z, c)),
        "Z": ((c, -s, z), (s, c, z), (z, z, o)),
    }[axis]
    return torch.stack([torch.stack(r, -1) for r in rows], -2)


def diffdrr_rotation_matrix(
    rotation, parameterization: str, convention: str | None = None, *, degrees: bool = False
) -> torch.Tensor:
    """DiffDRR's rotation parameterisations → rotation matrices ``(..., 3, 3)`` (column vectors), float64.

    Args:
        rotation: ``(..., 3)`` for ``"axis_angle"`` (rotation vector, rad) and ``"euler_angles"`` (rad, applied
            as ``R = R_{c0}(a0) · R_{c1}(a1) · R_{c2}(a2)`` for ``convention = "c0c1c2"``, e.g. ``"ZXY"``);
            ``(..., 4)`` for ``"quaternion"`` (``w, x, y, z``, normalised here); ``(..., 3, 3)`` for ``"matrix"``.
        parameterization: one of the above (DiffDRR's names).
        convention: the Euler axes, three of ``X``, ``Y``, ``Z`` (only with ``"euler_angles"``).
        degrees: Euler angles in degrees instead of radians (DiffDRR's ``degrees=True``).
    """
    r = torch.as_tensor(rotation, dtype=_F64)
    if parameterization == "matrix":
        if r.shape[-2:] != (3, 3):
            raise ValueError(f"a 'matrix' rotation must be (..., 3, 3), got {tuple(r.shape)}")
        return r
    if parameterization == "axis_angle":
        if r.shape[-1] != 3:
            raise ValueError(f"an 'axis_angle' rotation must be (..., 3), got {tuple(r.shape)}")
        theta = r.norm(dim=-1, keepdim=True)
        k = r / theta.clamp_min(1e-300)
        K = torch.zeros(*r.shape[:-1], 3, 3, dtype=_F64)
        K[..., 0, 1], K[..., 0, 2], K[..., 1, 2] = -k[..., 2], k[..., 1], -k[..., 0]
        K = K - K.transpose(-1, -2)
        t = theta[..., None]
        return torch.eye(3, dtype=_F64) + torch.sin(t) * K + (1 - torch.cos(t)) * (K @ K)
    if parameterization == "euler_angles":
        if (
            convention is None
            or len(convention) != 3
            or set(convention) - set("XYZ")
            or convention[1] in (convention[0], convention[2])
        ):
            raise ValueError(
                f"'euler_angles' needs a convention of three axes from X, Y, Z (the middle one differing from "
                f"its neighbours, e.g. 'ZXY'), got {convention!r}"
            )
        if r.shape[-1] != 3:
            raise ValueError(f"an 'euler_angles' rotation must be (..., 3), got {tuple(r.shape)}")
        if degrees:
            r = r * (math.pi / 180.0)
        out = _axis_rotation(convention[0], r[..., 0])
        for i in (1, 2):
            out = out @ _axis_rotation(convention[i], r[..., i])
        return out
    if parameterization == "quaternion":
        if r.shape[-1] != 4:
            raise ValueError(f"a 'quaternion' rotation must be (..., 4) as w, x, y, z, got {tuple(r.shape)}")
        w, x, y, z = (r / r.norm(dim=-1, keepdim=True)).unbind(-1)
        rows = (
            (1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)),
            (2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)),
            (2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)),
        )
        return torch.stack([torch.stack(row, -1) for row in rows], -2)
    raise ValueError(
        f"unsupported DiffDRR parameterization {parameterization!r}; use 'axis_angle', 'euler_angles', "
        "'quaternion' or 'matrix' (or pass DiffDRR's RigidTransform matrix to warp_pose_from_diffdrr)"
    )


def diffdrr_pose_matrix(
    rotation, translation, parameterization: str, convention: str | None = None, *, degrees: bool = False
) -> torch.Tensor:
    """DiffDRR's pose ``E = [[R, R · t], [0, 1]]`` ``(B, 4, 4)`` float64 from ``rotation`` (see
    :func:`diffdrr_rotation_matrix`) and ``translation`` ``t`` ``(B, 3)`` mm — the matrix of the
    ``RigidTransform`` that ``DRR.forward(rotation, translation, parameterization=..., convention=...)``
    renders (for ``"matrix"``, ``rotation`` is the whole ``(B, 4, 4)`` pose and ``translation`` is ignored, as
    in DiffDRR)."""
    if parameterization == "matrix":
        E = torch.as_tensor(rotation, dtype=_F64)
        if E.shape[-2:] != (4, 4):
            raise ValueError(f"a 'matrix' pose must be (B, 4, 4), got {tuple(E.shape)}")
        return E.reshape(-1, 4, 4)
    R = diffdrr_rotation_matrix(rotation, parameterization, convention, degrees=degrees).reshape(-1, 3, 3)
    t = torch.as_tensor(translation, dtype=_F64).reshape(-1, 3)
    if t.shape[0] != R.shape[0]:
        raise ValueError(f"{R.shape[0]} rotation(s) but {t.shape[0]} translation(s)")
    E = torch.zeros(R.shape[0], 4, 4, dtype=_F64)
    E[:, :3, :3], E[:, :3, 3], E[:, 3, 3] = R, (R @ t[..., None])[..., 0], 1.0
    return E


def diffdrr_translation(E) -> torch.Tensor:
    """DiffDRR's ``translation`` ``(B, 3)`` mm of a pose matrix ``E`` ``(B, 4, 4)``: ``Rᵀ · E[:3, 3]`` (what
    ``RigidTransform.convert`` returns, the inverse of :func:`diffdrr_pose_matrix`'s ``R · t``)."""
    E = torch.as_tensor(getattr(E, "matrix", E), dtype=_F64).reshape(-1, 4, 4)
    return (E[:, :3, :3].transpose(-1, -2) @ E[:, :3, 3:])[..., 0]


def warp_pose_from_diffdrr(E, reorient="AP") -> torch.Tensor:
    """warp_drr's ``T_world_from_cam`` ``(B, 4, 4)`` (world = DiffDRR's) for DiffDRR pose matrices ``E``
    ``(B, 4, 4)`` (or a ``RigidTransform``) and the subject's ``reorient`` (``"AP"``, ``"PA"``, ``None`` or its
    4 × 4): ``E · reorient · diag(−1, −1, 1, 1)``. Raises ``ValueError`` when the result is not a proper rigid
    transform (DiffDRR's ``"PA"`` reflection)."""
    E = torch.as_tensor(getattr(E, "matrix", E), dtype=_F64)
    T = E.reshape(-1, 4, 4) @ _reorient(reorient) @ CAM_DIFFDRR_FROM_WARP
    det = torch.linalg.det(T[:, :3, :3])
    if not torch.allclose(det, torch.ones_like(det), atol=1e-6):
        raise ValueError(
            "DiffDRR's pose with this reorient is a reflection (det "
            f"{det.tolist()}), which warp_drr does not render; DiffDRR's 'PA' orientation is one"
        )
    return T


def diffdrr_from_warp_pose(T_world_from_cam, reorient="AP") -> torch.Tensor:
    """The inverse of :func:`warp_pose_from_diffdrr`: DiffDRR's ``E`` ``(B, 4, 4)`` (for ``RigidTransform(E)``)
    rendering warp_drr's pose ``T_world_from_cam`` ``(B, 4, 4)`` with the subject's ``reorient``."""
    T = torch.as_tensor(T_world_from_cam, dtype=_F64).reshape(-1, 4, 4)
    return T @ CAM_DIFFDRR_FROM_WARP @ torch.linalg.inv(_reorient(reorient))


def detector_from_diffdrr(sdd, height, width, delx, dely, x0=0.0, y0=0.0, reverse_x_axis=True) -> Detector:
    """warp_drr's :class:`~warp_drr.Detector` for DiffDRR's ``DRR(sdd, height, delx, width, dely, x0, y0,
    reverse_x_axis)`` (mm, pixels); ``dely`` is the row pitch, ``delx`` the column pitch. Raises ``ValueError``
    for ``reverse_x_axis=False`` or non-zero ``x0, y0`` (module docstring)."""
    if not reverse_x_axis:
        raise ValueError("only DiffDRR's default reverse_x_axis=True maps onto warp_drr's pixel grid")
    if float(x0) != 0.0 or float(y0) != 0.0:
        raise ValueError(f"DiffDRR principal-point offsets x0, y0 must be 0 here, got ({x0}, {y0})")
    return Detector(int(height), int(width), float(sdd), float(dely), float(delx))


def diffdrr_detector_kwargs(detector: Detector) -> dict:
    """Keyword arguments for ``diffdrr.drr.DRR(subject, **kwargs)`` reproducing a centred warp_drr detector
    (``sdd``, ``height``, ``width``, ``delx``, ``dely`` mm / pixels, ``x0 = y0 = 0``, ``reverse_x_axis=True``)."""
    if not (
        math.isclose(detector.cx, (detector.width - 1) / 2) and math.isclose(detector.cy, (detector.height - 1) / 2)
    ):
        raise ValueError(f"only a centred principal point maps onto DiffDRR here, got ({detector.cx}, {detector.cy})")
    return {
        "sdd": detector.sdd,
        "height": detector.height,
        "width": detector.width,
        "delx": detector.col_spacing,
        "dely": detector.row_spacing,
        "x0": 0.0,
        "y0": 0.0,
        "reverse_x_axis": True,
    }


@dataclass
class DiffDRRGeometry:
    """What :func:`from_diffdrr` reads off a DiffDRR ``DRR``.

    Attributes:
        volume: ``(X, Y, Z)`` the density DiffDRR integrates (its units).
        affine: ``(4, 4)`` float64 voxel → DiffDRR's world (mm).
        detector: the matching :class:`~warp_drr.Detector`.
        reorient: ``(4, 4)`` float64, DiffDRR's ``reorient`` (for :func:`warp_pose_from_diffdrr`).
    """

    volume: torch.Tensor
    affine: torch.Tensor
    detector: Detector
    reorient: torch.Tensor

    def pose(self, E) -> torch.Tensor:
        """``T_world_from_cam`` ``(B, 4, 4)`` for DiffDRR pose matrices ``E`` (or a ``RigidTransform``)."""
        return warp_pose_from_diffdrr(E, self.reorient)


def from_diffdrr(drr) -> DiffDRRGeometry:
    """Read a DiffDRR 0.6 ``DRR`` module's volume, affine, detector and reorient (no DiffDRR import needed: its
    buffers ``density`` and ``_affine`` — the subject's volume affine, which DiffDRR renders in — and
    ``detector.{sdd, height, width, delx, dely, x0, y0, reverse_x_axis, reorient}`` are read). Render it in
    warp_drr with ``warp_drr.DRR(g.volume, g.affine, g.detector)`` at ``g.pose(E)``."""
    det = drr.detector
    volume = torch.as_tensor(drr.density).detach()
    if volume.ndim != 3:
        raise ValueError(f"DiffDRR's density must be a 3-D volume, got shape {tuple(volume.shape)}")
    affine = torch.as_tensor(drr._affine, dtype=_F64).reshape(4, 4)
    detector = detector_from_diffdrr(
        det.sdd, det.height, det.width, det.delx, det.dely, det.x0, det.y0, getattr(det, "reverse_x_axis", True)
    )
    return DiffDRRGeometry(volume.detach().cpu(), affine, detector, _reorient(det.reorient).clone())
