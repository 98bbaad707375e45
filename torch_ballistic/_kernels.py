"""The numba kernels behind :mod:`torch_ballistic.compiled` (see its docstring).

The functions of :mod:`torch_ballistic.rule` written as loops, under the same names where
one kernel is one of them (:func:`winner`, :func:`torque`, :func:`a_star`, :func:`rule`,
:func:`gravity`), with the rule's constants; :func:`schedule_values`, the learning parameters'
exponential schedules over a stretch of trials (:mod:`torch_ballistic.schedules`); and
:func:`crc32c`, the checksum of the records
of a TensorBoard event file (:mod:`torch_ballistic.dashboard` writes them with it once these
kernels are loaded). Imported by :mod:`torch_ballistic.compiled` only, with numba's cache
folder set (never the package folder).

Top-level functions, so that numba caches their machine code on disk. Arrays
come from the lattice's buffers and the trial tensors (``Tensor.numpy()``
views, written in place): w (E, R, n) and A flattened to (E, R, m·k). Along the
last lattice axis, neighbouring sites are neighbours in memory, so each row of
the neighbourhood's box is one contiguous block that the compiler updates with
vector instructions.
"""

from __future__ import annotations

import math

import numba
import numpy as np
from numba import njit, prange

from .rule import AXIS_FLOOR, BAD_INPUT, BAD_PARAMETER, OK, SKIP_THRESHOLD, WEIGHT_FLOOR

jit = njit(cache=True, nogil=True, fastmath=False, error_model="numpy", boundscheck=False)

SVML = bool(getattr(numba.config, "USING_SVML", False))
"""Whether numba compiles vectorized math with Intel's SVML here: its ``pow`` may round the last bit
otherwise than the C library's, so :func:`schedule_values` is not used then."""


@jit
def axis_factors(sigma, s_a, n_a, out):
    """out[i] = exp(c (i − s_a)²), c = −1/(2σ²), for i < n_a, 0 where the exponent lies
    below the floor (σ = 0: out[i] = δ_{i s_a}); returns the box [lo, hi) of non-zero factors."""
    s2 = sigma * sigma
    c = -0.5 / s2 if s2 != 0.0 else -np.inf
    if not math.isfinite(c):  # σ = 0, or σ² below the smallest float: h = δ_rs
        for i in range(n_a):
            out[i] = 0.0
        out[s_a] = 1.0
        return s_a, s_a + 1
    lo, hi = s_a, s_a + 1
    for i in range(n_a):
        d = i - s_a
        x = c * (d * d)
        if x >= AXIS_FLOOR:
            out[i] = math.exp(x)
            lo = min(lo, i)
            hi = max(hi, i + 1)
        else:
            out[i] = 0.0
    return lo, hi


@jit
def winner(w_e, theta_t):
    """argmin_r ‖w_r − θ‖² over w_e (R, n), first index on ties."""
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


inline = njit(cache=True, nogil=True, error_model="numpy", boundscheck=False, inline="always")


@inline
def lerp(x, t, wt):
    """x + wt (t − x) with torch.lerp's two forms (each exact at its end)."""
    small = x + wt * (t - x)
    large = t - (t - x) * (1.0 - wt)
    return small if wt < 0.5 else large


@inline
def row_weights(h01, f2, lo2, width, out):
    """out[i] = h01 f2[lo2 + i] for one row of the box, 0 below the floor."""
    for i in range(width):
        wt = h01 * f2[lo2 + i]
        out[i] = wt if wt >= WEIGHT_FLOOR else 0.0


@jit
def blend_rows(X, f, target, box, fac, scale, shape, weight, wexp, texp):
    """x_r ← x_r + scale h_rs (target − x_r) for the sites r of the box, h_rs = Π_a fac[a, r_a]
    (:func:`lerp`, weights below the floor taken as 0).

    X: (R·f,) the flat (R, f) array of one member, site after site. Along the last lattice
    axis the box's sites are one contiguous block of X, updated in one loop that the
    compiler vectorizes, with the weights and targets laid out like it (weight: scratch of
    n2; wexp, texp: scratch of n2·f)."""
    n1, n2 = shape[1], shape[2]
    lo0, hi0, lo1, hi1, lo2, hi2 = box
    f0, f1, f2 = fac[0], fac[1], fac[2]
    sites = hi2 - lo2
    width = sites * f
    for i in range(sites):
        for j in range(f):
            texp[i * f + j] = target[j]
    tv, wv = texp[:width], wexp[:width]
    for i0 in range(lo0, hi0):
        for i1 in range(lo1, hi1):
            row_weights(scale * f0[i0] * f1[i1], f2, lo2, sites, weight)
            for i in range(sites):
                for j in range(f):
                    wexp[i * f + j] = weight[i]
            start = ((i0 * n1 + i1) * n2 + lo2) * f
            row = X[start : start + width]  # 0-based views: this loop vectorizes
            for i in range(width):
                row[i] = lerp(row[i], tv[i], wv[i])


