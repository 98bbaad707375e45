"""The lattice's inputs brought into one form, and the torch execution of its methods
(:class:`torch_ballistic.lattice.ExtendedKohonenMap`; docs/science.md §10).

Functions of the lattice ``lat`` and its buffers; the lattice calls them and so does
:mod:`torch_ballistic.readout`.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import torch
from torch import Tensor

from . import compiled as _compiled
from . import rule
from ._checks import PARAMS, check_values, is_real, schedule_values

# ------------------------------------------------------- input normalisation
#
# A single lattice takes plain batch-first inputs (..., features), an ensemble a member axis
# just before the features; each public method brings its inputs into the member-first form
# (E|1, ..., features) of the rule's functions once, with these.


def _cast(lat, x, name: str) -> Tensor:
    """x as a tensor of the lattice's dtype and device; TypeError unless x is floating."""
    if not isinstance(x, Tensor):
        raise TypeError(f"{name} must be a torch.Tensor; got {type(x).__name__}")
    w = lat._buffers["w"]
    if x.dtype is not w.dtype or x.device != w.device:
        if not x.is_floating_point():
            raise TypeError(
                f"{name} must be a floating tensor (it is cast to the lattice's {w.dtype}); got dtype {x.dtype}"
            )
        x = x.to(device=w.device, dtype=w.dtype)
    return x


def _batch(lat, x, name: str, features: int, meaning: str) -> Tensor:
    """A batch of inputs as member-first (E|1, *batch, features), cast."""
    x = _cast(lat, x, name)
    if x.ndim == 0 or x.shape[-1] != features:
        got = x.shape[-1] if x.ndim else 0
        want = f"(..., {features})" if lat.ensemble is None else f"(..., {lat._E}, {features}) or ({features},)"
        raise ValueError(
            f"{name} must have shape {want} ({features} {meaning} components); got shape {tuple(x.shape)} "
            f"(meaning {got} components)"
        )
    if lat.ensemble is None or x.ndim == 1:
        return x.unsqueeze(0)
    if x.shape[-2] not in (1, lat._E):
        raise ValueError(
            f"{name} must have shape (..., {lat._E}, {features}): a member axis of size {lat._E} (or 1, for "
            f"every member) just before the {features} {meaning} components; got shape {tuple(x.shape)}"
        )
    return x.movedim(-2, 0)


def _public(lat, y: Tensor, sites: bool = False) -> Tensor:
    """A member-first result (E, *batch, f), or (E, *batch) ``sites``, in the public form."""
    if lat.ensemble is None:
        return y[0]
    return y.movedim(0, -1 if sites else -2) if y.ndim > (1 if sites else 2) else y


def _one(lat, x, name: str, features: int, meaning: str) -> Tensor:
    """One trial per member as (E|1, features), cast: (features,) for a single lattice;
    (E, features), (1, features) or (features,) for an ensemble."""
    if lat.ensemble is None and isinstance(x, Tensor) and tuple(x.shape) != (features,):
        raise ValueError(
            f"{name} must have shape ({features},) (one trial of a single lattice); got shape {tuple(x.shape)}"
        )
    x = _cast(lat, x, name).detach()
    shape, E = x.shape, lat._E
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


def _param(lat, x, name: str, upper: float | None):
    """A python float, or a column tensor of shape (E, 1) or (1, 1) in the lattice's dtype."""
    if is_real(x):
        x = float(x)
        if not (0 <= x < math.inf and (upper is None or x <= upper)):  # comparisons only: traceable
            valid = f"[0, {upper:g}]" if upper is not None else "[0, inf)"
            raise ValueError(f"{name} must be a finite number in {valid}; got {x!r}")
        return x
    if not isinstance(x, Tensor):
        raise TypeError(f"{name} must be a python number or a tensor of shape ({lat._E},); got {type(x).__name__}")
    if lat.ensemble is None and x.numel() != 1:
        raise ValueError(f"{name} of a single lattice must be a number; got a tensor of shape {tuple(x.shape)}")
    if not x.is_floating_point():
        raise TypeError(f"{name} must be a floating tensor; got dtype {x.dtype}")
    if x.ndim > 1 or (x.ndim == 1 and x.shape[0] not in (1, lat._E)):
        raise ValueError(
            f"{name} must be a python number or a tensor of shape ({lat._E},) "
            f"(one value per member) or (); got shape {tuple(x.shape)}"
        )
    return _cast(lat, x, name).reshape(-1, 1)


