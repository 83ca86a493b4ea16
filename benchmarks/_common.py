"""Shared helpers for the benchmark scripts: timing, peak memory, machine / version / commit info, JSON output.

Methodology (see benchmarks/README.md): every timed call is bracketed by a device synchronisation, so a
repeat's wall time covers all the work it launched; warm-up calls (which include Warp's first kernel compile and
torch's first-use costs) are run and discarded before the timed repeats; results are reported as median and
spread (min, max, quartiles) of the repeats, never as a single number.

Nothing here needs CUDA; every helper works on CPU too.
"""

from __future__ import annotations

import contextlib
import ctypes
import datetime as _dt
import gc
import importlib
import importlib.metadata
import json
import math
import os
import platform
import statistics
import subprocess
import sys
import time
from collections.abc import Callable, Iterable
from pathlib import Path

import torch

REPO_ROOT = Path(__file__).resolve().parent.parent

# --------------------------------------------------------------------------------------------------------------
# Devices and synchronisation
# --------------------------------------------------------------------------------------------------------------


def resolve_device(name: str | None) -> torch.device:
    """``"cpu"``, ``"cuda"`` or ``"cuda:N"``; ``None`` picks cuda when available."""
    if name is None:
        name = "cuda" if torch.cuda.is_available() else "cpu"
    device = torch.device(name)
    if device.type == "cuda":
        if not torch.cuda.is_available():
            raise SystemExit("--device cuda was asked for, but torch sees no CUDA device")
        if device.index is None:
            device = torch.device("cuda", torch.cuda.current_device())
    elif device.type != "cpu":
        raise SystemExit(f"unsupported device {name!r}: use cpu or cuda")
    return device


def sync(device: torch.device) -> None:
    """Wait for all work on the device (every stream: Warp may launch on its own) to finish."""
    if device.type == "cuda":
        torch.cuda.synchronize(device)


def free_memory(device: torch.device) -> None:
    """Drop garbage and hand cached blocks back (between configurations, so one's cache can't hide another's)."""
    gc.collect()
    if device.type == "cuda":
        torch.cuda.synchronize(device)
        torch.cuda.empty_cache()
    else:
        malloc_trim()


def malloc_trim() -> None:
    """Return glibc's free heap pages to the OS so the next RSS measurement starts low (no-op elsewhere)."""
    try:
        ctypes.CDLL("libc.so.6").malloc_trim(0)
    except (OSError, AttributeError):
        pass


def is_oom(exc: BaseException) -> bool:
    """True for out-of-memory failures from torch (CUDA or CPU), Warp's allocator or Python itself."""
    if isinstance(exc, MemoryError):
        return True
    oom_types = tuple(
        t
        for t in (getattr(torch, "OutOfMemoryError", None), getattr(torch.cuda, "OutOfMemoryError", None))
        if t
    )
    if oom_types and isinstance(exc, oom_types):
        return True
    text = str(exc).lower()
    return any(
        s in text
        for s in ("out of memory", "failed to allocate", "cuda_error_out_of_memory", "can't allocate memory")
    )


# --------------------------------------------------------------------------------------------------------------
# Timing
# --------------------------------------------------------------------------------------------------------------


def summarize(times_s: list[float]) -> dict:
    """Median and spread of a list of durations (seconds), reported in milliseconds."""
    ms = sorted(t * 1e3 for t in times_s)
    n = len(ms)
    if n == 0:
        return {"n": 0}
    if n >= 2:
        q1, _, q3 = statistics.quantiles(ms, n=4, method="inclusive")
    else:
        q1 = q3 = ms[0]
    return {
        "n": n,
        "median_ms": statistics.median(ms),
        "min_ms": ms[0],
        "max_ms": ms[-1],
        "q1_ms": q1,
        "q3_ms": q3,
        "mean_ms": statistics.fmean(ms),
        "times_ms": [round(t, 6) for t in ms],
    }


def run_warmup(fn: Callable[[], object], device: torch.device, warmup: int) -> float | None:
    """Run ``warmup`` untimed calls; return the first one's wall time in ms (one-off costs: Warp's kernel
    compile or cache load, allocator growth, torch's lazy initialisation), or None when ``warmup`` is 0."""
    first_call = None
    for i in range(warmup):
        sync(device)
        t0 = time.perf_counter()
        out = fn()
        sync(device)
        if i == 0:
            first_call = (time.perf_counter() - t0) * 1e3
        del out
    return first_call


