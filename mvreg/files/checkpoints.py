"""``mvreg.train`` checkpoints: their formats, and reading them back (for resuming, registration, evaluation and
simulation). Saving is :func:`mvreg.files.atomic.save_atomic`; what a checkpoint holds is written by
:mod:`mvreg.train`.

Checkpoints are read as data only (``torch.load(..., weights_only=True)``): a file that would need anything
beyond tensors, numbers, strings, lists, tuples and dicts to unpickle (a ``__reduce__`` payload, a pickled
class) is refused before any of it runs (``docs/conventions.md``, "What reading a file may do")."""

from __future__ import annotations

import pickle
import re
from pathlib import Path
from typing import Any

import torch

__all__ = ["CHECKPOINT_FORMAT", "MODEL_FORMAT", "load_checkpoint", "load_regressor", "load_training_state"]


CHECKPOINT_FORMAT = "mvreg-train-checkpoint-v1"


MODEL_FORMAT = "mvreg-pose-regressor-v1"


def _refusal(path: Path, exc: Exception) -> str | None:
    """The one-line refusal of a file that asked ``weights_only`` loading to call or build a Python object (a
    function, a class), or ``None`` when ``exc`` is another read error (a corrupt or truncated file)."""
    wanted = re.search(r"Unsupported global: GLOBAL (\S+)", str(exc))
    if not isinstance(exc, pickle.UnpicklingError) or wanted is None:
        return None
    return (
        f"refused to load checkpoint {path}: it holds more than tensors, numbers, strings, lists and dicts "
        f"(unpickling it would call or build {wanted.group(1)}), and loading that could run code hidden in "
        "the file; mvreg.train never writes such checkpoints: use one written by mvreg.train, from a source "
        "you trust"
    )


def _first_line(exc: Exception) -> str:
    text = str(exc)
    if "WeightsUnpickler error:" in text:  # torch's advice around it is to load unsafely: the cause alone
        text = text.split("WeightsUnpickler error:", 1)[1]
    lines = text.strip().splitlines()
    return f"{type(exc).__name__}: {lines[0] if lines else ''}".rstrip(": ")


def _read(path: Path, formats: tuple, missing: str, not_ours: str) -> dict[str, Any]:
    """``torch.load`` (data only) of a checkpoint dict whose ``"format"`` is one of ``formats``; a one-line
    ``ValueError`` for a file that needs more than plain data, is corrupt, or is not ours."""
    if not path.is_file():
        raise FileNotFoundError(f"{missing}: {path}")
    try:
        # weights_only: both formats hold only dicts, lists, strings, numbers and tensors (the optimiser's and
        # scheduler's state dicts and the RNG state included), all in torch's default allowlist, so no
        # add_safe_globals is needed; anything else in a file is refused before it is built.
        ckpt = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as exc:
        refusal = _refusal(path, exc)
        if refusal is not None:
            raise ValueError(refusal) from None
        raise ValueError(f"could not read checkpoint {path} (corrupt, truncated or not a PyTorch file): "
                         f"{_first_line(exc)}") from exc
    if not isinstance(ckpt, dict) or ckpt.get("format") not in formats:
        raise ValueError(f"{path} is not {not_ours}")
    return ckpt


def load_training_state(path: Path) -> dict[str, Any]:
    """The raw ``last.pt`` dict of a training run, to resume it (``mvreg.train --resume``)."""
    return _read(path, (CHECKPOINT_FORMAT,), "checkpoint to resume from not found",
                 f"an mvreg training checkpoint (format {CHECKPOINT_FORMAT})")


def load_checkpoint(path, *, volume=None, landmarks=None, mask=None, resolve: bool = True) -> dict[str, Any]:
    """Read a ``mvreg.train`` checkpoint (``model.pt`` or ``last.pt``).

    With ``resolve`` (default), the config's CT, landmarks and mask paths are pointed at the files it was
    trained on (:func:`mvreg.files.datafiles.resolve_data_files`: the recorded absolute path, or the path relative
    to the checkpoint's folder, their content checked), or at ``volume`` / ``landmarks`` / ``mask`` when given.

    Returns:
        ``{"config": Config, "model": state dict, "reference": dict, "path": str, "step": int}``.

    Raises:
        FileNotFoundError: no such file, or its CT (landmarks, mask) is found nowhere. ValueError: not an mvreg
            checkpoint, or its CT found has other content than the one trained on.
    """
    from .. import training_config as C

    path = Path(path)
    ckpt = _read(path, (MODEL_FORMAT, CHECKPOINT_FORMAT), "checkpoint not found",
                 f"an mvreg.train checkpoint ({MODEL_FORMAT} or {CHECKPOINT_FORMAT})")
    for key in ("config", "model", "reference"):
        if key not in ckpt:
            raise ValueError(f"{path}: checkpoint lacks '{key}'")
    cfg = C.from_dict(ckpt["config"])
    if resolve:
        from .datafiles import resolve_data_files

        resolve_data_files(cfg, ckpt["reference"], path, {"volume": volume, "landmarks": landmarks, "mask": mask})
    return {
        "config": cfg,
        "model": ckpt["model"],
        "reference": ckpt["reference"],
        "path": str(path),
        "step": int(ckpt.get("step", 0)),
    }


def load_regressor(ckpt: dict[str, Any], device) -> torch.nn.Module:
    """The :class:`~mvreg.model.PoseRegressor` of a loaded checkpoint, in eval mode on ``device``."""
    from ..model import PoseRegressor

    cfg = ckpt["config"]
    model = PoseRegressor(norm=cfg.model.norm, norm_groups=cfg.model.norm_groups, hidden=cfg.model.hidden)
    try:
        model.load_state_dict(ckpt["model"])
    except RuntimeError as exc:
        raise ValueError(f"{ckpt['path']}: the weights do not fit the configured model: {exc}") from exc
    return model.to(device).eval()
