"""Compiled CPU execution of the learning rule (numba).

The same rule as :meth:`ExtendedKohonenMap.update_`, one trial after another,
as plain loops compiled by numba: winner search, (13.4) τ = A_s u, a linear
plant v = P τ (for :meth:`~ExtendedKohonenMap.learn_`), (13.5) and the
neighbourhood updates (13.6)–(13.7). Three differences of execution, none of
the rule:

- **Separable neighbourhoods.** ‖r − s‖² is a sum over the lattice axes, so
  h_rs = exp(c ‖r − s‖²) = Π_a exp(c (r_a − s_a)²): one exp per lattice row and
  column (15 + 24 for the chapter's lattice) instead of one per site. Equal to
  the direct exp up to rounding (a few ulp).
- **Negligible weights skipped.** A site whose weight ε h_rs (or h′_rs) is below
  ``_WEIGHT_FLOOR`` = 1e−24 is not visited: its update would change w_r or A_r by
  less than 1e−24 · |target − value|, about 1e−8 of the rounding of a value of
  that size. Only the box of sites with non-zero axis factors is visited (with
  σ = 0.2 late in training: 5 × 5 of the 15 × 24 sites), and no weight is ever a
  subnormal number (which x86 processes about 100× slower).
- **Members in parallel.** Ensemble members are independent; with E > 1 they
  run in numba's threads, each member's trials in order, so results do not
  depend on the number of threads.

Arithmetic is float64 whatever the lattice's dtype (results are rounded to it
when stored). Each kernel first checks its inputs for non-finite values and
its parameters for their ranges and writes nothing unless all pass (it returns
a status; the caller raises the message).

numba is imported on first use: :func:`available` says whether the kernels run;
:func:`disabled` switches them off for a block of code.
Kernels are cached on disk (numba's ``cache=True``), so only the first run on a
machine compiles them (a few seconds).
"""

from __future__ import annotations

import contextlib
import math
import os
import threading
import warnings

__all__ = ["available", "disabled", "kernels", "threads", "unavailable_reason", "warm_up"]

# status codes of the kernels
OK = 0
BAD_INPUT = 1  # a non-finite value in θ, u, τ, v or P
BAD_PARAMETER = 2  # a parameter out of range (ε ∉ [0, 1], or ε′, σ, σ′ < 0, or non-finite)

_WEIGHT_FLOOR = 1e-24  # weights below this are taken as 0 (see the module docstring)
_AXIS_FLOOR = math.log(_WEIGHT_FLOOR)  # an axis factor below the floor makes every product below it

_state = {"off": 0, "env_off": None}
_lock = threading.Lock()
_kernels = None
_error: BaseException | None = None


def available() -> bool:
    """Whether the compiled kernels run on CPU tensors now: numba imports, and neither
    :func:`disabled` nor ``TORCH_BALLISTIC_NO_COMPILE=1`` in the environment switches
    them off."""
    if _state["env_off"] is None:
        _state["env_off"] = os.environ.get("TORCH_BALLISTIC_NO_COMPILE", "") not in ("", "0")
    if _state["env_off"] or _state["off"]:
        return False
    return _kernels is not None or kernels() is not None


@contextlib.contextmanager
def disabled():
    """Run the torch operations instead of the compiled kernels inside the block
    (for comparisons and benchmarks)::

        with torch_ballistic.compiled.disabled():
            lattice.update_(...)  # the torch execution of the rule
    """
    _state["off"] += 1
    try:
        yield
    finally:
        _state["off"] -= 1


def kernels():
    """The namespace of compiled kernels, or None if numba is unavailable."""
    global _kernels, _error
    if _kernels is not None or _error is not None:
        return _kernels
    with _lock:
        if _kernels is None and _error is None:
            try:
                _kernels = _build()
            except ImportError as exc:  # numba absent: the torch path runs
                _error = exc
            except Exception as exc:  # numba present but unable to compile here: the torch path runs
                _error = exc
                warnings.warn(
                    f"torch_ballistic: the compiled learning rule is unavailable ({type(exc).__name__}: {exc}); "
                    f"the torch operations run instead (slower, the same results to rounding)",
                    RuntimeWarning,
                    stacklevel=2,
                )
    return _kernels


def unavailable_reason() -> str | None:
    """Why the compiled kernels cannot run (numba missing, or failing here), or None."""
    kernels()
    return None if _error is None else f"{type(_error).__name__}: {_error}"


def _build():
    from . import _kernels  # imports numba (about 0.1 s); machine code is loaded or compiled on first use

    _kernels.learn_serial(*_probe_args("float64"))  # compiles (or loads) now, so that a failure falls back
    return _kernels


def _probe_args(dtype: str) -> tuple:
    """The smallest valid arguments of the multi-trial kernels (one site, one trial)."""
    import numpy as np

    dt = np.dtype(dtype)
    return (
        np.zeros((1, 1, 3), dt),  # w
        np.zeros((1, 1, 9), dt),  # A, flat
        np.zeros((1, 1, 3), dt),  # theta
        np.zeros((1, 1, 3), dt),  # u
        np.zeros((1, 1, 3, 3), dt),  # P
        np.zeros((1, 1, 4)),  # ε, ε′, σ, σ′
        np.ones(3, np.int64),  # lattice shape
        np.zeros((1, 1, 3), dt),  # v_out
        np.zeros((1, 1), np.bool_),  # skipped_out
        True,
    )


def threads() -> int:
    """numba's thread count (1 where numba is absent)."""
    if kernels() is None:
        return 1
    import numba

    return numba.get_num_threads()


def warm_up(dtype: str = "float64", ensemble: bool = False, per_trial: bool = False) -> float:
    """Load the multi-trial kernel for lattices of ``dtype`` (from numba's disk cache, or
    compile it on a machine's first run) before it is needed; returns the seconds taken.

    The first :meth:`~torch_ballistic.lattice.ExtendedKohonenMap.learn_` call would do
    the same; calling this first only moves the cost where it can be reported apart
    (``train.py`` does). ``ensemble``: the parallel kernel for E > 1 too; ``per_trial``:
    the one-trial kernels a run on a simulated plant calls (forward, update, holding
    torque, gravity rule) instead.
    """
    import time

    t0 = time.perf_counter()
    K = kernels()
    if K is None or not available():
        return time.perf_counter() - t0
    args = _probe_args(dtype)
    if per_trial:
        import numpy as np

        w, A, theta, u, _, params, shape = args[:7]
        one = theta[0]  # (1, 3)
        tau = np.zeros((1, 3), one.dtype)
        K.forward_one(w, A, one, one, tau)
        K.update_scalars(w, A, one, one, one, one, 0.0, 0.0, 0.0, 0.0, shape, np.zeros(1, np.bool_), True)
        K.hold_one(w, w, one, tau)
        K.update_gravity(w, A, w.copy(), one, one, np.zeros((1, 2)), 1.0, shape, True)
        return time.perf_counter() - t0
    K.learn_serial(*args)
    if ensemble:
        K.learn_parallel(*args)
    return time.perf_counter() - t0
