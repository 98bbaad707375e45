"""Training: trial movements on the table, learning, evaluation.

The loop reads like the chapter's algorithm (docs/science.md):

1. sample trials on the table (a point → θ by IK, a target u): :mod:`.trials`;
2. run each trial through the task (:mod:`.tasks`): the learner's command, the
   plant's reading, the learner's update ((13.4)–(13.7) for the lattice);
3. every ``eval_every`` trials, measure: :mod:`.evaluation`.

The arm's configuration at a trial does not depend on the learner, so it is computed
for a whole block of future trials in one batched call, with the plant's linear form
where the task reads it (``plant.linear``: P(θ) = J M⁻¹ on the ideal plant, so that
v = P τ). On a linear, noiseless plant a learner with ``learn_linear_`` (the lattice,
compiled on the CPU) runs the trials of a stretch in one call; otherwise the Trainer
runs them one after another, each with :meth:`Task.trial <.tasks.Task.trial>`.
:func:`plain_loop` runs the same task the obvious way (per-trial physics, no blocks,
no fused stretches) and serves as reference and baseline.

Logging hooks in from the side: :meth:`Trainer.run` takes a ``callback`` that sees
each evaluation; :class:`torch_ballistic.dashboard.TensorBoardLogger` turns that into
TensorBoard, and ``run(logdir=...)`` opens one for the trainer (the tags and figures of
``train.py``).

A run of fewer than :data:`FEW_LATTICES` lattices on the CPU runs on one torch thread
(:func:`run_threads`): its tensor operations are small, and more threads only wait for each
other, and spin when another process keeps a core busy.
"""

from __future__ import annotations

import contextlib
import dataclasses
import os
import signal
import threading
import time
import uuid
from collections.abc import Callable
from typing import Any

import numpy as np
import torch

from . import blocks, trialloop
from .arm import Arm, Table
from .config import PRESETS, TrainConfig, check_memory, config_for
from .lattice import ExtendedKohonenMap
from .learners import make_learner
from .plants import make_plant
from .records import DIVERGED, Block, Evaluation, Statistics, Timing
from .tasks import Compliant, Learner, make_task
from .trials import TrialStream, schedules

__all__ = ["TrainConfig", "PRESETS", "config_for", "Trainer", "plain_loop", "run_threads", "STRETCH_WORK",
           "FEW_LATTICES"]  # fmt: skip

STRETCH_WORK = 1 << 19
"""Lattice-trials of one stretch at most (about a second on two cores), so that a stop asked for
by ``should_stop`` is honoured within about that, whatever the ensemble's size."""

FEW_LATTICES = 16
"""Runs of fewer lattices than this run on one torch thread on the CPU (:func:`run_threads`)."""


def run_threads(config: TrainConfig, threads: int | None = None) -> int | None:
    """The torch CPU threads a run of ``config`` uses: ``threads`` where given; else 1 for a run of
    fewer than :data:`FEW_LATTICES` lattices on the CPU (its tensor operations are small: more
    threads gain nothing, and their waits spin, several times slower while another process keeps a
    core busy); else None (torch's own count)."""
    if threads is not None:
        if not isinstance(threads, int) or isinstance(threads, bool):
            raise TypeError(f"threads must be None (the policy) or an int >= 1; got {type(threads).__name__}")
        if threads < 1:
            raise ValueError(f"threads must be None (the policy) or an int >= 1; got {threads!r}")
        return threads
    return 1 if config.ensemble < FEW_LATTICES and torch.device(config.device).type == "cpu" else None


@contextlib.contextmanager
def _torch_threads(n: int | None):
    """torch's CPU threads set to n inside the block (None: as they are), restored after, whatever
    ends the block."""
    before = torch.get_num_threads()
    if n is None or n == before:
        yield
        return
    torch.set_num_threads(n)
    try:
        yield
    finally:
        torch.set_num_threads(before)


