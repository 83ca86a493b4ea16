"""Simulated X-rays with realistic degradations, for evaluation at known poses (and ``python -m mvreg.simulate``).

The degradations themselves (Beer–Lambert, collimation, quantum noise, blur, contrast / gamma) are
:mod:`mvreg.degrade`.

``python -m mvreg.simulate --out DIR`` writes simulated views of the built-in phantom (or a checkpoint's CT) at
sampled poses — images (``.npy``, optionally 16-bit PNG), their detector and the true poses — that
``python -m mvreg.register`` reads (docs/registration.md).
"""

from ..degrade import Degradation, collimation_mask, degrade
from ..io.atomic import write_json_atomic

__all__ = ["Degradation", "build_parser", "collimation_mask", "degrade", "main", "write_json_atomic"]

_CLI = ("build_parser", "main")


def __getattr__(name):
    # The command line loads on first use, so that importing the package never needs it.
    if name in _CLI:
        from . import cli

        return getattr(cli, name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
