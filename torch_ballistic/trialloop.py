"""A stretch of trials one after another: through the task, or fused for a lattice on the MuJoCo arm.

:func:`run_trials` runs trials [start, stop) of a trainer's current block for a plant whose
readings are not linear in the command (the linear plants run a stretch in one kernel call,
``learn_linear_``). Where :func:`fused_applies` (one lattice, ``ensemble=None``, on the numba
kernels with the winner's readout and learning, the chapter's ballistic task with or without
gravity, the MuJoCo plant in float64 on the CPU, no forward hooks) the trials run in
: the kernels the task's protocol calls make (:meth:`~torch_ballistic.tasks.Ballistic.trial`),
with the same numpy inputs and the winner searched once (each of the task's calls searches it,
and w does not change between them), and the same MuJoCo calls as the plant's direct path, in
the same order, without the torch tensors in between (a trial there costs five kernel calls,
two MuJoCo readings and a few numpy operations). Its results are the task's bit for bit
(``tests/test_trialloop.py`` compares whole runs). Once a member has diverged, and for
every other learner, plant or task, the trials go through :meth:`Task.trial
<torch_ballistic.tasks.Task.trial>`.
"""

from __future__ import annotations

from typing import Any

import numpy as np
import torch

from . import compiled, mjpair
from .lattice import ExtendedKohonenMap
from .mjmodel import _quiet_mujoco
from .plants import STEPS_PER_PHASE, Linearized, MujocoPlant
from .records import DIVERGED
from .schedules import trial_values
from .tasks import Ballistic

__all__ = ["fused_applies", "run_trials"]

PARAMETERS = ("eps", "eps_out", "sigma", "sigma_out")  # a trial's schedules, in the kernels' order


def fused_applies(trainer: Any) -> bool:
    """Whether the trainer's trials may run fused (see the module docstring)."""
    lat, plant = trainer.lattice, trainer.plant
    if type(plant) is not MujocoPlant or type(trainer.task) is not Ballistic or not isinstance(lat, ExtendedKohonenMap):
        return False
    if lat.ensemble is not None or getattr(trainer.learner, "lattice", None) is not lat or trainer._any_diverged:
        return False
    readout = lat.__dict__["_readout"]
    if readout.readout != "winner" or readout.learning != "winner" or lat.dtype is not torch.float64:
        return False
    hooks = (lat._forward_hooks, lat._forward_pre_hooks, torch.nn.modules.module._global_forward_hooks,
             torch.nn.modules.module._global_forward_pre_hooks)  # fmt: skip
    if any(hooks) or plant.arm.dtype is not torch.float64 or plant.arm.device.type != "cpu":
        return False
    return lat._views() is not None and set(trainer.schedules) == set(PARAMETERS)


def run_trials(trainer: Any, start: int, stop: int, done: list[int]) -> None:
    """Trials [start, stop) of the current block, one after another; ``done[0]`` counts those run
    (kept as each finishes, for the caller to count the trials an exception left run)."""
    b = trainer._block.data
    values = trial_values(trainer.schedules, start, stop, trainer.dtype)
    if fused_applies(trainer):
        _fused(trainer, b, start, values, done)
    noise, P, c = b.get("noise"), b.get("P"), b.get("c")  # P: the plant's linear form, per trial
    for i in range(done[0], stop - start):
        k = start + i - trainer._block.start
        plant = trainer.plant if P is None else Linearized(trainer.plant, P[k], None if c is None else c[k])
        trial = trainer.task.trial(trainer.learner, plant, b["theta"][k], b["u"][k], trainer._frozen(values[i]),
                                   None if noise is None else noise[k], trainer._guard)  # fmt: skip
        if trainer.saturating:
            trainer._stats.since_saturated += trainer.plant.saturated(trial.tau, trial.tau_hold)
        b["v"][k], b["skipped"][k] = trial.reading, trial.skipped
        done[0] += 1


def _fused(trainer: Any, b: dict, start: int, values: list[dict], done: list[int]) -> None:
    """The trials of ``values`` from ``start`` on, fused, until a member diverges (that trial included)."""
    plant = trainer.plant
    noise = None if b.get("noise") is None else b["noise"].numpy()  # (block, 1, 2, 3)
    if plant.sensor_noise != 0.0 and noise is None:
        return  # the plant would draw its noise from its own generator
    helper = mjpair.side_by_side(trainer, STEPS_PER_PHASE)  # (None where it does not apply)
    with plant._lock, _quiet_mujoco(plant._mj), helper as pair:  # the plant's, for the stretch
        _Fused(trainer, b, noise, pair).run(start, values, done)


