"""Reproduce Chapter 13's experiments: ``python train.py --help``."""

import time

STARTED = time.perf_counter()  # before the imports, so that the printed breakdown covers them

import os  # noqa: E402
import sys  # noqa: E402

from torch_ballistic.cli import main  # noqa: E402

if __name__ == "__main__":
    try:
        status = main(started=STARTED)
        sys.stdout.flush()
        sys.stderr.flush()
    except BrokenPipeError:  # output piped into a reader that quit early (e.g. `| head`)
        os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())
        status = 1
    # Everything is written, flushed and closed: leave without the interpreter's
    # teardown of torch, numba and matplotlib (about 0.5 s).
    os._exit(status)