_is_compiling = getattr(torch.compiler, "is_compiling", None) or (lambda: False)
_interpreter = getattr(torch._C._functorch, "peek_interpreter_stack", None) or (lambda: None)


def _tracing() -> bool:
    """Whether torch.compile (or torch.export) traces this call or a torch.func transform (vmap,
    grad, jacrev, functionalize, …) runs it. Then the torch execution runs (the kernels need the
    tensors' storage) and the value checks that need a host sync are skipped; shapes and dtypes
    are still checked."""
    return _is_compiling() or _interpreter() is not None


def _values(arrays: dict, params: dict) -> None:
    """``check_values`` of the torch execution, skipped while ``_tracing()``."""
    if not _tracing():
        check_values(arrays, params)


def _winner(lat, winner, batch: tuple[int, ...]) -> Tensor | None:
    """A given ``winner=`` (as :meth:`winner` returns it) as member-first (E, *batch) sites, or None."""
    if winner is None:
        return None
    expected = batch if lat.ensemble is None else (*batch, lat._E)
    if not isinstance(winner, Tensor) or winner.dtype != torch.int64 or tuple(winner.shape) != expected:
        got = f"{winner.dtype} of shape {tuple(winner.shape)}" if isinstance(winner, Tensor) else type(winner)
        raise ValueError(f"winner must be int64 sites of shape {expected} (as winner() returns); got {got}")
    if not _tracing() and bool(((winner < 0) | (winner >= lat.n_sites)).any()):
        raise ValueError(f"winner must hold sites in [0, {lat.n_sites}); got {winner.tolist()}")
    s = winner.to(lat.device)
    return s[None] if lat.ensemble is None else s.movedim(-1, 0)


def _at(lat, x: Tensor, s: Tensor) -> Tensor:
    """x[e, s[e, ...]] for a buffer with a member axis x (E, R, ...) and sites s (E, *batch)."""
    return x[torch.arange(lat._E, device=s.device).reshape(-1, *([1] * (s.ndim - 1))), s]


def _public_matrix(lat, y: Tensor) -> Tensor:
    """Member-first matrices (E, *batch, m, k) in the public form (..., [E,] m, k)."""
    if lat.ensemble is None:
        return y[0]
    return y.movedim(0, -3) if y.ndim > 3 else y


def _flat(x: Tensor) -> Tensor:
    """(E|1, *batch, f) as (E|1, B, f)."""
    return x.reshape(x.shape[0], -1, x.shape[-1])


def _trials(lat, theta, u, P, params: dict, out) -> tuple:
    """learn_'s inputs: (θ, u, P) as (N, E, ·) tensors, the (N, E|1, 4) float64 table of ε, ε′,
    σ, σ′, and the (v, skipped) tensors to write into, of the public shapes."""
    E, n, m, k = lat._E, lat.in_features, lat.out_features, lat.velocity_features
    single = lat.ensemble is None
    N = theta.shape[0] if isinstance(theta, Tensor) and theta.ndim == (2 if single else 3) else None
    lead = (N,) if single else (N, E)
    arrays = {}
    for name, x, rest, meaning in (("theta", theta, (n,), f"{n} joint components"),
                                   ("u", u, (k,), f"{k} velocity components"),
                                   ("P", P, (k, m), f"{k} x {m}: velocity per torque")):  # fmt: skip
        if not isinstance(x, Tensor) or tuple(x.shape) != (*lead, *rest) or N is None:
            got = tuple(x.shape) if isinstance(x, Tensor) else type(x).__name__
            want = str((*lead, *rest)) if N is not None else f"(N, {'' if single else 'E, '}{str(rest)[1:-1]})"
            what = "N trials of a single lattice" if single else f"N trials, E = {E} members"
            raise ValueError(f"{name} must have shape {want.replace(',)', ')')} ({what}, {meaning}); got {got}")
        arrays[name] = _cast(lat, x, name).unsqueeze(1) if single else _cast(lat, x, name)
    table = torch.stack(torch.broadcast_tensors(*(schedule_values(params[name], name, upper, N, E)
                                                  for name, upper in PARAMS)), dim=-1).contiguous()  # fmt: skip
    if out is None:
        out = (torch.empty(*lead, k, dtype=lat.dtype, device=lat.device),
               torch.empty(*lead, dtype=torch.bool, device=lat.device))  # fmt: skip
    v_out, skipped_out = out if isinstance(out, Sequence) and len(out) == 2 else (None, None)
    if not (isinstance(v_out, Tensor) and isinstance(skipped_out, Tensor) and tuple(v_out.shape) == (*lead, k)
            and tuple(skipped_out.shape) == lead and v_out.dtype == lat.dtype
            and skipped_out.dtype == torch.bool and v_out.device == skipped_out.device == lat.device):  # fmt: skip
        raise ValueError(
            f"out must be (v, skipped) tensors of shapes {(*lead, k)} {lat.dtype} and {lead} bool on {lat.device}"
        )
    return arrays, table, v_out, skipped_out