@jit
def blend_rows_soa(XT, target, box, fac, scale, shape, weight):
    """:func:`blend_rows` on a site-last copy XT (f, R) of the member's array: the same
    weights and the same arithmetic (bit for bit), one contiguous row of sites per
    component; weight: scratch of n2."""
    f = XT.shape[0]
    n1, n2 = shape[1], shape[2]
    lo0, hi0, lo1, hi1, lo2, hi2 = box
    f0, f1, f2 = fac[0], fac[1], fac[2]
    width = hi2 - lo2
    wv = weight[:width]
    for i0 in range(lo0, hi0):
        for i1 in range(lo1, hi1):
            row_weights(scale * f0[i0] * f1[i1], f2, lo2, width, weight)
            start = (i0 * n1 + i1) * n2 + lo2
            for j in range(f):
                t = target[j]
                row = XT[j, start : start + width]  # 0-based views: this loop vectorizes
                for i in range(width):
                    row[i] = lerp(row[i], t, wv[i])


@jit
def factors(sigma, s, shape, fac):
    """The axis factors of h_rs for winner s into fac (3, max n_a); returns the box."""
    n1, n2 = shape[1], shape[2]
    s0, rem = divmod(s, n1 * n2)
    s1, s2 = divmod(rem, n2)
    lo0, hi0 = axis_factors(sigma, s0, shape[0], fac[0])
    lo1, hi1 = axis_factors(sigma, s1, shape[1], fac[1])
    lo2, hi2 = axis_factors(sigma, s2, shape[2], fac[2])
    return lo0, hi0, lo1, hi1, lo2, hi2


@jit
def a_star(A_s, tau, v, eps_out, out):
    """(13.5) A* = A_s + ε′/‖v‖² (τ − A_s v) vᵀ into out (m·k,), A* = A_s where ‖v‖² ≤ 1e-12;
    returns the skip flag. A_s: (m·k,) row-major m × k."""
    m, k = tau.shape[0], v.shape[0]
    vv = 0.0
    for i in range(k):
        vv += v[i] * v[i]
    skipped = vv <= SKIP_THRESHOLD
    gain = 0.0 if skipped else eps_out / vv  # ε′/‖v‖²
    for i in range(m):
        err = tau[i]
        for j in range(k):
            err -= A_s[i * k + j] * v[j]
        eg = err * gain
        for j in range(k):
            out[i * k + j] = A_s[i * k + j] + eg * v[j]
    return skipped


@jit
def boxes(s, sigma, sigma_out, shape, fac, fac_out):
    """The axis factors and boxes of h (σ) and h′ (σ′), computed once when σ′ = σ."""
    box = factors(sigma, s, shape, fac)
    if sigma_out == sigma:
        return box, fac, box, fac
    return box, fac, factors(sigma_out, s, shape, fac_out), fac_out


@jit
def rule(w_e, A_e, s, theta_t, tau, v, eps, eps_out, sigma, sigma_out, shape, scratch):
    """(13.5)–(13.7) for winner s of one member, in place; returns the skip flag.

    w_e: (R·n,) and A_e: (R·m·k,) the member's w (R, n) and A (R, m, k), flat."""
    fac, fac_out, A_star, wexp, texp, _, weight = scratch
    n, mk = theta_t.shape[0], A_star.shape[0]
    skipped = a_star(A_e[s * mk : (s + 1) * mk], tau, v, eps_out, A_star)
    box, f, box_out, f_out = boxes(s, sigma, sigma_out, shape, fac, fac_out)
    blend_rows(w_e, n, theta_t, box, f, eps, shape, weight, wexp, texp)  # (13.6) w_r ← w_r + ε h_rs (θ − w_r)
    blend_rows(A_e, mk, A_star, box_out, f_out, 1.0, shape, weight, wexp, texp)  # (13.7) A_r ← A_r + h′_rs (A* − A_r)
    return skipped


