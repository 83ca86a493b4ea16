"""Landmark names and landmark files (CSV, JSON, 3D Slicer markups; world mm), validated against a volume."""

from __future__ import annotations

import csv
import json
import math
import re
from pathlib import Path

import torch

__all__ = ["DEEPFLUORO_LANDMARKS", "inside_volume", "landmark_format", "load_landmarks", "validate_landmarks"]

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


_FRAMES = ("RAS", "LPS")


def _frame(value, path: Path, what: str) -> str:
    v = str(value).strip().upper()
    if v not in _FRAMES:
        raise ValueError(f"{path}: {what} must be RAS or LPS, got {value!r}")
    return v


def _read_json(path: Path) -> tuple[list[tuple[str, object]], str | None]:
    data = json.loads(path.read_text(encoding="utf-8"))
    frame = None
    if isinstance(data, dict) and "markups" in data:
        return _read_slicer_json(path, data)
    if isinstance(data, dict) and "coordinate_system" in data:
        frame = _frame(data["coordinate_system"], path, "'coordinate_system'")
    if isinstance(data, dict) and "landmarks" in data:
        data = data["landmarks"]
    if isinstance(data, dict):
        return [(k, v) for k, v in data.items() if k != "coordinate_system"], frame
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
        return out, frame
    raise ValueError(f"{path}: expected a JSON object {{name: [x, y, z]}} or a list of {{name, x, y, z}}")


def _read_slicer_json(path: Path, data: dict) -> tuple[list[tuple[str, object]], str]:
    """3D Slicer markups (``.mrk.json``): every control point of every markup, by label, in the file's
    ``coordinateSystem`` (LPS when absent, as Slicer writes); unplaced points (``positionStatus`` undefined)
    are skipped."""
    markups = data["markups"]
    if not isinstance(markups, list) or not markups:
        raise ValueError(f"{path}: 'markups' must be a non-empty list")
    frames, out = set(), []
    for m, mk in enumerate(markups):
        if not isinstance(mk, dict):
            raise ValueError(f"{path}: markup {m} must be an object")
        frames.add(_frame(mk.get("coordinateSystem", "LPS"), path, f"markup {m} coordinateSystem"))
        units = mk.get("coordinateUnits", "mm")
        if isinstance(units, dict):  # schema ≥ 1.0.3 may spell units as a code object
            units = units.get("code", "mm")
        if str(units) != "mm":
            raise ValueError(f"{path}: markup {m} coordinateUnits must be mm, got {units!r}")
        for k, cp in enumerate(mk.get("controlPoints", [])):
            if not isinstance(cp, dict):
                raise ValueError(f"{path}: markup {m} control point {k} must be an object")
            if cp.get("positionStatus") == "undefined":
                continue
            label = str(cp.get("label", "")).strip()
            if not label:
                raise ValueError(f"{path}: markup {m} control point {k} has no label")
            if "position" not in cp:
                raise ValueError(f"{path}: control point {label!r} has no 'position'")
            out.append((label, cp["position"]))
    if len(frames) > 1:
        raise ValueError(f"{path}: markups in both RAS and LPS; save them in one coordinate system")
    return out, frames.pop()


def _read_fcsv(path: Path) -> tuple[list[tuple[str, object]], str]:
    """3D Slicer fiducial CSV (``.fcsv``): ``# CoordinateSystem = LPS | RAS | 0 (RAS) | 1 (LPS)`` (RAS when
    absent, as files before Slicer 4.11), columns by the ``# columns =`` header (Slicer's order when absent)."""
    frame, columns, out = "RAS", None, []
    with path.open(newline="", encoding="utf-8") as f:
        lines = f.read().splitlines()
    body = []
    for line in lines:
        if line.startswith("#"):
            key, _, value = line[1:].partition("=")
            key, value = key.strip().lower(), value.strip()
            if key == "coordinatesystem":
                frame = {"0": "RAS", "1": "LPS"}.get(value, value)
                frame = _frame(frame, path, "CoordinateSystem")
            elif key == "columns":
                columns = [c.strip().lower() for c in value.split(",")]
        elif line.strip():
            body.append(line)
    columns = columns or "id,x,y,z,ow,ox,oy,oz,vis,sel,lock,label,desc,associatednodeid".split(",")
    try:
        ix, iy, iz, il = (columns.index(c) for c in ("x", "y", "z", "label"))
    except ValueError:
        raise ValueError(f"{path}: the '# columns =' header must name x, y, z and label") from None
    for i, row in enumerate(csv.reader(body)):
        if len(row) <= max(ix, iy, iz, il):
            raise ValueError(f"{path}: fiducial row {i + 1} has {len(row)} columns, the header {len(columns)}")
        label = row[il].strip()
        if not label:
            raise ValueError(f"{path}: fiducial row {i + 1} has no label")
        out.append((label, (row[ix], row[iy], row[iz])))
    return out, frame


