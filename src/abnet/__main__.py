"""``python -m abnet`` runs the command line (also what ``torchrun -m abnet`` starts)."""

import sys

from .cli import main

sys.exit(main())
