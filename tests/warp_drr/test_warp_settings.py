"""Importing and using warp_drr leaves Warp's global settings as the caller had them: the renderer silences Warp's
informational lines only around its own Warp initialisation and module loads, not for the caller's Warp code."""

import os
import subprocess
import sys
from pathlib import Path

import warp as wp

from warp_drr import _runtime

ROOT = Path(__file__).resolve().parents[2]

# A fresh interpreter (this one imported warp_drr long ago): Warp's settings before and after the import and a
# render, what the render printed, and whether the caller's own kernel still gets Warp's INFO line.
SCRIPT = r"""
import contextlib, io, json
import warp as wp

def settings():  # kernel_cache_dir: filled in by wp.init() itself, whoever calls it
    return {k: repr(v) for k, v in vars(wp.config).items()
            if not k.startswith("_") and k != "kernel_cache_dir" and isinstance(v, (bool, int, float, str, type(None)))}

before = settings()
import torch
import warp_drr
after_import = settings()

drr = warp_drr.DRR(torch.rand(6, 5, 4), torch.eye(4, dtype=torch.float64), warp_drr.Detector(3, 4, 100.0, 1.0, 1.0))
T = torch.eye(4)[None]
T[0, 2, 3] = -50.0
buf = io.StringIO()
with contextlib.redirect_stdout(buf):
    drr(T)
after_render = settings()

@wp.kernel
def user_kernel(x: wp.array(dtype=float)):
    x[wp.tid()] = 1.0

user = io.StringIO()
with contextlib.redirect_stdout(user):
    wp.launch(user_kernel, dim=2, inputs=[wp.zeros(2, dtype=float, device="cpu")], device="cpu")
print(json.dumps({"before": before, "after_import": after_import, "after_render": after_render,
                  "render_printed": buf.getvalue(), "user_printed": user.getvalue()}))
"""


def test_import_and_render_leave_warp_settings_alone(tmp_path):
    import json

    script = tmp_path / "caller.py"  # Warp reads a kernel's source from its file
    script.write_text(SCRIPT)
    env = {**os.environ, "PYTHONPATH": os.pathsep.join([str(ROOT), os.environ.get("PYTHONPATH", "")])}
    proc = subprocess.run(
        [sys.executable, str(script)], cwd=tmp_path, env=env, capture_output=True, text=True, timeout=300
    )
    assert proc.returncode == 0, proc.stdout[-3000:] + proc.stderr[-3000:]
    out = json.loads(proc.stdout.strip().splitlines()[-1])
    assert out["before"]["log_level"] == repr(wp.LOG_INFO)  # Warp's default, the case the renderer once changed
    assert out["after_import"] == out["before"]
    assert out["after_render"] == out["before"]
    assert "Warp" not in out["render_printed"] and "Module" not in out["render_printed"], out["render_printed"]
    assert "Module" in out["user_printed"], out["user_printed"]  # the caller's kernel: Warp's INFO line as usual


def test_quiet_scope_restores_and_respects_the_callers_level():
    level = wp.config.log_level
    try:
        wp.config.log_level = wp.LOG_INFO
        with _runtime.quiet_warp():
            assert wp.config.log_level == wp.LOG_WARNING
            with _runtime.quiet_warp():  # nested: restored once, by the outer scope
                pass
            assert wp.config.log_level == wp.LOG_WARNING
        assert wp.config.log_level == wp.LOG_INFO
        for chosen in (wp.LOG_DEBUG, wp.LOG_ERROR):  # a level the caller picked is theirs
            wp.config.log_level = chosen
            with _runtime.quiet_warp():
                assert wp.config.log_level == chosen
            assert wp.config.log_level == chosen
    finally:
        wp.config.log_level = level
