"""Training: trial movements on the table, learning (13.4)–(13.7), evaluation.

The loop reads like the chapter's algorithm (docs/science.md):

1. sample trials on the table (a point → θ by IK, a desired velocity u);
2. find the winner s, send τ = A_s u (13.4) to the arm and observe v;
3. update the lattice (13.5)–(13.7);
4. every ``eval_every`` trials, measure ⟨‖v − u‖⟩ and the site errors.

The arm's physics at a trial's configuration does not depend on the lattice,
so it is evaluated for a whole block of future trials in one batched call
(θ and the pulse-response matrix P(θ) = J M⁻¹, so that v = P τ); the lattice
then runs the trials of a stretch in one call,
:meth:`~torch_ballistic.lattice.ExtendedKohonenMap.learn_` (compiled on the
CPU). The Trainer never touches the lattice's buffers itself.
:func:`plain_loop` is the same algorithm done the obvious way (per-trial
physics, ``forward`` and ``update_``) and serves as reference and baseline.

Logging hooks in from the side: :meth:`Trainer.run` takes a ``callback`` that
sees each evaluation; :class:`torch_ballistic.dashboard.TensorBoardLogger` turns
that into TensorBoard.

The trial stream is drawn in blocks of ``block`` trials, so ``block`` is part of
the run's definition: another block size draws other (equally distributed)
random trials.
"""

from __future__ import annotations

import contextlib
import dataclasses
import signal
import threading
import time
import uuid
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any, ClassVar

import numpy as np
import torch

from .arm import Arm, Table
from .chain import read_urdf
from .checkpoints import load_checkpoint, save_checkpoint, write_json_atomic
from .config import PRESETS, TrainConfig, check_memory, config_for
from .lattice import ExtendedKohonenMap
from .metrics import ARM_BATCH
from .plants import make_plant
from .schedules import ExponentialSchedule

__all__ = [
    "TrainConfig",  # re-exported from .config
    "PRESETS",
    "config_for",
    "TrialStream",
    "Trainer",
    "plain_loop",
    "save_checkpoint",
    "load_checkpoint",
]

STRETCH_WORK = 1 << 19
"""Lattice-trials of one stretch at most (about a second on two cores), so that a stop asked for
by ``should_stop`` is honoured within about that, whatever the ensemble's size."""

DIVERGED = 1e10
"""A member whose lattice or readings reach this size (or are not finite) has diverged: it is
frozen and its measures are NaN from then on."""

# ----------------------------------------------------------------- the trials


class TrialStream:
    """The random trial movements of each member, reproducible and resumable.

    Member k draws from its own generator, seeded with its seed, in blocks of
    ``block`` trials: the block's table points (block × 2 uniforms), then the
    directions of u (block × 3 normals), then the lengths |u| (block uniforms
    in [0, 1]), then, with ``noise``, the sensor noise of the block's two
    readings (block × 2 × 3 normals: the pulse's, then the hold's).  The stream
    is the same whatever else the loop does, so the fast path and
    :func:`plain_loop` see identical trials.
    """

    def __init__(self, seeds: Sequence[int], table: Table, block: int, dtype: torch.dtype,
                 noise: bool = False) -> None:  # fmt: skip
        self.table = table
        self.block = block
        self.dtype = dtype
        self.noise = noise
        self.generators = [torch.Generator().manual_seed(int(s) + 1_000_003) for s in seeds]

    def state(self) -> list[torch.Tensor]:
        return [g.get_state() for g in self.generators]

    def set_state(self, states: Sequence[torch.Tensor]) -> None:
        for g, s in zip(self.generators, states, strict=True):
            g.set_state(s)

    def next_block(self) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor | None]:
        """Returns points (E, block, 3) on the table, u (E, block, 3) and the noise
        (E, block, 2, 3) (None without ``noise``)."""
        pts, us, noise = [], [], []
        for g in self.generators:
            p = self.table.sample(self.block, generator=g, dtype=self.dtype)
            d = torch.randn(self.block, 3, generator=g, dtype=self.dtype)
            n = torch.rand(self.block, generator=g, dtype=self.dtype)
            pts.append(p)
            us.append(d / d.norm(dim=-1, keepdim=True) * n[:, None])
            if self.noise:
                noise.append(torch.randn(self.block, 2, 3, generator=g, dtype=self.dtype))
        return torch.stack(pts), torch.stack(us), torch.stack(noise) if noise else None


def initial_generators(seeds: Sequence[int]) -> list[torch.Generator]:
    """The generators that draw each member's initial state (13.8)."""
    return [torch.Generator().manual_seed(int(s)) for s in seeds]


