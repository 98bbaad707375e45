"""Sweeps past one machine: an ensemble's members as Ray tasks (``train.py … --cluster``).

The members of an ensemble are independent and seeded, so a sweep runs as chunks of members
(:mod:`torch_ballistic.chunks`), each a smaller ensemble that the ordinary
:class:`~torch_ballistic.training.Trainer` runs in a Ray task, and gives the same numbers bit for
bit as the one-process run. The driver (the ``train.py`` process) holds the whole ensemble's
trainer, which never trains itself: it takes the chunks' states and evaluations, merged in
member order, and everything else happens as in a local run, through it: the TensorBoard
events of every member, the sweep's own run, the checkpoints, the summary table. Workers need
no shared file system: they return their members' evaluations and state.

A chunk runs in stretches, from one evaluation to the next (and to each trial at which
``train.py`` checkpoints): a task takes the chunk's state at the start of its stretch and
returns the state at its end. A task whose worker is lost is run again by Ray from the state
it was given, so a lost worker costs at most one stretch, and since the run is deterministic
the results do not depend on the chunking, the number of workers or the retries. A chunk may
run up to :data:`AHEAD` stretches ahead of the slowest one; the driver's trainer holds the
state at the last evaluation that every chunk has passed, where a stop (Ctrl-C, SIGTERM)
checkpoints.

Ray is imported here only, and only when a cluster is used (:func:`connect`); it is the
optional extra ``ray`` (``pip install -e ".[ray]"``).
"""

from __future__ import annotations

import contextlib
import json
import os
import socket
import time
import uuid
from collections import OrderedDict
from collections.abc import Callable
from typing import Any

import torch

from .chunks import Chunk, member_slice, merge_evaluations, merge_states, split
from .config import TrainConfig

__all__ = ["ClusterError", "connect", "disconnect", "cluster_cpus", "run_chunk", "RayRunner", "RETRIES", "AHEAD",
           "INSTALL", "ON_RESULT", "CACHED_TRAINERS"]  # fmt: skip

RETRIES = 8
"""Times Ray runs a task again whose worker died (a killed process, a lost node)."""

AHEAD = 2
"""Stretches a chunk may run ahead of the slowest chunk (bounds the states held for it)."""

INSTALL = 'pip install -e ".[ray]"'
"""How to install the optional extra that ``--cluster`` needs."""

ON_RESULT: Callable[[dict[str, Any]], None] | None = None
"""Called in the driver with each task's report as it arrives (``chunk``, ``trial``, ``pid`` of
the worker, ``seconds``): for monitoring (the tests kill a worker from here)."""


class ClusterError(RuntimeError):
    """The cluster cannot be used: Ray is missing, the address is unreachable, a task failed.
    Its text is one line for the user."""


def _ray():
    try:
        import ray
    except ImportError as exc:
        raise ClusterError(f"--cluster needs Ray, the optional extra 'ray': {INSTALL} ({exc})") from None
    return ray


def _reachable(address: str) -> None:
    """Refuse an address whose port does not answer (Ray itself waits half a minute, then warns)."""
    hostport = address.split("://", 1)[1] if "://" in address else address
    host, sep, port = hostport.rpartition(":")
    if not sep or not host or not port.isdigit():
        raise ClusterError(f"--cluster: expected ray, auto, ray://HOST:PORT or HOST:PORT, got {address!r}")
    try:
        with socket.create_connection((host.strip("[]"), int(port)), timeout=5.0):
            pass
    except OSError as exc:
        reason = exc.strerror or str(exc) or type(exc).__name__
        raise ClusterError(f"cannot reach the Ray cluster at {address}: {reason}") from None


