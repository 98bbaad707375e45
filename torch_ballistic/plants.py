"""Plants: what executes a trial and what a sensor reads (docs/science.md §6).

A plant takes the arm at rest at θ and a command, and reports what a sensor
measures. The learner never sees the plant's model, only its readings. Every
plant has the same two readings (:class:`Plant`), batched over any leading
dimensions, with the sensor's noise added inside the plant:

- ``pulse(theta, tau, tau_hold) -> v``: a command τ on top of a holding torque
  τ_hold [N·m] (for the ballistic plants τ is a torque pulse [N·m·s], torque τ/Δt
  for Δt, and v the tip velocity [m/s]);
- ``hold(theta, tau_hold) -> v_h``: the holding torque alone (for T_h: the drift
  that gravity leaves uncompensated).

A plant whose reading is affine in the torque also has ``linear(theta) -> (P, c)``,
reading = P τ + c (c None: 0), which lets a trainer compute P for many trials at once.
Each plant names the task its readings serve (``task``: ``"ballistic"`` or
``"compliant"``, see :mod:`torch_ballistic.tasks`), and :data:`PLANTS` is the one
registry of plants by name.

============  ==============================================================
``impulse``   the chapter's ideal model: v = J M⁻¹ τ (an instantaneous pulse, no
              gravity); the arm never drifts (v_h = 0)
``pulse``     the full equations of motion (13.1) with gravity, integrated in
              torch (any URDF arm, batched, differentiable): torque τ/Δt + τ_hold
              on [0, Δt] from rest, tip velocity at Δt; τ_hold alone for T_h
``mujoco``    the same commands run by MuJoCo on a model that MuJoCo builds from
              the same URDF; velocities read by a MuJoCo velocity sensor at the
              tip, not by this project's kinematics (an independent check)
``contact``   the tip held by a handle through a force sensor: the force f [N]
              that the joint torques press with (compliant motion, §8)
============  ==============================================================

Both simulated plants use classical Runge–Kutta with 16 steps per phase (step
Δt/16 during the pulse, T_h/16 while holding), so with the same arm they agree to
about 1e-8 relative at Δt = 20 ms on the default arm (a few 1e-7 on arms with full
inertia tensors; tested to 1e-6).

Optional sensor noise: Gaussian, standard deviation ``sensor_noise`` [m/s], on
every reading. Pass ``noise`` (standard normal numbers of the reading's shape) to
choose the draws, as :class:`~torch_ballistic.training.Trainer` does so that runs
are reproducible and resumable; otherwise they come from ``generator``.
"""

from __future__ import annotations

import copy
import math
import os
import threading
from typing import Protocol, runtime_checkable

import numpy as np
import torch
from torch import Tensor

from . import fastphysics
from .arm import Arm
from .mjmodel import NEGLIGIBLE as NEGLIGIBLE
from .mjmodel import _quiet_mujoco, mujoco_model

__all__ = [
    "Plant",
    "ImpulsePlant",
    "PulsePlant",
    "MujocoPlant",
    "ContactPlant",
    "Linearized",
    "PLANTS",
    "make_plant",
    "STEPS_PER_PHASE",
    "free_flight",
    "noiseless",
    "mujoco_model",
]


STEPS_PER_PHASE = 16
"""Runge–Kutta steps of the pulse and of the hold (both simulated plants)."""


@runtime_checkable
class Plant(Protocol):
    """What the trainer needs of a plant (see the module docstring); ``linear(theta) -> (P, c)``
    is optional, and a plant that has it also reads through ``read(v, noise)`` (its sensor)."""

    name: str
    arm: Arm  # the arm it moves (the measures evaluate its model)
    task: str  # the task its readings serve: "ballistic" (velocities) or "compliant" (forces)
    simulated: bool  # it integrates the equations of motion: measured on the plant too
    pulse_duration: float  # Δt [s]
    hold_time: float  # T_h [s]
    sensor_noise: float  # [m/s] (the contact plant: [N])

    def pulse(
        self, theta: Tensor, tau: Tensor, tau_hold: Tensor | None = None, *, noise: Tensor | None = None
    ) -> Tensor: ...

    def hold(self, theta: Tensor, tau_hold: Tensor | None, *, noise: Tensor | None = None) -> Tensor: ...


def _positive(value, name: str) -> float:
    if not isinstance(value, (int, float)) or isinstance(value, bool) or not (math.isfinite(value) and value > 0):
        raise ValueError(f"{name} must be a finite number > 0 [s], got {value!r}")
    return float(value)