def schedules(config: TrainConfig) -> dict[str, ExponentialSchedule]:
    """The run's four schedules x_i (x_f/x_i)^(t/t_max): eps, eps_out, sigma, sigma_out; per
    member (of shape (E,)) where a sweep makes the members' ends differ, else python numbers."""
    return {
        name: ExponentialSchedule(
            member_parameter(config, f"{name}_i"), member_parameter(config, f"{name}_f"), config.trials
        )  # fmt: skip
        for name in ("eps", "eps_out", "sigma", "sigma_out")
    }


def member_parameter(config: TrainConfig, field: str) -> float | torch.Tensor:
    """A sweepable field's value: a python number if every member has it, else (E,) float64."""
    values = config.member_values(field)
    return values[0] if all(v == values[0] for v in values) else torch.tensor(values, dtype=torch.float64)


# ---------------------------------------------------------------- the trainer


@dataclass
class Evaluation:
    """What :class:`Trainer` measures every ``eval_every`` trials (per member)."""

    trial: int
    velocity_error: torch.Tensor | None  # (E,) ⟨‖v − u‖⟩ over sites and unit directions (None: compliant task)
    site_errors: torch.Tensor  # (E, R) e_r (compliant task: ‖B_r − Jᵀ(w_r)‖_F)
    train_velocity_error: torch.Tensor | None  # (E,) mean ‖v − u‖ (‖f − f_d‖ / F_max) of the trials since the last one
    skipped: torch.Tensor  # (E,) trials skipped so far by the ‖v‖² rule
    schedule: dict[str, torch.Tensor]  # eps, eps_out, sigma, sigma_out (E,) at this trial
    quantization_error: torch.Tensor | None = None  # (E,) ⟨‖θ − w_s‖⟩ [rad] (every map_every trials)
    topographic_error: torch.Tensor | None = None  # (E,) fraction of points whose two best sites are apart
    # on a simulated plant, every plant_every trials (docs/science.md §7):
    gravity_error: torch.Tensor | None = None  # (E,) ⟨‖g_r − g(w_r)‖⟩ [N·m]
    drift: torch.Tensor | None = None  # (E,) ⟨‖v_h‖⟩ holding g_r at w_r [m/s]
    plant_velocity_error: torch.Tensor | None = None  # (E,) ⟨‖v − u‖⟩ with v from the plant
    # on the contact plant (docs/science.md §8), every evaluation:
    force_error: torch.Tensor | None = None  # (E,) ⟨‖f − f_d‖⟩ / F_max
    zero_force_error: torch.Tensor | None = None  # (E,) ⟨‖f₀‖⟩ [N] holding g_r
    path_forces: torch.Tensor | None = None  # (E, P, 3) forces along the compliant path [N] (figure trials)
    saturated: torch.Tensor | None = None  # (E,) fraction of the trials since the last one whose command hit an
    # effort limit (a simulated plant on an arm whose URDF gives limits; else None)

    MEASURES: ClassVar[tuple[str, ...]] = (
        "velocity_error", "force_error", "zero_force_error", "quantization_error", "topographic_error",
        "gravity_error", "drift", "plant_velocity_error",
    )  # fmt: skip
    """The (E,) measures, each None where it was not taken."""


@dataclass
class Timing:
    startup: float = 0.0
    loop: float = 0.0
    physics: float = 0.0
    evaluation: float = 0.0  # includes plant_evaluation
    plant_evaluation: float = 0.0
    logging: float = 0.0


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


def _arm_spec(arm: Arm) -> dict[str, Any]:
    return {
        "urdf": arm.urdf,
        "end_link": arm.end_link,
        "root_link": arm.root_link,
        "lock": dict(arm.lock),
        "home": None if arm.home is None else [float(x) for x in arm.home.tolist()],
        "gravity": [float(g) for g in arm.gravity.tolist()],
        "analytic_ik": arm._ik is not None,
    }


def _table_spec(table: Table) -> dict[str, Any]:
    return {"x": list(table.x), "y": list(table.y), "z": float(table.z)}


@dataclass
class _Block:
    """The current block of physics: trials [start, start + len) of the stream."""

    start: int  # first trial of the block
    stream_state: list[torch.Tensor]  # the trial stream's state before the block was drawn
    data: dict[str, torch.Tensor] | None = None  # theta, u, P (linear plant), noise, v, skipped; trial-first


@dataclass
class _Statistics:
    """Training statistics: the block's trials [counted_until, trial) are not yet counted."""

    skipped: torch.Tensor  # (E,) trials with ‖v‖² ≤ 1e-12 so far
    since_eval: torch.Tensor  # (E,) Σ ‖v − u‖ since the last evaluation
    since_count: int = 0  # … over this many trials
    counted_until: int = 0
    since_saturated: torch.Tensor | None = None  # (E,) trials since the last evaluation whose command saturated


