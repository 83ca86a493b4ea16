"""The renderer's launch runtime, below the autograd Functions (_autograd.py): Warp initialised quietly,
kernel arguments built cheaply and cached by layout, launches recorded and replayed, large CPU launches split
over threads, and observers of what ran.

Every launch takes the settings (``warp_drr.settings.Settings``) it runs under; a recorded launch is keyed on
the one it depends on, the CUDA block size, and recorded anew when that changes. Tensors pass as Warp array
descriptors built directly (``wp_arg``); vectors and the kernels' structs are cached by the layouts they
describe, so a repeat call passes the very same objects and its recorded launch re-packs nothing for them. On
CUDA a launch runs on torch's current stream (inside a ``torch.cuda.graph`` capture it is recorded into the
graph with the torch ops around it).
"""

import contextlib
import os
import sys
import tempfile
import threading
from concurrent.futures import ThreadPoolExecutor

import torch
import warp as wp

from . import settings
from ._kernels import get_kernels
from ._kernels.structs import make_camera, make_segments, make_volume
from ._textures import texture_entry
from .settings import Settings

_WP_SCALAR = {torch.float32: wp.float32, torch.float64: wp.float64}
_WP_STORAGE = {torch.float16: wp.float16, torch.float32: wp.float32, torch.float64: wp.float64}
if hasattr(wp, "bfloat16"):
    _WP_STORAGE[torch.bfloat16] = wp.bfloat16


# Warp logs at INFO level (its default threshold) a banner when it initialises and a line per module it compiles or
# loads. The renderer's own ones are kept out of the caller's output (a command line's, a training log's) without
# touching Warp's global setting for the caller's other Warp code: the threshold is raised to WARNING only around
# warp_drr's own wp.init() and its first launch of each kernel (where the module loads), and restored right after.
# A threshold the caller set (LOG_DEBUG to see everything, LOG_WARNING or above) is kept as it is. The
# settings' quiet_warp = False: Warp's lines for the renderer's kernels too.
_quiet_lock = threading.Lock()
_quiet_depth = 0
_quiet_raised = False


@contextlib.contextmanager
def quiet_warp(enabled: bool | None = None):
    """Warp's INFO lines off for the body, when ``enabled`` (default: the settings' ``quiet_warp``) and
    Warp's threshold is its default INFO; the threshold is restored on exit (nested and concurrent uses
    restore it once, when the last one exits, and not at all if it was changed meanwhile)."""
    global _quiet_depth, _quiet_raised
    if enabled is None:
        enabled = settings.current().quiet_warp
    with _quiet_lock:
        if _quiet_depth == 0 and enabled and wp.config.log_level == wp.LOG_INFO:
            wp.config.log_level = wp.LOG_WARNING
            _quiet_raised = True
        _quiet_depth += 1
    try:
        yield
    finally:
        with _quiet_lock:
            _quiet_depth -= 1
            if _quiet_depth == 0 and _quiet_raised:
                if wp.config.log_level == wp.LOG_WARNING:
                    wp.config.log_level = wp.LOG_INFO
                _quiet_raised = False


_initialized = False

# The line Warp's native library writes to stderr itself (no log level governs it) when wp.init() finds no
# CUDA driver: "Warp CUDA warning: Could not find or load the NVIDIA CUDA driver. GPU execution will not be
# available."
MISSING_DRIVER_LINE = "Could not find or load the NVIDIA CUDA driver"


def init_warp(*, quiet_missing_driver: bool = False) -> None:
    """Initialise Warp now, as the renderer does at its first launch (Warp's banner kept out of the output
    while the settings' ``quiet_warp`` is on); once Warp is initialised, a call does nothing.

    ``quiet_missing_driver=True`` also drops the line Warp's native library writes to stderr when it finds no
    CUDA driver (``Warp CUDA warning: Could not find or load the NVIDIA CUDA driver...``): for a command line
    the user runs on the CPU, where it would only alarm. Whatever else is written meanwhile is passed on. No
    Warp setting is changed (stderr's file descriptor is redirected for the call); without this call the
    renderer initialises Warp at its first launch, and Warp prints what it prints.
    """
    global _initialized
    if _initialized:
        return
    with quiet_warp():
        if quiet_missing_driver:
            _init_dropping_missing_driver_line()
        else:
            wp.init()
    _initialized = True


def ensure_warp() -> None:
    if not _initialized:
        init_warp()


