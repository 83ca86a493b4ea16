"""Smoke test of benchmarks/drr_speed.py: a tiny CPU run writes the JSON rows the docs are built from."""

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from tests._benchmarks import ROOT
from tests._benchmarks import load_benchmark as _load


@pytest.fixture(scope="module")
def drr_speed():
    return _load("drr_speed")


@pytest.fixture(scope="module")
def renderers(drr_speed):
    """The workload and renderer adapters, the very module drr_speed.py times with."""
    return sys.modules["_renderers"]


def test_drr_speed_tiny_cpu_run_writes_expected_rows(drr_speed, tmp_path):
    out = tmp_path / "bench.json"
    argv = [
        "--device",
        "cpu",
        "--synthetic",
        "--volume-shape",
        "32,32,32",
        "--volume-spacing",
        "8,8,8",
        "--sizes",
        "32",
        "--batches",
        "1",
        "--repeats",
        "2",
        "--warmup",
        "1",
        "--methods",
        "siddon,trilinear",
        "--json",
        str(out),
        "--fail-on-error",
    ]
    returned = drr_speed.main(argv)
    data = json.loads(out.read_text())
    assert data["schema"] == "drr_speed/1"
    assert data["device"] == "cpu"
    assert data["workload"]["shape"] == [32, 32, 32]
    for key in ("cpu_model", "logical_cores", "usable_cores"):
        assert key in data["machine"]
    assert "hostname" not in json.dumps(data["machine"]).lower()
    assert data["versions"]["torch"]
    assert "commit" in data["git"]
    assert len(returned["rows"]) == len(data["rows"])

    warp = [r for r in data["rows"] if r["renderer"] == "warp_drr"]
    expected = {(m, 32, 1, mode) for m in ("siddon", "trilinear") for mode in ("forward", "forward+backward")}
    assert {(r["method"], r["size"], r["batch"], r["mode"]) for r in warp} == expected
    for r in warp:
        assert r["status"] == "ok", r
        assert r["n"] == 2 and len(r["times_ms"]) == 2
        assert 0 < r["min_ms"] <= r["median_ms"] <= r["max_ms"]
        assert r["peak_kind"] in ("rss_hwm_growth", "ru_maxrss_growth")
        assert r["floor_fraction"] is None or r["floor_fraction"] > 0

    # project() on explicit rays, beside each module row, with its time over the module's.
    proj = [r for r in data["rows"] if r["renderer"] == "warp_drr.project"]
    assert {(r["method"], r["size"], r["batch"], r["mode"]) for r in proj} == expected
    assert all(r["status"] == "ok" for r in proj), proj
    vs = [c["vs_module"] for c in data["comparisons"] if c["renderer"] == "warp_drr.project"]
    assert len(vs) == len(expected) and all(v > 0 for v in vs)

    # project() with its defaults (check=True): the same rows, compared with the module too.
    checked = [r for r in data["rows"] if r["renderer"] == "warp_drr.project+check"]
    assert {(r["method"], r["size"], r["batch"], r["mode"]) for r in checked} == expected
    assert all(r["status"] == "ok" and r["pose_backward"] is None for r in checked), checked

    dd_rows = [r for r in data["rows"] if r["renderer"] == "diffdrr"]
    assert len(data["comparisons"]) == 3 * len(expected)
    if data["diffdrr"]["available"]:
        assert {(r["method"], r["size"], r["batch"], r["mode"]) for r in dd_rows} == expected
        assert all(r["status"] == "ok" for r in dd_rows), dd_rows
        assert all(c["speedup"] and c["speedup"] > 0 for c in data["comparisons"])
        siddon = [s for s in data["sanity"] if s["method"] == "siddon"]
        assert siddon and siddon[0]["status"] == "ok"
        # Same rays, same values: the two exact renderers agree to float32 round-off.
        assert siddon[0]["rel_l2"] < 1e-3, siddon[0]
    else:
        assert dd_rows == []
        assert all(c["diffdrr_status"] == "not run" and c["speedup"] is None for c in data["comparisons"])


