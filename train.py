"""Reproduce Chapter 13's experiments: ``python train.py --help``."""

import os
import sys

from torch_ballistic.cli import main

if __name__ == "__main__":
    try:
        status = main()
        sys.stdout.flush()
    except BrokenPipeError:  # output piped into a reader that quit early (e.g. `| head`)
        os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())
        status = 1
    sys.exit(status)
