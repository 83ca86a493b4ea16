"""The README's non-pelvis walk-through on a small synthetic chest-like NIfTI CT with 3D Slicer landmarks of free
names: train (a few steps), simulate, register, evaluate — each CLI on a CT that is not the phantom."""

import json

import nibabel as nib
import numpy as np

from mvreg import evaluate as E
from mvreg import register as R
from mvreg import simulate as S
from mvreg import train as TR
from tests.mvreg.conftest import TINY


def _chest(path):
    """A 32³ CT, 6 mm voxels, RAS+, centred: soft-tissue ellipse, lungs, a spine and a sternum (HU)."""
    x, y, z = np.meshgrid(*(np.linspace(-1, 1, 32),) * 3, indexing="ij")
    hu = np.full((32, 32, 32), -1000.0, np.float32)
    hu[(x / 0.9) ** 2 + (y / 0.6) ** 2 < 1] = 40.0
    for sx in (-0.4, 0.4):
        hu[((x - sx) / 0.3) ** 2 + (y / 0.4) ** 2 < 1] = -850.0
    hu[(x**2 + (y + 0.45) ** 2 < 0.02)] = 900.0  # spine (posterior: RAS −y)
    hu[(x**2 + (y - 0.5) ** 2 < 0.005)] = 700.0  # sternum
    affine = np.diag([6.0, 6.0, 6.0, 1.0])
    affine[:3, 3] = -93.0
    nib.save(nib.Nifti1Image(hu, affine), str(path))
    return path


def test_non_pelvis_ct_through_every_cli(tmp_path, capsys):
    ct = _chest(tmp_path / "chest.nii.gz")
    marks = {"T6 body": [0.0, -40.0, 10.0], "sternum": [0.0, 45.0, -5.0], "left lung apex": [30.0, 0.0, 60.0]}
    lps = [{"label": n, "position": [-p[0], -p[1], p[2]]} for n, p in marks.items()]
    lm = tmp_path / "chest.mrk.json"
    lm.write_text(json.dumps({"markups": [{"type": "Fiducial", "coordinateSystem": "LPS", "controlPoints": lps}]}))
    run = tmp_path / "run"
    tiny = [a for a in TINY if a != "data.phantom_shape=32,32,32"]
    tiny.remove("--set")  # the phantom's option goes with its value: this run has a CT
    assert TR.main([*tiny, "--volume", str(ct), "--landmarks", str(lm), "--steps", "2", "--out", str(run)]) == 0
    sim = tmp_path / "sim"
    assert S.main(["--checkpoint", str(run / "model.pt"), "--out", str(sim)]) == 0
    out = tmp_path / "result.json"
    rc = R.main(["--checkpoint", str(run / "model.pt"), "--images", str(sim / "view0.npy"), str(sim / "view1.npy"),
                 "--true-poses", str(sim / "truth.json"), "--iterations", "5", "--device", "cpu", "--out", str(out)])  # fmt: skip
    doc = json.loads(out.read_text())
    assert rc in (0, 1) and doc["ct"] == str(ct) and doc["config"]["intensity"] == "mu"
    assert "errors" in doc["views"][0]
    ev = tmp_path / "ev"
    assert E.main(["--cross", str(run / "model.pt"), "--pairs", "1", "--iterations", "2", "--device", "cpu",
                   "--out", str(ev)]) == 0  # fmt: skip
    assert str(ct) in json.loads((ev / "results.json").read_text())["cts"]["CT1"]
