"""The numba kernels behind :mod:`torch_ballistic.fastphysics` (see its docstring).

Forward kinematics of every frame, the tip Jacobian J, the mass matrix M, P = J M⁻¹ and the
impulse matrix A of a serial chain, one configuration after another, from the plain arrays of
:class:`~torch_ballistic.fastphysics.ChainArrays`. The same formulas, in the same order of
operations where that is cheap, as the torch path: pytorch-kinematics' forward kinematics
(local transform = joint origin @ joint motion, world = parent world @ local),
:func:`~torch_ballistic.chain.tip_jacobian`,
:func:`~torch_ballistic.dynamics.mass_matrix_from_frames`; the solves differ (a Cholesky
factorization of M where torch runs an LU factorization), so results agree to rounding.

Imported by :mod:`torch_ballistic.fastphysics` only, with numba's cache folder set (never the
package folder). Top-level functions, so that numba caches their machine code on disk; they
release the GIL (``nogil``), so that the wrapper runs parts of a batch in several Python
threads (disjoint rows of the same outputs), each with the same arithmetic. All
arrays are float64 (int64 indices, boolean flags) and C-contiguous; nothing is checked here
(bounds checks are off): the wrapper checks the arrays' shapes once.

Each batch kernel writes a status per configuration: :data:`OK`, :data:`BAD_THETA` (a NaN or
inf joint value: nothing computed), :data:`NOT_POSITIVE_DEFINITE` (M's Cholesky factorization
met a pivot <= 0) or :data:`SINGULAR` (a zero pivot in the 3 × 3 solve of A: J, or J M⁻¹ Jᵀ,
singular); outputs of a configuration without :data:`OK` are left unwritten. Each returns the
number of configurations without :data:`OK`.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

from ._kernels import all_finite

jit = njit(cache=True, nogil=True, fastmath=False, error_model="numpy", boundscheck=False)

OK = 0
BAD_THETA = 1
NOT_POSITIVE_DEFINITE = 2
SINGULAR = 3

WANT_J = 1
WANT_M = 2
WANT_P = 4
WANT_A = 8


@jit
def forward_kinematics(th, origin_rot, origin_pos, frame_dof, revolute, axes, R, o, rot, loc, lp):
    """World rotations R (F, 3, 3) and origins o (F, 3) of every frame at joint values th (n,).

    Frame k: T_k = T_{k−1} · (O_k · Q_k(θ)), O_k the joint origin, Q_k the rotation about the
    unit axis by θ_j (revolute: Rodrigues' formula as pytorch-kinematics writes it) or the
    translation along it by θ_j (prismatic), the identity for a fixed joint; T_0 = O_0.
    Scratch: rot, loc (3, 3), lp (3,).
    """
    F = origin_rot.shape[0]
    for a in range(3):
        o[0, a] = origin_pos[0, a]
        for c in range(3):
            R[0, a, c] = origin_rot[0, a, c]
    for k in range(1, F):
        j = frame_dof[k]
        if j >= 0 and revolute[j]:
            kx, ky, kz = axes[j, 0], axes[j, 1], axes[j, 2]
            c = math.cos(th[j])
            s = math.sin(th[j])
            omc = 1.0 - c
            rot[0, 0] = c + kx * kx * omc
            rot[0, 1] = kx * ky * omc - kz * s
            rot[0, 2] = kx * kz * omc + ky * s
            rot[1, 0] = ky * kx * omc + kz * s
            rot[1, 1] = c + ky * ky * omc
            rot[1, 2] = ky * kz * omc - kx * s
            rot[2, 0] = kz * kx * omc - ky * s
            rot[2, 1] = kz * ky * omc + kx * s
            rot[2, 2] = c + kz * kz * omc
            for a in range(3):
                for b in range(3):
                    loc[a, b] = (
                        origin_rot[k, a, 0] * rot[0, b]
                        + origin_rot[k, a, 1] * rot[1, b]
                        + origin_rot[k, a, 2] * rot[2, b]
                    )
                lp[a] = origin_pos[k, a]
        elif j >= 0:  # prismatic
            d = th[j]
            t0, t1, t2 = axes[j, 0] * d, axes[j, 1] * d, axes[j, 2] * d
            for a in range(3):
                for b in range(3):
                    loc[a, b] = origin_rot[k, a, b]
                lp[a] = (
                    origin_rot[k, a, 0] * t0 + origin_rot[k, a, 1] * t1 + origin_rot[k, a, 2] * t2 + origin_pos[k, a]
                )
        else:  # fixed
            for a in range(3):
                for b in range(3):
                    loc[a, b] = origin_rot[k, a, b]
                lp[a] = origin_pos[k, a]
        for a in range(3):
            r0, r1, r2 = R[k - 1, a, 0], R[k - 1, a, 1], R[k - 1, a, 2]
            for b in range(3):
                R[k, a, b] = r0 * loc[0, b] + r1 * loc[1, b] + r2 * loc[2, b]
            o[k, a] = r0 * lp[0] + r1 * lp[1] + r2 * lp[2] + o[k - 1, a]


@jit
def point_jacobian(z, o, dof_frames, revolute, x0, x1, x2, frame, scale, out):
    """out (3, n) = scale · ∂x/∂θ of the point x rigidly attached to frame ``frame``: column j
    z_j × (x − p_j) (revolute) or z_j (prismatic), zero for the joints after the frame."""
    n = dof_frames.shape[0]
    for j in range(n):
        k = dof_frames[j]
        if k > frame:
            out[0, j] = 0.0
            out[1, j] = 0.0
            out[2, j] = 0.0
        elif revolute[j]:
            d0, d1, d2 = x0 - o[k, 0], x1 - o[k, 1], x2 - o[k, 2]
            out[0, j] = (z[j, 1] * d2 - z[j, 2] * d1) * scale
            out[1, j] = (z[j, 2] * d0 - z[j, 0] * d2) * scale
            out[2, j] = (z[j, 0] * d1 - z[j, 1] * d0) * scale
        else:
            out[0, j] = z[j, 0] * scale
            out[1, j] = z[j, 1] * scale
            out[2, j] = z[j, 2] * scale


@jit
def jacobian_and_mass(
    R,
    o,
    dof_frames,
    revolute,
    axes,
    body_frame,
    body_mass,
    body_com,
    body_inertia,
    body_rotational,
    z,
    J,
    M,
    g,
    RI,
    Iw,
    t,
):
    """The tip Jacobian J (3, n) and the mass matrix M (n, n) from the frames R, o of one
    configuration.

    M = Σ_l m_l Jᵥ,ₗᵀ Jᵥ,ₗ + J_ω,ₗᵀ (R_l I_l R_lᵀ) J_ω,ₗ, Jᵥ,ₗ the linear Jacobian of body l's
    centre of mass o_k + R_k c_l, J_ω,ₗ its angular Jacobian (columns z_j of the revolute
    joints up to its frame), as :func:`~torch_ballistic.dynamics.mass_matrix_from_frames`.
    Scratch: z (n, 3) the joints' world axes, g (3, n), RI, Iw (3, 3), t (n, 3).
    """
    n = dof_frames.shape[0]
    tip = R.shape[0] - 1
    for j in range(n):
        k = dof_frames[j]
        a0, a1, a2 = axes[j, 0], axes[j, 1], axes[j, 2]
        for a in range(3):
            z[j, a] = R[k, a, 0] * a0 + R[k, a, 1] * a1 + R[k, a, 2] * a2
    point_jacobian(z, o, dof_frames, revolute, o[tip, 0], o[tip, 1], o[tip, 2], tip, 1.0, J)

    for j in range(n):
        for m in range(n):
            M[j, m] = 0.0
    for i in range(body_frame.shape[0]):
        k = body_frame[i]
        c0, c1, c2 = body_com[i, 0], body_com[i, 1], body_com[i, 2]
        x0 = o[k, 0] + (R[k, 0, 0] * c0 + R[k, 0, 1] * c1 + R[k, 0, 2] * c2)
        x1 = o[k, 1] + (R[k, 1, 0] * c0 + R[k, 1, 1] * c1 + R[k, 1, 2] * c2)
        x2 = o[k, 2] + (R[k, 2, 0] * c0 + R[k, 2, 1] * c1 + R[k, 2, 2] * c2)
        point_jacobian(z, o, dof_frames, revolute, x0, x1, x2, k, math.sqrt(body_mass[i]), g)
        for j in range(n):  # the joints up to frame k (dof_frames increase): G^T G, row by row
            if dof_frames[j] > k:
                break
            for m in range(j, n):
                if dof_frames[m] > k:
                    break
                s = M[j, m]
                s += g[0, j] * g[0, m]
                s += g[1, j] * g[1, m]
                s += g[2, j] * g[2, m]
                M[j, m] = s
    for i in range(body_frame.shape[0]):
        if not body_rotational[i]:
            continue
        k = body_frame[i]
        for a in range(3):  # Iw = (R I) Rᵀ
            for b in range(3):
                RI[a, b] = (
                    R[k, a, 0] * body_inertia[i, 0, b]
                    + R[k, a, 1] * body_inertia[i, 1, b]
                    + (R[k, a, 2] * body_inertia[i, 2, b])
                )
        for a in range(3):
            for b in range(3):
                Iw[a, b] = RI[a, 0] * R[k, b, 0] + RI[a, 1] * R[k, b, 1] + RI[a, 2] * R[k, b, 2]
        for j in range(n):  # t_j = z_jᵀ Iw
            if dof_frames[j] > k:
                break
            if revolute[j]:
                for b in range(3):
                    t[j, b] = z[j, 0] * Iw[0, b] + z[j, 1] * Iw[1, b] + z[j, 2] * Iw[2, b]
        for j in range(n):
            if dof_frames[j] > k:
                break
            if not revolute[j]:
                continue
            for m in range(j, n):
                if dof_frames[m] > k:
                    break
                if revolute[m]:
                    M[j, m] += t[j, 0] * z[m, 0] + t[j, 1] * z[m, 1] + t[j, 2] * z[m, 2]
    for j in range(n):
        for m in range(j + 1, n):
            M[m, j] = M[j, m]


@jit
def cholesky(M, L):
    """The lower Cholesky factor L of the symmetric M (its lower triangle is read); False where a
    pivot is not > 0 (M not positive definite, or not finite)."""
    n = M.shape[0]
    for j in range(n):
        s = M[j, j]
        for k in range(j):
            s -= L[j, k] * L[j, k]
        if not s > 0.0:
            return False
        d = math.sqrt(s)
        L[j, j] = d
        for i in range(j + 1, n):
            s = M[i, j]
            for k in range(j):
                s -= L[i, k] * L[j, k]
            L[i, j] = s / d
    return True


@jit
def pulse_rows(L, J, P):
    """P (3, n) = J M⁻¹ from M's Cholesky factor L: each row solves M pᵀ = J[r]ᵀ (M symmetric)."""
    n = L.shape[0]
    for r in range(3):
        for i in range(n):  # L y = J[r]
            s = J[r, i]
            for k in range(i):
                s -= L[i, k] * P[r, k]
            P[r, i] = s / L[i, i]
        for i in range(n - 1, -1, -1):  # Lᵀ x = y
            s = P[r, i]
            for k in range(i + 1, n):
                s -= L[k, i] * P[r, k]
            P[r, i] = s / L[i, i]


@jit
def solve3(A, transpose, Bm, W, Y):
    """Y (3, m) = A⁻¹ Bm, or A⁻ᵀ Bm where ``transpose``, for A (3, 3), by Gaussian elimination
    with partial pivoting (as LAPACK's getrf/getrs); False for a zero pivot. Scratch: W (3, 3)."""
    m = Bm.shape[1]
    for a in range(3):
        for b in range(3):
            W[a, b] = A[b, a] if transpose else A[a, b]
        for c in range(m):
            Y[a, c] = Bm[a, c]
    for col in range(3):
        p, best = col, abs(W[col, col])
        for r in range(col + 1, 3):
            if abs(W[r, col]) > best:
                p, best = r, abs(W[r, col])
        if not best > 0.0:
            return False
        if p != col:
            for b in range(3):
                W[p, b], W[col, b] = W[col, b], W[p, b]
            for c in range(m):
                Y[p, c], Y[col, c] = Y[col, c], Y[p, c]
        for r in range(col + 1, 3):
            f = W[r, col] / W[col, col]
            for b in range(col + 1, 3):
                W[r, b] -= f * W[col, b]
            for c in range(m):
                Y[r, c] -= f * Y[col, c]
    for col in range(2, -1, -1):
        for c in range(m):
            s = Y[col, c]
            for r in range(col + 1, 3):
                s -= W[col, r] * Y[r, c]
            Y[col, c] = s / W[col, col]
    return True


@jit
def physics_range(
    theta,
    lo,
    hi,
    origin_rot,
    origin_pos,
    frame_dof,
    revolute,
    axes,
    dof_frames,
    body_frame,
    body_mass,
    body_com,
    body_inertia,
    body_rotational,
    want,
    J_out,
    M_out,
    P_out,
    A_out,
    status,
):
    """Configurations lo … hi−1 of theta (B, n): J (B, 3, n), M (B, n, n), P = J M⁻¹ (B, 3, n)
    and A (B, n, 3) into the outputs that ``want`` names (WANT_J | WANT_M | WANT_P | WANT_A;
    the others are not touched and may be empty), one status per configuration.

    A = M J⁻¹ for n = 3 (a solve with Jᵀ), Jᵀ (J M⁻¹ Jᵀ)⁻¹ for n > 3 (needs n >= 3).
    """
    F = origin_rot.shape[0]
    n = axes.shape[0]
    buf = np.empty(12 * F + 6 * 9 + 3 + 18 * n + 2 * n * n)  # one allocation for all the scratch
    R = buf[: 9 * F].reshape((F, 3, 3))
    o = buf[9 * F : 12 * F].reshape((F, 3))
    at = 12 * F
    rot = buf[at : at + 9].reshape((3, 3))
    loc = buf[at + 9 : at + 18].reshape((3, 3))
    RI = buf[at + 18 : at + 27].reshape((3, 3))
    Iw = buf[at + 27 : at + 36].reshape((3, 3))
    L3 = buf[at + 36 : at + 45].reshape((3, 3))
    W = buf[at + 45 : at + 54].reshape((3, 3))
    lp = buf[at + 54 : at + 57]
    at += 57
    z = buf[at : at + 3 * n].reshape((n, 3))
    t = buf[at + 3 * n : at + 6 * n].reshape((n, 3))
    J = buf[at + 6 * n : at + 9 * n].reshape((3, n))
    g = buf[at + 9 * n : at + 12 * n].reshape((3, n))
    P = buf[at + 12 * n : at + 15 * n].reshape((3, n))
    Y = buf[at + 15 * n : at + 18 * n].reshape((3, n))
    at += 18 * n
    M = buf[at : at + n * n].reshape((n, n))
    L = buf[at + n * n : at + 2 * n * n].reshape((n, n))
    solve = (want & (WANT_P | WANT_A)) != 0
    failed = 0
    for b in range(lo, hi):
        th = theta[b]
        if not all_finite(th):
            status[b] = BAD_THETA
            failed += 1
            continue
        forward_kinematics(th, origin_rot, origin_pos, frame_dof, revolute, axes, R, o, rot, loc, lp)
        jacobian_and_mass(R, o, dof_frames, revolute, axes, body_frame, body_mass, body_com, body_inertia,
                          body_rotational, z, J, M, g, RI, Iw, t)  # fmt: skip
        if want & WANT_J:
            for a in range(3):
                for j in range(n):
                    J_out[b, a, j] = J[a, j]
        if want & WANT_M:
            for i in range(n):
                for j in range(n):
                    M_out[b, i, j] = M[i, j]
        if solve:
            if not cholesky(M, L):
                status[b] = NOT_POSITIVE_DEFINITE
                failed += 1
                continue
            pulse_rows(L, J, P)
            if want & WANT_P:
                for a in range(3):
                    for j in range(n):
                        P_out[b, a, j] = P[a, j]
            if want & WANT_A:
                if n == 3:  # Jᵀ Aᵀ = M
                    if not solve3(J, True, M, W, Y):
                        status[b] = SINGULAR
                        failed += 1
                        continue
                else:  # L3 = J M⁻¹ Jᵀ = J Pᵀ; L3 Aᵀ = J
                    for a in range(3):
                        for c in range(3):
                            s = 0.0
                            for j in range(n):
                                s += J[a, j] * P[c, j]
                            L3[a, c] = s
                    if not solve3(L3, False, J, W, Y):
                        status[b] = SINGULAR
                        failed += 1
                        continue
                for j in range(n):
                    for a in range(3):
                        A_out[b, j, a] = Y[a, j]
        status[b] = OK
    return failed


@jit
def frames_range(theta, lo, hi, origin_rot, origin_pos, frame_dof, revolute, axes, R_out, o_out, status):
    """Forward kinematics of configurations lo … hi−1 of theta (B, n): R_out (F, B, 3, 3), o_out (F, B, 3)."""
    F = origin_rot.shape[0]
    R = np.empty((F, 3, 3))
    o = np.empty((F, 3))
    rot = np.empty((3, 3))
    loc = np.empty((3, 3))
    lp = np.empty(3)
    failed = 0
    for b in range(lo, hi):
        th = theta[b]
        if not all_finite(th):
            status[b] = BAD_THETA
            failed += 1
            continue
        forward_kinematics(th, origin_rot, origin_pos, frame_dof, revolute, axes, R, o, rot, loc, lp)
        for k in range(F):
            for a in range(3):
                o_out[k, b, a] = o[k, a]
                for c in range(3):
                    R_out[k, b, a, c] = R[k, a, c]
        status[b] = OK
    return failed
