"""torch.autograd.Function around the Warp kernels: launches on torch's current stream, honours needs_input_grad.

Inputs arrive validated and in kernel layout (see ``functional.project``): a volume ``(X, Y, Z)``, a ``(4, 4)``
world -> index matrix, and source/target *rows* ``(M, 3)`` with a broadcast rule ``(rep, count)``: ray ``n`` reads
row ``(n // rep) % count``. The output is one line integral per ray, ``(N,)``.
"""

import threading
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass

import torch
import warp as wp

from ._kernels import get_kernels

_WP_SCALAR = {torch.float32: wp.float32, torch.float64: wp.float64}
_WP_STORAGE = {torch.float16: wp.float16, torch.float32: wp.float32, torch.float64: wp.float64}


@dataclass(frozen=True)
class RayPlan:
    """How the flattened ray index maps onto the source and target rows."""

    num_rays: int
    src_rep: int
    src_count: int
    tgt_rep: int
    tgt_count: int
    method: str
    samples_per_voxel: float
    grid_h: int = 1  # rays form groups of grid_h x grid_w pixels (the last two broadcast dims)
    grid_w: int = 1


_initialized = False
_dummies: dict = {}


def _ensure_warp() -> None:
    global _initialized
    if not _initialized:
        wp.init()
        _initialized = True


def _wp(t: torch.Tensor) -> wp.array:
    # detach(): from_torch would otherwise allocate t.grad as a side effect when t requires grad.
    _ensure_warp()
    return wp.from_torch(t.detach())


def _dummy3d(device: torch.device, dtype: torch.dtype) -> wp.array:
    key = (device, dtype)
    if key not in _dummies:
        _dummies[key] = torch.zeros((1, 1, 1), device=device, dtype=dtype)
    return _wp(_dummies[key])


def _dummy2d(device: torch.device, dtype: torch.dtype) -> wp.array:
    key = (device, dtype, 2)
    if key not in _dummies:
        _dummies[key] = torch.zeros((1, 3), device=device, dtype=dtype)
    return _wp(_dummies[key])


# Warp runs a CPU launch on one thread. Rays are independent, so large CPU launches are split into chunks run by
# a thread pool (ctypes releases the GIL inside the kernel). Not for scatters: Warp's CPU atomics are plain adds.
_CPU_CHUNK_MIN_RAYS = 4096
_cpu_pool: ThreadPoolExecutor | None = None
_cpu_pool_lock = threading.Lock()
_loaded_cpu_kernels: set = set()


def _cpu_threads() -> int:
    return max(1, torch.get_num_threads())


def _pool() -> ThreadPoolExecutor:
    global _cpu_pool
    with _cpu_pool_lock:
        if _cpu_pool is None or _cpu_pool._max_workers != _cpu_threads():
            _cpu_pool = ThreadPoolExecutor(max_workers=_cpu_threads(), thread_name_prefix="warp_drr")
        return _cpu_pool


