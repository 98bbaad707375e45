"""The extended Kohonen map of Chapter 13 (equations 13.4–13.8): the lattice's state.

A lattice of R sites r with integer coordinates. Each site holds a joint configuration
w_r, a matrix A_r that turns a desired end-effector velocity u into a torque pulse
τ = A_r u, and a holding torque g_r. The rule that learns them is :mod:`torch_ballistic.rule`
(torch operations) and :mod:`torch_ballistic.compiled` (the same rule as numba kernels on
the CPU); this module holds the buffers, checks the inputs once per public method and
chooses the execution.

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
from . import rule
from .rule import OK, SKIP_THRESHOLD

__all__ = ["ExtendedKohonenMap", "SKIP_THRESHOLD", "lattice_shape"]

# Lattices up to this many sites keep an (R, R) table of squared lattice
# distances (8 MiB in float64 at R = 1024 … 32 MiB at R = 2048); larger ones
# compute the winner's row on the fly.
_MAX_TABLE_SITES = 2048

_KERNEL_DTYPES = (torch.float32, torch.float64)  # what the compiled kernels take; others run on torch
_PARAMS = (("eps", 1.0), ("eps_out", None), ("sigma", None), ("sigma_out", None))  # names, upper bounds


def _is_real(x) -> bool:
    return isinstance(x, numbers.Real) and not isinstance(x, bool)


def _np(x: Tensor):
    """A C-contiguous numpy view (or copy) of a CPU tensor, for the kernels."""
    return x.detach().contiguous().numpy()


def lattice_shape(shape, dims: tuple[int, ...] = (1, 2, 3)) -> tuple[int, ...]:
    """``shape`` as a tuple of positive ints with a number of axes in ``dims``, an int n
    meaning (n,); ValueError otherwise. The one check of lattice shapes in this package."""
    if isinstance(shape, numbers.Integral) and not isinstance(shape, bool):
        shape = (shape,)
    ok = isinstance(shape, Sequence) and not isinstance(shape, str | bytes) and len(shape) in dims
    ok = ok and all(isinstance(n, numbers.Integral) and not isinstance(n, bool) and n > 0 for n in shape)
    if not ok:
        if tuple(dims) == (1, 2, 3):
            want = "1 to 3 positive ints (a 1-, 2- or 3-dimensional lattice, e.g. (15, 24))"
        else:
            want = "a lattice shape " + " or ".join({1: "(R,)", 2: "(n, m)", 3: "(n, m, k)"}[d] for d in dims)
            want += " of positive ints"
        raise ValueError(f"shape must be {want}; got {shape!r}")
    return tuple(int(n) for n in shape)


def available_device(device, name: str = "device") -> torch.device:
    """``device`` (a torch.device or its string) as a torch.device, if this machine has it: the CPU, or a
    CUDA device where CUDA is available. ValueError otherwise, saying what is available (before any tensor
    is made there). The one check of devices in this package's classes."""
    if isinstance(device, torch.device):
        dev = device
    elif isinstance(device, str):
        try:
            dev = torch.device(device)
        except RuntimeError:
            dev = None
    else:
        raise TypeError(f"{name} must be a torch.device or a str such as 'cpu' or 'cuda'; got {type(device).__name__}")
    cuda = torch.cuda.is_available()
    count = torch.cuda.device_count() if cuda else 0
    here = ", ".join(repr(d) for d in ["cpu", *(f"cuda:{i}" for i in range(count))])
    use = "use 'cpu'" if not cuda else f"use one of {here}"
    if dev is None:
        raise ValueError(f"{name} {device!r} is not a torch device; {use}")
    if dev.type == "cpu":
        if dev.index not in (None, 0):
            raise ValueError(f"{name} {device!r} is not available here (the CPU has no index {dev.index}); use 'cpu'")
        return dev
    if dev.type != "cuda":
        raise ValueError(
            f"{name} {device!r} is not available here: this package runs on the CPU and on CUDA devices; {use}"
        )
    if not cuda:
        raise ValueError(f"{name} {device!r} is not available here (CUDA is not); use 'cpu'")
    if dev.index is not None and dev.index >= count:
        raise ValueError(f"{name} {device!r} is not available here (this machine has {count} CUDA devices); {use}")
    return dev


def _broadcasts(a: tuple[int, ...], b: tuple[int, ...]) -> bool:
    """Whether two batch shapes broadcast (numpy's rules: aligned at the end, each pair equal or one 1)."""
    return all(x == y or x == 1 or y == 1 for x, y in zip(reversed(a), reversed(b), strict=False))


def _check_values(arrays: dict[str, Tensor], params: dict[str, tuple], failed: bool = False) -> None:
    """Non-finite inputs and out-of-range tensor parameters: one fused check, one sync; raises
    naming the argument. ``params`` maps a name to (value, upper bound or None); python-number
    values were checked already. ``failed``: a kernel refused the call, so something is wrong."""
    tensor_params = {k: (p.reshape(-1), up) for k, (p, up) in params.items() if isinstance(p, Tensor)}
    if not failed:
        flat = [x.reshape(-1) for x in arrays.values()] + [p for p, _ in tensor_params.values()]
        ok = torch.isfinite(torch.cat(flat)).all()
        if tensor_params:
            ok = ok & (torch.cat([p for p, _ in tensor_params.values()]) >= 0).all()
            for p, upper in tensor_params.values():
                if upper is not None:
                    ok = ok & (p <= upper).all()
        if bool(ok):
            return
    for name, x in arrays.items():  # only on error: say which argument is wrong
        bad = ~torch.isfinite(x)
        if bool(bad.any()):
            first = tuple(int(i) for i in bad.nonzero()[0])
            raise ValueError(
                f"{name} must be finite; got {int(bad.sum())} non-finite value(s) (nan or inf) in {name} of "
                f"shape {tuple(x.shape)}, the first {float(x[first])} at index {first}"
            )
    for name, (p, upper) in tensor_params.items():
        valid = f"[0, {upper:g}]" if upper is not None else "[0, inf)"
        top = math.inf if upper is None else upper
        if not bool((torch.isfinite(p) & (p >= 0) & (p <= top)).all()):
            raise ValueError(f"{name} must be finite and in {valid}; got {p.tolist()}")
    raise ValueError(f"the inputs ({', '.join([*arrays, *params])}) or parameters are out of range")


