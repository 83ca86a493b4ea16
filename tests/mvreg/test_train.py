"""End-to-end training on a tiny phantom: checkpoints, exact resume, logs, CLI errors, Ctrl-C, 2-process DDP."""

import csv
import itertools
import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
import torch

from mvreg import training_config as C
from mvreg.train import build_parser, config_from_args, lr_factor, main, step_seed, train
from mvreg.train.stopping import TimeBudget

REPO = Path(__file__).resolve().parents[2]

# A tiny job: 32³ phantom, 32² DRRs, 2 samples × 2 views per step.
TINY = [
    "--device",
    "cpu",
    "--batch-size",
    "2",
    "--views",
    "2",
    "--image-size",
    "32",
    "--val-samples",
    "4",
    "--steps-per-epoch",
    "2",
    "--log-every",
    "1",
    "--set",
    "data.phantom_shape=32,32,32",
    "--set",
    "model.hidden=32",
    "--set",
    "optim.warmup_steps=1",
]


def _cfg(out, steps=4, extra=()):
    args = build_parser().parse_args([*TINY, "--out", str(out), "--steps", str(steps), *extra])
    return config_from_args(args)


def _rows(path):
    with open(path, newline="") as f:
        return list(csv.DictReader(f))


def _state(path):
    return torch.load(path, map_location="cpu", weights_only=False)


def test_lr_schedule_and_step_seeds():
    f = [lr_factor(s, 100, 10, 0.01) for s in range(100)]
    assert f[0] == pytest.approx(0.1) and f[9] == pytest.approx(1.0)
    assert f[10] == pytest.approx(1.0) and f[-1] == pytest.approx(0.01)
    assert all(a >= b for a, b in itertools.pairwise(f[10:]))  # monotone cosine decay after warm-up
    seeds = {step_seed(0, r, s) for r in range(4) for s in range(1000)}
    assert len(seeds) == 4000 and all(0 <= x < 2**63 for x in seeds)


def test_train_checkpoint_and_exact_resume(tmp_path):
    full = train(_cfg(tmp_path / "full"))
    assert full["step"] == 4 and not full["interrupted"]
    for name in (
        "last.pt",
        "model.pt",
        "config.toml",
        "metrics.jsonl",
        "train.csv",
        "val.csv",
        "summary.json",
    ):
        assert (tmp_path / "full" / name).is_file(), name
    assert not list((tmp_path / "full").glob(".*tmp*")), "temporary checkpoint files left behind"
    ck = _state(tmp_path / "full" / "last.pt")
    assert ck["step"] == 4 and ck["config"]["train"]["steps"] == 4
    assert {"model", "optimizer", "scheduler", "torch_rng", "reference"} <= set(ck)
    # the resolved config beside the checkpoints reads back to the run's config
    assert C.from_dict(C.load_config_file(tmp_path / "full" / "config.toml")) == C.from_dict(ck["config"])

    part = train(_cfg(tmp_path / "split"), stop_after=2)
    assert part["interrupted"] and part["step"] == 2
    assert _state(tmp_path / "split" / "last.pt")["step"] == 2
    stopped = json.loads((tmp_path / "split" / "summary.json").read_text())  # as docs/training.md says
    assert stopped["stopped_by"] == "stop_after" and stopped["interrupted"] and stopped["step"] == 2
    rest = train(_cfg(tmp_path / "split"), resume="auto")
    assert rest["step"] == 4

    a = _state(tmp_path / "full" / "last.pt")
    b = _state(tmp_path / "split" / "last.pt")
    assert b["step"] == 4
    for k in a["model"]:
        torch.testing.assert_close(b["model"][k], a["model"][k], atol=1e-6, rtol=1e-6, msg=k)
    # training changed the weights (the run is not a no-op): compare with the seeded initialisation
    from mvreg.model import PoseRegressor

    torch.manual_seed(0)
    init = PoseRegressor(hidden=32).state_dict()
    changed = [k for k in init if "out_" not in k and not torch.equal(init[k], a["model"][k])]
    assert len(changed) > 0.9 * len([k for k in init if "out_" not in k])
    # logs read as one uninterrupted run
    assert [int(r["step"]) for r in _rows(tmp_path / "split" / "train.csv")] == [1, 2, 3, 4]
    assert [int(r["step"]) for r in _rows(tmp_path / "split" / "val.csv")] == [0, 2, 4]
    full_val = _rows(tmp_path / "full" / "val.csv")
    split_val = _rows(tmp_path / "split" / "val.csv")
    for fa, fb in zip(full_val, split_val):
        assert float(fa["mtre_mm"]) == pytest.approx(float(fb["mtre_mm"]), rel=1e-4)
    for row in full_val:
        assert float(row["mtre_mm"]) > 0 and -1 <= float(row["ncc"]) <= 1
    # the Markdown report of the two runs: one curve row per validation step, one final row per run
    from mvreg import report

    runs = [report.load_run(tmp_path / "full"), report.load_run(tmp_path / "split")]
    curves = report.curves_table(runs).splitlines()
    assert len(curves) == 2 + 3 and curves[2].startswith("| 0 |")
    final = report.final_table(runs)
    assert "| full | cross-view (N=2) | 4 |" in final and "| split |" in final
    assert f"{float(full_val[-1]['mtre_mm']):.2f}" in final
    assert report.main([str(tmp_path / "nothing")]) == 2


