"""Reading the map between its sites: the matrix A(θ) that a command τ = A(θ) u uses.

The chapter acts with the winner's matrix alone, τ = A_s u (13.4). Its sites are ordered in
joint space (that is what the lattice is for), so A(θ) can also be read from the K sites
nearest to θ, as the local linear maps and parametrized self-organizing maps that followed
the book do (the readouts below are this project's; docs/science.md §11):

- ``"winner"``: A(θ) = A_s, the chapter's;
- ``"blend"``: A(θ) = Σ_j ω_j A_j / Σ_j ω_j over the K nearest sites j, Gaussian weights
  ω_j = exp(−d_j² / (2h²)) of their joint-space distances d_j = ‖w_j − θ‖, with h the
  ``bandwidth`` times the K-th distance d_K (so the weights do not depend on the units);
- ``"linear"``: A(θ) = C, the intercept of the weighted affine least-squares fit
  A_j ≈ C + Σ_i B_i (w_j − θ)_i over the same sites and weights, with a ridge
  λ Σ_j ω_j d_K² on the slopes B_i only: a degenerate neighbourhood (sites on a line, or
  fewer than n + 1 of them) falls back toward the blend, whose value is the fit with B = 0.

K = 1 is the winner's readout, exactly (the nearest site, ties to the lowest index).

Every function here works member first on an ensemble, like :mod:`torch_ballistic.rule`:
w (E, R, n), A (E, R, m, k), θ (E|1, B, n). They are plain torch operations, batched and
differentiable in θ, w and A (the choice of the K sites is piecewise constant); the numba
kernel ``readout_forward`` (``torch_ballistic._kernels``, behind :mod:`torch_ballistic.compiled`)
computes the same on the CPU.
"""

from __future__ import annotations

import math
import numbers
from typing import NamedTuple

import numpy as np
import torch
from torch import Tensor

from . import compiled as _compiled
from . import rule
from ._checks import broadcasts, check_values, is_real
from ._inputs import _at, _batch, _flat, _public, _public_matrix, _ready, _search, _values
from .compiled import to_numpy

__all__ = ["READOUTS", "DEFAULT_K", "BANDWIDTH", "RIDGE", "Setting", "default_k", "check", "nearest", "weights",
           "matrix"]  # fmt: skip

READOUTS = ("winner", "blend", "linear")
"""The readouts, by name."""

BANDWIDTH = 0.5
"""h / d_K of the Gaussian weights (chosen on seeds 100–102, docs/science.md §11)."""

RIDGE = 1e-4
"""λ of the linear readout's ridge on the slopes, relative to Σ_j ω_j d_K² (docs/science.md §11)."""

DEFAULT_K = {"winner": "1", "blend": "2n", "linear": "4(n + 1)"}
"""K of each readout when none is given, for configurations of n joints (:func:`default_k`;
chosen on seeds 100–102 for n = 3, docs/science.md §11)."""


class Setting(NamedTuple):
    """A lattice's readout: what :meth:`~torch_ballistic.lattice.ExtendedKohonenMap.set_readout_` chose."""

    readout: str = "winner"
    k: int | tuple[int, ...] = 1  # K, or one per member (a sweep of K)
    learning: str = "winner"  # where observe() takes A* (13.5) from: "winner" or "readout"
    bandwidth: float = BANDWIDTH
    ridge: float = RIDGE


def default_k(readout: str, n: int, sites: int) -> int:
    """The readout's K for configurations of n joints on a lattice of ``sites`` sites."""
    k = {"winner": 1, "blend": 2 * n, "linear": 4 * (n + 1)}[readout]
    return min(sites, k)


def check(readout, k, sites: int, n: int, members: int | None = None) -> tuple[str, int | tuple[int, ...]]:
    """(readout, K) checked, K filled in from the defaults where None: ValueError for an
    unknown readout, TypeError or ValueError for a K that is no int in [1, sites]. An ensemble
    of ``members`` members may take one K per member (a sequence of ints: a sweep of K)."""
    if readout not in READOUTS:
        raise ValueError(f"readout must be one of {', '.join(map(repr, READOUTS))}; got {readout!r}")
    if k is None:
        return readout, default_k(readout, n, sites)
    if members is not None and isinstance(k, (list, tuple)):
        if len(k) != members:
            raise ValueError(f"k must be an int or one per member ({members}); got {len(k)} values")
        ks = tuple(check(readout, x, sites, n)[1] for x in k)
        return readout, ks[0] if len(set(ks)) == 1 else ks
    if not isinstance(k, numbers.Integral) or isinstance(k, bool):
        raise TypeError(f"k must be an int (the nearest sites of the readout); got {type(k).__name__} {k!r}")
    if not 1 <= k <= sites:
        raise ValueError(f"k must be an int in [1, {sites}] (at most the lattice's {sites} sites); got {k}")
    if readout == "winner" and k != 1:
        raise ValueError(f"k of the winner's readout is 1; got {k} (a blend of K sites is readout='blend')")
    return readout, int(k)


