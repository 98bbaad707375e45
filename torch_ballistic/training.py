"""Training: trial movements on the table, learning (13.4)–(13.7), evaluation.

The loop reads like DESIGN.md §3:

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
import json
import math
import os
import signal
import tempfile
import threading
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any

import torch

from .arm import Arm, Table
from .lattice import ExtendedKohonenMap
from .schedules import ExponentialSchedule

__all__ = [
    "TrainConfig",
    "PRESETS",
    "config_for",
    "TrialStream",
    "Trainer",
    "plain_loop",
    "save_checkpoint",
    "load_checkpoint",
]

# --------------------------------------------------------------------- config


@dataclass
class TrainConfig:
    """Everything that defines a run (DESIGN.md §3); the presets fill it in.

    Sequences in ``sigma_out_i`` make a sweep: one ensemble member per value
    and per seed (``seeds`` seeds each, all sharing seeds across values, so
    the values start from the same disordered state, as in Fig. 13.10).
    """

    preset: str = "ballistic"  # the preset this configuration started from
    trials: int = 10_000  # t_max: number of trial movements
    shape: tuple[int, ...] = (15, 24)  # lattice shape (R = 360 sites)
    alpha: float = 0.25  # initial error of A_r (13.8)
    eps_i: float = 0.8  # ε: learning rate of w_r (13.6), initial → final
    eps_f: float = 0.02
    eps_out_i: float = 1.0  # ε′: learning rate of A* (13.5)
    eps_out_f: float = 0.5
    sigma_i: float = 3.0  # σ: neighbourhood range of w_r [lattice spacings]
    sigma_f: float = 0.2
    sigma_out_i: float | tuple[float, ...] = 3.0  # σ′: range of h′ for A_r (13.7)
    sigma_out_f: float = 0.2
    seed: int = 0  # seed of the first member; member seeds are seed, seed+1, …
    seeds: int = 1  # seeds per setting, run as one ensemble
    eval_every: int = 100  # trials between evaluations
    n_directions: int = 128  # unit directions u in ⟨‖v − u‖⟩ (Fibonacci sphere)
    physics: str = "impulse"  # "impulse": v = J M⁻¹ τ; "pulse": simulate a finite pulse
    pulse_duration: float = 1e-3  # Δt of the finite pulse [s] (physics="pulse")
    block: int = 1024  # trials whose physics is computed in one batched call (a multiple of 16 keeps
    # ensemble members bit-identical to single runs: vectorized math has no tails inside a member)
    dtype: str = "float64"
    device: str = "cpu"
    figures_at: tuple[int, ...] = (0, 500)  # trials at which figures are drawn (and at the end)

    def settings(self) -> list[float]:
        """The σ′_i values of the sweep (one for an ordinary run)."""
        s = self.sigma_out_i
        return [float(x) for x in s] if isinstance(s, (list, tuple)) else [float(s)]

    @property
    def ensemble(self) -> int:
        return len(self.settings()) * self.seeds

    def member_labels(self) -> list[str]:
        """A label per member: 'seed 0', or 'sigma_out_i=0.5 seed 0' in a sweep."""
        sweep = isinstance(self.sigma_out_i, (list, tuple))
        return [
            (f"sigma_out_i={s:g} " if sweep else "") + f"seed {self.seed + k}"
            for s in self.settings()
            for k in range(self.seeds)
        ]

    def member_seeds(self) -> list[int]:
        return [self.seed + k for _ in self.settings() for k in range(self.seeds)]

    def validate(self) -> TrainConfig:
        """Check every field; raises ValueError naming the field and its valid range."""

        def need(ok: bool, name: str, valid: str) -> None:
            if not ok:
                raise ValueError(f"{name} must be {valid}, got {getattr(self, name)!r}")

        def pos_int(name: str) -> None:
            v = getattr(self, name)
            need(isinstance(v, int) and not isinstance(v, bool) and v > 0, name, "an int > 0")

        def number(v: Any) -> bool:
            return isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v)

        for name in ("trials", "seeds", "eval_every", "n_directions", "block"):
            pos_int(name)
        need(isinstance(self.seed, int) and not isinstance(self.seed, bool) and self.seed >= 0, "seed", "an int >= 0")
        need(
            isinstance(self.shape, tuple)
            and 1 <= len(self.shape) <= 3
            and all(isinstance(n, int) and not isinstance(n, bool) and n > 0 for n in self.shape),
            "shape",
            "1 to 3 positive ints, e.g. (15, 24)",
        )
        need(math.prod(self.shape) <= 2048, "shape", "a lattice of at most 2048 sites")
        for name in ("alpha", "eps_out_i", "eps_out_f", "sigma_i", "sigma_f", "sigma_out_f", "pulse_duration"):
            v = getattr(self, name)
            need(number(v) and v >= 0, name, "a finite number >= 0")
        for name in ("eps_i", "eps_f"):
            v = getattr(self, name)
            need(number(v) and 0 <= v <= 1, name, "a number in [0, 1]")
        s = self.sigma_out_i
        values = list(s) if isinstance(s, (list, tuple)) else [s]
        need(
            bool(values) and all(number(x) and x >= 0 for x in values),
            "sigma_out_i",
            "a number >= 0 or a tuple of them",
        )
        need(self.physics in ("impulse", "pulse"), "physics", "'impulse' or 'pulse'")
        need(self.physics != "pulse" or self.pulse_duration > 0, "pulse_duration", "> 0 for physics='pulse'")
        need(self.dtype in ("float32", "float64"), "dtype", "'float32' or 'float64'")
        need(
            isinstance(self.figures_at, tuple) and all(isinstance(t, int) and t >= 0 for t in self.figures_at),
            "figures_at",
            "a tuple of trial counts >= 0",
        )
        try:
            device = torch.device(self.device)
        except (RuntimeError, TypeError):
            need(False, "device", "a torch device such as 'cpu' or 'cuda'")
        need(device.type != "cuda" or torch.cuda.is_available(), "device", "available (CUDA is not, on this machine)")
        # schedules refuse x_i = 0 with x_f != 0 and the like; build them to check
        pairs = [("eps", self.eps_i, self.eps_f), ("eps_out", self.eps_out_i, self.eps_out_f)]
        pairs += [("sigma", self.sigma_i, self.sigma_f)] + [("sigma_out", x, self.sigma_out_f) for x in values]
        for name, initial, final in pairs:
            try:
                ExponentialSchedule(initial, final, self.trials)
            except ValueError as exc:
                raise ValueError(f"{name}_i → {name}_f = {initial!r} → {final!r}: {exc}") from None
        return self

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> TrainConfig:
        names = {f.name for f in dataclasses.fields(cls)}
        unknown = sorted(set(d) - names)
        if unknown:
            raise ValueError(f"unknown configuration keys {unknown}; valid keys are {sorted(names)}")
        d = dict(d)
        for key in ("shape", "figures_at"):
            if isinstance(d.get(key), list):
                d[key] = tuple(d[key])
        if isinstance(d.get("sigma_out_i"), list):
            d["sigma_out_i"] = tuple(d["sigma_out_i"])
        return cls(**d)


PRESETS: dict[str, dict[str, Any]] = {
    # Figs 13.1–13.8: the chapter's main simulation
    "ballistic": {},
    # Fig 13.9: no lateral interaction for A_r (h′ = δ_rs)
    "no-lateral": {"sigma_out_i": 0.0, "sigma_out_f": 0.0},
    # Fig 13.10: three initial ranges σ′_i from a badly disordered start (α = 2)
    "lateral-range": {"alpha": 2.0, "sigma_out_i": (0.5, 1.0, 2.0)},
}
"""Named configurations, after the figures they reproduce (DESIGN.md §3)."""


def config_for(preset: str, **overrides: Any) -> TrainConfig:
    """The configuration of a preset, with fields overridden."""
    if preset not in PRESETS:
        raise ValueError(f"unknown preset {preset!r}; valid presets are {sorted(PRESETS)}")
    return TrainConfig.from_dict({**PRESETS[preset], "preset": preset, **overrides}).validate()


# ----------------------------------------------------------------- the trials


class TrialStream:
    """The random trial movements of each member, reproducible and resumable.

    Member k draws from its own generator, seeded with its seed, in blocks of
    ``block`` trials: the block's table points (block × 2 uniforms), then the
    directions of u (block × 3 normals), then the lengths |u| (block uniforms
    in [0, 1]).  The stream is the same whatever else the loop does, so the
    fast path and :func:`plain_loop` see identical trials.
    """

    def __init__(self, seeds: Sequence[int], table: Table, block: int, dtype: torch.dtype) -> None:
        self.table = table
        self.block = block
        self.dtype = dtype
        self.generators = [torch.Generator().manual_seed(int(s) + 1_000_003) for s in seeds]

    def state(self) -> list[torch.Tensor]:
        return [g.get_state() for g in self.generators]

    def set_state(self, states: Sequence[torch.Tensor]) -> None:
        for g, s in zip(self.generators, states, strict=True):
            g.set_state(s)

    def next_block(self) -> tuple[torch.Tensor, torch.Tensor]:
        """Returns points (E, block, 3) on the table and u (E, block, 3)."""
        pts, us = [], []
        for g in self.generators:
            p = self.table.sample(self.block, generator=g, dtype=self.dtype)
            d = torch.randn(self.block, 3, generator=g, dtype=self.dtype)
            n = torch.rand(self.block, generator=g, dtype=self.dtype)
            pts.append(p)
            us.append(d / d.norm(dim=-1, keepdim=True) * n[:, None])
        return torch.stack(pts), torch.stack(us)


def initial_generators(seeds: Sequence[int]) -> list[torch.Generator]:
    """The generators that draw each member's initial state (13.8)."""
    return [torch.Generator().manual_seed(int(s)) for s in seeds]