@jit
def rule_site_last(wT, AT, s, theta_t, tau, v, eps, eps_out, sigma, sigma_out, shape, scratch):
    """:func:`rule` on site-last copies wT (n, R), AT (m·k, R): the same bits."""
    fac, fac_out, A_star, _, _, A_s, weight = scratch
    for c in range(A_s.shape[0]):
        A_s[c] = AT[c, s]
    skipped = a_star(A_s, tau, v, eps_out, A_star)
    box, f, box_out, f_out = boxes(s, sigma, sigma_out, shape, fac, fac_out)
    blend_rows_soa(wT, theta_t, box, f, eps, shape, weight)  # (13.6)
    blend_rows_soa(AT, A_star, box_out, f_out, 1.0, shape, weight)  # (13.7)
    return skipped


@jit
def make_scratch(shape, n, m, k):
    width = max(shape[0], shape[1], shape[2])
    f = max(n, m * k)
    return (
        np.empty((3, width)),
        np.empty((3, width)),
        np.empty(m * k),
        np.empty(shape[2] * f),
        np.empty(shape[2] * f),
        np.empty(m * k),
        np.empty(shape[2]),
    )


@inline
def torque(A_s, u, out):
    """(13.4) τ = A_s u into out (m,): A_s (m·k,) row-major m × k (any stride), u (k,)."""
    k = u.shape[0]
    for i in range(out.shape[0]):
        x = 0.0
        for j in range(k):
            x += A_s[i * k + j] * u[j]
        out[i] = x


@jit
def learn_member(w, A, e, theta, u, P, params, shape, v_out, skipped_out):
    """Trials t = 0 … N−1 of member e: winner, τ = A_s u (13.4), v = P τ, the rule; on
    site-last copies of the member's w and A, written back at the end."""
    N = theta.shape[0]
    k, m = P.shape[2], P.shape[3]
    n = w.shape[2]
    scratch = make_scratch(shape, n, m, k)
    tau = np.empty(m)
    v = np.empty(k)
    d2 = np.empty(w.shape[1])
    wT = w[e].T.copy()  # (n, R)
    AT = A[e].T.copy()  # (m·k, R)
    ep = e if params.shape[1] > 1 else 0
    for t in range(N):
        th = theta[t, e]
        s = winner_t(wT, th, d2)
        torque(AT[:, s], u[t, e], tau)  # (13.4)
        P_t = P[t, e]
        for i in range(k):  # the plant: v = P τ
            x = 0.0
            for j in range(m):
                x += P_t[i, j] * tau[j]
            v[i] = x
            v_out[t, e, i] = x
        p = params[t, ep]
        skipped_out[t, e] = rule_site_last(wT, AT, s, th, tau, v, p[0], p[1], p[2], p[3], shape, scratch)
    w[e] = wT.T
    A[e] = AT.T


@jit
def winner_t(wT, theta_t, d2):
    """:func:`winner` on a site-last wT (n, R), vectorized over sites (the same sums, so the
    same winner); d2: scratch of R."""
    n, R = wT.shape
    row, t = wT[0], theta_t[0]
    for r in range(R):
        x = row[r] - t
        d2[r] = x * x
    for j in range(1, n):
        row, t = wT[j], theta_t[j]
        for r in range(R):
            x = row[r] - t
            d2[r] += x * x
    best, s = np.inf, 0
    for r in range(R):
        if d2[r] < best:
            best, s = d2[r], r
    return s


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
    """N trials: theta (N, E, n), u (N, E, k), P (N, E, k, m), params (N, E|1, 4) ε, ε′, σ, σ′;
    v_out (N, E, k), skipped_out (N, E) receive the results."""
    if validate:
        status = learn_checks(theta, u, P, params)
        if status != OK:
            return status
    for e in range(w.shape[0]):
        learn_member(w, A, e, theta, u, P, params, shape, v_out, skipped_out)
    return OK