def _param_table(params: tuple) -> object:
    """The kernels' (E|1, p) float64 array of the parameters, from floats or (E|1, 1) tensors."""
    cols = [p if isinstance(p, Tensor) else torch.tensor([[p]], dtype=torch.float64) for p in params]
    cols = torch.broadcast_tensors(*(c.to("cpu", torch.float64) for c in cols))
    return torch.cat(cols, dim=-1).contiguous().numpy()


def _schedule_values(x, name: str, upper: float | None, N: int, E: int) -> Tensor:
    """A learn_ parameter as a float64 (N, E|1) tensor; python numbers checked here."""
    per = f"a python number or a tensor of shape ({N},) (per trial), ({N}, {E}) (per trial and member) or (1, {E})"
    if _is_real(x):
        valid = f"[0, {upper:g}]" if upper is not None else "[0, inf)"
        if not (math.isfinite(x) and x >= 0 and (upper is None or x <= upper)):
            raise ValueError(f"{name} must be a finite number in {valid}; got {float(x)!r}")
        return torch.full((N, 1), float(x), dtype=torch.float64)
    if not isinstance(x, Tensor):
        raise TypeError(f"{name} must be {per} (per member); got {type(x).__name__}")
    if not x.is_floating_point():
        raise TypeError(f"{name} must be a floating tensor; got dtype {x.dtype}")
    shape = tuple(x.shape)
    if shape in ((), (1,)):
        x = x.reshape(1, 1).expand(N, 1)
    elif shape == (N,):
        x = x.reshape(N, 1)
    elif len(shape) == 2 and shape[0] in (1, N) and shape[1] in (1, E):
        x = x.expand(N, shape[1])
    else:
        raise ValueError(f"{name} must be {per} (per member) for N = {N} trials and E = {E} members; got shape {shape}")
    return x.to(device="cpu", dtype=torch.float64)


def _learn_checks(arrays: dict[str, Tensor], table: Tensor, failed: bool = False) -> None:
    """learn_'s value checks; raises naming the argument (``failed``: a kernel refused the call)."""
    _check_values(arrays, {})
    for j, (name, upper) in enumerate(_PARAMS):
        col = table[..., j]
        top = math.inf if upper is None else upper
        bad = ~(torch.isfinite(col) & (col >= 0) & (col <= top))
        if bool(bad.any()):
            valid = f"[0, {upper:g}]" if upper is not None else "[0, inf)"
            first = tuple(int(i) for i in bad.nonzero()[0])
            raise ValueError(
                f"{name} must be finite and in {valid}; got {float(col[first])!r} at trial {first[0]}"
                + (f", member {first[1]}" if col.shape[1] > 1 else "")
            )
    if failed:
        raise ValueError("learn_: the inputs or parameters are out of range")


def _generators(generator, E: int) -> list:
    if generator is None or isinstance(generator, torch.Generator):
        return [generator] * E
    if isinstance(generator, Sequence) and not isinstance(generator, str | bytes):
        gens = list(generator)
        if len(gens) != E or not all(isinstance(g, torch.Generator) for g in gens):
            raise ValueError(
                f"generator must be None, a torch.Generator, or a sequence of {E} "
                f"torch.Generators (one per member); got a sequence of {len(gens)} "
                f"({', '.join(sorted({type(g).__name__ for g in gens}))})"
            )
        return gens
    raise TypeError(
        f"generator must be None, a torch.Generator, or a sequence of {E} of them; got {type(generator).__name__}"
    )