class _Base:
    name = "plant"
    task = "ballistic"
    unit = "m/s"  # of the readings

    def __init__(
        self, arm: Arm, pulse_duration: float, hold_time: float | None, sensor_noise: float, generator
    ) -> None:
        if not isinstance(arm, Arm):
            raise TypeError(f"arm must be a torch_ballistic.Arm, got {type(arm).__name__}")
        if arm.n_joints < 3:
            raise ValueError(
                f"a plant needs an arm of at least 3 joints (the tip velocity has 3 components); this one has "
                f"{arm.n_joints}"
            )
        self.arm = arm
        # a simulated plant: the URDF's effort limits bound its commands, and an arm of more than
        # 3 joints is held by the robot's own model gravity compensation
        limits = arm.chain.effort
        bounded = self.simulated and not all(math.isinf(e) for e in limits)
        # (n,) the limits [N·m, N] that bound every command's torque; None for the impulse plant (its
        # pulse is instantaneous) and for an arm whose URDF gives no limits
        self.effort: Tensor | None = torch.tensor(limits, dtype=arm.dtype, device=arm.device) if bounded else None
        self._effort_np = None if self.effort is None else self.effort.cpu().double().numpy()
        self.compensates_gravity = self.simulated and arm.n_joints > 3
        self.pulse_duration = _positive(pulse_duration, "pulse_duration")
        self.hold_time = self.pulse_duration if hold_time is None else _positive(hold_time, "hold_time")
        if (
            not isinstance(sensor_noise, (int, float))
            or isinstance(sensor_noise, bool)
            or not (math.isfinite(sensor_noise) and sensor_noise >= 0)
        ):
            raise ValueError(f"sensor_noise must be a finite number >= 0 [{self.unit}], got {sensor_noise!r}")
        self.sensor_noise = float(sensor_noise)
        if generator is not None and not isinstance(generator, torch.Generator):
            raise TypeError(f"generator must be a torch.Generator or None, got {type(generator).__name__}")
        self.generator = generator

    def __repr__(self) -> str:
        return (
            f"{type(self).__name__}(Δt={self.pulse_duration:g} s, T_h={self.hold_time:g} s, "
            f"sensor_noise={self.sensor_noise:g} {self.unit})"
        )

    simulated = False  # a plant that integrates the equations of motion (pulse, mujoco)

    def _clip(self, torque: Tensor) -> Tensor:
        """torque clipped to ± the effort limits (there are some)."""
        return torch.minimum(torch.maximum(torque, -self.effort), self.effort)

    def saturated(self, tau: Tensor, tau_hold: Tensor | None = None) -> Tensor:
        """(...,) whether the pulse's torque τ/Δt + τ_hold exceeds the effort limit of any joint."""
        effort = self.effort
        if effort is None:
            return torch.zeros(tau.shape[:-1], dtype=torch.bool, device=tau.device)
        hold = torch.zeros_like(tau) if tau_hold is None else tau_hold
        return (hold.abs() > effort).any(-1) | ((tau / self.pulse_duration + self._clip(hold)).abs() > effort).any(-1)

    def _limited(self, ta: Tensor, hold: Tensor) -> tuple[Tensor, Tensor]:
        """The pulse and holding torque as the actuators deliver them: τ/Δt + τ_hold and
        τ_hold clipped to ± the effort limits (unchanged without limits)."""
        if self.effort is None:
            return ta, hold
        hold = self._clip(hold)
        total = self._clip(ta / self.pulse_duration + hold)
        return (total - hold) * self.pulse_duration, hold

    def _inputs(self, theta, tau, tau_hold):
        arm, n = self.arm, self.arm.n_joints
        named = [(theta, "theta", n), (tau, "tau", n)]
        if tau_hold is not None:
            named.append((tau_hold, "tau_hold", n))
        batch, flat = arm._broadcast(*named)
        th, ta = flat[0], flat[1]
        hold = flat[2] if tau_hold is not None else torch.zeros_like(th)
        ta, hold = self._limited(ta, hold)
        return batch, th, ta, hold

    def read(self, v: Tensor, noise: Tensor | None = None) -> Tensor:
        """The sensor's reading of the true value v: v plus its noise (``noise``: standard
        normal numbers of v's shape; else drawn from ``generator``)."""
        if self.sensor_noise == 0.0:
            return v
        if noise is None:
            noise = torch.randn(v.shape, generator=self.generator, dtype=v.dtype, device=v.device)
        elif not isinstance(noise, Tensor) or noise.shape != v.shape:
            got = tuple(noise.shape) if isinstance(noise, Tensor) else type(noise).__name__
            raise ValueError(
                f"noise must be standard normal numbers of the reading's shape {tuple(v.shape)}; got {got}"
            )
        return v + self.sensor_noise * noise.to(dtype=v.dtype, device=v.device)

    def pulse(
        self, theta: Tensor, tau: Tensor, tau_hold: Tensor | None = None, *, noise: Tensor | None = None
    ) -> Tensor:
        """The tip velocity [m/s] read after a torque pulse.

        The simulated plants clip the torque τ/Δt + τ_hold to the URDF's effort
        limits (:attr:`effort`).

        Args:
            theta: (..., n) the configuration the arm rests at [rad].
            tau: (..., n) the pulse [N·m·s] (its impulse; torque τ/Δt for Δt).
            tau_hold: (..., n) the holding torque during the pulse [N·m] (default 0).
            noise: standard normal numbers of the reading's shape (see the module).
        Returns:
            (..., 3) the reading; batch shapes broadcast.
        """
        batch, th, ta, hold = self._inputs(theta, tau, tau_hold)
        return self.read(self._pulse(th, ta, hold).reshape(*batch, 3), noise)

    def hold(self, theta: Tensor, tau_hold: Tensor | None, *, noise: Tensor | None = None) -> Tensor:
        """The tip velocity [m/s] read after holding τ_hold for T_h from rest.

        Args:
            theta: (..., n) [rad]; tau_hold: (..., n) [N·m] (None: no torque).
        Returns:
            (..., 3) the drift reading v_h.
        """
        batch, th, _, hold = self._inputs(theta, torch.zeros_like(theta), tau_hold)
        return self.read(self._hold(th, hold).reshape(*batch, 3), noise)


