"""Reproduce Chapter 13's experiments: ``python train.py --help``."""

import sys

from torch_ballistic.cli import main

if __name__ == "__main__":
    sys.exit(main())
