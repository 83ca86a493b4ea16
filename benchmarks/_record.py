"""What a benchmark run records about itself (machine, GPU, package versions, commit, time) and how it writes its
results: the JSON record and the printed table. Measurement itself is in ``_measure.py``.
"""

from __future__ import annotations

import datetime as _dt
import importlib
import importlib.metadata
import json
import math
import os
import platform
import subprocess
import sys
import time
from collections.abc import Iterable
from pathlib import Path

import torch

REPO_ROOT = Path(__file__).resolve().parent.parent


# --------------------------------------------------------------------------------------------------------------
# Machine, versions, commit
# --------------------------------------------------------------------------------------------------------------


def _cpu_model() -> str:
    try:
        with open("/proc/cpuinfo") as f:
            for line in f:
                if line.startswith("model name"):
                    return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or platform.machine()


def _physical_cores() -> int | None:
    try:
        pairs, phys, core = set(), None, None
        with open("/proc/cpuinfo") as f:
            for line in f:
                if line.startswith("physical id"):
                    phys = line.split(":", 1)[1].strip()
                elif line.startswith("core id"):
                    core = line.split(":", 1)[1].strip()
                elif not line.strip():
                    if core is not None:
                        pairs.add((phys, core))
                    phys = core = None
        if core is not None:
            pairs.add((phys, core))
        return len(pairs) or None
    except OSError:
        return None


def machine_info() -> dict:
    """The machine, without its host name: CPU model, cores, memory, OS and Python."""
    try:
        usable = len(os.sched_getaffinity(0))
    except AttributeError:  # pragma: no cover - not Linux
        usable = os.cpu_count()
    mem = None
    try:
        mem = os.sysconf("SC_PAGE_SIZE") * os.sysconf("SC_PHYS_PAGES")
    except (ValueError, OSError, AttributeError):
        pass
    return {
        "cpu_model": _cpu_model(),
        "logical_cores": os.cpu_count(),
        "physical_cores": _physical_cores(),
        "usable_cores": usable,
        "torch_threads": torch.get_num_threads(),
        "memory_bytes": mem,
        "os": platform.system(),
        "arch": platform.machine(),
        "python": platform.python_version(),
    }


def gpu_info(device: torch.device) -> dict | None:
    if device.type != "cuda":
        return None
    p = torch.cuda.get_device_properties(device)
    return {
        "name": p.name,
        "memory_bytes": p.total_memory,
        "capability": f"{p.major}.{p.minor}",
        "multiprocessors": p.multi_processor_count,
        "torch_cuda": torch.version.cuda,
    }


def package_versions(names: Iterable[str]) -> dict:
    """Installed version of each distribution / module (None when absent). Imports nothing new."""
    out = {}
    for name in names:
        v = None
        try:
            v = importlib.metadata.version(name)
        except importlib.metadata.PackageNotFoundError:
            mod = sys.modules.get(name.replace("-", "_"))
            v = getattr(mod, "__version__", None) if mod else None
        out[name] = v
    return out


def module_version(module_name: str) -> str | None:
    """``__version__`` of an importable module (imports it), else its distribution version, else None."""
    try:
        mod = importlib.import_module(module_name)
    except Exception:  # noqa: BLE001 - absent or broken both mean "no version"
        return None
    v = getattr(mod, "__version__", None)
    if v is None:
        try:
            v = importlib.metadata.version(module_name)
        except importlib.metadata.PackageNotFoundError:
            v = None
    return v


def git_info(root: Path = REPO_ROOT) -> dict:
    """Commit of the checkout the benchmark ran from, and whether the working tree had changes."""

    def run(*args):
        try:
            r = subprocess.run(
                ["git", *args], cwd=root, capture_output=True, text=True, timeout=10, check=False
            )
            return r.stdout.strip() if r.returncode == 0 else None
        except (OSError, subprocess.SubprocessError):
            return None

    commit = run("rev-parse", "HEAD")
    status = run("status", "--porcelain", "--untracked-files=no")
    return {"commit": commit, "dirty": None if status is None else bool(status)}


def utc_now() -> str:
    return _dt.datetime.now(_dt.timezone.utc).replace(microsecond=0).isoformat()


# --------------------------------------------------------------------------------------------------------------
# Output
# --------------------------------------------------------------------------------------------------------------


def _jsonable(x):
    if isinstance(x, float):
        return x if math.isfinite(x) else None
    if isinstance(x, dict):
        return {str(k): _jsonable(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [_jsonable(v) for v in x]
    if isinstance(x, (torch.dtype, torch.device, Path)):
        return str(x)
    if isinstance(x, torch.Tensor):
        return _jsonable(x.tolist())
    if hasattr(x, "item") and callable(x.item):  # numpy scalars
        try:
            return _jsonable(x.item())
        except (TypeError, ValueError):
            pass
    return x


def write_json(path: str | os.PathLike, obj: dict) -> Path:
    """Write ``obj`` as indented JSON (NaN/Inf become null), creating parent folders."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_suffix(path.suffix + ".tmp")
    with open(tmp, "w") as f:
        json.dump(_jsonable(obj), f, indent=1, allow_nan=False)
        f.write("\n")
    os.replace(tmp, path)
    return path


def write_run_record(path, *, schema: str, t_start: float, device, machine, gpu, args, rows, table: str) -> Path:
    """The JSON record shared by the training and registration benchmarks: schema, time, command, machine,
    GPU, versions, commit, options, rows and the printed table."""
    import sys
    import time

    return write_json(
        path,
        {
            "schema": schema,
            "created": utc_now(),
            "command": " ".join(sys.argv),
            "wall_s": time.perf_counter() - t_start,
            "device": device.type,
            "machine": machine,
            "gpu": gpu,
            "versions": package_versions(["torch", "torchvision", "warp-lang", "numpy"]),
            "git": git_info(),
            "config": vars(args),
            "rows": rows,
            "table": table,
        },
    )


def fmt_bytes(n: int | None) -> str:
    if n is None:
        return "-"
    for unit, scale in (("GB", 1e9), ("MB", 1e6), ("kB", 1e3)):
        if abs(n) >= scale:
            return f"{n / scale:.3g} {unit}" if n / scale < 100 else f"{n / scale:.0f} {unit}"
    return f"{n} B"


def fmt_ms(ms: float | None) -> str:
    if ms is None:
        return "-"
    if ms >= 1000:
        return f"{ms / 1e3:.3g} s"
    if ms >= 100:
        return f"{ms:.0f} ms"
    if ms >= 1:
        return f"{ms:.3g} ms"
    return f"{ms * 1e3:.3g} µs"


def format_table(headers: list[str], rows: list[list[str]], align: str | None = None) -> str:
    """A plain-text table; ``align`` is one of ``l``/``r`` per column (default: first column left, rest right)."""
    cols = len(headers)
    align = align or ("l" + "r" * (cols - 1))
    width = [max(len(str(r[i])) for r in [headers, *rows]) for i in range(cols)]

    def line(cells):
        return "  ".join(
            str(c).ljust(width[i]) if align[i] == "l" else str(c).rjust(width[i]) for i, c in enumerate(cells)
        )

    out = [line(headers), "  ".join("-" * w for w in width)]
    out += [line(r) for r in rows]
    return "\n".join(out)