def time_repeats(fn: Callable[[], object], device: torch.device, repeats: int) -> dict:
    """``repeats`` timed calls, each ``sync; t0; fn(); sync; t1``: the device is idle when the clock starts and
    has finished everything ``fn`` launched (on any stream) when it stops. Returns ``summarize`` of them."""
    times = []
    for _ in range(repeats):
        sync(device)
        t0 = time.perf_counter()
        out = fn()
        sync(device)
        times.append(time.perf_counter() - t0)
        del out
    return summarize(times)


def time_host(fn: Callable[[], object], device: torch.device, repeats: int) -> dict:
    """Host time per call: ``sync; t0; fn(); t1; sync`` — the Python, argument and launch cost of a call, apart
    from the device work it queued (on CUDA ``fn`` returns as soon as its kernels are queued). On the CPU the
    kernels run inside the call, so host time there is the whole call."""
    times = []
    for _ in range(repeats):
        sync(device)
        t0 = time.perf_counter()
        out = fn()
        times.append(time.perf_counter() - t0)
        sync(device)
        del out
    return summarize(times)


def time_fn(fn: Callable[[], object], device: torch.device, *, repeats: int, warmup: int) -> dict:
    """``run_warmup`` then ``time_repeats``; the first warm-up call's time is kept as ``first_call_ms``."""
    first = run_warmup(fn, device, warmup)
    stats = time_repeats(fn, device, repeats)
    stats["warmup"] = warmup
    stats["first_call_ms"] = first
    return stats


def time_pipelined(fn: Callable[[], object], device: torch.device, *, calls: int, repeats: int) -> dict:
    """Per-call wall time of ``calls`` back-to-back calls with a single synchronisation at the end.

    This is what a training loop sees when it never waits on the device: it equals the GPU time per call when
    the device is the bottleneck and the host (Python + launch) cost per call when the host is.
    """
    per_call = []
    for _ in range(repeats):
        sync(device)
        t0 = time.perf_counter()
        for _ in range(calls):
            fn()
        sync(device)
        per_call.append((time.perf_counter() - t0) / calls)
    stats = summarize(per_call)
    stats["calls"] = calls
    return stats


