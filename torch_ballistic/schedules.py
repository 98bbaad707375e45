"""Learning-parameter schedules of Section 13.2.

Every parameter of the learner (ε, ε′, σ, σ′) follows the same law,

    x(t) = x_i (x_f / x_i)^(t / t_max),      t = 0 … t_max − 1,

so x(0) = x_i and x(t_max) = x_f. A schedule may hold one value per ensemble
member (tensors of shape (E,)), so that one lattice ensemble can run a whole
parameter sweep.
"""

from __future__ import annotations

import math
import numbers
from typing import Any

import numpy as np
import torch
from torch import Tensor

from . import compiled

__all__ = ["ExponentialSchedule", "trial_values", "COMPILED_STEPS"]

COMPILED_STEPS = 64
"""Stretches of at least this many trials take their values from the compiled kernels, where those
are loaded already (the same expression, the same bits; not where numba vectorizes with SVML,
whose ``pow`` may round otherwise); shorter ones, and any without the kernels, the python floats."""


def _is_real(x) -> bool:
    return isinstance(x, numbers.Real) and not isinstance(x, bool)


def _valid_pair(initial: Tensor, final: Tensor) -> Tensor:
    """Elementwise: both finite and positive, or both exactly zero."""
    finite = torch.isfinite(initial) & torch.isfinite(final)
    positive = (initial > 0) & (final > 0)
    zero = (initial == 0) & (final == 0)
    return finite & (positive | zero)


_RANGE = (
    "initial and final must both be finite and positive (x_i > 0, x_f > 0), "
    "or both exactly 0 (a parameter that stays 0, e.g. σ′ = 0 → 0)"
)


