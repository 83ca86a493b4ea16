"""Landmarks with any names, in CSV / JSON and 3D Slicer's markups (.mrk.json, .fcsv), converted between RAS and
LPS where the file says which; used by the scene, with landmarks outside the volume named."""

import json

import nibabel as nib
import numpy as np
import pytest
import torch

from mvreg.data import load_landmarks
from mvreg.scene import build_scene

RAS = {"C7 spinous": [10.0, -20.0, 30.0], "carina": [-1.5, 2.25, -3.0]}


def _lps(p):
    return [-p[0], -p[1], p[2]]


def _mrk_json(path, points, frame="LPS", **extra):
    cps = [{"id": str(i), "label": n, "position": p, "positionStatus": "defined"} for i, (n, p) in
           enumerate(points.items())]  # fmt: skip
    mk = {"type": "Fiducial", "coordinateUnits": "mm", "controlPoints": cps, **extra}
    if frame is not None:
        mk["coordinateSystem"] = frame
    path.write_text(json.dumps({"@schema": "markups-schema-v1.0.3.json#", "markups": [mk]}))
    return path


def _fcsv(path, points, frame_line="# CoordinateSystem = LPS", columns=True):
    lines = ["# Markups fiducial file version = 4.11"]
    if frame_line:
        lines.append(frame_line)
    if columns:
        lines.append("# columns = id,x,y,z,ow,ox,oy,oz,vis,sel,lock,label,desc,associatedNodeID")
    for i, (n, p) in enumerate(points.items()):
        lines.append(f"vtkMRMLMarkupsFiducialNode_{i},{p[0]},{p[1]},{p[2]},0,0,0,1,1,1,0,{n},,")
    path.write_text("\n".join(lines) + "\n")
    return path


def _close(got, expected):
    assert list(got) == list(expected)
    for n, p in expected.items():
        torch.testing.assert_close(got[n], torch.tensor(p, dtype=torch.float64), rtol=0, atol=0)


def test_slicer_markups_json_lps_and_ras(tmp_path):
    f = _mrk_json(tmp_path / "a.mrk.json", {n: _lps(p) for n, p in RAS.items()}, "LPS")
    _close(load_landmarks(f), RAS)  # converted into the CT's RAS world
    _close(load_landmarks(f, world="LPS"), {n: _lps(p) for n, p in RAS.items()})
    _close(load_landmarks(_mrk_json(tmp_path / "b.mrk.json", RAS, "RAS")), RAS)
    _close(load_landmarks(_mrk_json(tmp_path / "c.mrk.json", {n: _lps(p) for n, p in RAS.items()}, None)), RAS)
    # unplaced points are skipped
    doc = json.loads(f.read_text())
    doc["markups"][0]["controlPoints"].append({"id": "9", "label": "todo", "positionStatus": "undefined"})
    f.write_text(json.dumps(doc))
    assert "todo" not in load_landmarks(f)


def test_slicer_fcsv_frames(tmp_path):
    lps = {n: _lps(p) for n, p in RAS.items()}
    _close(load_landmarks(_fcsv(tmp_path / "a.fcsv", lps)), RAS)
    _close(load_landmarks(_fcsv(tmp_path / "b.fcsv", RAS, "# CoordinateSystem = RAS")), RAS)
    _close(load_landmarks(_fcsv(tmp_path / "c.fcsv", lps, "# CoordinateSystem = 1")), RAS)  # Slicer 4: 1 = LPS
    _close(load_landmarks(_fcsv(tmp_path / "d.fcsv", RAS, "# CoordinateSystem = 0")), RAS)
    _close(load_landmarks(_fcsv(tmp_path / "e.fcsv", RAS, None, columns=False)), RAS)  # old files: RAS


