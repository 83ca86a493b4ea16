"""Shared test configuration: the ``cuda`` marker skips tests when no CUDA GPU is usable."""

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


CUDA = _cuda_usable()


def pytest_collection_modifyitems(config, items):
    if CUDA:
        return
    skip = pytest.mark.skip(reason="needs a CUDA GPU usable by both torch and warp")
    for item in items:
        if "cuda" in item.keywords:
            item.add_marker(skip)
