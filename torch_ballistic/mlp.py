"""The multilayer-perceptron baseline (``--learner mlp``, docs/science.md §11).

A network per ensemble member maps the joint angles θ (n) to the matrix A(θ) (n × 3) and
acts with τ = A(θ) u, as the map's winner does with A_s. It learns from the map's training
signal: after a trial (θ, u, τ, v) it fits A(θ) v ≈ τ.

The network
    ``mlp_depth`` hidden layers of ``mlp_width`` tanh units, then a linear layer of n·3
    outputs y. Inputs and outputs are scaled by member k's initial map (13.8), its sites w_r
    and matrices A_r: the input is θ̃ = (θ − mean_r w_r) / std_r w_r (per joint), the output
    A_ij(θ) = Ā_ij + ρ_i y_ij, with Ā the mean of the A_r and ρ_i the RMS of row i of the A_r
    over the sites (the torque scale of joint i). Hidden weights start Glorot-uniform, biases
    and the output layer at 0 (so that A(θ) = Ā before the prior fit), drawn from a generator
    seeded with the member's seed + :data:`INIT_SEED_OFFSET` (on the CPU, in float64, then cast:
    the same start on every device and dtype). The configuration's defaults (32 units, one hidden
    layer, learning rate 3e-3, batches of 128) are the choice of ``bench/tune_mlp.py``.

The prior
    The map starts from (13.8): w_r on the table, A_r within α of the exact matrix. So that
    neither learner starts with more knowledge, :func:`build` fits each member's network to its
    own member of the same initial map (:func:`~torch_ballistic.trials.initial_map`: same α,
    same seeds): :data:`PRIOR_STEPS` full-batch Adam steps of learning rate :data:`PRIOR_LR`
    on the mean over sites of Σ_ij ((A(w_r) − A_r)_ij / ρ_i)². The fit smooths the noise of
    (13.8) somewhat: the network is a smooth function, the A_r are not.

The updates
    Every trial is stored in a replay buffer (θ, v, τ; ``capacity`` trials per member, the
    oldest replaced when full: ``config.trials`` is enough for a run); a trial with
    ‖v‖² ≤ :data:`~torch_ballistic.rule.SKIP_THRESHOLD` is not stored and reported skipped.
    Then one Adam step (β = (0.9, 0.999), ε = 1e-8, learning rate ``mlp_lr``) on a minibatch of
    ``mlp_batch`` stored trials drawn uniformly (with replacement) by the member's own generator
    (seeded with its seed + :data:`BATCH_SEED_OFFSET`), all stored trials while fewer than
    ``mlp_batch`` are stored; the loss is the mean over the minibatch of
    Σ_i ((A(θ) v − τ)_i / ρ_i)². Every member takes one step per trial, skipped or not (with no
    trial stored yet its gradient is 0 and the step changes nothing), so that Adam's step count
    is the trial count. The gradients are written out by hand (no autograd graph per trial).

The members
    The E networks are stacked: one flat parameter tensor (E, P) (P padded to a multiple of
    64 elements), each layer a view (E, in, out) of it, evaluated by batched matrix products;
    Adam works elementwise on the flat tensors. The members' losses are summed, so each member
    sees only its own gradient: member k of an ensemble equals a single run of member k's seed
    (bit for bit on the CPU, tested).

The learner has no holding torques: :func:`build` refuses the tasks that learn gravity (and
the compliant task).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Any

import torch
from torch import Tensor

from .rule import SKIP_THRESHOLD

__all__ = ["MLPLearner", "build", "PRIOR_STEPS", "PRIOR_LR", "INIT_SEED_OFFSET", "BATCH_SEED_OFFSET"]

PRIOR_STEPS = 1000
"""Full-batch Adam steps of the prior fit to the initial map."""
PRIOR_LR = 3e-3
"""Adam's learning rate in the prior fit."""
INIT_SEED_OFFSET = 2_000_029
"""Member k's initial weights are drawn with seed ``seeds[k] + INIT_SEED_OFFSET``."""
BATCH_SEED_OFFSET = 3_000_017
"""Member k's minibatches are drawn with seed ``seeds[k] + BATCH_SEED_OFFSET``."""
BETAS = (0.9, 0.999)
ADAM_EPS = 1e-8
_ALIGN = 64  # elements: each member's parameters fill whole vector chunks (members bit-identical to single runs)
STATE_FORMAT = "torch_ballistic.mlp/1"
_FUSED = hasattr(torch, "_fused_adam_")  # one kernel for the Adam step (torch >= 2.4)


