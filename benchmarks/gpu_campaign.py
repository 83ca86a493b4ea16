"""One command, one short GPU window: every GPU number this project claims, written step by step.

    python benchmarks/gpu_campaign.py --out runs/campaign --budget-s 540
    python benchmarks/gpu_campaign.py --out runs/campaign --only drr_speed,train_speed
    python benchmarks/gpu_campaign.py --device cpu --rehearsal --out /tmp/campaign --budget-s 240   # CPU rehearsal

Steps, in this order (``--only`` / ``--skip`` pick them):

  cuda_tests      ``pytest -m cuda`` on the checkout, one result per test
  drr_speed       ``benchmarks/drr_speed.py`` in chunks, the targeted rows first: Siddon and trilinear, 128² to
                  1536², batches 1, 8, 32, forward and forward + backward, float32 and float16 storage, DiffDRR
                  0.6.1 beside where it imports and fits (out of memory is recorded as OOM)
  train_speed     ``benchmarks/train_speed.py`` at 256², 8 samples per step, the cross-view model, the ablation
                  and DiffPose's recipe, on the phantom and, with ``--volume``, on that CT too (``--ct``)
  register_speed  ``benchmarks/register_speed.py``: 500 iterations of a 2-view pair at 256²
  train_eval      with what is left: ``python -m mvreg.train --preset gpu --time-budget S`` cross-view and
                  single-view, then ``python -m mvreg.evaluate`` of both on simulated pairs (Tables I and II)

Two more steps run only when ``--only`` names them, one model per command, for windows too short for the
paper's comparison in one go (its Tables I and II: the cross-view model and the ablation at 400,000 DRRs each,
DiffPose's recipe at its 800,000):

  train_model     ``--model cross|single|diffpose``: ``python -m mvreg.train --preset gpu`` of that one model at
                  its full DRR budget, on ``--volume`` / ``--landmarks`` (else the phantom), inside the budget
                  (``--time-budget``); it resumes from ``--work``'s checkpoint when one is there, so a window
                  that ends mid-run continues in the next command with the same ``--work``. It leaves in DIR
                  its ``model.pt`` split into parts of at most 15 MiB and a manifest (the parts' names, sizes
                  and sha256, and the whole file's), written part by part atomically, the manifest last
  evaluate_models ``--parts DIR [DIR ...]`` (train_model's output folders; else the models trained in
                  ``--work``): joins each checkpoint into ``--work``, checks every sha256 (a missing or corrupt
                  part is an error naming it), then ``python -m mvreg.evaluate`` of the models found, on the
                  GPU or on the CPU (``--device cpu --work-size N``: the fine registration at N²), its tables in
                  DIR (``tables.md``, and ``summary.md``)

    python benchmarks/gpu_campaign.py --only train_model --model cross --volume cxr.nii.gz \
        --landmarks benchmarks/data/diffdrr_chest_landmarks.csv --out runs/camp_cross --budget-s 570
    python benchmarks/gpu_campaign.py --only evaluate_models --parts runs/camp_cross runs/camp_single \
        runs/camp_diffpose --volume cxr.nii.gz --landmarks benchmarks/data/diffdrr_chest_landmarks.csv \
        --device cpu --work-size 128 --pairs 10 --out runs/camp_eval --budget-s 36000

A training DRR is one target image (one view), as ``mvreg.train`` counts views per step: the ``gpu`` preset's
step renders 8 pairs = 16 of them for the cross-view model and the ablation (25,000 steps = 400,000 DRRs) and 8
single views for DiffPose's recipe (100,000 steps = 800,000 DRRs); the loss renders more (the predicted poses,
and for the cross-view model the cross-view ones: 48, 32 and 16 renders per step). At a training rate of R
views/s a model needs ``budget / R`` seconds of training (400,000 / R for cross and single, 800,000 / R for
diffpose) plus its set-up, validations and checkpoints; ``train_model.json`` states its plan and, where
``train_speed`` measured the model on the same CT in this ``--work``, that estimate.

Every step runs its commands as child processes (a crash or an out-of-memory in one cannot take the others down)
under a deadline carved from ``--budget-s``: each step has a share of the budget, a step that finishes early
passes its time on, and the last step takes the rest. When a step ends, ``DIR/<step>.json`` is written
atomically and its section is appended to ``DIR/summary.md``; ``DIR/campaign.json`` (the plan, the steps done,
the targets met or not) is rewritten after every step. So a run cut off at any moment leaves everything it
finished; a SIGTERM to the campaign is passed on to the running command (``mvreg.train`` checkpoints on it).

DIR's budget: a GPU machine may return at most 8 files from a command's output folder, each at most 16 MiB and 64
MiB together, so DIR stays within that: the default steps write at most 7 small files (each holding the tail of
its commands' output); train_model writes ``campaign.json``, ``summary.md``, ``train_model.json``, the manifest
and the parts (a 45 MB ``model.pt``: 3 parts; 7 files); evaluate_models writes 4. A step that would pass the
budget fails before writing, and ``campaign.json`` records the check. Checkpoints, logs and raw benchmark JSON
stay in ``--work``.
"""

from __future__ import annotations

import argparse
import hashlib
import json
import math
import os
import platform
import signal
import subprocess
import sys
import time
import xml.etree.ElementTree as ET
from dataclasses import dataclass, field
from pathlib import Path

HERE = Path(__file__).resolve().parent
ROOT = HERE.parent
if str(ROOT) not in sys.path:  # a fresh clone runs without `pip install -e .`
    sys.path.append(str(ROOT))

from mvreg.files.atomic import write_json_atomic, write_text_atomic  # noqa: E402  (the project's atomic writers)

SCHEMA = "gpu_campaign/1"
STEPS = ("cuda_tests", "drr_speed", "train_speed", "register_speed", "train_eval")  # the default run
EXTRA_STEPS = ("train_model", "evaluate_models")  # one model per command: only when --only names them
ALL_STEPS = STEPS + EXTRA_STEPS
# Shares of the budget among the steps run (renormalised when some are left out); a step that ends early hands
# its remainder to the next one, and the last step takes whatever is left.
SHARES = {"cuda_tests": 0.2, "drr_speed": 0.32, "train_speed": 0.09, "register_speed": 0.07, "train_eval": 0.32,
          "train_model": 1.0, "evaluate_models": 1.0}

# What a GPU machine's output folder may return per command: files, bytes per file, bytes together.
OUT_MAX_FILES = 8
OUT_MAX_FILE_BYTES = 16 << 20
OUT_MAX_TOTAL_BYTES = 64 << 20
PART_BYTES = 15 << 20  # a checkpoint part, under the per-file limit
PARTS_SCHEMA = "checkpoint_parts/1"

# The paper's comparison: each model, its mvreg.train flags and its training budget in DRRs (target images).
MODELS = {
    "cross": {"flags": [], "drrs": 400_000, "label": "cross-view (the paper's method)"},
    "single": {"flags": ["--single-view", "ablation"], "drrs": 400_000, "label": "ablation (cross-view term off)"},
    "diffpose": {"flags": ["--single-view", "diffpose"], "drrs": 800_000, "label": "DiffPose's recipe"},
}
REHEARSAL_DRR_DIVISOR = 10_000  # a rehearsal trains each model on its budget / this (40 and 80 DRRs)
TAIL_CHARS = 4000  # output kept per command in DIR (the full log stays in --work)
KILL_GRACE_S = 10.0  # after SIGTERM, before SIGKILL (mvreg.train checkpoints on SIGTERM)


# ----------------------------------------------------------------------------------------------------------
# child processes under a deadline
# ----------------------------------------------------------------------------------------------------------


@dataclass
class Command:
    """One child process of a step: its argv, a label, and the most seconds it may take (``None``: until the
    step's deadline)."""

    label: str
    argv: list[str]
    cap_s: float | None = None
    env: dict[str, str] = field(default_factory=dict)
    pid_file: Path | None = None  # where the child's pid is kept while it runs (a later command checks it)


def _env(extra: dict[str, str]) -> dict[str, str]:
    env = dict(os.environ)
    env["PYTHONUNBUFFERED"] = "1"
    path = env.get("PYTHONPATH", "")
    if str(ROOT) not in path.split(os.pathsep):
        env["PYTHONPATH"] = str(ROOT) + (os.pathsep + path if path else "")
    env.update(extra)
    return env


def _tail(path: Path, chars: int = TAIL_CHARS) -> str:
    try:
        with open(path, "rb") as f:
            f.seek(0, os.SEEK_END)
            size = f.tell()
            f.seek(max(0, size - chars))
            return f.read().decode("utf-8", "replace")
    except OSError:
        return ""


def run_command(cmd: Command, deadline: float, log_dir: Path) -> dict:
    """Run ``cmd`` until it exits or ``deadline`` (time.monotonic) passes; returns its record (rc, wall time,
    whether it timed out, the tail of its output). The child gets its own process group, so a timeout ends its
    children too."""
    log = log_dir / f"{cmd.label}.log"
    timeout = deadline - time.monotonic()
    if cmd.cap_s is not None:
        timeout = min(timeout, cmd.cap_s)
    rec = {"label": cmd.label, "argv": cmd.argv, "log": str(log), "timeout_s": round(max(timeout, 0.0), 1)}
    if timeout < 1.0:
        return {**rec, "status": "not run", "reason": "no time left in the budget", "rc": None, "wall_s": 0.0}
    print(f"[campaign]   $ {' '.join(cmd.argv)}   (up to {timeout:.0f} s)", flush=True)
    t0 = time.monotonic()
    with open(log, "wb") as out:
        proc = subprocess.Popen(
            cmd.argv, cwd=ROOT, stdout=out, stderr=subprocess.STDOUT, env=_env(cmd.env), start_new_session=True
        )
        if cmd.pid_file is not None:
            write_text_atomic(cmd.pid_file, f"{proc.pid}\n")
        timed_out = False
        try:
            proc.wait(timeout=timeout)
        except subprocess.TimeoutExpired:
            timed_out = True
            _stop(proc)
        except BaseException:  # the campaign itself is stopped (SIGTERM, Ctrl-C): stop the child first
            _stop(proc)
            raise
        finally:
            if cmd.pid_file is not None and proc.poll() is not None:
                cmd.pid_file.unlink(missing_ok=True)
    wall = time.monotonic() - t0
    status = "timeout" if timed_out else ("ok" if proc.returncode == 0 else "failed")
    print(f"[campaign]     -> {status} (rc {proc.returncode}, {wall:.1f} s)", flush=True)
    return {**rec, "status": status, "rc": proc.returncode, "wall_s": round(wall, 2), "tail": _tail(log)}