def schedules(config: TrainConfig) -> dict[str, ExponentialSchedule]:
    """The run's four schedules x_i (x_f/x_i)^(t/t_max), per member: eps, eps_out, sigma, sigma_out."""
    t_max = config.trials
    sig_out = torch.tensor([s for s in config.settings() for _ in range(config.seeds)], dtype=torch.float64)
    return {
        "eps": ExponentialSchedule(config.eps_i, config.eps_f, t_max),
        "eps_out": ExponentialSchedule(config.eps_out_i, config.eps_out_f, t_max),
        "sigma": ExponentialSchedule(config.sigma_i, config.sigma_f, t_max),
        "sigma_out": ExponentialSchedule(sig_out, torch.full_like(sig_out, config.sigma_out_f), t_max),
    }


_PHYSICS_BATCH = 16_384  # configurations per batched physics call


# ---------------------------------------------------------------- the trainer


@dataclass
class Evaluation:
    """What :class:`Trainer` measures every ``eval_every`` trials (per member)."""

    trial: int
    velocity_error: torch.Tensor  # (E,) ⟨‖v − u‖⟩ over sites and unit directions
    site_errors: torch.Tensor  # (E, R) e_r
    train_velocity_error: torch.Tensor | None  # (E,) mean ‖v − u‖ of the trials since the last one
    skipped: torch.Tensor  # (E,) trials skipped so far by the ‖v‖² rule
    schedule: dict[str, torch.Tensor]  # eps, eps_out, sigma, sigma_out (E,) at this trial


