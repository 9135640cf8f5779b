"""``python -m benchmarks.pi5``: runs :func:`benchmarks.pi5.cli.main`."""

import sys

from benchmarks.pi5.cli import main

sys.exit(main())
