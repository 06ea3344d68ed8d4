"""``python -m hilcan``."""

import sys

from hilcan.cli import main

sys.exit(main())
