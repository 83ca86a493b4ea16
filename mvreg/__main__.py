"""``python -m mvreg`` is ``python -m mvreg.train``."""

import sys

from .train import main

sys.exit(main())
