"""The numba kernels behind :mod:`torch_ballistic.compiled` (see its docstring).

Top-level functions, so that numba caches their machine code on disk. Arrays
come from the lattice's buffers and the trial tensors (``Tensor.numpy()``
views, written in place); A is flattened to (E, R, out·vel).
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit, prange

from .compiled import _AXIS_FLOOR, _WEIGHT_FLOOR, BAD_INPUT, BAD_PARAMETER, OK
from .lattice import SKIP_THRESHOLD

jit = njit(cache=True, nogil=True, fastmath=False, error_model="numpy", boundscheck=False)


@jit
def coefficient(sigma):
    """c = −1/(2σ²); returns (c, delta) with delta = True where σ² = 0 (h = δ_rs)."""
    s2 = sigma * sigma
    if s2 == 0.0:
        return 0.0, True
    return -0.5 / s2, False


@jit
def axis_factors(c, delta, s_a, n_a, out):
    """out[i] = exp(c (i − s_a)²) for i < n_a (0 below the floor); returns the box [lo, hi)."""
    lo, hi = s_a, s_a + 1
    for i in range(n_a):
        d = i - s_a
        if delta:
            f = 1.0 if d == 0 else 0.0
        else:
            x = c * (d * d)
            f = math.exp(x) if x >= _AXIS_FLOOR else 0.0
        out[i] = f
        if f != 0.0:
            if i < lo:
                lo = i
            if i >= hi:
                hi = i + 1
    return lo, hi


@jit
def winner(w_e, theta_t):
    """argmin_r ‖w_r − θ‖² (first index on ties)."""
    R, n = w_e.shape
    best, s = np.inf, 0
    for r in range(R):
        d = 0.0
        for j in range(n):
            x = w_e[r, j] - theta_t[j]
            d += x * x
        if d < best:
            best, s = d, r
    return s


@jit
def params_ok(eps, eps_out, sigma, sigma_out):
    if not (math.isfinite(eps) and math.isfinite(eps_out) and math.isfinite(sigma) and math.isfinite(sigma_out)):
        return False
    return 0.0 <= eps <= 1.0 and eps_out >= 0.0 and sigma >= 0.0 and sigma_out >= 0.0


@jit
def all_finite(x):
    for value in x.ravel():
        if not math.isfinite(value):
            return False
    return True


@njit(cache=True, nogil=True, error_model="numpy", boundscheck=False, inline="always")
def blend_fixed(x, r, end, weight, f):
    if weight < 0.5:
        for j in range(f):
            x[r, j] = x[r, j] + weight * (end[j] - x[r, j])
    else:
        rest = 1.0 - weight
        for j in range(f):
            x[r, j] = end[j] - (end[j] - x[r, j]) * rest


@jit
def blend(x, r, end, weight):
    """x[r] ← x[r] + weight (end − x[r]), with torch.lerp's two forms (each exact at its end)."""
    f = x.shape[1]
    if f == 3:  # constant trip counts for the common sizes: unrolled by the compiler
        blend_fixed(x, r, end, weight, 3)
    elif f == 9:
        blend_fixed(x, r, end, weight, 9)
    else:
        blend_fixed(x, r, end, weight, f)


@jit
def neighbourhood(x, target, s, sigma, scale, shape, fac):
    """x_r ← x_r + scale h_rs (target − x_r) for all sites r (x: (R, f)), h_rs =
    Π_a exp(c (r_a − s_a)²), c = −1/(2σ²), over the box of sites with h_rs ≥ floor."""
    n0, n1, n2 = shape[0], shape[1], shape[2]
    s0, rem = divmod(s, n1 * n2)
    s1, s2 = divmod(rem, n2)
    c, delta = coefficient(sigma)
    lo0, hi0 = axis_factors(c, delta, s0, n0, fac[0])
    lo1, hi1 = axis_factors(c, delta, s1, n1, fac[1])
    lo2, hi2 = axis_factors(c, delta, s2, n2, fac[2])
    f0, f1, f2 = fac[0], fac[1], fac[2]
    for i0 in range(lo0, hi0):
        for i1 in range(lo1, hi1):
            h01 = scale * f0[i0] * f1[i1]
            for i2 in range(lo2, hi2):
                weight = h01 * f2[i2]
                if weight >= _WEIGHT_FLOOR:
                    blend(x, (i0 * n1 + i1) * n2 + i2, target, weight)


@jit
def rule(w_e, A_e, s, theta_t, tau, v, eps, eps_out, sigma, sigma_out, shape, fac, A_star):
    """(13.5)–(13.7) for winner s of one member, in place; returns the skip flag.

    w_e: (R, n); A_e: (R, m·k), row-major m × k per site; A_star: (m·k,) scratch.
    """
    m, k = tau.shape[0], v.shape[0]
    vv = 0.0
    for i in range(k):
        vv += v[i] * v[i]
    skipped = vv <= SKIP_THRESHOLD
    gain = 0.0 if skipped else eps_out / vv  # ε′/‖v‖²
    A_s = A_e[s]
    for i in range(m):  # (13.5) A* = A_s + ε′/‖v‖² (τ − A_s v) vᵀ
        err = tau[i]
        for j in range(k):
            err -= A_s[i * k + j] * v[j]
        eg = err * gain
        for j in range(k):
            A_star[i * k + j] = A_s[i * k + j] + eg * v[j]
    neighbourhood(w_e, theta_t, s, sigma, eps, shape, fac)  # (13.6) w_r ← w_r + ε h_rs (θ − w_r)
    neighbourhood(A_e, A_star, s, sigma_out, 1.0, shape, fac)  # (13.7) A_r ← A_r + h′_rs (A* − A_r)
    return skipped


