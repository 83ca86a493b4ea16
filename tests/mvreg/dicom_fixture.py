"""Small synthetic DICOM files written with pydicom (tests only): X-ray projections with C-arm geometry tags."""

from pathlib import Path

import numpy as np


def write_xray(
    path,
    image: np.ndarray,
    *,
    sdd: float | None = None,
    sod: float | None = None,
    spacing=(0.3, 0.3),
    slope: float = 1.0,
    intercept: float = 0.0,
    primary_deg: float | None = None,
    secondary_deg: float | None = None,
) -> Path:
    """Write a uint16 ``(H, W)`` image as an RF (fluoroscopy) DICOM with optional positioner angles (degrees),
    Distance Source to Detector / Patient (mm) and Imager Pixel Spacing (row, col mm)."""
    import pydicom
    from pydicom.dataset import FileDataset, FileMetaDataset
    from pydicom.uid import ExplicitVRLittleEndian, generate_uid

    meta = FileMetaDataset()
    meta.MediaStorageSOPClassUID = "1.2.840.10008.5.1.4.1.1.12.2"  # X-Ray Radiofluoroscopic Image Storage
    meta.MediaStorageSOPInstanceUID = generate_uid()
    meta.TransferSyntaxUID = ExplicitVRLittleEndian
    ds = FileDataset(str(path), {}, file_meta=meta, preamble=b"\0" * 128)
    ds.SOPClassUID = meta.MediaStorageSOPClassUID
    ds.SOPInstanceUID = meta.MediaStorageSOPInstanceUID
    ds.Modality = "RF"
    ds.Rows, ds.Columns = image.shape
    ds.SamplesPerPixel, ds.PhotometricInterpretation = 1, "MONOCHROME2"
    ds.BitsAllocated, ds.BitsStored, ds.HighBit, ds.PixelRepresentation = 16, 16, 15, 0
    ds.ImagerPixelSpacing = [float(spacing[0]), float(spacing[1])]
    ds.RescaleSlope, ds.RescaleIntercept = slope, intercept
    if sdd is not None:
        ds.DistanceSourceToDetector = sdd
    if sod is not None:
        ds.DistanceSourceToPatient = sod
    if primary_deg is not None:
        ds.PositionerPrimaryAngle = primary_deg
    if secondary_deg is not None:
        ds.PositionerSecondaryAngle = secondary_deg
    ds.PixelData = np.ascontiguousarray(image.astype(np.uint16)).tobytes()
    if hasattr(pydicom, "__version__") and int(pydicom.__version__.split(".")[0]) < 3:
        ds.is_little_endian, ds.is_implicit_VR = True, False
    ds.save_as(str(path), **({"enforce_file_format": True} if int(pydicom.__version__.split(".")[0]) >= 3 else {}))
    return Path(path)
