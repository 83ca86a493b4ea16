"""Structure masks: which voxels of a CT the DRRs render, from a label volume on the CT's grid."""

from __future__ import annotations

from pathlib import Path

import torch

__all__ = ["load_structure_mask"]

# Voxel grids of a CT and its segmentation agree to well under a micrometre when both come from one pipeline;
# a larger difference means another grid (a resampled or cropped segmentation), which would mask wrong voxels.
AFFINE_TOL_MM = 1e-3


def load_structure_mask(path, labels, shape, affine) -> torch.Tensor:
    """The voxels of ``labels`` in the label volume at ``path``, checked against the CT's grid.

    Args:
        path: a label volume (integer labels): NIfTI, or with the ``formats`` extra a DICOM series folder, NRRD
            or MHA / MHD — read in the same frame as :func:`mvreg.data.load_ct` reads the CT.
        labels: the labels to keep (non-negative integers); ``None``: every nonzero label.
        shape: the CT's ``(X, Y, Z)``.
        affine: the CT's ``(4, 4)`` voxel → world matrix (mm).

    Returns:
        ``(X, Y, Z)`` bool tensor (CPU): True where the label is one of ``labels``.

    Raises:
        FileNotFoundError: no such file.
        ValueError: unreadable, another grid than the CT's (shape or affine), non-integer or negative values, or
            no voxel of the requested labels (the message lists the labels present).
    """
    from warp_drr import io as drr_io

    from .itk import ct_format, read_itk

    path = Path(path)
    if not path.exists():
        raise FileNotFoundError(f"label volume not found: {path}")
    if ct_format(path) == "nifti":
        values, mask_affine = drr_io.load_nifti(path, dtype=torch.float64)
    else:
        values, mask_affine = read_itk(path)
        values = values.double()
    if tuple(values.shape) != tuple(shape):
        raise ValueError(f"label volume {path} has shape {tuple(values.shape)}, the CT {tuple(shape)}: "
                         "resample the labels onto the CT's grid")
    diff = float((torch.as_tensor(mask_affine, dtype=torch.float64) - torch.as_tensor(affine, dtype=torch.float64))
                 .abs().max())
    if diff > AFFINE_TOL_MM:
        raise ValueError(f"label volume {path} is on another grid than the CT (affines differ by up to "
                         f"{diff:.3g} mm): resample the labels onto the CT's grid")
    if not torch.equal(values, values.round()):
        raise ValueError(f"label volume {path} holds non-integer values: it must hold integer labels")
    if float(values.min()) < 0:
        raise ValueError(f"label volume {path} holds negative labels (min {float(values.min()):g})")
    ints = values.to(torch.int64)
    present = torch.unique(ints).tolist()
    if labels is None:
        keep = ints != 0
        wanted = [k for k in present if k != 0]
    else:
        wanted = [int(k) for k in labels]
        keep = torch.isin(ints, torch.tensor(wanted, dtype=torch.int64))
    if not bool(keep.any()):
        raise ValueError(f"label volume {path} has no voxel with label(s) {wanted}; labels present: {present}")
    return keep
