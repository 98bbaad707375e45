"""The extended Kohonen map of Chapter 13 (equations 13.4–13.8).

A lattice of R sites r with integer coordinates. Each site holds a joint
configuration w_r and a matrix A_r that turns a desired end-effector velocity u
into a torque pulse τ = A_r u. Trial movements move w towards the visited
configurations (a self-organizing map in joint space) and A towards the true
inverse of the arm's pulse response (an error-correction rule), both with a
Gaussian neighbourhood on the lattice.

One module can hold an ensemble of E independent lattices (member k is an
ordinary lattice; members share nothing but the grid). With per-member
learning parameters this runs a whole parameter sweep in one set of tensor ops.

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

__all__ = ["ExtendedKohonenMap", "SKIP_THRESHOLD", "lattice_shape"]

#: A trial with ‖v‖² at or below this teaches A nothing (docs/science.md §3, step 4).
SKIP_THRESHOLD = 1e-12

# Lattices up to this many sites keep an (R, R) table of squared lattice
# distances (8 MiB in float64 at R = 1024 … 32 MiB at R = 2048); larger ones
# compute the winner's row on the fly.
_MAX_TABLE_SITES = 2048

_KERNEL_DTYPES = (torch.float32, torch.float64)  # what the compiled kernels take; others run on torch


def _is_real(x) -> bool:
    return isinstance(x, numbers.Real) and not isinstance(x, bool)


def _one_trial(x, dtype, E: int, f: int, single: bool = False):
    """A numpy (E|1, f) view of a one-trial-per-member input that the compiled kernels take
    as it is (a C-contiguous CPU tensor of the lattice's dtype, of shape (E, f), (1, f) or
    (f,) — only (f,) for a ``single`` lattice — not requiring grad: ``Tensor.numpy``
    refuses the others), else None."""
    try:
        a = x.numpy()
    except (AttributeError, TypeError, RuntimeError):
        return None
    if a.dtype is not dtype or not a.flags.c_contiguous:
        return None
    shape = a.shape
    if len(shape) == 2 and not single:
        return a if shape[1] == f and (shape[0] == E or shape[0] == 1) else None
    if len(shape) == 1 and shape[0] == f:
        return a.reshape(1, f)
    return None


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


def _param_table(np, params: tuple) -> object:
    """The kernels' (E|1, 4) float64 array of ε, ε′, σ, σ′ from floats or (E|1, 1) tensors."""
    if all(isinstance(p, float) for p in params):
        return np.array([params], dtype=np.float64)
    cols = [p if isinstance(p, Tensor) else torch.tensor([[p]], dtype=torch.float64) for p in params]
    cols = torch.broadcast_tensors(*(c.to("cpu", torch.float64) for c in cols))
    return torch.cat(cols, dim=-1).contiguous().numpy()


def _grid(shape: tuple[int, ...]) -> Tensor:
    """(R, d) integer coordinates of the sites, row-major (last index fastest)."""
    axes = [torch.arange(n) for n in shape]
    return torch.stack(torch.meshgrid(*axes, indexing="ij"), dim=-1).reshape(-1, len(shape))


