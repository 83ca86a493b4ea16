"""Simulated X-rays with realistic degradations, for evaluation at known poses (and ``python -m mvreg.simulate``).

The engine is :mod:`.xrays` (views sampled from the training distribution, their X-rays through the degradations
of :mod:`mvreg.degrade`: Beer–Lambert, collimation, quantum noise, blur, contrast / gamma); ``mvreg.evaluate``
simulates its pairs with it.

``python -m mvreg.simulate --out DIR`` writes simulated views of the built-in phantom (or a checkpoint's CT) at
sampled poses — images (``.npy``, optionally 16-bit PNG), their detector and the true poses — that
``python -m mvreg.register`` reads (docs/registration.md).
"""

from .._lazy import lazy_attributes
from .xrays import DIFFDRR_MU_SCALE, sample_pairs, sample_views, simulate_images

__all__ = ["DIFFDRR_MU_SCALE", "build_parser", "main", "sample_pairs", "sample_views", "simulate_images"]

# The command line loads on first use, so that importing the package never needs it.
__getattr__ = lazy_attributes(__name__, {name: "cli" for name in ("build_parser", "main")})