def test_pose_mapping_is_a_proper_rotation(renderers):
    import numpy as np

    E = renderers.diffdrr_poses(3, 510.0, 0, 5.0, 10.0)
    T = renderers.warp_poses(E)
    for t, e in zip(T, E):
        R = t[:3, :3]
        assert np.allclose(R.T @ R, np.eye(3), atol=1e-12)
        assert np.isclose(np.linalg.det(R), 1.0)
        assert np.allclose(t[:3, 3], e[:3, 3])  # the source stays where DiffDRR puts it
    # AP pose: the warp camera looks along world -y (posterior), columns run along world -x.
    assert np.allclose(T[0, :3, 2], [0, -1, 0]) and np.allclose(T[0, :3, 0], [-1, 0, 0])


def test_drr_speed_records_oom_per_configuration(drr_speed, tmp_path, monkeypatch):
    import torch

    render = drr_speed.WarpRenderer.render

    def render_or_oom(self, pose):
        if pose.shape[0] == 2:
            raise torch.OutOfMemoryError("CUDA out of memory. Tried to allocate 80.00 GiB (simulated)")
        return render(self, pose)

    monkeypatch.setattr(drr_speed.WarpRenderer, "render", render_or_oom)
    out = tmp_path / "oom.json"
    drr_speed.main(
        [
            "--device",
            "cpu",
            "--synthetic",
            "--volume-shape",
            "16,16,16",
            "--volume-spacing",
            "16,16,16",
            "--sizes",
            "16",
            "--batches",
            "1,2",
            "--repeats",
            "1",
            "--warmup",
            "1",
            "--methods",
            "siddon",
            "--renderers",
            "warp_drr",
            "--json",
            str(out),
            "--fail-on-error",
        ]
    )
    rows = json.loads(out.read_text())["rows"]
    status = {(r["batch"], r["mode"]): r["status"] for r in rows}
    assert status == {
        (1, "forward"): "ok",
        (1, "forward+backward"): "ok",
        (2, "forward"): "OOM",
        (2, "forward+backward"): "OOM",
    }
    assert all(r["median_ms"] is None for r in rows if r["status"] == "OOM")


# ----------------------------------------------------------------------------------------------------------
# benchmarks/gpu_campaign.py: its bookkeeping, and a whole CPU rehearsal
# ----------------------------------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def campaign():
    return _load("gpu_campaign")


def _comparison(mode, speedup, memory_ratio, floor_fraction, size=256, batch=8, ms=1.0, tile=0,
                pose_backward=None, dtype="float32", host_ms=None):
    return {
        "renderer": "warp_drr", "method": "siddon", "size": size, "batch": batch, "mode": mode, "dtype": dtype,
        "speedup": speedup, "memory_ratio": memory_ratio, "warp_floor_fraction": floor_fraction,
        "warp_status": "ok", "diffdrr_status": "ok", "warp_median_ms": ms,
        "diffdrr_median_ms": None if speedup is None else speedup * ms, "tile": tile,
        "pose_backward": pose_backward, "warp_host_ms": host_ms,
    }