class ImpulsePlant(_Base):
    """The chapter's ideal arm: v = J M⁻¹ τ, no gravity, no drift.

    Its reading is linear, v = P(θ) τ with :meth:`linear`, which lets the
    trainer run many trials in one compiled call. Δt and T_h only label it.
    """

    name = "impulse"

    def __init__(self, arm: Arm, *, pulse_duration: float = 0.02, hold_time: float | None = None,
                 sensor_noise: float = 0.0, generator: torch.Generator | None = None) -> None:  # fmt: skip
        super().__init__(arm, pulse_duration, hold_time, sensor_noise, generator)

    def linear(self, theta: Tensor) -> tuple[Tensor, None]:
        """(P, None): P(θ) = J M⁻¹ (..., 3, n), v = P τ (:func:`torch_ballistic.fastphysics.arm_pulse_matrix`)."""
        return fastphysics.arm_pulse_matrix(self.arm, theta), None

    def _pulse(self, th, ta, hold):
        return self.arm.pulse_response(th, ta)

    def _hold(self, th, hold):
        return torch.zeros(th.shape[0], 3, dtype=th.dtype, device=th.device)


class PulsePlant(_Base):
    """The full equations of motion (13.1) with gravity, integrated in torch.

    Differentiable and batched; any URDF arm of 3 or more joints. See the module docstring.
    """

    name = "pulse"
    simulated = True

    def __init__(self, arm: Arm, *, pulse_duration: float = 0.02, hold_time: float | None = None,
                 sensor_noise: float = 0.0, generator: torch.Generator | None = None) -> None:  # fmt: skip
        super().__init__(arm, pulse_duration, hold_time, sensor_noise, generator)

    def _holding(self, hold: Tensor):
        """τ_hold, plus the model's g(θ) at every stage where the robot compensates gravity."""
        if not self.compensates_gravity:
            return hold
        arm = self.arm
        return lambda q: hold + arm.gravity_torque(q)

    def _pulse(self, th, ta, hold):
        traj = self.arm.simulate(th, ta, self.pulse_duration, steps_per_pulse=STEPS_PER_PHASE,
                                 hold=self._holding(hold))  # fmt: skip
        return traj.tip_velocity[traj.pulse_index]

    def _hold(self, th, hold):
        traj = self.arm.simulate(th, torch.zeros_like(th), self.hold_time, steps_per_pulse=STEPS_PER_PHASE,
                                 hold=self._holding(hold))  # fmt: skip
        return traj.tip_velocity[traj.pulse_index]