def measure_copy_bandwidth(device: torch.device, nbytes: int = 1 << 30, repeats: int = 20) -> dict:
    """Device copy bandwidth: bytes read + written per second of ``dst.copy_(src)`` on ``nbytes`` buffers.

    Median of ``repeats`` timed copies (each synchronised) after 3 warm-up copies. Halves the buffer on OOM.
    """
    while nbytes >= (1 << 24):
        try:
            src = torch.empty(nbytes // 4, dtype=torch.float32, device=device).fill_(1.0)
            dst = torch.empty_like(src)
            break
        except Exception as exc:
            if not is_oom(exc):
                raise
            free_memory(device)
            nbytes //= 2
    else:
        return {"bytes_per_copy": 0, "gbps": None}
    for _ in range(3):
        dst.copy_(src)
    times = []
    for _ in range(repeats):
        sync(device)
        t0 = time.perf_counter()
        dst.copy_(src)
        sync(device)
        times.append(time.perf_counter() - t0)
    del src, dst
    free_memory(device)
    t = statistics.median(times)
    moved = 2 * (nbytes // 4) * 4
    return {
        "bytes_per_copy": nbytes // 4 * 4,
        "bytes_moved_per_copy": moved,
        "median_copy_ms": t * 1e3,
        "gbps": moved / t / 1e9,
        "method": "median of torch copy_ between two device buffers, (read + written bytes) / time",
    }


# --------------------------------------------------------------------------------------------------------------
# Peak memory
# --------------------------------------------------------------------------------------------------------------


def _proc_status_kb(field: str) -> int | None:
    try:
        with open("/proc/self/status") as f:
            for line in f:
                if line.startswith(field + ":"):
                    return int(line.split()[1])
    except OSError:
        pass
    return None


def _reset_hwm() -> bool:
    """Reset VmHWM (peak RSS) to the current RSS (Linux: write 5 to /proc/self/clear_refs)."""
    try:
        with open("/proc/self/clear_refs", "w") as f:
            f.write("5")
        return True
    except OSError:
        return False


def _ru_maxrss_bytes() -> int | None:
    try:
        import resource
    except ImportError:  # pragma: no cover - not POSIX
        return None
    r = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    return int(r) if sys.platform == "darwin" else int(r) * 1024


class PeakMemory:
    """Context manager measuring the peak memory of what runs inside it.

    CUDA: ``torch.cuda.reset_peak_memory_stats`` on entry, ``max_memory_allocated`` on exit — bytes allocated
    through torch's allocator, including tensors already alive on entry (``base_bytes``), e.g. the renderer's
    volume. Allocations that bypass torch (Warp's own memory pool) are reported separately from Warp's mempool
    counters (``warp_pool_*``) when they moved.

    CPU: growth of the process's peak resident set over its resident set at entry. On Linux the peak (VmHWM) is
    reset on entry through /proc/self/clear_refs, so ``peak_bytes`` is the peak RSS inside the block minus the RSS
    at entry (``kind = "rss_hwm_growth"``). Without that reset only ``ru_maxrss`` is available, which never goes
    down: growth is then measurable only when this block sets a new process-wide peak (``kind =
    "ru_maxrss_growth"``; ``exact`` False means the block stayed under an older peak and the value is an upper
    bound: the older peak minus the entry RSS). RSS counts every page touched — torch tensors, allocator caches,
    Warp / LLVM code — not only tensors.
    """

    def __init__(self, device: torch.device):
        self.device = device
        self.peak_bytes: int | None = None
        self.base_bytes: int | None = None
        self.kind = ""
        self.exact = True
        self.extra: dict = {}

    def __enter__(self):
        # Garbage out, but no empty_cache: max_memory_allocated counts allocated bytes, not the allocator's cache,
        # and an emptied cache would make the measured call pay for fresh cudaMallocs.
        gc.collect()
        if self.device.type == "cpu":
            malloc_trim()
        if self.device.type == "cuda":
            torch.cuda.reset_peak_memory_stats(self.device)
            self.base_bytes = torch.cuda.memory_allocated(self.device)
            self.kind = "cuda_max_memory_allocated"
            self._warp_before = _warp_pool(self.device)
        else:
            self._hwm_reset = _reset_hwm()
            rss_kb = _proc_status_kb("VmRSS")
            self.base_bytes = None if rss_kb is None else rss_kb * 1024
            self._maxrss_before = _ru_maxrss_bytes()
            self.kind = "rss_hwm_growth" if self._hwm_reset else "ru_maxrss_growth"
        return self

    def __exit__(self, *exc):
        if self.device.type == "cuda":
            sync(self.device)
            self.peak_bytes = torch.cuda.max_memory_allocated(self.device)
            after = _warp_pool(self.device)
            if self._warp_before and after:
                grew = after["high"] > self._warp_before["high"]
                self.extra = {
                    "warp_pool_current_before": self._warp_before["current"],
                    "warp_pool_current_after": after["current"],
                    "warp_pool_high_after": after["high"],
                    "warp_pool_peak_growth": (after["high"] - self._warp_before["current"]) if grew else 0,
                }
        else:
            if self.base_bytes is None:
                self.peak_bytes = None
            elif self._hwm_reset:
                hwm_kb = _proc_status_kb("VmHWM")
                self.peak_bytes = None if hwm_kb is None else max(0, hwm_kb * 1024 - self.base_bytes)
            else:
                after = _ru_maxrss_bytes()
                if after is None:
                    self.peak_bytes = None
                else:
                    self.exact = self._maxrss_before is None or after > self._maxrss_before
                    self.peak_bytes = max(0, after - self.base_bytes)
        return False

    def as_dict(self) -> dict:
        d = {
            "peak_bytes": self.peak_bytes,
            "peak_base_bytes": self.base_bytes,
            "peak_kind": self.kind,
            "peak_exact": self.exact,
        }
        d.update(self.extra)
        return d


def _warp_pool(device: torch.device) -> dict | None:
    """Warp's CUDA mempool counters, if Warp is loaded and uses a mempool on this device."""
    wp = sys.modules.get("warp")
    if wp is None:
        return None
    try:
        dev = f"cuda:{device.index or 0}"
        if not wp.is_mempool_enabled(dev):
            return None
        return {
            "current": int(wp.get_mempool_used_mem_current(dev)),
            "high": int(wp.get_mempool_used_mem_high(dev)),
        }
    except Exception:  # noqa: BLE001 - counters are best-effort
        return None


def mem_available_bytes() -> int | None:
    """The OS's estimate of memory available to a new allocation (Linux MemAvailable), else None."""
    try:
        with open("/proc/meminfo") as f:
            for line in f:
                if line.startswith("MemAvailable:"):
                    return int(line.split()[1]) * 1024
    except OSError:
        pass
    return None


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


@contextlib.contextmanager
def torch_threads(n: int | None):
    """Temporarily set torch's intra-op thread count (no-op for None)."""
    if n is None:
        yield
        return
    old = torch.get_num_threads()
    torch.set_num_threads(n)
    try:
        yield
    finally:
        torch.set_num_threads(old)
