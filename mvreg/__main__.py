"""``python -m mvreg`` is ``python -m mvreg.train``."""

import sys

from .train.cli import main

sys.exit(main())