class MujocoPlant(_Base):
    """The arm run by MuJoCo (an independent simulator): see the module docstring.

    Readings of one command run in this thread; batches of ``batch_threshold`` or
    more run in MuJoCo's own threads (``mujoco.rollout``, ``threads`` of them,
    default the CPU count up to 8). Results do not depend on the thread count.
    Computes in float64 and returns the arm's dtype, on the arm's device. A command whose
    motion MuJoCo finds unstable reads NaN; MuJoCo's own warnings are silenced meanwhile
    (neither printed nor written to ``MUJOCO_LOG.TXT``).
    """

    name = "mujoco"
    batch_threshold = 64
    simulated = True

    def __init__(self, arm: Arm, *, pulse_duration: float = 0.02, hold_time: float | None = None,
                 sensor_noise: float = 0.0, generator: torch.Generator | None = None,
                 threads: int | None = None) -> None:  # fmt: skip
        super().__init__(arm, pulse_duration, hold_time, sensor_noise, generator)
        try:
            import mujoco
        except ImportError as exc:  # pragma: no cover - mujoco is a dependency
            raise ImportError("the 'mujoco' plant needs the mujoco package: pip install mujoco") from exc
        self._mj = mujoco
        self.model, self._qadr, self._dadr = mujoco_model(arm, self.pulse_duration / STEPS_PER_PHASE,
                                                          compensate_gravity=self.compensates_gravity)  # fmt: skip
        # one model per phase timestep (Δt/16 for the pulse, T_h/16 for the hold), made once
        self._models = {self.pulse_duration: self.model}
        if self.hold_time != self.pulse_duration:
            held = copy.copy(self.model)
            held.opt.timestep = self.hold_time / STEPS_PER_PHASE
            self._models[self.hold_time] = held
        self._data = mujoco.MjData(self.model)
        self._bad_qacc = self._data.warning[mujoco.mjtWarning.mjWARN_BADQACC]  # the MjData's own counter
        n = arm.n_joints  # the chain's joints are all the model's, in order: plain slices then
        self._in_order = bool(self.model.nq == self.model.nv == n and np.array_equal(self._qadr, np.arange(n))
                              and np.array_equal(self._dadr, np.arange(n)))  # fmt: skip
        if threads is not None and (not isinstance(threads, int) or isinstance(threads, bool) or threads < 1):
            raise ValueError(f"threads must be an int >= 1 or None, got {threads!r}")
        self.threads = threads or max(1, min(8, os.cpu_count() or 1))
        self._lock = threading.Lock()
        self._pool: list | None = None

    def _run(self, th: Tensor, torque: Tensor, duration: float) -> Tensor:
        """Tip velocity after ``duration`` of constant torque from rest: (B, n) → (B, 3)."""
        q = th.detach().to("cpu", torch.float64).numpy()
        f = torque.detach().to("cpu", torch.float64).numpy()
        return torch.from_numpy(self._simulate(q, f, duration)).to(dtype=self.arm.dtype, device=self.arm.device)

    def _simulate(self, q: np.ndarray, f: np.ndarray, duration: float) -> np.ndarray:
        """Readings (B, 3) after ``duration`` of the constant joint torques f (B, n) from rest at
        q (B, n): in this thread below ``batch_threshold`` commands, else in MuJoCo's threads.
        (The model's joints are the chain's alone, so q and f set every coordinate.)"""
        with self._lock, _quiet_mujoco(self._mj):
            return self._readings(q, f, duration)

    def _readings(self, q: np.ndarray, f: np.ndarray, duration: float) -> np.ndarray:
        """:meth:`_simulate`'s readings, the caller holding the lock and MuJoCo's warnings quiet
        (``_simulate`` itself, and the fused trials of :mod:`torch_ballistic.trialloop`)."""
        model = self._models[duration]
        if q.shape[0] >= self.batch_threshold:
            return self._rollout(model, q, f)
        out = np.empty((q.shape[0], 3))
        for b in range(q.shape[0]):
            out[b] = self._read_one(model, q[b], f[b])
        return out

    def _read_one(self, model, q: np.ndarray, f: np.ndarray) -> np.ndarray:
        """One reading (3,) of the constant torques f (n,) from rest at q (n,), in the reused MjData
        (the caller holds the lock and MuJoCo's warnings quiet): 16 steps, then the tip velocity
        sensor at the state reached; NaN where MuJoCo found the motion unstable (it resets its
        state then, and would read a velocity of that)."""
        d = self._data
        self._rest(d, self._bad_qacc, q, f)
        self._mj.mj_step(model, d, STEPS_PER_PHASE)
        self._mj.mj_forward(model, d)
        return self._sensed(d, self._bad_qacc, model)

    def _rest(self, d, bad, q: np.ndarray, f: np.ndarray) -> None:
        """The MjData ``d`` at rest at q under the constant torques f, its clock at 0 and its count
        ``bad`` of unstable accelerations (``d.warning[mjWARN_BADQACC]``) cleared: MuJoCo's reset
        leaves it at 1, so a count compared with the one before would miss every instability
        after the first."""
        d.time = 0.0
        if self._in_order:
            d.qpos[:] = q
            d.qfrc_applied[:] = f
        else:
            d.qpos[self._qadr] = q
            d.qfrc_applied[self._dadr] = f
        d.qvel[:] = 0.0
        bad.number = 0

    def _sensed(self, d, bad, model) -> np.ndarray:
        """The tip velocity sensor (3,) of ``d`` after a reading with ``model`` from :meth:`_rest`;
        NaN where MuJoCo found the motion unstable (the count ``bad`` raised, or its clock reset)."""
        if bad.number != 0 or not math.isclose(d.time, STEPS_PER_PHASE * model.opt.timestep, rel_tol=1e-9):
            return np.full(3, np.nan)
        return d.sensordata[:3].copy()

    def _rollout(self, m, q: np.ndarray, f: np.ndarray) -> np.ndarray:
        from mujoco import rollout

        mj = self._mj
        if self._pool is None:
            self._pool = [mj.MjData(m) for _ in range(self.threads)]
        B = q.shape[0]
        state = np.zeros((B, mj.mj_stateSize(m, mj.mjtState.mjSTATE_FULLPHYSICS)))
        state[:, 1 + self._qadr] = q  # FULLPHYSICS: time, qpos, qvel, …
        control = np.zeros((B, 1, m.nv))
        control[:, 0, self._dadr] = f
        # one more step: its sensor reading is taken at the state the first 16 reached
        spec = int(mj.mjtState.mjSTATE_QFRC_APPLIED)
        states, sensors = rollout.rollout(m, self._pool, state, control, control_spec=spec, nstep=STEPS_PER_PHASE + 1)
        out = sensors[:, STEPS_PER_PHASE, :3].copy()
        # MuJoCo resets a rollout whose motion turned unstable (its clock restarts): NaN there
        expected = (STEPS_PER_PHASE + 1) * m.opt.timestep
        out[~np.isclose(states[:, -1, 0], expected, rtol=1e-9, atol=0.0)] = np.nan
        return out

    def _pulse(self, th, ta, hold):
        return self._run(th, ta / self.pulse_duration + hold, self.pulse_duration)

    def _hold(self, th, hold):
        return self._run(th, hold, self.hold_time)

    def _direct(self, theta, tau, hold, duration: float, noise) -> Tensor | None:
        """Commands as (B, n) float64 CPU tensors of one shape, B < ``batch_threshold``, straight to
        MuJoCo in this thread (the trainer's per-trial readings): the pulses τ on the holding
        torques ``hold`` (None: none) when ``tau`` is given, else ``hold`` alone; None where the
        general path must run (any other input: it broadcasts, or says what is wrong). The same
        arithmetic as before this path was trimmed, so the same bits."""
        given = []  # (theta, tau, hold) as numpy arrays, None where not given
        for x in (theta, tau, hold):
            if x is not None and (x.__class__ is not Tensor or x.dtype is not torch.float64
                                  or x.device.type != "cpu" or x.requires_grad):  # fmt: skip
                return None
            given.append(None if x is None else x.numpy())
        arrays = [a for a in given if a is not None]
        shape = arrays[0].shape
        if (len(shape) != 2 or shape[1] != self.arm.n_joints or shape[0] >= self.batch_threshold
                or self.arm.dtype is not torch.float64 or any(a.shape != shape for a in arrays)):  # fmt: skip
            return None
        if not math.isfinite(sum(float(a.sum()) for a in arrays)):
            return None  # (a sum that overflows sends finite numbers the general way: the same readings)
        q, tau_np, hold_np = given
        return self.read(torch.from_numpy(self._simulate(q, self._forces(tau_np, hold_np), duration)), noise)

    def _forces(self, tau: np.ndarray | None, hold: np.ndarray | None) -> np.ndarray:
        """The constant joint torques of the direct path's commands: τ/Δt + τ_hold clipped as
        _Base._limited clips them (τ_hold first, then the sum), or τ_hold alone, clipped."""
        e = self._effort_np
        if tau is None:
            f = hold
        else:
            f = tau / self.pulse_duration
            if hold is None:
                f = f + 0.0  # the zero hold the general path adds (−0.0 becomes 0.0 there too)
            else:
                f = f + (hold if e is None else np.clip(hold, -e, e))
        return f if e is None else np.clip(f, -e, e)

    def pulse(
        self, theta: Tensor, tau: Tensor, tau_hold: Tensor | None = None, *, noise: Tensor | None = None
    ) -> Tensor:
        if self.arm.device.type == "cpu" and isinstance(tau, Tensor):
            v = self._direct(theta, tau, tau_hold, self.pulse_duration, noise)
            if v is not None:
                return v
        return super().pulse(theta, tau, tau_hold, noise=noise)

    pulse.__doc__ = _Base.pulse.__doc__

    def hold(self, theta: Tensor, tau_hold: Tensor | None, *, noise: Tensor | None = None) -> Tensor:
        if tau_hold is not None and self.arm.device.type == "cpu":
            v = self._direct(theta, None, tau_hold, self.hold_time, noise)
            if v is not None:
                return v
        return super().hold(theta, tau_hold, noise=noise)

    hold.__doc__ = _Base.hold.__doc__


