"""How well a lattice has learned the arm (docs/science.md §4).

- velocity error ⟨‖v − u‖⟩: mean over all sites r and a fixed, even set of unit
  directions u of the error of the movement that A_r produces (Fig. 13.10);
- site error e_r = ‖A_r − A(w_r)‖_F (Figs 13.7–13.8);
- map quality, what every SOM user measures: the quantization error ⟨‖θ − w_s‖⟩ and the
  topographic error (the fraction of points whose two best sites are not neighbours), on a
  fixed evaluation set of table points (:func:`map_points`).

Both are evaluated without gradients, per ensemble member.
"""

from __future__ import annotations

import math
import numbers

import torch
from torch import Tensor

from . import compiled as _compiled
from . import fastphysics, rule
from .lattice import ExtendedKohonenMap
from .plants import noiseless

__all__ = [
    "ARM_BATCH",
    "MAP_POINTS",
    "fibonacci_sphere",
    "impulse_matrices",
    "gravity_error",
    "drift",
    "plant_velocity_error",
    "plant_measures",
    "contact_measures",
    "compliant_path_forces",
    "map_points",
    "map_quality",
    "quantization_error",
    "site_errors",
    "topographic_error",
    "velocity_error",
]

_EVAL_ELEMENTS = 1 << 21  # velocity components evaluated at once
ARM_BATCH = 16_384
"""Arm configurations per batched physics call (bounds the memory of one call)."""


def _members_out(lattice: ExtendedKohonenMap, x: Tensor) -> Tensor:
    """A per-member result (E, ...) as the lattice's public form: without the member axis
    for a single lattice."""
    return x[0] if lattice.ensemble is None else x


def fibonacci_sphere(n: int, *, dtype: torch.dtype = torch.float64, device=None) -> Tensor:
    """n unit vectors spread evenly over the sphere (a Fibonacci lattice).

    Point i has z_i = 1 − (2i + 1)/n and azimuth i·π(3 − √5) (the golden angle), so
    the z_i are equally spaced (equal areas) and symmetric about z = 0.

    Args:
        n: the number of points, n >= 1.
        dtype, device: of the result.

    Returns:
        (n, 3) unit vectors.
    """
    if not isinstance(n, numbers.Integral) or isinstance(n, bool) or n < 1:
        raise ValueError(f"n must be a positive int (the number of directions); got {n!r}")
    i = torch.arange(n, dtype=torch.float64)
    z = 1.0 - (2.0 * i + 1.0) / n
    radius = torch.sqrt((1.0 - z * z).clamp_min(0.0))
    phi = i * (math.pi * (3.0 - math.sqrt(5.0)))
    points = torch.stack([radius * torch.cos(phi), radius * torch.sin(phi), z], dim=-1)
    return points.to(dtype=dtype, device=device)


def _check(lattice, arm, what: str) -> tuple[torch.dtype, torch.device]:
    if not callable(getattr(lattice, "members_view", None)):
        raise TypeError(
            f"lattice must be an ExtendedKohonenMap (a lattice with members_view()); got {type(lattice).__name__}"
        )
    n_joints = getattr(arm, "n_joints", None)
    if n_joints != lattice.in_features or n_joints != lattice.out_features or lattice.velocity_features != 3:
        raise ValueError(
            f"{what}: the arm does not fit the lattice: arm.n_joints = {n_joints!r}, lattice "
            f"in_features = {lattice.in_features}, out_features = {lattice.out_features}, "
            f"velocity_features = {lattice.velocity_features} (need n_joints = in_features = "
            f"out_features and 3 velocity components)"
        )
    dtype = getattr(arm, "dtype", lattice.dtype)
    device = torch.device(getattr(arm, "device", lattice.device))
    return dtype, device


def _impulse(impulse, w: Tensor, name: str) -> Tensor:
    """A given A(w_r) of shape (E, R, n, 3) (or (R, n, 3) for a single lattice), cast like w (E', R, n)."""
    if isinstance(impulse, Tensor) and impulse.ndim == 3 and w.shape[0] == 1:
        impulse = impulse.unsqueeze(0)
    n = w.shape[-1]
    if not isinstance(impulse, Tensor) or tuple(impulse.shape) != (*w.shape[:2], n, 3):
        got = tuple(impulse.shape) if isinstance(impulse, Tensor) else type(impulse).__name__
        raise ValueError(
            f"{name}: impulse must be A(w_r) of shape {(*w.shape[:2], n, 3)} (members, sites, {n}, 3); got {got}"
        )
    return impulse.to(device=w.device, dtype=w.dtype)


