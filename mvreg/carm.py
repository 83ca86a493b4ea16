"""Initial poses from a C-arm's positioner angles and distances (DICOM X-ray tags), so that registration can start
without a regressor.

Convention (the DICOM X-ray positioner's, stated in the patient's LPS+ frame: ``x`` toward the patient's left,
``y`` posterior, ``z`` superior):

- **Primary angle** α (Positioner Primary Angle, 0018,1510, degrees): rotation of the beam about the patient's
  long axis, RAO negative, LAO positive. **Secondary angle** β (Positioner Secondary Angle, 0018,1511, degrees):
  tilt toward the head, caudal negative, cranial positive.
- The beam direction (source → detector) is ``d = (sin α cos β, −cos α cos β, sin β)``: at α = β = 0 the source is
  posterior and the detector anterior (the frontal view of a supine patient), LAO 90 puts the detector at the
  patient's left, CRA 90 above the head. As a rotation: ``R_carm = R_z(α) · R_x(−β)`` about the isocentre.
- **Distances**: Distance Source to Patient (0018,1111) is the source–isocentre distance ``sod`` (mm); Distance
  Source to Detector (0018,1110) the ``sdd`` of the detector. The isocentre itself is not in the tags: by default
  the CT's centre.
- **Camera** (warp_drr's pinhole frame, docs/conventions.md): ``z = d``; at α = β = 0 image rows run toward the
  patient's feet (``y = −z_LPS``) and columns toward the patient's right (``x = −x_LPS``), as a camera at the source
  sees the patient's back; the C-arm rotation turns this frame with it. An image displayed the radiological way
  (frontal view, the patient's right on the image's left) is the column mirror of that view: flip its columns
  before registering (``image[..., ::-1]``).

``T_world_from_cam = [[R_carm · R_cam0, iso − sod · d], [0, 1]]`` in LPS, converted to a RAS+ world by
``diag(−1, −1, 1, 1)`` (CTs read by :func:`mvreg.data.load_ct` are RAS+). These are starting poses: table
motion, patient position and the C-arm's mechanical sag are not modelled, and registration refines the rest.
"""

from __future__ import annotations

import math
from pathlib import Path

import torch

__all__ = ["carm_from_dicom", "pose_from_carm"]

_F64 = torch.float64
# Camera axes at α = β = 0 in LPS, as columns x, y, z: x → patient right, y → feet, z → anterior (a rotation)
_R_CAM0 = torch.tensor([[-1.0, 0.0, 0.0], [0.0, 0.0, -1.0], [0.0, -1.0, 0.0]], dtype=_F64)
_RAS_FROM_LPS = torch.diag(torch.tensor([-1.0, -1.0, 1.0, 1.0], dtype=_F64))


def _rx(a: float) -> torch.Tensor:
    c, s = math.cos(a), math.sin(a)
    return torch.tensor([[1.0, 0.0, 0.0], [0.0, c, -s], [0.0, s, c]], dtype=_F64)


def _rz(a: float) -> torch.Tensor:
    c, s = math.cos(a), math.sin(a)
    return torch.tensor([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]], dtype=_F64)


def pose_from_carm(
    primary_deg: float, secondary_deg: float, sod_mm: float, isocenter_mm, *, world: str = "RAS"
) -> torch.Tensor:
    """The camera pose of a C-arm view (module docstring) → ``T_world_from_cam`` ``(4, 4)`` float64 (mm).

    Args:
        primary_deg: positioner primary angle, degrees (LAO positive).
        secondary_deg: positioner secondary angle, degrees (cranial positive).
        sod_mm: source–isocentre distance, mm (> 0).
        isocenter_mm: ``(3,)`` the isocentre in the CT's world (mm), e.g. the CT centre.
        world: ``"RAS"`` or ``"LPS"``, the CT's world axes.
    """
    for name, v in (("primary angle", primary_deg), ("secondary angle", secondary_deg)):
        if not math.isfinite(float(v)):
            raise ValueError(f"the C-arm {name} must be finite, got {v!r}")
    if not (math.isfinite(float(sod_mm)) and float(sod_mm) > 0):
        raise ValueError(f"the source-isocentre distance must be positive (mm), got {sod_mm!r}")
    if world not in ("RAS", "LPS"):
        raise ValueError(f"world must be 'RAS' or 'LPS', got {world!r}")
    iso = torch.as_tensor(isocenter_mm, dtype=_F64).reshape(3)
    R_carm = _rz(math.radians(float(primary_deg))) @ _rx(-math.radians(float(secondary_deg)))
    R = R_carm @ _R_CAM0
    T = torch.eye(4, dtype=_F64)
    iso_lps = iso if world == "LPS" else _RAS_FROM_LPS[:3, :3] @ iso
    T[:3, :3] = R
    T[:3, 3] = iso_lps - float(sod_mm) * R[:, 2]
    return T if world == "LPS" else _RAS_FROM_LPS @ T


def carm_from_dicom(path) -> dict:
    """Read a DICOM X-ray's C-arm geometry (pydicom) → ``{"primary_deg", "secondary_deg", "sod_mm", "sdd_mm"}``.

    Raises:
        ImportError: pydicom is not installed. FileNotFoundError: no such file.
        ValueError: unreadable, or a needed tag is missing (named), or a value is not a finite number.
    """
    try:
        import pydicom
    except ImportError:
        raise ImportError("reading DICOM needs pydicom (pip install pydicom)") from None
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"DICOM file not found: {path}")
    try:
        ds = pydicom.dcmread(str(path), stop_before_pixels=True)
    except Exception as exc:
        raise ValueError(f"could not read DICOM {path}: {exc}") from exc
    tags = {
        "primary_deg": "PositionerPrimaryAngle",
        "secondary_deg": "PositionerSecondaryAngle",
        "sod_mm": "DistanceSourceToPatient",
        "sdd_mm": "DistanceSourceToDetector",
    }
    missing = [kw for kw in tags.values() if kw not in ds]
    if missing:
        raise ValueError(
            f"{path}: an initial pose from DICOM needs the C-arm tags {', '.join(missing)}; give initial poses "
            "another way (--init-poses, --checkpoint)"
        )
    out = {}
    for key, kw in tags.items():
        try:
            out[key] = float(ds.data_element(kw).value)
        except (TypeError, ValueError):
            raise ValueError(f"{path}: {kw} is not a number: {ds.data_element(kw).value!r}") from None
        if not math.isfinite(out[key]):
            raise ValueError(f"{path}: {kw} is not finite")
    if out["sod_mm"] >= out["sdd_mm"]:
        raise ValueError(
            f"{path}: the source-patient distance {out['sod_mm']} mm is not shorter than the source-detector "
            f"distance {out['sdd_mm']} mm"
        )
    return out