class _MemberAxis:
    """A single lattice (no member axis) as the tasks and the trainer call a learner: members
    together, E = 1 (:class:`~torch_ballistic.tasks.Learner`). Each call drops the member axis of
    its inputs, calls the lattice's own method of the protocol (the same kernels, the same numbers
    as an ensemble of one) and gives the result its member axis back."""

    def __init__(self, lattice: ExtendedKohonenMap) -> None:
        self.lattice = lattice

    n_sites = property(lambda self: self.lattice.n_sites)

    def act(self, theta: torch.Tensor, u: torch.Tensor) -> torch.Tensor:
        return self.lattice.act(theta.select(-2, 0), u.select(-2, 0)).unsqueeze(-2)

    def observe(self, theta, u, tau, v, **par: Any) -> torch.Tensor:
        return self.lattice.observe(theta[0], u[0], tau[0], v[0], **par).reshape(1)

    def hold_torque(self, theta: torch.Tensor) -> torch.Tensor:
        return self.lattice.hold_torque(theta.select(-2, 0)).unsqueeze(-2)

    def observe_hold(self, theta, drift, *, hold_time: float, **par: Any) -> None:
        self.lattice.observe_hold(theta[0], drift[0], hold_time=hold_time, **par)

    def learn_linear_(self, theta, u, P, *, out, **par: Any):
        v, skipped = out
        self.lattice.learn_linear_(theta[:, 0], u[:, 0], P[:, 0], out=(v[:, 0], skipped[:, 0]), **par)
        return v, skipped

    def state_dict(self) -> dict[str, Any]:
        return self.lattice.state_dict()

    def load_state_dict(self, state: dict[str, Any]) -> Any:
        return self.lattice.load_state_dict(state)


def _learner_forms(learner: Any, config: TrainConfig, built: bool) -> tuple[Any, ExtendedKohonenMap | None]:
    """(the learner as the tasks call it, the lattice or None). A lattice the run ``built`` of one
    member becomes a single lattice (no member axis), called through :class:`_MemberAxis`."""
    if not isinstance(learner, ExtendedKohonenMap):
        return learner, None
    members = 1 if learner.ensemble is None else learner.ensemble
    if members != config.ensemble:
        raise ValueError(f"the lattice has {members} member(s) (ensemble={learner.ensemble!r}) but the configuration "
                         f"runs {config.ensemble}")  # fmt: skip
    if built and learner.ensemble == 1:
        learner = learner.member(0)
    return (_MemberAxis(learner) if learner.ensemble is None else learner), learner


