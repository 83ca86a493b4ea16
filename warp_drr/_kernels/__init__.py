"""Warp kernels (no torch here). Kernels are built once per (method, compute dtype, storage dtype) and cached;
Warp's own kernel cache keeps the compiled code across processes."""

import functools

import warp as wp

from .siddon import make_siddon
from .trilinear import make_trilinear

_BUILDERS = {"siddon": make_siddon, "trilinear": make_trilinear}


@functools.lru_cache(maxsize=None)
def get_kernels(method: str, scalar, storage):
    """(forward, backward) kernels of ``method`` for compute dtype ``scalar`` and volume dtype ``storage``."""
    return _BUILDERS[method](scalar, storage)


__all__ = ["get_kernels"]