@dataclass
class Timing:
    startup: float = 0.0
    loop: float = 0.0
    physics: float = 0.0
    evaluation: float = 0.0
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
        "gravity": [float(g) for g in arm.gravity.tolist()],
        "analytic_ik": arm._ik is not None,
    }


def _table_spec(table: Table) -> dict[str, Any]:
    return {"x": list(table.x), "y": list(table.y), "z": float(table.z)}


class Trainer:
    """Runs a configuration: one ensemble of lattices learning on one arm.

    Args:
        config: the run's :class:`TrainConfig` (copied and validated here).
        arm: the arm (default: :meth:`Arm.default` in the config's dtype and device).
        table: the working area (default: :class:`Table`).

    Attributes:
        lattice: the :class:`~torch_ballistic.lattice.ExtendedKohonenMap` being trained.
        trial: trials done so far.
        history: one dict per evaluation (trial, velocity_error, site_error_mean,
            site_error_max, train_velocity_error, skipped; lists over members).
        timing: seconds spent in start-up, the learning loop, physics, evaluation, logging.
    """

    def __init__(self, config: TrainConfig, arm: Arm | None = None, table: Table | None = None) -> None:
        t0 = time.perf_counter()
        self.config = dataclasses.replace(config).validate()
        config = self.config
        self.dtype = getattr(torch, config.dtype)
        self.device = torch.device(config.device)
        self.arm = arm if arm is not None else Arm.default(dtype=self.dtype, device=self.device)
        if self.arm.dtype != self.dtype or self.arm.device != self.device:
            raise ValueError(
                f"the arm is {self.arm.dtype} on {self.arm.device} but the configuration asks for "
                f"{config.dtype} on {config.device}; use arm.to(dtype=..., device=...)"
            )
        self.table = table if table is not None else Table()
        E = config.ensemble
        self.lattice = ExtendedKohonenMap(
            config.shape, self.arm.n_joints, self.arm.n_joints, ensemble=E, dtype=self.dtype, device=self.device
        )
        self.lattice.initialize_(
            self.arm, self.table, alpha=config.alpha, generator=initial_generators(config.member_seeds())
        )
        self.stream = TrialStream(config.member_seeds(), self.table, config.block, self.dtype)
        self.schedules = schedules(config)
        self.trial = 0
        self.history: list[dict[str, Any]] = []
        self.timing = Timing()
        # The current block of physics: trials [_block_start, _block_start + block).
        self._block: dict[str, torch.Tensor] | None = None
        self._block_start = 0
        self._block_state = self.stream.state()  # stream state at the block's start
        # Training statistics: trials [_stats_from, trial) of the block are not yet counted.
        self._stats_from = 0
        self.skipped = torch.zeros(E, dtype=torch.long, device=self.device)  # ‖v‖² ≤ 1e-12 trials so far
        self._since_eval = torch.zeros(E, dtype=self.dtype, device=self.device)  # Σ ‖v − u‖ since the last evaluation
        self._since_count = 0  # … over this many trials
        self._pending_eval = False  # an evaluation is due at this trial
        self.timing.startup = time.perf_counter() - t0

    # -- blocks of physics
    def _physics_block(self, start: int) -> None:
        """Draw the block of trials that starts at ``start`` and evaluate its physics.

        Nothing changes if this fails (the stream is rewound).
        """
        t0 = time.perf_counter()
        state = self.stream.state()
        try:
            block = self._compute_block()
        except BaseException:
            self.stream.set_state(state)
            raise
        self._block, self._block_state, self._block_start = block, state, start
        self._stats_from = max(start, self.trial)
        self.timing.physics += time.perf_counter() - t0

    def _compute_block(self) -> dict[str, torch.Tensor]:
        pts, u = self.stream.next_block()  # (E, N, 3) each
        E, N = pts.shape[:2]
        pts, u = pts.to(self.device), u.to(self.device)
        n = self.arm.n_joints
        theta = torch.empty(N, E, n, dtype=self.dtype, device=self.device)
        P = torch.empty(N, E, 3, n, dtype=self.dtype, device=self.device) if self.config.physics == "impulse" else None
        group = max(1, _PHYSICS_BATCH // N)  # members per batched call, bounding memory
        for e0 in range(0, E, group):
            e1 = min(E, e0 + group)
            th = self.arm.inverse_kinematics(pts[e0:e1].reshape(-1, 3))  # ((e1-e0) N, n)
            theta[:, e0:e1] = th.reshape(e1 - e0, N, n).transpose(0, 1)
            if P is not None:
                P[:, e0:e1] = self.arm.pulse_matrix(th).reshape(e1 - e0, N, 3, n).transpose(0, 1)
        block = {"theta": theta, "u": u.transpose(0, 1).contiguous()}
        if P is not None:
            block["P"] = P  # (N, E, 3, n) J M⁻¹ at each trial's θ
        block["v"] = torch.zeros(N, E, 3, dtype=self.dtype, device=self.device)
        block["skipped"] = torch.zeros(N, E, dtype=torch.bool, device=self.device)
        return block

    def _tally(self) -> None:
        """Count the block's trials [_stats_from, trial) into the training statistics."""
        if self._block is None or self.trial <= self._stats_from:
            return
        k0, k1 = self._stats_from - self._block_start, self.trial - self._block_start
        b = self._block
        self._since_eval += (b["v"][k0:k1] - b["u"][k0:k1]).norm(dim=-1).sum(0)
        self._since_count += k1 - k0
        self.skipped += b["skipped"][k0:k1].sum(0)
        self._stats_from = self.trial

    def evaluate(self) -> Evaluation:
        """Measure the lattice now (DESIGN.md §4)."""
        from .metrics import impulse_matrices, site_errors, velocity_error

        t0 = time.perf_counter()
        lat = self.lattice
        t = min(self.trial, self.config.trials - 1)
        E = self.config.ensemble
        impulse = impulse_matrices(lat, self.arm)  # (E, R, 3, 3) A(w_r): one physics pass for both measures
        ev = Evaluation(
            trial=self.trial,
            velocity_error=velocity_error(lat, self.arm, n_directions=self.config.n_directions, impulse=impulse),
            site_errors=site_errors(lat, self.arm, impulse=impulse),
            train_velocity_error=None,
            skipped=self.skipped.clone(),
            schedule={
                name: torch.as_tensor(sched(t), dtype=torch.float64).expand(E) for name, sched in self.schedules.items()
            },
        )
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
    ) -> Trainer:
        """Learn until trial ``until`` (default: the end), evaluating at trial 0,
        every ``eval_every`` trials, at the ``figures_at`` trials and at the end, and
        calling ``callback`` with each evaluation.

        ``progress``: an object with ``update(n)`` (e.g. a tqdm bar) or None.
        Ctrl-C (SIGINT) is held back until the current stretch of trials is done,
        so the lattice, the trial counter and the statistics always agree; any
        exception leaves the trainer consistent and ``run`` can be called again.
        """
        cfg = self.config
        if until is None:
            until = cfg.trials
        if not isinstance(until, int) or isinstance(until, bool) or until < 0:
            raise ValueError(f"until must be an int >= 0 (a trial count), got {until!r}")
        until = min(until, cfg.trials)
        if self.trial == 0 and not self.history:
            self._pending_eval = True
        if self._pending_eval:
            self._evaluate_pending(callback)
        while self.trial < until:
            with _sigint_deferred():
                if self._block is None or self.trial >= self._block_start + cfg.block:
                    self._tally()
                    self._physics_block(self.trial)
                stop = min(until, self._block_start + cfg.block, self._next_evaluation(self.trial))
                self._stretch(stop, progress)
                if self._is_evaluation(self.trial):
                    self._tally()
                    self._pending_eval = True
            if self._pending_eval:
                self._evaluate_pending(callback)
        return self

    def _stretch(self, stop: int, progress: Any) -> None:
        """Trials [trial, stop) of the current block, then the bookkeeping."""
        cfg, lat, b, start = self.config, self.lattice, self._block, self.trial
        t0 = time.perf_counter()
        done = 0
        try:
            if cfg.physics == "impulse":
                k0, k1 = start - self._block_start, stop - self._block_start
                par = {
                    name: sched.values(start, stop, device=self.device).reshape(stop - start, -1)
                    for name, sched in self.schedules.items()
                }  # (trials, 1 or E) per schedule
                lat.learn_(
                    b["theta"][k0:k1],
                    b["u"][k0:k1],
                    b["P"][k0:k1],
                    **par,
                    validate=False,  # the block's physics and the schedules were checked
                    out=(b["v"][k0:k1], b["skipped"][k0:k1]),
                )
                done = stop - start
            else:
                for t in range(start, stop):
                    k = t - self._block_start
                    b["v"][k], b["skipped"][k] = self._pulse_step(b["theta"][k], b["u"][k], t)
                    done += 1
        finally:
            self.trial = start + done
            self.timing.loop += time.perf_counter() - t0
            if progress is not None:
                progress.update(done)

    def _evaluate_pending(self, callback) -> None:
        """The evaluation due at this trial; if it fails it stays due (for the next ``run``)."""
        ev = self.evaluate()
        with _sigint_deferred():  # record it and reset the statistics together
            first = self.trial == 0 and not self.history
            ev.train_velocity_error = None if first else self._since_eval / max(self._since_count, 1)
            self._since_eval, self._since_count = torch.zeros_like(self._since_eval), 0
            self._record(ev)
            self._pending_eval = False
        if callback is not None:
            t0 = time.perf_counter()
            callback(self, ev)
            self.timing.logging += time.perf_counter() - t0

    def _pulse_step(self, theta: torch.Tensor, u: torch.Tensor, t: int):
        """Trial t with the finite-pulse simulation as the arm (physics="pulse")."""
        lat = self.lattice
        tau = lat(theta, u)
        traj = self.arm.simulate(theta, tau, self.config.pulse_duration)
        v = traj.tip_velocity[traj.pulse_index]
        E = self.config.ensemble
        par = {
            k: torch.as_tensor(s(t), dtype=self.dtype, device=self.device).expand(E) for k, s in self.schedules.items()
        }
        skipped = lat.update_(theta, u, tau, v, **par, validate=False)
        return v, skipped

    def _record(self, ev: Evaluation) -> None:
        tve = ev.train_velocity_error
        self.history.append(
            {
                "trial": ev.trial,
                "velocity_error": ev.velocity_error.tolist(),
                "site_error_mean": ev.site_errors.mean(-1).tolist(),
                "site_error_max": ev.site_errors.amax(-1).tolist(),
                "train_velocity_error": None if tve is None else tve.tolist(),
                "skipped": ev.skipped.tolist(),
            }
        )

    # -- checkpoints
    def state_dict(self) -> dict[str, Any]:
        """Everything needed to continue the run exactly: configuration, arm and
        table, lattice, random stream, statistics and history."""
        self._tally()
        return {
            "format": "torch_ballistic.Trainer/1",
            "config": self.config.to_dict(),
            "arm": _arm_spec(self.arm),
            "table": _table_spec(self.table),
            "trial": self.trial,
            "lattice": self.lattice.state_dict(),
            "block_start": self._block_start,
            "stream_at_block_start": self._block_state,
            "stream_now": self.stream.state(),
            "skipped": self.skipped.clone(),
            "since_eval": self._since_eval.clone(),
            "since_count": self._since_count,
            "pending_eval": self._pending_eval,
            "history": [dict(h) for h in self.history],
        }

    def load_state_dict(self, state: dict[str, Any]) -> None:
        """Continue from :meth:`state_dict`; refuses a state of another configuration, arm or table."""
        keys = {"config", "arm", "table", "trial", "lattice", "block_start", "stream_at_block_start", "stream_now",
                "skipped", "since_eval", "since_count", "pending_eval", "history"}  # fmt: skip
        missing = sorted(keys - set(state))
        if missing:
            raise ValueError(f"not a torch_ballistic trainer state: missing {missing}")
        if TrainConfig.from_dict(state["config"]) != self.config:
            raise ValueError("the state was saved with another configuration than this trainer's")
        for what, spec in (("arm", _arm_spec(self.arm)), ("table", _table_spec(self.table))):
            if state[what] != spec:
                raise ValueError(f"the state was saved with another {what} than this trainer's")
        trial = int(state["trial"])
        if not 0 <= trial <= self.config.trials:
            raise ValueError(f"the state's trial {trial} is outside [0, {self.config.trials}]")
        self.lattice.load_state_dict(state["lattice"])
        self.trial = trial
        self.history = [dict(h) for h in state["history"]]
        self.skipped = state["skipped"].to(self.device).clone()
        self._since_eval = state["since_eval"].to(self.device, self.dtype).clone()
        self._since_count = int(state["since_count"])
        self._pending_eval = bool(state["pending_eval"])
        start = int(state["block_start"])
        self._block = None
        if start <= trial < start + self.config.block:
            # in a block: draw it again from the stream state at its start
            self.stream.set_state(state["stream_at_block_start"])
            self._physics_block(start)
        else:
            # at the end of a block: the next one comes from the stream as it is now
            self.stream.set_state(state["stream_now"])
            self._block_start, self._block_state = trial, self.stream.state()
        self._stats_from = trial