def connect(address: str) -> bool:
    """Connect this process to Ray; returns True if it started Ray (then :func:`disconnect` stops it).

    ``address``: ``ray`` starts a local Ray instance with as many workers as CPUs; ``auto`` joins
    the cluster of ``RAY_ADDRESS`` (or the one started on this machine by ``ray start --head``);
    ``ray://HOST:PORT`` joins a cluster through Ray Client; ``HOST:PORT`` a cluster's head node.
    Where this process is connected to Ray already (``ray.init`` by the program that embeds the
    library), ``ray`` and ``auto`` use that connection as it is. Raises :class:`ClusterError` (one
    line) where Ray is missing or the cluster cannot be reached.
    """
    if not isinstance(address, str) or not address.strip():
        raise ClusterError(f"--cluster: expected ray, auto, ray://HOST:PORT or HOST:PORT, got {address!r}")
    address = address.strip()
    ray = _ray()
    if address not in ("ray", "auto"):
        _reachable(address)
    elif address == "auto" and ":" in os.environ.get("RAY_ADDRESS", ""):
        _reachable(os.environ["RAY_ADDRESS"])
    if ray.is_initialized():  # the embedding program's own ray.init
        if address in ("ray", "auto"):
            return False
        raise ClusterError(f"this process is connected to Ray already (ray.init), so it cannot join {address}; "
                           "--cluster auto runs on that connection")  # fmt: skip
    os.environ.setdefault("RAY_USAGE_STATS_ENABLED", "0")  # no usage report from a run
    os.environ.setdefault("RAY_IGNORE_UNHANDLED_ERRORS", "1")  # a failed task is reported once, by the run
    os.environ.setdefault("RAY_BACKEND_LOG_LEVEL", "error")  # no warnings of Ray's C++ core on the terminal
    options: dict[str, Any] = {"logging_level": "ERROR", "log_to_driver": False}
    if address == "ray":
        options.update(address="local", include_dashboard=False)
    else:
        options.update(address=address)
    import warnings

    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            ray.init(**options)
    except (ConnectionError, RuntimeError, ValueError) as exc:
        raise ClusterError(f"cannot connect to the Ray cluster at {address}: {' '.join(str(exc).split())}") from None
    except BaseException:  # a signal meanwhile (ray.init's own SIGTERM handler exits): nothing left running
        with contextlib.suppress(Exception):
            ray.shutdown()
        raise
    return True


def disconnect(started: bool) -> None:
    """Stop the Ray instance that :func:`connect` started (``started``); leave one found running."""
    if started:
        ray = _ray()
        with contextlib.suppress(Exception):
            ray.shutdown()


def cluster_cpus() -> int:
    """The CPUs of the cluster this process is connected to (at least 1)."""
    ray = _ray()
    return max(1, int(ray.cluster_resources().get("CPU", 1)))


# ------------------------------------------------------------ the task


CACHED_TRAINERS = 8
"""Trainers a worker process keeps between its tasks (the last used first): a task of a chunk whose
trainer it holds loads the state into it, or finds it at that state already, instead of building
it again (building one fits the MLP's prior, for one)."""

_trainers: OrderedDict[str, Any] = OrderedDict()  # a worker's trainers, by their chunk's configuration


def _trainer(key: str, config: dict[str, Any], fresh: bool) -> Any:
    """The worker's trainer of a chunk's configuration (``key``: its JSON): a new one where ``fresh``
    or none is held."""
    from .training import Trainer

    trainer = _trainers.pop(key, None)
    if trainer is None or fresh:
        trainer = Trainer(TrainConfig.from_dict(config))
        trainer.draw_ahead = trainer.side_by_side = False  # a task has the CPUs Ray gave it: no helper thread
        trainer.cluster_token = None  # the state it is at (None: a new run's)
    _trainers[key] = trainer
    while len(_trainers) > CACHED_TRAINERS:
        _trainers.popitem(last=False)
    return trainer