class ContactPlant(_Base):
    """The tip holds a handle fixed to the table through a 3-axis force sensor (rigid,
    static contact; docs/science.md §8): joint torques τ give the force the tip exerts,

        f = J(θ)⁻ᵀ (τ − g(θ))    [N],   i.e.  τ = g(θ) + J(θ)ᵀ f,

    read with optional Gaussian noise (``sensor_noise`` [N]). Any URDF arm of 3 joints
    (J square). Its readings: ``pulse(θ, τ, τ_hold)`` the force under τ_hold + τ,
    ``hold(θ, τ_hold)`` the force under τ_hold alone. The reading is affine in τ,
    f = Q τ + c with Q = J⁻ᵀ, c = −J⁻ᵀ g(θ) (:meth:`linear`), which lets a trainer
    compute Q and c for many trials at once. Δt and T_h only label it.
    """

    name = "contact"
    task = "compliant"
    unit = "N"

    def __init__(self, arm: Arm, *, pulse_duration: float = 0.02, hold_time: float | None = None,
                 sensor_noise: float = 0.0, generator: torch.Generator | None = None) -> None:  # fmt: skip
        if isinstance(arm, Arm) and arm.n_joints != 3:
            raise ValueError(
                f"the contact plant needs an arm of 3 joints (f = J⁻ᵀ (τ − g), J 3 × 3); this one has {arm.n_joints}"
            )
        super().__init__(arm, pulse_duration, hold_time, sensor_noise, generator)

    def __repr__(self) -> str:
        return f"ContactPlant(sensor_noise={self.sensor_noise:g} N)"

    def linear(self, theta: Tensor) -> tuple[Tensor, Tensor]:
        """(Q, c) with f = Q τ + c: Q = J⁻ᵀ (..., 3, 3), c = −J⁻ᵀ g(θ) (..., 3) [N]."""
        arm = self.arm
        JT = arm.jacobian(theta).mT
        Q = torch.linalg.inv(JT)
        c = (Q @ arm.gravity_torque(theta).unsqueeze(-1)).squeeze(-1)
        return Q, -c

    def _force(self, th: Tensor, torque: Tensor) -> Tensor:
        JT = self.arm.jacobian(th).mT
        return torch.linalg.solve(JT, (torque - self.arm.gravity_torque(th)).unsqueeze(-1)).squeeze(-1)

    def _pulse(self, th, ta, hold):
        return self._force(th, hold + ta)

    def _hold(self, th, hold):
        return self._force(th, hold)


