"""What a trainer measures at an evaluation (docs/science.md §4).

Every learner, on the ballistic tasks: ``table_velocity_error``, ⟨‖v − u‖⟩ over a fixed set
of :data:`TABLE_POINTS` table configurations and :data:`TABLE_DIRECTIONS` unit directions u,
with τ the learner's command there and v = P(θ) τ the ideal arm's response (so the learners
compare on the same trials, whatever their inner form).

The lattice, in addition: the chapter's site measure ``velocity_error`` (at the sites w_r),
the site errors, map quality, and on a simulated plant the plant measures; on the compliant
task the force measures instead (:mod:`torch_ballistic.metrics`).
"""

from __future__ import annotations

import time

import torch
from torch import Tensor

from . import fastphysics, metrics
from .records import DIVERGED, Evaluation

__all__ = ["measure", "table_velocity_error", "TABLE_POINTS", "TABLE_DIRECTIONS", "TABLE_SEED"]

TABLE_POINTS = 64
"""Table configurations of the learner-agnostic measure."""
TABLE_DIRECTIONS = 16
"""Unit directions u at each of them (:func:`~torch_ballistic.metrics.fibonacci_sphere`)."""
_ELEMENTS = 1 << 22  # queries × sites of one call to the learner (the lattice's winner search)
TABLE_SEED = 27_182
"""Seed of the table points (one set for every run, so that runs and learners compare)."""


