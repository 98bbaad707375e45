"""Figures drawn by a second process while the run goes on (the command's TensorBoard images).

Drawing the chapter's figures with matplotlib takes longer than the run they show (on 2 cores,
about 0.2 s a figure against a few seconds of learning and measuring for ``python train.py``; our
measurement). :class:`Drawer` forks one process that draws :class:`~torch_ballistic.figures.Recipe`
values (the figures' data, computed by the run) into TensorBoard image summaries and, where asked,
PNG files, while the run computes on the other core; the run writes each summary into its event
file as it comes back (with its own step: TensorBoard orders images by step), and waits for the
last ones at the end.

The process is forked (Linux only: it shares the modules imported already, and starts in
milliseconds) and never touches torch's threads or the run's files other than the PNGs it is
given; it ignores SIGINT, SIGTERM and SIGHUP (the run's to handle, also when they reach the whole
process group) and ends when the run closes its pipe or exits. Where it cannot start (not Linux;
a process connected to a Ray cluster: :func:`available`), or dies (:attr:`Drawer.failed`), the
figures are drawn in the run's process as before.
"""

from __future__ import annotations

import multiprocessing
import os
import signal
import sys
from typing import Any, NamedTuple

from . import canvas, figures

__all__ = ["Drawer", "Drawn", "available"]


class Drawn(NamedTuple):
    """A submitted figure as it came back: ``summary`` the serialized TensorBoard image summary;
    ``error`` (errno, strerror, filename) of the PNG that could not be written; both None where
    the process did not draw it (it failed, or drawing raised): the caller draws it then."""

    what: Any
    tag: str
    recipe: Any
    png: str | None
    summary: bytes | None
    error: tuple | None


def available() -> bool:
    """Whether a drawing process can be forked here: Linux (``os.fork``), and not in a process that
    holds a Ray driver's connections (a forked copy of them breaks the driver's link to its cluster)."""
    if not (sys.platform.startswith("linux") and hasattr(os, "fork")):
        return False
    ray = sys.modules.get("ray")
    return not (ray is not None and callable(getattr(ray, "is_initialized", None)) and ray.is_initialized())


def _serve(conn) -> None:  # the drawing process
    for name in ("SIGINT", "SIGTERM", "SIGHUP"):  # the run's to handle (a group's signal reaches both): this
        if hasattr(signal, name):  # process ends when the run closes its pipe or exits
            signal.signal(getattr(signal, name), signal.SIG_IGN)
    from torch.utils.tensorboard.summary import image

    from . import plots  # noqa: F401  matplotlib, imported before the first figure comes (the run's process has none)

    while True:
        try:
            job = conn.recv()
        except (EOFError, OSError):
            break
        if job is None:
            break
        key, tag, recipe, png = job
        try:
            fig = figures.draw(recipe)
            summary = image(tag, canvas.figure_to_array(fig), dataformats="HWC").SerializeToString()
        except Exception:  # the run draws it itself, and fails or warns as it would have
            conn.send((key, None, None))
            continue
        try:
            if png:
                canvas.save_figure(fig, png)
        except OSError as exc:  # the run's failed write (as if it had written the PNG itself)
            conn.send((key, None, (exc.errno, exc.strerror or str(exc), exc.filename or png)))
            continue
        conn.send((key, summary, None))
    conn.close()


class Drawer:
    """One drawing process: :meth:`submit` a figure, :meth:`results` collects the drawn ones."""

    def __init__(self) -> None:
        ctx = multiprocessing.get_context("fork")
        self._conn, child = ctx.Pipe()
        self._process = ctx.Process(target=_serve, args=(child,), daemon=True, name="torch_ballistic-drawer")
        self._process.start()
        child.close()
        self.pending: dict[int, tuple[Any, str, Any, str | None]] = {}  # key -> (what, tag, recipe, png)
        self.failed = False  # the process died or its pipe broke: draw in the run's process
        self._next = 0

    def submit(self, what: Any, tag: str, recipe: Any, png: str | None) -> None:
        """Draw ``recipe`` as the image ``tag`` (and the PNG ``png``); ``what`` comes back with it."""
        key, self._next = self._next, self._next + 1
        self.pending[key] = (what, tag, recipe, png)
        if not self.failed:
            try:
                self._conn.send((key, tag, recipe, png))
            except (OSError, ValueError):
                self.failed = True

    def results(self, wait: bool) -> list[Drawn]:
        """The figures drawn so far (:class:`Drawn`); with ``wait``, every figure submitted. Once
        the process has failed, the figures it had not returned come back undrawn (summary and
        error None), for the caller to draw."""
        out = []
        while self.pending and not self.failed:
            try:
                if not wait and not self._conn.poll():
                    break
                key, summary, error = self._conn.recv()
            except (EOFError, OSError):
                self.failed = True
                break
            out.append(Drawn(*self.pending.pop(key), summary, error))
        if self.failed:
            out += [Drawn(*job, None, None) for job in self.pending.values()]
            self.pending.clear()
        return out

    def close(self) -> None:
        """End the process (after :meth:`results` with ``wait``; what is pending is dropped)."""
        try:
            self._conn.send(None)
        except (OSError, ValueError):
            pass
        self._conn.close()
        self._process.join(timeout=5)
        if self._process.is_alive():
            self._process.kill()
            self._process.join(timeout=5)
