"""Tasks: what one trial is, for any learner on any plant.

A trial starts with the arm at rest at θ on the table and a target u drawn by the trial
stream. The task says what the learner is asked, what the plant executes and reads, and
what the learner then observes (docs/science.md §2, §7, §8):

============================  ==========================================================
``Ballistic``                 τ = learner.act(θ, u) (13.4); v = plant.pulse(θ, τ);
                              learner.observe(θ, u, τ, v): (13.5)–(13.7) for the lattice
``Ballistic(gravity=True)``   first the holding torque g_s = learner.hold_torque(θ), the
                              drift v_h = plant.hold(θ, g_s) and
                              learner.observe_hold(θ, v_h, T_h); then the pulse on top
                              of g_s, read and observed as above
``Compliant``                 the tip on the handle: f₀ = plant.hold(θ, g_s) (observed by
                              the gravity rule with T_h = 1 where gravity is learned), then
                              τ = learner.act(θ, f_d), f = plant.pulse(θ, τ, g_s) and
                              learner.observe(θ, f_d, τ, f − f₀)
============================  ==========================================================

Both :class:`~torch_ballistic.training.Trainer` and
:func:`~torch_ballistic.training.plain_loop` run trials through :meth:`Task.trial`; a
trainer may run a stretch of ballistic trials as one fused call of the learner
(``learn_linear_``) where the plant's reading is linear and noiseless
(:meth:`Task.fused_on`).

Learning parameters (ε, ε′, σ, σ′ of the schedules at the trial) reach the learner as
keywords; a learner that has none of them may ignore them.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any, NamedTuple, Protocol, runtime_checkable

from torch import Tensor

__all__ = ["Learner", "Task", "Ballistic", "Compliant", "Trial", "make_task"]


@runtime_checkable
class Learner(Protocol):
    """What a task needs of a learner, members together (E the ensemble size).

    - ``act(theta (..., E, n), u (..., E, 3)) -> tau (..., E, n)``: the command for target u
      at θ (a trial has no batch axes; the table measure asks many configurations at once);
    - ``observe(theta, u, tau, v, **par) -> skipped (E,) bool``: learn from the trial;
    - ``hold_torque(theta) -> (E, n)`` and ``observe_hold(theta, drift, *, hold_time, **par)``:
      the gravity pair, used by the tasks that learn gravity;
    - ``state_dict()`` and ``load_state_dict(state)``: what a checkpoint keeps and restores.

    Optional: ``learn_linear_(theta (N, E, n), u (N, E, 3), P (N, E, 3, n), *, eps,
    eps_out, sigma, sigma_out, validate, out)``, N ballistic trials on the linear
    plant v = P τ in one call (the lattice's compiled stretch).
    """

    def act(self, theta: Tensor, u: Tensor) -> Tensor: ...

    def observe(self, theta: Tensor, u: Tensor, tau: Tensor, v: Tensor, **par: Any) -> Tensor: ...

    def hold_torque(self, theta: Tensor) -> Tensor: ...

    def observe_hold(self, theta: Tensor, drift: Tensor, *, hold_time: float, **par: Any) -> None: ...

    def state_dict(self) -> dict[str, Any]: ...

    def load_state_dict(self, state: dict[str, Any]) -> Any: ...


class Trial(NamedTuple):
    """What one trial did, members together."""

    reading: Tensor  # (E, 3) the reading compared with the target: v, or the force f
    skipped: Tensor  # (E,) trials the learner skipped (the ‖v‖² rule)
    tau: Tensor  # (E, n) the command
    tau_hold: Tensor | None  # (E, n) the holding torque under it (None: none)


def _same(x: Tensor) -> Tensor:
    return x


def _noise(noise: Tensor | None, k: int) -> Tensor | None:
    """The standard normal numbers of reading k (0: the pulse's, 1: the hold's)."""
    return None if noise is None else noise[:, k]


def _gravity_parameters(par: dict[str, Any]) -> dict[str, Any]:
    return {"eps_out": par["eps_out"], "sigma_out": par["sigma_out"]}


class Task:
    """A trial's protocol; subclasses define :meth:`trial`."""

    name = "task"
    gravity = False  # the learner learns holding torques (its gravity pair)
    error_key = "velocity_error"  # the main measure of evaluations
    target_scale = 1.0  # targets are the stream's draws (in the unit ball) times this
    linear_readings = False  # a trainer reads the plant through its linear form, computed per block

    def __init__(self, gravity: bool = False, force_max: float = 10.0) -> None:
        self.gravity = bool(gravity)

    def __repr__(self) -> str:
        return f"{type(self).__name__}(gravity={self.gravity})"

    def targets(self, u: Tensor) -> Tensor:
        """The trial targets for the stream's draws u (the unit ball)."""
        return u

    def initial_matrix(self, arm) -> Callable[[Tensor], Tensor] | None:
        """The exact matrix at θ that a lattice's A_r starts near (13.8); None: A(θ)."""
        return None

    def fused_on(self, plant) -> bool:
        """Whether a stretch of trials may run as one ``learn_linear_`` call on this plant."""
        return False

    def trial(self, learner, plant, theta: Tensor, u: Tensor, par: dict[str, Any],
              noise: Tensor | None = None, guard: Callable[[Tensor], Tensor] = _same) -> Trial:  # fmt: skip
        """One trial at θ (E, n) with targets u (E, 3) and the learning parameters ``par``;
        ``noise`` (E, 2, 3) the standard normal numbers of the two readings; ``guard`` sees
        every command and reading before it is used (a trainer's divergence check)."""
        raise NotImplementedError


class Ballistic(Task):
    """Brief torque pulses that give the tip a desired velocity (the chapter's task)."""

    name = "ballistic"

    def fused_on(self, plant) -> bool:
        # v = P τ exactly, no noise; such a plant does not drift (its hold reads 0), so the
        # gravity step leaves g at 0 and the pulses run without it
        return callable(getattr(plant, "linear", None)) and not plant.simulated and plant.sensor_noise == 0

    def trial(self, learner, plant, theta, u, par, noise=None, guard=_same) -> Trial:
        tau_hold = None
        if self.gravity:
            tau_hold = guard(learner.hold_torque(theta))
            v_h = guard(plant.hold(theta, tau_hold, noise=_noise(noise, 1)))
            learner.observe_hold(theta, v_h, hold_time=plant.hold_time, **_gravity_parameters(par))
        tau = guard(learner.act(theta, u))
        v = guard(plant.pulse(theta, tau, tau_hold, noise=_noise(noise, 0)))
        return Trial(v, learner.observe(theta, u, tau, v, **par), tau, tau_hold)


class Compliant(Task):
    """The tip presses on a handle with a desired force f_d (docs/science.md §8); the lattice's
    A_r holds B_r ≈ Jᵀ(w_r). Targets are forces up to ``force_max`` [N]."""

    name = "compliant"
    error_key = "force_error"
    linear_readings = True

    def __init__(self, gravity: bool = False, force_max: float = 10.0) -> None:
        super().__init__(gravity)
        self.target_scale = float(force_max)

    def targets(self, u: Tensor) -> Tensor:
        return u * self.target_scale  # desired forces f_d, magnitudes uniform in [0, F_max]

    def initial_matrix(self, arm) -> Callable[[Tensor], Tensor]:
        return lambda th: arm.jacobian(th).mT  # B_r ≈ Jᵀ (§8)

    def trial(self, learner, plant, theta, u, par, noise=None, guard=_same) -> Trial:
        g_s = guard(learner.hold_torque(theta))
        f0 = guard(plant.hold(theta, g_s, noise=_noise(noise, 1)))
        if self.gravity:
            learner.observe_hold(theta, f0, hold_time=1.0, **_gravity_parameters(par))
        tau = guard(learner.act(theta, u))  # B_s f_d
        f = guard(plant.pulse(theta, tau, g_s, noise=_noise(noise, 0)))
        return Trial(f, learner.observe(theta, u, tau, f - f0, **par), tau, g_s)


TASKS: dict[str, type[Task]] = {"ballistic": Ballistic, "compliant": Compliant}
"""The tasks by the name a plant gives (``plant.task``)."""


def make_task(plant, *, learn_gravity: bool = False, force_max: float = 10.0) -> Task:
    """The task the plant's readings serve, learning gravity or not."""
    name = getattr(plant, "task", None)
    if name not in TASKS:
        raise ValueError(f"plant.task must be one of {', '.join(TASKS)}; got {name!r} ({plant!r})")
    return TASKS[name](gravity=learn_gravity, force_max=force_max)
