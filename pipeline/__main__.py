"""``python -m pipeline``: the ``citygeo`` command line."""

import sys

from pipeline.cli import main

sys.exit(main())