def run_chunk(config: dict[str, Any], start: int, stop: int, state: dict | None, until: int,
              whole: dict | None = None) -> tuple[dict, dict]:  # fmt: skip
    """A chunk's stretch, in a worker: its trainer from ``state`` (as returned by the previous
    stretch; None: from ``whole``, members ``start … stop-1`` of the whole ensemble's state; both
    None: a new run) run to trial ``until``.

    Returns (the chunk's state at ``until``, with a token that names it; a report: its evaluations
    meanwhile, the worker's pid, the seconds taken)."""
    t0 = time.perf_counter()
    key = json.dumps(config, sort_keys=True, default=str)
    trainer = _trainer(key, config, fresh=state is None and whole is None)
    try:
        if state is not None and trainer.cluster_token != state["token"]:
            trainer.load_state_dict(state["state"])
        elif state is None and whole is not None:
            trainer.load_state_dict(member_slice(whole, trainer.state_dict(), start, stop))
        evaluations: list[Any] = []
        diverged: list[Any] = []  # the members' divergence flags just after each evaluation (it may set them)

        def keep(tr: Any, ev: Any) -> None:
            evaluations.append(ev)
            diverged.append(tr.diverged.clone())

        trainer.cluster_token = None
        trainer.run(until=until, callback=keep)
        token = uuid.uuid4().hex
        out = {"token": token, "state": trainer.state_dict()}
        trainer.cluster_token = token
    except BaseException:
        _trainers.pop(key, None)  # not kept half-way
        raise
    report = {"trial": trainer.trial, "evaluations": evaluations, "diverged": diverged, "pid": os.getpid(),
              "seconds": time.perf_counter() - t0}  # fmt: skip
    return out, report


# ------------------------------------------------------------ the driver


