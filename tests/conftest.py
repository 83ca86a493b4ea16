"""Shared test configuration: the ``cuda`` marker skips tests when no CUDA GPU is usable, and the ``warp_cpu``
marker skips tests that need Warp's CPU backend (its LLVM compiler, ``warp-clang``) where it is missing, as a
CUDA-only Warp build has none; both say why."""

import pytest
import torch


def _cuda_usable() -> bool:
    if not torch.cuda.is_available():
        return False
    try:
        import warp as wp

        wp.init()
        return wp.is_cuda_available()
    except Exception:  # pragma: no cover - depends on the machine
        return False


def _warp_cpu_usable() -> bool:
    try:
        import warp as wp

        wp.init()
        return wp.is_cpu_available()
    except Exception:  # pragma: no cover - depends on the machine
        return False


CUDA = _cuda_usable()
WARP_CPU_REASON = (
    "needs Warp's CPU backend (warp-clang), which this Warp build lacks: the test compares with the CPU "
    "kernels or renders its inputs on them"
)


def pytest_configure(config):
    config.addinivalue_line("markers", f"warp_cpu: {WARP_CPU_REASON}; skipped without it")


def pytest_collection_modifyitems(config, items):
    skip_cuda = pytest.mark.skip(reason="needs a CUDA GPU usable by both torch and warp")
    warp_cpu = None  # looked up once, only when a selected test needs it
    for item in items:
        if "cuda" in item.keywords and not CUDA:
            item.add_marker(skip_cuda)
        elif item.get_closest_marker("warp_cpu") is not None:
            if warp_cpu is None:
                warp_cpu = _warp_cpu_usable()
            if not warp_cpu:
                item.add_marker(pytest.mark.skip(reason=WARP_CPU_REASON))
