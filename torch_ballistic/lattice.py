"""The extended Kohonen map of Chapter 13 (equations 13.4–13.8): the lattice's state.

A lattice of R sites r with integer coordinates. Each site holds a joint configuration
w_r, a matrix A_r that turns a desired end-effector velocity u into a torque pulse
τ = A_r u, and a holding torque g_r. The rule that learns them is in :mod:`torch_ballistic.rule`
(torch operations) and :mod:`torch_ballistic.compiled` (the same rule as numba kernels on
the CPU); this module holds the buffers, brings each public method's inputs into one form
and chooses the execution.

One module can hold an ensemble of E independent lattices (member k is an ordinary
lattice; members share nothing but the grid). With per-member learning parameters this
runs a whole parameter sweep in one set of tensor ops.

Feature names:

- ``in_features``: components of θ and w_r (the joint configuration, n = 3);
- ``velocity_features``: components of the velocities u and v (Cartesian, 3);
- ``out_features``: components of the torque τ (one per joint, n = 3).

A_r has shape (out_features, velocity_features). For the chapter all three are 3.
"""

from __future__ import annotations

import math
import numbers
from collections.abc import Sequence

import torch
from torch import Tensor, nn

from . import compiled as _compiled
from . import holding as _holding
from . import readout as _readout
from . import rule
from ._checks import (
    PARAMS,
    alphas,
    available_device,
    broadcasts,
    check_values,
    generators,
    lattice_shape,
    learn_checks,
)
from ._inputs import (
    _base,
    _batch,
    _d2,
    _flat,
    _one,
    _param,
    _public,
    _ready,
    _search,
    _step,
    _torque,
    _tracing,
    _trials,
    _values,
    _winner,
)
from .compiled import to_numpy
from .rule import SKIP_THRESHOLD

__all__ = ["ExtendedKohonenMap", "SKIP_THRESHOLD", "available_device", "lattice_shape"]

# Lattices up to this many sites keep an (R, R) table of squared lattice
# distances (8 MiB in float64 at R = 1024 … 32 MiB at R = 2048); larger ones
# compute the winner's row on the fly.
_MAX_TABLE_SITES = 2048


