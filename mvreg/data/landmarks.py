"""Landmark names and landmark files (CSV or JSON, world mm), validated against a volume."""

from __future__ import annotations

import csv
import json
import math
from pathlib import Path

import torch

__all__ = ["DEEPFLUORO_LANDMARKS", "inside_volume", "load_landmarks", "validate_landmarks"]

#: The 14 DeepFluoro landmarks, in the alphabetical order h5py lists them (``deepfluoro.md``): anterior
#: superior iliac spine, femoral head, greater sciatic notch, inferior / medial obturator foramen, inferior /
#: superior pubic symphysis; ``-l`` / ``-r`` the patient's left / right.
DEEPFLUORO_LANDMARKS = (
    "ASIS-l",
    "ASIS-r",
    "FH-l",
    "FH-r",
    "GSN-l",
    "GSN-r",
    "IOF-l",
    "IOF-r",
    "IPS-l",
    "IPS-r",
    "MOF-l",
    "MOF-r",
    "SPS-l",
    "SPS-r",
)


def _parse_point(name: str, value, path: Path) -> torch.Tensor:
    try:
        xyz = [float(v) for v in value]
    except (TypeError, ValueError) as exc:
        raise ValueError(f"{path}: landmark {name!r} must be 3 numbers (x, y, z mm), got {value!r}") from exc
    if len(xyz) != 3:
        raise ValueError(f"{path}: landmark {name!r} must be 3 numbers (x, y, z mm), got {len(xyz)}")
    if not all(math.isfinite(v) for v in xyz):
        raise ValueError(f"{path}: landmark {name!r} is not finite: {xyz}")
    return torch.tensor(xyz, dtype=torch.float64)


def _read_json(path: Path) -> list[tuple[str, object]]:
    data = json.loads(path.read_text())
    if isinstance(data, dict) and "landmarks" in data:
        data = data["landmarks"]
    if isinstance(data, dict):
        return list(data.items())
    if isinstance(data, list):
        out = []
        for i, item in enumerate(data):
            if not isinstance(item, dict) or "name" not in item:
                raise ValueError(
                    f"{path}: entry {i} must be an object with 'name' and 'x', 'y', 'z' (or 'xyz')"
                )
            if "xyz" in item:
                out.append((str(item["name"]), item["xyz"]))
            else:
                try:
                    out.append((str(item["name"]), (item["x"], item["y"], item["z"])))
                except KeyError as exc:
                    raise ValueError(
                        f"{path}: entry {i} ({item.get('name')!r}) lacks coordinate {exc}"
                    ) from exc
        return out
    raise ValueError(f"{path}: expected a JSON object {{name: [x, y, z]}} or a list of {{name, x, y, z}}")


def _read_csv(path: Path) -> list[tuple[str, object]]:
    with path.open(newline="") as f:
        rows = [r for r in csv.reader(f) if r and not r[0].lstrip().startswith("#")]
    if not rows:
        raise ValueError(f"{path}: no landmarks found")
    header = [c.strip().lower() for c in rows[0]]
    if header[:4] == ["name", "x", "y", "z"]:
        rows = rows[1:]
    out = []
    for i, r in enumerate(rows):
        if len(r) != 4:
            raise ValueError(f"{path}: row {i + 1} must be 'name,x,y,z', got {r}")
        out.append((r[0].strip(), r[1:]))
    return out


def load_landmarks(path, *, names=DEEPFLUORO_LANDMARKS) -> dict[str, torch.Tensor]:
    """Read landmarks (world mm) from a CSV (``name,x,y,z`` rows, optional header) or JSON file
    (``{"name": [x, y, z]}``, optionally under a ``"landmarks"`` key, or ``[{"name", "x", "y", "z"}]``).

    Args:
        path: the file (``.csv`` or ``.json``).
        names: the allowed landmark names (default the 14 DeepFluoro names); any other name is an error.

    Returns:
        name → ``(3,)`` float64 tensor (mm), in file order.
    """
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"landmarks file not found: {path}")
    suffix = path.suffix.lower()
    try:
        if suffix == ".json":
            entries = _read_json(path)
        elif suffix == ".csv":
            entries = _read_csv(path)
        else:
            raise ValueError(f"{path}: landmarks must be a .csv or .json file, got {suffix!r}")
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise ValueError(f"could not read landmarks file {path}: {exc}") from exc
    allowed = set(names)
    out: dict[str, torch.Tensor] = {}
    for name, value in entries:
        if name not in allowed:
            raise ValueError(f"{path}: unknown landmark {name!r}; allowed names: {', '.join(names)}")
        if name in out:
            raise ValueError(f"{path}: landmark {name!r} is given twice")
        out[name] = _parse_point(name, value, path)
    if not out:
        raise ValueError(f"{path}: no landmarks found")
    return out


def inside_volume(points: torch.Tensor, shape, affine: torch.Tensor) -> torch.Tensor:
    """Whether world points ``(N, 3)`` (mm) lie in the volume's index box ``[−½, n − ½)`` per axis → ``(N,)``."""
    affine = torch.as_tensor(affine, dtype=torch.float64)
    inv = torch.linalg.inv(affine)
    p = torch.as_tensor(points, dtype=torch.float64)
    idx = p @ inv[:3, :3].T + inv[:3, 3]
    hi = torch.tensor([n - 0.5 for n in shape], dtype=torch.float64)
    return ((idx >= -0.5) & (idx < hi)).all(-1)


def validate_landmarks(
    landmarks: dict[str, torch.Tensor], shape, affine: torch.Tensor, source: str = ""
) -> None:
    """Raise ``ValueError`` naming every landmark (world mm) that lies outside the volume."""
    if not landmarks:
        raise ValueError(f"{source or 'landmarks'}: no landmarks given")
    names = list(landmarks)
    pts = torch.stack([torch.as_tensor(landmarks[n], dtype=torch.float64) for n in names])
    ok = inside_volume(pts, shape, affine)
    bad = [f"{n} {pts[i].tolist()}" for i, n in enumerate(names) if not ok[i]]
    if bad:
        raise ValueError(
            f"{source or 'landmarks'}: {len(bad)} landmark(s) lie outside the volume (world mm; check the file's "
            f"frame matches the CT's): " + "; ".join(bad)
        )