class ExtendedKohonenMap(nn.Module):
    """An ensemble of E extended Kohonen maps on a lattice of the given shape.

    Args:
        shape: lattice shape, 1 to 3 positive ints, e.g. (15, 24) for the
            chapter's 360 sites; R = prod(shape).
        in_features: components of θ and w_r (joint angles).
        out_features: components of τ (joint torques).
        velocity_features: components of u and v (end-effector velocity).
        ensemble: the number E of independent members.
        dtype, device: of the floating buffers (device: the CPU, or a CUDA device where CUDA is
            available; default torch's default device).

    Buffers:
        w: (E, R, in_features) joint configurations w_r [rad].
        A: (E, R, out_features, velocity_features) matrices A_r [kg·m for the
            chapter's arm: torque pulse per velocity].
        g: (E, R, out_features) holding torques g_r [N·m], the learned gravity
            compensation (:meth:`update_gravity_`, docs/science.md §7); 0 initially.
        grid: (R, d) int64 lattice coordinates r, row-major over ``shape``.
        grid_dist2: (R, R) ‖r − r′‖² in the floating dtype (not saved; absent,
            i.e. ``None``, for lattices of more than 2048 sites).

    Inputs carry a leading ensemble dimension of size E, or of size 1 that
    broadcasts to every member; a 1-D input (features,) means the same for every
    member. Floating inputs of another dtype or device are cast to the lattice's.
    The buffers start at zero: call :meth:`initialize_` (13.8) or fill them.
    """

    def __init__(
        self,
        shape: Sequence[int] = (15, 24),
        in_features: int = 3,
        out_features: int = 3,
        *,
        velocity_features: int = 3,
        ensemble: int | None = None,
        dtype: torch.dtype = torch.float64,
        device=None,
    ):
        super().__init__()
        shape = lattice_shape(shape)
        if ensemble is not None and (not isinstance(ensemble, numbers.Integral) or isinstance(ensemble, bool)
                                     or ensemble <= 0):  # fmt: skip
            raise ValueError(f"ensemble must be None (a single lattice) or a positive int; got {ensemble!r}")
        for name, n in (
            ("in_features", in_features),
            ("out_features", out_features),
            ("velocity_features", velocity_features),
        ):
            if not isinstance(n, numbers.Integral) or isinstance(n, bool) or n <= 0:
                raise ValueError(f"{name} must be a positive int; got {n!r}")
        if not isinstance(dtype, torch.dtype) or not dtype.is_floating_point:
            raise TypeError(f"dtype must be a floating torch.dtype; got {dtype!r}")
        self.shape = tuple(int(n) for n in shape)
        self.in_features = int(in_features)
        self.out_features = int(out_features)
        self.velocity_features = int(velocity_features)
        self.ensemble = None if ensemble is None else int(ensemble)
        self._E = 1 if ensemble is None else int(ensemble)  # members held (1 for a single lattice)
        self.n_sites = math.prod(self.shape)
        E, R = self._E, self.n_sites
        lead = () if self.ensemble is None else (E,)
        if device is not None:
            device = available_device(device)
        factory = {"dtype": dtype, "device": device}
        self.register_buffer("w", torch.zeros(*lead, R, self.in_features, **factory))
        self.register_buffer("A", torch.zeros(*lead, R, self.out_features, self.velocity_features, **factory))
        self.register_buffer("g", torch.zeros(*lead, R, self.out_features, **factory))
        grid = _grid(self.shape).to(device)
        self.register_buffer("grid", grid)
        dist2 = None
        if R <= _MAX_TABLE_SITES:
            dist2 = (grid[:, None, :] - grid[None, :, :]).square().sum(-1).to(dtype)
        self.register_buffer("grid_dist2", dist2, persistent=False)
        self.register_buffer("_members", torch.arange(E, device=device), persistent=False)

    # ------------------------------------------------------------------ basics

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

    def extra_repr(self) -> str:
        return (
            f"shape={self.shape}, in_features={self.in_features}, "
            f"out_features={self.out_features}, velocity_features={self.velocity_features}, "
            f"ensemble={self.ensemble}, n_sites={self.n_sites}, dtype={self.dtype}"
        )

    def _load_from_state_dict(
        self, state_dict, prefix, local_metadata, strict, missing_keys, unexpected_keys, error_msgs
    ):
        grid = state_dict.get(prefix + "grid")
        if grid is not None and (
            grid.shape != self.grid.shape or not torch.equal(grid.to(self.grid.device), self.grid)
        ):
            error_msgs.append(
                f"lattice grid mismatch: the checkpoint's grid (shape {tuple(grid.shape)}) is not "
                f"the grid of this lattice of shape {self.shape} (grid {tuple(self.grid.shape)})"
            )
            return
        if prefix + "w" in state_dict and prefix + "g" not in state_dict:
            # a lattice saved before it held g: no compensation learned yet
            state_dict[prefix + "g"] = torch.zeros_like(self._buffers["g"])
        super()._load_from_state_dict(
            state_dict, prefix, local_metadata, strict, missing_keys, unexpected_keys, error_msgs
        )

    # ------------------------------------------------------------ input checks

    def _floating(self, x, name: str, like: Tensor) -> Tensor:
        """x as a tensor of ``like``'s dtype and device; TypeError unless x is floating."""
        if not isinstance(x, Tensor):
            raise TypeError(f"{name} must be a torch.Tensor; got {type(x).__name__}")
        if x.dtype is not like.dtype or x.device != like.device:
            if not x.is_floating_point():
                raise TypeError(
                    f"{name} must be a floating tensor (it is cast to the lattice's {like.dtype}); got dtype {x.dtype}"
                )
            x = x.to(device=like.device, dtype=like.dtype)
        return x

    def _batched(self, x, name: str, features: int, meaning: str) -> Tensor:
        """Returns x as (E or 1, *batch, features)."""
        x = self._floating(x, name, self._wE)
        if x.ndim == 0 or x.shape[-1] != features:
            got = x.shape[-1] if x.ndim else 0
            raise ValueError(
                f"{name} must have shape (E, ..., {features}) or ({features},) ({features} "
                f"{meaning} components); got shape {tuple(x.shape)} (meaning {got} components)"
            )
        if x.ndim == 1:
            return x[None]
        if x.shape[0] not in (1, self._E):
            raise ValueError(
                f"{name} must have a leading ensemble dimension of size {self._E} (or 1, "
                f"broadcast to every member); got shape {tuple(x.shape)} (meaning "
                f"{x.shape[0]} members)"
            )
        return x

    def _trial(self, x, name: str, features: int, meaning: str, like: Tensor) -> Tensor:
        """Returns one trial per member as (E or 1, features)."""
        x = self._floating(x, name, like)
        shape, E = x.shape, self._E
        if len(shape) == 2 and shape[1] == features and (shape[0] == E or shape[0] == 1):
            return x
        if len(shape) == 1 and shape[0] == features:
            return x[None]
        got = shape[-1] if len(shape) else 0
        raise ValueError(
            f"{name} must have shape (E, {features}) = ({E}, {features}), (1, {features}) or "
            f"({features},) (one trial per member, {features} {meaning} components); got shape "
            f"{tuple(shape)} (meaning {got} components" + (f" for {shape[0]} members)" if len(shape) == 2 else ")")
        )

    def _param(self, x, name: str, upper: float | None):
        """A python float, or a column tensor of shape (E, 1) or (1, 1) in the lattice's dtype."""
        valid = f"[0, {upper:g}]" if upper is not None else "[0, inf)"
        if _is_real(x):
            x = float(x)
            if not (math.isfinite(x) and x >= 0 and (upper is None or x <= upper)):
                raise ValueError(f"{name} must be a finite number in {valid}; got {x!r}")
            return x
        if isinstance(x, Tensor):
            if not x.is_floating_point():
                raise TypeError(f"{name} must be a floating tensor; got dtype {x.dtype}")
            if x.ndim > 1 or (x.ndim == 1 and x.shape[0] not in (1, self._E)):
                raise ValueError(
                    f"{name} must be a python number or a tensor of shape ({self._E},) "
                    f"(one value per member) or (); got shape {tuple(x.shape)}"
                )
            return self._floating(x, name, self._wE).reshape(-1, 1)
        raise TypeError(f"{name} must be a python number or a tensor of shape ({self._E},); got {type(x).__name__}")

    @staticmethod
    def _check_values(arrays: dict[str, Tensor], params: dict[str, tuple]) -> None:
        """Non-finite inputs and out-of-range tensor parameters: one fused check, one sync.

        ``params`` maps a name to (value, upper bound or None); python-number values
        were checked already.
        """
        tensor_params = {k: (p.reshape(-1), up) for k, (p, up) in params.items() if isinstance(p, Tensor)}
        flat = [x.reshape(-1) for x in arrays.values()] + [p for p, _ in tensor_params.values()]
        ok = torch.isfinite(torch.cat(flat)).all()
        if tensor_params:
            ok = ok & (torch.cat([p for p, _ in tensor_params.values()]) >= 0).all()
            for p, upper in tensor_params.values():
                if upper is not None:
                    ok = ok & (p <= upper).all()
        if bool(ok):
            return
        # Slow path, only on error: say which argument is wrong.
        for name, x in arrays.items():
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

    def _neighbourhood_coefficient(self, sigma):
        """c = −1 / (2σ²), so that h = exp(c ‖r − s‖²); σ = 0 gives c = −max finite.

        With c finite, c · 0 = 0 at the winner (h = 1) and c · d² = −inf elsewhere
        (h = 0): h = δ_rs without NaNs. Returns a float, or for σ of shape (E|1, 1) a
        tensor of that shape.
        """
        cmax = torch.finfo(self._wE.dtype).max
        if isinstance(sigma, Tensor):
            return torch.div(-0.5, sigma.square()).clamp_(min=-cmax)
        s2 = sigma * sigma
        return max(-0.5 / s2, -cmax) if s2 > 0 else -cmax

    def _dist2_row(self, s: Tensor) -> Tensor:
        """(*s.shape, R) squared lattice distances ‖r − s‖² to the sites s."""
        if self.grid_dist2 is not None:
            return self.grid_dist2[s]
        return (self.grid - self.grid[s][..., None, :]).square().sum(-1).to(self._wE.dtype)

    # ------------------------------------------------------------ execution

    def _compiled_ok(self, *tensors: Tensor) -> bool:
        """Whether the compiled CPU kernels run this call: contiguous float32/float64 CPU
        buffers that require no grad, CPU inputs, and the kernels available."""
        if self._views() is None:
            return False
        return all(t.device.type == "cpu" for t in tensors)

    def _views(self):
        """The kernels' view of the buffers, cached while the buffers stay: (w, A flattened
        to (E, R, out·vel), padded shape, numpy dtype, g); None where the kernels cannot take
        them (not contiguous float32/float64 CPU tensors, or requiring grad) or are off."""
        w, A, g = self._buffers["w"], self._buffers["A"], self._buffers["g"]
        cache = self.__dict__.get("_views_cache")
        if (
            cache is None
            or cache[0] is not w
            or cache[1] is not A
            or cache[2] is not g
            or cache[3] != (w.data_ptr(), A.data_ptr(), g.data_ptr())  # the same tensors can get new storage
            or cache[4] != w.shape
        ):
            views = None
            ok = w.is_cpu and A.is_cpu and g.is_cpu and w.dtype in _KERNEL_DTYPES and A.dtype is w.dtype
            ok = ok and g.dtype is w.dtype and w.is_contiguous() and A.is_contiguous() and g.is_contiguous()
            ok = ok and g.shape == (*w.shape[:-1], A.shape[-2])  # a replaced g of another shape: the torch path
            ok = ok and not (w.requires_grad or A.requires_grad or g.requires_grad)
            if ok:
                E, R = self._E, self.n_sites
                w_np = w.numpy().reshape(E, R, -1)
                views = (w_np, A.numpy().reshape(E, R, -1), self._shape3(), w_np.dtype, g.numpy().reshape(E, R, -1))
            cache = (w, A, g, (w.data_ptr(), A.data_ptr(), g.data_ptr()), w.shape, views)
            self.__dict__["_views_cache"] = cache
        views = cache[5]
        return views if views is not None and _compiled.available() else None

    def _shape3(self):
        """The lattice shape padded to 3 axes, as the kernels take it."""
        shape3 = self.__dict__.get("_shape3_cache")
        if shape3 is None:
            import numpy as np

            shape3 = np.array([*([1] * (3 - len(self.shape))), *self.shape], dtype=np.int64)  # last axis contiguous
            self.__dict__["_shape3_cache"] = shape3
        return shape3

    # ------------------------------------------------------------ the learner

    @torch.no_grad()
    def _winner_members(self, theta: Tensor) -> Tensor:
        """The winning site s = argmin_r ‖w_r − θ‖ (Euclidean, joint space).

        Args:
            theta: (E, ..., in_features), (1, ..., in_features) or (in_features,)
                joint configurations θ [rad], finite.

        Returns:
            (E, ...) int64 site indices into the R sites (row-major over ``shape``);
            ties go to the lowest index.

        Memory (torch path, e.g. CUDA): an (E, B, R, in_features) intermediate for B
        batch points; split very large batches.
        """
        theta = self._batched(theta, "theta", self.in_features, "joint")
        if self._compiled_ok(theta):
            batch = theta.shape[1:-1]
            th = theta.reshape(theta.shape[0], -1, self.in_features).contiguous()
            out = torch.empty(self._E, th.shape[1], dtype=torch.int64)
            if not _compiled.kernels().winners(self._views()[0], th.numpy(), out.numpy()):
                self._check_values({"theta": theta}, {})
            return out.reshape(self._E, *batch)
        self._check_values({"theta": theta}, {})
        return self._winner(theta)

    def _winner(self, theta: Tensor) -> Tensor:
        """(E, *batch) winners of theta (E|1, *batch, in): argmin_r ‖w_r − θ‖² (the torch path)."""
        lead, batch = theta.shape[0], theta.shape[1:-1]
        points = theta.reshape(lead, -1, 1, self.in_features)  # (E', B, 1, in)
        dist2 = (self._wE[:, None] - points).square().sum(-1)  # (E, B, R) ‖w_r − θ‖²
        return dist2.argmin(-1).reshape(self._E, *batch)

    def _forward_members(self, theta: Tensor, u: Tensor, squeeze: bool = False) -> Tensor:
        """The torque pulse of the winning site, τ = A_s u (13.4).

        Differentiable in u (the winner search is not). On the CPU, without a
        gradient to track, the compiled kernel runs (same result).

        Args:
            theta: (E, *batch, in_features), leading 1 or 1-D as in the class
                docstring; joint configurations θ [rad], finite.
            u: (E, *batch_u, velocity_features), leading 1 or 1-D; desired
                end-effector velocities [m/s]. ``batch`` and ``batch_u`` broadcast.

        Returns:
            (E, *broadcast(batch, batch_u), out_features) torques τ = A_s u [N·m·s].
        """
        theta = self._batched(theta, "theta", self.in_features, "joint")
        u = self._batched(u, "u", self.velocity_features, "velocity")
        batch, batch_u = theta.shape[1:-1], u.shape[1:-1]
        if (
            not (u.requires_grad and torch.is_grad_enabled())
            and (batch_u == batch or not batch_u)
            and self._compiled_ok(theta, u)
        ):
            th = theta.reshape(theta.shape[0], -1, self.in_features).contiguous()
            uu = u.reshape(u.shape[0], -1, self.velocity_features).contiguous()
            tau = torch.empty(self._E, th.shape[1], self.out_features, dtype=self.dtype)
            w_np, A_np = self._views()[:2]
            if not _compiled.kernels().forward(w_np, A_np, th.numpy(), uu.numpy(), tau.numpy()):
                self._check_values({"theta": theta, "u": u}, {})
            tau = tau.reshape(self._E, *batch, self.out_features)
            return tau[0] if squeeze else tau
        self._check_values({"theta": theta, "u": u}, {})
        with torch.no_grad():
            s = self._winner(theta)  # (E, *batch)
        members = self._members.reshape(-1, *([1] * (s.ndim - 1)))
        A_s = self._AE[members, s]  # (E, *batch, out, vel)
        # Align the batch dimensions of A_s and u (inserted after the ensemble dimension).
        n_u, n_t = u.ndim - 2, s.ndim - 1
        if n_u > n_t:
            A_s = A_s.reshape(A_s.shape[0], *([1] * (n_u - n_t)), *A_s.shape[1:])
        elif n_t > n_u:
            u = u.reshape(u.shape[0], *([1] * (n_t - n_u)), *u.shape[1:])
        tau = (A_s * u[..., None, :]).sum(-1)
        return tau[0] if squeeze else tau

    def _rule(self, s: Tensor, theta: Tensor, tau: Tensor, v: Tensor, eps, eps_out, sigma, sigma_out) -> Tensor:
        """(13.5)–(13.7) for winners s (E,), in place: the torch execution of the rule.

        theta (E|1, in), tau (E|1, out), v (E|1, vel); parameters python floats or
        (E|1, 1) tensors, already checked. Returns (E,) skip flags.
        """
        w, A, dist2 = self._wE, self._AE, self.grid_dist2
        E, R = self._E, self.n_sites
        c = self._neighbourhood_coefficient(sigma)
        c_out = self._neighbourhood_coefficient(sigma_out)
        theta_row = theta[:, None, :]  # (E|1, 1, in)
        v_row = v[:, None, :]  # (E|1, 1, vel)
        A_s = A[self._members, s]  # (E, out, vel)
        # (13.5): A* = A_s + ε′/‖v‖² (τ − A_s v) vᵀ, or A_s where ‖v‖² ≤ 1e-12.
        vv = (v * v).sum(-1, keepdim=True)  # (E|1, 1) ‖v‖²
        skipped = vv <= SKIP_THRESHOLD
        # torch.div rounds once for a python ε′ too (``ε′ / vv`` would compute ε′ · (1/vv)),
        # so python-number and tensor parameters give bit-identical results.
        gain = torch.div(eps_out, vv).masked_fill_(skipped, 0.0)  # (E|1, 1) ε′/‖v‖²
        error = tau - torch.linalg.vecdot(A_s, v_row)  # (E, out) τ − A_s v
        A_star = torch.addcmul(A_s, (error * gain)[:, :, None], v_row)  # (E, out, vel)
        # Neighbourhoods over the lattice, h_rs = exp(c ‖r − s‖²) with c = −1/(2σ²).
        d2 = dist2[s] if dist2 is not None else self._dist2_row(s)  # (E, R) ‖r − s‖²
        h = torch.mul(d2, c).exp_()  # (E, R)
        h_out = torch.mul(d2, c_out).exp_()  # (E, R)
        # (13.6) and (13.7) as lerps, x ← x + weight (target − x).
        w.lerp_(theta_row, (h * eps).view(E, R, 1))
        A.lerp_(A_star[:, None], h_out.view(E, R, 1, 1))
        skipped = skipped.view(-1)
        return skipped if skipped.shape[0] == E else skipped.expand(E)

    def _update_members(
        self,
        theta: Tensor,
        u: Tensor,
        tau: Tensor,
        v: Tensor,
        *,
        eps,
        eps_out,
        sigma,
        sigma_out,
        validate: bool = True,
        squeeze: bool = False,
    ) -> Tensor:
        """One learning step per member, in place (equations 13.5–13.7).

        With s = argmin_r ‖w_r − θ‖ the winner of θ,

            A* = A_s + ε′ / ‖v‖² (τ − A_s v) vᵀ                        (13.5)
            w_r ← w_r + ε h_rs (θ − w_r)                                (13.6)
            A_r ← A_r + h′_rs (A* − A_r)                                (13.7)
            h_rs = exp(−‖r − s‖² / (2σ²)),  h′_rs likewise with σ′,

        ‖r − s‖ the distance of lattice coordinates, and σ = 0 meaning h_rs = δ_rs.
        A member whose ‖v‖² ≤ 1e-12 takes A* = A_s (the trial teaches A nothing);
        its w is still updated. This is the reference of the rule; :meth:`learn_`
        runs many trials of it at once.

        On the CPU the compiled kernel runs (see :mod:`torch_ballistic.compiled`:
        separable neighbourhoods, weights below 1e−24 taken as 0); elsewhere torch
        operations. Both agree to rounding.

        Args:
            theta: (E, in_features), (1, in_features) or (in_features,) the trial's
                joint configuration θ [rad].
            u: (E, velocity_features) (or leading 1, or 1-D) the desired velocity
                [m/s]. (13.5)–(13.7) do not use it; it is checked with the rest of
                the trial.
            tau: (E, out_features) (or leading 1, or 1-D) the torque pulse τ that
                was executed [N·m·s].
            v: (E, velocity_features) (or leading 1, or 1-D) the end-effector
                velocity it produced [m/s].
            eps: ε ∈ [0, 1], a python number or a tensor of shape (E,).
            eps_out: ε′ ≥ 0, likewise.
            sigma: σ ≥ 0 [lattice spacings], likewise.
            sigma_out: σ′ ≥ 0 [lattice spacings], likewise.
            validate: check θ, u, τ, v for non-finite values and tensor parameters
                for their ranges. A loop that has checked its inputs in bulk may
                pass ``False``. Shapes, dtypes and python-number parameters are
                always checked.

        Returns:
            (E,) bool: which members' trial was skipped by the ‖v‖² ≤ 1e-12 rule.

        Nothing is written unless every check passes.
        """
        with torch.no_grad():
            skipped = self._update_general(theta, u, tau, v, eps, eps_out, sigma, sigma_out, validate)
        return skipped[0] if squeeze else skipped

    def _update_general(self, theta, u, tau, v, eps, eps_out, sigma, sigma_out, validate: bool) -> Tensor:
        """update_ for any accepted input: casts, broadcasts, checks, then the kernel or torch."""
        w = self._wE
        theta = self._trial(theta, "theta", self.in_features, "joint", w)
        u = self._trial(u, "u", self.velocity_features, "velocity", w)
        tau = self._trial(tau, "tau", self.out_features, "torque", w)
        v = self._trial(v, "v", self.velocity_features, "velocity", w)
        eps = self._param(eps, "eps", 1.0)
        eps_out = self._param(eps_out, "eps_out", None)
        sigma = self._param(sigma, "sigma", None)
        sigma_out = self._param(sigma_out, "sigma_out", None)
        arrays = {"theta": theta, "u": u, "tau": tau, "v": v}
        params = {"eps": (eps, 1.0), "eps_out": (eps_out, None), "sigma": (sigma, None), "sigma_out": (sigma_out, None)}
        if self._compiled_ok(theta, u, tau, v):
            K = _compiled.kernels()
            table = _param_table(K.np, (eps, eps_out, sigma, sigma_out))  # (E|1, 4)
            skipped = torch.empty(self._E, dtype=torch.bool)
            status = K.update(
                *self._views()[:2],
                theta.contiguous().numpy(),
                u.contiguous().numpy(),
                tau.contiguous().numpy(),
                v.contiguous().numpy(),
                table,
                self._shape3(),
                skipped.numpy(),
                validate,
            )
            if status != _compiled.OK:
                self._check_values(arrays, params)
                raise ValueError("update_: inputs or parameters out of range")  # pragma: no cover
            return skipped
        if validate:
            self._check_values(arrays, params)
        s = self._winner(theta[:, None, :]).view(self._E)  # (E,)
        return self._rule(s, theta, tau, v, eps, eps_out, sigma, sigma_out)

    def _schedule_values(self, x, name: str, upper: float | None, N: int) -> Tensor:
        """A learn_ parameter as a float64 (N, E|1) tensor; python numbers checked here."""
        E = self._E
        if _is_real(x):
            self._param(x, name, upper)
            return torch.full((N, 1), float(x), dtype=torch.float64)
        if not isinstance(x, Tensor):
            raise TypeError(
                f"{name} must be a python number or a tensor of shape ({N},) (per trial), ({N}, {E}) "
                f"(per trial and member) or (1, {E}) (per member); got {type(x).__name__}"
            )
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
            raise ValueError(
                f"{name} must be a python number or a tensor of shape ({N},) (per trial), ({N}, {E}) "
                f"(per trial and member) or (1, {E}) (per member) for N = {N} trials and E = {E} members; "
                f"got shape {shape}"
            )
        return x.to(device="cpu", dtype=torch.float64)

    @torch.no_grad()
    def _learn_members(
        self,
        theta: Tensor,
        u: Tensor,
        P: Tensor,
        *,
        eps,
        eps_out,
        sigma,
        sigma_out,
        validate: bool = True,
        out: tuple[Tensor, Tensor] | None = None,
    ) -> tuple[Tensor, Tensor]:
        """N trials per member with a linear plant, in place: the rule of :meth:`update_`
        applied trial after trial.

        Trial t of member e: s = argmin_r ‖w_r − θ_t‖, τ = A_s u_t (13.4), the plant's
        response v = P_t τ (the arm at rest: P = J M⁻¹), then (13.5)–(13.7) with the
        parameters of trial t. The result equals calling :meth:`forward` and
        :meth:`update_` for t = 0 … N−1 (to rounding). On the CPU one compiled call
        runs all N trials (members in parallel threads); elsewhere a loop of torch
        operations without host synchronisation.

        Args:
            theta: (N, E, in_features) joint configurations θ [rad].
            u: (N, E, velocity_features) desired velocities [m/s].
            P: (N, E, velocity_features, out_features) the plant at each trial: v = P τ
                [m/s per N·m·s].
            eps, eps_out, sigma, sigma_out: ε ∈ [0, 1], ε′, σ, σ′ ≥ 0 per trial: python
                numbers, or float tensors of shape (N,) (per trial), (N, E) (per trial
                and member) or (1, E) (per member) — e.g. a schedule's ``values``.
            validate: check θ, u, P for non-finite values and tensor parameters for
                their ranges before the first trial.
            out: optional (v, skipped) tensors of shapes (N, E, velocity_features) and
                (N, E) bool to write the results into.

        Returns:
            (v, skipped): (N, E, velocity_features) the velocities produced, and (N, E)
            bool the trials skipped by the ‖v‖² ≤ 1e-12 rule.

        Nothing is written unless every check passes.
        """
        E, n, m, k = self._E, self.in_features, self.out_features, self.velocity_features
        w = self._wE
        theta = self._floating(theta, "theta", w)
        N = theta.shape[0] if theta.ndim == 3 else None
        for name, x, shape, meaning in (
            ("theta", theta, (N, E, n), f"{n} joint components"),
            ("u", u, (N, E, k), f"{k} velocity components"),
            ("P", P, (N, E, k, m), f"{k} x {m}: velocity per torque"),
        ):
            if not isinstance(x, Tensor) or tuple(x.shape) != shape or N is None:
                got = tuple(x.shape) if isinstance(x, Tensor) else type(x).__name__
                want = "(N, E, ...)".replace("...", ", ".join(map(str, shape[2:]))) if N is None else str(shape)
                raise ValueError(f"{name} must have shape {want} (N trials, E = {E} members, {meaning}); got {got}")
        u = self._floating(u, "u", w)
        P = self._floating(P, "P", w)
        table = torch.stack(
            torch.broadcast_tensors(
                *(
                    self._schedule_values(x, name, upper, N)
                    for x, name, upper in (
                        (eps, "eps", 1.0),
                        (eps_out, "eps_out", None),
                        (sigma, "sigma", None),
                        (sigma_out, "sigma_out", None),
                    )
                )
            ),
            dim=-1,
        ).contiguous()  # (N, E|1, 4) ε, ε′, σ, σ′
        if out is None:
            v_out = torch.empty(N, E, k, dtype=self.dtype, device=self.device)
            skipped_out = torch.empty(N, E, dtype=torch.bool, device=self.device)
        else:
            v_out, skipped_out = out
            if (
                not isinstance(v_out, Tensor)
                or not isinstance(skipped_out, Tensor)
                or tuple(v_out.shape) != (N, E, k)
                or tuple(skipped_out.shape) != (N, E)
                or v_out.dtype != self.dtype
                or skipped_out.dtype != torch.bool
                or v_out.device != self.device
                or skipped_out.device != self.device
            ):
                raise ValueError(
                    f"out must be (v, skipped) tensors of shapes ({N}, {E}, {k}) {self.dtype} and ({N}, {E}) "
                    f"bool on {self.device}"
                )
        arrays = {"theta": theta, "u": u, "P": P}
        if (
            self._compiled_ok(theta, u, P)
            and v_out.is_contiguous()
            and skipped_out.is_contiguous()
            and v_out.device.type == "cpu"
        ):
            K = _compiled.kernels()
            kernel = K.learn_parallel if E > 1 and _compiled.threads() > 1 else K.learn_serial
            status = kernel(
                *self._views()[:2],
                theta.contiguous().numpy(),
                u.contiguous().numpy(),
                P.contiguous().numpy(),
                table.numpy(),
                self._shape3(),
                v_out.numpy(),
                skipped_out.numpy(),
                validate,
            )
            if status != _compiled.OK:
                self._learn_checks(arrays, table)
                raise ValueError("learn_: inputs or parameters out of range")  # pragma: no cover
            return v_out, skipped_out
        if validate:
            self._learn_checks(arrays, table)
        table = table.to(device=self.device, dtype=self.dtype)
        columns = table.unbind(-1)  # 4 × (N, E|1)
        for t in range(N):
            th, u_t = theta[t], u[t]  # (E, n), (E, k)
            s = self._winner(th[:, None, :]).view(E)
            A_s = self._AE[self._members, s]  # (E, m, k)
            tau = (A_s * u_t[:, None, :]).sum(-1)  # (13.4) τ = A_s u
            v = torch.sum(P[t] * tau[:, None, :], -1, out=v_out[t])  # the plant: v = P τ
            eps_t, eo_t, sg_t, so_t = (col[t].reshape(-1, 1) for col in columns)
            skipped_out[t] = self._rule(s, th, tau, v, eps_t, eo_t, sg_t, so_t)
        return v_out, skipped_out

    def _learn_checks(self, arrays: dict[str, Tensor], table: Tensor) -> None:
        """learn_'s value checks (one sync); raises naming the argument."""
        self._check_values(arrays, {})
        names = ("eps", "eps_out", "sigma", "sigma_out")
        for j, (name, upper) in enumerate(zip(names, (1.0, None, None, None), strict=True)):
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

    # --------------------------------------------------- the public methods
    #
    # A single lattice (ensemble=None) takes plain batch-first inputs (..., features); an
    # ensemble takes a member axis just before the features, (..., E, features), of size E
    # or 1 (broadcast), or a 1-D (features,) for every member. Both forms are turned into
    # the member-first form the methods above work on: (E|1, ..., features).

    def _members_first(self, x, name: str, features: int, meaning: str) -> Tensor:
        """A public batch-first input as (E|1, *batch, features)."""
        if not isinstance(x, Tensor):
            raise TypeError(f"{name} must be a torch.Tensor; got {type(x).__name__}")
        if x.ndim == 0 or x.shape[-1] != features:
            got = x.shape[-1] if x.ndim else 0
            want = f"(..., {features})" if self.ensemble is None else f"(..., {self._E}, {features}) or ({features},)"
            raise ValueError(
                f"{name} must have shape {want} ({features} {meaning} components); got shape {tuple(x.shape)} "
                f"(meaning {got} components)"
            )
        if self.ensemble is None:
            return x.unsqueeze(0)
        if x.ndim == 1:
            return x
        if x.shape[-2] not in (1, self._E):
            raise ValueError(
                f"{name} must have shape (..., {self._E}, {features}): a member axis of size {self._E} (or 1, for "
                f"every member) just before the {features} {meaning} components; got shape {tuple(x.shape)}"
            )
        return x.movedim(-2, 0)

    def _batch_first(self, y: Tensor, batched: bool) -> Tensor:
        """A member-first result (E, *batch, f) in the public form."""
        if self.ensemble is None:
            return y[0]
        return y.movedim(0, -2) if batched else y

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
        """
        x = self._members_first(theta, "theta", self.in_features, "joint")
        s = self._winner_members(x)  # (E, *batch)
        if self.ensemble is None:
            return s[0]
        return s.movedim(0, -1)

    def forward(self, theta: Tensor, u: Tensor) -> Tensor:
        """The torque pulse of the winning site, τ = A_s u (13.4).

        Differentiable in u (the winner search is not). On the CPU, without a gradient
        to track, the compiled kernel runs (the same result).

        Args:
            theta: joint configurations θ [rad], finite: (..., in_features) for a single
                lattice; (..., E, in_features), (..., 1, in_features) or (in_features,)
                for an ensemble.
            u: desired end-effector velocities [m/s], finite, likewise with
                velocity_features; the batch shapes of ``theta`` and ``u`` broadcast.

        Returns:
            τ = A_s u [N·m·s]: (..., out_features) for a single lattice, (..., E,
            out_features) for an ensemble.

        Raises:
            ValueError: for a NaN or inf in ``theta`` or ``u``, a shape that is not
                one of the above, or batch shapes that do not broadcast.
        """
        views = self._views()
        if views is not None:  # one trial (per member) on the CPU: straight to the kernel
            E, dtype, single = self._E, views[3], self.ensemble is None
            th = _one_trial(theta, dtype, E, self.in_features, single)
            uu = _one_trial(u, dtype, E, self.velocity_features, single) if th is not None else None
            if uu is not None:
                K = _compiled.kernels()
                tau = K.np.empty((E, self.out_features), dtype=dtype)
                if not K.forward_one(views[0], views[1], th, uu, tau):
                    self._check_values({"theta": theta, "u": u}, {})
                return torch.from_numpy(tau[0] if single else tau)
        th = self._members_first(theta, "theta", self.in_features, "joint")
        uu = self._members_first(u, "u", self.velocity_features, "velocity")
        batch, batch_u = tuple(th.shape[1:-1]), tuple(uu.shape[1:-1])
        if batch != batch_u and not _broadcasts(batch, batch_u):
            where = "" if self.ensemble is None else " (the axes before the member axis)"
            raise ValueError(
                f"the batch shapes{where} of theta and u must broadcast; got theta of shape {tuple(theta.shape)} "
                f"(batch {batch}) and u of shape {tuple(u.shape)} (batch {batch_u})"
            )
        if self.ensemble is None:
            return self._forward_members(th, uu, squeeze=True)
        tau = self._forward_members(th, uu)
        return self._batch_first(tau, tau.ndim > 2)

    def update_(self, theta: Tensor, u: Tensor, tau: Tensor, v: Tensor, *, eps, eps_out, sigma, sigma_out,
                validate: bool = True) -> Tensor:  # fmt: skip
        """One learning step, in place (equations 13.5–13.7).

        With s = argmin_r ‖w_r − θ‖ the winner of θ,

            A* = A_s + ε′ / ‖v‖² (τ − A_s v) vᵀ                        (13.5)
            w_r ← w_r + ε h_rs (θ − w_r)                                (13.6)
            A_r ← A_r + h′_rs (A* − A_r)                                (13.7)
            h_rs = exp(−‖r − s‖² / (2σ²)),  h′_rs likewise with σ′,

        ‖r − s‖ the distance of lattice coordinates, and σ = 0 meaning h_rs = δ_rs. A
        trial whose ‖v‖² ≤ 1e-12 takes A* = A_s (it teaches A nothing); w is still
        updated. This is the reference of the rule; :meth:`learn_` runs many trials of
        it at once. On the CPU the compiled kernel runs (separable neighbourhoods,
        weights below 1e−24 taken as 0); elsewhere torch operations; both agree to
        rounding.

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

        Returns:
            bool: whether the trial was skipped by the ‖v‖² ≤ 1e-12 rule: a 0-d tensor for
            a single lattice, (E,) for an ensemble.

        Nothing is written unless every check passes.
        """
        views = None
        if type(eps) is float and type(eps_out) is float and type(sigma) is float and type(sigma_out) is float:
            views = self._views()
        if views is not None:  # one trial (per member), python-number parameters: straight to the kernel
            E, dtype, single, k = self._E, views[3], self.ensemble is None, self.velocity_features
            th = _one_trial(theta, dtype, E, self.in_features, single)
            uu = _one_trial(u, dtype, E, k, single)
            ta = _one_trial(tau, dtype, E, self.out_features, single)
            vv = _one_trial(v, dtype, E, k, single)
            if th is not None and uu is not None and ta is not None and vv is not None:
                K = _compiled.kernels()
                skipped = K.np.empty(E, dtype=K.np.bool_)
                # the kernel checks the parameters' ranges too; on a failed check the general path says why
                status = K.update_scalars(
                    views[0], views[1], th, uu, ta, vv, eps, eps_out, sigma, sigma_out, views[2], skipped, validate
                )
                if status == _compiled.OK:
                    return torch.from_numpy(skipped.reshape(()) if single else skipped)
        if self.ensemble is not None:
            return self._update_members(theta, u, tau, v, eps=eps, eps_out=eps_out, sigma=sigma,
                                        sigma_out=sigma_out, validate=validate)  # fmt: skip
        one_d = theta.__class__ is Tensor and theta.ndim == 1 and u.__class__ is Tensor and u.ndim == 1
        if one_d and tau.__class__ is Tensor and tau.ndim == 1 and v.__class__ is Tensor and v.ndim == 1:
            return self._update_members(theta, u, tau, v, eps=eps, eps_out=eps_out, sigma=sigma,
                                        sigma_out=sigma_out, validate=validate, squeeze=True)  # fmt: skip
        for name, x, f in (("theta", theta, self.in_features), ("u", u, self.velocity_features),
                           ("tau", tau, self.out_features), ("v", v, self.velocity_features)):  # fmt: skip
            if isinstance(x, Tensor) and tuple(x.shape) != (f,):
                raise ValueError(
                    f"{name} must have shape ({f},) (one trial of a single lattice); got shape {tuple(x.shape)}"
                )
        for p, pname in ((eps, "eps"), (eps_out, "eps_out"), (sigma, "sigma"), (sigma_out, "sigma_out")):
            if isinstance(p, Tensor) and p.numel() != 1:
                raise ValueError(
                    f"{pname} of a single lattice must be a number; got a tensor of shape {tuple(p.shape)}"
                )
        return self._update_members(theta, u, tau, v, eps=eps, eps_out=eps_out, sigma=sigma,
                                    sigma_out=sigma_out, validate=validate, squeeze=True)  # fmt: skip

    @torch.no_grad()
    def hold_torque(self, theta: Tensor) -> Tensor:
        """The learned holding torque g_s of the winning site [N·m] (docs/science.md §7).

        Args:
            theta: joint configurations θ [rad], as for :meth:`winner`.

        Returns:
            g_s: (..., out_features) for a single lattice, (..., E, out_features) for an
            ensemble.
        """
        views = self._views()
        if views is not None:  # one trial (per member) on the CPU: straight to the kernel
            E, single = self._E, self.ensemble is None
            th = _one_trial(theta, views[3], E, self.in_features, single)
            if th is not None:
                K = _compiled.kernels()
                out = K.np.empty((E, self.out_features), dtype=views[3])
                if not K.hold_one(views[0], views[4], th, out):
                    self._check_values({"theta": theta}, {})
                return torch.from_numpy(out[0] if single else out)
        s = self.winner(theta)
        if self.ensemble is None:
            return self._buffers["g"][s]
        return self._buffers["g"][self._members, s]

    def update_gravity_(self, theta: Tensor, drift: Tensor, *, hold_time: float, eps_out, sigma_out,
                        validate: bool = True) -> None:  # fmt: skip
        """One step of the learned gravity compensation, in place (docs/science.md §7).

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

        Nothing is written unless every check passes.
        """
        if not _is_real(hold_time) or not (math.isfinite(hold_time) and hold_time > 0):
            raise ValueError(f"hold_time must be a finite number > 0 [s]; got {hold_time!r}")
        views = self._views() if type(eps_out) is float and type(sigma_out) is float else None
        if views is not None:  # one trial (per member), python-number parameters: straight to the kernel
            E, single = self._E, self.ensemble is None
            th = _one_trial(theta, views[3], E, self.in_features, single)
            dr = _one_trial(drift, views[3], E, self.velocity_features, single) if th is not None else None
            if dr is not None:
                K = _compiled.kernels()
                table = K.np.array([[eps_out, sigma_out]])
                status = K.update_gravity(views[0], views[1], views[4], th, dr, table, 1.0 / hold_time, views[2],
                                          validate)  # fmt: skip
                if status == _compiled.OK:
                    return  # on a failed check the general path below says why
        if self.ensemble is None:
            for name, x, f in (("theta", theta, self.in_features), ("drift", drift, self.velocity_features)):
                if isinstance(x, Tensor) and tuple(x.shape) != (f,):
                    raise ValueError(
                        f"{name} must have shape ({f},) (one trial of a single lattice); got shape {tuple(x.shape)}"
                    )
            for p, pname in ((eps_out, "eps_out"), (sigma_out, "sigma_out")):
                if isinstance(p, Tensor) and p.numel() != 1:
                    raise ValueError(
                        f"{pname} of a single lattice must be a number; got a tensor of shape {tuple(p.shape)}"
                    )
        with torch.no_grad():
            self._update_gravity(theta, drift, float(hold_time), eps_out, sigma_out, validate)

    def _update_gravity(self, theta, drift, hold_time: float, eps_out, sigma_out, validate: bool) -> None:
        w = self._wE
        theta = self._trial(theta, "theta", self.in_features, "joint", w)
        drift = self._trial(drift, "drift", self.velocity_features, "velocity", w)
        eps_out = self._param(eps_out, "eps_out", None)
        sigma_out = self._param(sigma_out, "sigma_out", None)
        arrays = {"theta": theta, "drift": drift}
        params = {"eps_out": (eps_out, None), "sigma_out": (sigma_out, None)}
        if self._compiled_ok(theta, drift):
            K = _compiled.kernels()
            views = self._views()
            status = K.update_gravity(
                views[0],
                views[1],
                views[4],
                theta.contiguous().numpy(),
                drift.contiguous().numpy(),
                _param_table(K.np, (eps_out, sigma_out)),
                1.0 / hold_time,
                views[2],
                validate,
            )
            if status != _compiled.OK:
                self._check_values(arrays, params)
                raise ValueError("update_gravity_: inputs or parameters out of range")  # pragma: no cover
            return
        if validate:
            self._check_values(arrays, params)
        s = self._winner(theta[:, None, :]).view(self._E)  # (E,)
        self._gravity_rule(s, drift, hold_time, eps_out, sigma_out)

    def _gravity_rule(self, s: Tensor, drift: Tensor, hold_time: float, eps_out, sigma_out) -> None:
        """The rule of :meth:`update_gravity_` for winners s (E,), in torch operations."""
        g, A, dist2 = self._gE, self._AE, self.grid_dist2
        E, R = self._E, self.n_sites
        A_s = A[self._members, s]  # (E, out, vel)
        g_s = g[self._members, s]  # (E, out)
        gain = eps_out * (1.0 / hold_time)  # ε′ / T_h, a float or (E|1, 1)
        g_star = g_s - gain * torch.linalg.vecdot(A_s, drift[:, None, :])  # (E, out)
        d2 = dist2[s] if dist2 is not None else self._dist2_row(s)  # (E, R)
        h_out = torch.mul(d2, self._neighbourhood_coefficient(sigma_out)).exp_()
        g.lerp_(g_star[:, None], h_out.view(E, R, 1))

    def learn_(self, theta: Tensor, u: Tensor, P: Tensor, *, eps, eps_out, sigma, sigma_out, validate: bool = True,
               out: tuple[Tensor, Tensor] | None = None) -> tuple[Tensor, Tensor]:  # fmt: skip
        """N trials with a linear plant, in place: the rule of :meth:`update_` applied trial
        after trial.

        Trial t: s = argmin_r ‖w_r − θ_t‖, τ = A_s u_t (13.4), the plant's response
        v = P_t τ (the arm at rest: P = J M⁻¹), then (13.5)–(13.7) with the parameters
        of trial t. The result equals calling :meth:`forward` and :meth:`update_` for
        t = 0 … N−1 (to rounding). On the CPU one compiled call runs all N trials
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
        if self.ensemble is not None:
            return self._learn_members(theta, u, P, eps=eps, eps_out=eps_out, sigma=sigma, sigma_out=sigma_out,
                                       validate=validate, out=out)  # fmt: skip
        n, k, m = self.in_features, self.velocity_features, self.out_features
        N = theta.shape[0] if isinstance(theta, Tensor) and theta.ndim == 2 else None
        for name, x, shape in (("theta", theta, (N, n)), ("u", u, (N, k)), ("P", P, (N, k, m))):
            if not isinstance(x, Tensor) or tuple(x.shape) != shape or N is None:
                got = tuple(x.shape) if isinstance(x, Tensor) else type(x).__name__
                want = "(N, " + ", ".join(map(str, shape[1:])) + ")" if N is None else str(shape)
                raise ValueError(f"{name} must have shape {want} (N trials of a single lattice); got {got}")
        if out is not None:
            v_out, s_out = out
            if not (isinstance(v_out, Tensor) and isinstance(s_out, Tensor)):
                raise ValueError("out must be (v, skipped) tensors")
            out = (v_out.unsqueeze(1), s_out.unsqueeze(1))
        v, skipped = self._learn_members(theta.unsqueeze(1), u.unsqueeze(1), P.unsqueeze(1), eps=eps,
                                         eps_out=eps_out, sigma=sigma, sigma_out=sigma_out, validate=validate,
                                         out=out)  # fmt: skip
        return v[:, 0], skipped[:, 0]

    # --------------------------------------------------------- initialization

    def _generators(self, generator) -> list:
        E = self._E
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

    @torch.no_grad()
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
        gens = self._generators(generator)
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
                    f"configurations; expected {matrix_shape} (out_features x "
                    f"velocity_features per site)"
                )
            w_k = w_k.to(self.device, self.dtype)
            A_k = A_k.to(self.device, self.dtype)
            eta = torch.rand(matrix_shape, generator=g, dtype=self.dtype, device=draw_device)
            eta = eta.to(self.device) * 2 - 1  # uniform in [−1, 1]
            norm = torch.linalg.matrix_norm(A_k)[:, None, None]  # (R, 1, 1) ‖A(w_r)‖_F
            A_k = A_k + alphas[k] * norm * eta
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
