"""warp_drr.init_warp(quiet_missing_driver=True) drops exactly Warp's missing-CUDA-driver line from stderr,
passes everything else on, and changes none of Warp's settings."""

import json
import os
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]


def _run(code: str, tmp_path) -> subprocess.CompletedProcess:
    script = tmp_path / "caller.py"  # Warp reads a kernel's source from its file
    script.write_text(code)
    path = os.pathsep.join([str(ROOT), os.environ.get("PYTHONPATH", "")])
    proc = subprocess.run([sys.executable, str(script)], cwd=tmp_path, env={**os.environ, "PYTHONPATH": path},
                          capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stdout[-3000:] + proc.stderr[-3000:]
    return proc


def test_only_the_missing_driver_line_is_dropped(tmp_path):
    """Warp's native initialisation stood in for by one that writes the line, and another, to descriptor 2."""
    proc = _run(
        "import os, warp\n"
        "def native_init():\n"
        "    os.write(2, b'Warp CUDA warning: Could not find or load the NVIDIA CUDA driver. GPU '\n"
        "                b'execution will not be available.\\nWarp: something else worth seeing\\n')\n"
        "warp.init = native_init\n"
        "import warp_drr\n"
        "warp_drr.init_warp(quiet_missing_driver=True)\n"
        "warp_drr.init_warp(quiet_missing_driver=True)  # once initialised, nothing more\n"
        "os.write(2, b'after\\n')\n",
        tmp_path,
    )
    assert proc.stderr == "Warp: something else worth seeing\nafter\n"


def test_quiet_init_leaves_warps_settings_and_the_callers_kernels_alone(tmp_path):
    proc = _run(
        "import contextlib, io, json\n"
        "import warp as wp\n"
        "def settings():\n"
        "    return {k: repr(v) for k, v in vars(wp.config).items() if not k.startswith('_')\n"
        "            and k != 'kernel_cache_dir' and isinstance(v, (bool, int, float, str, type(None)))}\n"
        "before = settings()\n"
        "import warp_drr\n"
        "warp_drr.init_warp(quiet_missing_driver=True)\n"
        "after = settings()\n"
        "@wp.kernel\n"
        "def user_kernel(x: wp.array(dtype=float)):\n"
        "    x[wp.tid()] = 1.0\n"
        "user = io.StringIO()\n"
        "with contextlib.redirect_stdout(user):\n"
        "    wp.launch(user_kernel, dim=2, inputs=[wp.zeros(2, dtype=float, device='cpu')], device='cpu')\n"
        "print(json.dumps({'same': before == after, 'user_printed': user.getvalue()}))\n",
        tmp_path,
    )
    out = json.loads(proc.stdout.strip().splitlines()[-1])
    assert out["same"]
    assert "Module" in out["user_printed"], out  # the caller's kernel: Warp's INFO line as usual
    assert "Could not find or load the NVIDIA CUDA driver" not in proc.stderr
    assert len(proc.stdout.strip().splitlines()) == 1, proc.stdout  # no banner from the initialisation
