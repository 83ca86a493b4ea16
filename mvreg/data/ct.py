"""CT volumes — NIfTI (through ``warp_drr.io``), DICOM series, NRRD, MHA / MHD (through SimpleITK, :mod:`.itk`) —
validated before any training starts."""

from __future__ import annotations

from pathlib import Path

import torch

__all__ = ["load_ct"]


def load_ct(path) -> tuple[torch.Tensor, torch.Tensor]:
    """Load a CT in Hounsfield units: NIfTI (``.nii`` / ``.nii.gz``, nibabel), or with the ``formats`` extra
    (SimpleITK) a DICOM series folder, NRRD (``.nrrd`` / ``.nhdr``) or MetaImage (``.mha`` / ``.mhd``).

    Args:
        path: the file, or the folder of one DICOM series.

    Returns:
        ``hu``: ``(X, Y, Z)`` float32 tensor (HU, scaling from the header applied); ``affine``: ``(4, 4)``
        float64 voxel → world (mm, RAS+ for every format: NIfTI's own frame, ITK's LPS+ converted by
        ``diag(−1, −1, 1, 1)``; never re-centred).

    Raises:
        FileNotFoundError: the path does not exist.
        ImportError: a non-NIfTI format without SimpleITK (names the extra).
        ValueError: an unknown format, or the file cannot be read, is not 3-D, is empty, holds NaN / Inf, is
            constant, or its affine is singular.
    """
    from .itk import ct_format, read_itk

    path = Path(path)
    if not path.exists():
        raise FileNotFoundError(f"CT volume not found: {path}")
    kind = ct_format(path)
    if kind == "nifti":
        if not path.is_file():
            raise ValueError(f"CT volume path is not a file: {path}")
        from warp_drr import io as drr_io  # lazy: importing warp_drr initialises Warp

        try:
            hu, affine = drr_io.load_nifti(path)
        except (FileNotFoundError, ValueError):
            raise
        except Exception as exc:  # nibabel raises many types for corrupt files
            raise ValueError(f"could not read CT volume {path}: {exc}") from exc
    else:
        hu, affine = read_itk(path)
    if not torch.isfinite(hu).all():
        raise ValueError(f"CT volume {path} contains NaN or Inf")
    if hu.ndim != 3 or min(hu.shape) < 2:
        raise ValueError(
            f"CT volume {path} must be 3-D with at least 2 voxels per axis, got shape {tuple(hu.shape)}"
        )
    if float(hu.max() - hu.min()) == 0.0:
        raise ValueError(f"CT volume {path} is constant ({float(hu.min())}); there is nothing to register")
    _warn_if_not_hu(hu, path)
    affine = torch.as_tensor(affine, dtype=torch.float64)
    if (
        affine.shape != (4, 4)
        or not torch.isfinite(affine).all()
        or abs(float(torch.linalg.det(affine[:3, :3]))) < 1e-9
    ):
        raise ValueError(
            f"CT volume {path} has an invalid (singular or non-finite) affine: {affine.tolist()}"
        )
    return hu.to(torch.float32).contiguous(), affine


def _warn_if_not_hu(hu: torch.Tensor, path) -> None:
    """One line on stderr when a CT's values do not look like HU (air about −1000, water 0, bone several hundred):
    a volume of attenuation coefficients (μ, mm⁻¹: 0–0.03), a normalised image or stored values without their
    rescale intercept load fine but render wrong DRRs."""
    import sys

    lo, hi = float(hu.min()), float(hu.max())
    if hi - lo < 500 or lo > -200 or hi < 100:
        print(
            f"[mvreg] warning: CT volume {path} spans {lo:g} to {hi:g}, which does not look like HU (air -1000, "
            "water 0, bone > 300); mvreg expects HU: a mu (1/mm) or normalised volume, or stored values without "
            "the rescale intercept, renders wrong DRRs",
            file=sys.stderr,
        )
