"""benchmarks/train_speed.py on a CT file, and gpu_campaign.py's one-model-per-command steps: the checkpoint split
into parts with a manifest, the join that checks every part, the output-folder budget, and a CPU rehearsal of
train_model + evaluate_models."""

import json
import sys
from pathlib import Path

import numpy as np
import pytest

from tests._benchmarks import ROOT
from tests._benchmarks import load_benchmark as _load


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


# ----------------------------------------------------------------------------------------------------------
# gpu_campaign.py: a checkpoint in parts
# ----------------------------------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def campaign():
    return _load("gpu_campaign")


def _blob(path: Path, n: int, seed: int = 0) -> Path:
    path.write_bytes(np.random.default_rng(seed).integers(0, 256, n, dtype=np.uint8).tobytes())
    return path


def test_split_and_join_round_trip_with_sha256(campaign, tmp_path):
    import hashlib

    src = _blob(tmp_path / "model.pt", 1000)
    out = tmp_path / "out"
    m = campaign.split_file(src, out, "cross_model.pt", part_bytes=300, extra={"model": "cross", "step": 7})
    names = ["cross_model.pt.part1of4", "cross_model.pt.part2of4", "cross_model.pt.part3of4", "cross_model.pt.part4of4"]
    assert [p["name"] for p in m["parts"]] == names and [p["bytes"] for p in m["parts"]] == [300, 300, 300, 100]
    assert m["sha256"] == hashlib.sha256(src.read_bytes()).hexdigest() and m["bytes"] == 1000
    assert m["model"] == "cross" and m["step"] == 7 and m["schema"] == "checkpoint_parts/1"
    for part in m["parts"]:
        assert hashlib.sha256((out / part["name"]).read_bytes()).hexdigest() == part["sha256"]
    assert sorted(p.name for p in out.iterdir()) == sorted(names + ["cross_model.pt.manifest.json"])  # no temp files
    assert json.loads((out / "cross_model.pt.manifest.json").read_text()) == m
    dest = tmp_path / "joined" / "model.pt"
    campaign.join_parts(out / "cross_model.pt.manifest.json", dest)
    assert dest.read_bytes() == src.read_bytes()
    # a new export of the same stem replaces the old set (fewer parts now), leaving no stale part behind
    _blob(src, 500, seed=1)
    campaign.split_file(src, out, "cross_model.pt", part_bytes=300)
    assert sorted(p.name for p in out.iterdir()) == [
        "cross_model.pt.manifest.json", "cross_model.pt.part1of2", "cross_model.pt.part2of2"]
    campaign.join_parts(out / "cross_model.pt.manifest.json", dest)
    assert dest.read_bytes() == src.read_bytes()


def test_join_names_a_missing_truncated_or_corrupt_part_and_keeps_the_old_file(campaign, tmp_path):
    src = _blob(tmp_path / "model.pt", 1000)
    out = tmp_path / "out"
    campaign.split_file(src, out, "single_model.pt", part_bytes=400)
    manifest = out / "single_model.pt.manifest.json"
    dest = tmp_path / "joined.pt"
    dest.write_bytes(b"previous")

    part2 = out / "single_model.pt.part2of3"
    good = part2.read_bytes()
    part2.write_bytes(good[:10] + bytes([good[10] ^ 0xFF]) + good[11:])  # one flipped byte
    with pytest.raises(campaign.PartsError, match=r"part single_model\.pt\.part2of3 .*corrupt"):
        campaign.join_parts(manifest, dest)
    part2.write_bytes(good[:-1])  # one byte short
    with pytest.raises(campaign.PartsError, match=r"part single_model\.pt\.part2of3 .*399 bytes.*400"):
        campaign.join_parts(manifest, dest)
    part2.unlink()
    with pytest.raises(campaign.PartsError, match=r"part single_model\.pt\.part2of3 is missing.*lists 3 parts"):
        campaign.join_parts(manifest, dest)
    assert dest.read_bytes() == b"previous"  # never half-replaced
    assert [p.name for p in tmp_path.iterdir() if p.name.startswith(".")] == []  # no temporary file left
    manifest.write_text("{}")
    with pytest.raises(campaign.PartsError, match="not a checkpoint_parts/1 manifest"):
        campaign.join_parts(manifest, dest)
    with pytest.raises(campaign.PartsError, match="manifest not found"):
        campaign.join_parts(out / "none.manifest.json", dest)


def test_split_cut_midway_leaves_no_manifest_and_only_whole_parts(campaign, tmp_path, monkeypatch):
    src = _blob(tmp_path / "model.pt", 1000)
    out = tmp_path / "out"
    campaign.split_file(src, out, "cross_model.pt", part_bytes=400)  # an earlier, complete export
    real, calls = campaign._write_bytes_atomic, []

    def cut(path, data):
        calls.append(path.name)
        if len(calls) == 2:
            raise KeyboardInterrupt  # the window ends while the second part is written
        real(path, data)

    monkeypatch.setattr(campaign, "_write_bytes_atomic", cut)
    with pytest.raises(KeyboardInterrupt):
        campaign.split_file(src, out, "cross_model.pt", part_bytes=400)
    # the old manifest went first: no manifest describes the half-written set; no temporary files
    assert sorted(p.name for p in out.iterdir()) == ["cross_model.pt.part1of3"]