class ExtendedKohonenMap(nn.Module):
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
        self.shape = tuple(int(n) for n in shape)
        self.in_features, self.out_features = int(in_features), int(out_features)
        self.velocity_features = int(velocity_features)
        self.ensemble = None if ensemble is None else int(ensemble)
        self._E = 1 if ensemble is None else int(ensemble)  # members held (1 for a single lattice)
        self.n_sites = math.prod(self.shape)
        E, R = self._E, self.n_sites
        lead = () if self.ensemble is None else (E,)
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
        _compiled.use(value)  # TypeError for another value, RuntimeError for True without the kernels
        self.__dict__["_compiled_choice"] = value

    @property
    def dtype(self) -> torch.dtype:
        return self._buffers["w"].dtype

    @property
    def device(self) -> torch.device:
        return self._buffers["w"].device

    @property
    def _wE(self) -> Tensor:
        """w with a member axis, (E', R, in): the buffer itself, or a view of it (E' = 1)."""
        w = self._buffers["w"]
        return w if self.ensemble is not None else w.unsqueeze(0)

    @property
    def _AE(self) -> Tensor:
        """A with a member axis, (E', R, out, vel)."""
        A = self._buffers["A"]
        return A if self.ensemble is not None else A.unsqueeze(0)

    @property
    def _gE(self) -> Tensor:
        """g with a member axis, (E', R, out)."""
        g = self._buffers["g"]
        return g if self.ensemble is not None else g.unsqueeze(0)

    def members_view(self) -> tuple[Tensor, Tensor]:
        """(w, A) with a member axis whatever the lattice: (E, R, in) and (E, R, out, vel) for
        an ensemble, (1, R, in) and (1, R, out, vel) views of a single lattice's buffers."""
        return self._wE, self._AE

    def member(self, k: int) -> ExtendedKohonenMap:
        """A single lattice (no member axis) holding a copy of member k's w, A and g, with this
        lattice's shape, features, dtype, device and execution."""
        if not isinstance(k, numbers.Integral) or isinstance(k, bool) or not 0 <= k < self._E:
            raise IndexError(f"member must be an int in [0, {self._E}); got {k!r}")
        one = ExtendedKohonenMap(self.shape, self.in_features, self.out_features,
                                 velocity_features=self.velocity_features, dtype=self.dtype, device=self.device,
                                 compiled=self.compiled)  # fmt: skip
        for name, x in (("w", self._wE), ("A", self._AE), ("g", self._gE)):
            one._buffers[name].copy_(x[int(k)])
        return one

    def extra_repr(self) -> str:
        return (
            f"shape={self.shape}, in_features={self.in_features}, "
            f"out_features={self.out_features}, velocity_features={self.velocity_features}, "
            f"ensemble={self.ensemble}, n_sites={self.n_sites}, dtype={self.dtype}, compiled={self.compiled}"
        )

    def _load_from_state_dict(self, state_dict, prefix, local_metadata, strict, missing_keys, unexpected_keys,
                              error_msgs):  # fmt: skip
        grid = state_dict.get(prefix + "grid")
        if grid is not None and (
            grid.shape != self.grid.shape or not torch.equal(grid.to(self.grid.device), self.grid)
        ):
            error_msgs.append(
                f"lattice grid mismatch: the checkpoint's grid (shape {tuple(grid.shape)}) is not "
                f"the grid of this lattice of shape {self.shape} (grid {tuple(self.grid.shape)})"
            )
            return
        super()._load_from_state_dict(state_dict, prefix, local_metadata, strict, missing_keys, unexpected_keys,
                                      error_msgs)  # fmt: skip

    # ------------------------------------------------------- input normalisation

    def _cast(self, x, name: str) -> Tensor:
        """x as a tensor of the lattice's dtype and device; TypeError unless x is floating."""
        if not isinstance(x, Tensor):
            raise TypeError(f"{name} must be a torch.Tensor; got {type(x).__name__}")
        w = self._buffers["w"]
        if x.dtype is not w.dtype or x.device != w.device:
            if not x.is_floating_point():
                raise TypeError(
                    f"{name} must be a floating tensor (it is cast to the lattice's {w.dtype}); got dtype {x.dtype}"
                )
            x = x.to(device=w.device, dtype=w.dtype)
        return x

    def _batch(self, x, name: str, features: int, meaning: str) -> Tensor:
        """A batch-first input as member-first (E|1, *batch, features), cast."""
        x = self._cast(x, name)
        if x.ndim == 0 or x.shape[-1] != features:
            got = x.shape[-1] if x.ndim else 0
            want = f"(..., {features})" if self.ensemble is None else f"(..., {self._E}, {features}) or ({features},)"
            raise ValueError(
                f"{name} must have shape {want} ({features} {meaning} components); got shape {tuple(x.shape)} "
                f"(meaning {got} components)"
            )
        if self.ensemble is None or x.ndim == 1:
            return x.unsqueeze(0)
        if x.shape[-2] not in (1, self._E):
            raise ValueError(
                f"{name} must have shape (..., {self._E}, {features}): a member axis of size {self._E} (or 1, for "
                f"every member) just before the {features} {meaning} components; got shape {tuple(x.shape)}"
            )
        return x.movedim(-2, 0)

    def _public(self, y: Tensor, site: bool = False) -> Tensor:
        """A member-first result (E, *batch, f) — or (E, *batch) winners (``site``) — in the public form."""
        if self.ensemble is None:
            return y[0]
        return y.movedim(0, -1 if site else -2) if y.ndim > (1 if site else 2) else y

    def _one(self, x, name: str, features: int, meaning: str) -> Tensor:
        """One trial per member as (E|1, features), cast: (features,) for a single lattice;
        (E, features), (1, features) or (features,) for an ensemble."""
        if self.ensemble is None and isinstance(x, Tensor) and tuple(x.shape) != (features,):
            raise ValueError(
                f"{name} must have shape ({features},) (one trial of a single lattice); got shape {tuple(x.shape)}"
            )
        x = self._cast(x, name)
        shape, E = x.shape, self._E
        if len(shape) == 2 and shape[1] == features and (shape[0] == E or shape[0] == 1):
            return x.detach()
        if len(shape) == 1 and shape[0] == features:
            return x.detach()[None]
        got = shape[-1] if len(shape) else 0
        raise ValueError(
            f"{name} must have shape (E, {features}) = ({E}, {features}), (1, {features}) or "
            f"({features},) (one trial per member, {features} {meaning} components); got shape "
            f"{tuple(shape)} (meaning {got} components" + (f" for {shape[0]} members)" if len(shape) == 2 else ")")
        )

    def _param(self, x, name: str, upper: float | None):
        """A python float, or a column tensor of shape (E, 1) or (1, 1) in the lattice's dtype."""
        if _is_real(x):
            x = float(x)
            if not (math.isfinite(x) and x >= 0 and (upper is None or x <= upper)):
                valid = f"[0, {upper:g}]" if upper is not None else "[0, inf)"
                raise ValueError(f"{name} must be a finite number in {valid}; got {x!r}")
            return x
        if not isinstance(x, Tensor):
            raise TypeError(f"{name} must be a python number or a tensor of shape ({self._E},); got {type(x).__name__}")
        if self.ensemble is None and x.numel() != 1:
            raise ValueError(f"{name} of a single lattice must be a number; got a tensor of shape {tuple(x.shape)}")
        if not x.is_floating_point():
            raise TypeError(f"{name} must be a floating tensor; got dtype {x.dtype}")
        if x.ndim > 1 or (x.ndim == 1 and x.shape[0] not in (1, self._E)):
            raise ValueError(
                f"{name} must be a python number or a tensor of shape ({self._E},) "
                f"(one value per member) or (); got shape {tuple(x.shape)}"
            )
        return self._cast(x, name).reshape(-1, 1)

    def _winner_arg(self, winner, batch: tuple[int, ...]) -> Tensor | None:
        """A given ``winner=`` (public form) as member-first (E, *batch) int64 sites, or None."""
        if winner is None:
            return None
        expected = batch if self.ensemble is None else (*batch, self._E)
        if not isinstance(winner, Tensor) or winner.dtype != torch.int64 or tuple(winner.shape) != expected:
            got = f"{winner.dtype} of shape {tuple(winner.shape)}" if isinstance(winner, Tensor) else type(winner)
            raise ValueError(f"winner must be int64 sites of shape {expected} (as winner() returns); got {got}")
        if bool(((winner < 0) | (winner >= self.n_sites)).any()):
            raise ValueError(f"winner must hold sites in [0, {self.n_sites}); got {winner.tolist()}")
        s = winner.to(self.device)
        return s[None] if self.ensemble is None else s.movedim(-1, 0)

    # ------------------------------------------------------------- execution

    def _views(self):
        """The kernels' numpy views of the buffers, cached while the buffers stay: (w, A flattened
        to (E, R, out·vel), g, the lattice shape padded to 3 axes); None where this lattice runs
        on torch (its choice, or buffers the kernels cannot take)."""
        if self.__dict__["_compiled_choice"] is False or not _compiled.use(self.__dict__["_compiled_choice"]):
            return None
        w, A, g = self._buffers["w"], self._buffers["A"], self._buffers["g"]
        key = (w.data_ptr(), A.data_ptr(), g.data_ptr(), w.shape, A.shape, g.shape)
        cache = self.__dict__.get("_views_cache")
        if cache is None or cache[0] is not w or cache[1] is not A or cache[2] is not g or cache[3] != key:
            views = None
            ok = all(x.is_cpu and x.dtype is w.dtype and x.is_contiguous() and not x.requires_grad for x in (w, A, g))
            if ok and w.dtype in _KERNEL_DTYPES and g.shape == (*w.shape[:-1], A.shape[-2]):
                import numpy as np

                E, R = self._E, self.n_sites
                shape3 = np.array([*([1] * (3 - len(self.shape))), *self.shape], dtype=np.int64)
                views = (w.numpy().reshape(E, R, -1), A.numpy().reshape(E, R, -1), g.numpy().reshape(E, R, -1),
                         shape3)  # fmt: skip
            cache = (w, A, g, key, views)
            self.__dict__["_views_cache"] = cache
        return cache[4]

    def _d2(self, s: Tensor) -> Tensor:
        """(*s.shape, R) squared lattice distances ‖r − s‖² to the sites s."""
        return rule.grid_distances2(self.grid, s, self.dtype, self.grid_dist2)

    def _search(self, theta: Tensor) -> Tensor:
        """(E, *batch) winners of member-first theta (E|1, *batch, n), on torch."""
        with torch.no_grad():
            s = rule.winner(self._wE, theta.reshape(theta.shape[0], -1, self.in_features))
        return s.reshape(self._E, *theta.shape[1:-1])

    def _sites(self, views, theta: Tensor, s: Tensor | None):
        """The kernels' (E, B) int64 winners array: a copy of the given s, or one to search into."""
        import numpy as np

        if s is not None:
            return s.reshape(self._E, -1).contiguous().numpy(), False
        return np.empty((self._E, math.prod(theta.shape[1:-1])), dtype=np.int64), True

    # ------------------------------------------------------------ the learner

    @torch.no_grad()
    def winner(self, theta: Tensor) -> Tensor:
        """The winning site s = argmin_r ‖w_r − θ‖ (Euclidean, joint space).

        Args:
            theta: joint configurations θ [rad], finite: (..., in_features) for a single
                lattice; (..., E, in_features), (..., 1, in_features) or (in_features,)
                for an ensemble.

        Returns:
            int64 site indices into the R sites (row-major over ``shape``), ties to the
            lowest index: (...) for a single lattice, (..., E) for an ensemble.

        Memory (torch path, e.g. CUDA): an (E, B, R, in_features) intermediate for B
        batch points; split very large batches.
        """
        th = self._batch(theta, "theta", self.in_features, "joint")
        views = self._views()
        if views is not None:
            s = torch.empty(self._E, math.prod(th.shape[1:-1]), dtype=torch.int64)
            if not _compiled.kernels().winners(views[0], _np(th.reshape(th.shape[0], -1, self.in_features)), s.numpy()):
                _check_values({"theta": th}, {}, failed=True)
            return self._public(s.reshape(self._E, *th.shape[1:-1]), site=True)
        _check_values({"theta": th}, {})
        return self._public(self._search(th), site=True)

    def forward(self, theta: Tensor, u: Tensor, *, winner: Tensor | None = None) -> Tensor:
        """The torque pulse of the winning site, τ = A_s u (13.4).

        Differentiable in u (the winner search is not). On the CPU, without a gradient
        to track, the compiled kernel runs (the same result).

        Args:
            theta: joint configurations θ [rad], finite: (..., in_features) for a single
                lattice; (..., E, in_features), (..., 1, in_features) or (in_features,)
                for an ensemble.
            u: desired end-effector velocities [m/s], finite, likewise with
                velocity_features; the batch shapes of ``theta`` and ``u`` broadcast.
            winner: optionally the winners of ``theta``, as :meth:`winner` returns them.

        Returns:
            τ = A_s u [N·m·s]: (..., out_features) for a single lattice, (..., E,
            out_features) for an ensemble.

        Raises:
            ValueError: for a NaN or inf in ``theta`` or ``u``, a shape that is not
                one of the above, or batch shapes that do not broadcast.
        """
        th = self._batch(theta, "theta", self.in_features, "joint")
        uu = self._batch(u, "u", self.velocity_features, "velocity")
        batch, batch_u = tuple(th.shape[1:-1]), tuple(uu.shape[1:-1])
        if batch != batch_u and not _broadcasts(batch, batch_u):
            where = "" if self.ensemble is None else " (the axes before the member axis)"
            raise ValueError(
                f"the batch shapes{where} of theta and u must broadcast; got theta of shape {tuple(theta.shape)} "
                f"(batch {batch}) and u of shape {tuple(u.shape)} (batch {batch_u})"
            )
        s = self._winner_arg(winner, batch)
        views = self._views()
        if (
            views is not None
            and (batch_u == batch or not batch_u)
            and not (uu.requires_grad and torch.is_grad_enabled())
        ):
            th3 = th.reshape(th.shape[0], -1, self.in_features)
            sites, search = self._sites(views, th, s)
            tau = torch.empty(self._E, th3.shape[1], self.out_features, dtype=self.dtype)
            uu3 = _np(uu.reshape(uu.shape[0], -1, self.velocity_features))
            if not _compiled.kernels().forward(views[0], views[1], _np(th3), uu3, sites, search, tau.numpy()):
                _check_values({"theta": th, "u": uu}, {}, failed=True)
            return self._public(tau.reshape(self._E, *batch, self.out_features))
        _check_values({"theta": th, "u": uu}, {})
        s = self._search(th) if s is None else s  # (E, *batch)
        A_s = self._AE[torch.arange(self._E, device=s.device).reshape(-1, *([1] * len(batch))), s]
        n_u, n_t = len(batch_u), len(batch)  # align the batch axes of A_s and u (after the member axis)
        if n_u > n_t:
            A_s = A_s.reshape(A_s.shape[0], *([1] * (n_u - n_t)), *A_s.shape[1:])
        elif n_t > n_u:
            uu = uu.reshape(uu.shape[0], *([1] * (n_t - n_u)), *uu.shape[1:])
        return self._public(rule.torque(A_s, uu))

    def update_(self, theta: Tensor, u: Tensor, tau: Tensor, v: Tensor, *, eps, eps_out, sigma, sigma_out,
                validate: bool = True, winner: Tensor | None = None) -> Tensor:  # fmt: skip
        """One learning step, in place (equations 13.5–13.7, :func:`torch_ballistic.rule.rule_`).

        With s = argmin_r ‖w_r − θ‖ the winner of θ,

            A* = A_s + ε′ / ‖v‖² (τ − A_s v) vᵀ                        (13.5)
            w_r ← w_r + ε h_rs (θ − w_r)                                (13.6)
            A_r ← A_r + h′_rs (A* − A_r)                                (13.7)
            h_rs = exp(−‖r − s‖² / (2σ²)),  h′_rs likewise with σ′,

        ‖r − s‖ the distance of lattice coordinates, and σ = 0 meaning h_rs = δ_rs. A
        trial whose ‖v‖² ≤ 1e-12 takes A* = A_s (it teaches A nothing); w is still
        updated. :meth:`learn_` runs many trials of it at once. The compiled kernels
        (separable neighbourhoods, weights below 1e−24 taken as 0) and the torch
        operations agree to rounding.

        Args:
            theta: the trial's joint configuration θ [rad]: (in_features,) for a single
                lattice; (E, in_features), (1, in_features) or (in_features,) — one trial
                per member — for an ensemble.
            u: the desired velocity [m/s], likewise ((13.5)–(13.7) do not use it; it is
                checked with the rest of the trial).
            tau: the torque pulse τ that was executed [N·m·s], likewise.
            v: the end-effector velocity it produced [m/s], likewise.
            eps: ε ∈ [0, 1], a python number (or, for an ensemble, a tensor of shape (E,)).
            eps_out: ε′ ≥ 0, likewise.
            sigma: σ ≥ 0 [lattice spacings], likewise.
            sigma_out: σ′ ≥ 0 [lattice spacings], likewise.
            validate: check θ, u, τ, v for non-finite values and tensor parameters for
                their ranges. A loop that has checked its inputs in bulk may pass
                ``False``. Shapes, dtypes and python-number parameters are always checked.
            winner: optionally the winner of ``theta`` (0-d, or (E,) for an ensemble).

        Returns:
            bool: whether the trial was skipped by the ‖v‖² ≤ 1e-12 rule: a 0-d tensor for
            a single lattice, (E,) for an ensemble.

        Nothing is written unless every check passes.
        """
        n, k, m = self.in_features, self.velocity_features, self.out_features
        arrays = {"theta": self._one(theta, "theta", n, "joint"), "u": self._one(u, "u", k, "velocity"),
                  "tau": self._one(tau, "tau", m, "torque"), "v": self._one(v, "v", k, "velocity")}  # fmt: skip
        given = {"eps": eps, "eps_out": eps_out, "sigma": sigma, "sigma_out": sigma_out}
        params = {name: (self._param(given[name], name, upper), upper) for name, upper in _PARAMS}
        p = [x for x, _ in params.values()]
        s = self._winner_arg(winner, ())
        views = self._views()
        if views is not None:
            K = _compiled.kernels()
            sites, search = self._sites(views, arrays["theta"], s)
            skipped = torch.empty(self._E, dtype=torch.bool)
            th, uu, ta, vv = (_np(x) for x in arrays.values())
            if all(type(x) is float for x in p):
                status = K.update_scalars(views[0], views[1], th, uu, ta, vv, *p, views[3], sites, search,
                                          skipped.numpy(), validate)  # fmt: skip
            else:
                status = K.update(views[0], views[1], th, uu, ta, vv, _param_table(p), views[3], sites, search,
                                  skipped.numpy(), validate)  # fmt: skip
            if status != OK:
                _check_values(arrays, params, failed=True)
        else:
            if validate:
                _check_values(arrays, params)
            with torch.no_grad():
                s = self._search(arrays["theta"][:, None, :]).view(self._E) if s is None else s
                skipped = rule.rule_(self._wE, self._AE, s, self._d2(s), arrays["theta"], arrays["tau"], arrays["v"],
                                     *p)  # fmt: skip
        return skipped[0] if self.ensemble is None else skipped

    @torch.no_grad()
    def hold_torque(self, theta: Tensor, *, winner: Tensor | None = None) -> Tensor:
        """The learned holding torque g_s of the winning site [N·m] (docs/science.md §7).

        Args:
            theta: joint configurations θ [rad], as for :meth:`winner`.
            winner: optionally their winners, as :meth:`winner` returns them.

        Returns:
            g_s: (..., out_features) for a single lattice, (..., E, out_features) for an
            ensemble.
        """
        th = self._batch(theta, "theta", self.in_features, "joint")
        batch = tuple(th.shape[1:-1])
        s = self._winner_arg(winner, batch)
        views = self._views()
        if views is not None:
            sites, search = self._sites(views, th, s)
            out = torch.empty(self._E, sites.shape[1], self.out_features, dtype=self.dtype)
            if not _compiled.kernels().hold(views[0], views[2], _np(th.reshape(th.shape[0], -1, self.in_features)),
                                            sites, search, out.numpy()):  # fmt: skip
                _check_values({"theta": th}, {}, failed=True)
            return self._public(out.reshape(self._E, *batch, self.out_features))
        if s is None:
            _check_values({"theta": th}, {})
            s = self._search(th)
        return self._public(self._gE[torch.arange(self._E, device=s.device).reshape(-1, *([1] * len(batch))), s])

    def update_gravity_(self, theta: Tensor, drift: Tensor, *, hold_time: float, eps_out, sigma_out,
                        validate: bool = True, winner: Tensor | None = None) -> None:  # fmt: skip
        """One step of the learned gravity compensation, in place (docs/science.md §7,
        :func:`torch_ballistic.rule.gravity_`).

        The arm rests at θ holding g_s, the winner's torque, for T_h and drifts to the
        tip velocity v_h. Then

            g* = g_s − ε′ A_s v_h / T_h
            g_r ← g_r + h′_rs (g* − g_r),    h′_rs = exp(−‖r − s‖² / (2σ′²)),

        i.e. the ballistic map A_s serves as the estimate of M J⁻¹ that turns the drift
        into the torque missing (at rest v_h ≈ J M⁻¹ (g_s − g(θ)) T_h), spread over the
        neighbourhood of (13.7). This rule is this project's, not the chapter's; the
        chapter only proposes learning such torques. w and A are not changed.

        Args:
            theta: the trial's configuration θ [rad]: (in_features,) for a single
                lattice; (E, in_features), (1, in_features) or (in_features,) for an
                ensemble.
            drift: the drift v_h [m/s], likewise with velocity_features.
            hold_time: T_h > 0 [s], a python number.
            eps_out: ε′ ≥ 0, a python number (or, for an ensemble, a tensor of shape (E,)).
            sigma_out: σ′ ≥ 0 [lattice spacings], likewise.
            validate: check θ and v_h for non-finite values (and tensor parameters
                for their ranges); shapes and python numbers are always checked.
            winner: optionally the winner of ``theta`` (0-d, or (E,) for an ensemble).

        Nothing is written unless every check passes.
        """
        if not _is_real(hold_time) or not (math.isfinite(hold_time) and hold_time > 0):
            raise ValueError(f"hold_time must be a finite number > 0 [s]; got {hold_time!r}")
        arrays = {"theta": self._one(theta, "theta", self.in_features, "joint"),
                  "drift": self._one(drift, "drift", self.velocity_features, "velocity")}  # fmt: skip
        params = {name: (self._param(x, name, None), None) for name, x in (("eps_out", eps_out),
                                                                           ("sigma_out", sigma_out))}  # fmt: skip
        p = [x for x, _ in params.values()]
        s = self._winner_arg(winner, ())
        views = self._views()
        if views is not None:
            sites, search = self._sites(views, arrays["theta"], s)
            status = _compiled.kernels().gravity(views[0], views[1], views[2], _np(arrays["theta"]),
                                                 _np(arrays["drift"]), _param_table(p), 1.0 / hold_time, views[3],
                                                 sites, search, validate)  # fmt: skip
            if status != OK:
                _check_values(arrays, params, failed=True)
            return
        if validate:
            _check_values(arrays, params)
        with torch.no_grad():
            s = self._search(arrays["theta"][:, None, :]).view(self._E) if s is None else s
            rule.gravity_(self._gE, self._AE, s, self._d2(s), arrays["drift"], *p, 1.0 / float(hold_time))

    @torch.no_grad()
    def learn_(self, theta: Tensor, u: Tensor, P: Tensor, *, eps, eps_out, sigma, sigma_out, validate: bool = True,
               out: tuple[Tensor, Tensor] | None = None) -> tuple[Tensor, Tensor]:  # fmt: skip
        """N trials with a linear plant, in place: the rule of :meth:`update_` applied trial
        after trial (:func:`torch_ballistic.rule.learn_`).

        Trial t: s = argmin_r ‖w_r − θ_t‖, τ = A_s u_t (13.4), the plant's response
        v = P_t τ (the arm at rest: P = J M⁻¹), then (13.5)–(13.7) with the parameters
        of trial t. The result equals calling :meth:`forward` and :meth:`update_` for
        t = 0 … N−1 (to rounding). With the kernels one compiled call runs all N trials
        (members in parallel threads); elsewhere a loop of torch operations without host
        synchronisation.

        Args:
            theta: joint configurations θ [rad]: (N, in_features) for a single lattice,
                (N, E, in_features) for an ensemble.
            u: desired velocities [m/s]: (N, velocity_features), or (N, E, velocity_features).
            P: the plant at each trial, v = P τ [m/s per N·m·s]: (N, velocity_features,
                out_features), or (N, E, velocity_features, out_features).
            eps, eps_out, sigma, sigma_out: ε ∈ [0, 1], ε′, σ, σ′ ≥ 0 per trial: python
                numbers, or float tensors of shape (N,) (per trial, e.g. a schedule's
                ``values``); for an ensemble also (N, E) (per trial and member) or (1, E)
                (per member).
            validate: check θ, u, P for non-finite values and tensor parameters for their
                ranges before the first trial.
            out: optional (v, skipped) tensors of the shapes returned, to write into.

        Returns:
            (v, skipped): the velocities produced, (N, velocity_features) or (N, E,
            velocity_features), and the trials skipped by the ‖v‖² ≤ 1e-12 rule, (N,) or
            (N, E) bool.

        Nothing is written unless every check passes.
        """
        E, n, m, k = self._E, self.in_features, self.out_features, self.velocity_features
        single = self.ensemble is None
        N = theta.shape[0] if isinstance(theta, Tensor) and theta.ndim == (2 if single else 3) else None
        lead = (N,) if single else (N, E)
        arrays = {}
        for name, x, rest, meaning in (("theta", theta, (n,), f"{n} joint components"),
                                       ("u", u, (k,), f"{k} velocity components"),
                                       ("P", P, (k, m), f"{k} x {m}: velocity per torque")):  # fmt: skip
            if not isinstance(x, Tensor) or tuple(x.shape) != (*lead, *rest) or N is None:
                got = tuple(x.shape) if isinstance(x, Tensor) else type(x).__name__
                want = "(N, " + ("" if single else "E, ") + ", ".join(map(str, rest)) + ")"
                want = want if N is None else str((*lead, *rest))
                what = "N trials of a single lattice" if single else f"N trials, E = {E} members"
                raise ValueError(f"{name} must have shape {want} ({what}, {meaning}); got {got}")
            x = self._cast(x, name)
            arrays[name] = x.unsqueeze(1) if single else x
        given = {"eps": eps, "eps_out": eps_out, "sigma": sigma, "sigma_out": sigma_out}
        table = torch.stack(torch.broadcast_tensors(*(_schedule_values(given[name], name, upper, N, E)
                                                      for name, upper in _PARAMS)), dim=-1).contiguous()  # fmt: skip
        v_out = torch.empty(N, E, k, dtype=self.dtype, device=self.device) if out is None else out[0]
        skipped_out = torch.empty(N, E, dtype=torch.bool, device=self.device) if out is None else out[1]
        if single and out is not None and isinstance(v_out, Tensor) and isinstance(skipped_out, Tensor):
            v_out, skipped_out = v_out.unsqueeze(1), skipped_out.unsqueeze(1)
        if not (isinstance(v_out, Tensor) and isinstance(skipped_out, Tensor) and tuple(v_out.shape) == (N, E, k)
                and tuple(skipped_out.shape) == (N, E) and v_out.dtype == self.dtype
                and skipped_out.dtype == torch.bool and v_out.device == skipped_out.device == self.device):  # fmt: skip
            raise ValueError(
                f"out must be (v, skipped) tensors of shapes {(*lead, k)} {self.dtype} and {lead} bool on {self.device}"
            )
        views = self._views()
        if views is not None and v_out.is_contiguous() and skipped_out.is_contiguous():
            K = _compiled.kernels()
            kernel = K.learn_parallel if E > 1 and _compiled.threads() > 1 else K.learn_serial
            status = kernel(views[0], views[1], *(_np(x) for x in arrays.values()), table.numpy(), views[3],
                            v_out.numpy(), skipped_out.numpy(), validate)  # fmt: skip
            if status != OK:
                _learn_checks(arrays, table, failed=True)
        else:
            if validate:
                _learn_checks(arrays, table)
            columns = table.to(device=self.device, dtype=self.dtype).unbind(-1)  # 4 × (N, E|1)
            rule.learn_(self._wE, self._AE, self._d2, *arrays.values(), columns, v_out, skipped_out)
        return (v_out[:, 0], skipped_out[:, 0]) if single else (v_out, skipped_out)

    # --------------------------------------------------------- initialization

    @torch.no_grad()
    # ------------------------------------------------ the Learner protocol (torch_ballistic.tasks)

    def act(self, theta: Tensor, u: Tensor) -> Tensor:
        """τ = A_s u (13.4): :meth:`forward`."""
        return self(theta, u)

    def observe(self, theta: Tensor, u: Tensor, tau: Tensor, v: Tensor, **par) -> Tensor:
        """Learn from the trial (13.5)–(13.7): :meth:`update_`."""
        return self.update_(theta, u, tau, v, **par)

    def observe_hold(self, theta: Tensor, drift: Tensor, *, hold_time: float, eps_out, sigma_out) -> None:
        """Learn the holding torque from the drift: :meth:`update_gravity_`."""
        self.update_gravity_(theta, drift, hold_time=hold_time, eps_out=eps_out, sigma_out=sigma_out)

    def learn_linear_(self, theta: Tensor, u: Tensor, P: Tensor, **kwargs) -> Tensor:
        """Trials on the linear plant v = P τ in one call: :meth:`learn_`."""
        return self.learn_(theta, u, P, **kwargs)

    def initialize_(self, arm, table, alpha=0.25, generator=None, matrix=None) -> ExtendedKohonenMap:
        """The random initial state of Section 13.2, in place (equation 13.8).

        For every member and site, w_r = IK(p_r) of a point p_r uniform on the
        table, g_r = 0, and

            (A_r)_ij = A(w_r)_ij + α ‖A(w_r)‖_F η_ij,    η_ij uniform in [−1, 1],   (13.8)

        with A(θ) = ``arm.impulse_matrix(θ)`` and η independent per element.

        Args:
            arm: provides ``n_joints``, ``inverse_kinematics(points (..., 3)) ->
                (..., n_joints)`` and ``impulse_matrix(theta) -> (..., n_joints, 3)``
                (and optionally ``dtype``, ``device`` for its computations).
            table: provides ``sample(n, generator=, dtype=, device=) -> (n, 3)``.
            alpha: α ≥ 0, a python number or a tensor of shape (E,).
            matrix: what A_r starts near: a function θ (R, n) → (R, out_features,
                velocity_features); default ``arm.impulse_matrix`` (the chapter). The
                compliant-motion task passes θ ↦ J(θ)ᵀ (docs/science.md §8).
            generator: ``None``, a ``torch.Generator`` or a sequence of E of them.
                Member k draws its R table points, then its η, from generator k,
                so member k equals a single lattice initialized with the same
                generator state; one generator is drawn from by members 0 … E−1
                in turn.

        Returns:
            self.
        """
        E, R = self._E, self.n_sites
        n_joints = getattr(arm, "n_joints", None)
        if n_joints != self.in_features or n_joints != self.out_features:
            raise ValueError(
                f"the arm does not fit this lattice: arm.n_joints = {n_joints!r}, but w_r has "
                f"in_features = {self.in_features} and τ has out_features = "
                f"{self.out_features} components (both must equal n_joints)"
            )
        if _is_real(alpha):
            if not (math.isfinite(alpha) and alpha >= 0):
                raise ValueError(f"alpha must be a finite number >= 0; got {alpha!r}")
            alphas = [float(alpha)] * E
        elif isinstance(alpha, Tensor) and alpha.shape in ((E,), (1,), ()):
            alphas = torch.broadcast_to(alpha.detach().to("cpu", torch.float64), (E,)).tolist()
            if not all(math.isfinite(a) and a >= 0 for a in alphas):
                raise ValueError(f"alpha must be finite and >= 0; got {alphas}")
        else:
            raise TypeError(
                f"alpha must be a python number or a tensor of shape ({E},); got "
                f"{type(alpha).__name__}{tuple(alpha.shape) if isinstance(alpha, Tensor) else ''}"
            )
        gens = _generators(generator, E)
        arm_dtype = getattr(arm, "dtype", self.dtype)
        arm_device = torch.device(getattr(arm, "device", self.device))
        matrix_shape = (R, self.out_features, self.velocity_features)
        ws, As = [], []
        for k, g in enumerate(gens):
            draw_device = g.device if g is not None else arm_device
            points = table.sample(R, generator=g, dtype=arm_dtype, device=draw_device)
            w_k = arm.inverse_kinematics(points.to(arm_device))
            if tuple(w_k.shape) != (R, self.in_features):
                raise ValueError(
                    f"arm.inverse_kinematics returned shape {tuple(w_k.shape)} for {R} table "
                    f"points of shape {tuple(points.shape)}; expected ({R}, {self.in_features})"
                )
            A_k = arm.impulse_matrix(w_k) if matrix is None else matrix(w_k)
            if tuple(A_k.shape) != matrix_shape:
                raise ValueError(
                    f"{'arm.impulse_matrix' if matrix is None else 'matrix'} returned shape {tuple(A_k.shape)} for {R} "
                    f"configurations; expected {matrix_shape} (out_features x velocity_features per site)"
                )
            w_k = w_k.to(self.device, self.dtype)
            eta = torch.rand(matrix_shape, generator=g, dtype=self.dtype, device=draw_device)
            eta = eta.to(self.device) * 2 - 1  # uniform in [−1, 1]
            A_k = rule.initial_matrices(A_k.to(self.device, self.dtype), alphas[k], eta)  # (13.8)
            if not (bool(torch.isfinite(w_k).all()) and bool(torch.isfinite(A_k).all())):
                raise ValueError(
                    f"initial state of member {k} is not finite: inverse kinematics or "
                    f"impulse_matrix gave nan/inf (table points outside the arm's reach?)"
                )
            ws.append(w_k)
            As.append(A_k)
        self._wE.copy_(torch.stack(ws))
        self._AE.copy_(torch.stack(As))
        self._gE.zero_()
        return self
