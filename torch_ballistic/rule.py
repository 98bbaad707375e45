"""The learning rule of Chapter 13 as plain torch functions (equations 13.4–13.8).

Every function works on an ensemble of E lattices of R sites at once, member first:

- w (E, R, n): the joint configuration w_r of every site;
- A (E, R, m, k): the matrix A_r that turns a desired tip velocity u into a torque pulse;
- g (E, R, m): the learned holding torque g_r (the gravity rule below);
- s (E,) or (E, B): winning sites; d2 (E, R): squared lattice distances ‖r − s‖² to s.

The chapter's equations, as written here:

- winner: s = argmin_r ‖w_r − θ‖ (joint space, ties to the lowest index);
- (13.4) τ = A_s u, the torque pulse of the winner;
- (13.5) A* = A_s + ε′/‖v‖² (τ − A_s v) vᵀ, the error-correction target of the trial
  that produced the tip velocity v (A* = A_s when ‖v‖² ≤ :data:`SKIP_THRESHOLD`);
- (13.6) w_r ← w_r + ε h_rs (θ − w_r),
- (13.7) A_r ← A_r + h′_rs (A* − A_r), with h_rs = exp(−‖r − s‖² / (2σ²)) and h′_rs
  likewise with σ′ (σ = 0: h_rs = δ_rs);
- (13.8) A_r = A(w_r) + α ‖A(w_r)‖_F η, η uniform in [−1, 1] per element, the initial map.

The gravity rule is this project's (docs/science.md §7): the arm rests at θ holding g_s
and drifts to v_h in the hold time T_h, then g* = g_s − ε′ A_s v_h / T_h and
g_r ← g_r + h′_rs (g* − g_r).

The numba kernels (``torch_ballistic._kernels``) run the same rule on the CPU under
the same names; they take their constants from here.
"""

from __future__ import annotations

import math

import torch
from torch import Tensor

__all__ = [
    "AXIS_FLOOR",
    "BAD_INPUT",
    "BAD_PARAMETER",
    "OK",
    "SKIP_THRESHOLD",
    "WEIGHT_FLOOR",
    "a_star",
    "coefficient",
    "distances2",
    "gravity_",
    "grid",
    "grid_distances2",
    "initial_matrices",
    "initial_state",
    "learn_",
    "rule_",
    "torque",
    "winner",
]

#: A trial with ‖v‖² at or below this teaches A nothing (docs/science.md §3, step 4).
SKIP_THRESHOLD = 1e-12

#: The kernels take neighbourhood weights below this as 0 (see :mod:`torch_ballistic.compiled`).
WEIGHT_FLOOR = 1e-24
#: An axis factor of a separable neighbourhood below exp(AXIS_FLOOR) makes every product below the floor.
AXIS_FLOOR = math.log(WEIGHT_FLOOR)

# status codes of the kernels
OK = 0
BAD_INPUT = 1  # a non-finite value in θ, u, τ, v or P
BAD_PARAMETER = 2  # a parameter out of range (ε ∉ [0, 1], or ε′, σ, σ′ < 0, or non-finite)


def grid(shape: tuple[int, ...]) -> Tensor:
    """(R, d) integer coordinates of the sites, row-major (last index fastest)."""
    axes = [torch.arange(n) for n in shape]
    return torch.stack(torch.meshgrid(*axes, indexing="ij"), dim=-1).reshape(-1, len(shape))


def grid_distances2(grid: Tensor, s: Tensor, dtype: torch.dtype, table: Tensor | None = None) -> Tensor:
    """(*s.shape, R) squared lattice distances ‖r − s‖² to the sites s, from the (R, R) ``table``
    where there is one."""
    if table is not None:
        return table[s]
    return (grid - grid[s][..., None, :]).square().sum(-1).to(dtype)


def distances2(w: Tensor, theta: Tensor) -> Tensor:
    """(E, B, R) squared joint-space distances ‖w_r − θ_b‖² for w (E, R, n), theta (E|1, B, n),
    summed over the joints in order (as the kernels sum)."""
    d2 = (w[:, None, :, 0] - theta[:, :, None, 0]).square()
    for j in range(1, w.shape[-1]):
        d2 += (w[:, None, :, j] - theta[:, :, None, j]).square()
    return d2


