"""Locally weighted ridge regression on the stored trials: the ``lwr`` baseline (docs/science.md §11).

The learner keeps the trials it observed, (θ_i, v_i, τ_i) per member, and fits a matrix A(θ) at
every query θ from the ``k`` trials nearest to it (Euclidean distance in joint space):

    A(θ) = argmin_A  Σ_i w̃_i ‖A v_i − τ_i‖² + λ ‖A − A₀(θ)‖²_F
         = (Σ_i w̃_i τ_i v_iᵀ + λ A₀) (Σ_i w̃_i v_i v_iᵀ + λ I)⁻¹,

and commands τ = A(θ) u (13.4). The weights are Gaussian, w_i = exp(−d_i² / (2h²)), with the
bandwidth h = ``bandwidth`` × d_k relative to the distance d_k of the k-th neighbour (of the
farthest stored trial while fewer than k are stored), and normalized, w̃_i = w_i / Σ_j w_j.

The ridge λ (``ridge``) is thus relative to the total weight Σ_j w_j: it compares with the
weighted mean of v vᵀ (about ⟨‖v‖²⟩ / 3 ≈ 0.2 (m/s)² for the chapter's targets in the unit
ball), whatever k, the bandwidth or the density of the stored trials, and the normalization
makes the fit independent of the weights' scale (they are computed relative to the nearest
trial's, which never underflows). The prior A₀(θ) is the initial A_r of the site nearest to θ in
the map's initial state (13.8), same α and seeds, per member: what the map starts from. With no
stored trial A(θ) = A₀(θ); with one trial and λ → 0 the fit is the map's rule (13.5) with ε′ = 1
on A₀, the least change of A₀ that moves the tip at v_1 for τ_1. A floor of √ε × tr(G) / 3 on the
ridge (ε the dtype's machine epsilon, G = Σ w̃_i v_i v_iᵀ) keeps the 3 × 3 system regular for
λ = 0 with fewer than three independent trials; it biases A by about √ε relatively.

Memory: at most ``memory`` trials per member, preallocated (E, M, ·) tensors filled as a ring:
once full, each new trial replaces the oldest. Trials with ‖v‖² ≤ :data:`~torch_ballistic.rule.SKIP_THRESHOLD`
carry no direction and are not stored (``observe`` says they were skipped). Members are
independent: member k of an ensemble gives the numbers of a single run of its seed.

The learner learns no holding torques (``hold_torque`` is 0): it serves the ballistic task
without gravity, and :func:`build` refuses any other.
"""

from __future__ import annotations

from typing import Any

import torch
from torch import Tensor

from .lattice import ExtendedKohonenMap
from .rule import SKIP_THRESHOLD
from .trials import initial_map

__all__ = ["LWRLearner", "build"]


