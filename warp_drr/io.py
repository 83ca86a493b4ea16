"""Reading CT volumes. The world frame is the file's own: no reorientation, no re-centring."""

from pathlib import Path

import numpy as np
import torch

__all__ = ["load_nifti"]


def load_nifti(path, dtype: torch.dtype = torch.float32) -> tuple[torch.Tensor, torch.Tensor]:
    """Load a NIfTI CT as ``(volume, affine)``.

    Args:
        path: ``.nii`` or ``.nii.gz`` file.
        dtype: volume dtype (scaling slope/intercept from the header are applied, so CTs come out in HU).
    Returns:
        volume: ``(X, Y, Z)`` tensor indexed like nibabel's data array.
        affine: ``(4, 4)`` float64 voxel -> world matrix (mm, the file's RAS+ frame), the sform/qform nibabel
        chooses.
    """
    import nibabel as nib  # lazy: only this function needs it

    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"CT file not found: {path}")
    try:
        img = nib.load(str(path))
        data = np.asarray(img.get_fdata(dtype=np.float64 if dtype == torch.float64 else np.float32))
    except Exception as exc:
        raise ValueError(f"could not read {path} as NIfTI: {exc}") from exc
    if data.ndim == 4 and data.shape[3] == 1:
        data = data[..., 0]
    if data.ndim != 3:
        raise ValueError(f"{path}: expected a 3-D volume, got shape {data.shape}")
    if data.size == 0:
        raise ValueError(f"{path}: the volume is empty, shape {data.shape}")
    if not np.isfinite(data).all():
        raise ValueError(f"{path}: the volume contains NaN or Inf")
    affine = torch.as_tensor(np.asarray(img.affine, dtype=np.float64))
    return torch.from_numpy(np.ascontiguousarray(data)).to(dtype), affine