def _stop(proc: subprocess.Popen) -> None:
    for sig, wait in ((signal.SIGTERM, KILL_GRACE_S), (signal.SIGKILL, 5.0)):
        try:
            os.killpg(proc.pid, sig)
        except ProcessLookupError:
            return
        try:
            proc.wait(timeout=wait)
            return
        except subprocess.TimeoutExpired:
            continue


# ----------------------------------------------------------------------------------------------------------
# atomic outputs
# ----------------------------------------------------------------------------------------------------------


def append_atomic(path: Path, text: str) -> None:
    """Append by rewriting a temporary copy and renaming it: a reader never sees half a section."""
    old = path.read_text(encoding="utf-8") if path.exists() else ""
    write_text_atomic(path, old + text)


def _load_json(path: Path):
    try:
        return json.loads(Path(path).read_text())
    except (OSError, ValueError):
        return None


# ----------------------------------------------------------------------------------------------------------
# a checkpoint in parts: split (atomic, manifest last), join (every sha256 checked), the output folder's budget
# ----------------------------------------------------------------------------------------------------------


class PartsError(RuntimeError):
    """A checkpoint's parts cannot be joined: a part missing, truncated or corrupt, or a bad manifest."""


def _sha256_file(path: Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def part_names(stem: str, count: int) -> list[str]:
    """``cross_model.pt.part1of3``, ...: letters, digits, '.' and '_' only."""
    return [f"{stem}.part{i + 1}of{count}" for i in range(count)]


def manifest_name(stem: str) -> str:
    return f"{stem}.manifest.json"


def _write_bytes_atomic(path: Path, data: bytes) -> None:
    """``data`` to a temporary name beside ``path``, flushed to disk, then renamed: a part appears whole or not
    at all."""
    tmp = path.with_name(f".{path.name}.tmp{os.getpid()}")
    try:
        with open(tmp, "wb") as f:
            f.write(data)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    finally:
        tmp.unlink(missing_ok=True)


def split_file(src: Path, dest: Path, stem: str, part_bytes: int = PART_BYTES, extra: dict | None = None) -> dict:
    """Split ``src`` into ``dest/<stem>.partKofN`` (each at most ``part_bytes``) and write
    ``dest/<stem>.manifest.json`` (the parts' names, sizes and sha256, the whole file's size and sha256, and
    ``extra``). An earlier manifest of ``stem`` goes first and its parts next, every part is written atomically and
    the manifest last: a manifest never describes a set that is not complete on disk. Returns the manifest."""
    src, dest = Path(src), Path(dest)
    if part_bytes < 1:
        raise ValueError(f"part_bytes must be positive, got {part_bytes}")
    dest.mkdir(parents=True, exist_ok=True)
    (dest / manifest_name(stem)).unlink(missing_ok=True)
    for old in dest.glob(f"{stem}.part*of*"):
        old.unlink()
    size = src.stat().st_size
    count = max(1, -(-size // part_bytes))
    whole, parts = hashlib.sha256(), []
    with open(src, "rb") as f:
        for name in part_names(stem, count):
            data = f.read(part_bytes)
            whole.update(data)
            _write_bytes_atomic(dest / name, data)
            parts.append({"name": name, "bytes": len(data), "sha256": hashlib.sha256(data).hexdigest()})
    if sum(p["bytes"] for p in parts) != size:
        raise PartsError(f"{src} changed while it was split ({size} bytes at the start)")
    manifest = {"schema": PARTS_SCHEMA, "file": src.name, "bytes": size, "sha256": whole.hexdigest(),
                "part_bytes": part_bytes, "parts": parts, **(extra or {})}
    write_json_atomic(dest / manifest_name(stem), manifest)
    return manifest


def read_manifest(path: Path) -> dict:
    """A parts manifest, its fields checked (a clear error otherwise)."""
    path = Path(path)
    try:
        doc = json.loads(path.read_text())
    except FileNotFoundError:
        raise PartsError(f"manifest not found: {path}") from None
    except (OSError, ValueError) as exc:
        raise PartsError(f"{path}: not a readable parts manifest ({exc})") from None
    if not isinstance(doc, dict) or doc.get("schema") != PARTS_SCHEMA or not isinstance(doc.get("parts"), list) \
            or not doc["parts"] or not all(isinstance(p, dict) and {"name", "bytes", "sha256"} <= set(p)
                                           for p in doc["parts"]) or "sha256" not in doc or "bytes" not in doc:
        raise PartsError(f"{path}: not a {PARTS_SCHEMA} manifest (parts with name, bytes, sha256; the whole "
                         "file's bytes and sha256)")
    for part in doc["parts"]:
        if Path(part["name"]).name != part["name"]:
            raise PartsError(f"{path}: part name {part['name']!r} is not a plain file name")
    return doc


def join_parts(manifest_path: Path, dest: Path) -> dict:
    """Join the parts a manifest lists (in its folder) into ``dest``, atomically, after checking every part's
    size and sha256 and then the whole file's. Raises :class:`PartsError` naming the first part missing,
    truncated or corrupt (``dest`` is then left as it was). Returns the manifest."""
    manifest_path, dest = Path(manifest_path), Path(dest)
    doc = read_manifest(manifest_path)
    folder = manifest_path.parent
    names = [p["name"] for p in doc["parts"]]
    missing = [n for n in names if not (folder / n).is_file()]
    if missing:
        raise PartsError(f"part {missing[0]} is missing from {folder}" + (
            f" (and {len(missing) - 1} more: {', '.join(missing[1:])})" if len(missing) > 1 else "")
            + f"; {manifest_path.name} lists {len(names)} parts: {', '.join(names)}")
    dest.parent.mkdir(parents=True, exist_ok=True)
    tmp = dest.with_name(f".{dest.name}.tmp{os.getpid()}")
    whole = hashlib.sha256()
    try:
        with open(tmp, "wb") as out:
            for part in doc["parts"]:
                data = (folder / part["name"]).read_bytes()
                if len(data) != part["bytes"]:
                    raise PartsError(f"part {part['name']} in {folder} has {len(data)} bytes, the manifest says "
                                     f"{part['bytes']} (truncated or corrupt)")
                got = hashlib.sha256(data).hexdigest()
                if got != part["sha256"]:
                    raise PartsError(f"part {part['name']} in {folder} is corrupt: sha256 {got[:16]}..., the "
                                     f"manifest says {part['sha256'][:16]}...")
                whole.update(data)
                out.write(data)
            out.flush()
            os.fsync(out.fileno())
        size = tmp.stat().st_size
        if size != doc["bytes"] or whole.hexdigest() != doc["sha256"]:
            raise PartsError(f"the joined {doc.get('file')} ({size} bytes, sha256 {whole.hexdigest()[:16]}...) is "
                             f"not the file the manifest describes ({doc['bytes']} bytes, {doc['sha256'][:16]}...)")
        os.replace(tmp, dest)
    finally:
        tmp.unlink(missing_ok=True)
    return doc


def out_budget(folder: Path, planned: dict[str, int] | None = None) -> dict:
    """Whether ``folder`` (with the files ``planned``: name -> bytes, to be written or replaced) stays within what
    a GPU machine returns from a command's output folder: :data:`OUT_MAX_FILES` files, each at most
    :data:`OUT_MAX_FILE_BYTES`, :data:`OUT_MAX_TOTAL_BYTES` together. Every file below ``folder`` counts."""
    folder = Path(folder)
    files = {p.relative_to(folder).as_posix(): p.stat().st_size for p in folder.rglob("*") if p.is_file()} \
        if folder.is_dir() else {}
    files.update(planned or {})
    total = sum(files.values())
    problems = []
    if len(files) > OUT_MAX_FILES:
        problems.append(f"{len(files)} files, more than {OUT_MAX_FILES}: {', '.join(sorted(files))}")
    for name, size in sorted(files.items()):
        if size > OUT_MAX_FILE_BYTES:
            problems.append(f"{name} has {size / 2**20:.1f} MiB, more than {OUT_MAX_FILE_BYTES >> 20} MiB")
    if total > OUT_MAX_TOTAL_BYTES:
        problems.append(f"{total / 2**20:.1f} MiB together, more than {OUT_MAX_TOTAL_BYTES >> 20} MiB")
    return {"files": len(files), "bytes": total, "ok": not problems, "problems": problems,
            "limits": {"files": OUT_MAX_FILES, "file_bytes": OUT_MAX_FILE_BYTES, "total_bytes": OUT_MAX_TOTAL_BYTES}}


# ----------------------------------------------------------------------------------------------------------
# the steps: each builds its commands, then reads what they wrote
# ----------------------------------------------------------------------------------------------------------


@dataclass
class Context:
    device: str
    rehearsal: bool
    work: Path
    python: str
    pairs: int
    tests: list = field(default_factory=lambda: ["tests"])  # what cuda_tests collects
    chunks: list = field(default_factory=list)  # drr_speed chunks to run (empty: all)
    quick: bool = False  # a short window: the targeted rows only, fewer repeats
    volume: str | None = None  # train_eval's CT (NIfTI etc.; None: the built-in phantom)
    train_rate: float | None = None  # optimisation steps/s of a cross-view run, when not measured by train_speed
    landmarks: str | None = None  # its landmarks file
    results: dict = field(default_factory=dict)  # step name -> its record (later steps read earlier ones)
    out: Path | None = None  # the result folder (train_model writes its parts there)
    model: str | None = None  # train_model's model: cross, single or diffpose
    parts: list = field(default_factory=list)  # evaluate_models: train_model's output folders
    work_size: int | None = None  # evaluate_models: mvreg.evaluate --work-size

    def bench(self, script: str, *args: str) -> list[str]:
        return [self.python, str(HERE / script), *args]


def step_cuda_tests(ctx: Context, deadline: float) -> dict:
    xml = ctx.work / "cuda_tests.xml"
    xml.unlink(missing_ok=True)
    argv = [ctx.python, "-m", "pytest", "-m", "cuda", "-v", "-rA", "-p", "no:cacheprovider", f"--junitxml={xml}"]
    argv += [str(ROOT / t) for t in ctx.tests]
    cmds = [run_command(Command("cuda_tests", argv), deadline, ctx.work)]
    # The XML report is written when pytest ends; a run cut at the deadline leaves only its verbose log.
    tests = parse_junit(xml) if xml.exists() else parse_verbose_log(ctx.work / "cuda_tests.log")
    counts: dict[str, int] = {}
    for t in tests:
        counts[t["outcome"]] = counts.get(t["outcome"], 0) + 1
    return {"commands": cmds, "counts": counts, "tests": tests, "environment": _environment()}


def parse_junit(path: Path) -> list[dict]:
    """One ``{"test", "outcome", "time_s", "message"}`` per test case of a JUnit XML report (pytest's)."""
    out = []
    for case in ET.parse(path).getroot().iter("testcase"):
        outcome, message = "passed", ""
        for tag in ("failure", "error", "skipped"):
            node = case.find(tag)
            if node is not None:
                outcome = {"failure": "failed", "error": "error", "skipped": "skipped"}[tag]
                message = (node.get("message") or "") + ("\n" + node.text if node.text else "")
                break
        name = f"{case.get('classname', '')}::{case.get('name', '')}"
        out.append(
            {"test": name, "outcome": outcome, "time_s": float(case.get("time") or 0), "message": message[-1500:]}
        )
    return out


def _git_commit() -> str | None:
    try:
        r = subprocess.run(["git", "rev-parse", "HEAD"], cwd=ROOT, capture_output=True, text=True, check=False)
    except OSError:
        return None
    return r.stdout.strip() or None


_VERBOSE_OUTCOMES = {"PASSED": "passed", "FAILED": "failed", "ERROR": "error", "SKIPPED": "skipped",
                     "XFAIL": "xfailed", "XPASS": "xpassed"}


def parse_verbose_log(path: Path) -> list[dict]:
    """Per-test outcomes from ``pytest -v`` lines (``path::test PASSED [ 3%]``), for a run that did not finish."""
    out, seen = [], set()
    try:
        lines = path.read_text(errors="replace").splitlines()
    except OSError:
        return out
    for line in lines:
        parts = line.split()
        if len(parts) >= 2 and "::" in parts[0] and parts[1] in _VERBOSE_OUTCOMES and parts[0] not in seen:
            seen.add(parts[0])
            out.append({"test": parts[0], "outcome": _VERBOSE_OUTCOMES[parts[1]], "time_s": None, "message": ""})
    return out


def _environment() -> dict:
    env: dict = {"python": platform.python_version()}
    try:
        import torch

        env["torch"] = torch.__version__
        env["cuda_available"] = torch.cuda.is_available()
        if torch.cuda.is_available():
            p = torch.cuda.get_device_properties(0)
            env["gpu"] = p.name
            env["gpu_memory_gib"] = round(p.total_memory / 2**30, 1)
            env["sm_count"] = p.multi_processor_count
            env["cuda_runtime"] = torch.version.cuda
    except Exception as exc:  # pragma: no cover - depends on the machine
        env["torch_error"] = repr(exc)
    try:
        import warp as wp

        wp.config.quiet = True
        wp.init()
        env["warp"] = wp.__version__
        env["warp_cpu_backend"] = wp.is_cpu_available()
        env["warp_cuda"] = wp.is_cuda_available()
    except Exception as exc:  # pragma: no cover
        env["warp_error"] = repr(exc)
    try:
        sha = subprocess.run(["git", "rev-parse", "HEAD"], cwd=ROOT, capture_output=True, text=True, check=False)
        dirty = subprocess.run(["git", "status", "--porcelain", "--untracked-files=no"], cwd=ROOT,
                               capture_output=True, text=True, check=False)
        env["commit"] = sha.stdout.strip() or None
        env["dirty"] = bool(dirty.stdout.strip()) if sha.returncode == 0 else None
    except OSError:
        env["commit"] = None
    return env


# drr_speed runs as several invocations so that a cut leaves the chunks already done; the targeted rows first.
DRR_CHUNKS_GPU = [
    # the targets first: 256² batch 8 under each pixel mapping and each pose backward, DiffDRR beside
    ("target", ["--methods", "siddon", "--sizes", "256", "--batches", "8", "--tiles", "0,8,16",
                "--pose-backward", "auto,traverse", "--renderers", "warp_drr,diffdrr"]),
    ("small", ["--methods", "siddon", "--sizes", "128,256", "--batches", "1", "--tiles", "0,8,16",
               "--pose-backward", "auto,traverse", "--renderers", "warp_drr,warp_drr.project,diffdrr"]),
    ("large", ["--methods", "siddon", "--sizes", "512,1536", "--batches", "1,8", "--tiles", "0,16",
               "--renderers", "warp_drr,diffdrr"]),
    ("half", ["--methods", "siddon", "--sizes", "256,1536", "--batches", "8,1", "--dtypes", "float16,bfloat16",
              "--tiles", "0,16", "--renderers", "warp_drr"]),
    ("trilinear", ["--methods", "trilinear", "--sizes", "128,256", "--batches", "1,8",
                   "--pose-backward", "auto,traverse", "--renderers", "warp_drr,diffdrr"]),
    ("siddon_rest", ["--methods", "siddon", "--sizes", "128,512", "--batches", "8,32", "--tiles", "0,16",
                     "--renderers", "warp_drr,warp_drr.project,diffdrr"]),
]
DRR_CHUNKS_REHEARSAL = [
    ("target", ["--methods", "siddon", "--sizes", "32", "--batches", "2", "--pose-backward", "auto,traverse"]),
    ("trilinear", ["--methods", "trilinear", "--sizes", "32", "--batches", "1"]),
    ("half", ["--methods", "siddon", "--sizes", "32", "--batches", "1", "--dtypes", "float16,bfloat16",
              "--renderers", "warp_drr"]),
]


def step_drr_speed(ctx: Context, deadline: float) -> dict:
    common = ["--device", ctx.device, "--synthetic"]
    if ctx.rehearsal:
        common += ["--volume-shape", "24,24,16", "--volume-spacing", "8,8,10", "--repeats", "2", "--warmup", "1"]
    chunks = DRR_CHUNKS_REHEARSAL if ctx.rehearsal else DRR_CHUNKS_GPU
    if ctx.chunks:
        chunks = [c for c in chunks if c[0] in ctx.chunks]
    cmds, records = [], []
    for name, args in chunks:
        out = ctx.work / f"drr_speed_{name}.json"
        out.unlink(missing_ok=True)
        cmds.append(run_command(Command(f"drr_speed_{name}", ctx.bench("drr_speed.py", *common, *args,
                                                                        "--json", str(out))), deadline, ctx.work))
        rec = _load_json(out)
        if rec is not None:
            records.append({"chunk": name, **{k: rec.get(k) for k in (
                "command", "wall_s", "gpu", "versions", "git", "workload", "bandwidth", "sanity", "comparisons",
                "table")}})
    return {"commands": cmds, "chunks": records}


def step_train_speed(ctx: Context, deadline: float) -> dict:
    """train_speed.py on the phantom (the targets' rows) and, with ``--volume``, the same rows on that CT."""
    size = "32" if ctx.rehearsal else "256"
    extra = ["--volume-size", "32", "--steps", "2", "--warmup", "1"] if ctx.rehearsal else []
    batch = "2" if ctx.rehearsal else "8"
    # eager (today's loop) beside the CUDA graph, with bf16 autocast and channels-last where they may win
    variants = "eager" if ctx.device == "cpu" else (
        "eager,graph,graph+bf16" if ctx.quick else "eager,graph,graph+bf16,graph+cl,graph+bf16+cl")
    runs = [("train_speed", [])]
    if ctx.volume:
        runs.append(("train_speed_ct", ["--ct", ctx.volume] + (["--landmarks", ctx.landmarks] if ctx.landmarks
                                                                else [])))
    cmds, records = [], []
    for label, volume in runs:
        out = ctx.work / f"{label}.json"
        out.unlink(missing_ok=True)
        argv = ctx.bench("train_speed.py", "--device", ctx.device, "--sizes", size, "--batch-size", batch,
                         "--views", "2", "--single-view", "--diffpose", "--variants", variants, *extra, *volume,
                         "--json", str(out))
        cmds.append(run_command(Command(label, argv), deadline, ctx.work))
        rec = _load_json(out)
        if rec is not None:
            records.append({"variant": label, "ct": ctx.volume if volume else None, "rows": rec.get("rows"),
                            "table": rec.get("table"), "gpu": rec.get("gpu")})
    return {"commands": cmds, "records": records}


def step_register_speed(ctx: Context, deadline: float) -> dict:
    if ctx.rehearsal:
        sizes = ["--sizes", "32", "--volume-size", "32", "--iterations", "10", "--repeats", "1", "--warmup", "1",
                 "--groups", "1", "--engines", "loop,static"]
    else:  # one pair and a batch of 32, the host loop and the CUDA graph
        sizes = ["--sizes", "256", "--volume-size", "256", "--iterations", "500", "--repeats", "3",
                 "--groups", "1,32", "--engines", "loop,graph"]
    out = ctx.work / "register_speed.json"
    out.unlink(missing_ok=True)
    if ctx.quick and not ctx.rehearsal:
        sizes = [a if a != "3" else "2" for a in sizes]  # --repeats 3 -> 2
    argv = ctx.bench("register_speed.py", "--device", ctx.device, "--views", "2", *sizes,
                     "--similarities", "ncc" if ctx.quick else "ncc,mncc", "--json", str(out))
    cmds = [run_command(Command("register_speed", argv), deadline, ctx.work)]
    rec = _load_json(out) or {}
    return {"commands": cmds, "rows": rec.get("rows"), "table": rec.get("table")}


def _speed_records(ctx: Context) -> list[dict]:
    """train_speed's records of this campaign, else of an earlier call with the same ``--work``: the ones on
    ``ctx.volume`` where it has any, else the phantom's."""
    records = ctx.results.get("train_speed", {}).get("records")
    if records is None:  # measured by an earlier campaign call with the same --work
        records = []
        for label in ("train_speed", "train_speed_ct"):
            rec = _load_json(ctx.work / f"{label}.json")
            if rec:
                records.append(dict(rec, variant=label, ct=(rec.get("config") or {}).get("ct")))
    on_ct = [r for r in records if ctx.volume and r.get("ct") and Path(r["ct"]).name == Path(ctx.volume).name]
    return on_ct or [r for r in records if not r.get("ct")]


def measured_rate(ctx: Context, model: str, size: int) -> dict | None:
    """The fastest row of ``model`` at ``size``² that trains as mvreg.train does by default (float32, no
    channels-last: eager, or the CUDA graph where it captured), from :func:`_speed_records`; or None."""
    best = None
    for rec in _speed_records(ctx):
        for row in rec.get("rows") or []:
            if (row.get("model") or ("single" if row.get("loss") == "single-view" else "cross")) != model:
                continue
            if row.get("image_size") != size or row.get("amp") or row.get("channels_last"):
                continue
            if row.get("views_per_s") and (best is None or row["views_per_s"] > best["views_per_s"]):
                best = {"views_per_s": row["views_per_s"], "variant": row.get("variant"), "ran": row.get("ran"),
                        "volume": (row.get("volume") or {}).get("source"), "record": rec.get("variant")}
    return best


def _train_plan(ctx: Context, seconds: float) -> tuple[int, int]:
    """(steps, warm-up steps) that fit ``seconds`` of training at the rate train_speed measured (a paper-scale
    run is 25,000 steps = 400,000 DRRs; a shorter window trains a complete, shorter cosine schedule)."""
    if ctx.rehearsal:
        return 12, 2
    rate = None  # optimisation steps per second, from the cross-view row at 256²
    for rec in _speed_records(ctx):
        for row in rec.get("rows") or []:
            # the runs below train as mvreg.train does by default: float32, the CUDA graph where it captured
            if row.get("loss") != "cross-view" or row.get("amp") or row.get("channels_last"):
                continue
            ms = row.get("pipelined_ms") or row.get("median_ms")
            if ms:
                r = 1e3 / ms
                rate = r if rate is None else max(rate, r)
    rate = rate or ctx.train_rate or 5.0
    # setup (256³ phantom, kernel cache), validations and checkpoints take roughly a third of a short window
    steps = int(max(100, min(25_000, rate * seconds * 0.6)))
    return steps, max(10, min(1000, steps // 10))


# (name, mvreg.train flags); each name is also mvreg.evaluate's option for its checkpoints.
TRAIN_RUNS = (
    ("cross", []),  # the paper's method
    ("diffpose", ["--single-view", "diffpose"]),  # the paper's single-view column: DiffPose's recipe
    ("single", ["--single-view", "ablation"]),  # ours with the cross-view term off
)


def step_train_eval(ctx: Context, deadline: float) -> dict:
    total = deadline - time.monotonic()
    eval_s = max(30.0, 0.2 * total)
    train_s = max(10.0, (total - eval_s) / len(TRAIN_RUNS) - 5.0)
    steps, warmup = _train_plan(ctx, train_s)
    if ctx.rehearsal:
        base = ["--preset", "cpu", "--image-size", "32", "--batch-size", "2", "--val-samples", "4",
                "--steps-per-epoch", "6", "--log-every", "3", "--set", "data.phantom_shape=32,32,32",
                "--set", "model.hidden=32"]
    else:
        base = ["--preset", "gpu", "--steps-per-epoch", str(max(50, steps // 4)), "--val-samples", "64"]
    if ctx.volume:
        base += ["--volume", ctx.volume] + (["--landmarks", ctx.landmarks] if ctx.landmarks else [])
    cmds, runs = [], {}
    for name, flags in TRAIN_RUNS:
        out = ctx.work / name
        argv = [ctx.python, "-m", "mvreg.train", *base, "--device", ctx.device, "--out", str(out),
                "--steps", str(steps), "--set", f"optim.warmup_steps={warmup}", "--time-budget", f"{train_s:.0f}",
                *flags]
        # the budget ends the run cleanly; the cap only guards a hang
        cmds.append(run_command(Command(f"train_{name}", argv, cap_s=train_s + 60), deadline, ctx.work))
        summary = _load_json(out / "summary.json")
        if summary is not None and (out / "model.pt").exists():
            runs[name] = {k: summary.get(k) for k in ("step", "total_steps", "stopped_by", "time_budget_s",
                                                      "elapsed_s", "views_per_s", "val")}
    evaluation = None
    if runs:
        out = ctx.work / "eval"
        argv = [ctx.python, "-m", "mvreg.evaluate", "--device", ctx.device, "--out", str(out),
                "--pairs", str(2 if ctx.rehearsal else ctx.pairs)]
        for name in runs:
            argv += [f"--{name}", str(ctx.work / name / "model.pt")]
        if ctx.rehearsal:
            argv += ["--iterations", "5"]
        cmds.append(run_command(Command("evaluate", argv), deadline, ctx.work))
        doc = _load_json(out / "results.json")
        if doc is not None:
            evaluation = {k: doc.get(k) for k in ("command", "wall_s", "machine", "pairs", "register", "summary",
                                                  "tables_markdown")}
    return {"commands": cmds, "ct": ctx.volume or "built-in phantom", "landmarks": ctx.landmarks,
            "planned_steps": steps, "train_budget_s": round(train_s), "runs": runs, "evaluation": evaluation}


# ----------------------------------------------------------------------------------------------------------
# one model per command: train_model, then evaluate_models from the parts brought back
# ----------------------------------------------------------------------------------------------------------

# A rehearsal's training: tiny DRRs of a tiny phantom (or of --volume), a few validation samples.
REHEARSAL_TRAIN = ["--preset", "cpu", "--image-size", "32", "--batch-size", "2", "--val-samples", "4",
                   "--steps-per-epoch", "6", "--log-every", "3", "--ckpt-every", "5",
                   "--set", "data.phantom_shape=32,32,32", "--set", "optim.warmup_steps=2"]
CPU_WORK_SIZE = 128  # evaluate_models on the CPU: the fine registration's working size unless --work-size says


def train_model_argv(ctx: Context, model: str) -> list[str]:
    """``mvreg.train``'s options for ``model``, all but ``--out``, ``--steps``, ``--resume`` and
    ``--time-budget``: the ``gpu`` preset (a rehearsal: tiny sizes), the model's recipe, the device, the CT."""
    if model not in MODELS:
        raise ValueError(f"--model must be one of {', '.join(MODELS)}, got {model!r}")
    argv = list(REHEARSAL_TRAIN) if ctx.rehearsal else ["--preset", "gpu"]
    argv += MODELS[model]["flags"] + ["--device", ctx.device]
    if ctx.volume:
        argv += ["--volume", ctx.volume] + (["--landmarks", ctx.landmarks] if ctx.landmarks else [])
    return argv


def model_plan(ctx: Context, model: str) -> dict:
    """What training ``model`` at its full budget means: the config ``mvreg.train`` resolves from
    :func:`train_model_argv`, its DRRs (training views) per step = batch size x views per sample, as mvreg.train
    counts them, and the steps = the model's DRR budget / that (a rehearsal: the budget / 10,000)."""
    from mvreg.train.cli import build_parser, config_from_args

    argv = train_model_argv(ctx, model)
    cfg = config_from_args(build_parser().parse_args(argv))
    drrs_per_step = cfg.train.batch_size * cfg.sampling.views
    renders = drrs_per_step * (2 if cfg.loss.single_view else 1 + cfg.sampling.views)
    budget = MODELS[model]["drrs"] // (REHEARSAL_DRR_DIVISOR if ctx.rehearsal else 1)
    return {"model": model, "label": MODELS[model]["label"], "drr_budget": budget,
            "drrs_per_step": drrs_per_step, "renders_per_step": renders, "steps": -(-budget // drrs_per_step),
            "preset_steps": cfg.train.steps, "image_size": cfg.detector.size,
            "batch_size": cfg.train.batch_size, "views": cfg.sampling.views, "steps_per_epoch":
            cfg.train.steps_per_epoch, "val_samples": cfg.train.val_samples, "argv": argv}


def training_seconds(plan: dict, views_per_s: float) -> float:
    """Seconds of training (set-up, validations and checkpoints not counted) for the plan's DRR budget."""
    return plan["drr_budget"] / views_per_s


def _trainer_alive(pid_file: Path) -> int | None:
    """The pid in ``pid_file`` if it is a live ``mvreg.train`` started by an earlier campaign command."""
    try:
        pid = int(pid_file.read_text().strip())
        cmdline = Path(f"/proc/{pid}/cmdline").read_bytes().replace(b"\0", b" ").decode(errors="replace")
    except (OSError, ValueError):
        return None
    return pid if "mvreg.train" in cmdline and str(pid_file.parent) in cmdline else None


def stop_stale_trainer(run_dir: Path, wait_s: float = 60.0) -> dict | None:
    """An earlier command's trainer still running in ``run_dir`` (its campaign was killed outright): SIGTERM to
    its process group (mvreg.train checkpoints on it), wait for it, so two trainers never share one folder."""
    pid_file = run_dir / "trainer.pid"
    pid = _trainer_alive(pid_file)
    if pid is None:
        pid_file.unlink(missing_ok=True)
        return None
    print(f"[campaign]   an earlier trainer (pid {pid}) still runs in {run_dir}: SIGTERM, then resume", flush=True)
    try:
        os.killpg(pid, signal.SIGTERM)
    except ProcessLookupError:
        pass
    t0 = time.monotonic()
    while time.monotonic() - t0 < wait_s and _trainer_alive(pid_file) is not None:
        time.sleep(0.5)
    alive = _trainer_alive(pid_file) is not None
    if alive:
        try:
            os.killpg(pid, signal.SIGKILL)
        except ProcessLookupError:
            pass
    pid_file.unlink(missing_ok=True)
    return {"pid": pid, "stopped_after_s": round(time.monotonic() - t0, 1), "killed": alive}


def _checkpoint_step(path: Path) -> int | None:
    """The step a ``last.pt`` holds (None where it cannot be read)."""
    try:
        from mvreg.files.checkpoints import load_training_state

        return int(load_training_state(path)["step"])
    except Exception:  # a damaged checkpoint: mvreg.train --resume says what is wrong with it
        return None


def _finished(summary: dict | None, steps: int) -> bool:
    return bool(summary) and summary.get("stopped_by") == "steps" and summary.get("step") == steps \
        and summary.get("total_steps") == steps


def _ct_record(volume: str | None, landmarks: str | None) -> dict | None:
    if not volume:
        return None
    from mvreg.files.datafiles import fingerprint

    return {"name": Path(volume).name, "path": str(volume), "fingerprint": fingerprint(volume),
            "landmarks": None if not landmarks else Path(landmarks).name}


def step_train_model(ctx: Context, deadline: float) -> dict:
    """Train ``ctx.model`` at its full DRR budget (resuming from ``--work``), then split its ``model.pt`` into
    DIR with a manifest."""
    model = ctx.model
    if model not in MODELS:
        raise ValueError(f"train_model needs --model, one of {', '.join(MODELS)}")
    plan = model_plan(ctx, model)
    rate = measured_rate(ctx, model, plan["image_size"])
    if rate:
        plan["measured"] = rate
        plan["training_s_at_measured_rate"] = round(training_seconds(plan, rate["views_per_s"]), 1)
    print(f"[campaign]   {model}: {plan['steps']:,} steps x {plan['drrs_per_step']} DRRs = {plan['drr_budget']:,} "
          f"DRRs ({plan['renders_per_step']} renders per step)" + (
              f"; at the measured {rate['views_per_s']:.0f} views/s: {plan['training_s_at_measured_rate']:.0f} s of "
              "training" if rate else ""), flush=True)
    run_dir = ctx.work / f"model_{model}"
    run_dir.mkdir(parents=True, exist_ok=True)
    rec: dict = {"model": model, "plan": plan, "run_dir": str(run_dir), "ct": ctx.volume or "built-in phantom",
                 "landmarks": ctx.landmarks, "commands": []}
    stale = stop_stale_trainer(run_dir)
    if stale:
        rec["stale_trainer"] = stale
    summary = _load_json(run_dir / "summary.json")
    rec["already_trained"] = _finished(summary, plan["steps"]) and (run_dir / "model.pt").is_file()
    if not rec["already_trained"]:
        argv = [ctx.python, "-m", "mvreg.train", *plan["argv"], "--out", str(run_dir), "--steps", str(plan["steps"])]
        if (run_dir / "last.pt").is_file():
            argv.append("--resume")
            rec["resumed"] = True
            rec["resumed_from_step"] = _checkpoint_step(run_dir / "last.pt")
        # leave the export and a SIGTERM's grace inside the deadline; mvreg.train stops itself inside its budget
        margin = 15.0 if ctx.rehearsal else 30.0
        budget = deadline - time.monotonic() - margin
        argv += ["--time-budget", f"{max(budget, 1.0):.0f}"]
        cmd = Command(f"train_{model}", argv, pid_file=run_dir / "trainer.pid")
        if budget < 1.0:
            rec["commands"].append({"label": cmd.label, "argv": argv, "status": "not run",
                                    "reason": "no time left in the budget", "rc": None, "wall_s": 0.0})
        else:
            rec["commands"].append(run_command(cmd, deadline - margin / 2, ctx.work))
        summary = _load_json(run_dir / "summary.json")
    if summary:
        rec["run"] = {k: summary.get(k) for k in ("step", "total_steps", "stopped_by", "time_budget_s", "elapsed_s",
                                                  "views_per_s", "step_mode", "val")}
    rec["complete"] = _finished(summary, plan["steps"])
    ckpt = run_dir / "model.pt"
    if not ckpt.is_file():
        rec["status"] = "failed"
        rec["next"] = ("no model.pt yet: run the same command again with the same --work" +
                       (" (it resumes from last.pt)" if (run_dir / "last.pt").is_file() else ""))
        return rec
    stem = f"{model}_model.pt"
    (ctx.out / manifest_name(stem)).unlink(missing_ok=True)
    for old in ctx.out.glob(f"{stem}.part*of*"):
        old.unlink()
    count = max(1, -(-ckpt.stat().st_size // PART_BYTES))
    planned = {n: PART_BYTES for n in part_names(stem, count)}
    planned.update({manifest_name(stem): 8 << 10, "train_model.json": 256 << 10})
    rec["out_budget"] = out_budget(ctx.out, planned)
    if not rec["out_budget"]["ok"]:
        raise RuntimeError(f"{ctx.out} would pass the output budget ({'; '.join(rec['out_budget']['problems'])}): "
                           f"give train_model an empty --out; the checkpoint stays in {run_dir}")
    run = rec.get("run") or {}
    extra = {"model": model, "label": MODELS[model]["label"], "step": run.get("step"),
             "total_steps": run.get("total_steps"), "complete": rec["complete"], "stopped_by": run.get("stopped_by"),
             "views_per_s": run.get("views_per_s"), "val": run.get("val"),
             "plan": {k: plan[k] for k in ("drr_budget", "drrs_per_step", "steps", "image_size")},
             "ct": _ct_record(ctx.volume, ctx.landmarks), "device": ctx.device, "rehearsal": ctx.rehearsal,
             "commit": _git_commit(), "created": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime())}
    manifest = split_file(ckpt, ctx.out, stem, extra=extra)
    rec["parts"] = {"manifest": manifest_name(stem), "bytes": manifest["bytes"], "sha256": manifest["sha256"],
                    "parts": [(p["name"], p["bytes"]) for p in manifest["parts"]]}
    rec["status"] = "ok" if rec["complete"] else "partial"
    if not rec["complete"]:
        rec["next"] = (f"step {run.get('step')} of {plan['steps']}: run the same command again with the same --work "
                       "to continue (it resumes from last.pt); the parts hold the model as it stands")
    return rec


def collect_models(ctx: Context) -> dict:
    """The checkpoints evaluate_models evaluates, model -> record: joined from ``ctx.parts`` (every part's and
    the whole file's sha256 checked), else the ones train_model left in ``--work``."""
    found: dict = {}
    if ctx.parts:
        for folder in map(Path, ctx.parts):
            if not folder.is_dir():
                raise PartsError(f"--parts {folder}: not a folder")
            manifests = sorted(folder.glob("*.manifest.json"))
            if not manifests:
                raise PartsError(f"--parts {folder}: no *.manifest.json (train_model writes one beside its parts)")
            for m in manifests:
                doc = read_manifest(m)
                model = doc.get("model")
                if model not in MODELS:
                    raise PartsError(f"{m}: model {model!r} is none of {', '.join(MODELS)}")
                if model in found:
                    raise PartsError(f"two checkpoints of {model}: {found[model]['from']} and {m}")
                dest = ctx.work / "joined" / model / "model.pt"
                join_parts(m, dest)
                print(f"[campaign]   {model}: joined {len(doc['parts'])} part(s) of {m.parent} into {dest} "
                      "(sha256 checked)", flush=True)
                found[model] = {"checkpoint": str(dest), "from": str(m), **{k: doc.get(k) for k in (
                    "step", "total_steps", "complete", "stopped_by", "views_per_s", "ct", "commit", "device",
                    "rehearsal")}}
    else:
        for model in MODELS:
            ckpt = ctx.work / f"model_{model}" / "model.pt"
            if ckpt.is_file():
                summary = _load_json(ckpt.parent / "summary.json") or {}
                found[model] = {"checkpoint": str(ckpt), "from": str(ckpt.parent), "ct": _ct_record(
                    ctx.volume, None), **{k: summary.get(k) for k in ("step", "total_steps", "stopped_by",
                                                                       "views_per_s")}}
                found[model]["complete"] = summary.get("stopped_by") == "steps" and \
                    summary.get("step") == summary.get("total_steps")
        if not found:
            raise PartsError(f"no checkpoints: pass --parts DIR ... (train_model's output folders), or train in "
                             f"this --work ({ctx.work}) with --only train_model --model ...")
    cts = {(m.get("ct") or {}).get("fingerprint") for m in found.values()}
    if len(cts) > 1:
        raise PartsError("the models were trained on different CTs: " + ", ".join(
            f"{k}: {(m.get('ct') or {}).get('name') or 'the phantom'}" for k, m in found.items()))
    ct = next(iter(found.values())).get("ct")
    if ct and not ctx.volume and not Path(ct["path"]).is_file():
        raise PartsError(f"the models were trained on {ct['name']} ({ct['path']}, not here): pass --volume PATH "
                         + ("and --landmarks PATH " if ct.get("landmarks") else "") + "of that CT")
    return found


def step_evaluate_models(ctx: Context, deadline: float) -> dict:
    """Join the checkpoints (:func:`collect_models`), run ``mvreg.evaluate`` of them, write its tables to DIR."""
    found = collect_models(ctx)
    notes = []
    for model, m in found.items():
        ct = m.get("ct")
        if ct and ctx.volume and Path(ctx.volume).is_file():
            from mvreg.files.datafiles import fingerprint

            if fingerprint(ctx.volume) != ct["fingerprint"]:
                notes.append(f"{model}: --volume {ctx.volume} is not byte for byte the file it was trained on "
                             f"({ct['name']}); mvreg.evaluate checks its shape and affine")
        if not m.get("complete"):
            notes.append(f"{model}: trained {m.get('step')} of {m.get('total_steps')} steps ({m.get('stopped_by')})")
    work_size = ctx.work_size
    if work_size is None and ctx.device == "cpu" and not ctx.rehearsal:
        work_size = CPU_WORK_SIZE
    out = ctx.work / "eval_models"
    (out / "results.json").unlink(missing_ok=True)
    argv = [ctx.python, "-m", "mvreg.evaluate", "--device", ctx.device, "--out", str(out),
            "--pairs", str(2 if ctx.rehearsal else ctx.pairs)]
    for model in MODELS:
        if model in found:
            argv += [f"--{model}", found[model]["checkpoint"]]
    if ctx.volume:
        argv += ["--volume", ctx.volume] + (["--landmarks", ctx.landmarks] if ctx.landmarks else [])
    if work_size:
        argv += ["--work-size", str(work_size)]
    if ctx.rehearsal:
        argv += ["--iterations", "5"]
    rec = {"models": found, "notes": notes, "work_size": work_size, "device": ctx.device,
           "ct": ctx.volume or (next(iter(found.values())).get("ct") or {}).get("name") or "built-in phantom",
           "landmarks": ctx.landmarks,
           "runs": {k: {"step": m.get("step"), "total_steps": m.get("total_steps"), "stopped_by": m.get("stopped_by"),
                        "complete": m.get("complete")} for k, m in found.items()}}
    rec["commands"] = [run_command(Command("evaluate_models", argv), deadline, ctx.work)]
    doc = _load_json(out / "results.json")
    rec["evaluation"] = None
    if doc is not None:
        rec["evaluation"] = {k: doc.get(k) for k in ("command", "wall_s", "machine", "pairs", "work_size",
                                                     "register_preset", "summary", "tables_markdown")}
        rec["out_budget"] = out_budget(ctx.out, {"tables.md": 64 << 10, "evaluate_models.json": 1 << 20})
        if rec["out_budget"]["ok"]:
            header = (f"<!-- {doc.get('command')} | {(doc.get('machine') or {}).get('device_name')} | "
                      f"work size {work_size or 'the images'} -->\n\n")
            write_text_atomic(ctx.out / "tables.md", header + "".join(f"- note: {n}\n" for n in notes)
                              + ("\n" if notes else "") + (doc.get("tables_markdown") or ""))
    return rec


STEP_FUNCS = {
    "cuda_tests": step_cuda_tests,
    "drr_speed": step_drr_speed,
    "train_speed": step_train_speed,
    "register_speed": step_register_speed,
    "train_eval": step_train_eval,
    "train_model": step_train_model,
    "evaluate_models": step_evaluate_models,
}


# ----------------------------------------------------------------------------------------------------------
# targets: the numbers, each measured value beside its threshold
# ----------------------------------------------------------------------------------------------------------


def _comparisons(results: dict) -> list[dict]:
    return [c for ch in results.get("drr_speed", {}).get("chunks", []) or [] for c in ch.get("comparisons") or []]


def _find(comps, **key):
    for c in comps:
        if all(c.get(k) == v for k, v in key.items()):
            return c
    return None


def _target(name: str, value, threshold: str, met: bool | None, note: str = "") -> dict:
    return {"target": name, "measured": value, "threshold": threshold,
            "verdict": "not measured" if met is None else ("met" if met else "NOT met"), "note": note}


def targets(results: dict, rehearsal: bool = False, registration_only: bool = False) -> list[dict]:
    """The issue's targets with their measured values: met, NOT met, or not measured (never guessed). In a
    rehearsal the sizes are not the targets' sizes: values are shown, verdicts are not given.
    ``registration_only``: the registration targets alone (a command of train_model / evaluate_models)."""
    out = _registration_targets(results.get("evaluate_models") or {}) if registration_only else _targets(results)
    if rehearsal:
        for t in out:
            t["verdict"], t["note"] = "not measured", "rehearsal (tiny sizes)"
    return out


def _best(comps, **key):
    """The fastest ok warp_drr row of ``key`` over its pixel-mapping variants (tile), or None."""
    rows = [c for c in comps if all(c.get(k) == v for k, v in key.items()) and c.get("warp_median_ms")]
    return min(rows, key=lambda c: c["warp_median_ms"], default=None)


def _variant(c) -> str:
    if c is None:
        return ""
    tile = c.get("tile")
    mapping = "rows" if not tile else f"{tile}x{tile} tiles"
    return f"{mapping}; warp {c.get('warp_median_ms'):.3g} ms" + (
        f", DiffDRR {c['diffdrr_median_ms']:.3g} ms" if c.get("diffdrr_median_ms") else
        f", DiffDRR {c.get('diffdrr_status')}")


def _renderer_targets(comps: list[dict]) -> list[dict]:
    """The renderer's targets (Siddon, chest-CT shape, float32 storage unless said; forward + backward = the pose
    backward, default "auto"); each row is the fastest pixel mapping measured, named in the note."""
    out = []
    sid = dict(renderer="warp_drr", method="siddon", dtype="float32")
    fwd = _best(comps, **sid, size=256, batch=8, mode="forward")
    bwd = _best(comps, **sid, size=256, batch=8, mode="forward+backward", pose_backward="auto")
    for c, name, ms_need, x_need in ((fwd, "forward", 0.6, 150.0), (bwd, "forward + pose backward", 1.9, 100.0)):
        ms = c.get("warp_median_ms") if c else None
        out.append(_target(f"Siddon 256² B8 {name}", None if ms is None else f"{ms:.3g} ms", f"<= {ms_need} ms",
                           None if ms is None else ms <= ms_need, _variant(c)))
        sp = c.get("speedup") if c else None
        out.append(_target(f"Siddon 256² B8 {name}: DiffDRR time / warp_drr time",
                           None if sp is None else round(sp, 1), f">= {x_need:g}x",
                           None if sp is None else sp >= x_need, _variant(c)))
    for c, name, need in ((fwd, "forward", 2.0), (bwd, "forward + pose backward", 3.0)):
        ff = c.get("warp_floor_fraction") if c else None
        out.append(_target(f"Siddon 256² B8 {name}: time / bandwidth floor", None if not ff else round(1 / ff, 2),
                           f"<= {need:g}", None if not ff else 1 / ff <= need,
                           "floor = batch x volume bytes / measured copy bandwidth"))
    big = _best(comps, **sid, size=1536, batch=1, mode="forward+backward")
    ms = big.get("warp_median_ms") if big else None
    out.append(_target("Siddon 1536² B1 forward + pose backward", None if ms is None else f"{ms:.3g} ms", "<= 8 ms",
                       None if ms is None else ms <= 8.0, _variant(big)))
    one = _best(comps, **sid, size=256, batch=1, mode="forward+backward", pose_backward="auto")
    ms = one.get("warp_median_ms") if one else None
    out.append(_target("Siddon 256² B1 forward + pose backward, end to end", None if ms is None else f"{ms:.3g} ms",
                       "<= 0.3 ms", None if ms is None else ms <= 0.3, _variant(one)))
    host = one.get("warp_host_ms") if one else None
    out.append(_target("Siddon 256² B1 forward + pose backward: host time per call",
                       None if host is None else f"{host:.3g} ms", "<= 0.15 ms",
                       None if host is None else host <= 0.15, "time to return, kernels queued, no sync"))
    for dt in ("float16", "bfloat16"):
        h = _best(comps, renderer="warp_drr", method="siddon", dtype=dt, size=256, batch=8, mode="forward+backward")
        ratio = h["warp_median_ms"] / bwd["warp_median_ms"] if (h and bwd) else None
        out.append(_target(f"{dt} storage, Siddon 256² B8 forward + backward / float32",
                           None if ratio is None else round(ratio, 2), "<= 0.7",
                           None if ratio is None else ratio <= 0.7, _variant(h)))
    worst = None
    for c in comps:
        if c.get("renderer") == "warp_drr" and c.get("memory_ratio"):
            if worst is None or c["memory_ratio"] < worst["memory_ratio"]:
                worst = c
    mr = worst.get("memory_ratio") if worst else None
    out.append(_target("peak memory DiffDRR / warp_drr, the worst row where DiffDRR fits",
                       None if mr is None else round(mr, 1), ">= 50x", None if mr is None else mr >= 50,
                       "" if worst is None else f"{worst['method']} {worst['size']}² B{worst['batch']} "
                       f"{worst['mode']} {worst['dtype']}"))
    return out


def _targets(results: dict) -> list[dict]:
    out = _renderer_targets(_comparisons(results))
    records = results.get("train_speed", {}).get("records", []) or []
    # the phantom's rows (every record without a CT) give the targets; a CT's rows follow, named by the CT
    groups = [([rec for rec in records if not rec.get("ct")], "")]
    groups += [([rec], f" [{Path(rec['ct']).name}]") for rec in records if rec.get("ct")]
    for group, suffix in groups:
        rows = [r for rec in group for r in rec.get("rows") or []]
        cross = [r for r in rows if r.get("loss") == "cross-view" and r.get("image_size") == 256]
        best = max(cross, key=lambda r: r.get("views_per_s") or 0, default=None)
        v = best.get("views_per_s") if best else None
        out.append(_target(f"training views/s at 256² (renders included), best step variant{suffix}",
                           None if v is None else round(v), ">= 1500", None if v is None else v >= 1500))
        if best:
            out[-1]["note"] = (f"{best.get('variant')} (ran {best.get('ran')}"
                               + (f"; fallback: {best['fallback']}" if best.get("fallback") else "") + ")")
        p = best.get("paper_schedule_s") if best else None
        out.append(_target(f"the paper's 400,000 DRRs, cross-view model{suffix}",
                           None if p is None else f"{p / 60:.1f} min", "<= 5 min", None if p is None else p <= 300))
    for row in results.get("register_speed", {}).get("rows") or []:
        if row.get("iterations") != 500 or row.get("image_size") != 256 or row.get("views") != 2:
            continue  # another configuration (a rehearsal): not the target's
        ms = row.get("median_ms")
        label = row.get("similarity") + (f", {row['engine']}" if row.get("engine") else "")
        if row.get("groups", 1) != 1:
            continue  # the batch rows have their own target below
        out.append(_target(f"fine registration, 500 iterations of a 2-view pair at 256² ({label})",
                           None if ms is None else f"{ms / 1e3:.3f} s", "<= 0.5 s",
                           None if ms is None else ms <= 500))
        host = row.get("host_ms_per_iteration")
        if row.get("engine") and str(row["engine"]).startswith("graph"):
            out.append(_target(f"host time per registration iteration, graph replay ({row.get('similarity')})",
                               None if host is None else f"{host:.3g} ms", "<= 0.2 ms",
                               None if host is None else host <= 0.2))
    for row in results.get("register_speed", {}).get("rows") or []:
        if row.get("iterations") != 500 or row.get("image_size") != 256 or row.get("groups") != 32:
            continue
        v = row.get("pairs_per_s")
        out.append(_target(f"32 pairs in one batch, 500 iterations each, 256² ({row.get('similarity')}, "
                           f"{row.get('engine')})", None if v is None else f"{v:.3g} pairs/s", ">= 4 pairs/s",
                           None if v is None else v >= 4))
    # one model per command (evaluate_models) where it ran, else the time-shared train_eval
    out += _registration_targets(results.get("evaluate_models") or results.get("train_eval", {}))
    return out


def _stage(summary: dict, method: str, stage: str) -> dict:
    return ((summary or {}).get("total", {}).get(method, {}) or {}).get(stage, {}) or {}


def _registration_targets(te: dict) -> list[dict]:
    ev = (te or {}).get("evaluation") or {}
    summary = ev.get("summary") or {}
    methods = summary.get("methods", [])
    out = []
    cross = next((m for m in methods if m.lower().startswith("cross")), None)
    single = next((m for m in methods if "diffpose" in m.lower()), None)  # the paper's single-view column
    ablation = next((m for m in methods if "ablation" in m.lower()), None)

    def med(m, stage):
        s = _stage(summary, m, stage).get("mtre_3d_mm") or {}
        return s.get("median")

    def smrsr(m, stage):
        v = _stage(summary, m, stage).get("smrsr_3d")
        return v.get("rate") if isinstance(v, dict) else v

    c0, c1, sr = (med(cross, "coarse"), med(cross, "fine"), smrsr(cross, "fine")) if cross else (None,) * 3
    out.append(_target("coarse (regressor) median 3D mTRE, cross-view", _r(c0), "<= 5 mm",
                       None if c0 is None else c0 <= 5))
    out.append(_target("fine median 3D mTRE, cross-view", _r(c1), "<= 0.5 mm", None if c1 is None else c1 <= 0.5))
    out.append(_target("fine SMRSR (3D mTRE), cross-view", _r(sr), ">= 95 %",
                       None if sr is None else (sr if sr > 1 else 100 * sr) >= 95))
    for other, label in ((single, "DiffPose single-view"), (ablation, "single-view ablation")):
        for stage in ("coarse", "fine"):
            a = med(cross, stage) if cross else None
            b = med(other, stage) if other else None
            out.append(_target(f"{stage}: cross-view median 3D mTRE <= {label}",
                               None if a is None or b is None else f"{_r(a)} vs {_r(b)} mm", "cross <= single",
                               None if a is None or b is None else a <= b))
    ct = (te or {}).get("ct")
    if ct and ct != "built-in phantom":  # name the CT in every row, so two campaigns' tables can sit side by side
        for t in out:
            t["target"] += f" [{Path(ct).name}]"
    runs = (te or {}).get("runs") or {}
    for name, r in runs.items():
        full = PAPER_STEPS.get(name, 25_000)
        if r.get("stopped_by") == "time_budget" or (r.get("step") or 0) < full:
            out[-1]["note"] = (out[-1]["note"] + "; " if out[-1]["note"] else "") + (
                f"{name}: {r.get('step')} of its {full:,} steps at the paper's scale ({r.get('stopped_by')})")
    return out


#: Each model's steps at the paper's scale (gpu preset: 8 samples a step): its DRR budget / its DRRs per step.
PAPER_STEPS = {"cross": 25_000, "single": 25_000, "diffpose": 100_000}


def _r(x, digits=3):
    return None if x is None or (isinstance(x, float) and not math.isfinite(x)) else round(float(x), digits)


# ----------------------------------------------------------------------------------------------------------
# summary.md sections
# ----------------------------------------------------------------------------------------------------------


def _commands_md(rec: dict) -> str:
    lines = ["| command | status | wall s |", "| --- | --- | --- |"]
    for c in rec.get("commands", []):
        lines.append(f"| `{c['label']}` | {c['status']} | {c.get('wall_s', 0):.1f} |")
    return "\n".join(lines)


def section(name: str, rec: dict) -> str:
    parts = [f"\n## {name} — {rec['status']} ({rec['wall_s']:.0f} s)\n", _commands_md(rec)]
    if name == "cuda_tests":
        env = rec.get("environment", {})
        parts.append(f"\nGPU {env.get('gpu')} · torch {env.get('torch')} (CUDA {env.get('cuda_runtime')}) · "
                     f"warp {env.get('warp')} (CPU backend: {env.get('warp_cpu_backend')}) · commit "
                     f"{env.get('commit')}{' (dirty)' if env.get('dirty') else ''}\n")
        parts.append("counts: " + ", ".join(f"{k} {v}" for k, v in sorted(rec.get("counts", {}).items())))
        bad = [t for t in rec.get("tests", []) if t["outcome"] in ("failed", "error")]
        if bad:
            parts.append("\n| test | outcome | message |\n| --- | --- | --- |")
            for t in bad:
                msg = " ".join(t["message"].split())[:300].replace("|", "\\|")
                parts.append(f"| `{t['test']}` | {t['outcome']} | {msg} |")
    elif name == "drr_speed":
        for ch in rec.get("chunks", []):
            bw = (ch.get("bandwidth") or {}).get("gbps")
            parts.append(f"\n### {ch['chunk']}\n\n`{ch.get('command')}`" + (f" · copy bandwidth {bw:.0f} GB/s"
                                                                               if bw else ""))
            for s in ch.get("sanity") or []:
                if s.get("status") == "ok":
                    parts.append(f"\nsanity {s['method']}: warp_drr vs DiffDRR relative L2 {s['rel_l2']:.2e} "
                                 f"({'OK' if s['passed'] else 'MISMATCH'})")
            parts.append("\n```\n" + (ch.get("table") or "") + "\n```")
    elif name in ("train_speed", "register_speed"):
        tables = [r.get("table") for r in rec.get("records", [])] if name == "train_speed" else [rec.get("table")]
        for t in tables:
            if t:
                parts.append("\n```\n" + t + "\n```")
    elif name == "train_eval":
        parts.append(f"\nCT: {rec.get('ct')}" + (f" · landmarks {rec['landmarks']}" if rec.get("landmarks") else ""))
        for run, r in (rec.get("runs") or {}).items():
            val = r.get("val") or {}
            parts.append(f"\n- {run}: step {r.get('step')}/{r.get('total_steps')} ({r.get('stopped_by')}), "
                         f"{(r.get('views_per_s') or 0):.0f} views/s, held-out mTRE {val.get('mtre_mm')} mm "
                         f"(median {val.get('mtre_median_mm')})")
        ev = rec.get("evaluation") or {}
        if ev.get("tables_markdown"):
            parts.append(f"\n`{ev.get('command')}`\n\n" + ev["tables_markdown"])
    elif name == "train_model":
        plan, run = rec.get("plan") or {}, rec.get("run") or {}
        parts.append(f"\n{plan.get('label')} on {rec.get('ct')}: {plan.get('steps', 0):,} steps x "
                     f"{plan.get('drrs_per_step')} DRRs = {plan.get('drr_budget', 0):,} DRRs "
                     f"({plan.get('renders_per_step')} renders per step)")
        if plan.get("measured"):
            parts.append(f"\nmeasured {plan['measured']['views_per_s']:.0f} views/s ({plan['measured']['variant']}, "
                         f"train_speed): {plan['training_s_at_measured_rate']:.0f} s of training for the budget")
        if rec.get("already_trained"):
            parts.append("\nalready trained in --work: exported again")
        elif rec.get("resumed"):
            parts.append(f"\nresumed from {rec.get('run_dir')}/last.pt (step {rec.get('resumed_from_step')})")
        val = run.get("val") or {}
        if run:
            parts.append(f"\n- step {run.get('step')}/{run.get('total_steps')} ({run.get('stopped_by')}), "
                         f"{(run.get('views_per_s') or 0):.0f} views/s, held-out mTRE {_r(val.get('mtre_mm'), 2)} mm "
                         f"(median {_r(val.get('mtre_median_mm'), 2)})")
        if rec.get("parts"):
            pr = rec["parts"]
            parts.append(f"\n- {pr['manifest']}: {pr['bytes'] / 2**20:.1f} MiB in {len(pr['parts'])} part(s), "
                         f"sha256 {pr['sha256'][:16]}...: " + ", ".join(n for n, _ in pr["parts"]))
        if rec.get("next"):
            parts.append(f"\n- next: {rec['next']}")
    elif name == "evaluate_models":
        parts.append(f"\nCT: {rec.get('ct')}" + (f" · landmarks {rec['landmarks']}" if rec.get("landmarks") else "")
                     + f" · device {rec.get('device')} · fine-registration working size "
                     f"{rec.get('work_size') or 'the images'}")
        for model, m in (rec.get("models") or {}).items():
            parts.append(f"\n- {model}: step {m.get('step')}/{m.get('total_steps')} ({m.get('stopped_by')}), from "
                         f"{m.get('from')}")
        for n in rec.get("notes") or []:
            parts.append(f"\n- note: {n}")
        ev = rec.get("evaluation") or {}
        if ev.get("tables_markdown"):
            parts.append(f"\n`{ev.get('command')}`\n\n" + ev["tables_markdown"])
    if rec.get("error"):
        parts.append(f"\nerror: {rec['error']}")
    return "\n".join(parts) + "\n"


def targets_md(rows: list[dict]) -> str:
    lines = ["\n## targets\n", "| target | measured | threshold | verdict | note |", "| --- | --- | --- | --- | --- |"]
    for t in rows:
        lines.append(f"| {t['target']} | {t['measured']} | {t['threshold']} | {t['verdict']} | {t['note']} |")
    return "\n".join(lines) + "\n"


# ----------------------------------------------------------------------------------------------------------
# main
# ----------------------------------------------------------------------------------------------------------


def _csv(s: str) -> list[str]:
    names = [x.strip() for x in s.split(",") if x.strip()]
    bad = [n for n in names if n not in ALL_STEPS]
    if bad:
        raise argparse.ArgumentTypeError(f"unknown step(s) {bad}; the steps are {list(ALL_STEPS)}")
    return names


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0],
                                formatter_class=argparse.RawDescriptionHelpFormatter,
                                epilog="Steps: " + ", ".join(STEPS) + "; with --only: " + ", ".join(EXTRA_STEPS))
    p.add_argument("--out", required=True, help="result folder: summary.md, campaign.json, <step>.json")
    p.add_argument("--work", default=None, help="logs, raw JSON and checkpoints (default: runs/campaign_work)")
    p.add_argument("--budget-s", type=float, default=540.0, help="wall-clock seconds for the whole campaign")
    p.add_argument("--device", default="cuda", choices=("cuda", "cpu"), help="device of every step")
    p.add_argument("--only", type=_csv, default=None, help="comma list of steps to run")
    p.add_argument("--skip", type=_csv, default=[], help="comma list of steps to leave out")
    p.add_argument("--pairs", type=int, default=50, help="simulated pairs for mvreg.evaluate")
    p.add_argument("--shares", default=None,
                   help="budget shares of the steps run, e.g. cuda_tests=0.25,drr_speed=0.35 (default: "
                   + ",".join(f"{k}={v:g}" for k, v in SHARES.items()) + "; renormalised over the steps run)")
    p.add_argument("--chunks", default="",
                   help="comma list of drr_speed chunks to run (default: all; the first is 'target')")
    p.add_argument("--quick", action="store_true",
                   help="a short window: registration and training rows at the targets' configuration only "
                   "(ncc, 2 repeats; eager / graph / graph+bf16)")
    p.add_argument("--tests", default="tests",
                   help="comma list of test paths the cuda_tests step collects (default: tests)")
    p.add_argument("--volume", default=None,
                   help="train_eval trains and evaluates on this CT (HU; any format mvreg.train reads) instead of "
                   "the built-in phantom, e.g. DiffDRR's chest CT")
    p.add_argument("--landmarks", default=None,
                   help="landmarks of --volume for the 3D mTRE, e.g. benchmarks/data/diffdrr_chest_landmarks.csv")
    p.add_argument("--train-rate", type=float, default=None,
                   help="train_eval's training speed in optimisation steps/s (cross-view, 256², 8 pairs per step) "
                   "when this campaign does not run train_speed, e.g. the rate an earlier run measured on the "
                   "same card (default: train_speed's row, else 5)")
    p.add_argument("--commit", default=None,
                   help="the commit measured, recorded where the checkout has no git metadata (a copied tree)")
    p.add_argument("--rehearsal", action="store_true",
                   help="tiny sizes everywhere (for a CPU rehearsal of the whole campaign in a minute or two)")
    p.add_argument("--model", default=None, choices=tuple(MODELS),
                   help="train_model: the one model this command trains at its full budget: cross (400,000 DRRs), "
                   "single (the ablation, 400,000) or diffpose (DiffPose's recipe, 800,000)")
    p.add_argument("--parts", nargs="+", default=[], metavar="DIR",
                   help="evaluate_models: train_model's output folders (a manifest and its parts each); default: "
                   "the models train_model trained in --work")
    p.add_argument("--work-size", type=int, default=None, metavar="N",
                   help="evaluate_models: mvreg.evaluate --work-size, the fine registration's working size "
                   f"(default: the images' size on the GPU, {CPU_WORK_SIZE} on the CPU)")
    return p


def main(argv=None) -> int:
    args = build_parser().parse_args(argv)
    if not (math.isfinite(args.budget_s) and args.budget_s > 0):
        raise SystemExit("--budget-s must be a positive number of seconds")
    t0 = time.monotonic()
    end = t0 + args.budget_s
    out = Path(args.out)
    work = Path(args.work) if args.work else ROOT / "runs" / "campaign_work"
    out.mkdir(parents=True, exist_ok=True)
    work.mkdir(parents=True, exist_ok=True)
    steps = [s for s in ALL_STEPS if s in (args.only or STEPS) and s not in args.skip]
    ctx = Context(device=args.device, rehearsal=args.rehearsal, work=work, python=sys.executable, pairs=args.pairs,
                  tests=[t.strip() for t in args.tests.split(",") if t.strip()],
                  chunks=[c.strip() for c in args.chunks.split(",") if c.strip()], quick=args.quick,
                  volume=args.volume, landmarks=args.landmarks, train_rate=args.train_rate, out=out,
                  model=args.model, parts=list(args.parts), work_size=args.work_size)
    if "train_model" in steps and args.model is None:
        raise SystemExit("train_model needs --model cross|single|diffpose (one model per command)")
    if args.model is not None and "train_model" not in steps:
        raise SystemExit("--model is train_model's: add --only train_model")
    if args.parts and "evaluate_models" not in steps:
        raise SystemExit("--parts is evaluate_models': add --only evaluate_models")
    if args.work_size is not None and args.work_size < 8:
        raise SystemExit("--work-size must be at least 8 pixels")
    if args.train_rate is not None and not (math.isfinite(args.train_rate) and args.train_rate > 0):
        raise SystemExit("--train-rate must be a positive number of steps per second")
    if args.landmarks and not args.volume:
        raise SystemExit("--landmarks needs --volume (the built-in phantom has its own landmarks)")
    for path in (args.volume, args.landmarks):
        if path and not Path(path).is_file():
            raise SystemExit(f"not found: {path}")
    # the commands run in the repository's root: paths as given from anywhere else would not be found there
    ctx.volume = str(Path(args.volume).resolve()) if args.volume else None
    ctx.landmarks = str(Path(args.landmarks).resolve()) if args.landmarks else None
    campaign = {"schema": SCHEMA, "created": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
                "command": "python benchmarks/gpu_campaign.py " + " ".join(sys.argv[1:] if argv is None else argv),
                "budget_s": args.budget_s, "device": args.device, "commit": args.commit or _git_commit(), "rehearsal": args.rehearsal, "steps": steps,
                "done": {}, "targets": []}
    summary = out / "summary.md"
    summary.unlink(missing_ok=True)
    append_atomic(summary, f"# GPU campaign\n\n`{campaign['command']}` · commit {campaign['commit']} · started "
                           f"{campaign['created']} · budget "
                           f"{args.budget_s:.0f} s · steps {', '.join(steps)}\n")
    write_json_atomic(out / "campaign.json", campaign)
    shares = dict(SHARES)
    for item in (args.shares or "").split(","):
        if item.strip():
            name, _, value = item.partition("=")
            if name.strip() not in SHARES:
                raise SystemExit(f"--shares: unknown step {name.strip()!r}; the steps are {list(STEPS)}")
            try:
                shares[name.strip()] = float(value)
            except ValueError:
                raise SystemExit(f"--shares: {item!r} is not step=fraction") from None
    carry = 0.0
    share_sum = sum(shares[s] for s in steps) or 1.0
    for i, name in enumerate(steps):
        now = time.monotonic()
        left = end - now
        if i < len(steps) - 1:
            allot = min(left, shares[name] / share_sum * args.budget_s + carry)
        else:
            allot = left
        deadline = now + max(allot, 0.0)
        print(f"[campaign] step {name}: up to {allot:.0f} s ({left:.0f} s of the budget left)", flush=True)
        t_step = time.monotonic()
        try:
            rec = STEP_FUNCS[name](ctx, deadline)
            if name == "cuda_tests" and campaign["commit"]:
                rec["environment"]["commit"] = rec["environment"].get("commit") or campaign["commit"]
            statuses = {c["status"] for c in rec.get("commands", [])}
            if "status" not in rec:  # a step may judge itself (train_model: a model short of its budget is partial)
                rec["status"] = "ok" if statuses <= {"ok"} and statuses else (
                    "not run" if statuses <= {"not run"} else "partial")
            elif rec["status"] == "ok" and not statuses <= {"ok"}:
                rec["status"] = "partial"
        except Exception as exc:  # a bug in one step's bookkeeping must not lose the others
            rec = {"status": "error", "error": f"{type(exc).__name__}: {exc}", "commands": []}
            print(f"[campaign] step {name}: error: {rec['error']}", file=sys.stderr, flush=True)
        rec["step"] = name
        rec["wall_s"] = time.monotonic() - t_step
        carry = max(0.0, allot - rec["wall_s"])
        ctx.results[name] = rec
        write_json_atomic(out / f"{name}.json", rec)
        append_atomic(summary, section(name, rec))
        campaign["done"][name] = {"status": rec["status"], "wall_s": round(rec["wall_s"], 1)}
        campaign["targets"] = targets(ctx.results, rehearsal=args.rehearsal,
                                      registration_only=set(steps) <= set(EXTRA_STEPS))
        write_json_atomic(out / "campaign.json", campaign)
    append_atomic(summary, targets_md(campaign["targets"]))
    campaign["wall_s"] = time.monotonic() - t0
    # what a GPU machine brings back of DIR: this file itself counted, at its size once rewritten
    campaign["out_budget"] = out_budget(out, {"campaign.json": len(json.dumps(campaign, indent=2)) + 4096})
    write_json_atomic(out / "campaign.json", campaign)
    print(targets_md(campaign["targets"]))
    if not campaign["out_budget"]["ok"]:
        print(f"[campaign] warning: {out} passes the output budget: {'; '.join(campaign['out_budget']['problems'])}",
              file=sys.stderr, flush=True)
    print(f"[campaign] done in {campaign['wall_s']:.0f} s; results in {out}", flush=True)
    ok = all(d["status"] == "ok" for d in campaign["done"].values()) and campaign["out_budget"]["ok"]
    return 0 if ok else 1


def _terminate(signum, frame):  # a SIGTERM ends the campaign as Ctrl-C does: the running command is stopped first
    raise SystemExit(128 + signum)


if __name__ == "__main__":
    signal.signal(signal.SIGTERM, _terminate)
    sys.exit(main())