class LWRLearner:
    """Locally weighted ridge regression of τ on v around each query θ (the module's text), E members.

    Args:
        prior_w: (E, R, n) the initial map's sites w_r (joint space).
        prior_A: (E, R, n, 3) their initial A_r: the prior A₀(θ) is the A_r of the site nearest to θ.
        k: nearest stored trials of a query (k ≥ 1).
        bandwidth: the Gaussian weights' width h relative to the k-th neighbour's distance (> 0).
        ridge: λ ≥ 0, toward A₀, relative to the weights' total.
        memory: M ≥ k stored trials per member at most (a ring: the oldest is replaced).

    The memory, the prior and every result are in the dtype and on the device of ``prior_w``.

    Attributes:
        n_sites: M, the stored trials a query is compared with (the table measure bounds its
            chunks by it).
        stored: (E,) int64 trials stored so far per member (skipped ones not counted); member e
            holds ``min(stored[e], M)`` of them and writes the next into slot ``stored[e] % M``.
    """

    def __init__(self, prior_w: Tensor, prior_A: Tensor, *, k: int, bandwidth: float, ridge: float,
                 memory: int) -> None:  # fmt: skip
        if prior_w.dim() != 3 or prior_A.shape != (*prior_w.shape, 3):
            raise ValueError(f"the prior must be w (E, R, n) and A (E, R, n, 3); got {tuple(prior_w.shape)} and "
                             f"{tuple(prior_A.shape)}")  # fmt: skip
        if not (isinstance(k, int) and k >= 1 and isinstance(memory, int) and memory >= k):
            raise ValueError(f"k must be an int >= 1 and memory an int >= k; got k={k!r}, memory={memory!r}")
        if not (bandwidth > 0 and ridge >= 0):
            raise ValueError(f"bandwidth must be > 0 and ridge >= 0; got {bandwidth!r}, {ridge!r}")
        E, _, n = prior_w.shape
        self.prior_w = prior_w.detach().clone().contiguous()
        self.prior_A = prior_A.detach().clone().contiguous()
        self.k, self.bandwidth, self.ridge, self.memory = int(k), float(bandwidth), float(ridge), int(memory)
        self.ensemble, self.n_joints = E, n
        dt, dev = prior_w.dtype, prior_w.device
        self.dtype, self.device = dt, dev
        # slots 0 … M−1 hold the trials, slot M takes a skipped trial's write (never searched, never saved);
        # an empty slot is infinitely far away: never nearer than a stored trial, it weighs 0
        self._theta = torch.full((E, memory + 1, n), float("inf"), dtype=dt, device=dev)
        self._vt = torch.zeros(E, memory + 1, 3 + n, dtype=dt, device=dev)  # [v, τ] per slot
        self.stored = torch.zeros(E, dtype=torch.int64, device=dev)
        self._filled = 0  # slots that may hold a trial, of any member (a bound of min(stored, M), no sync)
        self._members = torch.arange(E, device=dev)
        self._floor = torch.finfo(dt).eps ** 0.5 / 3  # × tr(G): the ridge's floor
        self._tiny = torch.finfo(dt).tiny
        self._eye = torch.eye(3, dtype=dt, device=dev)

    n_sites = property(lambda self: self.memory)

    def __repr__(self) -> str:
        return (f"LWRLearner(ensemble={self.ensemble}, n_joints={self.n_joints}, k={self.k}, "
                f"bandwidth={self.bandwidth:g}, ridge={self.ridge:g}, memory={self.memory}, dtype={self.dtype}, "
                f"device={self.device})")  # fmt: skip

    # ------------------------------------------------------------ queries

    def _queries(self, theta: Tensor) -> tuple[Tensor, tuple[int, ...]]:
        """θ (..., E, n) as (E, B, n), and the batch shape (...)."""
        E, n = self.ensemble, self.n_joints
        if theta.shape[-2:] != (E, n):
            raise ValueError(f"theta must be (..., {E}, {n}) (batch, members, joints); got {tuple(theta.shape)}")
        batch = tuple(theta.shape[:-2])
        return theta.reshape(-1, E, n).transpose(0, 1).to(self.dtype), batch

    def _prior(self, th: Tensor) -> Tensor:
        """A₀ (E, B, n, 3) at θ (E, B, n): the initial A_r of the nearest site."""
        d = torch.cdist(th, self.prior_w, compute_mode="donot_use_mm_for_euclid_dist")  # (E, B, R)
        return self.prior_A[self._members[:, None], d.argmin(-1)]  # ties to the lowest index

    def _fit(self, th: Tensor) -> Tensor:
        """A (E, B, n, 3) at θ (E, B, n)."""
        A0 = self._prior(th)
        if self._filled == 0:
            return A0
        k = self.k
        L = max(self._filled, k)  # the slots that may hold a trial, at least k
        d, idx = torch.cdist(th, self._theta[:, :L], compute_mode="donot_use_mm_for_euclid_dist").topk(
            k, dim=-1, largest=False, sorted=True
        )  # (E, B, k) the k nearest, ascending
        d2 = d.square_()
        fewest = int(self.stored.min())  # every member holds at least this many trials
        valid = None if fewest >= k else torch.isfinite(d2)
        if valid is not None:
            d2 = d2.masked_fill(~valid, 0.0)  # then the farthest valid one is the last one's maximum
        far = d2[..., -1:] if valid is None else d2.amax(-1, keepdim=True)
        # w = exp(−d²/(2h²)) relative to the nearest's, h = bandwidth × the k-th (farthest valid) distance
        scale = (far * (-2 * self.bandwidth**2)).clamp_(max=-self._tiny)  # −2h², guarded against h = 0
        w = (d2 - d2[..., :1]).div_(scale).exp_()  # ≤ 1, the nearest's 1
        if valid is not None:
            w.masked_fill_(~valid, 0.0)
        total = w.sum(-1, keepdim=True)
        if valid is not None:
            total.masked_fill_(total == 0, 1.0)  # an empty member: w̃ = 0
        w = w.div_(total)  # w̃, Σ w̃ = 1
        vt = self._vt[self._members[:, None, None], idx]  # (E, B, k, 3 + n): [v, τ] of the neighbours
        M = (vt * w[..., None]).transpose(-1, -2) @ vt[..., :3]  # (E, B, 3 + n, 3): [Σ w̃ v vᵀ; Σ w̃ τ vᵀ]
        G, T = M[..., :3, :], M[..., 3:, :]
        lam = G.diagonal(dim1=-2, dim2=-1).sum(-1)[..., None, None].mul_(self._floor).add_(self.ridge)
        if fewest == 0 and self.ridge == 0:
            lam.masked_fill_(lam == 0, 1.0)  # an empty member: A = A₀
        # A (G + λI) = T + λ A₀ with G + λI symmetric: Aᵀ = (G + λI)⁻¹ (T + λ A₀)ᵀ
        At = torch.linalg.solve_ex(torch.addcmul(G, lam, self._eye), torch.addcmul(T, lam, A0).transpose(-1, -2),
                                   check_errors=False)[0]  # fmt: skip
        return At.transpose(-1, -2)

    @torch.no_grad()
    def matrix(self, theta: Tensor) -> Tensor:
        """A(θ) (..., E, n, 3) for θ (..., E, n): the locally weighted ridge fit (the module's text)."""
        th, batch = self._queries(theta)
        return self._fit(th).transpose(0, 1).reshape(*batch, self.ensemble, self.n_joints, 3)

    @torch.no_grad()
    def prior(self, theta: Tensor) -> Tensor:
        """A₀(θ) (..., E, n, 3) for θ (..., E, n): the initial A_r of the nearest site (the prior)."""
        th, batch = self._queries(theta)
        return self._prior(th).transpose(0, 1).reshape(*batch, self.ensemble, self.n_joints, 3)

    @torch.no_grad()
    def act(self, theta: Tensor, u: Tensor) -> Tensor:
        """τ = A(θ) u (..., E, n) for θ (..., E, n) and targets u (..., E, 3)."""
        th, batch = self._queries(theta)
        uu = u.reshape(-1, self.ensemble, 3).transpose(0, 1).to(self.dtype)  # (E, B, 3)
        tau = (self._fit(th) @ uu[..., None])[..., 0]  # (E, B, n)
        return tau.transpose(0, 1).reshape(*batch, self.ensemble, self.n_joints)

    # ------------------------------------------------------------ learning

    @torch.no_grad()
    def observe(self, theta: Tensor, u: Tensor, tau: Tensor, v: Tensor, **par: Any) -> Tensor:
        """Store the trial (θ, v, τ) of every member, each (E, ·), into its ring: the oldest is
        replaced once ``memory`` are stored. ``par`` (the map's ε, ε′, σ, σ′) is ignored.
        Returns (E,) bool: the members whose trial was skipped (‖v‖² ≤ SKIP_THRESHOLD, not stored)."""
        E, n = self.ensemble, self.n_joints
        if theta.shape != (E, n) or tau.shape != (E, n) or v.shape != (E, 3):
            raise ValueError(f"observe takes theta ({E}, {n}), tau ({E}, {n}), v ({E}, 3); got "
                             f"{tuple(theta.shape)}, {tuple(tau.shape)}, {tuple(v.shape)}")  # fmt: skip
        v = v.to(self.dtype)
        skipped = (v * v).sum(-1) <= SKIP_THRESHOLD
        slot = (self.stored % self.memory).masked_fill_(skipped, self.memory)  # a skipped trial: the spare slot
        self._theta[self._members, slot] = theta.to(self.dtype)
        self._vt[self._members, slot] = torch.cat([v, tau.to(self.dtype)], -1)
        self.stored += ~skipped
        self._filled = min(self._filled + 1, self.memory)
        return skipped

    def hold_torque(self, theta: Tensor) -> Tensor:
        """0 (E, n): this learner learns no holding torques."""
        return torch.zeros_like(theta)

    def observe_hold(self, theta: Tensor, drift: Tensor, *, hold_time: float, **par: Any) -> None:
        """Nothing: no holding torques to learn."""

    # ------------------------------------------------------------ state

    @property
    def count(self) -> Tensor:
        """(E,) trials each member holds now: min(stored, memory)."""
        return self.stored.clamp(max=self.memory)

    def state_dict(self) -> dict[str, Any]:
        """The memory and its bookkeeping (copies): θ (E, M, n), v (E, M, 3), τ (E, M, n) of the slots
        (θ = inf in an empty one) and ``stored`` (E,); the prior is the configuration's."""
        M = self.memory
        return {
            "theta": self._theta[:, :M].clone(),
            "v": self._vt[:, :M, :3].clone(),
            "tau": self._vt[:, :M, 3:].clone(),
            "stored": self.stored.clone(),
        }

    def load_state_dict(self, state: dict[str, Any]) -> None:
        """Restore :meth:`state_dict`'s state exactly; ValueError for one of another shape or kind."""
        E, M, n = self.ensemble, self.memory, self.n_joints
        shapes = {"theta": (E, M, n), "v": (E, M, 3), "tau": (E, M, n), "stored": (E,)}
        if not isinstance(state, dict) or set(state) != set(shapes):
            got = sorted(state) if isinstance(state, dict) else type(state).__name__
            raise ValueError(f"an LWRLearner state has the keys {sorted(shapes)}; got {got}")
        for name, shape in shapes.items():
            x = state[name]
            if not isinstance(x, Tensor) or tuple(x.shape) != shape:
                raise ValueError(f"the LWRLearner state's {name} must be a tensor of shape {shape}; got "
                                 f"{tuple(x.shape) if isinstance(x, Tensor) else type(x).__name__}")  # fmt: skip
            if (name == "stored") == x.dtype.is_floating_point:
                kind = "an integer" if name == "stored" else "a floating"
                raise ValueError(f"the LWRLearner state's {name} must be {kind} tensor; got {x.dtype}")
        stored = state["stored"].to(device=self.device, dtype=torch.int64)
        if bool((stored < 0).any()):
            raise ValueError(f"the LWRLearner state's stored counts must be >= 0; got {stored.tolist()}")
        self._theta[:, :M].copy_(state["theta"])
        self._vt[:, :M, :3].copy_(state["v"])
        self._vt[:, :M, 3:].copy_(state["tau"])
        self.stored.copy_(stored)
        self._filled = min(int(stored.max()), M) if E else 0


def build(config, arm, table, task, *, prior: ExtendedKohonenMap | None = None) -> LWRLearner:
    """The ``lwr`` learner of a run: ``config.ensemble`` members with ``config.lwr_k``,
    ``lwr_bandwidth``, ``lwr_ridge``, ``lwr_memory``, in the arm's dtype and device, its prior
    the map's initial state (``prior``, default: made here from the configuration's seeds).
    Raises ValueError for a task other than the ballistic one without gravity."""
    if getattr(task, "name", None) != "ballistic":
        raise ValueError(f"learner 'lwr' learns the ballistic task only, not the {getattr(task, 'name', task)!r} one: "
                         "that task needs the map (--learner map)")  # fmt: skip
    if task.gravity:
        raise ValueError("learner 'lwr' learns no holding torques: learn_gravity needs the map (--learner map)")
    lattice = prior if prior is not None else initial_map(config, arm, table, task)
    w, A = lattice.members_view()
    return LWRLearner(w, A, k=config.lwr_k, bandwidth=config.lwr_bandwidth, ridge=config.lwr_ridge,
                      memory=config.lwr_memory)  # fmt: skip