def _read_csv(path: Path) -> tuple[list[tuple[str, object]], str | None]:
    frame = None
    with path.open(newline="", encoding="utf-8") as f:
        text = f.read().splitlines()
    for line in text:  # an optional '# coordinate system = LPS' comment states the points' frame
        m = re.match(r"\s*#\s*coordinate[ _]?system\s*[=:]\s*(\S+)", line, re.I)
        if m:
            frame = _frame(m.group(1), path, "the coordinate system comment")
    rows = [r for r in csv.reader(text) if r and not r[0].lstrip().startswith("#")]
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
    return out, frame


def landmark_format(path) -> str:
    """``"slicer-json"`` (``.mrk.json``), ``"fcsv"``, ``"json"`` or ``"csv"``, by the file name."""
    name = Path(path).name.lower()
    if name.endswith(".mrk.json"):
        return "slicer-json"
    for suffix, kind in ((".fcsv", "fcsv"), (".json", "json"), (".csv", "csv")):
        if name.endswith(suffix):
            return kind
    raise ValueError(
        f"{path}: landmarks must be a .csv or .json file, or 3D Slicer markups (.mrk.json, .fcsv), "
        f"got {Path(path).suffix!r}"
    )


def load_landmarks(path, *, names=None, world: str = "RAS") -> dict[str, torch.Tensor]:
    """Read named landmarks (world mm) from a file, in the CT's world frame ``world``.

    Formats:
        - CSV: ``name,x,y,z`` rows, optional header; an optional ``# coordinate system = LPS`` (or RAS) comment.
        - JSON: ``{"name": [x, y, z]}``, optionally under a ``"landmarks"`` key, or ``[{"name", "x", "y", "z"}]``;
          an optional top-level ``"coordinate_system": "LPS"`` (or RAS).
        - 3D Slicer markups ``.mrk.json``: every placed control point, named by its label, in the file's
          ``coordinateSystem`` (Slicer writes LPS).
        - 3D Slicer ``.fcsv``: rows by the ``# columns`` header, named by ``label``, in its ``# CoordinateSystem``
          (RAS when the header lacks it, as older Slicer files).

    Where the file states a frame other than ``world``, points are converted (RAS ↔ LPS: ``x, y → −x, −y``);
    where it states none (plain CSV / JSON), they are taken to be in ``world`` already.

    Args:
        path: the file.
        names: ``None`` (any names, the default) or the allowed names (e.g. ``DEEPFLUORO_LANDMARKS``); a name
            outside them is an error.
        world: ``"RAS"`` or ``"LPS"``, the CT's world axes (``RAS`` for every CT :func:`mvreg.data.load_ct` reads).

    Returns:
        name → ``(3,)`` float64 tensor (mm, frame ``world``), in file order.
    """
    path = Path(path)
    world = _frame(world, path, "world")
    if not path.is_file():
        raise FileNotFoundError(f"landmarks file not found: {path}")
    kind = landmark_format(path)
    try:
        if kind in ("json", "slicer-json"):
            entries, frame = _read_json(path)
        elif kind == "fcsv":
            entries, frame = _read_fcsv(path)
        else:
            entries, frame = _read_csv(path)
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise ValueError(f"could not read landmarks file {path}: {exc}") from exc
    allowed = None if names is None else set(names)
    out: dict[str, torch.Tensor] = {}
    for name, value in entries:
        if not name:
            raise ValueError(f"{path}: a landmark has an empty name")
        if allowed is not None and name not in allowed:
            raise ValueError(f"{path}: unknown landmark {name!r}; allowed names: {', '.join(names)}")
        if name in out:
            raise ValueError(f"{path}: landmark {name!r} is given twice")
        out[name] = _parse_point(name, value, path)
    if not out:
        raise ValueError(f"{path}: no landmarks found")
    if frame is not None and frame != world:
        flip = torch.tensor([-1.0, -1.0, 1.0], dtype=torch.float64)  # RAS ↔ LPS: x and y change sign
        out = {n: p * flip for n, p in out.items()}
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
