"""Data sources for training and evaluation: the built-in phantom, NIfTI CTs and landmark files."""

from .landmarks import DEEPFLUORO_LANDMARKS, load_landmarks, validate_landmarks
from .phantom import Phantom, make_phantom

__all__ = ["DEEPFLUORO_LANDMARKS", "Phantom", "load_landmarks", "make_phantom", "validate_landmarks"]