def nearest(w: Tensor, theta: Tensor, k: int) -> tuple[Tensor, Tensor]:
    """The k sites nearest to θ (E|1, B, n) among w (E, R, n): their distances (E, B, k),
    ascending, and indices (E, B, k), ties to the lower index."""
    d2 = rule.distances2(w, theta)  # (E, B, R)
    if k == 1:
        s = rule.winner(w, theta)
        return d2.gather(-1, s[..., None]).clamp_min(0).sqrt(), s[..., None]
    # a stable sort keeps ties in index order (topk does not promise to)
    d2s, idx = torch.sort(d2, dim=-1, stable=True)
    return d2s[..., :k].clamp_min(0).sqrt(), idx[..., :k]


def weights(d: Tensor, bandwidth: float = BANDWIDTH) -> Tensor:
    """Gaussian weights ω_j = exp(−d_j² / (2h²)), h = bandwidth · d_K, of distances d (..., K)
    sorted ascending; all 1 where d_K = 0 (every site at θ)."""
    h = d[..., -1:] * bandwidth
    ratio = torch.where(h > 0, d / torch.where(h > 0, h, torch.ones_like(h)), torch.zeros_like(d))
    return torch.exp(-0.5 * ratio * ratio)


def _gather(x: Tensor, idx: Tensor) -> Tensor:
    """x[e, idx[e, b, j]] for x (E, R, ...) and idx (E, B, K): (E, B, K, ...)."""
    E = idx.shape[0]
    return x[torch.arange(E, device=idx.device).view(E, 1, 1), idx]


def matrix(w: Tensor, A: Tensor, theta: Tensor, readout: str, k: int, bandwidth: float = BANDWIDTH,
           ridge: float = RIDGE) -> Tensor:  # fmt: skip
    """A(θ) of the readout over the k nearest sites, (E, B, m, k_vel), for θ (E|1, B, n).

    ``readout`` and ``k`` as :func:`check` returns them; ``bandwidth`` h / d_K and ``ridge`` λ
    as in the module's docstring."""
    E = w.shape[0]
    theta = theta.expand(E, *theta.shape[1:]) if theta.shape[0] != E else theta
    if readout == "winner" or k == 1:
        return _gather(A, rule.winner(w, theta)[..., None])[:, :, 0]
    d, idx = nearest(w, theta, k)
    omega = weights(d, bandwidth)  # (E, B, K)
    A_j = _gather(A, idx)  # (E, B, K, m, kv)
    if readout == "blend":
        return (omega[..., None, None] * A_j).sum(2) / omega.sum(2)[..., None, None]
    # the normal equations in float64 whatever the lattice's dtype (as the kernel has them): their
    # condition grows with the square of the sites' spread
    n, dtype = w.shape[-1], A.dtype
    d, omega, A_j = d.double(), omega.double(), A_j.double()
    offsets = (_gather(w, idx) - theta[:, :, None, :]).double()
    X = torch.cat([torch.ones_like(d)[..., None], offsets], dim=-1)  # (E, B, K, n + 1)
    XtW = X.mT * omega[..., None, :]  # (E, B, n+1, K)
    G = XtW @ X
    scale = ridge * omega.sum(-1) * d[..., -1].square()  # λ Σ ω d_K²
    scale = torch.where(scale > 0, scale, torch.ones_like(scale) * ridge)  # every site at θ: the slopes are 0
    eye = torch.eye(n + 1, dtype=torch.float64, device=w.device)
    eye[0, 0] = 0
    G = G + scale[..., None, None] * eye
    Y = A_j.flatten(-2)  # (E, B, K, m·kv)
    beta = torch.linalg.solve(G, XtW @ Y)  # (E, B, n+1, m·kv)
    return beta[..., 0, :].reshape(*A_j.shape[:2], *A.shape[-2:]).to(dtype)


# ------------------------------------------------------------------ a lattice's readout


