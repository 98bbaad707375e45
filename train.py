"""Reproduce Chapter 13's experiments: ``python train.py --help``."""

import time

STARTED = time.perf_counter()  # before the imports, so that the printed breakdown covers them

import os  # noqa: E402
import signal  # noqa: E402
import sys  # noqa: E402


def _before_main(signum, frame):  # a signal while the imports run: nothing is written yet
    raise SystemExit(128 + signum)


if __name__ == "__main__":  # the command only: importing this module changes no handler
    for _sig in ("SIGINT", "SIGTERM", "SIGHUP"):
        if hasattr(signal, _sig):
            signal.signal(getattr(signal, _sig), _before_main)

from torch_ballistic.cli import main  # noqa: E402

if __name__ == "__main__":
    status = main(started=STARTED)
    try:
        sys.stdout.flush()
        sys.stderr.flush()
    except BrokenPipeError:  # output piped into a reader that quit early (e.g. `| head`): its choice
        os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())
    # Everything is written, flushed and closed: leave without the interpreter's
    # teardown of torch, numba and matplotlib (about 0.5 s).
    os._exit(status)
