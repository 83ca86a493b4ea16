"""``python -m mvreg.simulate``."""

import sys

from .cli import main

sys.exit(main())
