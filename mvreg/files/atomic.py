"""Atomic writes: every file goes to a temporary name in the same folder, then ``os.replace`` puts it in place,
so a crash or Ctrl-C mid-write never leaves a truncated checkpoint, JSON or table behind."""

from __future__ import annotations

import json
import os
from pathlib import Path
from typing import Any

import torch

__all__ = ["save_atomic", "save_npy_atomic", "save_png16_atomic", "write_json_atomic", "write_text_atomic"]


def save_atomic(obj: Any, path: Path) -> None:
    """``torch.save`` to a temporary file in the same folder, flush it to disk, then ``os.replace`` it onto
    ``path``: a crash mid-write never leaves a truncated checkpoint behind."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.tmp{os.getpid()}")
    try:
        with open(tmp, "wb") as f:
            torch.save(obj, f)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    finally:
        if tmp.exists():
            tmp.unlink()


def write_text_atomic(path: Path, text: str) -> None:
    """Write ``text`` (UTF-8) to ``path`` atomically."""
    tmp = path.with_name(f".{path.name}.tmp{os.getpid()}")
    tmp.write_text(text, encoding="utf-8")  # tables hold non-ASCII (±, —): never the locale's codec
    os.replace(tmp, path)


def write_json_atomic(path, obj) -> Path:
    """Write JSON to a temporary file next to ``path``, then ``os.replace`` it into place."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.tmp{os.getpid()}")
    try:
        tmp.write_text(json.dumps(obj, indent=2))
        os.replace(tmp, path)
    finally:
        if tmp.exists():
            tmp.unlink()
    return path


def save_npy_atomic(path: Path, array) -> None:
    """``numpy.save`` of ``array`` to ``path`` (``.npy``), atomically."""
    import numpy as np

    tmp = path.with_name(f".{path.stem}.tmp{os.getpid()}.npy")
    np.save(tmp, array)
    os.replace(tmp, path)


def save_png16_atomic(path: Path, image: torch.Tensor) -> None:
    """A 16-bit grayscale PNG of ``(H, W)`` scaled to the full range (min → 0, max → 65535)."""
    import numpy as np

    from ..preprocess import minmax

    try:
        from PIL import Image
    except ImportError:
        raise ImportError("writing 16-bit PNGs needs Pillow (pip install pillow)") from None
    x = minmax(image.float()).cpu().numpy()
    arr = np.round(x * 65535).astype(np.uint16)
    tmp = path.with_name(f".{path.stem}.tmp{os.getpid()}.png")
    Image.fromarray(arr).save(tmp)
    os.replace(tmp, path)