def _launch(kernel, num: int, inputs: list, device: torch.device, *, threads_ok: bool = True) -> None:
    """Launch ``kernel`` over rays ``0 .. num-1`` (its last argument is the ray offset)."""
    _ensure_warp()
    wp_device = wp.device_from_torch(device)
    if device.type == "cuda":
        # Same stream as the surrounding torch work: no race and no host synchronisation.
        stream = wp.stream_from_torch(torch.cuda.current_stream(device))
        wp.launch(kernel, dim=num, inputs=inputs + [0], device=wp_device, stream=stream, block_dim=CUDA_BLOCK_DIM)
        return
    threads = _cpu_threads() if threads_ok else 1
    if threads == 1 or num < _CPU_CHUNK_MIN_RAYS or kernel not in _loaded_cpu_kernels:
        # The first launch of a kernel compiles/loads its module: keep that on one thread.
        wp.launch(kernel, dim=num, inputs=inputs + [0], device=wp_device)
        _loaded_cpu_kernels.add(kernel)
        return
    bounds = [num * i // threads for i in range(threads + 1)]
    futures = [
        _pool().submit(wp.launch, kernel, dim=hi - lo, inputs=inputs + [lo], device=wp_device)
        for lo, hi in zip(bounds[:-1], bounds[1:])
        if hi > lo
    ]
    for f in futures:
        f.result()


# Launch tuning, read at each launch (benchmarks/kernel_tuning.py compares the settings).
ADAPTIVE_LANES = True  # map lanes along the image axis aligned with the volume's fastest memory axis
CUDA_BLOCK_DIM = 256


def _fast_axis(volume: torch.Tensor) -> int:
    """The volume axis with the smallest memory stride (ignoring axes of size 1); -1 disables lane mapping."""
    if not ADAPTIVE_LANES:
        return -1
    strides = [st if n > 1 else float("inf") for st, n in zip(volume.stride(), volume.shape)]
    return int(min(range(3), key=lambda a: strides[a]))


def _volume_args(volume: torch.Tensor) -> list:
    """The volume as (flat storage array, shape, element strides): kernels address voxels by offset."""
    span = 1 + sum((n - 1) * st for n, st in zip(volume.shape, volume.stride()))
    flat = volume.as_strided((span,), (1,))
    return [_wp(flat), wp.vec3i(*volume.shape), wp.vec3i(*volume.stride())]


def _sum_rows(per_ray: torch.Tensor, rep: int, count: int) -> torch.Tensor:
    """Reduce per-ray gradients (N, 3) to the rows they were read from (count, 3)."""
    outer = per_ray.shape[0] // (rep * count)
    return per_ray.view(outer, count, rep, 3).sum(dim=(0, 2))


class ProjectFunction(torch.autograd.Function):
    @staticmethod
    def forward(ctx, volume, inv_affine, src_rows, tgt_rows, plan: RayPlan):
        scalar = _WP_SCALAR[src_rows.dtype]
        forward_kernel, _ = get_kernels(plan.method, scalar, _WP_STORAGE[volume.dtype])
        device = volume.device
        out = torch.empty(plan.num_rays, device=device, dtype=src_rows.dtype)
        inputs = _volume_args(volume) + [
            _wp(inv_affine),
            _wp(src_rows),
            plan.src_rep,
            plan.src_count,
            _wp(tgt_rows),
            plan.tgt_rep,
            plan.tgt_count,
        ]
        if plan.method == "trilinear":
            inputs.append(plan.samples_per_voxel)
        inputs += [_dummy3d(device, src_rows.dtype), _wp(out), plan.grid_h, plan.grid_w, _fast_axis(volume)]
        _launch(forward_kernel, plan.num_rays, inputs, device)
        ctx.save_for_backward(volume, inv_affine, src_rows, tgt_rows)
        ctx.plan = plan
        return out

    @staticmethod
    def backward(ctx, grad_out):
        volume, inv_affine, src_rows, tgt_rows = ctx.saved_tensors
        plan: RayPlan = ctx.plan
        want_vol = ctx.needs_input_grad[0]
        want_src, want_tgt = ctx.needs_input_grad[2], ctx.needs_input_grad[3]
        want_rays = want_src or want_tgt
        if not (want_vol or want_rays):
            return None, None, None, None, None
        dtype, device = src_rows.dtype, volume.device
        _, backward_kernel = get_kernels(plan.method, _WP_SCALAR[dtype], _WP_STORAGE[volume.dtype])
        grad_out = grad_out.to(dtype).contiguous()  # an expanded grad (e.g. of .sum()) has stride 0
        if want_rays:
            grad_src = torch.empty((plan.num_rays, 3), device=device, dtype=dtype)
            grad_tgt = torch.empty((plan.num_rays, 3), device=device, dtype=dtype)
            wp_src, wp_tgt = _wp(grad_src), _wp(grad_tgt)
        else:
            wp_src = wp_tgt = _dummy2d(device, dtype)
        if want_vol:
            grad_vol = torch.zeros(volume.shape, device=device, dtype=dtype)
            wp_vol = _wp(grad_vol)
        else:
            wp_vol = _dummy3d(device, dtype)
        inputs = _volume_args(volume) + [
            _wp(inv_affine),
            _wp(src_rows),
            plan.src_rep,
            plan.src_count,
            _wp(tgt_rows),
            plan.tgt_rep,
            plan.tgt_count,
        ]
        if plan.method == "trilinear":
            inputs.append(plan.samples_per_voxel)
        inputs += [_wp(grad_out), int(want_rays), int(want_vol), wp_src, wp_tgt, wp_vol]
        inputs += [plan.grid_h, plan.grid_w, _fast_axis(volume)]
        _launch(backward_kernel, plan.num_rays, inputs, device, threads_ok=not want_vol)
        d_volume = grad_vol.to(volume.dtype) if want_vol else None
        d_src = _sum_rows(grad_src, plan.src_rep, plan.src_count) if want_src else None
        d_tgt = _sum_rows(grad_tgt, plan.tgt_rep, plan.tgt_count) if want_tgt else None
        return d_volume, None, d_src, d_tgt, None