def _layer_sizes(n: int, width: int, depth: int) -> list[tuple[int, int]]:
    dims = [n] + [width] * depth + [3 * n]
    return list(zip(dims[:-1], dims[1:], strict=True))


class MLPLearner:
    """E multilayer perceptrons θ ↦ A(θ), members together (the :class:`~torch_ballistic.tasks.Learner`
    protocol); see the module's docstring.

    Args:
        w: (E, R, n) the initial map's sites w_r.
        A: (E, R, n, 3) its matrices A_r (13.8); the network of member k is fitted to (w[k], A[k]).
        seeds: the E member seeds (initial weights and minibatches).
        width, depth: hidden units per layer and hidden layers.
        lr: Adam's learning rate of the trial updates.
        batch: stored trials per update.
        capacity: trials the replay buffer holds per member.
        prior_steps, prior_lr: the prior fit (:data:`PRIOR_STEPS`, :data:`PRIOR_LR`).

    Attributes:
        params: (E, P) every member's weights, flat: layer j is the block (in_j + 1, out_j) of its
            weights W_j (in_j, out_j) and, in the last row, its biases b_j.
        exp_avg, exp_avg_sq, step: Adam's moments (E, P) and its step count.
        memory: (E, capacity, 2n + 3) the stored trials, rows (θ, v, τ); ``seen[k]`` trials of
            member k stored so far (the last ``capacity`` of them kept).
        generators: the members' minibatch generators.
    """

    def __init__(self, w: Tensor, A: Tensor, seeds: Sequence[int], *, width: int = 32, depth: int = 1,
                 lr: float = 3e-3, batch: int = 128, capacity: int = 10_000, prior_steps: int = PRIOR_STEPS,
                 prior_lr: float = PRIOR_LR) -> None:  # fmt: skip
        if w.dim() != 3 or A.dim() != 4 or A.shape[:3] != w.shape or A.shape[-1] != 3:
            raise ValueError(f"w must be (E, R, n) and A (E, R, n, 3); got {tuple(w.shape)} and {tuple(A.shape)}")
        E, R, n = w.shape
        if len(seeds) != E:
            raise ValueError(f"{E} members need {E} seeds; got {len(seeds)}")
        for name, x in (("width", width), ("depth", depth), ("batch", batch), ("capacity", capacity)):
            if not isinstance(x, int) or isinstance(x, bool) or x <= 0:
                raise ValueError(f"{name} must be an int > 0; got {x!r}")
        self.ensemble, self.n_joints = E, n
        self.width, self.depth, self.lr, self.batch, self.capacity = width, depth, float(lr), batch, capacity
        self.n_sites = width  # the evaluation bounds its chunks by this (activations per query)
        self.dtype, self.device = w.dtype, w.device
        self._row_multiple = max(1, 64 // w.element_size())  # rows per member: whole 64-byte lines (see _padded)
        f = {"dtype": self.dtype, "device": self.device}
        # the scaling, from each member's initial map
        self.theta_mean = w.mean(1)  # (E, n)
        self.theta_std = w.std(1).clamp_min(1e-6)  # (E, n)
        self.A_mean = A.mean(1)  # (E, n, 3)
        rho = A.square().mean(1).sum(-1).sqrt()  # (E, n): RMS of row i over the sites
        self.A_scale = torch.maximum(rho, 1e-6 * rho.amax(-1, keepdim=True)).clamp_min(1e-30)
        self._constants()
        # the parameters: one flat (E, P) tensor, layer j the view (E, in_j + 1, out_j): W_j, then b_j
        self.sizes = _layer_sizes(n, width, depth)
        offsets, p = [], 0
        for i, o in self.sizes:
            offsets.append(p)
            p += (i + 1) * o
        self.n_params = p
        P = -(-p // _ALIGN) * _ALIGN
        self.params = torch.zeros(E, P, **f)
        self.exp_avg = torch.zeros(E, P, **f)
        self.exp_avg_sq = torch.zeros(E, P, **f)
        self.grad = torch.zeros(E, P, **f)
        self.step = 0
        init = torch.zeros(E, P, dtype=torch.float64)
        for k, s in enumerate(seeds):
            g = torch.Generator().manual_seed(int(s) + INIT_SEED_OFFSET)
            for a, (i, o) in zip(offsets[:-1], self.sizes[:-1], strict=True):
                bound = math.sqrt(6.0 / (i + o))
                init[k, a : a + i * o] = (torch.rand(i * o, generator=g, dtype=torch.float64) * 2 - 1) * bound
        self.params.copy_(init)
        blocks = [(a, i, o) for a, (i, o) in zip(offsets, self.sizes, strict=True)]
        self._Wb = [self.params[:, a : a + (i + 1) * o].view(E, i + 1, o) for a, i, o in blocks]
        self._gWb = [self.grad[:, a : a + (i + 1) * o].view(E, i + 1, o) for a, i, o in blocks]
        self._W = [Wb[:, :-1] for Wb in self._Wb]  # views, for the products (fewer operations per call)
        self._WT = [W.mT for W in self._W]
        self._b = [Wb[:, -1:] for Wb in self._Wb]
        self._work: dict[int, dict[str, Any]] = {}
        self._fit_prior(w, A, int(prior_steps), float(prior_lr))
        # the replay buffer and the minibatch generators
        self.memory = torch.zeros(E, capacity, 2 * n + 3, **f)
        self.seen = [0] * E  # trials stored so far per member (the buffer holds the last `capacity`)
        self.generators = [torch.Generator().manual_seed(int(s) + BATCH_SEED_OFFSET) for s in seeds]
        self._rows = torch.arange(E, device=self.device)
        self._row_starts = (self._rows * capacity)[:, None]  # (E, 1): member k's rows in memory.view(E C, ·)
        Bp = self._padded(batch)
        self._full_weight = torch.zeros(E, Bp, 1, **f)
        self._full_weight[:, :batch] = 2.0 / batch
        self._idx = torch.zeros(E, Bp, dtype=torch.long)  # the minibatch's indices (padded rows: 0, weight 0)
        self._idx_rows = [self._idx[k, :batch] for k in range(E)]
        self._trial_x = torch.zeros(E, self._padded(1), n, **f)  # a trial's θ̃, padded
        self._trial_x0 = self._trial_x[:, :1]

    def _constants(self) -> None:
        """What the scaling makes of the inputs and outputs, per member (from the scales)."""
        self._inv_std = (1 / self.theta_std)[:, None]  # (E, 1, n): θ̃ = θ / s − m / s
        self._shift = (-self.theta_mean / self.theta_std)[:, None]
        self._inv_scale = (1 / self.A_scale)[:, None]  # (E, 1, n)
        self._mean_scaled_T = (self.A_mean / self.A_scale[..., None]).mT.contiguous()  # (E, 3, n): (Ā/ρ)ᵀ
        self._mean_T = self.A_mean.mT.contiguous()  # (E, 3, n): Āᵀ
        self._scale = self.A_scale[:, None]  # (E, 1, n)

    # ------------------------------------------------------------------ the network

    def _padded(self, N: int) -> int:
        """N rounded up to whole 64-byte lines of rows: every member's block of an (E, N, k) tensor then starts
        as aligned as a single run's, and the matrix products (MKL's results depend on alignment) give a
        member the numbers of its single run."""
        m = self._row_multiple
        return -(-N // m) * m

    def _net(self, theta: Tensor) -> Tensor:
        """y (E, N, 3n) of θ (E, N, n), computed on rows padded to :meth:`_padded` (zeros)."""
        E, N, n = theta.shape
        Np = self._padded(N)
        if Np == N:
            return self._forward(torch.addcmul(self._shift, theta, self._inv_std))
        if N == 1:  # a trial
            x, x0 = self._trial_x, self._trial_x0
        else:
            x = torch.zeros(E, Np, n, dtype=self.dtype, device=self.device)
            x0 = x[:, :N]
        torch.addcmul(self._shift, theta, self._inv_std, out=x0)
        return self._forward(x)[:, :N]

    def _buffers(self, N: int) -> dict[str, Any]:
        """Work space for N rows per member: the inputs of every layer ``hs`` (E, N, in_j + 1), their last
        column 1, and views of them."""
        if N not in self._work:
            E = self.ensemble
            hs = [torch.ones(E, N, i + 1, dtype=self.dtype, device=self.device) for i, _ in self.sizes]
            self._work[N] = {"hs": hs, "in": [h[..., :-1] for h in hs], "T": [h.mT for h in hs]}
        return self._work[N]

    def _forward(self, x: Tensor, work: dict[str, Any] | None = None) -> Tensor:
        """y (E, N, 3n) for the scaled inputs x (E, N, n); with ``work`` (:meth:`_buffers`, x in its
        ``in[0]``), the hidden activations are written there (for :meth:`_backward`)."""
        h = x
        last = len(self.sizes) - 1
        for j in range(last):
            a = torch.baddbmm(self._b[j], h, self._W[j])
            h = torch.tanh(a) if work is None else torch.tanh(a, out=work["in"][j + 1])
        return torch.baddbmm(self._b[last], h, self._W[last])

    def _backward(self, gy: Tensor, work: dict[str, Any]) -> None:
        """The parameters' gradients into ``self.grad`` for dL/dy = gy (E, N, 3n), the layers' inputs in
        ``work``."""
        g = gy
        for j in range(len(self.sizes) - 1, -1, -1):
            torch.bmm(work["T"][j], g, out=self._gWb[j])  # the weights' and (last row) the biases' gradients
            if j > 0:
                g = torch.ops.aten.tanh_backward(torch.bmm(g, self._WT[j]), work["in"][j])

    def _matrices(self, y: Tensor) -> Tensor:
        """A (E, N, n, 3) of the network outputs y (E, N, 3n): Ā + ρ y."""
        E, N = y.shape[:2]
        n = self.n_joints
        return torch.addcmul(self.A_mean[:, None], self.A_scale[:, None, :, None], y.view(E, N, n, 3))

    def _members_first(self, x: Tensor, features: int) -> Tensor:
        E = self.ensemble
        x = x.to(device=self.device, dtype=self.dtype)
        if x.dim() < 2 or x.shape[-1] != features or x.shape[-2] not in (1, E):
            raise ValueError(f"expected (..., {E}, {features}); got {tuple(x.shape)}")
        x = x.expand(*x.shape[:-2], E, features)
        return x.reshape(-1, E, features).transpose(0, 1)

    def matrices(self, theta: Tensor) -> Tensor:
        """A(θ) (..., E, n, 3) of the networks at θ (..., E, n)."""
        with torch.no_grad():
            A = self._matrices(self._net(self._members_first(theta, self.n_joints)))  # (E, N, n, 3)
            return A.transpose(0, 1).reshape(*theta.shape[:-2], self.ensemble, self.n_joints, 3)

    # ------------------------------------------------------------------ Adam

    def _adam(self, lr: float) -> None:
        """One Adam step of every member on ``self.grad`` (torch.optim.Adam's arithmetic)."""
        self.step += 1
        b1, b2 = BETAS
        if _FUSED:
            step = torch.tensor(float(self.step), device=self.device)  # the step's count, 1 for the first
            torch._fused_adam_([self.params], [self.grad], [self.exp_avg], [self.exp_avg_sq], [], [step], lr=lr,
                               beta1=b1, beta2=b2, weight_decay=0.0, eps=ADAM_EPS, amsgrad=False,
                               maximize=False)  # fmt: skip
            return
        self.exp_avg.lerp_(self.grad, 1 - b1)
        self.exp_avg_sq.mul_(b2).addcmul_(self.grad, self.grad, value=1 - b2)
        bias1 = 1 - b1**self.step
        bias2_sqrt = math.sqrt(1 - b2**self.step)
        denom = (self.exp_avg_sq.sqrt() / bias2_sqrt).add_(ADAM_EPS)
        self.params.addcdiv_(self.exp_avg, denom, value=-lr / bias1)

    def _fit_prior(self, w: Tensor, A: Tensor, steps: int, lr: float) -> None:
        """Fit every member to its (w_r, A_r): full-batch Adam on mean_r Σ_ij ((A(w_r) − A_r)_ij / ρ_i)²."""
        E, R, n = w.shape
        Rp = self._padded(R)  # padded rows: inputs 0, weight 0
        work = self._buffers(Rp)
        x = work["in"][0]
        x.zero_()
        torch.addcmul(self._shift, w, self._inv_std, out=x[:, :R])
        target = torch.zeros(E, Rp, 3 * n, dtype=self.dtype, device=self.device)
        target[:, :R] = ((A - self.A_mean[:, None]) / self.A_scale[:, None, :, None]).reshape(E, R, 3 * n)
        weight = torch.zeros(E, Rp, 1, dtype=self.dtype, device=self.device)
        weight[:, :R] = 2.0 / R
        for _ in range(steps):
            y = self._forward(x, work)
            self._backward(torch.sub(y, target).mul_(weight), work)
            self._adam(lr)
        self.exp_avg.zero_()
        self.exp_avg_sq.zero_()
        self.step = 0
        self.grad.zero_()
        del self._work[Rp]

    def prior_error(self, w: Tensor, A: Tensor) -> Tensor:
        """(E,) mean_r ‖A(w_r) − A_r‖²_F / mean_r ‖A_r‖²_F of each member, for w (E, R, n), A (E, R, n, 3)."""
        fit = self.matrices(w.transpose(0, 1)).transpose(0, 1)
        return (fit - A).square().sum((-1, -2)).mean(1) / A.square().sum((-1, -2)).mean(1)

    # ------------------------------------------------------------------ the Learner protocol

    def act(self, theta: Tensor, u: Tensor) -> Tensor:
        """τ = A(θ) u (..., E, n) for θ (..., E, n) and u (..., E, 3)."""
        with torch.no_grad():
            E, n = self.ensemble, self.n_joints
            if theta.dim() == 2 and u.dim() == 2 and theta.shape[0] == E and u.shape[0] == E:  # a trial
                lead: tuple[int, ...] = ()
                th, uu = self._cast(theta).unsqueeze(1), self._cast(u).unsqueeze(1)
            else:
                lead = theta.shape[:-2]
                if u.shape[:-2] != lead:  # (broadcast_shapes is python, and imports sympy: not for every call)
                    lead = torch.broadcast_shapes(lead, u.shape[:-2])
                    theta, u = theta.expand(*lead, *theta.shape[-2:]), u.expand(*lead, *u.shape[-2:])
                th, uu = self._members_first(theta, n), self._members_first(u, 3)
            y = self._net(th)  # (E, N, 3n)
            N = y.shape[1]
            # τ = (Ā + ρ y) u = Ā u + ρ (y u)
            yu = torch.bmm(y.reshape(E * N, n, 3), uu.reshape(E * N, 3, 1)).view(E, N, n)
            tau = torch.addcmul(torch.bmm(uu, self._mean_T), self._scale, yu)  # (E, N, n)
            if not lead:
                return tau.view(E, n)
            return tau.transpose(0, 1).reshape(*lead, E, n)

    def _cast(self, x: Tensor) -> Tensor:
        return x if x.dtype == self.dtype and x.device == self.device else x.to(device=self.device, dtype=self.dtype)

    def observe(self, theta: Tensor, u: Tensor, tau: Tensor, v: Tensor, **par: Any) -> Tensor:
        """Store the trial (θ, τ, v) of every member (E, ·), unless ‖v‖² ≤ SKIP_THRESHOLD, then one Adam
        step per member on a minibatch of its stored trials. Returns the skipped trials (E,) bool;
        the map's learning parameters ``par`` are ignored."""
        with torch.no_grad():
            E, C = self.ensemble, self.capacity
            theta, tau, v = self._cast(theta), self._cast(tau), self._cast(v)
            skipped = torch.sum(v * v, -1) <= SKIP_THRESHOLD
            keep = [not s for s in skipped.tolist()]
            row = torch.cat([theta, v, tau], -1)  # (E, 2n + 3)
            if all(keep):
                pos = torch.tensor([s % C for s in self.seen], device=self.device)
                self.memory[self._rows, pos] = row
            else:
                for k in range(E):
                    if keep[k]:
                        self.memory[k, self.seen[k] % C] = row[k]
            self.seen = [s + int(kp) for s, kp in zip(self.seen, keep, strict=True)]
            self._update()
            return skipped

    def minibatch(self) -> tuple[Tensor, Tensor]:
        """The next update's (indices (E, B') into the memory, weights (E, B', 1): 2/count where drawn, 0 else),
        B' the batch padded (``_padded``); draws from the members' generators. The tensors are the
        learner's own, overwritten by the next call."""
        E, B, C = self.ensemble, self.batch, self.capacity
        stored = [min(s, C) for s in self.seen]
        if all(s >= B for s in stored):
            for k in range(E):
                torch.randint(stored[k], (B,), generator=self.generators[k], out=self._idx_rows[k])
            return self._idx.to(self.device), self._full_weight
        weight = torch.zeros(E, self._idx.shape[1], 1, dtype=self.dtype)
        for k in range(E):
            if stored[k] >= B:
                torch.randint(stored[k], (B,), generator=self.generators[k], out=self._idx_rows[k])
                weight[k, :B] = 2.0 / B
            else:
                self._idx[k, : stored[k]] = torch.arange(stored[k])
                weight[k, : stored[k]] = 2.0 / max(stored[k], 1)
        return self._idx.to(self.device), weight.to(self.device)

    def _update(self) -> None:
        """One Adam step of every member on its minibatch's loss (the gradients by hand)."""
        idx, weight = self.minibatch()
        E, B, n, D = self.ensemble, idx.shape[1], self.n_joints, self.memory.shape[-1]
        batch = self.memory.view(-1, D).index_select(0, (idx + self._row_starts).view(-1)).view(E, B, D)
        theta, v, tau = batch[..., :n], batch[..., n : n + 3], batch[..., n + 3 :]
        work = self._buffers(B)
        x = torch.addcmul(self._shift, theta, self._inv_std, out=work["in"][0])
        y = self._forward(x, work)  # (E, B, 3n)
        # r = ((Ā + ρ y) v − τ) / ρ = y v + ((Ā/ρ) v − τ/ρ), per row i of y (n × 3)
        q = torch.baddbmm(tau * -self._inv_scale, v, self._mean_scaled_T)  # (E, B, n)
        r = torch.baddbmm(q.view(E * B, n, 1), y.view(E * B, n, 3), v.reshape(E * B, 3, 1))
        # dL/dy_ij = weight r_i v_j, with weight = 2/count (L = mean of Σ_i r_i² over the minibatch)
        gy = torch.bmm(r, (v * weight).view(E * B, 1, 3)).view(E, B, 3 * n)
        self._backward(gy, work)
        self._adam(self.lr)

    def loss(self, params: Tensor, theta: Tensor, v: Tensor, tau: Tensor, weight: Tensor) -> Tensor:
        """(E,) Σ_b weight_b / 2 · Σ_i ((A(θ_b) v_b − τ_b)_i / ρ_i)² for the flat parameters ``params`` (E, P),
        by plain torch operations (differentiable): what an update descends, for the tests."""
        E, n = self.ensemble, self.n_joints
        h = (theta - self.theta_mean[:, None]) / self.theta_std[:, None]
        a = 0
        for j, (i, o) in enumerate(self.sizes):
            Wb = params[:, a : a + (i + 1) * o].reshape(E, i + 1, o)
            a += (i + 1) * o
            h = h @ Wb[:, :i] + Wb[:, i:]
            if j < len(self.sizes) - 1:
                h = torch.tanh(h)
        A = self.A_mean[:, None] + self.A_scale[:, None, :, None] * h.reshape(*h.shape[:2], n, 3)
        r = ((A @ v.unsqueeze(-1)).squeeze(-1) - tau) / self.A_scale[:, None]
        return (weight.reshape(r.shape[:2]) / 2 * r.square().sum(-1)).sum(-1)

    def hold_torque(self, theta: Tensor) -> Tensor:
        """No holding torques: zeros (E, n)."""
        return torch.zeros(*theta.shape[:-1], self.n_joints, dtype=self.dtype, device=self.device)

    def observe_hold(self, theta: Tensor, drift: Tensor, *, hold_time: float, **par: Any) -> None:
        """Nothing: the network learns no holding torques."""

    # ------------------------------------------------------------------ state

    _TENSORS = ("params", "exp_avg", "exp_avg_sq", "theta_mean", "theta_std", "A_mean", "A_scale")

    def state_dict(self) -> dict[str, Any]:
        """Everything a bit-exact resume needs: weights, Adam's moments and step count, the stored trials
        and their counts, the minibatch generators (tensors, ints and lists: a checkpoint loads them
        with ``weights_only``)."""
        used = min(max(self.seen), self.capacity)
        return {
            "format": STATE_FORMAT,
            "sizes": [self.n_joints, self.width, self.depth, self.batch, self.capacity],
            **{name: getattr(self, name).clone() for name in self._TENSORS},
            "step": int(self.step),
            "memory": self.memory[:, :used].clone(),
            "seen": list(self.seen),
            "generators": [g.get_state() for g in self.generators],
        }

    def load_state_dict(self, state: dict[str, Any]) -> MLPLearner:
        """Continue from :meth:`state_dict`; ValueError (or KeyError) for a state of another learner."""
        if state.get("format") != STATE_FORMAT:
            raise ValueError(f"not a state of the mlp learner (format {state.get('format')!r})")
        sizes = [self.n_joints, self.width, self.depth, self.batch, self.capacity]
        if list(state["sizes"]) != sizes:
            raise ValueError(f"the state's network (n, width, depth, batch, capacity) = {list(state['sizes'])} "
                             f"is not this learner's {sizes}")  # fmt: skip
        seen = [int(s) for s in state["seen"]]
        if len(seen) != self.ensemble or len(state["generators"]) != self.ensemble or min(seen) < 0:
            raise ValueError(f"the state has {len(seen)} members; this learner {self.ensemble}")
        used = min(max(seen), self.capacity)
        for name in self._TENSORS:
            x, mine = state[name], getattr(self, name)
            if tuple(x.shape) != tuple(mine.shape):
                raise ValueError(f"the state's {name} has shape {tuple(x.shape)}; this learner's {tuple(mine.shape)}")
        memory = state["memory"]  # the stored trials; wider where other members stored more (zeros beyond)
        E, width, row = memory.shape if memory.dim() == 3 else (None, None, None)
        if (E, row) != (self.ensemble, self.memory.shape[-1]) or not used <= width <= self.capacity:
            raise ValueError(f"the state's memory has shape {tuple(memory.shape)} for {used} stored trials")
        generators = [torch.Generator() for _ in seen]
        for g, s in zip(generators, state["generators"], strict=True):
            g.set_state(s)
        for name in self._TENSORS:
            getattr(self, name).copy_(state[name])
        self.memory.zero_()
        self.memory[:, :used] = memory[:, :used]
        self.step = int(state["step"])
        self.seen = seen
        self.generators = generators
        self._constants()
        return self

    def __repr__(self) -> str:
        return (f"MLPLearner(ensemble={self.ensemble}, n={self.n_joints}, width={self.width}, depth={self.depth}, "
                f"lr={self.lr:g}, batch={self.batch}, dtype={self.dtype}, device={self.device})")  # fmt: skip


def build(config, arm, table, task) -> MLPLearner:
    """The mlp learner of a run (``--learner mlp``): one network per member of ``config.ensemble``,
    fitted to the run's initial map (:func:`~torch_ballistic.trials.initial_map`), in the arm's
    dtype and device, with the configuration's ``mlp_width``, ``mlp_depth``, ``mlp_lr`` and
    ``mlp_batch`` and a replay buffer of ``config.trials`` trials. ValueError for a task that learns
    gravity or is not ballistic."""
    if getattr(task, "gravity", False):
        raise ValueError("the mlp learner learns no holding torques (learn_gravity=True); learn_gravity needs the map")
    if getattr(task, "name", None) != "ballistic":
        raise ValueError(f"the mlp learner learns the ballistic task only, not {getattr(task, 'name', task)!r}; "
                         "the compliant task needs the map")  # fmt: skip
    from .trials import initial_map

    w, A = initial_map(config, arm, table, task).members_view()
    # the prior fit on one torch thread for a few members on the CPU, as the Trainer runs them (its
    # products are small; more threads only wait for each other)
    threads = torch.get_num_threads()
    one = config.ensemble < 16 and w.device.type == "cpu" and threads != 1
    if one:
        torch.set_num_threads(1)
    try:
        return MLPLearner(w, A, config.member_seeds(), width=config.mlp_width, depth=config.mlp_depth,
                          lr=config.mlp_lr, batch=config.mlp_batch, capacity=config.trials)  # fmt: skip
    finally:
        if one:
            torch.set_num_threads(threads)