@njit(cache=True, nogil=True, parallel=True, error_model="numpy", boundscheck=False)
def learn_parallel(w, A, theta, u, P, params, shape, v_out, skipped_out, validate):
    """:func:`learn_serial` with the members in parallel threads (each member's trials in order)."""
    if validate:
        status = learn_checks(theta, u, P, params)
        if status != OK:
            return status
    for e in prange(w.shape[0]):
        learn_member(w, A, np.int64(e), theta, u, P, params, shape, v_out, skipped_out)
    return OK


@inline
def member_winner(w, e, theta, s, b, search):
    """The winner of member e at theta: searched (and written to s[e, b]) if ``search``, else s[e, b]."""
    if search:
        s[e, b] = winner(w[e], theta)
    return s[e, b]


@jit
def update(w, A, theta, u, tau, v, params, shape, s, search, skipped_out, validate):
    """One trial per member with any v: theta (E|1, n), u and v (E|1, k), tau (E|1, m),
    params (E|1, 4); u is only checked. s (E, 1): the winners, searched (and written) if
    ``search``. skipped_out (E,) receives the skip flags. The parameters' ranges are always
    checked, the inputs' finiteness if ``validate``."""
    E = w.shape[0]
    for e in range(params.shape[0]):  # always (python numbers are always checked)
        p = params[e]
        if not params_ok(p[0], p[1], p[2], p[3]):
            return BAD_PARAMETER
    if validate and not (all_finite(theta) and all_finite(u) and all_finite(tau) and all_finite(v)):
        return BAD_INPUT
    m, k = tau.shape[1], v.shape[1]
    scratch = make_scratch(shape, w.shape[2], m, k)
    tau_e = np.empty(m)
    v_e = np.empty(k)
    for e in range(E):
        th = theta[e if theta.shape[0] > 1 else 0]
        s_e = member_winner(w, e, th, s, 0, search)
        te = tau[e if tau.shape[0] > 1 else 0]
        ve = v[e if v.shape[0] > 1 else 0]
        for i in range(m):
            tau_e[i] = te[i]
        for i in range(k):
            v_e[i] = ve[i]
        p = params[e if params.shape[0] > 1 else 0]
        w_e, A_e = w[e].reshape(-1), A[e].reshape(-1)
        skipped_out[e] = rule(w_e, A_e, s_e, th, tau_e, v_e, p[0], p[1], p[2], p[3], shape, scratch)
    return OK


@jit
def update_scalars(w, A, theta, u, tau, v, eps, eps_out, sigma, sigma_out, shape, s, search, skipped_out, validate):
    """:func:`update` with the same python-number parameters for every member."""
    params = np.empty((1, 4))
    params[0, 0], params[0, 1], params[0, 2], params[0, 3] = eps, eps_out, sigma, sigma_out
    return update(w, A, theta, u, tau, v, params, shape, s, search, skipped_out, validate)


@jit
def forward(w, A, theta, u, s, search, tau_out):
    """τ = A_s u (13.4) for theta (E|1, B, n), u (E|1, B|1, k) into tau_out (E, B, m); s (E, B)
    the winners, searched (and written) if ``search``. Returns False (and writes no τ) if θ or u
    is not finite."""
    if not (all_finite(theta) and all_finite(u)):
        return False
    E, B = tau_out.shape[0], tau_out.shape[1]
    for e in range(E):
        th_e = theta[e if theta.shape[0] > 1 else 0]
        u_e = u[e if u.shape[0] > 1 else 0]
        for b in range(B):
            s_e = member_winner(w, e, th_e[b], s, b, search)
            torque(A[e, s_e], u_e[b if u_e.shape[0] > 1 else 0], tau_out[e, b])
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


@jit
def best_two(w, theta, dist, first, second):
    """For points theta (B, n) and every member of w (E, R, n): the distance to the winner
    into dist (E, B) and the best and second-best sites into first, second (E, B) (the same
    squared distances as :func:`winner`; ties to the lower index)."""
    E, R, n = w.shape
    for e in range(E):
        for b in range(theta.shape[0]):
            d1, d2, s1, s2 = np.inf, np.inf, 0, 0
            for r in range(R):
                d = 0.0
                for j in range(n):
                    x = w[e, r, j] - theta[b, j]
                    d += x * x
                if d < d1:
                    d2, s2 = d1, s1
                    d1, s1 = d, r
                elif d < d2:
                    d2, s2 = d, r
            dist[e, b] = math.sqrt(d1)
            first[e, b] = s1
            second[e, b] = s2