_UMASK = os.umask(0)
os.umask(_UMASK)


def _write_atomic(path: str | os.PathLike, write: Callable[[Any], None], mode: str) -> None:
    """Write a file atomically: ``write(f)`` into a temporary file in the same folder,
    then rename it into place; on any failure the old file stays and no temporary remains."""
    path = os.fspath(path)
    folder = os.path.dirname(os.path.abspath(path))
    os.makedirs(folder, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=".tmp-", suffix=os.path.splitext(path)[1], dir=folder)
    try:
        os.chmod(tmp, 0o666 & ~_UMASK)  # mkstemp makes it private; the final file gets the usual mode
        with os.fdopen(fd, mode, **({} if "b" in mode else {"encoding": "utf-8"})) as f:
            write(f)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        with contextlib.suppress(OSError):
            os.close(fd)  # if fdopen never took it over
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise


def save_checkpoint(path: str | os.PathLike, trainer: Trainer) -> None:
    """Write the trainer's state atomically: a temporary file, then a rename."""
    state = trainer.state_dict()
    _write_atomic(path, lambda f: torch.save(state, f), "wb")


def load_checkpoint(path: str | os.PathLike, arm: Arm | None = None, table: Table | None = None) -> Trainer:
    """A trainer continued from a checkpoint written by :func:`save_checkpoint`.

    The arm and table are rebuilt from the checkpoint unless given (given ones must
    match the checkpoint's).
    """
    path = os.fspath(path)
    try:
        state = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as exc:
        raise ValueError(f"could not read the checkpoint {path!r}: {exc}") from exc
    if not isinstance(state, dict) or state.get("format") != "torch_ballistic.Trainer/1":
        raise ValueError(f"{path!r} is not a torch_ballistic checkpoint")
    config = TrainConfig.from_dict(state["config"])
    dtype = getattr(torch, config.dtype)
    if arm is None:
        spec = state["arm"]
        arm = Arm(
            spec["urdf"],
            spec["end_link"],
            root_link=spec["root_link"],
            gravity=spec["gravity"],
            dtype=dtype,
            device=config.device,
            analytic_ik=spec["analytic_ik"],
        )
    if table is None:
        spec = state["table"]
        table = Table(x=tuple(spec["x"]), y=tuple(spec["y"]), z=spec["z"])
    trainer = Trainer(config, arm=arm, table=table)
    trainer.load_state_dict(state)
    return trainer


