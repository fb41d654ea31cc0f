"""``python -m learn DATASET -o RUN ...``: ``citygeo train`` alone (the module torchrun starts for DDP)."""

import sys

from learn.cli import train_main

sys.exit(train_main())
