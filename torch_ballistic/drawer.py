"""Figures drawn by a second process while the run goes on (the command's TensorBoard images).

Drawing the chapter's figures with matplotlib takes longer than the run they show (on 2 cores,
about 0.2 s a figure against a few seconds of learning and measuring for ``python train.py``; our
measurement). :class:`Drawer` forks a process that draws :class:`~torch_ballistic.figures.Recipe`
values (the figures' data, computed by the run) into TensorBoard image summaries and, where asked,
PNG files, while the run computes on the other core; the run writes each summary into its event
file as it comes back (with its own step: TensorBoard orders images by step), and waits for the
last ones at the end. Where the run may use two CPUs that process forks a second once it has
imported matplotlib, and each figure goes to the one with fewer in hand: the figures that come
at the end of a run are drawn two at a time (``python train.py``: 3.45 → 3.3 s here, our
measurement).

The processes are forked (Linux only: they share the modules imported already, and start in
milliseconds) and never touch torch's threads or the run's files other than the PNGs they are
given; they ignore SIGINT, SIGTERM and SIGHUP (the run's to handle, also when they reach the whole
process group) and end when the run closes their pipes or exits. Where they cannot start (not Linux;
a process connected to a Ray cluster: :func:`available`), or one dies (:attr:`Drawer.failed`), the
figures are drawn in the run's process as before.
"""

from __future__ import annotations

import multiprocessing
import multiprocessing.connection
import os
import signal
import sys
from typing import Any, NamedTuple

from . import canvas, fastphysics, figures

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


def _serve(conn, second, parents) -> None:  # the first drawing process
    for name in ("SIGINT", "SIGTERM", "SIGHUP"):  # the run's to handle (a group's signal reaches both): this
        if hasattr(signal, name):  # process ends when the run closes its pipe or exits
            signal.signal(getattr(signal, name), signal.SIG_IGN)
    for end in parents:  # the run's ends of the pipes: the run's alone (a pipe ends when the run's end closes)
        end.close()
    from . import plots  # noqa: F401  matplotlib, imported before the first figure comes (the run's process has none)

    child = 0
    if second is not None:  # the second process, forked now that matplotlib is imported
        child = os.fork()
        if child == 0:
            conn.close()
            try:
                _draw_jobs(second)
            finally:
                second.close()
                os._exit(0)
        second.close()
    try:
        _draw_jobs(conn)
    finally:  # its pipe closed first (an exception's too): the run sees it end, draws the rest itself and
        conn.close()  # closes the second's pipe, so that the second ends and is waited for here
        if child:
            os.waitpid(child, 0)


def _draw_jobs(conn) -> None:
    """Draw the figures that come through ``conn`` until it ends (or None comes); the caller closes it."""
    from torch.utils.tensorboard.summary import image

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


class Drawer:
    """Drawing processes: :meth:`submit` a figure, :meth:`results` collects the drawn ones.

    ``processes`` (1 or 2, default 2 where the run may use two CPUs): the second is forked by the
    first once matplotlib is imported, so it costs no import; each figure goes to the process
    with fewer figures in hand (on 2 cores the run's last figures are drawn two at a time once
    its own work is done)."""

    def __init__(self, processes: int | None = None) -> None:
        if processes is None:
            processes = 2 if fastphysics.cores() >= 2 else 1
        if processes not in (1, 2):
            raise ValueError(f"processes must be 1 or 2, got {processes!r}")
        ctx = multiprocessing.get_context("fork")
        pipes = [ctx.Pipe() for _ in range(processes)]
        self._conns = [run for run, _ in pipes]
        second = pipes[1][1] if processes == 2 else None
        self._process = ctx.Process(target=_serve, args=(pipes[0][1], second, self._conns), daemon=True,
                                    name="torch_ballistic-drawer")  # fmt: skip
        self._process.start()
        for _, child in pipes:
            child.close()
        self.pending: dict[int, tuple[Any, str, Any, str | None]] = {}  # key -> (what, tag, recipe, png)
        self._where: dict[int, int] = {}  # key -> the pipe it went down
        self.failed = False  # a process died or its pipe broke: draw in the run's process
        self._next = 0

    def submit(self, what: Any, tag: str, recipe: Any, png: str | None) -> None:
        """Draw ``recipe`` as the image ``tag`` (and the PNG ``png``); ``what`` comes back with it."""
        key, self._next = self._next, self._next + 1
        self.pending[key] = (what, tag, recipe, png)
        if not self.failed:
            loads = [0] * len(self._conns)
            for i in self._where.values():
                loads[i] += 1
            i = loads.index(min(loads))
            self._where[key] = i
            try:
                self._conns[i].send((key, tag, recipe, png))
            except (OSError, ValueError):
                self.failed = True

    def results(self, wait: bool) -> list[Drawn]:
        """The figures drawn so far (:class:`Drawn`); with ``wait``, every figure submitted. Once
        a process has failed, the figures not returned come back undrawn (summary and error
        None), for the caller to draw."""
        out = []
        while self._where and not self.failed:
            busy = [self._conns[i] for i in sorted(set(self._where.values()))]
            try:
                ready = multiprocessing.connection.wait(busy, timeout=None if wait else 0)
                if not ready:
                    break
                for conn in ready:
                    key, summary, error = conn.recv()
                    del self._where[key]
                    out.append(Drawn(*self.pending.pop(key), summary, error))
            except (EOFError, OSError):
                self.failed = True
        if self.failed:
            out += [Drawn(*job, None, None) for job in self.pending.values()]
            self.pending.clear()
            self._where.clear()
        return out

    def close(self) -> None:
        """End the processes (after :meth:`results` with ``wait``; what is pending is dropped)."""
        for conn in self._conns:
            try:
                conn.send(None)
            except (OSError, ValueError):
                pass
            conn.close()
        self._process.join(timeout=5)
        if self._process.is_alive():
            self._process.kill()
            self._process.join(timeout=5)
