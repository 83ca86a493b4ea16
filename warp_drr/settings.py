"""How the renderer launches its kernels: one frozen set of tuning knobs, read by every call.

``current()`` is the set in force; ``override(**knobs)`` changes some for a ``with`` block and restores the
enclosing set on exit (nested blocks build on each other). The set lives in a ``contextvars.ContextVar``: an
override applies to the thread (or asyncio task) that entered it, never to concurrent callers, and threads
start with the defaults. A backward runs with the set its forward ran under, whichever thread autograd runs it
on.

None of the knobs changes a result beyond rounding; they choose the path and the thread mapping
(``benchmarks/kernel_tuning.py`` and ``benchmarks/drr_speed.py`` compare them)::

    with warp_drr.settings.override(pose_backward="traverse"):
        drr(T).sum().backward()          # the re-traversing pose backward, for a comparison
"""

from __future__ import annotations

import contextlib
import contextvars
import dataclasses
from collections.abc import Iterator
from dataclasses import dataclass

__all__ = ["Settings", "current", "override"]

POSE_BACKWARDS = ("auto", "traverse")
RAY_ORDERS = ("cpu", "always", "never")
VOLUME_READS = ("auto", "texture", "array")
MAX_CUDA_BLOCK_DIM = 1024  # threads per block on every CUDA GPU


@dataclass(frozen=True)
class Settings:
    """The renderer's tuning knobs (validated on construction: a bad value raises, naming the knob).

    Attributes:
        adaptive_lanes: map a launch's consecutive threads (lanes) along the image axis best aligned with the
            volume's fastest memory axis; ``False``: always along image rows.
        cuda_block_dim: threads per CUDA block, 1 .. 1024 (CPU launches ignore it); 128 measured faster than 256
            for batches of 8 on an H200 (Siddon 256² B8 forward + pose backward 2.58 ms against 3.00).
        cuda_pixel_tile: pixels per side of a CUDA thread block's tile: ``0`` maps threads to image rows,
            ``8`` or ``16`` (any ``> 0``) to square tiles of pixels (images padded to whole tiles). CPU
            launches use rows.
        pose_backward: ``"auto"``: when the poses' (or rays') gradient is wanted and the volume's is not, the
            forward also stores each ray's Jacobian (12 values per pixel for a render, 6 per segment for
            ``project``) and the backward is one batched product; ``"traverse"``: the backward always traces
            every ray again (the only path for volume gradients and labelled renders).
        jacobian_max_bytes: ``"auto"`` stores the Jacobian only while it takes at most this many bytes.
        order_rays: ``project()`` sorts its rays by where they pass through the volume (cache reuse) on
            ``"cpu"`` only, ``"always"`` or ``"never"``; launches of under 2048 rays are never sorted.
        volume_reads: where kernels read the volume from. ``"auto"`` (today the same as ``"array"``: texel
            reads were slower on the GPU measured) and ``"array"``: the tensor itself. ``"texture"``: a copy
            of the volume in a 3D texture (``wp.Texture3D``: made at the first render of a volume tensor, held
            while the tensor lives, one more copy of its bytes on the device) when the volume's gradient is
            not wanted and its dtype is float32 or float16 (else the tensor); on the CPU Warp samples it in
            software (slow, for tests). Texels are read exactly (nearest filtering): images and gradients are
            the same on every path (docs/warp_drr.md, "Volume reads").
        quiet_warp: keep Warp's informational lines for the renderer's own initialisation and module loads out
            of the output (Warp's log level is raised only around them; a level the caller chose is kept).
            ``False``: Warp's lines for the renderer's kernels too.
    """

    adaptive_lanes: bool = True
    cuda_block_dim: int = 128
    cuda_pixel_tile: int = 0
    pose_backward: str = "auto"
    jacobian_max_bytes: int = 2 << 30
    order_rays: str = "cpu"
    volume_reads: str = "auto"
    quiet_warp: bool = True

    def __post_init__(self):
        for name in ("adaptive_lanes", "quiet_warp"):
            _check_type(name, getattr(self, name), bool)
        for name in ("cuda_block_dim", "cuda_pixel_tile", "jacobian_max_bytes"):
            _check_type(name, getattr(self, name), int)
        if not 1 <= self.cuda_block_dim <= MAX_CUDA_BLOCK_DIM:
            raise ValueError(f"warp_drr.settings: cuda_block_dim must be in 1 .. {MAX_CUDA_BLOCK_DIM}, "
                             f"got {self.cuda_block_dim}")
        for name in ("cuda_pixel_tile", "jacobian_max_bytes"):
            if getattr(self, name) < 0:
                raise ValueError(f"warp_drr.settings: {name} must be >= 0, got {getattr(self, name)}")
        _check_choice("pose_backward", self.pose_backward, POSE_BACKWARDS)
        _check_choice("order_rays", self.order_rays, RAY_ORDERS)
        _check_choice("volume_reads", self.volume_reads, VOLUME_READS)

    def replace(self, **knobs) -> Settings:
        """A copy with ``knobs`` changed; an unknown knob is a ``TypeError`` naming it and the known ones."""
        known = [f.name for f in dataclasses.fields(self)]
        unknown = sorted(set(knobs) - set(known))
        if unknown:
            raise TypeError(f"warp_drr.settings has no knob {unknown[0]!r}; knobs: {', '.join(known)}")
        return dataclasses.replace(self, **knobs)


def _check_type(name: str, value, kind: type) -> None:
    # bool is an int to Python: True is no block size, and 1 is no switch
    if not isinstance(value, kind) or (kind is int and isinstance(value, bool)):
        raise TypeError(f"warp_drr.settings: {name} must be {kind.__name__}, got {value!r}")


def _check_choice(name: str, value, choices: tuple) -> None:
    if value not in choices:
        options = ", ".join(map(repr, choices))
        raise ValueError(f"warp_drr.settings: {name} must be one of {options}, got {value!r}")


_CURRENT: contextvars.ContextVar[Settings] = contextvars.ContextVar("warp_drr_settings", default=Settings())


def current() -> Settings:
    """The settings in force for this thread (or task): the defaults, or the innermost ``override``."""
    return _CURRENT.get()


@contextlib.contextmanager
def override(**knobs) -> Iterator[Settings]:
    """Change ``knobs`` (fields of :class:`Settings`) for the ``with`` block; yields the settings in force.

    The values are checked before the block runs; on exit, however it is left, the enclosing settings return.
    """
    token = _CURRENT.set(current().replace(**knobs))
    try:
        yield _CURRENT.get()
    finally:
        _CURRENT.reset(token)
