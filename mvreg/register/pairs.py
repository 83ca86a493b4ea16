"""The pair folders of ``python -m mvreg.register --pairs``: where a batch's pairs and their files are."""

from __future__ import annotations

import argparse
from pathlib import Path

__all__ = ["pair_args", "pair_folders", "pair_images"]

_IMAGE_SUFFIXES = (".npy", ".png", ".tif", ".tiff", ".dcm")  # preferred first when one view has several


def pair_folders(paths) -> list[Path]:
    """The pair folders of ``--pairs``: each path a pair folder (it holds ``view*`` images), or a folder whose
    sub-folders are (sorted by name)."""
    out = []
    for p in map(Path, paths):
        if not p.is_dir():
            raise FileNotFoundError(f"--pairs: {p} is not a folder")
        if pair_images(p):
            out.append(p)
            continue
        subs = sorted(d for d in p.iterdir() if d.is_dir() and pair_images(d))
        if not subs:
            raise ValueError(f"--pairs: {p} holds no view* images (.npy, .png, .tif, .dcm) and no pair folders")
        out += subs
    return out


def pair_images(folder: Path) -> list[str]:
    """A pair folder's views: ``view*`` files by name, one file per view (``.npy`` before ``.png`` ...)."""
    by_stem: dict[str, Path] = {}
    for f in folder.iterdir():
        if f.is_file() and f.name.startswith("view") and f.suffix.lower() in _IMAGE_SUFFIXES:
            old = by_stem.get(f.stem)
            rank = _IMAGE_SUFFIXES.index(f.suffix.lower())
            if old is None or rank < _IMAGE_SUFFIXES.index(old.suffix.lower()):
                by_stem[f.stem] = f
    return [str(by_stem[k]) for k in sorted(by_stem)]


def pair_args(args, folder: Path, given: dict) -> argparse.Namespace:
    """``args`` for one pair folder: its images, and its init / truth / twists / detector files (names given
    with the options, else init.json, truth.json, detector.json when present)."""
    a = argparse.Namespace(**vars(args))
    a.images = pair_images(folder)
    a.pairs = None

    def inside(name, default):
        if name is not None:
            f = folder / name
            if not f.is_file():
                raise FileNotFoundError(f"--pairs: {f} does not exist")
            return str(f)
        f = folder / default if default else None
        return str(f) if f is not None and f.is_file() else None

    from_images = args.checkpoint is not None or getattr(args, "init_from_dicom", False)
    a.init_poses = inside(given["init_poses"], None if from_images else "init.json")
    a.true_poses = inside(given["true_poses"], "truth.json")
    a.twists = inside(given["twists"], None)
    a.detector = inside(given["detector"], "detector.json")
    return a
