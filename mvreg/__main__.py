"""``python -m mvreg`` is ``python -m mvreg.train``; without options it says so before it starts."""

import sys

from .train.cli import main

if len(sys.argv) == 1:
    from . import training_config as C

    cfg = C.preset("cpu")
    print(
        f"[mvreg] python -m mvreg is python -m mvreg.train: training the pose regressor on the built-in phantom "
        f"({cfg.train.steps} steps, CPU preset, output in {cfg.train.out}/); Ctrl-C stops with a checkpoint, "
        "--help lists the options, and mvreg.register / mvreg.evaluate / mvreg.simulate are the other commands",
        file=sys.stderr,
        flush=True,
    )
sys.exit(main())