def test_campaign_targets_compare_measured_values_with_thresholds(campaign):
    fb = "forward+backward"
    results = {
        "drr_speed": {"chunks": [{"comparisons": [
            _comparison("forward", 160.0, 60.0, 0.8, ms=0.5, tile=0),  # met
            _comparison("forward", 80.0, 60.0, 0.4, ms=1.0, tile=16),  # the slower mapping: not the one judged
            _comparison(fb, 90.0, 40.0, 0.2, ms=2.0, pose_backward="auto"),  # none met
            _comparison(fb, 30.0, 40.0, 0.1, ms=1.5, pose_backward="traverse"),  # not the default backward
            _comparison(fb, None, None, None, size=1536, batch=1, ms=7.5),
            _comparison(fb, None, None, None, size=256, batch=1, ms=0.4, pose_backward="auto", host_ms=0.1),
            _comparison(fb, None, None, None, ms=1.2, dtype="float16"),
        ]}]},
        "train_speed": {"records": [{"rows": [
            {"loss": "cross-view", "image_size": 256, "views_per_s": 1600.0, "paper_schedule_s": 250.0},
            {"loss": "cross-view", "image_size": 128, "views_per_s": 9000.0, "paper_schedule_s": 44.0},
        ]}]},
        "register_speed": {"rows": [
            {"similarity": "ncc", "iterations": 500, "image_size": 256, "views": 2, "median_ms": 400.0},
            {"similarity": "mncc", "iterations": 500, "image_size": 256, "views": 2, "median_ms": 1300.0},
            {"similarity": "ncc", "iterations": 10, "image_size": 32, "views": 2, "median_ms": 5.0},
        ]},
    }
    got = {t["target"]: t for t in campaign.targets(results)}
    fwd, bwd = "Siddon 256² B8 forward", "Siddon 256² B8 forward + pose backward"
    assert got[fwd]["verdict"] == "met" and "rows" in got[fwd]["note"]
    assert got[f"{fwd}: DiffDRR time / warp_drr time"]["verdict"] == "met"
    assert got[f"{fwd}: time / bandwidth floor"]["measured"] == 1.25
    assert got[f"{fwd}: time / bandwidth floor"]["verdict"] == "met"
    assert got[bwd]["measured"] == "2 ms" and got[bwd]["verdict"] == "NOT met"
    assert got[f"{bwd}: DiffDRR time / warp_drr time"]["verdict"] == "NOT met"
    assert got[f"{bwd}: time / bandwidth floor"]["verdict"] == "NOT met"
    assert got["Siddon 1536² B1 forward + pose backward"]["verdict"] == "met"
    assert got["Siddon 256² B1 forward + pose backward, end to end"]["verdict"] == "NOT met"
    assert got["Siddon 256² B1 forward + pose backward: host time per call"]["verdict"] == "met"
    assert got["float16 storage, Siddon 256² B8 forward + backward / float32"]["measured"] == 0.6
    assert got["bfloat16 storage, Siddon 256² B8 forward + backward / float32"]["verdict"] == "not measured"
    mem = got["peak memory DiffDRR / warp_drr, the worst row where DiffDRR fits"]
    assert mem["measured"] == 40.0 and mem["verdict"] == "NOT met"
    views = got["training views/s at 256² (renders included), best step variant"]
    assert views["measured"] == 1600 and views["verdict"] == "met"  # the 128² row does not count
    reg = [t for t in got.values() if t["target"].startswith("fine registration")]
    assert [t["verdict"] for t in reg] == ["met", "NOT met"]  # the 10-iteration row is another configuration
    assert got["fine median 3D mTRE, cross-view"]["verdict"] == "not measured"
    assert all(t["verdict"] == "not measured" for t in campaign.targets(results, rehearsal=True))


def test_campaign_reads_junit_reports(campaign, tmp_path):
    xml = tmp_path / "r.xml"
    xml.write_text(
        '<testsuites><testsuite name="pytest">'
        '<testcase classname="tests.a" name="test_ok" time="0.5"/>'
        '<testcase classname="tests.a" name="test_bad" time="1.0"><failure message="boom">trace</failure></testcase>'
        '<testcase classname="tests.b" name="test_skip" time="0"><skipped message="no GPU"/></testcase>'
        "</testsuite></testsuites>"
    )
    rows = campaign.parse_junit(xml)
    assert [(r["test"], r["outcome"]) for r in rows] == [
        ("tests.a::test_ok", "passed"), ("tests.a::test_bad", "failed"), ("tests.b::test_skip", "skipped")
    ]
    assert rows[1]["message"].startswith("boom") and rows[0]["time_s"] == 0.5