class Linearized:
    """A plant's readings from its linear form at one θ, computed beforehand: reading =
    P (τ_hold + τ) + c, plus the plant's sensor noise. What a trainer reads when it computed
    ``plant.linear`` for a block of trials at once."""

    def __init__(self, plant, P: Tensor, c: Tensor | None) -> None:
        self.plant, self.P, self.c = plant, P, c

    hold_time = property(lambda self: self.plant.hold_time)

    def _reading(self, torque: Tensor, noise: Tensor | None) -> Tensor:
        x = (self.P @ torque.unsqueeze(-1)).squeeze(-1)
        return self.plant.read(x if self.c is None else x + self.c, noise)

    def pulse(self, theta: Tensor, tau: Tensor, tau_hold: Tensor | None = None, *,
              noise: Tensor | None = None) -> Tensor:  # fmt: skip
        return self._reading(tau if tau_hold is None else tau_hold + tau, noise)

    def hold(self, theta: Tensor, tau_hold: Tensor | None, *, noise: Tensor | None = None) -> Tensor:
        return self._reading(torch.zeros_like(theta) if tau_hold is None else tau_hold, noise)


PLANTS: dict[str, type] = {
    "impulse": ImpulsePlant,
    "pulse": PulsePlant,
    "mujoco": MujocoPlant,
    "contact": ContactPlant,
}
"""The registry of plants by name (what ``TrainConfig.plant`` names): a new plant is a class
with the :class:`Plant` readings and one line here."""