def winner(w: Tensor, theta: Tensor) -> Tensor:
    """(E, B) winners s = argmin_r ‖w_r − θ_b‖ for w (E, R, n), theta (E|1, B, n), ties to the
    lowest index."""
    return distances2(w, theta).argmin(-1)


def torque(A_s: Tensor, u: Tensor) -> Tensor:
    """(13.4) τ = A_s u for A_s (..., m, k) and u (..., k)."""
    return (A_s * u[..., None, :]).sum(-1)


def coefficient(sigma, dtype: torch.dtype):
    """c = −1 / (2σ²), so that h = exp(c ‖r − s‖²); σ = 0 gives c = −max finite.

    With c finite, c · 0 = 0 at the winner (h = 1) and c · d² = −inf elsewhere (h = 0):
    h = δ_rs without NaNs. A float for a python σ, a tensor like σ otherwise."""
    cmax = torch.finfo(dtype).max
    if isinstance(sigma, Tensor):
        return torch.div(-0.5, sigma.square()).clamp_(min=-cmax)
    s2 = sigma * sigma
    return max(-0.5 / s2, -cmax) if s2 > 0 else -cmax


def a_star(A_s: Tensor, tau: Tensor, v: Tensor, eps_out) -> tuple[Tensor, Tensor]:
    """(13.5) A* = A_s + ε′/‖v‖² (τ − A_s v) vᵀ, and A* = A_s where ‖v‖² ≤ SKIP_THRESHOLD.

    A_s (E, m, k), tau (E|1, m), v (E|1, k), ε′ a float or (E|1, 1). Returns A* (E, m, k)
    and the skip flags (E|1, 1)."""
    vv = (v * v).sum(-1, keepdim=True)  # (E|1, 1) ‖v‖²
    skipped = vv <= SKIP_THRESHOLD
    # torch.div rounds once for a python ε′ too (``ε′ / vv`` would compute ε′ · (1/vv)),
    # so python-number and tensor parameters give bit-identical results.
    gain = torch.div(eps_out, vv).masked_fill_(skipped, 0.0)  # ε′/‖v‖²
    v_row = v[:, None, :]
    error = tau - torque(A_s, v)  # τ − A_s v
    return torch.addcmul(A_s, (error * gain)[:, :, None], v_row), skipped


def rule_(w: Tensor, A: Tensor, s: Tensor, d2: Tensor, theta: Tensor, tau: Tensor, v: Tensor, eps, eps_out, sigma,
          sigma_out, base: Tensor | None = None) -> Tensor:  # fmt: skip
    """(13.5)–(13.7) in place for the winners s (E,) with their lattice distances d2 (E, R).

    theta (E|1, n), tau (E|1, m), v (E|1, k); the parameters floats or (E|1, 1) tensors,
    checked already; ``base`` (E, m, k): the matrix A* starts from instead of A_s (an
    interpolating readout's A(θ), docs/science.md §11). Returns the (E,) skip flags."""
    E, R = d2.shape
    members = torch.arange(E, device=s.device)
    A_star, skipped = a_star(A[members, s] if base is None else base, tau, v, eps_out)
    h = torch.mul(d2, coefficient(sigma, w.dtype)).exp_()  # (E, R) h_rs
    h_out = torch.mul(d2, coefficient(sigma_out, w.dtype)).exp_()  # (E, R) h′_rs
    w.lerp_(theta[:, None, :], (h * eps).view(E, R, 1))  # (13.6)
    A.lerp_(A_star[:, None], h_out.view(E, R, 1, 1))  # (13.7)
    return skipped.view(-1).expand(E)


def gravity_(g: Tensor, A: Tensor, s: Tensor, d2: Tensor, drift: Tensor, eps_out, sigma_out,
             inv_hold: float) -> None:  # fmt: skip
    """The gravity rule in place: g* = g_s − ε′ A_s v_h / T_h, g_r ← g_r + h′_rs (g* − g_r).

    s (E,) the winners of the rest configurations, d2 (E, R) their lattice distances, drift
    (E|1, k) the drift v_h; ε′, σ′ floats or (E|1, 1) tensors; inv_hold = 1 / T_h."""
    E, R = d2.shape
    members = torch.arange(E, device=s.device)
    gain = eps_out * inv_hold  # ε′ / T_h
    g_star = g[members, s] - gain * torque(A[members, s], drift)  # (E, m)
    h_out = torch.mul(d2, coefficient(sigma_out, g.dtype)).exp_()
    g.lerp_(g_star[:, None], h_out.view(E, R, 1))


