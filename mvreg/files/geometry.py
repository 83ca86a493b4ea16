"""The JSON files the commands exchange: detector descriptions (``detector.json``) and poses / twists."""

from __future__ import annotations

import json
from dataclasses import asdict
from pathlib import Path
from typing import Any

import torch

from .. import se3

__all__ = ["detector_dict", "detector_from_dict", "read_json", "read_poses", "read_twists"]


def detector_dict(det) -> dict:
    """A ``warp_drr.Detector`` as the JSON object ``mvreg.register --detector`` reads."""
    return asdict(det)


def detector_from_dict(d: dict):
    import warp_drr

    try:
        return warp_drr.Detector(
            int(d["height"]),
            int(d["width"]),
            float(d["sdd"]),
            float(d["row_spacing"]),
            float(d["col_spacing"]),
            None if d.get("cx") is None else float(d["cx"]),
            None if d.get("cy") is None else float(d["cy"]),
        )
    except KeyError as exc:
        raise ValueError(
            f"detector description lacks {exc} (height, width, sdd, row_spacing, col_spacing)"
        ) from None


def read_json(path, what: str) -> Any:
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"{what} not found: {path}")
    try:
        return json.loads(path.read_text(encoding="utf-8"))
    except json.JSONDecodeError as exc:
        raise ValueError(f"{path}: not valid JSON ({exc})") from exc


def read_poses(path, n_views: int | None = None) -> torch.Tensor:
    """Poses ``(N, 4, 4)`` float64 from ``{"T_world_from_cam": [...]}`` (mvreg.simulate), a register result
    (``{"views": [{"T_world_from_cam"}]}``) or a bare list of 4 × 4 matrices; checked rigid."""
    data = read_json(path, "poses file")
    if isinstance(data, dict) and "views" in data:
        data = [v["T_world_from_cam"] for v in data["views"]]
    elif isinstance(data, dict) and "T_world_from_cam" in data:
        data = data["T_world_from_cam"]
    try:
        T = torch.tensor(data, dtype=torch.float64)
    except (TypeError, ValueError) as exc:
        raise ValueError(f"{path}: poses must be a list of 4x4 matrices ({exc})") from None
    if T.ndim == 2:
        T = T[None]
    if T.ndim != 3 or T.shape[-2:] != (4, 4):
        raise ValueError(f"{path}: poses must be a list of 4x4 matrices, got shape {tuple(T.shape)}")
    if n_views is not None and T.shape[0] != n_views:
        raise ValueError(f"{path} holds {T.shape[0]} pose(s) for {n_views} image(s)")
    se3.check_transform(T, f"{path}")
    return T


def read_twists(path, n_views: int) -> torch.Tensor:
    data = read_json(path, "twists file")
    if isinstance(data, dict):
        data = data.get("twists")
    T = torch.tensor(data, dtype=torch.float64) if data is not None else None
    if T is None or T.shape != (n_views, 6):
        raise ValueError(f"{path}: needs 'twists', {n_views} x 6 numbers (rad, mm)")
    return T
