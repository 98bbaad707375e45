"""Rigid-body dynamics of a serial arm, in torch.

- :func:`mass_matrix_from_frames`: M(θ) = Σ_links m Jᵥᵀ Jᵥ + J_ωᵀ R I Rᵀ J_ω from
  one forward-kinematics pass over all frames.
- :func:`rnea`: recursive Newton–Euler inverse dynamics (Luh, Walker & Paul
  1980), τ = M θ̈ + C(θ, θ̇) θ̇ + g(θ), equation (13.1) in joint space.
- :func:`forward_dynamics`: θ̈ = M⁻¹ (τ − C θ̇ − g) (Walker & Orin's method 1:
  the bias by Newton–Euler, then a solve with M).
- :func:`simulate`: Runge–Kutta integration through a finite torque pulse.

The functions take the arm's :class:`~torch_ballistic.chain.Chain` (joint axes
and types, masses, centres of mass, inertia tensors) and the frames of one
forward-kinematics pass, ``R: (F, B, 3, 3)`` orientations and ``o: (F, B, 3)``
origins [m] (:meth:`Arm.frames <torch_ballistic.arm.Arm.frames>`, computed by
pytorch-kinematics); :func:`simulate` takes the forward-kinematics function
itself.  Inputs are flat and validated, ``(B, n)``:
:class:`~torch_ballistic.arm.Arm` does the checking and reshaping.  Everything
is in the base (world) frame.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass

import torch

from .chain import Chain, joint_axes, point_jacobian, tip_jacobian

Frames = Callable[[torch.Tensor], tuple[torch.Tensor, torch.Tensor]]
"""Forward kinematics of all frames: theta (B, n) -> R (F, B, 3, 3), o (F, B, 3) [m]."""

__all__ = [
    "Frames",
    "Trajectory",
    "mass_matrix_from_frames",
    "impulse_matrix",
    "pulse_matrix",
    "rnea",
    "forward_dynamics",
    "simulate",
]


def _cross(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    return torch.linalg.cross(a, b, dim=-1)


def mass_matrix_from_frames(
    chain: Chain,
    R: torch.Tensor,
    o: torch.Tensor,
    *,
    axes: tuple[list[torch.Tensor], list[torch.Tensor]] | None = None,
    tip_jacobian: torch.Tensor | None = None,
) -> torch.Tensor:
    """Joint-space inertia matrix from the frames of one FK pass.

    M = Σ_l m_l Jᵥ,ₗᵀ Jᵥ,ₗ + J_ω,ₗᵀ (R_l I_l R_lᵀ) J_ω,ₗ, where Jᵥ,ₗ is the linear
    Jacobian of link l's centre of mass and J_ω,ₗ its angular Jacobian.  The
    linear terms are one batched product Gᵀ G with G the stacked √m_l Jᵥ,ₗ.

    Args:
        chain: the arm's chain.
        R: (F, B, 3, 3) frame orientations; o: (F, B, 3) frame origins [m].
        axes: the joints' world axes and origins, ``joint_axes(chain, R, o)``,
            if already computed.
        tip_jacobian: (B, 3, n) the tip's Jacobian, reused for a body whose
            centre of mass is the tip.
    Returns:
        (B, n, n) M(θ) [kg·m² for revolute joints, kg for prismatic ones].
    """
    zs, ps = axes if axes is not None else joint_axes(chain, R, o)
    blocks = []
    for i, body in enumerate(chain.bodies):
        k = body.frame
        if any(body.com):
            x = o[k] + (R[k] * chain.body_com[i]).sum(-1)  # o + R c_local
            Jv = point_jacobian(chain, zs, ps, x, k)
        elif k == chain.tip_frame and tip_jacobian is not None:
            Jv = tip_jacobian
        else:
            Jv = point_jacobian(chain, zs, ps, o[k], k)
        blocks.append(Jv * math.sqrt(body.mass))  # (B, 3, n)
    G = torch.cat(blocks, dim=-2) if len(blocks) > 1 else blocks[0]  # (B, 3L, n)
    M = G.transpose(-1, -2) @ G
    if chain.has_rotational_inertia:
        for i, body in enumerate(chain.bodies):
            if not any(any(row) for row in body.inertia):
                continue
            k = body.frame
            cols = [
                zs[j] if (chain.revolute[j] and f <= k) else torch.zeros_like(zs[j])
                for j, f in enumerate(chain.dof_frames)
            ]
            Jw = torch.stack(cols, dim=-1)  # (B, 3, n)
            Iw = R[k] @ chain.body_inertia[i] @ R[k].transpose(-1, -2)  # (B, 3, 3)
            M = M + Jw.transpose(-1, -2) @ Iw @ Jw
    return M


def impulse_matrix(J: torch.Tensor, M: torch.Tensor) -> torch.Tensor:
    """A(θ) of τ = A v: the torque pulse per tip velocity, for the tip at rest at θ.

    For n = 3 joints, A = M J⁻¹ of equation (13.3); for n > 3, A = Jᵀ (J M⁻¹ Jᵀ)⁻¹,
    the pulse of least kinetic energy ½ τᵀ M⁻¹ τ (the dynamically consistent inverse).

    Args: J: (B, 3, n) tip Jacobian; M: (B, n, n) mass matrix, at θ.
    Returns: (B, n, 3) [kg·m].
    """
    if J.shape[-1] == 3:
        # A = M J⁻¹  ⇔  Jᵀ Aᵀ = Mᵀ = M
        return torch.linalg.solve(J.transpose(-1, -2), M).transpose(-1, -2)
    X = torch.linalg.solve(M, J.transpose(-1, -2))  # (B, n, 3) M⁻¹ Jᵀ
    L = J @ X  # (B, 3, 3) J M⁻¹ Jᵀ, symmetric positive definite
    return torch.linalg.solve(L, J).transpose(-1, -2)  # Jᵀ L⁻¹ (L symmetric)


def pulse_matrix(J: torch.Tensor, M: torch.Tensor) -> torch.Tensor:
    """P(θ) = J M⁻¹ of v = P τ: the tip velocity per unit torque pulse.

    Args: J: (B, 3, n) tip Jacobian; M: (B, n, n) mass matrix, at θ.
    Returns: (B, 3, n) (by a linear solve, not an explicit inverse).
    """
    # P = J M⁻¹  ⇔  M Pᵀ = Jᵀ  (M symmetric)
    return torch.linalg.solve(M, J.transpose(-1, -2)).transpose(-1, -2)


def rnea(
    chain: Chain,
    R: torch.Tensor,
    o: torch.Tensor,
    dtheta: torch.Tensor,
    ddtheta: torch.Tensor,
    gravity: torch.Tensor,
) -> torch.Tensor:
    """Recursive Newton–Euler inverse dynamics in the base frame.

    Forward pass (frames k = 1 … F−1, parent k−1, r = o_k − o_{k−1}):
        revolute:  ω_k = ω_p + z θ̇,  ω̇_k = ω̇_p + z θ̈ + ω_p × z θ̇
        prismatic: ω_k = ω_p, ω̇_k = ω̇_p, a_k += 2 ω_p × z ḋ + z d̈
        a_k = a_p + ω̇_p × r + ω_p × (ω_p × r),   a_0 = −g (gravity)
        a_c = a_k + ω̇_k × ρ + ω_k × (ω_k × ρ),   ρ = com − o_k
        f_k = m a_c,   n_k = I ω̇_k + ω_k × I ω_k     (I = R I_local Rᵀ)
    Backward pass (moments about o_k):
        F_k = f_k + F_{k+1},  N_k = n_k + ρ × f_k + N_{k+1} + (o_{k+1} − o_k) × F_{k+1}
        τ = z · N_k (revolute) or z · F_k (prismatic).

    Args:
        chain: the arm's chain.
        R: (F, B, 3, 3) frame orientations; o: (F, B, 3) frame origins [m], at θ.
        dtheta, ddtheta: (B, n) joint velocities [rad/s or m/s] and accelerations [rad/s² or m/s²].
        gravity: (3,) gravitational acceleration in the base frame [m/s²].
    Returns:
        (B, n) τ = M θ̈ + C θ̇ + g [N·m or N].
    """
    F, B = o.shape[0], o.shape[1]
    zero = torch.zeros(B, 3, dtype=dtheta.dtype, device=dtheta.device)
    w, dw = zero, zero
    a = (-gravity).expand(B, 3)
    body_of = {f: i for i, f in enumerate(chain.body_frames)}
    rotational = chain.has_rotational_inertia
    forces: list[tuple[torch.Tensor, torch.Tensor] | None] = [None] * F
    axes_w: list[torch.Tensor | None] = [None] * F
    for k in range(F):
        if k > 0:
            r = o[k] - o[k - 1]
            a = a + _cross(dw, r) + _cross(w, _cross(w, r))
            j = chain.frame_dof[k]
            if j >= 0:
                z = (R[k] * chain.axes[j]).sum(-1)  # (B, 3)
                axes_w[k] = z
                qd, qdd = dtheta[:, j : j + 1], ddtheta[:, j : j + 1]
                if chain.revolute[j]:
                    dw = dw + z * qdd + _cross(w, z * qd)
                    w = w + z * qd
                else:
                    a = a + 2.0 * _cross(w, z * qd) + z * qdd
        i = body_of.get(k)
        if i is not None:
            rho = (R[k] * chain.body_com[i]).sum(-1)  # (B, 3) R c_local
            ac = a + _cross(dw, rho) + _cross(w, _cross(w, rho))
            f = chain.body_mass[i] * ac
            n = _cross(rho, f)
            if rotational:
                Iw = R[k] @ chain.body_inertia[i] @ R[k].transpose(-1, -2)  # (B, 3, 3)
                n = n + (Iw @ dw.unsqueeze(-1)).squeeze(-1) + _cross(w, (Iw @ w.unsqueeze(-1)).squeeze(-1))
            forces[k] = (f, n)
    tau = [zero[:, 0]] * chain.n_joints
    Fc, Nc = zero, zero  # force/moment that frame k+1 and beyond exert, about o_{k+1}
    for k in range(F - 1, 0, -1):
        if k < F - 1:
            Nc = Nc + _cross(o[k + 1] - o[k], Fc)  # move the moment to o_k
        if forces[k] is not None:
            f, n = forces[k]
            Fc, Nc = Fc + f, Nc + n
        j = chain.frame_dof[k]
        if j >= 0:
            z = axes_w[k]
            tau[j] = ((Nc if chain.revolute[j] else Fc) * z).sum(-1)
    return torch.stack(tau, dim=-1)


def forward_dynamics(
    chain: Chain,
    R: torch.Tensor,
    o: torch.Tensor,
    dtheta: torch.Tensor,
    tau: torch.Tensor,
    gravity: torch.Tensor,
) -> torch.Tensor:
    """θ̈ = M(θ)⁻¹ (τ − C(θ, θ̇) θ̇ − g(θ)).

    Args:
        chain: the arm's chain.
        R: (F, B, 3, 3) frame orientations; o: (F, B, 3) frame origins [m], at θ.
        dtheta: (B, n) joint velocities; tau: (B, n) joint torques [N·m or N].
        gravity: (3,) gravitational acceleration in the base frame [m/s²].
    Returns:
        (B, n) joint accelerations [rad/s² or m/s²].
    """
    bias = rnea(chain, R, o, dtheta, torch.zeros_like(dtheta), gravity)
    M = mass_matrix_from_frames(chain, R, o)
    return torch.linalg.solve(M, (tau - bias).unsqueeze(-1)).squeeze(-1)


@dataclass
class Trajectory:
    """A simulated motion.

    Attributes:
        t: (T,) times [s], t[0] = 0.
        theta, dtheta: (T, ..., n) joint values and velocities.
        tip, tip_velocity: (T, ..., 3) end-effector position [m] and velocity [m/s].
        pulse_index: index into t where the pulse ends (t = Δt).
    """

    t: torch.Tensor
    theta: torch.Tensor
    dtheta: torch.Tensor
    tip: torch.Tensor
    tip_velocity: torch.Tensor
    pulse_index: int


def _rk4_step(
    chain: Chain,
    frames: Frames,
    gravity: torch.Tensor,
    th: torch.Tensor,
    dth: torch.Tensor,
    torque,
    h: float,
    hold=None,
):
    def f(q, qd):
        R, o = frames(q)
        total = torque if hold is None else torque + (hold(q) if callable(hold) else hold)
        return qd, forward_dynamics(chain, R, o, qd, total, gravity)

    k1q, k1v = f(th, dth)
    k2q, k2v = f(th + 0.5 * h * k1q, dth + 0.5 * h * k1v)
    k3q, k3v = f(th + 0.5 * h * k2q, dth + 0.5 * h * k2v)
    k4q, k4v = f(th + h * k3q, dth + h * k3v)
    th = th + h / 6.0 * (k1q + 2 * k2q + 2 * k3q + k4q)
    dth = dth + h / 6.0 * (k1v + 2 * k2v + 2 * k3v + k4v)
    return th, dth


def simulate(
    chain: Chain,
    frames: Frames,
    gravity: torch.Tensor,
    theta: torch.Tensor,
    dtheta: torch.Tensor,
    tau: torch.Tensor,
    pulse_duration: float,
    batch: tuple[int, ...],
    *,
    t_end: float | None = None,
    steps_per_pulse: int = 16,
    dt: float | None = None,
    hold: torch.Tensor | Callable[[torch.Tensor], torch.Tensor] | None = None,
) -> Trajectory:
    """Integrate (13.1) with torque τ/Δt + τ_hold on [0, Δt], then τ_hold alone to ``t_end``.

    Classical Runge–Kutta: ``steps_per_pulse`` steps during the pulse, then
    steps of ``dt`` (default Δt / steps_per_pulse), the last one shortened to
    end at ``t_end``. The holding torque τ_hold is a constant (B, n) tensor, or a
    function of the configuration (B, n) → (B, n) evaluated at every Runge–Kutta
    stage (e.g. a learned gravity compensation looked up at the current θ).

    Args:
        chain: the arm's chain.
        frames: forward kinematics of all frames (:meth:`Arm.frames <torch_ballistic.arm.Arm.frames>`).
        gravity: (3,) gravitational acceleration in the base frame [m/s²].
        theta, dtheta: (B, n) start configuration and velocities; tau: (B, n) pulse [N·m·s].
        pulse_duration: Δt > 0 [s].
        batch: the shape B unflattens to in the result.
        t_end: end time [s], >= Δt (default Δt).
        steps_per_pulse: RK4 steps during the pulse.
        dt: step of the free phase [s].
        hold: τ_hold [N·m], constant or a function of θ; default none.
    Returns:
        :class:`Trajectory`.
    """
    if not isinstance(pulse_duration, (int, float)) or not (pulse_duration > 0 and math.isfinite(pulse_duration)):
        raise ValueError(f"pulse_duration must be a finite number > 0 [s], got {pulse_duration!r}")
    if not isinstance(steps_per_pulse, int) or steps_per_pulse < 1:
        raise ValueError(f"steps_per_pulse must be an int >= 1, got {steps_per_pulse!r}")
    t_end = float(pulse_duration) if t_end is None else t_end
    if not (math.isfinite(t_end) and t_end >= pulse_duration):
        raise ValueError(f"t_end must be >= pulse_duration = {pulse_duration}, got {t_end!r}")
    h_pulse = pulse_duration / steps_per_pulse
    h_free = h_pulse if dt is None else dt
    if not (h_free > 0 and math.isfinite(h_free)):
        raise ValueError(f"dt must be a finite number > 0 [s], got {dt!r}")

    n_free = math.ceil((t_end - pulse_duration) / h_free - 1e-9)
    times, ths, dths = [0.0], [theta], [dtheta]
    th, dth = theta, dtheta
    torque = tau / pulse_duration
    for i in range(steps_per_pulse):
        th, dth = _rk4_step(chain, frames, gravity, th, dth, torque, h_pulse, hold)
        times.append((i + 1) * h_pulse)
        ths.append(th)
        dths.append(dth)
    zero = torch.zeros_like(tau)
    t = float(pulse_duration)
    for _ in range(n_free):
        h = min(h_free, t_end - t)
        th, dth = _rk4_step(chain, frames, gravity, th, dth, zero, h, hold)
        t += h
        times.append(t)
        ths.append(th)
        dths.append(dth)

    theta_t = torch.stack(ths)  # (T, B, n)
    dtheta_t = torch.stack(dths)
    T, B, n = theta_t.shape
    flat = theta_t.reshape(T * B, n)
    R, o = frames(flat)
    tip = o[chain.tip_frame]
    J = tip_jacobian(chain, R, o)  # (T*B, 3, n)
    vel = (J @ dtheta_t.reshape(T * B, n, 1)).squeeze(-1)
    return Trajectory(
        t=torch.tensor(times, dtype=theta.dtype, device=theta.device),
        theta=theta_t.reshape(T, *batch, n),
        dtheta=dtheta_t.reshape(T, *batch, n),
        tip=tip.reshape(T, *batch, 3),
        tip_velocity=vel.reshape(T, *batch, 3),
        pulse_index=steps_per_pulse,
    )
