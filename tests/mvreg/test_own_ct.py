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
    assert rc in (0, 1, 3) and doc["ct"] == str(ct) and doc["config"]["drr"]["intensity"] == "mu"
    assert "errors" in doc["views"][0]
    ev = tmp_path / "ev"
    assert E.main(["--cross", str(run / "model.pt"), "--pairs", "1", "--preset", "paper", "--iterations", "2", "--device", "cpu",
                   "--out", str(ev)]) == 0  # fmt: skip
    assert str(ct) in json.loads((ev / "results.json").read_text())["cts"]["CT1"]


def test_walkthrough_from_another_directory_after_moving_the_run_and_ct(tmp_path, monkeypatch, capsys):
    """The README walk-through with relative paths, then every checkpoint reader from elsewhere after the CT and
    the run moved together; a checkpoint apart from its CT names the path and the option; a replaced CT is
    refused."""
    work = tmp_path / "work"
    work.mkdir()
    _chest(work / "chest.nii.gz")
    marks = [{"label": "a", "position": [0.0, 40.0, 10.0]}, {"label": "b", "position": [0.0, -45.0, -5.0]}]
    (work / "chest.mrk.json").write_text(
        json.dumps({"markups": [{"type": "Fiducial", "coordinateSystem": "LPS", "controlPoints": marks}]})
    )
    tiny = [a for a in TINY if a != "data.phantom_shape=32,32,32"]
    tiny.remove("--set")
    monkeypatch.chdir(work)
    args = [*tiny, "--volume", "chest.nii.gz", "--landmarks", "chest.mrk.json", "--steps", "2"]
    assert TR.main([*args, "--out", "runs/chest"]) == 0
    moved = tmp_path / "moved"
    work.rename(moved)
    elsewhere = tmp_path / "elsewhere"
    elsewhere.mkdir()
    monkeypatch.chdir(elsewhere)
    model = str(moved / "runs/chest/model.pt")
    capsys.readouterr()
    assert S.main(["--checkpoint", model, "--out", "sim"]) == 0
    rc = R.main(["--checkpoint", model, "--images", "sim/view0.npy", "sim/view1.npy", "--true-poses",
                 "sim/truth.json", "--iterations", "3", "--device", "cpu", "--out", "result.json"])  # fmt: skip
    assert rc in (0, 1, 3) and json.loads((elsewhere / "result.json").read_text())["ct"] == str(moved / "chest.nii.gz")
    assert E.main(["--cross", model, "--pairs", "1", "--preset", "paper", "--iterations", "2", "--device", "cpu", "--out", "ev"]) == 0
    # the checkpoint alone: the error says which path, from where, and the option
    lone = elsewhere / "lone"
    lone.mkdir()
    (lone / "model.pt").write_bytes((moved / "runs/chest/model.pt").read_bytes())
    capsys.readouterr()
    assert E.main(["--cross", str(lone / "model.pt"), "--pairs", "1", "--out", "ev2"]) == 2
    err = capsys.readouterr().err
    assert "CT volume not found: chest.nii.gz" in err and "data.volume of checkpoint" in err and "--volume" in err
    ct, lm = str(moved / "chest.nii.gz"), str(moved / "chest.mrk.json")
    assert S.main(["--checkpoint", str(lone / "model.pt"), "--volume", ct, "--landmarks", lm, "--out", "s2"]) == 0
    assert E.main(["--cross", str(lone / "model.pt"), "--volume", ct, "--landmarks", lm, "--pairs", "1",
                   "--preset", "paper", "--iterations", "1", "--device", "cpu", "--out", "ev3"]) == 0  # fmt: skip
    # another CT at the recorded place is refused (its fingerprint differs)
    img = nib.load(ct)
    nib.save(nib.Nifti1Image(np.asarray(img.dataobj) + 5.0, img.affine), ct)
    capsys.readouterr()
    assert S.main(["--checkpoint", model, "--out", "s3"]) == 2
    assert "is not the file checkpoint" in capsys.readouterr().err