def test_output_folder_budget_counts_files_and_bytes(campaign, tmp_path):
    MiB = 1 << 20
    for i in range(4):
        (tmp_path / f"f{i}.json").write_text("{}")
    ok = campaign.out_budget(tmp_path, {"a.part1of3": 15 * MiB, "a.part2of3": 15 * MiB, "a.part3of3": 14 * MiB,
                                        "a.manifest.json": 2000})
    assert ok["ok"] and ok["files"] == 8 and ok["problems"] == []
    nine = campaign.out_budget(tmp_path, {f"p{i}": 10 for i in range(5)})
    assert not nine["ok"] and nine["files"] == 9 and "more than 8" in nine["problems"][0]
    big = campaign.out_budget(tmp_path, {"a.part1of1": 17 * MiB})
    assert not big["ok"] and "a.part1of1 has 17.0 MiB, more than 16 MiB" in big["problems"]
    total = campaign.out_budget(tmp_path, {f"p{i}": 15 * MiB for i in range(4)} | {"p4": 5 * MiB})
    assert not total["ok"] and any("65.0 MiB together, more than 64 MiB" in p for p in total["problems"])
    (tmp_path / "sub").mkdir()
    (tmp_path / "sub" / "x").write_text("x")  # files in folders count too
    assert campaign.out_budget(tmp_path)["files"] == 5
    # the parts of a 45 MB checkpoint fit: 3 parts of at most 15 MiB, with room for the other files
    assert -(-45_240_081 // campaign.PART_BYTES) == 3 and campaign.PART_BYTES < campaign.OUT_MAX_FILE_BYTES


def test_model_plans_follow_mvreg_train_drrs_per_step(campaign, tmp_path):
    ctx = campaign.Context(device="cuda", rehearsal=False, work=tmp_path, python=sys.executable, pairs=2)
    plans = {m: campaign.model_plan(ctx, m) for m in ("cross", "single", "diffpose")}
    got = {m: (p["drr_budget"], p["drrs_per_step"], p["renders_per_step"], p["steps"]) for m, p in plans.items()}
    assert got == {"cross": (400_000, 16, 48, 25_000), "single": (400_000, 16, 32, 25_000),
                   "diffpose": (800_000, 8, 16, 100_000)}
    assert all(p["steps"] == p["preset_steps"] and p["image_size"] == 256 for p in plans.values())
    assert plans["diffpose"]["argv"][:4] == ["--preset", "gpu", "--single-view", "diffpose"]
    assert campaign.training_seconds(plans["cross"], 1600.0) == 250.0
    assert campaign.training_seconds(plans["diffpose"], 1600.0) == 500.0
    ctx.rehearsal = True
    assert [campaign.model_plan(ctx, m)["steps"] for m in ("cross", "single", "diffpose")] == [10, 10, 40]


def test_collect_models_rejects_folders_without_manifests_and_duplicate_models(campaign, tmp_path):
    ctx = campaign.Context(device="cpu", rehearsal=True, work=tmp_path / "work", python=sys.executable, pairs=2)
    (tmp_path / "empty").mkdir()
    ctx.parts = [str(tmp_path / "empty")]
    with pytest.raises(campaign.PartsError, match="no \\*.manifest.json"):
        campaign.collect_models(ctx)
    src = _blob(tmp_path / "model.pt", 100)
    for d in ("a", "b"):
        campaign.split_file(src, tmp_path / d, "cross_model.pt", extra={"model": "cross", "complete": True})
    ctx.parts = [str(tmp_path / "a")]
    found = campaign.collect_models(ctx)
    assert list(found) == ["cross"] and Path(found["cross"]["checkpoint"]).read_bytes() == src.read_bytes()
    ctx.parts = [str(tmp_path / "a"), str(tmp_path / "b")]
    with pytest.raises(campaign.PartsError, match="two checkpoints of cross"):
        campaign.collect_models(ctx)
    ctx.parts = []
    with pytest.raises(campaign.PartsError, match="no checkpoints"):
        campaign.collect_models(ctx)


def test_campaign_options_of_the_one_model_steps(tmp_path):
    import subprocess

    script = [sys.executable, str(ROOT / "benchmarks" / "gpu_campaign.py"), "--device", "cpu", "--out", str(tmp_path)]
    for extra, message in ((["--only", "train_model"], "train_model needs --model"),
                           (["--model", "cross"], "--model is train_model's"),
                           (["--parts", str(tmp_path)], "--parts is evaluate_models'")):
        proc = subprocess.run(script + extra, capture_output=True, text=True, timeout=120)
        assert proc.returncode != 0 and message in proc.stderr, proc.stderr[-2000:]


# ----------------------------------------------------------------------------------------------------------
# a CPU rehearsal: a run cut midway, resumed and exported by train_model, then joined and evaluated
# ----------------------------------------------------------------------------------------------------------


def test_rehearsal_train_model_resumes_exports_and_evaluate_models_joins(campaign, tmp_path):
    import shutil
    import subprocess

    out, work = tmp_path / "cross", tmp_path / "work"
    ctx = campaign.Context(device="cpu", rehearsal=True, work=work, python=sys.executable, pairs=2)
    plan = campaign.model_plan(ctx, "cross")
    # an earlier window ended at step 4 (the checkpoint mvreg.train leaves in --work)
    first = [sys.executable, "-m", "mvreg.train", *plan["argv"], "--out", str(work / "model_cross"), "--steps",
             str(plan["steps"]), "--stop-after", "4"]
    proc = subprocess.run(first, cwd=ROOT, capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stderr[-3000:]

    script = [sys.executable, str(ROOT / "benchmarks" / "gpu_campaign.py"), "--device", "cpu", "--rehearsal",
              "--work", str(work)]
    proc = subprocess.run(script + ["--only", "train_model", "--model", "cross", "--out", str(out)], cwd=ROOT,
                          capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stdout[-3000:] + proc.stderr[-3000:]
    rec = json.loads((out / "train_model.json").read_text())
    assert rec["status"] == "ok" and rec["resumed"] and rec["resumed_from_step"] == 4 and rec["complete"]
    assert "--resume" in rec["commands"][0]["argv"]
    assert rec["run"]["step"] == rec["run"]["total_steps"] == 10
    files = sorted(p.name for p in out.iterdir())
    parts = [f for f in files if ".part" in f]
    assert parts == ["cross_model.pt.part1of3", "cross_model.pt.part2of3", "cross_model.pt.part3of3"]
    assert files == sorted(parts + ["campaign.json", "cross_model.pt.manifest.json", "summary.md",
                                    "train_model.json"])
    assert campaign.out_budget(out)["ok"]
    manifest = json.loads((out / "cross_model.pt.manifest.json").read_text())
    assert manifest["model"] == "cross" and manifest["complete"] and manifest["plan"]["drr_budget"] == 40
    assert json.loads((out / "campaign.json").read_text())["out_budget"]["ok"]

    evald = tmp_path / "eval"
    proc = subprocess.run(script + ["--only", "evaluate_models", "--parts", str(out), "--out", str(evald)], cwd=ROOT,
                          capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stdout[-3000:] + proc.stderr[-3000:]
    ev = json.loads((evald / "evaluate_models.json").read_text())
    assert list(ev["models"]) == ["cross"] and ev["evaluation"]["summary"]["methods"] == ["cross-view"]
    assert "--cross" in ev["commands"][0]["argv"]
    assert (work / "joined" / "cross" / "model.pt").read_bytes() == (work / "model_cross" / "model.pt").read_bytes()
    tables = (evald / "tables.md").read_text()
    assert "Table I" in tables and "Table II" in tables and "Table I" in (evald / "summary.md").read_text()
    assert sorted(p.name for p in evald.iterdir()) == ["campaign.json", "evaluate_models.json", "summary.md",
                                                       "tables.md"]

    # a corrupt part that came back: a clear error naming it, and no evaluation
    bad = tmp_path / "bad"
    shutil.copytree(out, bad)
    with open(bad / "cross_model.pt.part2of3", "r+b") as f:
        f.seek(1000)
        byte = f.read(1)
        f.seek(1000)
        f.write(bytes([byte[0] ^ 1]))
    proc = subprocess.run(script + ["--only", "evaluate_models", "--parts", str(bad), "--out", str(tmp_path / "e2")],
                          cwd=ROOT, capture_output=True, text=True, timeout=300)
    assert proc.returncode == 1 and "cross_model.pt.part2of3" in proc.stderr and "corrupt" in proc.stderr
    assert json.loads((tmp_path / "e2" / "evaluate_models.json").read_text())["status"] == "error"


def test_a_stopped_campaign_stops_its_running_command_first(campaign, tmp_path):
    import signal
    import time

    cmd = campaign.Command("sleeper", [sys.executable, "-c", "import time; time.sleep(60)"], pid_file=tmp_path / "pid")

    def stop(*_):
        raise KeyboardInterrupt

    old = signal.signal(signal.SIGALRM, stop)
    signal.alarm(2)
    t0 = time.monotonic()
    try:
        with pytest.raises(KeyboardInterrupt):
            campaign.run_command(cmd, time.monotonic() + 60, tmp_path)
    finally:
        signal.alarm(0)
        signal.signal(signal.SIGALRM, old)
    assert time.monotonic() - t0 < 20
    assert not (tmp_path / "pid").exists()  # removed once the child had exited


def test_a_pid_file_of_another_process_is_no_stale_trainer(campaign, tmp_path):
    import os

    (tmp_path / "trainer.pid").write_text(f"{os.getpid()}\n")  # this test process: not an mvreg.train of the folder
    assert campaign.stop_stale_trainer(tmp_path) is None and not (tmp_path / "trainer.pid").exists()