@jit
def learn_member(w, A, e, theta, u, P, params, shape, v_out, skipped_out):
    """Trials t = 0 … N−1 of member e: winner, τ = A_s u, v = P τ, the rule."""
    N = theta.shape[0]
    k, m = P.shape[2], P.shape[3]
    fac = np.empty((3, max(shape[0], shape[1], shape[2])))
    A_star = np.empty(m * k)
    tau = np.empty(m)
    v = np.empty(k)
    w_e, A_e = w[e], A[e]
    ep = e if params.shape[1] > 1 else 0
    for t in range(N):
        th = theta[t, e]
        s = winner(w_e, th)
        u_t = u[t, e]
        for i in range(m):  # (13.4) τ = A_s u
            x = 0.0
            for j in range(k):
                x += A_e[s, i * k + j] * u_t[j]
            tau[i] = x
        P_t = P[t, e]
        for i in range(k):  # the plant: v = P τ
            x = 0.0
            for j in range(m):
                x += P_t[i, j] * tau[j]
            v[i] = x
            v_out[t, e, i] = x
        p = params[t, ep]
        skipped_out[t, e] = rule(w_e, A_e, s, th, tau, v, p[0], p[1], p[2], p[3], shape, fac, A_star)


@jit
def learn_checks(theta, u, P, params):
    if not (all_finite(theta) and all_finite(u) and all_finite(P)):
        return BAD_INPUT
    for t in range(params.shape[0]):
        for e in range(params.shape[1]):
            p = params[t, e]
            if not params_ok(p[0], p[1], p[2], p[3]):
                return BAD_PARAMETER
    return OK


@jit
def learn_serial(w, A, theta, u, P, params, shape, v_out, skipped_out, validate):
    """N trials (theta (N, E, n), u (N, E, k), P (N, E, k, m), params (N, E|1, 4))."""
    if validate:
        status = learn_checks(theta, u, P, params)
        if status != OK:
            return status
    for e in range(w.shape[0]):
        learn_member(w, A, e, theta, u, P, params, shape, v_out, skipped_out)
    return OK


@njit(cache=True, nogil=True, parallel=True, error_model="numpy", boundscheck=False)
def learn_parallel(w, A, theta, u, P, params, shape, v_out, skipped_out, validate):
    """learn_serial with the members in parallel threads."""
    if validate:
        status = learn_checks(theta, u, P, params)
        if status != OK:
            return status
    for e in prange(w.shape[0]):
        learn_member(w, A, np.int64(e), theta, u, P, params, shape, v_out, skipped_out)
    return OK


@jit
def update(w, A, theta, u, tau, v, params, shape, skipped_out, validate):
    """One trial per member with any v (theta (E|1, n), tau (E|1, m), v (E|1, k),
    params (E|1, 4)); u is only checked."""
    E = w.shape[0]
    if validate:
        if not (all_finite(theta) and all_finite(u) and all_finite(tau) and all_finite(v)):
            return BAD_INPUT
        for e in range(params.shape[0]):
            p = params[e]
            if not params_ok(p[0], p[1], p[2], p[3]):
                return BAD_PARAMETER
    m, k = tau.shape[1], v.shape[1]
    fac = np.empty((3, max(shape[0], shape[1], shape[2])))
    A_star = np.empty(m * k)
    tau_e = np.empty(m)
    v_e = np.empty(k)
    for e in range(E):
        th = theta[e if theta.shape[0] > 1 else 0]
        s = winner(w[e], th)
        te = tau[e if tau.shape[0] > 1 else 0]
        ve = v[e if v.shape[0] > 1 else 0]
        for i in range(m):
            tau_e[i] = te[i]
        for i in range(k):
            v_e[i] = ve[i]
        p = params[e if params.shape[0] > 1 else 0]
        skipped_out[e] = rule(w[e], A[e], s, th, tau_e, v_e, p[0], p[1], p[2], p[3], shape, fac, A_star)
    return OK


@jit
def forward(w, A, theta, u, tau_out):
    """τ = A_s u (13.4) for theta (E|1, B, n), u (E|1, B, k) into tau_out (E, B, m);
    returns False if θ is not finite."""
    if not all_finite(theta):
        return False
    E, B = tau_out.shape[0], tau_out.shape[1]
    m, k = tau_out.shape[2], u.shape[2]
    for e in range(E):
        th_e = theta[e if theta.shape[0] > 1 else 0]
        u_e = u[e if u.shape[0] > 1 else 0]
        for b in range(B):
            s = winner(w[e], th_e[b])
            ub = u_e[b if u_e.shape[0] > 1 else 0]
            for i in range(m):
                x = 0.0
                for j in range(k):
                    x += A[e, s, i * k + j] * ub[j]
                tau_out[e, b, i] = x
    return True


@jit
def winners(w, theta, out):
    """out[e, b] = argmin_r ‖w_r − θ_b‖² for theta (E|1, B, n); False if θ is not finite."""
    if not all_finite(theta):
        return False
    for e in range(out.shape[0]):
        th_e = theta[e if theta.shape[0] > 1 else 0]
        for b in range(out.shape[1]):
            out[e, b] = winner(w[e], th_e[b])
    return True
