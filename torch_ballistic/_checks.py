"""Argument checks of the lattice and its shape and device (one check of each in this package).

Each check raises a ValueError or TypeError that names the argument and says what it must be.
"""

from __future__ import annotations

import math
import numbers
from collections.abc import Sequence

import torch
from torch import Tensor

PARAMS = (("eps", 1.0), ("eps_out", None), ("sigma", None), ("sigma_out", None))
"""The rule's parameters ε, ε′, σ, σ′ and their upper bounds (all ≥ 0)."""


def is_real(x) -> bool:
    """Whether x is a python (or numpy) real number, not a bool."""
    return isinstance(x, numbers.Real) and not isinstance(x, bool)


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


def broadcasts(a: tuple[int, ...], b: tuple[int, ...]) -> bool:
    """Whether two batch shapes broadcast (numpy's rules: aligned at the end, each pair equal or one 1)."""
    return all(x == y or x == 1 or y == 1 for x, y in zip(reversed(a), reversed(b), strict=False))


def check_values(arrays: dict[str, Tensor], params: dict[str, tuple], failed: bool = False) -> None:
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


def schedule_values(x, name: str, upper: float | None, N: int, E: int) -> Tensor:
    """A learn_ parameter as a float64 (N, E|1) tensor; python numbers checked here."""
    per = f"a python number or a tensor of shape ({N},) (per trial), ({N}, {E}) (per trial and member) or (1, {E})"
    if is_real(x):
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


def learn_checks(arrays: dict[str, Tensor], table: Tensor, failed: bool = False) -> None:
    """learn_'s value checks; raises naming the argument (``failed``: a kernel refused the call)."""
    check_values(arrays, {})
    for j, (name, upper) in enumerate(PARAMS):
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


def generators(generator, E: int) -> list:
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


def alphas(alpha, E: int) -> list[float]:
    """The initial spread α ≥ 0 of (13.8) per member: from a python number or a tensor of shape (E,)."""
    if is_real(alpha):
        if not (math.isfinite(alpha) and alpha >= 0):
            raise ValueError(f"alpha must be a finite number >= 0; got {alpha!r}")
        return [float(alpha)] * E
    if not (isinstance(alpha, Tensor) and alpha.shape in ((E,), (1,), ())):
        raise TypeError(
            f"alpha must be a python number or a tensor of shape ({E},); got "
            f"{type(alpha).__name__}{tuple(alpha.shape) if isinstance(alpha, Tensor) else ''}"
        )
    values = torch.broadcast_to(alpha.detach().to("cpu", torch.float64), (E,)).tolist()
    if not all(math.isfinite(a) and a >= 0 for a in values):
        raise ValueError(f"alpha must be finite and >= 0; got {values}")
    return values