class ExtendedKohonenMap(_readout.Readouts, _holding.Holding, nn.Module):
    """An ensemble of E extended Kohonen maps on a lattice of the given shape.

    Args:
        shape: lattice shape, 1 to 3 positive ints, e.g. (15, 24) for the
            chapter's 360 sites; R = prod(shape).
        in_features: components of θ and w_r (joint angles).
        out_features: components of τ (joint torques).
        velocity_features: components of u and v (end-effector velocity).
        ensemble: the number E of independent members; None: a single lattice (no member axis).
        dtype, device: of the floating buffers (device: the CPU, or a CUDA device where CUDA is
            available; default torch's default device).
        compiled: the execution of the rule: None runs the numba kernels
            (:mod:`torch_ballistic.compiled`) where they are available, False torch
            operations, True the kernels (RuntimeError where numba cannot run them). Kept
            as the attribute ``compiled`` (settable). The kernels take contiguous float32 or
            float64 CPU buffers that require no grad; other buffers run on torch.

    Buffers:
        w: (E, R, in_features) joint configurations w_r [rad].
        A: (E, R, out_features, velocity_features) matrices A_r [kg·m for the
            chapter's arm: torque pulse per velocity].
        g: (E, R, out_features) holding torques g_r [N·m], the learned gravity
            compensation (:meth:`update_gravity_`, docs/science.md §7); 0 initially.
        grid: (R, d) int64 lattice coordinates r, row-major over ``shape``.
        grid_dist2: (R, R) ‖r − s‖² in the floating dtype (not saved; absent,
            i.e. ``None``, for lattices of more than 2048 sites).

    A single lattice takes plain batch-first inputs (..., features). An ensemble takes a
    member axis just before the features, (..., E, features), of size E or of size 1 that
    broadcasts to every member, or a 1-D (features,) for every member. Floating inputs of
    another dtype or device are cast to the lattice's. The methods that take a trial's θ
    also take its ``winner=`` (as :meth:`winner` returns it) instead of searching again.
    The buffers start at zero: call :meth:`initialize_` (13.8) or fill them.
    """

    def __init__(self, shape: Sequence[int] = (15, 24), in_features: int = 3, out_features: int = 3, *,
                 velocity_features: int = 3, ensemble: int | None = None, dtype: torch.dtype = torch.float64,
                 device=None, compiled: bool | None = None):  # fmt: skip
        super().__init__()
        shape = lattice_shape(shape)
        if ensemble is not None and (not isinstance(ensemble, numbers.Integral) or isinstance(ensemble, bool)
                                     or ensemble <= 0):  # fmt: skip
            raise ValueError(f"ensemble must be None (a single lattice) or a positive int; got {ensemble!r}")
        features = {"in_features": in_features, "out_features": out_features, "velocity_features": velocity_features}
        for name, n in features.items():
            if not isinstance(n, numbers.Integral) or isinstance(n, bool) or n <= 0:
                raise ValueError(f"{name} must be a positive int; got {n!r}")
        if not isinstance(dtype, torch.dtype) or not dtype.is_floating_point:
            raise TypeError(f"dtype must be a floating torch.dtype; got {dtype!r}")
        self.compiled = compiled
        self.__dict__["_readout"] = _readout.Setting()
        self.shape = tuple(int(n) for n in shape)
        self.in_features, self.out_features, self.velocity_features = map(int, features.values())
        self.ensemble = None if ensemble is None else int(ensemble)
        self._E = 1 if ensemble is None else int(ensemble)  # members held (1 for a single lattice)
        self.n_sites = R = math.prod(self.shape)
        lead = () if self.ensemble is None else (self._E,)
        factory = {"dtype": dtype, "device": None if device is None else available_device(device)}
        self.register_buffer("w", torch.zeros(*lead, R, self.in_features, **factory))
        self.register_buffer("A", torch.zeros(*lead, R, self.out_features, self.velocity_features, **factory))
        self.register_buffer("g", torch.zeros(*lead, R, self.out_features, **factory))
        grid = rule.grid(self.shape).to(factory["device"])
        self.register_buffer("grid", grid)
        dist2 = (grid[:, None, :] - grid[None, :, :]).square().sum(-1).to(dtype) if R <= _MAX_TABLE_SITES else None
        self.register_buffer("grid_dist2", dist2, persistent=False)

    # ------------------------------------------------------------------ state

    @property
    def compiled(self) -> bool | None:
        """The execution of the rule: None (the kernels where available), True or False."""
        return self.__dict__["_compiled_choice"]

    @compiled.setter
    def compiled(self, value: bool | None) -> None:
        if value is not None:  # None loads the kernels when first needed, not here
            _compiled.use(value)  # TypeError for another value, RuntimeError for True without the kernels
        self.__dict__["_compiled_choice"] = value

    dtype = property(lambda self: self._buffers["w"].dtype, doc="The floating dtype of the buffers.")
    device = property(lambda self: self._buffers["w"].device, doc="The device of the buffers.")

    def _members(self, name: str) -> Tensor:
        """Buffer ``name`` with a member axis: the buffer itself, or a view of it (E = 1)."""
        x = self._buffers[name]
        return x if self.ensemble is not None else x.unsqueeze(0)

    _wE = property(lambda self: self._members("w"), doc="w with a member axis, (E, R, in).")
    _AE = property(lambda self: self._members("A"), doc="A with a member axis, (E, R, out, vel).")
    _gE = property(lambda self: self._members("g"), doc="g with a member axis, (E, R, out).")

    def members_view(self) -> tuple[Tensor, Tensor]:
        """(w, A) with a member axis whatever the lattice: (E, R, in), (E, R, out, vel) (views for E = 1)."""
        return self._wE, self._AE

    def member(self, k: int) -> ExtendedKohonenMap:
        """A single lattice (no member axis) holding a copy of member k's w, A and g, with this
        lattice's shape, features, dtype, device and execution."""
        if not isinstance(k, numbers.Integral) or isinstance(k, bool) or not 0 <= k < self._E:
            raise IndexError(f"member must be an int in [0, {self._E}); got {k!r}")
        one = ExtendedKohonenMap(self.shape, self.in_features, self.out_features,
                                 velocity_features=self.velocity_features, dtype=self.dtype, device=self.device,
                                 compiled=self.compiled)  # fmt: skip
        for name in ("w", "A", "g"):
            one._buffers[name].copy_(self._members(name)[int(k)])
        setting = self.__dict__["_readout"]
        if not isinstance(setting.k, int):  # a sweep's K: the member's own
            setting = setting._replace(k=setting.k[int(k)])
        one.__dict__["_readout"] = setting
        return one

    def extra_repr(self) -> str:
        names = "shape in_features out_features velocity_features ensemble n_sites dtype compiled".split()
        return ", ".join(f"{name}={getattr(self, name)}" for name in names)

    def _load_from_state_dict(self, state_dict, prefix, *args):
        grid = state_dict.get(prefix + "grid")
        if grid is None or (grid.shape == self.grid.shape and torch.equal(grid.to(self.grid.device), self.grid)):
            return super()._load_from_state_dict(state_dict, prefix, *args)
        args[-1].append(  # error_msgs
            f"lattice grid mismatch: the checkpoint's grid (shape {tuple(grid.shape)}) is not "
            f"the grid of this lattice of shape {self.shape} (grid {tuple(self.grid.shape)})"
        )

    # ------------------------------------------------------------- execution

    def _views(self):
        """The kernels' views of the buffers, or None where this lattice runs on torch."""
        if _tracing():  # first: nothing else of this method is traced
            return None
        choice, b = self.__dict__["_compiled_choice"], self._buffers
        if choice is False or (choice is None and not _compiled.available()):
            return None
        return _compiled.buffer_views(self.__dict__, b["w"], b["A"], b["g"], self._E, self.shape)

    # ------------------------------------------------------------ the learner

    @torch.no_grad()
    def winner(self, theta: Tensor) -> Tensor:
        """The winning site s = argmin_r ‖w_r − θ‖ (Euclidean, joint space, :func:`rule.winner`).

        Args:
            theta: joint configurations θ [rad], finite: (..., in_features) for a single lattice;
                (..., E, in_features), (..., 1, in_features) or (in_features,) for an ensemble.

        Returns:
            int64 site indices into the R sites (row-major over ``shape``), ties to the lowest
            index: (...) for a single lattice, (..., E) for an ensemble. The torch execution
            makes an (E, B, R, in_features) intermediate for B points: split very large batches.
        """
        th = _batch(self, theta, "theta", self.in_features, "joint")
        views = self._views()
        if views is None:
            _values({"theta": th}, {})
            return _public(self, _search(self, th), sites=True)
        s = _compiled.winners(views, to_numpy(_flat(th)))
        if s is None:
            check_values({"theta": th}, {}, failed=True)
        return _public(self, torch.from_numpy(s).reshape(self._E, *th.shape[1:-1]), sites=True)

    def forward(self, theta: Tensor, u: Tensor, *, winner: Tensor | None = None, readout: str | None = None,
                k: int | None = None) -> Tensor:  # fmt: skip
        """The torque pulse of the winning site, τ = A_s u (13.4): differentiable in u and in the
        buffer A. The winner s is piecewise constant in θ and w, so τ has no gradient path to them
        (∂τ/∂θ = 0 away from the boundaries of the sites' Voronoi cells, where τ jumps). With
        ``readout="blend"`` or ``"linear"``, τ = A(θ) u of that readout over the k nearest sites
        instead (:meth:`readout_matrix`), differentiable in θ, w and A too. With a
        gradient to track, under torch.func transforms (vmap, grad, jacrev, …) and under
        torch.compile (``fullgraph=True`` too) the torch execution runs; while tracing, θ and u
        are not checked for non-finite values.

        Args:
            theta: joint configurations θ [rad], finite, as for :meth:`winner`.
            u: desired end-effector velocities [m/s], finite, likewise with velocity_features;
                the batch shapes of ``theta`` and ``u`` broadcast.
            winner: optionally the winners of ``theta``, as :meth:`winner` returns them (the
                winner's readout only).
            readout, k: the readout and its K nearest sites (default: :meth:`set_readout_`'s,
                "winner" unless set); ``readout="blend", k=1`` is the winner's τ, bit for bit.

        Returns:
            τ = A_s u [N·m·s]: (..., out_features) for a single lattice, (..., E, out_features)
            for an ensemble.
        """
        if readout is not None or k is not None or self.__dict__["_readout"].readout != "winner":
            if (tau := _readout.read_forward(self, theta, u, winner, readout, k)) is not None:
                return tau
        views = self._views()
        ready = views is not None and winner is None and _ready(self, views, (theta, self.in_features),
                                                                     (u, self.velocity_features))  # fmt: skip
        if (
            ready
            and (tau := _compiled.forward(views, ready[0][:, None], ready[1][:, None], None, self.out_features))
            is not None
        ):
            return torch.from_numpy(tau[0, 0] if self.ensemble is None else tau[:, 0])
        th = _batch(self, theta, "theta", self.in_features, "joint")
        uu = _batch(self, u, "u", self.velocity_features, "velocity")
        batch, batch_u = tuple(th.shape[1:-1]), tuple(uu.shape[1:-1])
        if batch != batch_u and not broadcasts(batch, batch_u):
            where = "" if self.ensemble is None else " (the axes before the member axis)"
            raise ValueError(
                f"the batch shapes{where} of theta and u must broadcast; got theta of shape {tuple(theta.shape)} "
                f"(batch {batch}) and u of shape {tuple(u.shape)} (batch {batch_u})"
            )
        s = _winner(self, winner, batch)
        grad = torch.is_grad_enabled() and (th.requires_grad or uu.requires_grad)
        if views is None or batch_u not in (batch, ()) or grad:
            return _torque(self, th, uu, s)
        tau = _compiled.forward(views, to_numpy(_flat(th)), to_numpy(_flat(uu)), s, self.out_features)
        if tau is None:
            check_values({"theta": th, "u": uu}, {}, failed=True)
        return _public(self, torch.from_numpy(tau).reshape(self._E, *batch, self.out_features))

    def update_(self, theta: Tensor, u: Tensor, tau: Tensor, v: Tensor, *, eps, eps_out, sigma, sigma_out,
                validate: bool = True, winner: Tensor | None = None,
                matrix: Tensor | None = None) -> Tensor:  # fmt: skip
        """One learning step, in place: (13.5)–(13.7) for the winner s of θ (:func:`rule.rule_`).

        A* = A_s + ε′/‖v‖² (τ − A_s v) vᵀ (13.5), w_r ← w_r + ε h_rs (θ − w_r) (13.6),
        A_r ← A_r + h′_rs (A* − A_r) (13.7), h_rs = exp(−‖r − s‖² / (2σ²)) and h′_rs with σ′
        (σ = 0: h_rs = δ_rs); a trial with ‖v‖² ≤ 1e-12 takes A* = A_s. The kernels and the
        torch operations agree to rounding. Not differentiable (the buffers change in place).

        Under torch.compile (``fullgraph=True`` too) the torch execution runs and writes the
        buffers as the eager call does (python-number parameters become graph inputs when a value
        first changes: a schedule does not recompile every trial). Under torch.func.vmap the
        buffers must be batched like the trial: independent lattices, e.g. stacked w and A passed
        by torch.func.functional_call to a module that calls this method. The trials of one
        lattice are sequential: vmapping them over unbatched buffers raises vmap's RuntimeError
        (use an ensemble, or :meth:`learn_`). While tracing, ``validate``'s value checks are
        skipped (shapes and dtypes are checked).

        Args:
            theta, u, tau, v: the trial's joint configuration θ [rad], desired velocity [m/s] (only
                checked), executed torque pulse τ [N·m·s] and the velocity v it produced [m/s]:
                (features,) for a single lattice; (E, ·), (1, ·) or (·,) for an ensemble.
            eps, eps_out, sigma, sigma_out: ε ∈ [0, 1], ε′, σ, σ′ ≥ 0 [σ, σ′ in lattice
                spacings]: python numbers (or, for an ensemble, tensors of shape (E,)).
            validate: check θ, u, τ, v for non-finite values and tensor parameters for their
                ranges; shapes, dtypes and python-number parameters are always checked.
            winner: optionally the winner of ``theta`` (0-d, or (E,) for an ensemble).
            matrix: optionally the matrix that A* of (13.5) starts from instead of A_s, e.g. the
                readout's A(θ) (:meth:`readout_matrix`): (out_features, velocity_features), or
                (E, ·, ·) for an ensemble; the torch execution runs then.

        Returns:
            whether the trial was skipped by the ‖v‖² ≤ 1e-12 rule: a 0-d bool tensor for a
            single lattice, (E,) for an ensemble. Nothing is written unless every check passes.
        """
        n, k, m = self.in_features, self.velocity_features, self.out_features
        views = self._views() if matrix is None else None
        ready = views is not None and winner is None and _ready(self, views, (theta, n), (u, k), (tau, m), (v, k))
        p = [eps, eps_out, sigma, sigma_out]
        if ready and all(type(x) is float for x in p):
            skipped = _compiled.update(views, *ready, p, None, validate)  # the kernel checks the parameters
            if skipped is not None:
                return torch.from_numpy(skipped.reshape(()) if self.ensemble is None else skipped)
        arrays = {"theta": _one(self, theta, "theta", n, "joint"), "u": _one(self, u, "u", k, "velocity"),
                  "tau": _one(self, tau, "tau", m, "torque"), "v": _one(self, v, "v", k, "velocity")}  # fmt: skip
        given = {"eps": eps, "eps_out": eps_out, "sigma": sigma, "sigma_out": sigma_out}
        params = {name: (_param(self, given[name], name, upper), upper) for name, upper in PARAMS}
        s = _winner(self, winner, ())
        matrix = None if matrix is None else _base(self, matrix, validate)
        if views is None:
            skipped = _step(self, arrays, params, s, validate, base=matrix)
        else:
            p = [x for x, _ in params.values()]
            skipped = _compiled.update(views, *map(to_numpy, arrays.values()), p, s, validate)
            if skipped is None:
                check_values(arrays, params, failed=True)
            skipped = torch.from_numpy(skipped)
        return skipped[0] if self.ensemble is None else skipped

    @torch.no_grad()
    def learn_(self, theta: Tensor, u: Tensor, P: Tensor, *, eps, eps_out, sigma, sigma_out, validate: bool = True,
               out: tuple[Tensor, Tensor] | None = None) -> tuple[Tensor, Tensor]:  # fmt: skip
        """N trials with a linear plant v = P_t τ (the arm at rest: P = J M⁻¹), in place: the
        same as :meth:`forward` and :meth:`update_` for t = 0 … N−1, to rounding (:func:`rule.learn_`).
        With the kernels one call runs all N trials (members in parallel threads).

        Args:
            theta: joint configurations θ [rad]: (N, in_features) for a single lattice,
                (N, E, in_features) for an ensemble.
            u: desired velocities [m/s]: (N, velocity_features), or (N, E, velocity_features).
            P: the plant at each trial, v = P τ [m/s per N·m·s]: (N, velocity_features,
                out_features), or (N, E, velocity_features, out_features).
            eps, eps_out, sigma, sigma_out: ε ∈ [0, 1], ε′, σ, σ′ ≥ 0 per trial: python numbers,
                or float tensors of shape (N,) (per trial, e.g. a schedule's ``values``); for an
                ensemble also (N, E) (per trial and member) or (1, E) (per member).
            validate: check θ, u, P for non-finite values and tensor parameters for their
                ranges before the first trial.
            out: optional (v, skipped) tensors of the shapes returned, to write into.

        Returns:
            (v, skipped): the velocities produced, (N, velocity_features) or (N, E,
            velocity_features), and the trials skipped by the ‖v‖² ≤ 1e-12 rule, (N,) or (N, E)
            bool. Nothing is written unless every check passes.
        """
        given = {"eps": eps, "eps_out": eps_out, "sigma": sigma, "sigma_out": sigma_out}
        arrays, table, v_out, skipped_out = _trials(self, theta, u, P, given, out)
        single = self.ensemble is None
        v3, s3 = (v_out.unsqueeze(1), skipped_out.unsqueeze(1)) if single else (v_out, skipped_out)
        views = self._views()
        if views is not None and v3.is_contiguous() and s3.is_contiguous():
            if not _compiled.learn(views, *map(to_numpy, arrays.values()), table.numpy(), v3.numpy(), s3.numpy(),
                                   validate):  # fmt: skip
                learn_checks(arrays, table, failed=True)
        else:
            if validate:
                learn_checks(arrays, table)
            columns = table.to(device=self.device, dtype=self.dtype).unbind(-1)  # 4 × (N, E|1)
            rule.learn_(self._wE, self._AE, lambda s: _d2(self, s), *arrays.values(), columns, v3, s3)
        return v_out, skipped_out

    @torch.no_grad()
    def initialize_(self, arm, table, alpha=0.25, generator=None, matrix=None) -> ExtendedKohonenMap:
        """The random initial state of Section 13.2, in place (equation 13.8, :func:`rule.initial_state`):
        for every member and site w_r = IK(p_r) of a point p_r uniform on the table, g_r = 0, and
        (A_r)_ij = A(w_r)_ij + α ‖A(w_r)‖_F η_ij, η_ij uniform in [−1, 1], A(θ) = ``arm.impulse_matrix(θ)``.

        Args:
            arm: provides ``n_joints``, ``inverse_kinematics(points (..., 3)) -> (..., n_joints)``,
                ``impulse_matrix(theta) -> (..., n_joints, 3)``, optionally ``dtype``, ``device``.
            table: provides ``sample(n, generator=, dtype=, device=) -> (n, 3)``.
            alpha: α ≥ 0, a python number or a tensor of shape (E,).
            generator: ``None``, a ``torch.Generator`` or a sequence of E of them: member k draws
                its R table points, then its η, from generator k (one generator: members in turn).
            matrix: what A_r starts near: a function θ (R, n) → (R, out_features,
                velocity_features); default ``arm.impulse_matrix`` (the chapter). The
                compliant-motion task passes θ ↦ J(θ)ᵀ (docs/science.md §8).

        Returns:
            self.
        """
        E = self._E
        n_joints = getattr(arm, "n_joints", None)
        if n_joints != self.in_features or n_joints != self.out_features:
            raise ValueError(
                f"the arm does not fit this lattice: arm.n_joints = {n_joints!r}, but w_r has "
                f"in_features = {self.in_features} and τ has out_features = "
                f"{self.out_features} components (both must equal n_joints)"
            )
        w, A = rule.initial_state(arm, table, self.n_sites, alphas(alpha, E), generators(generator, E), matrix,
                                  (self.out_features, self.velocity_features), self.dtype, self.device)  # fmt: skip
        self._wE.copy_(w)
        self._AE.copy_(A)
        self._gE.zero_()
        return self

    # the Learner protocol (torch_ballistic.tasks): the command, the trial's update, the gravity pair, a stretch
    act = nn.Module.__call__
    observe_hold, learn_linear_ = _holding.Holding.update_gravity_, learn_
