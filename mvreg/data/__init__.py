"""Data sources for training and evaluation: the built-in phantom, CTs (NIfTI, DICOM series, NRRD, MHA / MHD)
and landmark files (CSV, JSON, 3D Slicer markups)."""

from .ct import load_ct
from .landmarks import DEEPFLUORO_LANDMARKS, load_landmarks, validate_landmarks
from .phantom import Phantom, make_phantom
from .structures import load_structure_mask

__all__ = [
    "DEEPFLUORO_LANDMARKS",
    "Phantom",
    "load_ct",
    "load_landmarks",
    "load_structure_mask",
    "make_phantom",
    "validate_landmarks",
]
