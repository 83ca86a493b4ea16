"""NIfTI CT volumes (through ``warp_drr.io``), validated before any training starts."""

from __future__ import annotations

from pathlib import Path

import torch

__all__ = ["load_ct"]


def load_ct(path) -> tuple[torch.Tensor, torch.Tensor]:
    """Load a CT in Hounsfield units from a NIfTI file (``.nii`` / ``.nii.gz``).

    Args:
        path: the file.

    Returns:
        ``hu``: ``(X, Y, Z)`` float32 tensor (HU, scaling from the header applied); ``affine``: ``(4, 4)``
        float64 voxel → world (mm, the file's RAS+ frame, never re-centred).

    Raises:
        FileNotFoundError: the file does not exist.
        ValueError: the file cannot be read as NIfTI, is not 3-D, is empty, holds NaN / Inf, is constant, or its
            affine is singular.
    """
    path = Path(path)
    if not path.exists():
        raise FileNotFoundError(f"CT volume not found: {path}")
    if not path.is_file():
        raise ValueError(f"CT volume path is not a file: {path}")
    from warp_drr import io as drr_io  # lazy: importing warp_drr initialises Warp

    try:
        hu, affine = drr_io.load_nifti(path)
    except (FileNotFoundError, ValueError):
        raise
    except Exception as exc:  # nibabel raises many types for corrupt files
        raise ValueError(f"could not read CT volume {path}: {exc}") from exc
    if not torch.isfinite(hu).all():
        raise ValueError(f"CT volume {path} contains NaN or Inf")
    if hu.ndim != 3 or min(hu.shape) < 2:
        raise ValueError(
            f"CT volume {path} must be 3-D with at least 2 voxels per axis, got shape {tuple(hu.shape)}"
        )
    if float(hu.max() - hu.min()) == 0.0:
        raise ValueError(f"CT volume {path} is constant ({float(hu.min())}); there is nothing to register")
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
