"""Measurement helpers for the benchmark scripts: devices, synchronisation, timing, bandwidth, peak memory.

Methodology (see benchmarks/README.md): every timed call is bracketed by a device synchronisation, so a
repeat's wall time covers all the work it launched; warm-up calls (which include Warp's first kernel compile and
torch's first-use costs) are run and discarded before the timed repeats; results are reported as median and
spread (min, max, quartiles) of the repeats, never as a single number.

Nothing here needs CUDA; every helper works on CPU too. What a run records about itself and how it writes its
table and JSON is in ``_record.py``.
"""

from __future__ import annotations

import contextlib
import ctypes
import gc
import statistics
import sys
import time
from collections.abc import Callable

import torch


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
    else:  # on the CPU, without Warp's missing-CUDA-driver line on stderr
        import warp_drr

        warp_drr.init_warp(quiet_missing_driver=True)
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


def proc_status_kb(field: str) -> int | None:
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
            rss_kb = proc_status_kb("VmRSS")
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
                hwm_kb = proc_status_kb("VmHWM")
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