def test_budget_reserves_time_for_validation_checkpoint_and_pending_steps():
    b = TimeBudget(t_start=100.0, seconds=60.0, distributed=False)
    b.validation_s, b.save_s = 5.0, 1.0
    b.paused(110.0)
    for t in (112.0, 114.0, 116.0):  # steps of 2 s
        b.step_done(t)
    assert b.step_s == pytest.approx(2.0)
    # 60 s budget: at t=150 (50 s used) a step (2 s) + validation (5) + checkpoint (1) = 8 s no longer fit
    assert not b.exhausted(151.0 - 10.0, steps_to_decision=0)  # 41 s used: 49 s to go
    assert not b.exhausted(151.0, steps_to_decision=0)  # 51 + 8 = 59 < 60
    assert b.exhausted(152.0, steps_to_decision=0)  # 52 + 8 = 60
    assert b.exhausted(148.0, steps_to_decision=2)  # under DDP, two more steps until the next decision


def test_time_budget_ends_the_run_cleanly_and_resumes(tmp_path):
    out = tmp_path / "budget"
    budget = 15.0  # room for setup and a few steps even on a loaded 2-core machine
    summary = train(_cfg(out, steps=100000), time_budget=budget)
    assert summary["stopped_by"] == "time_budget" and not summary["interrupted"]
    assert 1 <= summary["step"] < 100000
    # stopped early enough to validate and checkpoint inside the budget (slack for a busy machine's jitter)
    assert summary["elapsed_s"] <= budget + 2.0, summary["elapsed_s"]
    on_disk = json.loads((out / "summary.json").read_text())
    assert on_disk["stopped_by"] == "time_budget" and on_disk["time_budget_s"] == budget
    assert _state(out / "model.pt")["step"] == summary["step"] == _state(out / "last.pt")["step"]
    assert int(_rows(out / "val.csv")[-1]["step"]) == summary["step"]  # a validation of the final weights
    more = summary["step"] + 2
    rest = train(_cfg(out, steps=more), resume="auto", overrides={"train": {"steps": more}})
    assert rest["step"] == more and rest["stopped_by"] == "steps"
    assert main([*TINY, "--out", str(tmp_path / "bad"), "--time-budget", "0"]) == 2


def test_resume_rejects_changed_settings(tmp_path):
    train(_cfg(tmp_path / "r", steps=2))
    with pytest.raises(C.ConfigError, match="train.batch_size"):
        train(
            _cfg(tmp_path / "r", steps=4, extra=["--batch-size", "3"]),
            resume="auto",
            overrides={"train": {"batch_size": 3}},
        )
    with pytest.raises(FileNotFoundError, match="checkpoint"):
        train(_cfg(tmp_path / "nothing"), resume="auto")


