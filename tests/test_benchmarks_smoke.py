"""Smoke test of benchmarks/drr_speed.py: a tiny CPU run writes the JSON rows the docs are built from."""

import importlib.util
import json
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent


def _load(name):
    spec = importlib.util.spec_from_file_location(f"_bench_{name}", ROOT / "benchmarks" / f"{name}.py")
    module = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = module  # dataclasses look their module up there
    spec.loader.exec_module(module)
    return module


@pytest.fixture(scope="module")
def drr_speed():
    return _load("drr_speed")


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

    dd_rows = [r for r in data["rows"] if r["renderer"] == "diffdrr"]
    assert len(data["comparisons"]) == 2 * len(expected)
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


def test_pose_mapping_is_a_proper_rotation(drr_speed):
    import numpy as np

    E = drr_speed.diffdrr_poses(3, 510.0, 0, 5.0, 10.0)
    T = drr_speed.warp_poses(E)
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


@pytest.mark.parametrize("method", ["siddon", "trilinear"])
def test_project_row_renders_the_module_image(drr_speed, method):
    """The project() row times the same rays, method and sampling as the module row."""
    import numpy as np
    import torch

    args = drr_speed.build_parser().parse_args(
        ["--device", "cpu", "--synthetic", "--volume-shape", "24,20,16", "--volume-spacing", "8,8,8"]
    )
    drr_speed._finish_args(args)
    wl = drr_speed.load_workload(args)
    E = drr_speed.diffdrr_poses(2, args.sdr, 0, 5.0, 10.0)
    cfg = (wl, torch.device("cpu"), 12, 40.0, args.sdd, method, torch.float32, 2.0)
    module, project = drr_speed.WarpRenderer(*cfg), drr_speed.ProjectRenderer(*cfg)
    with torch.no_grad():
        a = module.render(module.pose(E))
        b = project.render(project.pose(E))
    assert a.shape == b.shape == (2, 1, 12, 12) and float(a.abs().max()) > 0
    np.testing.assert_allclose(b.numpy(), a.numpy(), rtol=1e-5, atol=1e-5 * float(a.abs().max()))