class ExponentialSchedule:
    """The schedule x(t) = x_i (x_f / x_i)^(t / t_max) of Section 13.2.

    Args:
        initial: x_i, a python number or a tensor of shape (E,) (one value per
            ensemble member).
        final: x_f, a python number or a tensor of shape (E,); broadcasts
            against ``initial``.
        t_max: the number of trials t_max, a positive int.

    Both values must be positive, or both exactly zero (then x(t) = 0 for all t,
    which is how the ``no-lateral`` preset switches off σ′). Tensors are held in
    float64.

    Example::

        eps = ExponentialSchedule(0.8, 0.02, 10_000)
        eps(0)            # 0.8
        eps.table()       # (10000,) float64, x(0) … x(t_max − 1)
        sig = ExponentialSchedule(torch.tensor([0.5, 1.0, 2.0]), 0.2, 10_000)
        sig(0)            # tensor([0.5, 1.0, 2.0])
        sig.table()       # (10000, 3)
    """

    def __init__(self, initial, final, t_max: int):
        if not isinstance(t_max, numbers.Integral) or isinstance(t_max, bool):
            raise TypeError(
                f"t_max must be a positive int (the number of trials); got {t_max!r} of type {type(t_max).__name__}"
            )
        if t_max <= 0:
            raise ValueError(f"t_max must be a positive int (t_max >= 1); got {t_max}")
        self.t_max = int(t_max)
        for name, x in (("initial", initial), ("final", final)):
            if not (_is_real(x) or isinstance(x, Tensor)):
                raise TypeError(f"{name} must be a python number or a tensor of shape (E,); got {type(x).__name__}")
        if _is_real(initial) and _is_real(final):
            initial, final = float(initial), float(final)
            ok = math.isfinite(initial) and math.isfinite(final)
            ok = ok and ((initial > 0 and final > 0) or (initial == 0 and final == 0))
            if not ok:
                raise ValueError(f"{_RANGE}; got initial={initial!r}, final={final!r}")
            self.initial, self.final = initial, final
            self._ratio = final / initial if initial != 0 else 1.0
            return
        device = initial.device if isinstance(initial, Tensor) else final.device
        pair = []
        for name, x in (("initial", initial), ("final", final)):
            if isinstance(x, Tensor) and (x.is_complex() or x.dtype == torch.bool):
                raise TypeError(f"{name} must be a real tensor; got dtype {x.dtype}")
            pair.append(torch.as_tensor(x, dtype=torch.float64, device=device))
        try:
            initial_t, final_t = torch.broadcast_tensors(*pair)
        except RuntimeError as err:
            raise ValueError(
                f"initial and final must broadcast to one shape (E,); got shapes "
                f"{tuple(pair[0].shape)} and {tuple(pair[1].shape)}"
            ) from err
        if initial_t.ndim > 1:
            raise ValueError(f"initial and final must be scalars or of shape (E,); got shape {tuple(initial_t.shape)}")
        bad = ~_valid_pair(initial_t, final_t)
        if bool(bad.any()):
            raise ValueError(
                f"{_RANGE}; got initial={initial_t.tolist()}, final={final_t.tolist()} "
                f"(invalid at member(s) {bad.reshape(-1).nonzero().reshape(-1).tolist()})"
            )
        self.initial, self.final = initial_t.clone(), final_t.clone()
        self._initial = initial_t.reshape(-1).tolist()
        self._ratio = [
            f / i if i != 0 else 1.0 for i, f in zip(self._initial, final_t.reshape(-1).tolist(), strict=True)
        ]

    @property
    def ensemble(self) -> int | None:
        """E for a per-member schedule, ``None`` for a scalar one."""
        if isinstance(self.initial, Tensor) and self.initial.ndim == 1:
            return self.initial.shape[0]
        return None

    def _values(self, t: int) -> list[float]:
        # Evaluated in python floats, so that ``table()[t]`` and ``self(t)`` agree
        # bit for bit whatever the tensor kernels would round differently.
        if isinstance(self._ratio, list):
            return [x * r ** (t / self.t_max) for x, r in zip(self._initial, self._ratio, strict=True)]
        return [self.initial * self._ratio ** (t / self.t_max)]

    def _shaped(self, values, shape: tuple[int, ...], device) -> Tensor:
        """Values (a list of floats, or a float64 array) as a tensor of shape (*shape, *member shape)."""
        member_shape = tuple(self.initial.shape) if isinstance(self.initial, Tensor) else ()
        out = torch.as_tensor(values, dtype=torch.float64)
        return out.reshape(*shape, *member_shape).to(device)

    def __call__(self, t):
        """x(t) = x_i (x_f / x_i)^(t / t_max).

        Args:
            t: the trial index, an int >= 0, or a tensor of shape (...) of them.

        Returns:
            a python float (scalar schedule, int t), a float64 tensor of shape (E,)
            (per-member schedule, int t), or of shape (...) / (..., E) for a tensor t.
        """
        if isinstance(t, Tensor):
            if t.is_complex() or t.dtype == torch.bool:
                raise TypeError(f"t must be a real tensor of trial indices; got dtype {t.dtype}")
            steps = t.reshape(-1).tolist()
            if any(not math.isfinite(x) or x < 0 for x in steps):
                raise ValueError(f"t must be finite and >= 0; got min(t) = {t.min().item()}")
            values = [x for step in steps for x in self._values(step)]
            device = self.initial.device if isinstance(self.initial, Tensor) else t.device
            return self._shaped(values, tuple(t.shape), device)
        if not isinstance(t, numbers.Integral) or isinstance(t, bool):
            raise TypeError(f"t must be an int or a tensor of trial indices; got {type(t).__name__}")
        if t < 0:
            raise ValueError(f"t must be >= 0; got {t}")
        values = self._values(int(t))
        if isinstance(self.initial, Tensor):
            return self._shaped(values, (), self.initial.device)
        return values[0]

    def table(self, steps: int | None = None, *, dtype=torch.float64, device=None) -> Tensor:
        """All values x(0) … x(steps − 1) at once, for a loop that precomputes them.

        ``table()[t]`` equals ``self(t)`` exactly.

        Args:
            steps: how many trials; ``t_max`` when omitted.
            dtype, device: of the returned tensor (default float64, on the device of
                the schedule's tensors, else CPU).

        Returns:
            (steps,) for a scalar schedule, (steps, E) for a per-member one.
        """
        if steps is None:
            steps = self.t_max
        if not isinstance(steps, numbers.Integral) or isinstance(steps, bool) or steps < 0:
            raise ValueError(f"steps must be an int >= 0; got {steps!r}")
        return self.values(0, int(steps), dtype=dtype, device=device)

    def values(self, start: int, stop: int, *, dtype=torch.float64, device=None) -> Tensor:
        """The values x(start) … x(stop − 1), for a loop that runs trials [start, stop)
        at once; ``values(start, stop)[i]`` equals ``self(start + i)`` exactly.

        Returns:
            (stop − start,) for a scalar schedule, (stop − start, E) for a per-member one.
        """
        for name, x in (("start", start), ("stop", stop)):
            if not isinstance(x, numbers.Integral) or isinstance(x, bool) or x < 0:
                raise ValueError(f"{name} must be an int >= 0; got {x!r}")
        if stop < start:
            raise ValueError(f"stop must be >= start; got start={start}, stop={stop}")
        steps, tm = range(int(start), int(stop)), self.t_max
        if device is None:
            device = self.initial.device if isinstance(self.initial, Tensor) else "cpu"
        K = compiled.loaded() if len(steps) >= COMPILED_STEPS else None
        if K is not None and not K.SVML:  # the same expression in a kernel (the same operations, the same bits: tested)
            per_member = isinstance(self._ratio, list)
            initial = np.array(self._initial if per_member else [self.initial], dtype=np.float64)
            ratio = np.array(self._ratio if per_member else [self._ratio], dtype=np.float64)
            out = np.empty((len(steps), initial.shape[0]))
            K.schedule_values(initial, ratio, tm, int(start), out)
            return self._shaped(out, (len(steps),), device).to(dtype)
        if isinstance(self._ratio, list):  # per member: (steps, E), the same python floats as _values
            pairs = list(zip(self._initial, self._ratio, strict=True))
            values = [x * r ** (t / tm) for t in steps for x, r in pairs]
        else:
            x, r = self.initial, self._ratio
            values = [x * r ** (t / tm) for t in steps]
        return self._shaped(values, (int(stop) - int(start),), device).to(dtype)

    def __repr__(self) -> str:
        def show(x):
            return repr(x) if not isinstance(x, Tensor) else str(x.tolist())

        return f"ExponentialSchedule(initial={show(self.initial)}, final={show(self.final)}, t_max={self.t_max})"


def trial_values(schedules: dict[str, Any], start: int, stop: int, dtype: torch.dtype) -> list[dict[str, Any]]:
    """The schedules for trials [start, stop), one dict per trial: python numbers where
    every member shares the value, else (E,) tensors."""
    columns = {}
    for name, sched in schedules.items():
        # rounded to the lattice's dtype either way, as tensor parameters are: members equal single runs
        x = sched.values(start, stop).reshape(stop - start, -1).to(dtype)  # (trials, 1 or E)
        if x.shape[1] == 1 or bool((x == x[:, :1]).all()):
            columns[name] = x[:, 0].double().tolist()
        else:
            columns[name] = list(x)
    return [dict(zip(columns, row, strict=True)) for row in zip(*columns.values(), strict=True)]