class RayRunner:
    """Runs a trainer's ensemble on Ray, chunk by chunk, and keeps the trainer at the last
    evaluation every chunk has passed (the driver's side of ``train.py --cluster``).

    Args:
        trainer: the whole ensemble's trainer, built from its configuration alone
            (``Trainer(config)``, or continued from a checkpoint): the workers build the same from
            the configuration (a new run's state is not sent: changes made to its learner before
            the run are not carried; a continued run's is). It is only loaded with the merged
            states, never run.
        chunk: members per chunk at most (None: about two chunks per worker).
        workers: the workers to plan the chunks for (default: the cluster's CPUs).

    :meth:`run` is called like :meth:`Trainer.run <torch_ballistic.training.Trainer.run>`, as often
    as wanted, with ``until`` never going back; :meth:`close` cancels what is still running.
    """

    def __init__(self, trainer: Any, *, chunk: int | None = None, workers: int | None = None) -> None:
        ray = _ray()
        _check_trainer(trainer)
        self.trainer = trainer
        self.workers = workers if workers is not None else cluster_cpus()
        self.chunks: list[Chunk] = split(trainer.config, chunk, workers=self.workers)
        self.sizes = [c.size for c in self.chunks]
        self._task = ray.remote(run_chunk).options(num_cpus=1, num_returns=2, max_retries=RETRIES,
                                                   retry_exceptions=False)  # fmt: skip
        self._template = trainer.state_dict()  # the whole ensemble's shapes (and its own entries)
        fresh = trainer.trial == 0 and not trainer.history and not trainer._pending_eval
        self._whole = None if fresh else ray.put(self._template)  # where a continued run's chunks start
        self._at = [trainer.trial] * len(self.chunks)  # per chunk: the trial of its latest state
        self._state: list[Any] = [None] * len(self.chunks)  # and that state (None: the start)
        self._running: dict[Any, tuple[int, int, Any]] = {}  # report ref → (chunk, trial it runs to, state ref)
        self._busy: set[int] = set()  # the chunks that have a task running
        self._done: dict[int, dict[int, tuple[Any, dict]]] = {}  # trial → chunk → (state ref, report)
        self._marks: set[int] = set()  # every trial a stretch was run to
        self.waiting = 0.0  # seconds the driver waited for the workers
        self.merging = 0.0  # seconds it took to merge and load the chunks' states
        self.pids: set[int] = set()  # the workers that ran tasks

    def _boundaries(self, until: int) -> list[int]:
        """The trials after the trainer's, up to ``until``, at which stretches end: each evaluation,
        ``until`` and any trial a stretch was already run to."""
        tr = self.trainer
        out, t = {t for t in self._marks if tr.trial < t <= until}, tr.trial
        while t < until:
            t = min(until, tr._next_evaluation(t))
            out.add(t)
        if not out and (tr._pending_eval or (tr.trial == 0 and not tr.history)):  # the evaluation due alone
            out.add(tr.trial)
        return sorted(out)

    def _submit(self, c: int, stop: int) -> None:
        ch = self.chunks[c]
        whole = self._whole if self._state[c] is None else None
        state_ref, report_ref = self._task.remote(ch.config.to_dict(), ch.start, ch.stop, self._state[c], stop, whole)
        self._running[report_ref] = (c, stop, state_ref)
        self._busy.add(c)
        self._marks.add(stop)

    def _next(self, c: int, bounds: list[int], frontier: int) -> int | None:
        """The boundary chunk c runs to next (an index of ``bounds``), or None: running, done, or
        too far ahead of the slowest chunk."""
        if c in self._busy:
            return None
        for i in range(frontier + 1, min(len(bounds), frontier + 2 + AHEAD)):
            t = bounds[i]
            if t > self._at[c] or (t == self._at[c] and c not in self._done.get(t, {})):
                return i
        return None

    def run(self, until: int | None = None, callback: Callable | None = None, progress: Any = None, *,
            should_stop: Callable[[], bool] | None = None) -> Any:  # fmt: skip
        """Run every chunk to trial ``until`` (default: the end) and load the trainer with the
        merged state there, calling ``callback(trainer, evaluation)`` at each evaluation in
        order, as ``Trainer.run`` does; ``progress.update(n)`` counts member-trials. Returns
        early, at the last evaluation every chunk has passed, when ``should_stop()`` says so
        (asked about ten times a second).

        Raises :class:`ClusterError` where a task fails for good (Ray retries those whose worker
        died); the trainer keeps its last merged state then."""
        ray = _ray()
        tr = self.trainer
        until = tr.config.trials if until is None else min(int(until), tr.config.trials)
        if until < max(self._at):
            raise ValueError(f"until={until} is before trial {max(self._at)}, which chunks have reached (an earlier "
                             "run(until=...)); until never goes back")  # fmt: skip
        bounds = self._boundaries(until)
        frontier = -1  # index of the last boundary merged
        while frontier < len(bounds) - 1:
            for c in range(len(self.chunks)):
                i = self._next(c, bounds, frontier)
                if i is not None:
                    self._submit(c, bounds[i])
            if should_stop is not None and should_stop():
                return tr
            t0 = time.perf_counter()
            refs = list(self._running)
            if not refs:  # cannot happen: a chunk behind the next boundary always has a task to run
                raise ClusterError(f"no task runs and the chunks are not all at trial {bounds[frontier + 1]}")
            ready, rest = ray.wait(refs, num_returns=1, timeout=0.1)
            if ready and rest:  # and every other one that is ready too
                ready += ray.wait(rest, num_returns=len(rest), timeout=0)[0]
            self.waiting += time.perf_counter() - t0
            for ref in ready:
                c, stop, state_ref = self._running.pop(ref)
                self._busy.discard(c)
                try:
                    report, state = ray.get([ref, state_ref])  # the state kept here: a lost node loses nothing
                except Exception as exc:  # failed for good: an error in the task, or retries used up
                    self.close()
                    ch = self.chunks[c]
                    raise ClusterError(f"the task of members {ch.start}-{ch.stop - 1} (to trial {stop}) failed on "
                                       f"the cluster: {_first_line(exc)}") from None  # fmt: skip
                if progress is not None:
                    progress.update(self.chunks[c].size * (stop - self._at[c]))
                self._at[c], self._state[c] = stop, state
                self._done.setdefault(stop, {})[c] = (state, report)
                self.pids.add(report["pid"])
                if ON_RESULT is not None:
                    ON_RESULT({"chunk": c, "trial": stop, "pid": report["pid"], "seconds": report["seconds"]})
            while frontier + 1 < len(bounds) and len(self._done.get(bounds[frontier + 1], {})) == len(self.chunks):
                frontier += 1
                self._merge(bounds[frontier], callback)
        return tr

    def _merge(self, trial: int, callback: Callable | None) -> None:
        """Load the trainer with the chunks' states at ``trial`` and call back with the evaluations."""
        done = self._done.pop(trial)
        t0 = time.perf_counter()
        states = [done[c][0]["state"] for c in range(len(self.chunks))]
        reports = [done[c][1] for c in range(len(self.chunks))]
        if len({len(r["evaluations"]) for r in reports}) != 1:
            raise ClusterError(f"the chunks evaluated a different number of times up to trial {trial}")
        tr = self.trainer
        try:
            merged = merge_states(self._template, states, self.sizes)
            evaluations = [merge_evaluations(evs) for evs in zip(*(r["evaluations"] for r in reports), strict=True)]
        except (ValueError, TypeError, KeyError) as exc:
            raise ClusterError(f"the chunks' states at trial {trial} do not fit together: {_first_line(exc)}") from None
        self.merging += time.perf_counter() - t0
        for i, ev in enumerate(evaluations):
            if ev.trial == trial:  # the stretch's last: the trainer takes the state there
                t1 = time.perf_counter()
                tr.load_state_dict(merged)
                self.merging += time.perf_counter() - t1
            elif ev.trial == tr.trial:  # the one due at its start (trial 0, a resumed run's): the trainer is there
                tr.history.append(ev.record())
                tr._pending_eval = False
                tr._mark_diverged(torch.cat([r["diverged"][i].reshape(-1) for r in reports]))  # as it marked them
            else:
                raise ClusterError(f"an evaluation at trial {ev.trial} inside the stretch {tr.trial}-{trial}")
            if callback is not None:
                t1 = time.perf_counter()
                callback(tr, ev)
                tr.timing.logging += time.perf_counter() - t1
        if tr.trial != trial:  # a stretch without an evaluation at its end (a checkpoint's trial)
            t1 = time.perf_counter()
            tr.load_state_dict(merged)
            self.merging += time.perf_counter() - t1

    def close(self) -> None:
        """Cancel the tasks still running (their results are not needed)."""
        ray = _ray()
        for ref in list(self._running):
            with contextlib.suppress(Exception):
                ray.cancel(ref, force=True)
        self._running.clear()
        self._busy.clear()


