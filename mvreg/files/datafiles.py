"""The files a checkpoint was trained on (CT, landmarks, structure mask): recorded at training time by absolute
path, path relative to the checkpoint's folder and a content fingerprint, and found again when the checkpoint is
read — from any working directory, after the checkpoint and its CT moved together, or from a command-line
override — so that a moved or different file is a clear error, not a silent mismatch."""

from __future__ import annotations

import hashlib
import os
import sys
from pathlib import Path
from typing import Any

__all__ = ["DATA_KEYS", "fingerprint", "record_data_files", "resolve_data_files"]

# cfg.data fields that name files, with the option that overrides each and how errors name them.
DATA_KEYS = {
    "volume": ("--volume", "CT volume"),
    "landmarks": ("--landmarks", "landmarks file"),
    "mask": ("--mask", "structure mask"),
}

# Files above this are fingerprinted by their size and first and last _PART bytes (a DeepFluoro HDF5 file is
# GBs): enough to tell one CT from another, without reading gigabytes on every load.
_WHOLE = 512 << 20
_PART = 32 << 20


def _hash_file(h, path: Path) -> None:
    size = path.stat().st_size
    h.update(size.to_bytes(8, "little"))
    with open(path, "rb") as f:
        if size <= _WHOLE:
            for block in iter(lambda: f.read(1 << 20), b""):
                h.update(block)
        else:
            h.update(f.read(_PART))
            f.seek(size - _PART)
            h.update(f.read(_PART))


def fingerprint(path) -> str:
    """``"sha256:<hex>"`` of a file's content (large files: size, first and last 32 MiB), or of a folder's
    files (a DICOM series: their relative names and contents, in sorted order)."""
    path = Path(path)
    h = hashlib.sha256()
    if path.is_dir():
        for f in sorted(p for p in path.rglob("*") if p.is_file()):
            h.update(str(f.relative_to(path).as_posix()).encode())
            _hash_file(h, f)
    else:
        _hash_file(h, path)
    return "sha256:" + h.hexdigest()


def record_data_files(data_cfg, out_dir) -> dict[str, dict[str, Any]]:
    """What a checkpoint in ``out_dir`` stores about each data file that ``data_cfg`` (a ``DataConfig``)
    names: ``{"volume": {"typed", "path" (absolute), "relative" (to out_dir, or None), "fingerprint"}, ...}``.
    Paths that do not exist are left out (scene building reports them)."""
    out = Path(out_dir).resolve()
    rec = {}
    for key in DATA_KEYS:
        typed = getattr(data_cfg, key, None)
        if typed is None or not Path(typed).exists():
            continue
        absolute = Path(typed).resolve()
        try:
            rel = os.path.relpath(absolute, out)
        except ValueError:  # another drive (Windows): no relative path
            rel = None
        rec[key] = {
            "typed": str(typed),
            "path": str(absolute),
            "relative": rel,
            "fingerprint": fingerprint(absolute),
        }
    return rec


def resolve_data_files(cfg, reference: dict, ckpt_path, overrides: dict | None = None) -> None:
    """Point ``cfg.data``'s file fields (in place) at the files a checkpoint was trained on.

    Each field is taken, in order, from ``overrides`` (``{"volume": path, ...}``, the command line: used as
    given, a differing fingerprint only warned about), the recorded absolute path, or the recorded path relative
    to the checkpoint's folder (the first whose content matches), or — for checkpoints without a record — the
    typed path relative to the checkpoint's folder, then to the working directory.

    Raises:
        FileNotFoundError: no candidate exists; the message names the field, the checkpoint, every path tried
            and the option that overrides it.
        ValueError: the file found has other content than the one trained on (a moved or replaced CT).
    """
    overrides = overrides or {}
    ckpt_path = Path(ckpt_path)
    folder = ckpt_path.resolve().parent
    records = reference.get("data_files") or {}
    for key, (option, what) in DATA_KEYS.items():
        rec = records.get(key)
        given = overrides.get(key)
        if given is not None:
            if rec is not None and Path(given).exists() and fingerprint(given) != rec["fingerprint"]:
                print(
                    f"[mvreg] warning: {what} {given} ({option}) differs from the one {ckpt_path} was trained "
                    f"on ({rec['path']}); the shape and affine checks still apply",
                    file=sys.stderr,
                )
            setattr(cfg.data, key, str(given))
            continue
        typed = getattr(cfg.data, key, None)
        if typed is None:
            continue
        if rec is None:
            if Path(typed).is_absolute():
                candidates = [Path(typed)]
            else:
                candidates = [Path(os.path.normpath(folder / typed)), Path(typed)]
            found = next((c for c in candidates if c.exists()), None)
            if found is None:
                tried = ", ".join(str(c) for c in candidates)
                raise FileNotFoundError(
                    f"{what} not found: {typed} (data.{key} of checkpoint {ckpt_path}; tried {tried}); "
                    f"pass {option} PATH"
                )
            setattr(cfg.data, key, str(found))
            continue
        candidates = [Path(rec["path"])]
        if rec.get("relative"):
            candidates.append(Path(os.path.normpath(folder / rec["relative"])))
        existing = [c for c in dict.fromkeys(candidates) if c.exists()]
        if not existing:
            tried = ", ".join(str(c) for c in dict.fromkeys(candidates))
            raise FileNotFoundError(
                f"{what} not found: {typed} (data.{key} of checkpoint {ckpt_path}; tried {tried}); "
                f"pass {option} PATH"
            )
        match = next((c for c in existing if fingerprint(c) == rec["fingerprint"]), None)
        if match is None:
            raise ValueError(
                f"{what} {existing[0]} is not the file checkpoint {ckpt_path} was trained on (its content "
                f"differs from the recorded {rec['fingerprint'][:19]}…); pass {option} PATH to use it anyway"
            )
        setattr(cfg.data, key, str(match))