def _init_dropping_missing_driver_line() -> None:
    """``wp.init()`` with file descriptor 2 sent to a file, then everything written there but that line sent
    on to stderr. The native library writes with ``fprintf(stderr)``, which ``sys.stderr`` never sees."""
    sys.stderr.flush()
    try:
        saved = os.dup(2)
    except OSError:  # no stderr to keep clean
        wp.init()
        return
    with tempfile.TemporaryFile() as captured:
        os.dup2(captured.fileno(), 2)
        try:
            wp.init()
        finally:
            sys.stderr.flush()
            os.dup2(saved, 2)
            os.close(saved)
        captured.seek(0)
        text = captured.read().decode(errors="replace")
    kept = "".join(line for line in text.splitlines(keepends=True) if MISSING_DRIVER_LINE not in line)
    if kept:
        sys.stderr.write(kept)
        sys.stderr.flush()


_descriptors: dict = {}
_MAX_DESCRIPTORS = 256


def wp_arg(t: torch.Tensor):
    """A zero-copy kernel argument for ``t``: Warp's low-level array descriptor (pointer, shape, byte strides),
    built directly — cheaper than ``wp.from_torch`` (host cost matters for small renders) and, unlike the
    descriptor ``from_torch`` returns, holding no reference to the tensor: a cache of descriptors must not keep
    freed tensors' memory alive (a training loop that makes a CT-sized volume per step would otherwise hold
    hundreds of them).

    A descriptor holds nothing but the pointer, shape and strides, so descriptors are cached by exactly those
    (and the dtype and device): the same key always describes the same memory layout, whichever tensor owns it
    now. The caller keeps the tensor alive for the launch.
    """
    key = (t.data_ptr(), t.shape, t.stride(), t.dtype, t.device)
    desc = _descriptors.get(key)
    if desc is None:
        if len(_descriptors) >= _MAX_DESCRIPTORS:
            _descriptors.clear()
        desc = _descriptors[key] = _descriptor(t)
    return desc


def _descriptor(t: torch.Tensor):
    """Warp's array descriptor of ``t`` (uncached; see ``wp_arg``)."""
    ensure_warp()
    size = t.element_size()
    return _array_t()(t.data_ptr(), 0, t.dim(), tuple(t.shape), tuple(st * size for st in t.stride()))


_ARRAY_T: list = []


def _array_t():
    """Warp's array descriptor type (private in Warp's modules: taken from one descriptor ``from_torch`` made)."""
    if not _ARRAY_T:
        _ARRAY_T.append(type(wp.from_torch(torch.empty(1), return_ctype=True)))
    return _ARRAY_T[0]


def wp_arg_or_none(t):
    return None if t is None else wp_arg(t)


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


# Observers of kernel launches (launches_seen): process-wide, since autograd runs a backward on its own threads.
_observers: list = []
_observers_lock = threading.Lock()


@contextlib.contextmanager
def launches_seen(layouts: bool = False):
    """Yields a list that collects the names of the kernels launched inside the block (``"render_forward"``,
    ``"project_backward"``, ...), in order, from any thread: which path ran, for tests and benchmarks.
    ``layouts=True``: ``(name, layout)`` pairs, the layout the kernel read the volume from (``"array"``,
    ``"texture"``, ``"texture_linear"``)."""
    seen: list = []
    with _observers_lock:
        _observers.append((seen, layouts))
    try:
        yield seen
    finally:
        with _observers_lock:
            _observers[:] = [o for o in _observers if o[0] is not seen]


def _notify(kernel) -> None:
    name = kernel.key.rsplit("__", 1)[-1]  # Warp's key of a kernel made in a factory ends in "__<name>"
    layout = _KERNEL_LAYOUTS.get(kernel, "array")
    with _observers_lock:
        for seen, with_layout in _observers:
            seen.append((name, layout) if with_layout else name)