class Trainer:
    """Runs a configuration: one ensemble of lattices learning on one arm.

    Args:
        config: the run's :class:`TrainConfig` (copied and validated here).
        arm: the arm (default: :meth:`Arm.default` in the config's dtype and device).
        table: the working area (default: :class:`Table`).

    Attributes:
        lattice: the :class:`~torch_ballistic.lattice.ExtendedKohonenMap` being trained.
        trial: trials done so far.
        plant: the plant that executes the trials (:mod:`torch_ballistic.plants`).
        history: one dict per evaluation (trial, velocity_error, site_error_mean,
            site_error_max, train_velocity_error, skipped, the map and plant
            measures where taken; lists over members).
        timing: seconds spent in start-up, the learning loop, physics, evaluation, logging.
        run_id: a random id of this run, kept by checkpoints (a continued run keeps it).
        interruptible: True while the trainer computes something it only keeps once done
            (a block's physics, an evaluation): an exception raised then (e.g. by a signal
            handler) abandons that work and leaves the trainer as it was, ready to
            checkpoint or to run again. ``train.py`` uses it to stop within a second.

    The Trainer installs no signal handlers and changes no global numeric mode;
    :meth:`run` can hold Ctrl-C back until the end of a stretch if asked
    (``defer_sigint=True``), and stops early when its ``should_stop`` says so.
    """

    STATE_KEYS = ("config", "arm", "table", "trial", "lattice", "block_start", "stream_at_block_start",
                  "stream_now", "skipped", "since_eval", "since_count", "pending_eval", "history")  # fmt: skip
    """The keys of :meth:`state_dict` that :meth:`load_state_dict` needs."""

    def __init__(self, config: TrainConfig, arm: Arm | None = None, table: Table | None = None, *,
                 compiled: bool | None = None) -> None:  # fmt: skip
        t0 = time.perf_counter()
        self.compiled = compiled
        self.config = dataclasses.replace(config).validate()
        config = self.config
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
        self.linear = config.plant == "impulse" and config.sensor_noise == 0  # v = P τ: trials in compiled stretches
        self.contact = config.plant == "contact"  # the compliant-motion task: B_r ≈ Jᵀ, forces
        self.error_key = "force_error" if self.contact else "velocity_error"  # the main measure's history key
        E = config.ensemble
        self.lattice = ExtendedKohonenMap(
            config.shape, self.arm.n_joints, self.arm.n_joints, ensemble=E, dtype=self.dtype, device=self.device
        )
        self.lattice.initialize_(
            self.arm,
            self.table,
            alpha=member_parameter(config, "alpha"),
            generator=initial_generators(config.member_seeds()),
            matrix=(lambda th: self.arm.jacobian(th).mT) if self.contact else None,  # B_r ≈ Jᵀ (§8)
        )
        self.stream = TrialStream(config.member_seeds(), self.table, config.block, self.dtype,
                                  noise=config.sensor_noise > 0)  # fmt: skip
        self.schedules = schedules(config)
        self.run_id = uuid.uuid4().hex
        self.trial = 0
        self.history: list[dict[str, Any]] = []
        self.timing = Timing()
        self._block = _Block(start=0, stream_state=self.stream.state())
        self._stats = _Statistics(
            skipped=torch.zeros(E, dtype=torch.long, device=self.device),
            since_eval=torch.zeros(E, dtype=self.dtype, device=self.device),
        )
        self.saturating = getattr(self.plant, "effort", None) is not None  # commands clipped to effort limits
        if self.saturating:
            self._stats.since_saturated = torch.zeros(E, dtype=self.dtype, device=self.device)
        self._pending_eval = False  # an evaluation is due at this trial
        self.interruptible = False  # True while the trainer's work may be abandoned by an exception, unchanged
        self.diverged = torch.zeros(E, dtype=torch.bool, device=self.device)  # members whose lattice blew up
        self._any_diverged = False
        self._map_points: torch.Tensor | None = None  # the map-quality evaluation set, made when first needed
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
        try:
            self.interruptible = True
            try:
                data = self._compute_block()
            finally:
                self.interruptible = False
        except BaseException:
            self.stream.set_state(state)
            raise
        self._block = _Block(start=start, stream_state=state, data=data)
        self._stats.counted_until = max(start, self.trial)
        self.timing.physics += time.perf_counter() - t0

    def _compute_block(self) -> dict[str, torch.Tensor]:
        pts, u, noise = self.stream.next_block()  # (E, N, 3) each; (E, N, 2, 3) or None
        E, N = pts.shape[:2]
        pts, u = pts.to(self.device), u.to(self.device)
        n = self.arm.n_joints
        theta = torch.empty(N, E, n, dtype=self.dtype, device=self.device)
        P = torch.empty(N, E, 3, n, dtype=self.dtype, device=self.device) if self.linear else None
        Q = torch.empty(N, E, 3, 3, dtype=self.dtype, device=self.device) if self.contact else None
        c = torch.empty(N, E, 3, dtype=self.dtype, device=self.device) if self.contact else None
        group = max(1, ARM_BATCH // N)  # members per batched call, bounding memory
        for e0 in range(0, E, group):
            e1 = min(E, e0 + group)
            th = self.arm.inverse_kinematics(pts[e0:e1].reshape(-1, 3))  # ((e1-e0) N, n)
            theta[:, e0:e1] = th.reshape(e1 - e0, N, n).transpose(0, 1)
            if P is not None:
                P[:, e0:e1] = self.arm.pulse_matrix(th).reshape(e1 - e0, N, 3, n).transpose(0, 1)
            if Q is not None:
                Q_g, c_g = self.plant.affine(th)
                Q[:, e0:e1] = Q_g.reshape(e1 - e0, N, 3, 3).transpose(0, 1)
                c[:, e0:e1] = c_g.reshape(e1 - e0, N, 3).transpose(0, 1)
        if self.contact:
            u = u * self.config.force_max  # desired forces f_d, magnitudes uniform in [0, F_max]
        data = {"theta": theta, "u": u.transpose(0, 1).contiguous()}
        if Q is not None:
            data["Q"], data["c"] = Q, c  # the contact plant's f = Q τ − c at each trial's θ
        if P is not None:
            data["P"] = P  # (N, E, 3, n) J M⁻¹ at each trial's θ
        if noise is not None:
            data["noise"] = noise.transpose(0, 1).contiguous().to(self.device)  # (N, E, 2, 3)
        data["v"] = torch.zeros(N, E, 3, dtype=self.dtype, device=self.device)
        data["skipped"] = torch.zeros(N, E, dtype=torch.bool, device=self.device)
        return data

    def _in_block(self, trial: int) -> bool:
        return self._block.data is not None and self._block.start <= trial < self._block.start + self.config.block

    def _tally(self) -> None:
        """Count the block's trials [counted_until, trial) into the training statistics."""
        st, b = self._stats, self._block
        if b.data is None or self.trial <= st.counted_until:
            return
        k0, k1 = st.counted_until - b.start, self.trial - b.start
        scale = 1.0 / self.config.force_max if self.contact else 1.0
        errors = (b.data["v"][k0:k1] - b.data["u"][k0:k1]).norm(dim=-1) * scale  # (k, E)
        # added trial after trial (a sequential scan), so that the sum does not depend on where a
        # checkpoint split the block: a resumed run's statistics equal the uninterrupted run's
        st.since_eval = torch.cat([st.since_eval[None], errors]).cumsum(0)[-1]
        st.since_count += k1 - k0
        st.skipped += (b.data["skipped"][k0:k1] & ~self.diverged).sum(0)  # a frozen member's trials are no skips
        st.counted_until = self.trial

    def evaluate(self) -> Evaluation:
        """Measure the lattice now: velocity error and site errors (one physics pass).

        Changes nothing but the divergence flags, so :attr:`interruptible` is True meanwhile.
        """
        self.interruptible = True
        try:
            return self._evaluate()
        finally:
            self.interruptible = False

    def _evaluate(self) -> Evaluation:
        from .metrics import impulse_matrices, map_quality, site_errors, velocity_error

        t0 = time.perf_counter()
        lat = self.lattice
        t = min(self.trial, self.config.trials - 1)
        E = self.config.ensemble
        w, A = lat.members_view()
        sane = [(x.abs() < DIVERGED).flatten(1).all(1) for x in (w, A, lat._gE)]  # NaN compares False
        self._mark_diverged(~(sane[0] & sane[1] & sane[2]))  # e.g. ε′ too large for the plant
        if self.contact:
            from .metrics import contact_measures

            force, zero, targets = contact_measures(lat, self.plant, n_directions=self.config.n_directions,
                                                    force_max=self.config.force_max)  # fmt: skip
            vel, errors = None, site_errors(lat, self.arm, impulse=targets)
        else:
            impulse = impulse_matrices(lat, self.arm)  # (E, R, 3, 3) A(w_r): one physics pass for both measures
            vel = velocity_error(lat, self.arm, n_directions=self.config.n_directions, impulse=impulse)
            errors = site_errors(lat, self.arm, impulse=impulse)
        ev = Evaluation(
            trial=self.trial,
            velocity_error=vel,
            site_errors=errors,
            train_velocity_error=None,
            skipped=self._stats.skipped.clone(),
            schedule={
                name: torch.as_tensor(sched(t), dtype=torch.float64).expand(E) for name, sched in self.schedules.items()
            },
        )
        cfg = self.config
        if self.contact:
            from .metrics import gravity_error

            ev.force_error, ev.zero_force_error = force, zero
            ev.gravity_error = gravity_error(lat, self.arm)
            if self.trial in cfg.figures_at or self.trial == cfg.trials:
                from .metrics import compliant_path_forces

                ev.path_forces = compliant_path_forces(lat, self.plant, self.table)
        if self.trial % cfg.map_every == 0 or self.trial in cfg.figures_at or self.trial == cfg.trials:
            if self._map_points is None:
                from .metrics import map_points

                self._map_points = map_points(self.arm, self.table)  # the fixed evaluation set (4 096 points)
            ev.quantization_error, ev.topographic_error = map_quality(lat, self._map_points)
        if cfg.plant in ("pulse", "mujoco") and (self.trial % cfg.plant_every == 0 or self.trial == cfg.trials):
            from .metrics import plant_measures

            t1 = time.perf_counter()
            ev.gravity_error, ev.drift, ev.plant_velocity_error = plant_measures(
                lat, self.arm, self.plant, n_directions=cfg.plant_directions
            )
            self.timing.plant_evaluation += time.perf_counter() - t1
        if self._any_diverged:  # a frozen member's measures say nothing: NaN
            d, nan = self.diverged, float("nan")
            for name in Evaluation.MEASURES:
                x = getattr(ev, name)
                if x is not None:
                    setattr(ev, name, x.masked_fill(d, nan))
            ev.site_errors = ev.site_errors.masked_fill(d[:, None], nan)
            if ev.path_forces is not None:
                ev.path_forces = ev.path_forces.masked_fill(d[:, None, None], nan)
        self.timing.evaluation += time.perf_counter() - t0
        return ev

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
        should_stop: Callable[[], bool] | None = None,
        defer_sigint: bool = False,
    ) -> Trainer:
        """Learn until trial ``until`` (default: the end), evaluating at trial 0,
        every ``eval_every`` trials, at the ``figures_at`` trials and at the end, and
        calling ``callback`` with each evaluation.

        Args:
            until: the trial count to stop at.
            callback: called with (trainer, evaluation) after each evaluation.
            progress: an object with ``update(n)`` (e.g. a tqdm bar) or None.
            should_stop: asked before every stretch of trials (at most one block, one
                evaluation interval); ``True`` returns early, the state consistent at
                whatever trial was reached (a checkpoint then resumes exactly).
            defer_sigint: hold Ctrl-C (SIGINT) back until the current stretch is done
                (in the main thread; the previous handler is restored after each
                stretch). Off by default: a library installs no signal handlers unless
                asked. Without it a KeyboardInterrupt may arrive anywhere.

        Any exception raised by the trainer's own work leaves it consistent and
        ``run`` can be called again.
        """
        cfg = self.config
        if until is None:
            until = cfg.trials
        if not isinstance(until, int) or isinstance(until, bool) or until < 0:
            raise ValueError(f"until must be an int >= 0 (a trial count), got {until!r}")
        until = min(until, cfg.trials)
        hold = _sigint_deferred if defer_sigint else contextlib.nullcontext
        if self.trial == 0 and not self.history:
            self._pending_eval = True
        if self._pending_eval:
            self._evaluate_pending(callback, hold)
        while self.trial < until and not (should_stop is not None and should_stop()):
            with hold():
                if not self._in_block(self.trial):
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
        return self

    def _stretch(self, stop: int, progress: Any) -> None:
        """Trials [trial, stop) of the current block, then the bookkeeping."""
        lat, b, start = self.lattice, self._block.data, self.trial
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
                    lat.learn_(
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
            else:  # a plant read one trial at a time
                step, extra = (self._contact_step, ("Q", "c")) if self.contact else (self._plant_step, ())
                noise = b.get("noise")
                for i, p in enumerate(self._stretch_parameters(start, stop)):
                    k = start + i - self._block.start
                    inputs = [b[name][k] for name in ("theta", "u", *extra)]
                    b["v"][k], b["skipped"][k] = step(*inputs, None if noise is None else noise[k], p)
                    done += 1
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
            self._record(ev)
            self._pending_eval = False
        if callback is not None:
            t0 = time.perf_counter()
            callback(self, ev)
            self.timing.logging += time.perf_counter() - t0

    def _stretch_parameters(self, start: int, stop: int) -> list[dict[str, Any]]:
        """The schedules for trials [start, stop), one dict per trial: python numbers where
        every member shares the value, else (E,) tensors."""
        columns = {}
        for name, sched in self.schedules.items():
            # rounded to the lattice's dtype either way, as tensor parameters are: members equal single runs
            x = sched.values(start, stop).reshape(stop - start, -1).to(self.dtype)  # (trials, 1 or E)
            if x.shape[1] == 1 or bool((x == x[:, :1]).all()):
                columns[name] = x[:, 0].double().tolist()
            else:
                columns[name] = list(x)
        return [dict(zip(columns, row, strict=True)) for row in zip(*columns.values(), strict=True)]

    def _contact_step(self, theta, f_d, Q, c, noise, par: dict[str, Any]):
        """Trial t of the compliant-motion task (docs/science.md §8), members together:

        1. τ = g_s → the reading f₀ = Q g_s − c; with ``learn_gravity``
           g* = g_s − ε′ B_s f₀ and g_r ← g_r + h′_rs (g* − g_r) (``update_gravity_`` with
           the force as the drift and T_h = 1);
        2. τ = g_s + B_s f_d → f; Δf = f − f₀;
        3. (13.5)–(13.7) with τ → B_s f_d, v → Δf (B lives in the lattice's A).
        """
        lat = self.lattice
        g_s = self._guard(lat.hold_torque(theta))  # (E, n)
        read = self.plant._read  # the sensor's noise on f = Q τ − c, the contact plant's affine form
        f0 = self._guard(read((Q @ g_s.unsqueeze(-1)).squeeze(-1) - c, None if noise is None else noise[:, 1]))
        if self.config.learn_gravity:
            p = self._frozen(par)
            lat.update_gravity_(theta, f0, hold_time=1.0, eps_out=p["eps_out"], sigma_out=p["sigma_out"])
        tau_d = self._guard(lat(theta, f_d))  # B_s f_d
        f = self._guard(read((Q @ (g_s + tau_d).unsqueeze(-1)).squeeze(-1) - c, None if noise is None else noise[:, 0]))
        skipped = lat.update_(theta, f_d, tau_d, f - f0, **self._frozen(par))
        return f, skipped

    def _guard(self, x: torch.Tensor) -> torch.Tensor:
        """x (E, k) with the rows of diverged members set to 0; a member whose row is not
        finite, or beyond :data:`DIVERGED` in size, has diverged from now on (its lattice is
        frozen: :meth:`_frozen`)."""
        if not self._any_diverged:  # the common case, checked cheaply
            if x.device.type == "cpu":
                a = x.detach().numpy()
                ok = bool(np.isfinite(a).all()) and bool(np.abs(a).max(initial=0.0) < DIVERGED)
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

    def _plant_step(self, theta: torch.Tensor, u: torch.Tensor, noise: torch.Tensor | None, par: dict[str, Any]):
        """Trial t on a plant read one command at a time (members together):

        1. with ``learn_gravity``: hold g_s for T_h, read the drift v_h, and update g
           (docs/science.md §7);
        2. the pulse τ = A_s u (13.4) on top of the holding torque g_s (0 without
           ``learn_gravity``), read v;
        3. (13.5)–(13.7) on the reading.
        """
        lat, plant, cfg = self.lattice, self.plant, self.config
        tau_hold = None
        if cfg.learn_gravity:
            tau_hold = self._guard(lat.hold_torque(theta))
            v_h = self._guard(plant.hold(theta, tau_hold, noise=None if noise is None else noise[:, 1]))
            p = self._frozen(par)
            lat.update_gravity_(theta, v_h, hold_time=plant.hold_time, eps_out=p["eps_out"],
                                sigma_out=p["sigma_out"])  # fmt: skip
        tau = self._guard(lat(theta, u))
        if self.saturating:
            self._stats.since_saturated += plant.saturated(tau, tau_hold)
        v = self._guard(plant.pulse(theta, tau, tau_hold, noise=None if noise is None else noise[:, 0]))
        skipped = lat.update_(theta, u, tau, v, **self._frozen(par))  # validates the reading
        return v, skipped

    def _record(self, ev: Evaluation) -> None:
        def listed(x):
            return None if x is None else x.tolist()

        self.history.append(
            {
                "trial": ev.trial,
                **{name: listed(getattr(ev, name)) for name in Evaluation.MEASURES},
                "path_forces": listed(ev.path_forces),
                "site_error_mean": ev.site_errors.mean(-1).tolist(),
                "site_error_max": ev.site_errors.amax(-1).tolist(),
                "train_velocity_error": listed(ev.train_velocity_error),
                "saturated": listed(ev.saturated),
                "skipped": ev.skipped.tolist(),
            }
        )

    # -- checkpoints
    def state_dict(self) -> dict[str, Any]:
        """Everything needed to continue the run exactly: configuration, arm and
        table, lattice, random stream, statistics, history and the run id."""
        from .checkpoints import CHECKPOINT_FORMAT

        self._tally()
        st = self._stats
        return {
            "format": CHECKPOINT_FORMAT,
            "run_id": self.run_id,
            "config": self.config.to_dict(),
            "arm": _arm_spec(self.arm),
            "table": _table_spec(self.table),
            "trial": self.trial,
            "lattice": self.lattice.state_dict(),
            "block_start": self._block.start,
            "stream_at_block_start": self._block.stream_state,
            "stream_now": self.stream.state(),
            "skipped": st.skipped.clone(),
            "since_eval": st.since_eval.clone(),
            "since_count": st.since_count,
            "since_saturated": None if st.since_saturated is None else st.since_saturated.clone(),
            "pending_eval": self._pending_eval,
            "history": [dict(h) for h in self.history],
            "diverged": self.diverged.clone(),
        }

    def load_state_dict(self, state: dict[str, Any]) -> None:
        """Continue from :meth:`state_dict`; refuses a state of another configuration,
        arm or table, or one that is incomplete. Nothing changes if it refuses."""
        missing = sorted(set(self.STATE_KEYS) - set(state))
        if missing:
            raise ValueError(f"not a torch_ballistic trainer state: missing {missing}")
        if TrainConfig.from_dict(state["config"]) != self.config:
            raise ValueError("the state was saved with another configuration than this trainer's")
        saved_arm = state["arm"]
        if isinstance(saved_arm, dict):  # states of arms without lock or home, URDF text with its declaration
            saved_arm = {"lock": {}, "home": None, **saved_arm}
            if isinstance(saved_arm.get("urdf"), str):
                saved_arm["urdf"] = read_urdf(saved_arm["urdf"])
        for what, saved, spec in (("arm", saved_arm, _arm_spec(self.arm)),
                                  ("table", state["table"], _table_spec(self.table))):  # fmt: skip
            if saved != spec:
                raise ValueError(f"the state was saved with another {what} than this trainer's")
        from .state_checks import check_trainer_state

        check_trainer_state(self, state)  # every field, against the configuration and each other
        trial = int(state["trial"])
        if not 0 <= trial <= self.config.trials:
            raise ValueError(f"the state's trial {trial} is outside [0, {self.config.trials}]")
        E = self.config.ensemble
        for key in ("skipped", "since_eval"):
            x = state[key]
            if not isinstance(x, torch.Tensor) or tuple(x.shape) != (E,):
                raise ValueError(f"the state's {key} must be a tensor of shape ({E},); got {x!r}")
        if not isinstance(state["history"], list) or not all(isinstance(h, dict) for h in state["history"]):
            raise ValueError("the state's history must be a list of dicts")
        # everything that can refuse is tried on copies first, so that a refusal changes nothing
        lat = self.lattice
        probe = ExtendedKohonenMap(lat.shape, lat.in_features, lat.out_features,
                                   velocity_features=lat.velocity_features, ensemble=lat.ensemble, dtype=self.dtype,
                                   device=self.device)  # fmt: skip
        try:
            probe.load_state_dict(state["lattice"])
        except (RuntimeError, TypeError, KeyError, AttributeError) as exc:
            raise ValueError(f"the state's lattice does not fit this trainer's: {' '.join(str(exc).split())}") from exc
        stream = TrialStream(self.config.member_seeds(), self.table, self.config.block, self.dtype,
                             noise=self.stream.noise)  # fmt: skip
        try:
            stream.set_state(state["stream_at_block_start"])
            stream.set_state(state["stream_now"])
        except (RuntimeError, TypeError, ValueError) as exc:
            raise ValueError(f"the state's random stream is not one of this trainer's: {exc}") from exc
        self.lattice.load_state_dict(state["lattice"])
        self.trial = trial
        self.run_id = str(state.get("run_id") or self.run_id)
        self.history = [dict(h) for h in state["history"]]
        self._stats = _Statistics(
            skipped=state["skipped"].to(self.device).clone(),
            since_eval=state["since_eval"].to(self.device, self.dtype).clone(),
            since_count=int(state["since_count"]),
            counted_until=trial,
        )
        if self.saturating:
            sat = state.get("since_saturated")
            ok = isinstance(sat, torch.Tensor) and tuple(sat.shape) == (E,)
            self._stats.since_saturated = (sat.to(self.device, self.dtype).clone() if ok
                                           else torch.zeros(E, dtype=self.dtype, device=self.device))  # fmt: skip
        self._pending_eval = bool(state["pending_eval"])
        diverged = state.get("diverged")
        self.diverged = torch.zeros(E, dtype=torch.bool, device=self.device)
        if isinstance(diverged, torch.Tensor) and tuple(diverged.shape) == (E,):
            self.diverged = diverged.to(device=self.device, dtype=torch.bool).clone()
        self._any_diverged = bool(self.diverged.any())
        start = int(state["block_start"])
        if start <= trial < start + self.config.block:
            # in a block: draw it again from the stream state at its start
            self.stream.set_state(state["stream_at_block_start"])
            self._physics_block(start)
        else:
            # at the end of a block: the next one comes from the stream as it is now
            self.stream.set_state(state["stream_now"])
            self._block = _Block(start=trial, stream_state=self.stream.state())
        self._stats.counted_until = trial


# ------------------------------------------------------------ the plain loop


def plain_loop(
    config: TrainConfig,
    until: int | None = None,
    arm: Arm | None = None,
    table: Table | None = None,
) -> ExtendedKohonenMap:
    """The reference: the algorithm done the obvious way, one trial at a time.

    Per trial: θ by inverse kinematics of the trial's point; with ``learn_gravity``,
    g_s = ``lattice.hold_torque(θ)``, the drift v_h = ``plant.hold(θ, g_s)`` and
    ``lattice.update_gravity_``; τ = A_s u by ``lattice(θ, u)``; v =
    ``plant.pulse(θ, τ, g_s)`` (on the impulse plant ``arm.pulse_response(θ, τ)``); and
    ``lattice.update_`` with the schedules evaluated at t. On the contact plant the trial
    of docs/science.md §8 instead: f₀ = ``plant.contact(θ, g_s)``, ``update_gravity_``
    with f₀ (T_h = 1), f = ``plant.contact(θ, g_s + B_s f_d)``, ``update_`` with τ =
    B_s f_d and v = f − f₀. Same seeds, trial stream and sensor noise as
    :class:`Trainer`; no blocks, no fused step.
    """
    config = config.validate()
    dtype = getattr(torch, config.dtype)
    arm = arm if arm is not None else Arm.default(dtype=dtype, device=config.device)
    table = table if table is not None else Table()
    plant = make_plant(config.plant, arm, pulse_duration=config.pulse_duration, hold_time=config.hold_time,
                       sensor_noise=config.sensor_noise)  # fmt: skip
    E = config.ensemble
    lat = ExtendedKohonenMap(config.shape, arm.n_joints, arm.n_joints, ensemble=E, dtype=dtype, device=config.device)
    contact = config.plant == "contact"
    lat.initialize_(arm, table, alpha=member_parameter(config, "alpha"),
                    generator=initial_generators(config.member_seeds()),
                    matrix=(lambda th: arm.jacobian(th).mT) if contact else None)  # fmt: skip
    stream = TrialStream(config.member_seeds(), table, config.block, dtype, noise=config.sensor_noise > 0)
    t_max = config.trials
    sched = schedules(config)
    until = t_max if until is None else min(until, t_max)
    pts = u = noise = None
    for t in range(until):
        if t % config.block == 0:
            pts, u, noise = stream.next_block()
        k = t % config.block
        theta = arm.inverse_kinematics(pts[:, k])  # (E, n)
        par = {name: s(t) if not isinstance(s(t), torch.Tensor) else s(t).to(dtype) for name, s in sched.items()}
        eps_out, sigma_out = par["eps_out"], par["sigma_out"]
        if contact:
            f_d = config.force_max * u[:, k]
            g_s = lat.hold_torque(theta)
            f0 = plant.contact(theta, g_s, noise=None if noise is None else noise[:, k, 1])
            if config.learn_gravity:
                lat.update_gravity_(theta, f0, hold_time=1.0, eps_out=eps_out, sigma_out=sigma_out)
            tau_d = lat(theta, f_d)  # B_s f_d
            f = plant.contact(theta, g_s + tau_d, noise=None if noise is None else noise[:, k, 0])
            lat.update_(theta, f_d, tau_d, f - f0, **par)
            continue
        g_s = None
        if config.learn_gravity:
            g_s = lat.hold_torque(theta)  # (E, n)
            v_h = plant.hold(theta, g_s, noise=None if noise is None else noise[:, k, 1])
            lat.update_gravity_(theta, v_h, hold_time=config.hold_time, eps_out=eps_out, sigma_out=sigma_out)
        tau = lat(theta, u[:, k])  # (E, n)
        v = plant.pulse(theta, tau, g_s, noise=None if noise is None else noise[:, k, 0])  # (E, 3)
        lat.update_(theta, u[:, k], tau, v, **par)
    return lat


__all__ += [
    "Evaluation",
    "Timing",
    "schedules",
    "member_parameter",
    "initial_generators",
    "write_json_atomic",
]


_REMOVED = {
    "lean_step": "the lattice owns the learning rule now: use ExtendedKohonenMap.learn_ (compiled on the CPU)",
    "step_parameters": "schedules are evaluated per stretch: use ExponentialSchedule.values(start, stop)",
    "exp_floor": "the compiled kernels skip weights below 1e-24 instead (see torch_ballistic.compiled)",
}


def __getattr__(name: str):
    if name in _REMOVED:
        raise AttributeError(f"torch_ballistic.training.{name} was removed: {_REMOVED[name]}")
    raise AttributeError(f"module 'torch_ballistic.training' has no attribute {name!r}")