def noiseless(reading, *args: Tensor) -> Tensor:
    """``reading(*args)`` of a plant (``plant.pulse``, ``plant.hold``)
    without its sensor noise: what the measures of a learner use."""
    plant = reading.__self__
    if not plant.sensor_noise:
        return reading(*args)
    batch = torch.broadcast_shapes(*(a.shape[:-1] for a in args if a is not None))
    return reading(*args, noise=torch.zeros((*batch, 3), dtype=args[0].dtype, device=args[0].device))


def make_plant(
    name: str,
    arm: Arm,
    *,
    pulse_duration: float = 0.02,
    hold_time: float | None = None,
    sensor_noise: float = 0.0,
    generator: torch.Generator | None = None,
):
    """The plant called ``name`` (one of :data:`PLANTS`) for the arm (``sensor_noise`` in the
    unit of its readings: m/s, or N for ``contact``)."""
    if name not in PLANTS:
        raise ValueError(f"plant must be one of {', '.join(PLANTS)}; got {name!r}")
    return PLANTS[name](arm, pulse_duration=pulse_duration, hold_time=hold_time, sensor_noise=sensor_noise,
                        generator=generator)  # fmt: skip


@torch.no_grad()
def free_flight(
    lattice,
    arm: Arm,
    theta: Tensor,
    u: Tensor,
    *,
    pulse_duration: float,
    flight_time: float = 0.3,
    dt: float = 0.01,
    compensate: bool | Tensor = True,
) -> Tensor:
    """Tip paths of the arm coasting after the lattice's pulses (docs/science.md §7).

    From rest at θ the pulse τ = A_s u (13.4) acts for Δt, then the arm flies freely
    for ``flight_time``; with ``compensate`` the holding torque g of the current
    winner (``lattice.hold_torque`` at the current θ) acts throughout, without it
    none. Simulated with the torch equations of motion (the ``pulse`` plant's).

    Args:
        lattice: a single lattice (``ensemble=None``) whose w, A, g are used.
        arm: the arm (3 joints).
        theta: (B, 3) start configurations [rad]; u: (B, 3) desired velocities [m/s].
        pulse_duration: Δt [s]; flight_time: [s] after the pulse; dt: step of the flight.
        compensate: hold the learned torques (True) or none (False); or a (B,) bool
            tensor that chooses per path.
    Returns:
        (T, B, 3) tip positions [m] from t = 0 to Δt + flight_time.
    """
    if getattr(lattice, "ensemble", "") is not None:
        raise ValueError("free_flight takes a single lattice (ensemble=None); copy one member's w, A, g into one")
    tau = lattice(theta, u)
    if isinstance(compensate, Tensor):
        mask = compensate.to(device=theta.device, dtype=theta.dtype).reshape(-1, 1)
        hold = lambda q: lattice.hold_torque(q).to(q.dtype) * mask  # noqa: E731
    else:
        hold = (lambda q: lattice.hold_torque(q).to(q.dtype)) if compensate else None
    T = _positive(pulse_duration, "pulse_duration")
    traj = arm.simulate(theta, tau, T, t_end=T + _positive(flight_time, "flight_time"), dt=dt,
                        steps_per_pulse=STEPS_PER_PHASE, hold=hold)  # fmt: skip
    return traj.tip
