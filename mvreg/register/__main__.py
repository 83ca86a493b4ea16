"""``python -m mvreg.register``."""

import sys

from .cli import main

sys.exit(main())