def _check_trainer(trainer: Any) -> None:
    """Refuse a trainer that the workers would not build the same from its configuration."""
    from .robots import arm_and_table
    from .state_checks import _arm_spec, _table_spec

    cfg = trainer.config
    if cfg.device != "cpu":
        raise ClusterError(f"--cluster runs the members on the cluster's CPUs; this run is on {cfg.device!r}")
    if getattr(trainer, "learner_given", False):
        raise ClusterError("the workers build each chunk's learner from the configuration; this trainer was given a "
                           "learner of its own (Trainer(config, learner=...)): run it locally")  # fmt: skip
    try:
        arm, table = arm_and_table(cfg)
    except (ValueError, ImportError) as exc:
        reason = _first_line(exc)
        raise ClusterError(f"the workers build the arm from the configuration, and that fails: {reason}") from None
    if _arm_spec(trainer.arm) != _arm_spec(arm) or _table_spec(trainer.table) != _table_spec(table):
        raise ClusterError(
            "the workers build the arm and table from the configuration, and the trainer's are other "
            "ones (an arm or table given to the Trainer, or a URDF file changed since the checkpoint)"
        )


def _first_line(exc: BaseException) -> str:
    """A failed task's error in one line: the exception raised in the task, or Ray's own."""
    cause = getattr(exc, "cause", None)
    text = f"{type(cause).__name__}: {cause}" if isinstance(cause, BaseException) else str(exc)
    lines = [line.strip() for line in text.splitlines() if line.strip()]
    return lines[0] if lines else type(exc).__name__