def test_campaign_reads_a_cut_verbose_pytest_log(campaign, tmp_path):
    log = tmp_path / "cuda_tests.log"
    log.write_text(
        "tests/warp_drr/test_cuda.py::test_a[siddon] PASSED [  4%]\n"
        "tests/warp_drr/test_cuda.py::test_b FAILED [  8%]\n"
        "some other line\n"
        "tests/mvreg/test_train.py::test_c SKIPPED (needs a GPU) [ 12%]\n"
    )
    rows = campaign.parse_verbose_log(log)
    assert [(r["test"].split("::")[1], r["outcome"]) for r in rows] == [
        ("test_a[siddon]", "passed"), ("test_b", "failed"), ("test_c", "skipped")
    ]
    assert campaign.parse_verbose_log(tmp_path / "missing.log") == []


def test_campaign_command_stops_at_its_deadline(campaign, tmp_path):
    import time

    cmd = campaign.Command("sleeper", [sys.executable, "-c", "import time; print('started', flush=True); time.sleep(60)"])
    t0 = time.monotonic()
    rec = campaign.run_command(cmd, time.monotonic() + 2.0, tmp_path)
    assert rec["status"] == "timeout" and time.monotonic() - t0 < 20
    assert "started" in rec["tail"]
    assert campaign.run_command(cmd, time.monotonic() - 1, tmp_path)["status"] == "not run"


def test_campaign_cpu_rehearsal_runs_every_step(tmp_path):
    """The whole campaign at tiny sizes on the CPU: every step runs and leaves its JSON and summary section."""
    import subprocess

    out, work = tmp_path / "out", tmp_path / "work"
    cmd = [sys.executable, str(ROOT / "benchmarks" / "gpu_campaign.py"), "--device", "cpu", "--rehearsal",
           "--out", str(out), "--work", str(work), "--budget-s", "600"]
    res = subprocess.run(cmd, cwd=ROOT, capture_output=True, text=True, timeout=900, check=False)
    assert res.returncode == 0, res.stdout[-4000:] + res.stderr[-2000:]
    doc = json.loads((out / "campaign.json").read_text())
    assert list(doc["done"]) == ["cuda_tests", "drr_speed", "train_speed", "register_speed", "train_eval"]
    assert all(d["status"] == "ok" for d in doc["done"].values()), doc["done"]
    files = sorted(p.name for p in out.iterdir())
    assert len(files) <= 8 and "summary.md" in files, files
    cuda = json.loads((out / "cuda_tests.json").read_text())
    assert cuda["tests"] and {t["outcome"] for t in cuda["tests"]} <= {"passed", "skipped"}
    drr = json.loads((out / "drr_speed.json").read_text())
    assert [c["chunk"] for c in drr["chunks"]] == ["target", "trilinear", "half"]
    train = json.loads((out / "train_speed.json").read_text())
    rows = [r for rec in train["records"] for r in rec["rows"]]
    assert rows and all(r["peak_rss_bytes"] > 100e6 and r["peak_device_bytes"] is None for r in rows)
    te = json.loads((out / "train_eval.json").read_text())
    assert set(te["runs"]) == {"cross", "diffpose", "single"}
    assert te["evaluation"]["summary"]["methods"]
    text = (out / "summary.md").read_text()
    for heading in ("## cuda_tests", "## drr_speed", "## train_speed", "## register_speed", "## train_eval",
                    "## targets"):
        assert heading in text


@pytest.mark.parametrize("method", ["siddon", "trilinear"])
def test_project_row_renders_the_module_image(drr_speed, renderers, method):
    """The project() row times the same rays, method and sampling as the module row."""
    import numpy as np
    import torch

    args = drr_speed.build_parser().parse_args(
        ["--device", "cpu", "--synthetic", "--volume-shape", "24,20,16", "--volume-spacing", "8,8,8"]
    )
    drr_speed._finish_args(args)
    wl = renderers.load_workload(args)
    E = renderers.diffdrr_poses(2, args.sdr, 0, 5.0, 10.0)
    cfg = (wl, torch.device("cpu"), 12, 40.0, args.sdd, method, torch.float32, 2.0)
    module, project = renderers.WarpRenderer(*cfg), renderers.ProjectRenderer(*cfg)
    with torch.no_grad():
        a = module.render(module.pose(E))
        b = project.render(project.pose(E))
    assert a.shape == b.shape == (2, 1, 12, 12) and float(a.abs().max()) > 0
    np.testing.assert_allclose(b.numpy(), a.numpy(), rtol=1e-5, atol=1e-5 * float(a.abs().max()))


