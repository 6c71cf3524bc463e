"""``python -m mvstta``: the command line (so that ``torchrun -m mvstta meta-train ...`` works)."""

import sys

from .cli import main

sys.exit(main())