@contextlib.contextmanager
def _sigint_deferred():
    """Hold SIGINT back (in the main thread) until the block exits, then deliver it
    to the handler that was installed before (Python's raises KeyboardInterrupt)."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    received: list[tuple[int, Any]] = []
    try:
        old = signal.signal(signal.SIGINT, lambda signum, frame: received.append((signum, frame)))
    except ValueError:  # signals unavailable here (e.g. an embedded interpreter)
        yield
        return
    try:
        yield
    finally:
        signal.signal(signal.SIGINT, old)
        if received:
            if callable(old):
                old(*received[0])
            elif old == signal.SIG_DFL:
                raise KeyboardInterrupt


class Trainer:
    """Runs a configuration: one ensemble of learners on one arm, through the plant's task.

    Args:
        config: the run's :class:`TrainConfig` (copied and validated here).
        arm: the arm (default: the configuration's robot, URDF or the chapter's arm).
        table: the working area (default: the arm's).
        learner: any object with the :class:`~torch_ballistic.tasks.Learner` protocol, of
            ``config.ensemble`` members in the configuration's dtype and device (default: the
            configuration's learner of :data:`~torch_ballistic.learners.LEARNERS`).
        compiled: the lattice's execution of its rule: the compiled kernels (True), the torch
            operations (False) or the kernels where available (None).
        threads: torch's CPU threads while :meth:`run` runs (restored after): None for
            :func:`run_threads`'s policy (1 for fewer than 16 lattices on the CPU), or an int.

    Attributes:
        lattice: the learned :class:`~torch_ballistic.lattice.ExtendedKohonenMap` (None for
            another learner; its site measures and map quality are measured then): a single
            lattice, w (R, n), for a run of one member; an ensemble, w (E, R, n), else.
            ``lattice.member(k)`` is member k as a single lattice, ``lattice.members_view()``
            its buffers with a member axis either way.
        learner: what learns, as the tasks call it (members together, inputs (..., E, n)): the
            lattice itself for an ensemble, a view of it with a member axis for a single lattice,
            or the learner given.
        plant, task: what executes and reads a trial, and the trial's protocol.
        trial: trials done so far.
        history: one dict per evaluation (:meth:`Evaluation.record <.records.Evaluation.record>`).
        timing: seconds spent in start-up, the learning loop, physics, evaluation, logging.
        run_id: a random id of this run, kept by checkpoints (a continued run keeps it).
        draw_ahead, side_by_side: helper threads, where they apply, with the same numbers: the next
            block's physics on a linear plant (:mod:`~torch_ballistic.blocks`), a MuJoCo trial's
            pulse read beside its hold (:mod:`~torch_ballistic.mjpair`); each off where False.
        interruptible: True while the trainer computes something it only keeps once done
            (a block's physics, an evaluation): an exception raised then (e.g. by a signal
            handler) abandons that work and leaves the trainer as it was, ready to
            checkpoint or to run again. ``train.py`` uses it to stop within a second.

    The Trainer installs no signal handlers and changes no global numeric mode (torch's thread
    count only while :meth:`run` runs); :meth:`run` can hold Ctrl-C back until the end of a
    stretch if asked (``defer_sigint=True``), and stops early when its ``should_stop`` says so.
    """

    def __init__(self, config: TrainConfig, arm: Arm | None = None, table: Table | None = None, *,
                 learner: Learner | None = None, compiled: bool | None = None,
                 threads: int | None = None) -> None:  # fmt: skip
        t0 = time.perf_counter()
        self.config = config = dataclasses.replace(config).validate()
        run_threads(config, threads)  # checked here, applied while run() runs
        self.threads = threads
        self.dtype = getattr(torch, config.dtype)
        self.device = torch.device(config.device)
        if arm is None:
            from .robots import arm_and_table

            arm, default_table = arm_and_table(config)
            table = table if table is not None else default_table
        self.arm = arm
        if self.arm.dtype != self.dtype or self.arm.device != self.device:
            raise ValueError(
                f"the arm is {self.arm.dtype} on {self.arm.device} but the configuration asks for "
                f"{config.dtype} on {config.device}; use arm.to(dtype=..., device=...)"
            )
        self.table = table if table is not None else Table()
        check_memory(config, self.arm.n_joints, self.arm.chain.n_frames)  # the arm's own size this time
        self.plant = make_plant(config.plant, self.arm, pulse_duration=config.pulse_duration,
                                hold_time=config.hold_time, sensor_noise=config.sensor_noise)  # fmt: skip
        if config.learn_gravity and self.arm.n_joints != 3:
            raise ValueError(
                f"learn_gravity needs an arm of 3 joints: the tip's drift shows only 3 of the {self.arm.n_joints} "
                "holding-torque components (an arm of more joints is held by its own model compensation on the "
                "simulated plants)"
            )
        self.task = make_task(self.plant, learn_gravity=config.learn_gravity, force_max=config.force_max)
        built = learner is None
        if built:
            learner = make_learner(config.learner, config, self.arm, self.table, self.task, compiled=compiled)
        elif compiled is not None:
            raise ValueError("compiled= chooses the execution of the lattice the Trainer builds; a learner given is "
                             "used as it is (set ExtendedKohonenMap(compiled=...) on it)")  # fmt: skip
        elif not isinstance(learner, Learner):
            raise TypeError(f"learner must have the Learner protocol (act, observe, hold_torque, observe_hold, "
                            f"state_dict, load_state_dict); got {type(learner).__name__}")  # fmt: skip
        self.learner, self.lattice = _learner_forms(learner, config, built)
        self.learner_given = not built  # a learner object of the caller's (not the configuration's)
        self.contact = isinstance(self.task, Compliant)  # the compliant-motion task: forces, B_r ≈ Jᵀ
        if self.lattice is None and self.contact:
            raise ValueError("the compliant task measures a lattice (its B_r); another learner needs a ballistic plant")
        # the main measure's history key: the lattice's own, every other learner's on the table
        self.error_key = self.task.error_key if self.lattice is not None else "table_velocity_error"
        # trials in fused stretches: v = P τ, noiseless, and a learner that runs such stretches
        # (the map's stretch acts with the winner's readout and learns by the chapter's rule alone)
        self.linear = (self.task.fused_on(self.plant) and callable(getattr(self.learner, "learn_linear_", None))
                       and (self.lattice is None or (self.lattice.readout, self.lattice.readout_learning)
                            == ("winner", "winner")))  # fmt: skip
        self.stream = TrialStream(config.member_seeds(), self.table, config.block, self.dtype,
                                  noise=config.sensor_noise > 0)  # fmt: skip
        self.schedules = schedules(config)
        self.run_id = uuid.uuid4().hex
        self.trial = 0
        self.history: list[dict[str, Any]] = []
        self.timing = Timing()
        E = config.ensemble
        self._block = Block(start=0, stream_state=self.stream.state())
        self._stats = Statistics(
            skipped=torch.zeros(E, dtype=torch.long, device=self.device),
            since_eval=torch.zeros(E, dtype=self.dtype, device=self.device),
        )
        self.saturating = getattr(self.plant, "effort", None) is not None  # commands clipped to effort limits
        if self.saturating:
            self._stats.since_saturated = torch.zeros(E, dtype=self.dtype, device=self.device)
        self._pending_eval = False  # an evaluation is due at this trial
        self._redraw = False  # the block was loaded in its middle (load_state_dict): drawn again when the run goes on
        self.interruptible = False  # True while the trainer's work may be abandoned by an exception, unchanged
        self.diverged = torch.zeros(E, dtype=torch.bool, device=self.device)  # members whose lattice blew up
        self._any_diverged = False
        self._points: dict[str, torch.Tensor] = {}  # fixed evaluation sets, made when first needed
        self._log = None  # the TensorBoardLogger of run(logdir=...), until closed
        self.draw_ahead = self.side_by_side = True  # helper threads, where they apply (blocks.py, mjpair.py)
        self._ahead: blocks.Ahead | None = None  # the block being drawn ahead
        self.timing.startup = time.perf_counter() - t0

    @property
    def skipped(self) -> torch.Tensor:
        """(E,) trials skipped so far by the ‖v‖² ≤ 1e-12 rule (counted up to the last stretch)."""
        return self._stats.skipped

    # -- blocks of physics
    def _physics_block(self, start: int) -> None:
        """Draw the block of trials that starts at ``start`` and evaluate its physics.

        Nothing changes if this fails (the stream is rewound).
        """
        t0 = time.perf_counter()
        state = self.stream.state()
        ahead, self._ahead = self._ahead, None
        try:
            self.interruptible = True
            try:
                data = blocks.next_block(self, start, state, ahead)  # (drawn ahead where it was)
            finally:
                self.interruptible = False
        except BaseException:
            self.stream.set_state(state)
            raise
        if "c" in data and self.linear:  # v = P τ + c: no fused stretch, the trials one by one
            self.linear = False
        self._block = Block(start=start, stream_state=state, data=data)
        self._stats.counted_until = max(start, self.trial)
        self._ahead = blocks.draw_ahead(self, start + self.config.block)
        self.timing.physics += time.perf_counter() - t0

    def _in_block(self, trial: int) -> bool:
        return self._block.data is not None and self._block.start <= trial < self._block.start + self.config.block

    def _tally(self) -> None:
        """Count the block's trials [counted_until, trial) into the training statistics."""
        st, b = self._stats, self._block
        if b.data is None or self.trial <= st.counted_until:
            return
        k0, k1 = st.counted_until - b.start, self.trial - b.start
        scale = 1.0 / self.task.target_scale  # ‖f − f_d‖ / F_max on the compliant task
        errors = (b.data["v"][k0:k1] - b.data["u"][k0:k1]).norm(dim=-1) * scale  # (k, E)
        # added trial after trial (a sequential scan), so that the sum does not depend on where a
        # checkpoint split the block: a resumed run's statistics equal the uninterrupted run's
        st.since_eval = torch.cat([st.since_eval[None], errors]).cumsum(0)[-1]
        st.since_count += k1 - k0
        st.skipped += (b.data["skipped"][k0:k1] & ~self.diverged).sum(0)  # a frozen member's trials are no skips
        st.counted_until = self.trial

    def evaluate(self) -> Evaluation:
        """Measure the learner now (:func:`~torch_ballistic.evaluation.measure`).

        Changes nothing but the divergence flags, so :attr:`interruptible` is True meanwhile.
        """
        from .evaluation import measure

        self.interruptible = True
        t0 = time.perf_counter()
        try:
            return measure(self)
        finally:
            self.interruptible = False
            self.timing.evaluation += time.perf_counter() - t0

    def _next_evaluation(self, trial: int) -> int:
        """The first evaluation trial after ``trial``: every ``eval_every``, the
        ``figures_at`` trials and the last."""
        cfg = self.config
        nxt = (trial // cfg.eval_every + 1) * cfg.eval_every
        extra = [t for t in (*cfg.figures_at, cfg.trials) if t > trial]
        return min([nxt, *extra])

    def _is_evaluation(self, trial: int) -> bool:
        cfg = self.config
        return trial % cfg.eval_every == 0 or trial == cfg.trials or trial in cfg.figures_at

    def run(
        self,
        until: int | None = None,
        callback: Callable[[Trainer, Evaluation], None] | None = None,
        progress: Any = None,
        *,
        logdir: str | os.PathLike | None = None,
        should_stop: Callable[[], bool] | None = None,
        defer_sigint: bool = False,
    ) -> Trainer:
        """Learn until trial ``until`` (default: the end), evaluating at trial 0,
        every ``eval_every`` trials, at the ``figures_at`` trials and at the end, and
        calling ``callback`` with each evaluation; on :attr:`threads` torch threads.

        Args:
            until: the trial count to stop at.
            callback: called with (trainer, evaluation) after each evaluation.
            progress: an object with ``update(n)`` (e.g. a tqdm bar) or None.
            logdir: a folder to log the run to TensorBoard in, as ``train.py`` logs into its run
                folder (the same tags and figures, docs/science.md §5): the trainer opens a
                :class:`~torch_ballistic.dashboard.TensorBoardLogger` there and keeps it, so
                later calls (``run(until=...)`` in steps, with this ``logdir`` or none) log to
                it, until the run reaches its last trial or :meth:`close` is called (which
                writes the final hparams and curves). A trainer that ran already continues the
                logs (TensorBoard drops the events after its trial). Another folder while one
                is open is refused; a finished run opens none. ``callback`` is called too, after
                the logger. For the logger's other options (``png_dir``, ``figure_members``)
                give ``TensorBoardLogger(logdir, trainer, ...)`` as ``callback`` and call its
                ``close(trainer)`` at the end.
            should_stop: asked before every stretch of trials (at most one block, one
                evaluation interval); ``True`` returns early, the state consistent at
                whatever trial was reached (a checkpoint then resumes exactly).
            defer_sigint: hold Ctrl-C (SIGINT) back until the current stretch is done
                (in the main thread; the previous handler is restored after each
                stretch). Off by default: a library installs no signal handlers unless
                asked. Without it a KeyboardInterrupt may arrive anywhere.

        Any exception raised by the trainer's own work leaves it consistent and
        ``run`` can be called again (torch's thread count is restored either way).
        """
        cfg = self.config
        if until is None:
            until = cfg.trials
        if not isinstance(until, int) or isinstance(until, bool) or until < 0:
            raise ValueError(f"until must be an int >= 0 (a trial count), got {until!r}")
        until = min(until, cfg.trials)
        hold = _sigint_deferred if defer_sigint else contextlib.nullcontext
        log = _open_log(self, logdir)
        callback = _callbacks(self, log, callback)
        with _torch_threads(run_threads(cfg, self.threads)):
            if self.trial == 0 and not self.history:
                self._pending_eval = True
            if self._pending_eval:
                self._evaluate_pending(callback, hold)
            while self.trial < until and not (should_stop is not None and should_stop()):
                with hold():
                    if self._redraw:
                        _redraw_block(self)
                    elif not self._in_block(self.trial):
                        self._tally()
                        self._physics_block(self.trial)
                    stop = min(until, self._block.start + cfg.block, self._next_evaluation(self.trial),
                               self.trial + max(1, STRETCH_WORK // cfg.ensemble))  # fmt: skip
                    self._stretch(stop, progress)
                    if self._is_evaluation(self.trial):
                        self._tally()
                        self._pending_eval = True
                if self._pending_eval:
                    self._evaluate_pending(callback, hold)
            if log is not None and self._log is log and self.trial == cfg.trials and not self._pending_eval:
                self.close()
        return self

    # -- logging to TensorBoard (run(logdir=...))
    @property
    def logdir(self) -> str | None:
        """The folder the trainer logs to (``run(logdir=...)``) until :meth:`close`, else None."""
        return None if self._log is None else self._log.logdir

    def close(self) -> None:
        """Close the logger of ``run(logdir=...)``: the final hparams (of a finished run) and the
        ensemble's curves are written, the event files flushed and closed. Does nothing without
        one; the trainer can go on (a later ``run(logdir=...)`` opens a new logger)."""
        log, self._log = self._log, None
        if log is not None:
            t0 = time.perf_counter()
            try:
                with _torch_threads(run_threads(self.config, self.threads)):
                    log.close(self)
            finally:
                self.timing.logging += time.perf_counter() - t0

    def __enter__(self) -> Trainer:
        return self

    def __exit__(self, *exc: Any) -> None:
        self.close()

    def _stretch(self, stop: int, progress: Any) -> None:
        """Trials [trial, stop) of the current block, then the bookkeeping."""
        b, start = self._block.data, self.trial
        t0 = time.perf_counter()
        done = 0
        try:
            if self.linear:
                k0, k1 = start - self._block.start, stop - self._block.start
                par = self._frozen(
                    {
                        name: sched.values(start, stop, device=self.device).reshape(stop - start, -1)
                        for name, sched in self.schedules.items()
                    }
                )  # (trials, 1 or E) per schedule
                v = b["v"][k0:k1]
                v.fill_(float("nan"))  # trials not run stay NaN: what an exception left is counted below
                try:
                    self.learner.learn_linear_(
                        b["theta"][k0:k1],
                        b["u"][k0:k1],
                        b["P"][k0:k1],
                        **par,
                        validate=False,  # the block's physics and the schedules were checked
                        out=(v, b["skipped"][k0:k1]),
                    )
                except BaseException:
                    # e.g. Ctrl-C right after the (uninterruptible) kernel returned: the trials
                    # whose v was written ran; trials run in order, so count the leading ones
                    ran = torch.isfinite(v).all(-1).all(-1)  # (trials,)
                    done = int(ran.to(torch.int64).cumprod(0).sum())
                    raise
                done = stop - start
            else:  # one trial after another: through the task, or fused (trialloop)
                ran = [0]
                try:
                    trialloop.run_trials(self, start, stop, ran)
                finally:
                    done = ran[0]
        finally:
            self.trial = start + done
            self.timing.loop += time.perf_counter() - t0
            if progress is not None:
                progress.update(done)

    def _evaluate_pending(self, callback, hold=contextlib.nullcontext) -> None:
        """The evaluation due at this trial; if it fails it stays due (for the next ``run``)."""
        ev = self.evaluate()
        with hold():  # record it and reset the statistics together
            st = self._stats
            first = self.trial == 0 and not self.history
            ev.train_velocity_error = None if first else st.since_eval / max(st.since_count, 1)
            if ev.train_velocity_error is not None and self._any_diverged:
                ev.train_velocity_error = ev.train_velocity_error.masked_fill(self.diverged, float("nan"))
            if self.saturating:
                ev.saturated = None if first else st.since_saturated / max(st.since_count, 1)
                st.since_saturated = torch.zeros_like(st.since_saturated)
            st.since_eval, st.since_count = torch.zeros_like(st.since_eval), 0
            self.history.append(ev.record())
            self._pending_eval = False
        if callback is not None:
            t0 = time.perf_counter()
            callback(self, ev)
            self.timing.logging += time.perf_counter() - t0

    def _guard(self, x: torch.Tensor) -> torch.Tensor:
        """x (E, k) with the rows of diverged members set to 0; a member whose row is not
        finite, or beyond :data:`~torch_ballistic.records.DIVERGED` in size, has diverged from
        now on (its learner is frozen: :meth:`_frozen`)."""
        if not self._any_diverged:  # the common case, checked cheaply
            if x.device.type == "cpu":
                ok = bool(np.abs(x.detach().numpy()).max(initial=0.0) < DIVERGED)  # NaN propagates: not ok
            else:
                ok = bool((x.abs() < DIVERGED).all())
            if ok:
                return x
        self._mark_diverged(~(x.abs() < DIVERGED).all(-1))  # NaN compares False: caught too
        return x.masked_fill(self.diverged[:, None], 0.0) if self._any_diverged else x

    def _mark_diverged(self, bad: torch.Tensor) -> None:
        self.diverged |= bad
        self._any_diverged = bool(self.diverged.any())

    def _frozen(self, par: dict[str, Any]) -> dict[str, Any]:
        """Parameters with ε, ε′, σ, σ′ = 0 for diverged members: w, A and g then stay as they
        are (h = h′ = δ_rs, A* = A_s, g* = g_s). ``par``: a trial's numbers or (E,) tensors, or a
        stretch's (trials, 1 or E) tensors; the result is (E,) or (trials, E) float64."""
        if not self._any_diverged:
            return par
        keep = (~self.diverged).to(torch.float64)
        return {name: torch.as_tensor(x, dtype=torch.float64, device=self.device) * keep for name, x in par.items()}

    # -- checkpoints
    def state_dict(self) -> dict[str, Any]:
        """Everything needed to continue the run exactly: configuration, arm and table, the
        learner's state, random stream, statistics, history and the run id."""
        from .state_checks import trainer_state

        self._tally()
        return trainer_state(self)

    def load_state_dict(self, state: dict[str, Any]) -> None:
        """Continue from :meth:`state_dict`; refuses a state of another configuration,
        arm or table, or one that is incomplete. Nothing changes if it refuses."""
        from .state_checks import restore_trainer_state

        restore_trainer_state(self, state)


def _redraw_block(tr: Trainer) -> None:
    """The block of a state loaded in its middle, drawn again from the stream state at its start
    (when the run goes on: loading computes no physics); nothing changes if this fails."""
    now = tr.stream.state()
    tr.stream.set_state(tr._block.stream_state)
    try:
        tr._physics_block(tr._block.start)
    except BaseException:
        tr.stream.set_state(now)
        raise
    tr._redraw = False


def _open_log(tr: Trainer, logdir: str | os.PathLike | None):
    """The trainer's logger for ``logdir``: the open one, or a new one (None: none)."""
    if logdir is None:
        return tr._log
    if not isinstance(logdir, (str, os.PathLike)) or not os.fspath(logdir).strip():
        raise (ValueError if isinstance(logdir, str) else TypeError)(
            f"logdir must be the path of a folder (a str or os.PathLike); got {logdir!r}")  # fmt: skip
    path = os.fspath(logdir)
    if tr._log is not None:
        if os.path.abspath(path) != os.path.abspath(tr._log.logdir):
            raise ValueError(f"logdir: this trainer logs to {tr._log.logdir!r} until its run ends or "
                             f"trainer.close(); got {path!r}")  # fmt: skip
        return tr._log
    if tr.trial >= tr.config.trials and not tr._pending_eval:
        return None  # a finished run: nothing left to log
    from .dashboard import TensorBoardLogger

    tr._log = TensorBoardLogger(path, tr, purge_step=tr.trial + 1 if tr.history else None)
    return tr._log


def _callbacks(trainer: Trainer, log: Any, callback: Callable | None) -> Callable | None:
    """A run's callback: the trainer's logger (or None), then the caller's ``callback`` (or None)."""
    if log is None:
        return callback

    def both(tr: Trainer, ev: Evaluation) -> None:
        try:
            log(tr, ev)
        except OSError:  # a failed write: the logger writes nothing more, the trainer lets it go
            trainer._log = None
            raise
        if callback is not None:
            callback(tr, ev)

    return both


# ------------------------------------------------------------ the plain loop


def plain_loop(
    config: TrainConfig,
    until: int | None = None,
    arm: Arm | None = None,
    table: Table | None = None,
    *,
    compiled: bool | None = None,
):
    """The reference: the run done the obvious way, one trial at a time.

    Per trial: θ by inverse kinematics of the trial's point, the schedules evaluated at t,
    and the task's :meth:`~torch_ballistic.tasks.Task.trial` on the plant itself (its
    readings computed for this trial alone). Same seeds, trial stream, learner and sensor
    noise as :class:`Trainer`; no blocks, no precomputed physics, no fused stretches, no
    divergence guard. Returns the learner: the lattice, a single one for a run of one member.
    """
    config = config.validate()
    dtype = getattr(torch, config.dtype)
    arm = arm if arm is not None else Arm.default(dtype=dtype, device=config.device)
    table = table if table is not None else Table()
    plant = make_plant(config.plant, arm, pulse_duration=config.pulse_duration, hold_time=config.hold_time,
                       sensor_noise=config.sensor_noise)  # fmt: skip
    task = make_task(plant, learn_gravity=config.learn_gravity, force_max=config.force_max)
    learner, lattice = _learner_forms(make_learner(config.learner, config, arm, table, task, compiled=compiled),
                                      config, built=True)  # fmt: skip
    stream = TrialStream(config.member_seeds(), table, config.block, dtype, noise=config.sensor_noise > 0)
    sched = schedules(config)
    until = config.trials if until is None else min(until, config.trials)
    pts = u = noise = None
    for t in range(until):
        if t % config.block == 0:
            pts, u, noise = stream.next_block()
            u = task.targets(u)
        k = t % config.block
        theta = arm.inverse_kinematics(pts[:, k])  # (E, n)
        par = {name: s(t) if not isinstance(s(t), torch.Tensor) else s(t).to(dtype) for name, s in sched.items()}
        task.trial(learner, plant, theta, u[:, k], par, None if noise is None else noise[:, k])
    return learner if lattice is None else lattice