def test_drr_speed_times_each_pose_backward(drr_speed, tmp_path):
    out = tmp_path / "bench.json"
    argv = ["--device", "cpu", "--synthetic", "--volume-shape", "16,16,16", "--volume-spacing", "8,8,8",
            "--sizes", "16", "--batches", "2", "--repeats", "1", "--warmup", "1", "--methods", "siddon",
            "--renderers", "warp_drr", "--pose-backward", "auto,traverse", "--json", str(out), "--fail-on-error"]
    drr_speed.main(argv)
    rows = json.loads(out.read_text())["rows"]
    assert sorted((r["mode"], r["pose_backward"]) for r in rows) == [
        ("forward", None), ("forward+backward", "auto"), ("forward+backward", "traverse")]
    assert all(r["status"] == "ok" for r in rows)


def test_campaign_names_the_ct_of_its_registration_targets(campaign):
    ev = {"summary": {"methods": ["cross-view"], "total": {"cross-view": {
        "coarse": {"mtre_3d_mm": {"median": 4.0}}, "fine": {"mtre_3d_mm": {"median": 0.7}}}}}}
    phantom = {t["target"]: t for t in campaign.targets({"train_eval": {"ct": "built-in phantom", "evaluation": ev}})}
    assert phantom["coarse (regressor) median 3D mTRE, cross-view"]["verdict"] == "met"
    chest = {t["target"]: t for t in campaign.targets({"train_eval": {"ct": "/data/cxr.nii.gz", "evaluation": ev}})}
    assert chest["fine median 3D mTRE, cross-view [cxr.nii.gz]"]["verdict"] == "NOT met"
    assert not any(name.startswith("fine median") and "[" not in name for name in chest)


def test_campaign_landmarks_need_a_volume(tmp_path):
    lm = ROOT / "benchmarks" / "data" / "diffdrr_chest_landmarks.csv"
    cmd = [sys.executable, str(ROOT / "benchmarks" / "gpu_campaign.py"), "--device", "cpu", "--out", str(tmp_path),
           "--landmarks", str(lm)]
    proc = subprocess.run(cmd, capture_output=True, text=True, timeout=120)
    assert proc.returncode != 0 and "--landmarks needs --volume" in proc.stderr
    missing = subprocess.run(cmd + ["--volume", str(tmp_path / "none.nii.gz")], capture_output=True, text=True,
                             timeout=120)
    assert missing.returncode != 0 and "not found" in missing.stderr


def test_chest_ct_landmarks_lie_in_the_chest_ct():
    """The committed landmarks of DiffDRR's chest CT: twelve named points inside its field of view (its affine and
    shape restated from the file: 512 x 512 x 133, 0.703125 x 0.703125 x 2.5 mm, x mirrored)."""
    from mvreg.data import load_landmarks

    marks = load_landmarks(ROOT / "benchmarks" / "data" / "diffdrr_chest_landmarks.csv")
    assert len(marks) == 12 and "T8" in marks
    affine = np.array([[-0.703125, 0, 0, 166.0], [0, 0.703125, 0, -187.59687805], [0, 0, 2.5, -340.0],
                       [0, 0, 0, 1]])
    for name, p in marks.items():
        ijk = np.linalg.solve(affine, np.append(p.numpy(), 1.0))[:3]
        assert np.all(ijk > 0) and np.all(ijk < np.array([511, 511, 132])), name
    spine = np.stack([marks[n].numpy() for n in ("T1", "T4", "T8", "T12", "L2")])
    assert np.all(np.diff(spine[:, 2]) < 0)  # head to feet along the spine