def launch(kernel, num: int, inputs: list, device: torch.device, tuning: Settings, *,
            threads_ok: bool = True) -> None:
    """Launch ``kernel`` over rays ``0 .. num-1`` (its last argument is the ray offset) under ``tuning``."""
    if _observers:
        _notify(kernel)
    ensure_warp()
    if device.type == "cuda":
        # Same stream as the surrounding torch work: no race and no host synchronisation (and inside a
        # torch.cuda.graph capture, the launch is recorded into the graph with the torch ops around it).
        _replay(kernel, num, inputs + [0], _wp_device(device), _torch_stream(device), tuning)
        return
    threads = _cpu_threads() if threads_ok else 1
    if threads == 1 or num < _CPU_CHUNK_MIN_RAYS or kernel not in _loaded_cpu_kernels:
        # The first launch of a kernel compiles/loads its module: keep that on one thread.
        _replay(kernel, num, inputs + [0], _wp_device(device), None, tuning)
        _loaded_cpu_kernels.add(kernel)
        return
    wp_device = _wp_device(device)
    bounds = [num * i // threads for i in range(threads + 1)]
    futures = [
        _pool().submit(wp.launch, kernel, dim=hi - lo, inputs=inputs + [lo], device=wp_device)
        for lo, hi in zip(bounds[:-1], bounds[1:])
        if hi > lo
    ]
    for f in futures:
        f.result()


_wp_devices: dict = {}
_wp_streams: dict = {}


def _wp_device(device: torch.device):
    d = _wp_devices.get(device)
    if d is None:
        d = _wp_devices[device] = wp.device_from_torch(device)
    return d


def _torch_stream(device: torch.device):
    """Warp's view of torch's current stream on ``device``, cached by the stream's handle (building a
    ``wp.Stream`` costs more host time than the launch of a small render)."""
    current = torch.cuda.current_stream(device)
    key = (current.device_index, current.cuda_stream)
    stream = _wp_streams.get(key)
    if stream is None:
        if len(_wp_streams) >= _MAX_DESCRIPTORS:
            _wp_streams.clear()
        stream = _wp_streams[key] = wp.stream_from_torch(current)
    return stream


# Recorded launches (wp.launch(record_cmd=True)) per thread, kernel and device: a repeat launch re-packs only the
# arguments that changed, which cuts the host cost of a small render to a fraction of wp.launch's. Per thread, so
# concurrent callers never share one parameter block.
_recorded = threading.local()


def _same_arg(a, b) -> bool:
    if a is b:
        return True
    if type(a) is not type(b) or not isinstance(a, (int, float)):
        return False  # descriptors and vectors by identity: they are cached per layout / value
    return a == b


def _replay(kernel, num: int, args: list, wp_device, stream, tuning: Settings) -> None:
    cache = getattr(_recorded, "launches", None)
    if cache is None:
        cache = _recorded.launches = {}
    key = (kernel, wp_device.alias)
    hit = cache.get(key)
    block_dim = tuning.cuda_block_dim
    if hit is None:
        # the block size only on CUDA, as wp.launch was always called (a CPU module is loaded with Warp's default)
        options = {"block_dim": block_dim, "stream": stream} if wp_device.is_cuda else {}
        # the first launch of a kernel on a device loads (or compiles) its module
        with quiet_warp(tuning.quiet_warp):
            cmd = wp.launch(kernel, dim=num, inputs=args, device=wp_device, record_cmd=True, **options)
        cache[key] = (cmd, list(args), num, block_dim)
        cmd.launch(stream=stream) if wp_device.is_cuda else cmd.launch()
        return
    cmd, last, last_num, last_block = hit
    if wp_device.is_cuda and last_block != block_dim:  # a changed block size: record anew
        del cache[key]
        _replay(kernel, num, args, wp_device, stream, tuning)
        return
    if num != last_num:
        cmd.set_dim(num)
    for i, (new, old) in enumerate(zip(args, last)):
        if not _same_arg(new, old):
            cmd.set_param_at_index(i, new)
    cache[key] = (cmd, list(args), num, last_block)
    cmd.launch(stream=stream) if wp_device.is_cuda else cmd.launch()


_vectors: dict = {}


def vec3i(values) -> "wp.vec3i":
    """``wp.vec3i(values)``, one object per value (recorded launches compare arguments by identity)."""
    key = tuple(int(v) for v in values)
    v = _vectors.get(key)
    if v is None:
        if len(_vectors) >= _MAX_DESCRIPTORS:
            _vectors.clear()
        v = _vectors[key] = wp.vec3i(*key)
    return v


# Kernel argument structs (_kernels/structs.py), cached by the layouts they describe: like a descriptor, a struct
# holds pointers, shapes and strides only (no tensor), so the same key always describes the same memory, and a
# repeat call passes the very same instance (recorded launches compare arguments by identity: nothing re-packed).
_structs: dict = {}


def _keep_struct(key, inst):
    if len(_structs) >= _MAX_DESCRIPTORS:
        _structs.clear()
    _structs[key] = inst
    return inst


def volume_struct(volume: torch.Tensor, inv_affine: torch.Tensor):
    """The kernels' ``Volume``: the volume as a flat storage array with its shape and element strides (kernels
    address voxels by offset, so any strides work), and its index <- world matrix ``inv_affine`` ``(4, 4)``."""
    key = ("volume", volume.data_ptr(), volume.shape, volume.stride(), volume.dtype, volume.device,
           inv_affine.data_ptr(), inv_affine.shape, inv_affine.stride(), inv_affine.dtype)
    inst = _structs.get(key)
    if inst is None:
        span = 1 + sum((n - 1) * st for n, st in zip(volume.shape, volume.stride()))
        inst = make_volume(_WP_SCALAR[inv_affine.dtype], _WP_STORAGE[volume.dtype])()
        inst.shape = wp.vec3i(*volume.shape)
        inst.strides = wp.vec3i(*volume.stride())
        # Array fields take Warp's descriptors directly (the field setters want wp.array objects).
        inst.__ctype__().data = _descriptor(volume.as_strided((span,), (1,)))
        inst.__ctype__().index_from_world = _descriptor(inv_affine)
        _keep_struct(key, inst)
    return inst


def volume_arg(volume: torch.Tensor, inv_affine: torch.Tensor, layout: str):
    """``(the kernels' Volume, the layout it reads)`` for a launch that asked for ``layout`` (_textures.
    choose_layout): a texture's struct where one is had; the array's where none can be made now (inside a CUDA
    graph capture before any texture of this volume was made, or the device refused one), except for
    ``"texture_linear"``, whose hardware filter nothing else gives (it raises)."""
    if layout == "array":
        return volume_struct(volume, inv_affine), "array"
    entry = texture_entry(volume, linear=layout == "texture_linear")
    if entry is None:
        if layout == "texture_linear":
            raise RuntimeError("method 'trilinear_texture' needs a texture of the volume, and none can be made now "
                               "(inside a CUDA graph capture, or the device refused it): render once before a "
                               "capture, or use method 'trilinear'")
        return volume_struct(volume, inv_affine), "array"
    key = (inv_affine.data_ptr(), inv_affine.shape, inv_affine.stride(), inv_affine.dtype, layout)
    # the entry is this tensor's at this version (texture_entry checked): its storage is the one described here
    inst = entry.structs.get(key)
    if inst is None:
        inst = make_volume(_WP_SCALAR[inv_affine.dtype], _WP_STORAGE[volume.dtype], layout)()
        inst.tex = entry.texture  # the struct keeps the texture alive for as long as a launch holds it
        inst.shape = wp.vec3i(*volume.shape)
        inst.strides = wp.vec3i(*volume.stride())
        span = 1 + sum((n - 1) * st for n, st in zip(volume.shape, volume.stride()))
        inst.__ctype__().data = _descriptor(volume.as_strided((span,), (1,)))
        inst.__ctype__().index_from_world = _descriptor(inv_affine)
        if len(entry.structs) >= 16:
            entry.structs.clear()
        entry.structs[key] = inst
    return inst, layout


def camera_struct(poses: torch.Tensor, intrinsics: torch.Tensor, plan):
    """The kernels' ``Camera``: poses ``(B, 4, 4)``, intrinsics ``(1 | B, 4)`` and the plan's image size and sdd."""
    key = ("camera", poses.data_ptr(), poses.shape, poses.stride(), poses.dtype, poses.device,
           intrinsics.data_ptr(), intrinsics.shape, intrinsics.stride(), plan.height, plan.width, plan.sdd)
    inst = _structs.get(key)
    if inst is None:
        inst = make_camera(_WP_SCALAR[poses.dtype])()
        inst.__ctype__().poses = _descriptor(poses)
        inst.__ctype__().intrinsics = _descriptor(intrinsics)
        inst.height = int(plan.height)
        inst.width = int(plan.width)
        inst.sdd = float(plan.sdd)
        _keep_struct(key, inst)
    return inst


def segments_struct(src_rows: torch.Tensor, tgt_rows: torch.Tensor, plan):
    """The kernels' ``Segments``: source and target rows ``(M, 3)`` with the plan's broadcast rules."""
    key = ("segments", src_rows.data_ptr(), src_rows.shape, src_rows.stride(), src_rows.dtype, src_rows.device,
           tgt_rows.data_ptr(), tgt_rows.shape, tgt_rows.stride(), plan.src_rep, plan.src_count, plan.tgt_rep,
           plan.tgt_count)
    inst = _structs.get(key)
    if inst is None:
        inst = make_segments(_WP_SCALAR[src_rows.dtype])()
        inst.__ctype__().src = _descriptor(src_rows)
        inst.__ctype__().tgt = _descriptor(tgt_rows)
        inst.src_rep, inst.src_count = int(plan.src_rep), int(plan.src_count)
        inst.tgt_rep, inst.tgt_count = int(plan.tgt_rep), int(plan.tgt_count)
        _keep_struct(key, inst)
    return inst


def kernels(method: str, dtype: torch.dtype, volume: torch.Tensor, layout: str = "array") -> dict:
    """The kernels of ``method`` (``"trilinear_texture"`` is trilinear's march with the hardware filter) for
    rays of ``dtype`` through ``volume`` read from ``layout``."""
    traversal = "trilinear" if method == "trilinear_texture" else method
    found = get_kernels(traversal, _WP_SCALAR[dtype], _WP_STORAGE[volume.dtype], layout)
    if layout != "array" and next(iter(found.values())) not in _KERNEL_LAYOUTS:
        _KERNEL_LAYOUTS.update(dict.fromkeys(found.values(), layout))
    return found


_KERNEL_LAYOUTS: dict = {}  # the texture layouts' kernels -> their layout (launches_seen(layouts=True))
