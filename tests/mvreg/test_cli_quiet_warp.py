"""On a machine without a CUDA driver, Warp's initialisation writes ``Warp CUDA warning: Could not find or
load the NVIDIA CUDA driver...`` to stderr from its native library. The command lines, run on the CPU, drop
that line; the library leaves Warp's output as Warp makes it."""

import os
import subprocess
import sys
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[2]
LINE = "Could not find or load the NVIDIA CUDA driver"

RENDER = (
    "import torch, warp_drr\n"
    "drr = warp_drr.DRR(torch.rand(6, 5, 4), torch.eye(4, dtype=torch.float64),\n"
    "                   warp_drr.Detector(3, 4, 100.0, 1.0, 1.0))\n"
    "T = torch.eye(4)[None]\n"
    "T[0, 2, 3] = -50.0\n"
    "drr(T)\n"
)


def _stderr(args: list[str], cwd: Path) -> str:
    env = {**os.environ, "PYTHONPATH": os.pathsep.join([str(REPO), os.environ.get("PYTHONPATH", "")])}
    proc = subprocess.run(
        [sys.executable, *args], cwd=cwd, env=env, capture_output=True, text=True, timeout=600
    )
    assert proc.returncode == 0, proc.stdout[-3000:] + proc.stderr[-3000:]
    return proc.stderr


@pytest.fixture(scope="module")
def warp_prints_the_line(tmp_path_factory) -> bool:
    """Whether Warp itself prints the line here (no CUDA driver), judged from a bare ``wp.init()``."""
    return LINE in _stderr(["-c", "import warp; warp.init()"], tmp_path_factory.mktemp("probe"))


def test_the_library_leaves_warps_line_as_warp_prints_it(warp_prints_the_line, tmp_path):
    assert (LINE in _stderr(["-c", RENDER], tmp_path)) == warp_prints_the_line


COMMANDS = {
    "simulate": ["-m", "mvreg.simulate", "--out", "sim", "--size", "8", "--phantom-shape", "8", "--clean",
                 "--device", "cpu"],
    "train": ["-m", "mvreg.train", "--device", "cpu", "--batch-size", "2", "--views", "2", "--image-size",
              "16", "--val-samples", "2", "--steps-per-epoch", "1", "--steps", "1", "--set",
              "data.phantom_shape=16,16,16", "--set", "model.hidden=8", "--set", "optim.warmup_steps=1",
              "--out", "train"],
    # register and evaluate resolve --device with mvreg._cli.parse_device, then render
    "register/evaluate --device": ["-c", "from mvreg._cli import parse_device\nparse_device('cpu')\n"
                                   + RENDER],
    "benchmarks --device": ["-c", f"import sys\nsys.path.insert(0, {str(REPO / 'benchmarks')!r})\n"
                            "import _measure\n_measure.resolve_device('cpu')\n" + RENDER],
}


@pytest.mark.parametrize("command", list(COMMANDS))
def test_commands_on_the_cpu_do_not_print_it(command, warp_prints_the_line, tmp_path):
    """Meaningful where Warp prints the line (a machine without a CUDA driver, as the fixture finds);
    elsewhere the line cannot appear either way."""
    err = _stderr(COMMANDS[command], tmp_path)
    assert LINE not in err, err[-2000:]