def test_pipeline_tiny_cpu_run_trains_predicts_refines_and_reports(tmp_path):
    pipeline = _load("pipeline")
    out = tmp_path / "pipe"
    argv = ["--device", "cpu", "--pairs", "1", "--train-steps", "2", "--train-size", "32", "--train-phantom", "32",
            "--train-batch", "2", "--out", str(out), "--preset", "robust",
            "--", "--iterations", "6", "--levels", "2,1", "--restarts", "0", "--set", "register.global_search.candidates=4",
            "--set", "register.global_search.rounds=1", "--set", "register.global_search.scale=2", "--set", "register.local.similarity.patch_size=5"]  # fmt: skip
    got = pipeline.main(argv)
    data = json.loads((out / "pipeline.json").read_text())
    assert data["schema"] == "pipeline/1" and data["device"] == "cpu"
    assert data["config"]["trained"]["steps"] == 2 and (out / "train" / "model.pt").is_file()
    assert data["config"]["extra"][:2] == ["--iterations", "6"] and "global stage 4 x 1" in got["registration"]
    assert [r["stage"] for r in data["rows"]] == ["coarse", "fine"]
    for r in data["rows"]:
        assert r["n"] == 2 and r["pairs"] == 1
        assert r["median"] >= 0 and r["p90"] >= r["median"] and r["mean"] > 0
        assert 0 <= r["under_1mm_pct"] <= 100 and 0 <= r["over_10mm_pct"] <= 100
        assert r["wall_per_pair_s"] > 0
    assert got["wall_per_pair_s"] == pytest.approx(sum(r["wall_per_pair_s"] for r in data["rows"]))
    assert "X-rays rendered by warp_drr" in data["table"] and "trained here" in data["table"]
    # the per-view numbers come from mvreg.evaluate's results, whose fine rows carry the same distribution
    views = json.loads((out / "evaluate" / "results.json").read_text())["views"]
    fine = sorted(v["mtre_3d_mm"] for v in views if v["stage"] == "fine")
    assert data["rows"][1]["median"] == pytest.approx(sum(fine) / 2)
    assert all(0 <= v["body_coverage"] <= 1 for v in views)
    # the same final poses scored again by each verification measure: the recorded one reproduces the run's
    scores = _load("verification_scores").main(["--results", str(out / "evaluate" / "results.json"),
                                                "--measures", "mncc,mncc_fg,gc", "--sizes", "0,16"])  # fmt: skip
    assert scores["recorded_measure"] == "mncc" and scores["recorded_measure_max_diff"] < 1e-5
    assert set(scores["separation"]) == {"mncc", "mncc_fg", "gc", "mncc@16", "mncc_fg@16", "gc@16"}
    sep = scores["separation"]["mncc"]["all views"]
    assert sep["under_1mm"] + sep["over_10mm"] <= 2 and len(sep["sweep"]) == len(_load("verification_scores").THRESHOLDS)
    assert len(scores["views"]) == 2 and (out / "evaluate" / "verification_scores.json").is_file()


def test_pipeline_distribution_statistics():
    d = _load("pipeline").distribution([0.5, 2.0, 20.0, 0.2])
    assert d["n"] == 4 and d["median"] == pytest.approx(1.25) and d["mean"] == pytest.approx(5.675)
    assert d["under_1mm_pct"] == 50 and d["over_10mm_pct"] == 25
    assert d["p90"] == pytest.approx(14.6)  # linear between the order statistics


def test_pipeline_flag_counts_tell_flagged_failures_from_false_alarms_and_misses():
    pipeline = _load("pipeline")
    rec = [(0.1, False), (0.3, True), (25.0, True), (80.0, True), (40.0, False), (float("nan"), True)]
    got = pipeline.flag_counts([{"mtre_3d_mm": e, "low_similarity": f} for e, f in rec])
    assert got == {"flagged": 4, "flagged_over_10mm": 3, "flagged_under_1mm": 1, "over_10mm_unflagged": 1}
    assert "4 views (3 over 10 mm, 1 under 1 mm)" in pipeline.flag_line(got)
    none = pipeline.flag_counts([{"mtre_3d_mm": 1.0, "low_similarity": None}])
    assert none["flagged"] is None and "no retries" in pipeline.flag_line(none)