def test_plain_csv_and_json_stating_a_frame(tmp_path):
    c = tmp_path / "lm.csv"
    c.write_text("# coordinate system = LPS\n" + "".join(f"{n},{','.join(map(str, _lps(p)))}\n" for n, p in RAS.items()))
    _close(load_landmarks(c), RAS)
    j = tmp_path / "lm.json"
    j.write_text(json.dumps({"coordinate_system": "LPS", "landmarks": {n: _lps(p) for n, p in RAS.items()}}))
    _close(load_landmarks(j), RAS)
    j.write_text(json.dumps(RAS))  # no frame stated: already the CT's
    _close(load_landmarks(j, world="LPS"), RAS)


def test_slicer_errors(tmp_path):
    f = tmp_path / "x.mrk.json"
    _mrk_json(f, RAS, "RAS", coordinateUnits="um")
    with pytest.raises(ValueError, match="coordinateUnits must be mm"):
        load_landmarks(f)
    _mrk_json(f, RAS, "XYZ")
    with pytest.raises(ValueError, match="RAS or LPS"):
        load_landmarks(f)
    _mrk_json(f, {"": [1, 2, 3]}, "RAS")
    with pytest.raises(ValueError, match="no label"):
        load_landmarks(f)
    _mrk_json(f, {"a": [1, 2]}, "RAS")
    with pytest.raises(ValueError, match="'a' must be 3 numbers"):
        load_landmarks(f)
    doc = json.loads(f.read_text())
    doc["markups"] = [doc["markups"][0], {**doc["markups"][0], "coordinateSystem": "LPS"}]
    f.write_text(json.dumps(doc))
    with pytest.raises(ValueError, match="both RAS and LPS"):
        load_landmarks(f)
    g = _fcsv(tmp_path / "y.fcsv", RAS)
    g.write_text(g.read_text() + "vtkMRMLMarkupsFiducialNode_9,1,2\n")
    with pytest.raises(ValueError, match="columns"):
        load_landmarks(g)
    _mrk_json(f, {"a": [1, 2, 3], "b": [1, 2, 3]}, "RAS")
    f.write_text(f.read_text().replace('"b"', '"a"'))
    with pytest.raises(ValueError, match="twice"):
        load_landmarks(f)
    with pytest.raises(ValueError, match="mrk.json"):
        (tmp_path / "lm.xml").write_text("<x/>")
        load_landmarks(tmp_path / "lm.xml")


def _scene(ct, marks):
    return build_scene(
        volume=str(ct), landmarks=str(marks), world="RAS", phantom_shape=(8, 8, 8), phantom_fov_mm=(1, 1, 1),
        phantom_seed=0, detector_size=16, sdd=1020.0, detector_extent_mm=300.0, sod=700.0,
        intensity="mu", method="siddon", device=torch.device("cpu"),
    )  # fmt: skip


def test_scene_with_slicer_landmarks_of_any_names(tmp_path):
    data = np.random.default_rng(0).normal(0, 300, (20, 20, 20)).astype(np.float32)
    affine = np.diag([2.0, 2.0, 2.0, 1.0])
    affine[:3, 3] = -19.0  # centred: world −20 … 20 mm on each axis
    ct = tmp_path / "chest.nii.gz"
    nib.save(nib.Nifti1Image(data, affine), str(ct))
    inside = {"T4": [1.0, 2.0, 3.0], "sternum tip": [-5.0, 8.0, -2.0]}
    scene = _scene(ct, _mrk_json(tmp_path / "in.mrk.json", {n: _lps(p) for n, p in inside.items()}, "LPS"))
    assert scene.point_names == ["T4", "sternum tip"]
    torch.testing.assert_close(scene.points.cpu(), torch.tensor(list(inside.values()), dtype=torch.float64))
    # "far" lies 30 mm along y, beyond the volume's 20 mm: the error names it
    out = _fcsv(tmp_path / "out.fcsv", {"T4": [1.0, 2.0, 3.0], "far": [0.0, 30.0, 0.0]}, "# CoordinateSystem = RAS")
    with pytest.raises(ValueError, match=r"outside the volume.*far"):
        _scene(ct, out)
