"""``python -m benchmarks.floor``: runs :func:`benchmarks.floor.cli.main`."""

import sys

from benchmarks.floor.cli import main

sys.exit(main())
