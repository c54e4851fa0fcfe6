"""``python -m filterpy_noisecov`` runs the ``noisecov`` command line."""

import sys

from .cli import main

__all__ = []

sys.exit(main())