@jit
def gravity(w, A, g, theta, drift, params, inv_hold, shape, s, search, validate):
    """The gravity rule (docs/science.md §7) for one trial per member, in place: s the winner of
    θ, g* = g_s − ε′ A_s v_h / T_h, g_r ← g_r + h′_rs (g* − g_r).

    w (E, R, n), A (E, R, m·k), g (E, R, m); theta (E|1, n), drift (E|1, k) the drift v_h;
    params (E|1, 2) ε′, σ′; inv_hold = 1 / T_h; s (E, 1) the winners, searched (and written)
    if ``search``. Returns a status (nothing written unless OK)."""
    E, m = g.shape[0], g.shape[2]
    for e in range(params.shape[0]):
        eo, so = params[e, 0], params[e, 1]
        if not (math.isfinite(eo) and math.isfinite(so) and eo >= 0.0 and so >= 0.0):
            return BAD_PARAMETER
    if validate and not (all_finite(theta) and all_finite(drift)):
        return BAD_INPUT
    scratch = make_scratch(shape, w.shape[2], m, 1)
    fac, weight, wexp, texp = scratch[0], scratch[6], scratch[3], scratch[4]
    g_star = np.empty(m)
    for e in range(E):
        th = theta[e if theta.shape[0] > 1 else 0]
        v_h = drift[e if drift.shape[0] > 1 else 0]
        p = params[e if params.shape[0] > 1 else 0]
        s_e = member_winner(w, e, th, s, 0, search)
        gain = p[0] * inv_hold  # ε′ / T_h
        torque(A[e, s_e], v_h, g_star)  # A_s v_h
        for i in range(m):
            g_star[i] = g[e, s_e, i] - gain * g_star[i]
        box = factors(p[1], s_e, shape, fac)
        blend_rows(g[e].reshape(-1), m, g_star, box, fac, 1.0, shape, weight, wexp, texp)
    return OK


@jit
def hold(w, g, theta, s, search, out):
    """out[e, b] = g[e, s] for the winners s of member e at theta (E|1, B, n), s (E, B) searched
    (and written) if ``search``; False (nothing written) if θ is not finite."""
    if not all_finite(theta):
        return False
    for e in range(out.shape[0]):
        th_e = theta[e if theta.shape[0] > 1 else 0]
        for b in range(out.shape[1]):
            s_e = member_winner(w, e, th_e[b], s, b, search)
            for i in range(out.shape[2]):
                out[e, b, i] = g[e, s_e, i]
    return True


# ------------------------------------------------------------------ the readouts (torch_ballistic.readout)


@jit
def nearest_k(w_e, theta_t, K, best_d2, best_i):
    """The K sites of w_e (R, n) nearest to θ, ascending, ties to the lower index (a stable
    sort's first K): squared distances into best_d2[:K], sites into best_i[:K]."""
    R, n = w_e.shape
    for j in range(K):
        best_d2[j] = np.inf
        best_i[j] = 0
    for r in range(R):
        d = 0.0
        for c in range(n):
            x = w_e[r, c] - theta_t[c]
            d += x * x
        if d < best_d2[K - 1]:
            j = K - 1
            while j > 0 and best_d2[j - 1] > d:
                best_d2[j] = best_d2[j - 1]
                best_i[j] = best_i[j - 1]
                j -= 1
            best_d2[j] = d
            best_i[j] = r


