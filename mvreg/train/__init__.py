"""``python -m mvreg.train``: train the multi-view pose regressor on DRRs rendered on the fly (paper §3B).

With no arguments it trains on the built-in pelvis phantom with the CPU preset (under 10 minutes on 2 cores)
and writes checkpoints, logs and the resolved config to ``runs/mvreg``. ``--preset gpu`` is the paper's scale.
Under ``torchrun --nproc_per_node K`` the same command trains with DistributedDataParallel (NCCL on GPUs,
gloo on CPU); every process renders its own samples. See docs/training.md.

The package, by concern: :mod:`.step` (one training step, the schedule), :mod:`.loop` (:func:`train`: set-up,
the steps, the finish), :mod:`.stopping` (the time budget, signals), :mod:`.validation`, :mod:`.log`,
:mod:`.dist` (distributed set-up), :mod:`.resume`, and the command line (:mod:`.cli`), which loads only when
asked for.
"""

from .._lazy import lazy_attributes
from .loop import train
from .step import lr_factor, step_seed, training_step
from .validation import validate

__all__ = [
    "build_parser",
    "config_from_args",
    "lr_factor",
    "main",
    "step_seed",
    "train",
    "training_step",
    "validate",
]

# The command line (argparse) loads on first use: the engine imports and runs without it.
__getattr__ = lazy_attributes(__name__, {name: "cli" for name in ("build_parser", "config_from_args", "main")})