def write_json_atomic(path: str | os.PathLike, data: Any) -> None:
    """JSON to a temporary file in the same folder, then renamed into place."""
    _write_atomic(path, lambda f: json.dump(data, f, indent=2), "w")


# ------------------------------------------------------------ the plain loop


def plain_loop(
    config: TrainConfig,
    until: int | None = None,
    arm: Arm | None = None,
    table: Table | None = None,
) -> ExtendedKohonenMap:
    """The reference: the algorithm done the obvious way, one trial at a time.

    Per trial: θ by inverse kinematics of the trial's point, τ = A_s u by
    ``lattice(θ, u)``, v by ``arm.pulse_response(θ, τ)`` (impulse physics),
    and ``lattice.update_`` with the schedules evaluated at t.  Same seeds and
    trial stream as :class:`Trainer`; no blocks, no fused step.
    """
    config = config.validate()
    dtype = getattr(torch, config.dtype)
    arm = arm if arm is not None else Arm.default(dtype=dtype, device=config.device)
    table = table if table is not None else Table()
    E = config.ensemble
    lat = ExtendedKohonenMap(config.shape, arm.n_joints, arm.n_joints, ensemble=E, dtype=dtype, device=config.device)
    lat.initialize_(arm, table, alpha=config.alpha, generator=initial_generators(config.member_seeds()))
    stream = TrialStream(config.member_seeds(), table, config.block, dtype)
    t_max = config.trials
    sched = schedules(config)
    until = t_max if until is None else min(until, t_max)
    pts = u = None
    for t in range(until):
        if t % config.block == 0:
            pts, u = stream.next_block()
        k = t % config.block
        theta = arm.inverse_kinematics(pts[:, k])  # (E, n)
        tau = lat(theta, u[:, k])  # (E, n)
        v = arm.pulse_response(theta, tau)  # (E, 3)
        lat.update_(
            theta,
            u[:, k],
            tau,
            v,
            eps=float(sched["eps"](t)),
            eps_out=float(sched["eps_out"](t)),
            sigma=float(sched["sigma"](t)),
            sigma_out=sched["sigma_out"](t).to(dtype),
        )
    return lat


__all__ += [
    "Evaluation",
    "Timing",
    "schedules",
    "initial_generators",
    "write_json_atomic",
]