def _ready(lat, views, *inputs) -> list | None:
    """numpy views of one-trial inputs that are in the kernels' form already (CPU tensors of
    the lattice's dtype, C-contiguous, of shape (E|1, f) or (f,)), or None: then the method
    brings its inputs into that form (a per-trial loop thus pays for no copies)."""
    arrays, dtype, single = [], views[0].dtype, lat.ensemble is None
    for x, f in inputs:
        a = _compiled.one_trial(x, dtype, lat._E, f, single)
        if a is None:
            return None
        arrays.append(a)
    return arrays


def _torque(lat, th: Tensor, uu: Tensor, s: Tensor | None) -> Tensor:
    """(13.4) τ = A_s u by torch operations for member-first θ (E|1, *batch, n) and u (E|1,
    *batch_u, k) whose batch shapes broadcast, the winners s (E, *batch) or None; public form."""
    batch, batch_u = tuple(th.shape[1:-1]), tuple(uu.shape[1:-1])
    _values({"theta": th, "u": uu}, {})
    A_s = _at(lat, lat._AE, _search(lat, th) if s is None else s)  # (E, *batch, out, vel)
    if len(batch_u) > len(batch):  # align the batch axes of A_s and u (after the member axis)
        A_s = A_s.reshape(A_s.shape[0], *([1] * (len(batch_u) - len(batch))), *A_s.shape[1:])
    elif len(batch) > len(batch_u):
        uu = uu.reshape(uu.shape[0], *([1] * (len(batch) - len(batch_u))), *uu.shape[1:])
    return _public(lat, rule.torque(A_s, uu))


def _step(lat, arrays: dict, params: dict, s: Tensor | None, validate: bool, inv_hold: float | None = None,
          base: Tensor | None = None):  # fmt: skip
    """update_ (``inv_hold`` None: ``rule.rule_``, returns the (E,) skip flags) or update_gravity_
    (``rule.gravity_``, ``inv_hold`` = 1 / T_h) by torch operations, in place, one trial per member."""
    if validate:
        _values(arrays, params)
    p = [x for x, _ in params.values()]
    with torch.no_grad():
        s = _search(lat, arrays["theta"][:, None, :]).view(lat._E) if s is None else s
        if inv_hold is not None:
            return rule.gravity_(lat._gE, lat._AE, s, _d2(lat, s), arrays["drift"], *p, inv_hold)
        th, _, ta, vv = arrays.values()
        return rule.rule_(lat._wE, lat._AE, s, _d2(lat, s), th, ta, vv, *p, base=base)


def _d2(lat, s: Tensor) -> Tensor:
    """(*s.shape, R) squared lattice distances ‖r − s‖² to the sites s."""
    return rule.grid_distances2(lat.grid, s, lat.dtype, lat.grid_dist2)


def _search(lat, theta: Tensor) -> Tensor:
    """(E, *batch) winners of member-first theta (E|1, *batch, n), by torch operations."""
    with torch.no_grad():
        s = rule.winner(lat._wE, theta.reshape(theta.shape[0], -1, lat.in_features))
    return s.reshape(lat._E, *theta.shape[1:-1])


def _base(lat, matrix, validate: bool) -> Tensor:
    """update_'s ``matrix=`` (the matrix A* starts from) as (E, m, k), checked."""
    m, k = lat.out_features, lat.velocity_features
    want = (m, k) if lat.ensemble is None else (lat._E, m, k)
    if not isinstance(matrix, Tensor) or tuple(matrix.shape) != want:
        got = tuple(matrix.shape) if isinstance(matrix, Tensor) else type(matrix).__name__
        raise ValueError(f"matrix must have shape {want} (the A* of (13.5) starts from it); got {got}")
    matrix = _cast(lat, matrix, "matrix").detach().reshape(lat._E, m, k)
    if validate:
        _values({"matrix": matrix}, {})
    return matrix