def choice(lat, readout, k) -> tuple:
    """(readout, K, bandwidth, ridge) of a call: the given ones, else the lattice's."""
    own = lat.__dict__["_readout"]
    if readout is None and k is None:
        return own.readout, own.k, own.bandwidth, own.ridge
    readout, k = check(own.readout if readout is None else readout, k, lat.n_sites, lat.in_features, lat.ensemble)
    return readout, k, own.bandwidth, own.ridge


def read_forward(lat, theta, u, winner, readout, k) -> Tensor | None:
    """forward's τ for a readout other than the winner's, or None for the winner's."""
    how = choice(lat, readout, k)
    if how[0] == "winner":
        return None
    if winner is not None:
        raise ValueError(f"winner= applies to the winner's readout; {how[0]!r} reads {how[1]} sites")
    return read(lat, theta, u, how)[0]


def _matrices(lat, theta: Tensor, readout: str, k, bandwidth: float, ridge: float) -> Tensor:
    """:func:`matrix` of the lattice's members for θ (E|1, B, n); k an int or one per member
    (the members of each K together)."""
    if isinstance(k, int):
        return matrix(lat._wE, lat._AE, theta, readout, k, bandwidth, ridge)
    w, A = lat._wE, lat._AE
    theta = theta.expand(w.shape[0], *theta.shape[1:])
    parts, order = [], []
    for K in sorted(set(k)):
        members = [e for e, x in enumerate(k) if x == K]
        idx = torch.tensor(members, device=w.device)
        parts.append(matrix(w[idx], A[idx], theta[idx], readout, K, bandwidth, ridge))
        order += members
    out = torch.cat(parts)
    return out[torch.tensor(order, device=w.device).argsort()]


def read(lat, theta, u, how) -> tuple[Tensor, Tensor]:
    """(τ = A(θ) u, A(θ)) of the readout ``how`` (not the winner's), public forms."""
    readout, k, bandwidth, ridge = how
    if k == 1:  # the winner's, exactly (one K of several that is 1: the kernel's and matrix()'s own case)
        tau = lat.forward(theta, u, readout="winner")
        return tau, None
    views = lat._views()
    m, kv = lat.out_features, lat.velocity_features
    ready = views is not None and u is not None and _ready(lat, views, (theta, lat.in_features), (u, kv))
    if ready and (got := _compiled.readout(views, ready[0][:, None], ready[1][:, None], k, readout == "linear",
                                           bandwidth, ridge, m)) is not None:  # fmt: skip
        tau = torch.from_numpy(got[0][0, 0] if lat.ensemble is None else got[0][:, 0])
        return tau, None
    th = _batch(lat, theta, "theta", lat.in_features, "joint")
    uu = _batch(lat, u, "u", lat.velocity_features, "velocity") if u is not None else None
    batch = tuple(th.shape[1:-1])
    if uu is not None:
        batch_u = tuple(uu.shape[1:-1])
        if batch_u not in (batch, ()) and not broadcasts(batch, batch_u):
            raise ValueError(f"the batch shapes of theta and u must broadcast; got theta of shape "
                             f"{tuple(theta.shape)} and u of shape {tuple(u.shape)}")  # fmt: skip
    grad = torch.is_grad_enabled() and (th.requires_grad or (uu is not None and uu.requires_grad))
    if views is not None and not grad and (uu is None or tuple(uu.shape[1:-1]) in (batch, ())):
        uf = to_numpy(_flat(uu)) if uu is not None else np.zeros((1, 1, kv), dtype=views[0].dtype)
        got = _compiled.readout(views, to_numpy(_flat(th)), uf, k, readout == "linear", bandwidth, ridge, m)
        if got is None:
            check_values({"theta": th} if uu is None else {"theta": th, "u": uu}, {}, failed=True)
        tau, mat = (torch.from_numpy(x) for x in got)
        tau = _public(lat, tau.reshape(lat._E, *batch, m))
        mat = _public_matrix(lat, mat.reshape(lat._E, *batch, m, kv))
        return tau, mat
    _values({"theta": th} if uu is None else {"theta": th, "u": uu}, {})
    mat = _matrices(lat, _flat(th), readout, k, bandwidth, ridge)  # (E, B, m, kv)
    mat = mat.reshape(lat._E, *batch, m, kv)
    if uu is None:
        return None, _public_matrix(lat, mat)
    if len(uu.shape[1:-1]) < len(batch):
        uu = uu.reshape(uu.shape[0], *([1] * (len(batch) - len(uu.shape[1:-1]))), *uu.shape[1:])
    elif len(uu.shape[1:-1]) > len(batch):
        mat = mat.reshape(mat.shape[0], *([1] * (len(uu.shape[1:-1]) - len(batch))), *mat.shape[1:])
    return _public(lat, rule.torque(mat, uu)), _public_matrix(lat, mat)


