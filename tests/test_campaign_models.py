"""benchmarks/train_speed.py on a CT file, and gpu_campaign.py's one-model-per-command steps: the checkpoint split
into parts with a manifest, the join that checks every part, the output-folder budget, and a CPU rehearsal of
train_model + evaluate_models."""

import importlib.util
import json
import sys
from pathlib import Path

import numpy as np
import pytest

ROOT = Path(__file__).resolve().parent.parent


def _load(name):
    spec = importlib.util.spec_from_file_location(f"_bench_{name}", ROOT / "benchmarks" / f"{name}.py")
    module = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = module  # dataclasses look their module up there
    spec.loader.exec_module(module)
    return module


@pytest.fixture(scope="module")
def train_speed():
    return _load("train_speed")


def _tiny_ct(path: Path) -> Path:
    """A 24 x 24 x 16 int16 HU NIfTI (8 x 8 x 10 mm voxels): soft tissue with a bright 'bone' block."""
    nib = pytest.importorskip("nibabel")
    hu = np.full((24, 24, 16), -1000, np.int16)
    hu[4:20, 4:20, 2:14] = 40
    hu[10:14, 8:16, 4:12] = 900
    nib.save(nib.Nifti1Image(hu, np.diag([8.0, 8.0, 10.0, 1.0])), str(path))
    return path


def test_train_speed_on_a_ct_records_the_volume_and_each_models_budget(train_speed, tmp_path):
    ct = _tiny_ct(tmp_path / "ct.nii.gz")
    out = tmp_path / "ts.json"
    assert train_speed.main(["--device", "cpu", "--ct", str(ct), "--sizes", "32", "--batch-size", "1", "--steps", "1",
                             "--warmup", "0", "--repeats", "1", "--single-view", "--diffpose", "--json", str(out)]) == 0
    doc = json.loads(out.read_text())
    assert doc["config"]["ct"] == str(ct)
    rows = doc["rows"]
    assert [r["model"] for r in rows] == ["cross", "single", "diffpose"]
    for r in rows:
        assert r["volume"] == {"source": str(ct), "shape": [24, 24, 16], "spacing_mm": [8.0, 8.0, 10.0]}
        assert r["volume_shape"] == [24, 24, 16]
        # the paper's 400,000 DRRs for every row; each model's own budget beside it
        assert r["paper_schedule_s"] == pytest.approx(400_000 * r["pipelined_ms"] / 1e3 / r["views_per_step"])
    cross, single, diffpose = rows
    assert (cross["views_per_step"], single["views_per_step"], diffpose["views_per_step"]) == (2, 2, 1)
    assert (cross["renders_per_step"], single["renders_per_step"], diffpose["renders_per_step"]) == (6, 4, 2)
    assert [r["model_drrs"] for r in rows] == [400_000, 400_000, 800_000]
    assert [r["model_steps"] for r in rows] == [200_000, 200_000, 800_000]
    assert diffpose["model_schedule_s"] == pytest.approx(2 * diffpose["paper_schedule_s"])
    first, *table = doc["table"].splitlines()
    assert first == f"volume: {ct} 24×24×16 voxels, 8×8×10 mm"
    assert "400k DRRs" in table[0] and "its budget" in table[0]
    assert [line.split()[1] for line in table[2:]] == ["cross-view", "ablation", "DiffPose"]
    assert "800k:" in table[-1]


def test_train_speed_landmarks_need_a_ct(train_speed):
    with pytest.raises(SystemExit):
        train_speed.main(["--device", "cpu", "--landmarks", str(ROOT / "benchmarks" / "data" /
                                                                "diffdrr_chest_landmarks.csv")])