@torch.no_grad()
def impulse_matrices(lattice: ExtendedKohonenMap, arm) -> Tensor:
    """A(w_r) = ``arm.impulse_matrix(w_r)`` for every member and site, in batches of
    members: (E, R, n, 3) in the arm's dtype and on its device (by the compiled physics where it
    applies, the same to rounding: :func:`~torch_ballistic.fastphysics.arm_impulse_matrix`). Pass it as ``impulse=``
    to :func:`velocity_error` and :func:`site_errors` to evaluate the arm once for both."""
    dtype, device = _check(lattice, arm, "impulse_matrices")
    w = lattice.members_view()[0].to(device=device, dtype=dtype)  # (E, R, n)
    chunk = max(1, ARM_BATCH // w.shape[1])
    out = torch.cat([fastphysics.arm_impulse_matrix(arm, w[e0 : e0 + chunk]) for e0 in range(0, w.shape[0], chunk)])
    return _members_out(lattice, out)


@torch.no_grad()
def velocity_error(
    lattice: ExtendedKohonenMap, arm, n_directions: int = 128, *, impulse: Tensor | None = None
) -> Tensor:
    """The mean velocity error ⟨‖v − u‖⟩ of every member (the quantity of Fig. 13.10).

    For each site r and each of ``n_directions`` unit vectors u of
    :func:`fibonacci_sphere`, the site's torque pulse τ = A_r u (13.4) is executed
    at w_r, v = ``arm.pulse_response(w_r, τ)``, and ‖v − u‖ = ‖(A(w_r)⁻¹ A_r − I) u‖
    is averaged over all sites and directions.

    The pulse response of an arm at rest is linear in τ (v = J M⁻¹ τ), so it is
    evaluated once per site for the unit pulses e_j, giving P(w_r) = J M⁻¹, and
    v = P(w_r) A_r u for all directions from that: 3 instead of ``n_directions``
    arm evaluations per site.  For an arm of n > 3 joints v = P(w_r) A_r u with
    P = J M⁻¹ (3 × n), whatever ``impulse`` says: A(w_r) has no inverse there.

    Args:
        lattice: the map; its buffers are cast to the arm's dtype and device.
        arm: provides ``n_joints``, ``pulse_matrix(theta (..., n)) -> (..., 3, n)``
            or ``pulse_response(theta (..., n), tau (..., n)) -> (..., 3)`` and optionally ``dtype``, ``device``.
        n_directions: the number of unit directions u (at least 64 are recommended).
        impulse: optionally A(w_r) = ``arm.impulse_matrix(lattice.w)``, (E, R, n, 3),
            computed already (e.g. for :func:`site_errors` too): then v = A(w_r)⁻¹ A_r u
            by a solve, and the arm is not evaluated again.

    Returns:
        (E,) the velocity error of each member (a 0-d tensor for a single lattice)
        [m/s per m/s, dimensionless], in the lattice's dtype and on its device.
    """
    if not isinstance(n_directions, numbers.Integral) or isinstance(n_directions, bool) or n_directions < 1:
        raise ValueError(
            f"n_directions must be a positive int (at least 64 are recommended, docs/science.md §4); "
            f"got {n_directions!r}"
        )
    dtype, device = _check(lattice, arm, "velocity_error")
    if impulse is not None:
        impulse = _impulse(impulse, lattice.members_view()[0].to(device=device, dtype=dtype), "velocity_error")
    u = fibonacci_sphere(n_directions, dtype=dtype, device=device)  # (n, 3)
    w_m, A_m = lattice.members_view()
    w = w_m.to(device=device, dtype=dtype)  # (E, R, 3)
    A = A_m.to(device=device, dtype=dtype)  # (E, R, 3, 3)
    pulses = torch.eye(lattice.out_features, dtype=dtype, device=device)  # (3, 3) rows e_j
    R = w.shape[1]
    # members in chunks, so that the arm's batches and the (chunk, R, n, 3) velocities stay small
    chunk = max(1, min(ARM_BATCH // R, _EVAL_ELEMENTS // (R * n_directions * 3)))
    means = []
    for e0 in range(0, w.shape[0], chunk):
        w_c, A_c = w[e0 : e0 + chunk], A[e0 : e0 + chunk]
        if impulse is not None and lattice.out_features == 3:
            PA = torch.linalg.solve(impulse[e0 : e0 + chunk], A_c)  # (c, R, 3, 3) A(w_r)⁻¹ A_r
        elif hasattr(arm, "pulse_matrix"):
            PA = fastphysics.arm_pulse_matrix(arm, w_c) @ A_c  # (c, R, 3, 3) J M⁻¹ A_r (A_r: n × 3)
        else:
            PA = arm.pulse_response(w_c[:, :, None, :], pulses).mT @ A_c  # column j of P = P e_j
        D = PA - torch.eye(3, dtype=dtype, device=device)  # (c, R, 3, 3) P A_r − I
        c = D.shape[0]
        err = (D.reshape(-1, 3) @ u.T).reshape(c, R, 3, n_directions)  # (c, R, 3, n) v − u, one GEMM
        means.append(err.square().sum(2).sqrt().mean(dim=(1, 2)))  # ⟨‖v − u‖⟩ per member
    return _members_out(lattice, torch.cat(means).to(device=lattice.device, dtype=lattice.dtype))


@torch.no_grad()
def site_errors(lattice: ExtendedKohonenMap, arm, *, impulse: Tensor | None = None) -> Tensor:
    """The site errors e_r = ‖A_r − A(w_r)‖_F (Figs 13.7–13.8).

    Args:
        lattice: the map; its buffers are cast to the arm's dtype and device.
        arm: provides ``n_joints``, ``impulse_matrix(theta (..., n)) ->
            (..., n, 3)`` A(θ) (M J⁻¹ for n = 3; Jᵀ (J M⁻¹ Jᵀ)⁻¹ for n > 3) and optionally ``dtype``, ``device``.
        impulse: optionally A(w_r), (E, R, n, 3), computed already.

    Returns:
        (E, R) e_r of every member and site ((R,) for a single lattice) [units of A],
        in the lattice's dtype and on its device.
    """
    dtype, device = _check(lattice, arm, "site_errors")
    w_m, A_m = lattice.members_view()
    w = w_m.to(device=device, dtype=dtype)  # (E, R, 3)
    A = A_m.to(device=device, dtype=dtype)  # (E, R, 3, 3)
    if impulse is not None:
        error = torch.linalg.matrix_norm(A - _impulse(impulse, w, "site_errors"))
        return _members_out(lattice, error.to(device=lattice.device, dtype=lattice.dtype))
    chunk = max(1, ARM_BATCH // w.shape[1])
    error = torch.cat(
        [
            torch.linalg.matrix_norm(
                A[e0 : e0 + chunk] - fastphysics.arm_impulse_matrix(arm, w[e0 : e0 + chunk])
            )  # (c, R)
            for e0 in range(0, w.shape[0], chunk)
        ]
    )  # (E, R) Frobenius norms of A_r − A(w_r)
    return _members_out(lattice, error.to(device=lattice.device, dtype=lattice.dtype))


# ------------------------------------------------------------------ map quality

MAP_POINTS = 4096
"""Table points of the fixed evaluation set of the map-quality measures."""
MAP_SEED = 13_131
"""Seed of that set (one set for every run, so that runs compare)."""


@torch.no_grad()
def map_points(arm, table, n: int = MAP_POINTS, seed: int = MAP_SEED) -> Tensor:
    """The fixed evaluation set of the map-quality measures: n table points drawn with
    ``seed``, turned into joint configurations by ``arm.inverse_kinematics``: (n, n_joints)
    [rad], in the arm's dtype and on its device."""
    if not isinstance(n, numbers.Integral) or isinstance(n, bool) or n < 1:
        raise ValueError(f"n must be a positive int (the number of evaluation points); got {n!r}")
    dtype = getattr(arm, "dtype", torch.float64)
    device = torch.device(getattr(arm, "device", "cpu"))
    points = table.sample(int(n), generator=torch.Generator().manual_seed(int(seed)), dtype=dtype)
    return arm.inverse_kinematics(points.to(device))


@torch.no_grad()
def map_quality(lattice: ExtendedKohonenMap, theta: Tensor) -> tuple[Tensor, Tensor]:
    """Both map-quality measures in one pass over the evaluation points θ (B, n):

    - quantization error ⟨‖θ − w_s‖⟩ [rad]: how far, in joint space, a configuration lies
      from its winning site s;
    - topographic error: the fraction of points whose best and second-best sites are not
      lattice neighbours (grid coordinates that differ by more than 1 along some axis,
      Chebyshev distance > 1); 0 for a map that is ordered everywhere.

    Returns:
        (quantization, topographic), each (E,) per member (0-d tensors for a single
        lattice), in the lattice's dtype.
    """
    if not isinstance(theta, Tensor) or theta.ndim != 2 or theta.shape[1] != lattice.in_features:
        got = tuple(theta.shape) if isinstance(theta, Tensor) else type(theta).__name__
        raise ValueError(f"theta must have shape (B, {lattice.in_features}) (evaluation points); got {got}")
    w = lattice.members_view()[0]  # (E, R, n)
    E, R, n = w.shape
    if R < 2:
        raise ValueError("the map-quality measures need a lattice of at least 2 sites")
    theta = theta.to(device=w.device, dtype=w.dtype)
    if not bool(torch.isfinite(theta).all()):
        raise ValueError("theta must be finite (evaluation points)")
    grid = lattice.grid
    if (
        w.device.type == "cpu"
        and w.dtype in (torch.float32, torch.float64)
        and _compiled.use(getattr(lattice, "compiled", None))
    ):
        K = _compiled.kernels()
        B = theta.shape[0]
        dist = torch.empty(E, B, dtype=torch.float64)
        first = torch.empty(E, B, dtype=torch.int64)
        second = torch.empty(E, B, dtype=torch.int64)
        wn, tn = w.detach().contiguous().numpy(), theta.contiguous().numpy()
        dn, fn, sn = dist.numpy(), first.numpy(), second.numpy()
        step = max(1, _EVAL_ELEMENTS // (B * R))  # members per call: each call a fraction of a second
        for e0 in range(0, E, step):  # members are independent: the same numbers as one call
            e1 = min(E, e0 + step)
            K.best_two(wn[e0:e1], tn, dn[e0:e1], fn[e0:e1], sn[e0:e1])
        apart = (grid[first] - grid[second]).abs().amax(-1) > 1  # (E, B)
        quant, topo = dist.mean(-1).to(w.dtype), apart.to(w.dtype).mean(-1)
        return _members_out(lattice, quant), _members_out(lattice, topo)
    chunk = max(1, _EVAL_ELEMENTS // (theta.shape[0] * R))
    quant, topo = [], []
    for e0 in range(0, E, chunk):
        best = rule.distances2(w[e0 : e0 + chunk], theta[None]).topk(2, dim=-1, largest=False)  # of (c, B, R)
        quant.append(best.values[..., 0].clamp_min(0).sqrt().mean(-1))
        first, second = best.indices[..., 0], best.indices[..., 1]
        apart = (grid[first] - grid[second]).abs().amax(-1) > 1  # (c, B)
        topo.append(apart.to(w.dtype).mean(-1))
    return _members_out(lattice, torch.cat(quant)), _members_out(lattice, torch.cat(topo))


def quantization_error(lattice: ExtendedKohonenMap, theta: Tensor) -> Tensor:
    """The quantization error ⟨‖θ − w_s‖⟩ over evaluation points θ (B, n) [rad]; see
    :func:`map_quality`."""
    return map_quality(lattice, theta)[0]


def topographic_error(lattice: ExtendedKohonenMap, theta: Tensor) -> Tensor:
    """The fraction of evaluation points θ (B, n) whose two best sites are not lattice
    neighbours; see :func:`map_quality`."""
    return map_quality(lattice, theta)[1]


# ------------------------------------------------ on a plant (docs/science.md §7)


def _plant_members(lattice: ExtendedKohonenMap, plant, what: str):
    """w, A, g cast for the plant, with members that hold non-finite values (a diverged run)
    replaced by a harmless finite state, and the mask of those members (their results are NaN)."""
    arm = getattr(plant, "arm", None)
    dtype, device = _check(lattice, arm, what)
    w_m, A_m = lattice.members_view()
    g_m = lattice._gE
    cast = {"device": device, "dtype": dtype}
    w, A, g = w_m.to(**cast), A_m.to(**cast), g_m.to(**cast)
    bad = ~(
        torch.isfinite(w).flatten(1).all(1) & torch.isfinite(A).flatten(1).all(1) & torch.isfinite(g).flatten(1).all(1)
    )
    if bool(bad.any()):
        good = (~bad).nonzero()
        w, A, g = w.clone(), A.clone(), g.clone()
        if good.numel() == 0:  # every member diverged: a harmless state, every result NaN
            w, A[:], g[:] = torch.nan_to_num(w, nan=0.0, posinf=0.0, neginf=0.0), 0.0, 0.0
        else:
            k = int(good[0])
            w[bad], A[bad], g[bad] = w[k].clone(), A[k].clone(), g[k].clone()  # computed, then reported as NaN
    return w, A, g, dtype, device, bad


def _nan_where(x: Tensor, bad: Tensor) -> Tensor:
    return x.masked_fill(bad, float("nan")) if bool(bad.any()) else x


@torch.no_grad()
def gravity_error(lattice: ExtendedKohonenMap, arm, plant=None) -> Tensor:
    """⟨‖g_r − g(w_r)‖⟩ over the sites [N·m]: how far the learned holding torques are from
    the arm's gravity torques ``arm.gravity_torque(w_r)``. (E,), or 0-d for a single lattice.

    On a ``plant`` that compensates gravity itself (an arm of more than 3 joints, held by its
    own model compensation), the holding torque it still needs is 0: the error is ⟨‖g_r‖⟩."""
    dtype, device = _check(lattice, arm, "gravity_error")
    w = lattice.members_view()[0].to(device=device, dtype=dtype)
    g = lattice._gE.to(device=device, dtype=dtype)
    needed = 0.0 if getattr(plant, "compensates_gravity", False) else arm.gravity_torque(w)
    err = (g - needed).norm(dim=-1).mean(-1)
    return _members_out(lattice, err.to(device=lattice.device, dtype=lattice.dtype))


@torch.no_grad()
def drift(lattice: ExtendedKohonenMap, plant) -> Tensor:
    """⟨‖v_h‖⟩ over the sites [m/s]: the tip velocity after holding g_r at w_r for the
    plant's hold time (no sensor noise). (E,), or 0-d for a single lattice."""
    w, _, g, _, _, bad = _plant_members(lattice, plant, "drift")
    v_h = noiseless(plant.hold, w.reshape(-1, w.shape[-1]), g.reshape(-1, g.shape[-1]))
    err = _nan_where(v_h.reshape(*w.shape[:2], 3).norm(dim=-1).mean(-1), bad)
    return _members_out(lattice, err.to(device=lattice.device, dtype=lattice.dtype))


@torch.no_grad()
def plant_velocity_error(lattice: ExtendedKohonenMap, plant, n_directions: int = 26) -> Tensor:
    """⟨‖v − u‖⟩ with v read from the plant (no sensor noise): for every site r and each of
    ``n_directions`` unit vectors u of :func:`fibonacci_sphere`, the pulse τ = A_r u on
    top of the holding torque g_r at w_r. On the ``impulse`` plant this is
    :func:`velocity_error`. (E,), or 0-d for a single lattice.

    Costs R · n_directions plant readings per member (9 360 for the chapter's lattice
    and 26 directions)."""
    if not isinstance(n_directions, numbers.Integral) or isinstance(n_directions, bool) or n_directions < 1:
        raise ValueError(f"n_directions must be a positive int; got {n_directions!r}")
    w, A, g, dtype, device, bad = _plant_members(lattice, plant, "plant_velocity_error")
    u = fibonacci_sphere(n_directions, dtype=dtype, device=device)  # (D, 3)
    E, R, n = w.shape
    tau = torch.einsum("erij,dj->erdi", A, u)  # (E, R, D, n) A_r u
    th = w[:, :, None, :].expand(E, R, n_directions, n).reshape(-1, n)
    hold = g[:, :, None, :].expand(E, R, n_directions, n).reshape(-1, n)
    tau = tau.reshape(-1, n)
    v = torch.cat([noiseless(plant.pulse, th[i : i + ARM_BATCH], tau[i : i + ARM_BATCH],
                               hold[i : i + ARM_BATCH]) for i in range(0, th.shape[0], ARM_BATCH)])  # fmt: skip
    err = _nan_where((v.reshape(E, R, n_directions, 3) - u).norm(dim=-1).mean(dim=(1, 2)), bad)
    return _members_out(lattice, err.to(device=lattice.device, dtype=lattice.dtype))


def plant_measures(lattice: ExtendedKohonenMap, arm, plant, n_directions: int = 26) -> tuple[Tensor, Tensor, Tensor]:
    """(:func:`gravity_error`, :func:`drift`, :func:`plant_velocity_error`) in one call."""
    return (gravity_error(lattice, arm, plant), drift(lattice, plant),
            plant_velocity_error(lattice, plant, n_directions))  # fmt: skip


# ------------------------------------------ compliant motion (docs/science.md §8)

COMPLIANT_PATH = ((-0.2, 0.15), (0.2, 0.85))
"""The straight line across the table (x, y) [m] of figures/compliant_path."""
COMPLIANT_FORCE = (1.5, 0.0, -5.0)
"""The desired force f_d [N] pressed along it."""
COMPLIANT_POINTS = 41


@torch.no_grad()
def contact_measures(
    lattice: ExtendedKohonenMap, plant, n_directions: int = 128, force_max: float = 10.0
) -> tuple[Tensor, Tensor, Tensor]:
    """The compliant-motion measures of every member, on the contact plant (no sensor noise):

    - the force error ⟨‖f − f_d‖⟩ / F_max over the sites and ``n_directions`` unit
      directions (:func:`fibonacci_sphere`) scaled to F_max, f the force read at w_r
      under τ = g_r + B_r f_d (B_r the lattice's A);
    - the zero-force error ⟨‖f₀‖⟩ [N], f₀ read under τ = g_r;
    - the targets Jᵀ(w_r), (E, R, 3, 3), for :func:`site_errors` (‖B_r − Jᵀ(w_r)‖_F).

    Returns (force error (E,), zero-force error (E,), targets), the first two without the
    member axis for a single lattice.
    """
    if not isinstance(n_directions, numbers.Integral) or isinstance(n_directions, bool) or n_directions < 1:
        raise ValueError(f"n_directions must be a positive int (at least 64 are recommended); got {n_directions!r}")
    if (
        not isinstance(force_max, (int, float))
        or isinstance(force_max, bool)
        or not (math.isfinite(force_max) and force_max > 0)
    ):
        raise ValueError(f"force_max must be a finite number > 0 [N]; got {force_max!r}")
    w, B, g, dtype, device, bad = _plant_members(lattice, plant, "contact_measures")
    E, R, n = w.shape
    flat = w.reshape(-1, n)
    Q, c = plant.linear(flat)  # (E R, 3, 3), (E R, 3): f = Q τ + c
    Q, c = Q.reshape(E, R, 3, 3), c.reshape(E, R, 3)
    f_d = force_max * fibonacci_sphere(n_directions, dtype=dtype, device=device)  # (D, 3)
    f0 = (Q @ g.unsqueeze(-1)).squeeze(-1) + c  # (E, R, 3)
    f = f0[:, :, None, :] + torch.einsum("erij,erjk,dk->erdi", Q, B, f_d)  # (E, R, D, 3)
    force = _nan_where((f - f_d).norm(dim=-1).mean(dim=(1, 2)) / force_max, bad)
    zero = _nan_where(f0.norm(dim=-1).mean(-1), bad)
    targets = plant.arm.jacobian(flat).mT.reshape(E, R, 3, 3)
    cast = {"device": lattice.device, "dtype": lattice.dtype}
    return _members_out(lattice, force.to(**cast)), _members_out(lattice, zero.to(**cast)), targets


@torch.no_grad()
def compliant_path_forces(lattice: ExtendedKohonenMap, plant, table=None) -> Tensor:
    """The forces [N] produced with the tip held at ``COMPLIANT_POINTS`` points along
    ``COMPLIANT_PATH`` (on the table surface) pressing with the desired force
    ``COMPLIANT_FORCE`` (constants of this module): τ = g_s + B_s f_d at the winner s of each point. (E, P, 3),
    without the member axis for a single lattice."""
    arm = plant.arm
    dtype, device = _check(lattice, arm, "compliant_path_forces")
    z = float(getattr(table, "z", 0.0)) if table is not None else 0.0
    (x0, y0), (x1, y1) = COMPLIANT_PATH
    s = torch.linspace(0.0, 1.0, COMPLIANT_POINTS, dtype=dtype, device=device)
    points = torch.stack([x0 + (x1 - x0) * s, y0 + (y1 - y0) * s, torch.full_like(s, z)], dim=-1)  # (P, 3)
    theta = arm.inverse_kinematics(points)  # (P, n)
    f_d = torch.tensor(COMPLIANT_FORCE, dtype=dtype, device=device)
    w, B, g, _, _, bad = _plant_members(lattice, plant, "compliant_path_forces")
    E = w.shape[0]
    s_idx = rule.winner(w, theta[None])  # (E, P) winners
    members = torch.arange(E, device=device)[:, None]
    tau = g[members, s_idx] + (B[members, s_idx] @ f_d)  # (E, P, n)
    f = noiseless(plant.pulse, theta.expand(E, -1, -1).contiguous(), tau)
    f = f.masked_fill(bad[:, None, None], float("nan")) if bool(bad.any()) else f
    return _members_out(lattice, f.to(device=lattice.device, dtype=lattice.dtype))
