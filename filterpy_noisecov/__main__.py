"""``python -m filterpy_noisecov`` runs the ``noisecov`` command line."""

import sys

from .cli import main

sys.exit(main())