def test_pipeline_status_counts_tell_far_views_called_ok_and_captured_views_flagged():
    pipeline = _load("pipeline")
    rec = [(0.1, "ok", 0.9), (0.3, "warning", 0.55), (25.0, "ok", 0.4), (80.0, "warning", 0.5),
           (float("nan"), "failed", None), (5.0, "ok", 0.7)]  # fmt: skip
    got = pipeline.status_counts([{"mtre_3d_mm": e, "status": st, "verification_score": v} for e, st, v in rec])
    assert got == {"over_10mm_ok": 1, "under_1mm_flagged": 1, "verification_under_1mm": [0.55, 0.9],
                   "verification_over_10mm": [0.4, 0.5]}  # fmt: skip
    line = pipeline.status_line(got)
    assert "over 10 mm reported ok: 1" in line and "under 1 mm 0.550-0.900" in line


def test_campaign_train_plan_uses_the_measured_rate_else_the_given_one(campaign, tmp_path):
    ctx = campaign.Context(device="cuda", rehearsal=False, work=tmp_path, python=sys.executable, pairs=2)
    assert campaign._train_plan(ctx, 100.0) == (300, 30)  # no rate known: 5 steps/s
    ctx.train_rate = 60.0
    assert campaign._train_plan(ctx, 100.0) == (3600, 360)
    ctx.results["train_speed"] = {"records": [{"rows": [{"loss": "cross-view", "median_ms": 10.0}]}]}
    assert campaign._train_plan(ctx, 100.0) == (6000, 600)  # a measurement beats the given rate
    assert campaign._train_plan(ctx, 1e6)[0] == 25_000  # never beyond the paper's schedule


def test_temporal_pairs_rows_sweep_and_variant_parsing():
    tp = _load("temporal_pairs")
    fine = [(0.1, "ok", 0.95), (0.5, "warning", 0.81), (30.0, "warning", 0.6), (400.0, "ok", 0.85),
            (float("nan"), "failed", None), (3.0, "ok", 0.9)]  # fmt: skip
    recs = [{"stage": "fine", "counted": True, "pair": k // 2, "mtre_3d_mm": e, "status": st,
             "verification_score": v, "wall_per_pair_s": 2.0} for k, (e, st, v) in enumerate(fine)]  # fmt: skip
    recs += [{**r, "stage": "coarse", "mtre_3d_mm": 50.0, "status": "ok"} for r in recs]
    row = tp.variant_row("x", ["--preset", "global"], recs, 9.0)
    assert (row["views"], row["pairs"], row["flagged"], row["over_10mm_ok"], row["under_1mm_flagged"]) == (6, 3, 3, 1, 1)
    assert row["coarse"]["median"] == 50.0 and row["fine"]["under_1mm_pct"] == pytest.approx(100 * 2 / 6)
    sweep = {s["threshold"]: s for s in row["sweep"]}
    # far views: 0.6, 0.85 and the NaN one (no score); captured: 0.95, 0.81
    assert (sweep[0.8]["over_10mm_passed"], sweep[0.8]["under_1mm_flagged"]) == (1, 0)
    assert (sweep[0.9]["over_10mm_passed"], sweep[0.9]["under_1mm_flagged"]) == (0, 1)
    assert sweep[0.9]["over_10mm"] == 3 and sweep[0.9]["under_1mm"] == 2
    table = tp.format_tables([row], [{"variant": "y", "status": "not run (budget)"}])
    assert "not run (budget)" in table and "0/3 missed, 1/2 false" in table
    got = tp.parse_variants("default,global", ["g2=--preset global --set retries.count=1"])
    assert [n for n, _ in got] == ["default", "global", "g2"] and got[2][1][-1] == "retries.count=1"
    for bad, extra in (("nope", []), ("default", ["noequals"]), ("global", ["global=--preset paper"])):
        with pytest.raises(SystemExit):
            tp.parse_variants(bad, extra)
    args = tp.build_parser().parse_args(["--checkpoint", "m.pt", "--volume", "ct.nii", "--sim-bone", "2.5"])
    cmd = tp.pipeline_command(args, "g2", got[2][1], ["--work-size", "32"], Path("o"))
    k = cmd.index("--")
    assert cmd[cmd.index("--preset") + 1] == "global" and cmd.index("--preset") < k
    assert cmd[cmd.index("--sim-bone") + 1] == "2.5" and "--gamma" not in cmd  # only the physics given
    assert cmd[k + 1 :] == ["--volume", "ct.nii", "--set", "retries.count=1", "--work-size", "32"]


