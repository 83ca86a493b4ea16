"""Warp kernels (no torch here). Kernels are built once per (method, compute dtype, storage dtype, volume layout)
and cached; Warp's own kernel cache keeps the compiled code across processes."""

import functools

from .rays import make_kernels
from .siddon import make_siddon
from .trilinear import make_trilinear

_TRAVERSALS = {"siddon": make_siddon, "trilinear": make_trilinear}


@functools.lru_cache(maxsize=None)
def get_kernels(method: str, scalar, storage, layout: str = "array") -> dict:
    """``{project,render}_{forward,backward}`` kernels of ``method`` for compute dtype ``scalar``, volume dtype
    ``storage`` and volume ``layout`` (structs.LAYOUTS)."""
    return make_kernels(_TRAVERSALS[method](scalar, storage, layout), scalar, storage, layout)


__all__ = ["get_kernels"]