@torch.no_grad()
def table_velocity_error(learner, theta: Tensor, P: Tensor, ensemble: int,
                         n_directions: int = TABLE_DIRECTIONS) -> Tensor:  # fmt: skip
    """⟨‖v − u‖⟩ of any learner of ``ensemble`` members over the configurations θ (B, n) and
    ``n_directions`` unit directions u: τ = ``learner.act(θ, u)`` for every member at once,
    v = P(θ) τ with P (B, 3, n) the ideal arm's response matrix. Returns (E,)."""
    E = int(ensemble)
    u = metrics.fibonacci_sphere(n_directions, dtype=theta.dtype, device=theta.device)  # (D, 3)
    B, D, n = theta.shape[0], u.shape[0], theta.shape[-1]
    sites = int(getattr(learner, "n_sites", 1))
    chunk = max(1, _ELEMENTS // (D * E * sites))  # configurations per call, bounding its memory
    per_point = torch.empty(E, B, dtype=theta.dtype, device=theta.device)
    for b0 in range(0, B, chunk):
        b1 = min(B, b0 + chunk)
        th = theta[b0:b1, None, None, :].expand(b1 - b0, D, E, n)
        uu = u[None, :, None, :].expand(b1 - b0, D, E, 3)
        tau = learner.act(th.reshape(-1, E, n), uu.reshape(-1, E, 3)).reshape(b1 - b0, D, E, n)
        v = (P[b0:b1, None, None] @ tau.unsqueeze(-1)).squeeze(-1)  # (b, D, E, 3)
        # summed along contiguous rows of a member, so that a member's sum does not depend on the
        # ensemble's size or the chunks: a member of an ensemble measures as its single run
        per_point[:, b0:b1] = (v - uu).norm(dim=-1).permute(2, 0, 1).contiguous().sum(-1)
    return per_point.sum(-1) / (B * D)


def _table(trainer) -> tuple[Tensor, Tensor]:
    """The fixed table configurations and the ideal arm's P(θ) there (made once per trainer)."""
    if "table" not in trainer._points:
        theta = metrics.map_points(trainer.arm, trainer.table, n=TABLE_POINTS, seed=TABLE_SEED)
        trainer._points["table"] = theta
        trainer._points["table_P"] = fastphysics.arm_pulse_matrix(trainer.arm, theta)
    return trainer._points["table"], trainer._points["table_P"]


def _schedule(trainer) -> dict[str, Tensor]:
    t = min(trainer.trial, trainer.config.trials - 1)
    E = trainer.config.ensemble
    return {name: torch.as_tensor(s(t), dtype=torch.float64).expand(E) for name, s in trainer.schedules.items()}


def _members(lattice, *xs: Tensor):
    """Measures of :mod:`~torch_ballistic.metrics` with the member axis (E, ...) they lack for a
    single lattice: one tensor, or a tuple of them."""
    out = tuple(x if lattice.ensemble is not None else x.unsqueeze(0) for x in xs)
    return out[0] if len(out) == 1 else out


def _lattice_measures(trainer, ev: Evaluation) -> None:
    """The lattice's own measures into ``ev`` (and its divergence flags), per member."""
    lat, arm, plant, cfg = trainer.lattice, trainer.arm, trainer.plant, trainer.config
    w, A = lat.members_view()
    sane = [(x.abs() < DIVERGED).flatten(1).all(1) for x in (w, A, lat._gE)]  # NaN compares False
    trainer._mark_diverged(~(sane[0] & sane[1] & sane[2]))  # e.g. ε′ too large for the plant
    if trainer.contact:
        force, zero, targets = metrics.contact_measures(lat, plant, n_directions=cfg.n_directions,
                                                        force_max=cfg.force_max)  # fmt: skip
        ev.force_error, ev.zero_force_error = _members(lat, force, zero)
        ev.site_errors = _members(lat, metrics.site_errors(lat, arm, impulse=targets))
        ev.gravity_error = _members(lat, metrics.gravity_error(lat, arm))
        if trainer.trial in cfg.figures_at or trainer.trial == cfg.trials:
            ev.path_forces = _members(lat, metrics.compliant_path_forces(lat, plant, trainer.table))
    else:
        impulse = metrics.impulse_matrices(lat, arm)  # A(w_r): one physics pass for both measures
        ev.velocity_error = _members(lat, metrics.velocity_error(lat, arm, n_directions=cfg.n_directions,
                                                                 impulse=impulse))  # fmt: skip
        ev.site_errors = _members(lat, metrics.site_errors(lat, arm, impulse=impulse))
    if trainer.trial % cfg.map_every == 0 or trainer.trial in cfg.figures_at or trainer.trial == cfg.trials:
        if "map" not in trainer._points:
            trainer._points["map"] = metrics.map_points(arm, trainer.table)  # the fixed evaluation set (4 096 points)
        ev.quantization_error, ev.topographic_error = _members(lat, *metrics.map_quality(lat, trainer._points["map"]))
    if plant.simulated and (trainer.trial % cfg.plant_every == 0 or trainer.trial == cfg.trials):
        t1 = time.perf_counter()
        ev.gravity_error, ev.drift, ev.plant_velocity_error = _members(
            lat, *metrics.plant_measures(lat, arm, plant, n_directions=cfg.plant_directions)
        )
        trainer.timing.plant_evaluation += time.perf_counter() - t1


def measure(trainer) -> Evaluation:
    """The evaluation of a :class:`~torch_ballistic.training.Trainer` at its current trial;
    a diverged member's measures are NaN."""
    ev = Evaluation(trial=trainer.trial, velocity_error=None, site_errors=None, train_velocity_error=None,
                    skipped=trainer._stats.skipped.clone(), schedule=_schedule(trainer))  # fmt: skip
    if trainer.lattice is not None:
        _lattice_measures(trainer, ev)
    if not trainer.contact:
        theta, P = _table(trainer)
        ev.table_velocity_error = table_velocity_error(trainer.learner, theta, P, trainer.config.ensemble)
        ev.table_velocity_error = ev.table_velocity_error.to(trainer.dtype)
    if trainer._any_diverged:  # a frozen member's measures say nothing: NaN
        d, nan = trainer.diverged, float("nan")
        for name in Evaluation.MEASURES:
            x = getattr(ev, name)
            if x is not None:
                setattr(ev, name, x.masked_fill(d, nan))
        if ev.site_errors is not None:
            ev.site_errors = ev.site_errors.masked_fill(d[:, None], nan)
        if ev.path_forces is not None:
            ev.path_forces = ev.path_forces.masked_fill(d[:, None, None], nan)
    return ev