def test_temporal_pairs_tiny_cpu_run_compares_variants_on_the_same_pairs(tmp_path):
    ckpt = _load("pipeline").quick_train(tmp_path / "train", steps=2, size=32, phantom=32, batch=2, device="cpu")
    out = tmp_path / "tp"
    tiny = ["--iterations", "4", "--levels", "1", "--set", "global_search.candidates=4", "--set",
            "global_search.rounds=1", "--set", "local.similarity.patch_size=5"]  # fmt: skip
    got = _load("temporal_pairs").main(
        ["--checkpoint", str(ckpt), "--pairs", "1", "--device", "cpu", "--threads", "1", "--out", str(out),
         "--variants", "default", "--variant", "loose=--preset global --set checks.verify_below=-1", "--", *tiny]
    )  # fmt: skip
    assert [r["variant"] for r in got["rows"]] == ["default", "loose"] and not got["skipped"]
    doc = json.loads((out / "temporal_pairs.json").read_text())
    assert doc["schema"] == "temporal_pairs/1" and doc["pairs"] == 1
    a, b = doc["rows"]
    assert a["coarse"] == b["coarse"]  # the same pairs and estimates for every variant
    assert a["views"] == b["views"] == 2 and b["flagged"] >= 0
    views = [json.loads(line) for line in (out / "views.jsonl").read_text().splitlines()]
    assert {v["variant"] for v in views} == {"default", "loose"} and len(views) == 8  # 2 views x 2 stages x 2
    assert all(v["verification_score"] is not None for v in views if v["stage"] == "fine")
    assert "verification threshold" in (out / "summary.md").read_text()
    # the sweep reads each variant's own verification measure: temporal's gc, global's mncc
    assert (a["verify_measure"], b["verify_measure"]) == ("gc", "mncc")
    assert "default (gc)" in (out / "summary.md").read_text()


def test_volume_reads_tiny_cpu_run_compares_texture_with_array(tmp_path):
    """The texture rows render the array rows' images (exact texels), trilinear_texture within rounding on the CPU
    (Warp's software filter), and the JSON holds every row."""
    volume_reads = _load("volume_reads")
    out = tmp_path / "vr.json"
    volume_reads.main(["--device", "cpu", "--volume-shape", "16,16,12", "--volume-spacing", "8,8,10", "--sizes",
                       "12", "--batches", "2", "--dtypes", "float32", "--repeats", "1", "--warmup", "1",
                       "--json", str(out)])
    rows = json.loads(out.read_text())["rows"]
    kinds = {(r["method"], r["reads"]) for r in rows}
    assert kinds == {("siddon", "array"), ("siddon", "texture"), ("trilinear", "array"), ("trilinear", "texture"),
                     ("trilinear_texture", "texture")}
    assert all("error" not in r and r["forward_ms"] > 0 and r["forward_backward_ms"] > 0 for r in rows)
    diffs = {r["method"]: r["max_rel_diff_vs_array"] for r in rows if r["reads"] == "texture"}
    assert diffs["siddon"] == 0.0 and diffs["trilinear"] == 0.0 and diffs["trilinear_texture"] < 1e-5