class Readouts:
    """The readout methods of :class:`~torch_ballistic.lattice.ExtendedKohonenMap` (a mixin:
    the lattice keeps its setting in ``__dict__["_readout"]``)."""

    readout = property(lambda self: self.__dict__["_readout"].readout,
                       doc="The readout that :meth:`forward` uses by default (:meth:`set_readout_`).")  # fmt: skip
    readout_k = property(lambda self: self.__dict__["_readout"].k, doc="Its K nearest sites.")
    readout_learning = property(lambda self: self.__dict__["_readout"].learning,
                                doc="Where :meth:`observe` takes A* (13.5) from: 'winner' or 'readout'.")  # fmt: skip

    def set_readout_(self, readout: str = "winner", k: int | None = None, *, learning: str = "winner",
                     bandwidth: float = BANDWIDTH,
                     ridge: float = RIDGE) -> Readouts:  # fmt: skip
        """Choose the readout that :meth:`forward` (and so a trainer's command) uses by default, and
        what :meth:`observe` learns from (:mod:`torch_ballistic.readout`, docs/science.md §11).

        Args:
            readout: "winner" (τ = A_s u, the chapter's; the default), "blend" or "linear".
            k: its K nearest sites, an int in [1, n_sites] (None: the readout's default,
                :func:`default_k`); for an ensemble also one int per member (a sweep of K; K = 1
                is the winner's readout).
            learning: "winner": :meth:`observe` is the chapter's :meth:`update_`; "readout": its
                A* of (13.5) starts from the readout's A(θ) instead of A_s (spread by h′ as usual).
            bandwidth: h / d_K of the Gaussian weights, > 0.
            ridge: λ ≥ 0 of the linear readout's ridge on its slopes, relative to Σ ω_j d_K².

        Returns:
            self. The setting is not part of the state dict (a run's configuration keeps it).
        """
        readout, k = check(readout, k, self.n_sites, self.in_features, self.ensemble)
        if learning not in ("winner", "readout"):
            raise ValueError(f"learning must be 'winner' or 'readout'; got {learning!r}")
        if not (is_real(bandwidth) and 0 < bandwidth < math.inf):
            raise ValueError(f"bandwidth must be a finite number > 0 (h / d_K); got {bandwidth!r}")
        if not (is_real(ridge) and 0 <= ridge < math.inf):
            raise ValueError(f"ridge must be a finite number >= 0; got {ridge!r}")
        self.__dict__["_readout"] = Setting(readout, k, learning, float(bandwidth), float(ridge))
        return self

    def readout_matrix(self, theta: Tensor, *, readout: str | None = None, k: int | None = None) -> Tensor:
        """The matrix A(θ) that the readout acts with at θ (docs/science.md §11): A_s for the
        winner's, the blend or the affine fit of the k nearest sites' A_r otherwise
        (:mod:`torch_ballistic.readout`). Differentiable in θ, w and A on the torch execution.

        Args:
            theta: joint configurations θ [rad], as for :meth:`winner`.
            readout, k: as for :meth:`forward` (default: :meth:`set_readout_`'s).

        Returns:
            A(θ): (..., out_features, velocity_features) for a single lattice, (..., E,
            out_features, velocity_features) for an ensemble.
        """
        how = choice(self, readout, k)
        if how[0] == "winner" or how[1] == 1:
            th = _batch(self, theta, "theta", self.in_features, "joint")
            _values({"theta": th}, {})
            s = _search(self, th)
            return _public_matrix(self, _at(self, self._AE, s))
        return read(self, theta, None, how)[1]

    def observe(self, theta: Tensor, u: Tensor, tau: Tensor, v: Tensor, **par) -> Tensor:
        """A trial's update as a trainer calls it: :meth:`update_` (the chapter's), or with
        :meth:`set_readout_`'s ``learning="readout"`` its A* from the readout's A(θ)."""
        if self.__dict__["_readout"].learning == "winner":
            return self.update_(theta, u, tau, v, **par)
        th = theta.detach()
        return self.update_(theta, u, tau, v, matrix=self.readout_matrix(th), **par)
