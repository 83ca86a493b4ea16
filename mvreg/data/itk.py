"""A CT path's format (:func:`ct_format`) and the SimpleITK reader (:func:`read_itk`) of the formats other than
NIfTI; :func:`mvreg.data.load_ct` gives every format as ``(hu (X, Y, Z), affine (4, 4))`` in one world frame
(RAS+, mm):

- NIfTI (``.nii``, ``.nii.gz``): nibabel, its RAS+ affine as nibabel gives it.
- DICOM series (a folder of one series), NRRD (``.nrrd``, ``.nhdr``), MetaImage (``.mha``, ``.mhd``) and a
  single-file DICOM volume (``.dcm``): SimpleITK (the optional extra ``formats``). ITK's world is LPS+, index
  ``(i, j, k)`` with ``i`` fastest: ``p_LPS = origin + D · (spacing ⊙ index)``; the affine returned is
  ``diag(−1, −1, 1, 1) · [[D · diag(spacing), origin], [0, 1]]``, the same RAS+ frame nibabel uses for NIfTI,
  so one volume saved in any of these formats loads to the same ``(hu, affine)``. DICOM's rescale slope and
  intercept are applied (HU).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import torch

__all__ = ["ITK_SUFFIXES", "ct_format", "read_itk"]

#: File endings SimpleITK reads for mvreg (a folder is a DICOM series).
ITK_SUFFIXES = (".nrrd", ".nhdr", ".mha", ".mhd", ".dcm")

#: RAS+ ↔ LPS+ (its own inverse).
LPS_FROM_RAS = torch.diag(torch.tensor([-1.0, -1.0, 1.0, 1.0], dtype=torch.float64))


def ct_format(path) -> str:
    """``"nifti"``, ``"dicom-series"`` (a folder) or ``"itk"`` (NRRD, MetaImage, single DICOM) by the path;
    ``ValueError`` for anything else."""
    path = Path(path)
    if path.is_dir():
        return "dicom-series"
    name = path.name.lower()
    if name.endswith((".nii", ".nii.gz")):
        return "nifti"
    if name.endswith(ITK_SUFFIXES):
        return "itk"
    raise ValueError(
        f"{path}: unsupported CT format; use NIfTI (.nii, .nii.gz), NRRD (.nrrd, .nhdr), MetaImage (.mha, .mhd) "
        "or a DICOM series folder"
    )


def _sitk():
    try:
        import SimpleITK as sitk
    except ImportError:
        raise ImportError(
            "reading DICOM series, NRRD and MHA / MHD CTs needs SimpleITK: pip install 'mvreg[formats]' "
            "(or pip install SimpleITK); NIfTI needs only nibabel"
        ) from None
    return sitk


def _dicom_series_files(sitk, folder: Path) -> list[str]:
    reader = sitk.ImageSeriesReader
    ids = reader.GetGDCMSeriesIDs(str(folder)) or ()
    if not ids:
        raise ValueError(f"{folder}: no DICOM series found in the folder")
    if len(ids) > 1:
        raise ValueError(
            f"{folder}: the folder holds {len(ids)} DICOM series ({', '.join(ids)}); give a folder of one series"
        )
    files = list(reader.GetGDCMSeriesFileNames(str(folder), ids[0]))
    if len(files) < 2:
        raise ValueError(f"{folder}: the DICOM series has {len(files)} slice; a CT needs at least 2")
    return files


def read_itk(path) -> tuple[torch.Tensor, torch.Tensor]:
    """Read a CT through SimpleITK (module docstring) → ``hu`` ``(X, Y, Z)`` float32 (HU) and ``affine``
    ``(4, 4)`` float64 voxel → RAS+ world (mm).

    Raises:
        ImportError: SimpleITK is not installed (names the extra to install).
        ValueError: unreadable, not 3-D, several series in one folder, or a non-scalar image.
    """
    sitk = _sitk()
    path = Path(path)
    try:
        if path.is_dir():
            reader = sitk.ImageSeriesReader()
            reader.SetFileNames(_dicom_series_files(sitk, path))
            img = reader.Execute()
        else:
            img = sitk.ReadImage(str(path))
    except ValueError:
        raise
    except Exception as exc:  # SimpleITK raises RuntimeError with ITK's message
        raise ValueError(f"could not read CT volume {path}: {str(exc).strip().splitlines()[-1]}") from exc
    if img.GetNumberOfComponentsPerPixel() != 1:
        raise ValueError(f"CT volume {path} has {img.GetNumberOfComponentsPerPixel()} components per voxel")
    if img.GetDimension() != 3:
        raise ValueError(f"CT volume {path} must be 3-D, got {img.GetDimension()}-D")
    arr = sitk.GetArrayFromImage(img)  # numpy (k, j, i): ITK's i fastest
    data = np.ascontiguousarray(np.transpose(arr, (2, 1, 0)).astype(np.float32))
    D = np.array(img.GetDirection(), dtype=np.float64).reshape(3, 3)
    affine_lps = np.eye(4)
    affine_lps[:3, :3] = D @ np.diag(np.array(img.GetSpacing(), dtype=np.float64))
    affine_lps[:3, 3] = np.array(img.GetOrigin(), dtype=np.float64)
    affine = LPS_FROM_RAS @ torch.from_numpy(affine_lps)
    return torch.from_numpy(data), affine