def initial_matrices(A_exact: Tensor, alpha: float, eta: Tensor) -> Tensor:
    """(13.8) A_r = A(w_r) + α ‖A(w_r)‖_F η for A_exact (R, m, k) and η (R, m, k) in [−1, 1]."""
    norm = torch.linalg.matrix_norm(A_exact)[:, None, None]  # (R, 1, 1) ‖A(w_r)‖_F
    return A_exact + alpha * norm * eta


def initial_state(arm, table, R: int, alphas: list[float], gens: list, matrix, dims: tuple[int, int], dtype, device):
    """The random initial state of Section 13.2 for E = len(gens) members: member k draws R table
    points p_r, then η, from generator k; w_r = IK(p_r) by ``arm.inverse_kinematics`` and A_r by
    (13.8) around ``matrix(w_r)`` (default ``arm.impulse_matrix``). Returns w (E, R, n) and
    A (E, R, m, k) in ``dtype`` on ``device``; ValueError for shapes that do not fit or a state
    that is not finite."""
    arm_dtype = getattr(arm, "dtype", dtype)
    arm_device = torch.device(getattr(arm, "device", device))
    n, matrix_shape = arm.n_joints, (R, *dims)
    ws, As = [], []
    for k, g in enumerate(gens):
        draw_device = g.device if g is not None else arm_device
        points = table.sample(R, generator=g, dtype=arm_dtype, device=draw_device)
        w_k = arm.inverse_kinematics(points.to(arm_device))
        if tuple(w_k.shape) != (R, n):
            raise ValueError(
                f"arm.inverse_kinematics returned shape {tuple(w_k.shape)} for {R} table "
                f"points of shape {tuple(points.shape)}; expected ({R}, {n})"
            )
        A_k = arm.impulse_matrix(w_k) if matrix is None else matrix(w_k)
        if tuple(A_k.shape) != matrix_shape:
            raise ValueError(
                f"{'arm.impulse_matrix' if matrix is None else 'matrix'} returned shape {tuple(A_k.shape)} for {R} "
                f"configurations; expected {matrix_shape} (out_features x velocity_features per site)"
            )
        w_k = w_k.to(device, dtype)
        eta = torch.rand(matrix_shape, generator=g, dtype=dtype, device=draw_device)
        eta = eta.to(device) * 2 - 1  # uniform in [−1, 1]
        A_k = initial_matrices(A_k.to(device, dtype), alphas[k], eta)  # (13.8)
        if not (bool(torch.isfinite(w_k).all()) and bool(torch.isfinite(A_k).all())):
            raise ValueError(
                f"initial state of member {k} is not finite: inverse kinematics or "
                f"impulse_matrix gave nan/inf (table points outside the arm's reach?)"
            )
        ws.append(w_k)
        As.append(A_k)
    return torch.stack(ws), torch.stack(As)


def learn_(w: Tensor, A: Tensor, d2_of, theta: Tensor, u: Tensor, P: Tensor, columns: tuple[Tensor, ...],
           v_out: Tensor, skipped_out: Tensor) -> None:  # fmt: skip
    """N trials with a linear plant v = P τ, one after another, in place: trial t of member e
    finds the winner s of θ_t, τ = A_s u_t (13.4), v = P_t τ, then (13.5)–(13.7).

    theta (N, E, n), u (N, E, k), P (N, E, k, m); columns: ε, ε′, σ, σ′ as (N, E|1) tensors;
    d2_of(s) the lattice distances (E, R) of the winners s (E,); v_out (N, E, k) and
    skipped_out (N, E) receive the results."""
    E = w.shape[0]
    members = torch.arange(E, device=w.device)
    for t in range(theta.shape[0]):
        th = theta[t]  # (E, n)
        s = winner(w, th[:, None, :]).view(E)
        tau = torque(A[members, s], u[t])  # (13.4)
        v = torch.sum(P[t] * tau[:, None, :], -1, out=v_out[t])  # the plant: v = P τ
        eps, eps_out, sigma, sigma_out = (col[t].reshape(-1, 1) for col in columns)
        skipped_out[t] = rule_(w, A, s, d2_of(s), th, tau, v, eps, eps_out, sigma, sigma_out)