class _Fused:
    """One fused stretch: the block's arrays, the kernels' views, the plant's MuJoCo models, and
    the helper that reads the pulse beside the hold in the compiled stretch
    (:mod:`~torch_ballistic.mjpair`), or None; the trials that stretch leaves run here, one
    reading after the other."""

    def __init__(self, trainer: Any, b: dict, noise: np.ndarray | None, pair: mjpair.SideBySide | None) -> None:
        self.trainer, self.plant, self.noise, self.pair = trainer, trainer.plant, noise, pair
        self.views, self.m = trainer.lattice._views(), trainer.lattice.out_features
        self.theta, self.u = b["theta"].numpy(), b["u"].numpy()  # (block, 1, n), (block, 1, 3)
        self.v_out, self.skipped_out = b["v"].numpy(), b["skipped"].numpy()

    def guard(self, x: np.ndarray) -> np.ndarray:
        """The trainer's ``_guard`` of a numpy array (x itself where it lets x through)."""
        return self.trainer._guard(torch.from_numpy(x)).numpy()

    def reading(self, th, tau, hold, duration: float, k: int, which: int) -> np.ndarray:
        """MujocoPlant's direct reading (the plant's lock held for the stretch), and its noise."""
        plant = self.plant
        v = plant._readings(th, plant._forces(tau, hold), duration)
        return v if plant.sensor_noise == 0.0 else v + plant.sensor_noise * self.noise[k][:, which]

    def run(self, start: int, values: list[dict], done: list[int]) -> None:
        trainer, plant, views, m, guard = self.trainer, self.plant, self.views, self.m, self.guard
        gravity, inv_hold = trainer.task.gravity, 1.0 / plant.hold_time
        if values and not all(type(values[0][x]) is float for x in PARAMETERS):
            return  # (the task's calls take tensor parameters their own way; a schedule's type is the stretch's)
        if mjpair.compiled_applies(trainer):
            params = np.array([[p[x] for x in PARAMETERS] for p in values], dtype=np.float64).reshape(-1, 4)
            mjpair.run_compiled(self, start, params, done, STEPS_PER_PHASE, DIVERGED)  # up to a guard's trial
        for i in range(done[0], len(values)):
            p, k = values[i], start + i - trainer._block.start
            th, uu = self.theta[k], self.u[k]  # (1, n), (1, 3)
            par = [p[x] for x in PARAMETERS]
            # the winner s once: the gravity step below changes g alone, so s, and τ = A_s u, are the same
            # after it as before, and the update searches w as it stands (unchanged until the update)
            s = compiled.winners(views, th[:, None])
            if s is None:
                return  # θ not finite: the task's calls say so, from this trial on
            tau = compiled.forward(views, th[:, None], uu[:, None], s, m)
            g = compiled.hold(views, th[:, None], s, m) if gravity else None
            if tau is None:
                return  # u not finite: likewise
            hold = None
            if gravity:  # Ballistic.trial's order: g_s, the hold's reading, the gravity step
                hold = guard(g[:, 0])
                v_h = guard(self.reading(th, None, hold, plant.hold_time, k, 1))
                if not compiled.gravity(views, th, v_h, [par[1], par[3]], inv_hold, s, True):
                    raise RuntimeError("the gravity kernel refused a guarded trial")  # finite inputs: cannot happen
            tau = guard(tau[:, 0])
            v = guard(self.reading(th, tau, hold, plant.pulse_duration, k, 0))
            skipped = compiled.update(views, th, uu, tau, v, par, s, True)
            if skipped is None:
                raise RuntimeError("the update kernel refused a guarded trial")  # likewise
            if trainer.saturating:
                hold_t = None if hold is None else torch.from_numpy(hold)
                trainer._stats.since_saturated += plant.saturated(torch.from_numpy(tau), hold_t)
            self.v_out[k], self.skipped_out[k] = v, skipped
            done[0] += 1
            if trainer._any_diverged:
                return