def test_cli_errors_before_training(tmp_path, capsys):
    assert main([*TINY, "--out", str(tmp_path / "x"), "--print-config"]) == 0
    assert "[train]" in capsys.readouterr().out
    assert main(["--volume", str(tmp_path / "missing.nii.gz"), "--out", str(tmp_path / "x")]) == 2
    assert "not found" in capsys.readouterr().err
    bad = tmp_path / "bad.toml"
    bad.write_text("[train]\nstep = 3\n")
    assert main(["--config", str(bad)]) == 2
    assert "unknown key train.step" in capsys.readouterr().err
    import nibabel as nib

    data = np.zeros((16, 16, 16), np.float32)
    data[1, 2, 3] = np.nan
    nib.save(nib.Nifti1Image(data, np.eye(4)), str(tmp_path / "nan.nii.gz"))
    assert main([*TINY, "--volume", str(tmp_path / "nan.nii.gz"), "--out", str(tmp_path / "y")]) == 2
    assert "NaN" in capsys.readouterr().err
    lm = tmp_path / "lm.csv"
    lm.write_text("FH-l,0,0,0\nNOSE-TIP,1,1,900\n")  # any names; the error names the one outside
    assert main([*TINY, "--landmarks", str(lm), "--out", str(tmp_path / "z")]) == 2
    assert "NOSE-TIP [1.0, 1.0, 900.0]" in capsys.readouterr().err
    lm.write_text("FH-l,0,0,900\n")
    assert main([*TINY, "--landmarks", str(lm), "--out", str(tmp_path / "z")]) == 2
    assert "outside the volume" in capsys.readouterr().err
    assert not (tmp_path / "z" / "last.pt").exists()
    assert main([*TINY, "--stop-after", "0", "--out", str(tmp_path / "z")]) == 2
    assert "--stop-after must be >= 1" in capsys.readouterr().err
    if not torch.cuda.is_available():
        assert main([*TINY, "--device", "cuda", "--out", str(tmp_path / "z")]) == 2
        assert "CUDA is not available" in capsys.readouterr().err


def test_ctrl_c_writes_a_checkpoint(tmp_path):
    out = tmp_path / "sig"
    cmd = [sys.executable, "-m", "mvreg.train", *TINY, "--steps", "100000", "--out", str(out)]
    proc = subprocess.Popen(cmd, cwd=REPO, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    lines = []
    deadline = time.time() + 120
    try:
        for line in proc.stdout:
            lines.append(line)
            if line.startswith("[train] step"):
                proc.send_signal(signal.SIGINT)
                break
            assert time.time() < deadline, "".join(lines)
        rest, _ = proc.communicate(timeout=120)
    finally:
        if proc.poll() is None:
            proc.kill()
    lines.append(rest)
    assert proc.returncode == 130, "".join(lines)
    ck = _state(out / "last.pt")
    assert 1 <= ck["step"] < 100000
    assert "stopped at step" in "".join(lines)
    summary = json.loads((out / "summary.json").read_text())
    assert summary["stopped_by"] == "signal" and summary["step"] == ck["step"]


def test_ddp_two_processes_stay_in_sync(tmp_path):
    out = tmp_path / "ddp"
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    cmd = [
        sys.executable,
        "-m",
        "torch.distributed.run",
        "--standalone",
        "--nproc_per_node",
        "2",
        "-m",
        "mvreg.train",
        *TINY,
        "--val-samples",
        "5",  # uneven validation shards (3 + 2): must not hang
        "--steps",
        "3",
        "--out",
        str(out),
    ]
    res = subprocess.run(cmd, cwd=REPO, capture_output=True, text=True, timeout=300, env=env, check=False)
    assert res.returncode == 0, res.stdout[-3000:] + res.stderr[-3000:]
    replicas = json.loads((out / "ddp_replicas.json").read_text())
    assert [r["rank"] for r in replicas] == [0, 1]
    assert replicas[0]["sum"] == replicas[1]["sum"] and replicas[0]["sumsq"] == replicas[1]["sumsq"]
    ck = _state(out / "last.pt")
    assert ck["step"] == 3 and ck["world_size"] == 2
    sums = [float(p.double().sum()) for k, p in ck["model"].items() if k not in ("out_scale", "out_bias")]
    assert len(sums) == len(replicas[0]["sum"])
    np.testing.assert_allclose(sums, replicas[0]["sum"], rtol=1e-12, atol=1e-9)
    assert "2 process(es)" in res.stdout


@pytest.mark.cuda
def test_train_on_cuda_with_amp(tmp_path):
    cfg = _cfg(tmp_path / "gpu", steps=3, extra=["--device", "cuda", "--amp"])
    summary = train(cfg)
    assert summary["step"] == 3 and summary["views_per_s"] > 0
    ck = _state(tmp_path / "gpu" / "last.pt")
    assert all(torch.isfinite(v).all() for v in ck["model"].values() if v.is_floating_point())
    rows = _rows(tmp_path / "gpu" / "val.csv")
    assert [int(r["step"]) for r in rows] == [0, 2, 3]


def test_steps_below_the_warmup_warn(tmp_path, capsys):
    train(_cfg(tmp_path / "w", steps=2, extra=("--set", "optim.warmup_steps=5")))
    assert "--steps 2 is below the 5 warm-up steps" in capsys.readouterr().out
    train(_cfg(tmp_path / "ok", steps=2))
    assert "warm-up" not in capsys.readouterr().out