@jit
def readout_matrix(w_e, A_e, theta_t, K, linear, bandwidth, ridge, best_d2, best_i, omega, G, rhs, out):
    """A(θ) of the blend (``linear`` False) or linear readout over the K nearest sites into out
    (m·k,) (torch_ballistic.readout.matrix, the same steps; K = 1: A_s itself); scratch: best_d2,
    best_i, omega (≥ K,), G (n+1, n+1), rhs (n+1, m·k)."""
    nearest_k(w_e, theta_t, K, best_d2, best_i)
    n, f = w_e.shape[1], out.shape[0]
    if K == 1:
        for q in range(f):
            out[q] = A_e[best_i[0], q]
        return
    d_K = math.sqrt(max(best_d2[K - 1], 0.0))
    h = d_K * bandwidth
    total = 0.0
    for j in range(K):
        ratio = math.sqrt(max(best_d2[j], 0.0)) / h if h > 0 else 0.0
        omega[j] = math.exp(-0.5 * ratio * ratio)
        total += omega[j]
    if not linear:
        for q in range(f):
            x = 0.0
            for j in range(K):
                x += omega[j] * A_e[best_i[j], q]
            out[q] = x / total
        return
    p = n + 1
    for a in range(p):
        for b in range(p):
            G[a, b] = 0.0
        for q in range(f):
            rhs[a, q] = 0.0
    for j in range(K):
        r = best_i[j]
        for a in range(p):
            xa = 1.0 if a == 0 else w_e[r, a - 1] - theta_t[a - 1]
            wa = omega[j] * xa
            for b in range(p):
                xb = 1.0 if b == 0 else w_e[r, b - 1] - theta_t[b - 1]
                G[a, b] += wa * xb
            for q in range(f):
                rhs[a, q] += wa * A_e[r, q]
    scale = ridge * total * d_K * d_K
    if not scale > 0:
        scale = ridge
    for a in range(1, p):
        G[a, a] += scale
    # Cholesky G = L Lᵀ in place (lower triangle), then L y = rhs, Lᵀ β = y; only β_0 is kept
    for a in range(p):
        for b in range(a + 1):
            x = G[a, b]
            for c in range(b):
                x -= G[a, c] * G[b, c]
            if a == b:
                G[a, a] = math.sqrt(x) if x > 0 else 1e-300
            else:
                G[a, b] = x / G[b, b]
    for q in range(f):
        for a in range(p):
            x = rhs[a, q]
            for c in range(a):
                x -= G[a, c] * rhs[c, q]
            rhs[a, q] = x / G[a, a]
        for a in range(p - 1, -1, -1):
            x = rhs[a, q]
            for c in range(a + 1, p):
                x -= G[c, a] * rhs[c, q]
            rhs[a, q] = x / G[a, a]
        out[q] = rhs[0, q]


@jit
def readout_forward(w, A, theta, u, Ks, linear, bandwidth, ridge, tau_out, mat_out):
    """τ = A(θ) u of the blend or linear readout over the K nearest sites (Ks (E|1,): K per
    member), for theta (E|1, B, n) and u (E|1, B|1, k), into tau_out (E, B, m) and the matrices
    into mat_out (E, B, m·k). Returns False (and writes nothing) if θ or u is not finite."""
    if not (all_finite(theta) and all_finite(u)):
        return False
    E, B, n, f = tau_out.shape[0], tau_out.shape[1], w.shape[2], A.shape[2]
    top = Ks.max()
    best_d2, best_i, omega = np.empty(top), np.empty(top, dtype=np.int64), np.empty(top)
    G, rhs = np.empty((n + 1, n + 1)), np.empty((n + 1, f))
    for e in range(E):
        th_e = theta[e if theta.shape[0] > 1 else 0]
        u_e = u[e if u.shape[0] > 1 else 0]
        K = Ks[e if Ks.shape[0] > 1 else 0]
        for b in range(B):
            readout_matrix(w[e], A[e], th_e[b], K, linear, bandwidth, ridge, best_d2, best_i, omega, G, rhs,
                           mat_out[e, b])  # fmt: skip
            torque(mat_out[e, b], u_e[b if u_e.shape[0] > 1 else 0], tau_out[e, b])
    return True


@jit
def crc32c(data, table):
    """CRC-32C of the bytes ``data`` (uint8, 1-D) with ``table``, the remainders of each byte (TensorBoard's
    ``CRC_TABLE``), one byte a step:
    what TensorBoard's record format checks (its own Python loop, about 0.25 µs a byte)."""
    crc = 0xFFFFFFFF
    for i in range(data.shape[0]):
        crc = table[(crc ^ data[i]) & 0xFF] ^ (crc >> 8)
    return crc ^ 0xFFFFFFFF


@jit
def schedule_values(initial, ratio, t_max, start, out):
    """out[i, m] = initial[m] · ratio[m] ** ((start + i) / t_max) for the rows i of out (steps, M):
    the python expression of :class:`~torch_ballistic.schedules.ExponentialSchedule`, with the same
    operations (the quotient of two ints, the C library's pow, a product), so the same bits."""
    for i in range(out.shape[0]):
        e = (start + i) / t_max
        for m in range(out.shape[1]):
            out[i, m] = initial[m] * ratio[m] ** e
