"""Simulated X-rays with realistic degradations, for evaluation at known poses (and ``python -m mvreg.simulate``).

The degradations themselves (Beer–Lambert, collimation, quantum noise, blur, contrast / gamma) are
:mod:`mvreg.degrade`.

``python -m mvreg.simulate --out DIR`` writes simulated views of the built-in phantom (or a checkpoint's CT) at
sampled poses — images (``.npy``, optionally 16-bit PNG), their detector and the true poses — that
``python -m mvreg.register`` reads (docs/registration.md).
"""

from .._lazy import lazy_attributes

__all__ = ["build_parser", "main"]

# The command line loads on first use, so that importing the package never needs it.
__getattr__ = lazy_attributes(__name__, {name: "cli" for name in ("build_parser", "main")})
