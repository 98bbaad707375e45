"""Compiled CPU execution of the learning rule (numba).

The same rule as :mod:`torch_ballistic.rule`, one trial after another, as plain loops
compiled by numba (``torch_ballistic._kernels``): winner search, (13.4) τ = A_s u, a
linear plant v = P τ (for :meth:`~torch_ballistic.lattice.ExtendedKohonenMap.learn_`),
(13.5) and the neighbourhood updates (13.6)–(13.7), and the gravity rule. Three
differences of execution, none of the rule:

- **Separable neighbourhoods.** ‖r − s‖² is a sum over the lattice axes, so
  h_rs = exp(c ‖r − s‖²) = Π_a exp(c (r_a − s_a)²): one exp per lattice row and
  column (15 + 24 for the chapter's lattice) instead of one per site. Equal to
  the direct exp up to rounding (a few ulp).
- **Negligible weights skipped.** A site whose weight ε h_rs (or h′_rs) is below
  :data:`~torch_ballistic.rule.WEIGHT_FLOOR` = 1e−24 is not visited: its update would
  change w_r or A_r by less than 1e−24 · |target − value|, about 1e−8 of the rounding
  of a value of that size. Only the box of sites with non-zero axis factors is visited
  (with σ = 0.2 late in training: 5 × 5 of the 15 × 24 sites), and no weight is ever a
  subnormal number (which x86 processes about 100× slower).
- **Members in parallel.** Ensemble members are independent; with E > 1 they
  run in numba's threads, each member's trials in order, so results do not
  depend on the number of threads.

Arithmetic is float64 whatever the lattice's dtype (results are rounded to it
when stored). Each kernel first checks its inputs for non-finite values and
its parameters for their ranges and writes nothing unless all pass (it returns
a status; the caller raises the message).

Each lattice chooses its execution (``ExtendedKohonenMap(..., compiled=None | True |
False)``); :func:`available` says whether the kernels run here: numba imports, and
``TORCH_BALLISTIC_NO_COMPILE`` is not set to a true value. numba is imported on first
use. Kernels are cached on disk, in ``$NUMBA_CACHE_DIR`` where that is set, else in
``$XDG_CACHE_HOME/torch_ballistic/numba`` (``~/.cache/torch_ballistic/numba``), in a
folder named by a digest of the kernels' sources (a new version compiles afresh), so only
the first run on a machine compiles them (a few seconds).
"""

from __future__ import annotations

import hashlib
import importlib
import math
import os
import tempfile
import threading
import warnings

import numpy as np
import torch

from . import rule

__all__ = ["available", "cache_dir", "kernels", "loaded", "threads", "unavailable_reason", "use", "warm_up", "Lazy"]

_env: dict[str, bool] = {}


class Lazy:
    """A module of numba kernels, built on first use, once (under a lock): :meth:`get` gives it, or
    None where numba is missing or cannot compile here (a RuntimeWarning then says so, once, and
    what runs instead). ``build()`` imports and probes the module; ``what`` names it in the warning."""

    def __init__(self, build, what: str, instead: str) -> None:
        self._build, self._what, self._instead = build, what, instead
        self._lock = threading.Lock()
        self.module = None  # once built
        self.error: BaseException | None = None  # why it could not be built

    def get(self):
        if self.module is not None or self.error is not None:
            return self.module
        with self._lock:
            if self.module is None and self.error is None:
                try:
                    self.module = self._build()
                except ImportError as exc:  # numba absent
                    self.error = exc
                except Exception as exc:  # numba present but unable to compile here
                    self.error = exc
                    warnings.warn(f"torch_ballistic: {self._what} is unavailable ({type(exc).__name__}: {exc}); "
                                  f"{self._instead}", RuntimeWarning, stacklevel=3)  # fmt: skip
        return self.module

    def reason(self) -> str | None:
        """Why the module cannot run (switched off, numba missing, or failing here), or None."""
        if _env_off():
            return "TORCH_BALLISTIC_NO_COMPILE is set"
        self.get()
        return None if self.error is None else f"{type(self.error).__name__}: {self.error}"


def _env_off() -> bool:
    """Whether ``TORCH_BALLISTIC_NO_COMPILE`` switches the kernels off (read once)."""
    if "off" not in _env:
        value = os.environ.get("TORCH_BALLISTIC_NO_COMPILE", "").strip().lower()
        _env["off"] = value not in ("", "0", "false", "no", "off")
    return _env["off"]


def available() -> bool:
    """Whether the compiled kernels can run: numba imports (and compiles here), and
    ``TORCH_BALLISTIC_NO_COMPILE`` is not set to a true value."""
    if _env_off():
        return False
    return kernels() is not None


def use(compiled: bool | None) -> bool:
    """Whether a lattice with the choice ``compiled`` runs the kernels: None where they are
    :func:`available`, False never, True always (RuntimeError where they are not available)."""
    if compiled is None:
        return available()
    if compiled is True:
        if not available():
            raise RuntimeError(f"compiled=True, but the compiled kernels cannot run here: {unavailable_reason()}")
        return True
    if compiled is False:
        return False
    raise TypeError(f"compiled must be None, True or False; got {compiled!r}")


def kernels():
    """The namespace of compiled kernels, or None if numba is unavailable."""
    return _lazy.get()


def loaded():
    """The namespace of compiled kernels where it has been loaded already, else None (loads nothing)."""
    return None if _env_off() else _lazy.module


def unavailable_reason() -> str | None:
    """Why the compiled kernels cannot run (switched off, numba missing, or failing here), or None."""
    return _lazy.reason()


def cache_dir() -> str:
    """Where the kernels' machine code is cached: ``$NUMBA_CACHE_DIR`` if set, else
    ``$XDG_CACHE_HOME/torch_ballistic/numba``, else ``~/.cache/torch_ballistic/numba``."""
    user = os.environ.get("NUMBA_CACHE_DIR")
    if user:
        return user
    base = os.environ.get("XDG_CACHE_HOME") or os.path.join(os.path.expanduser("~"), ".cache")
    return os.path.join(base, "torch_ballistic", "numba")


def _writable(folder: str) -> bool:
    try:
        os.makedirs(folder, exist_ok=True)
        with tempfile.TemporaryFile(dir=folder):
            return True
    except OSError:
        return False


def _cache_folder() -> str:
    """:func:`cache_dir` where it is writable, else a fresh temporary folder."""
    folder = cache_dir()
    return folder if _writable(folder) else tempfile.mkdtemp(prefix="torch_ballistic-numba-")


def _sources_digest(here: str | None = None) -> str:
    """A digest of the kernels' sources and the rule's constants, the name of the folder their machine
    code is cached in: numba checks only a cached function's own file, so a kernel that calls
    (inlines) another module's kernel or reads the rule's constants would otherwise keep their old
    code after they changed. ``here``: the package folder (a copy's, in tests)."""
    here = here or os.path.dirname(os.path.abspath(__file__))
    digest = hashlib.sha1()
    for name in sorted(n for n in os.listdir(here) if n.endswith("kernels.py")) + ["rule.py"]:
        with open(os.path.join(here, name), "rb") as f:
            digest.update(name.encode() + b"\0" + f.read())
    return digest.hexdigest()[:16]


def _load(module: str = "_kernels"):
    """A kernels' module of this package, imported with numba's cache directory at :func:`cache_dir`
    (a fresh temporary folder where that is not writable: numba would fall back to the package folder)."""
    import numba.core.config as config  # imports numba (about 0.1 s)

    folder = os.path.join(_cache_folder(), _sources_digest())
    os.makedirs(folder, exist_ok=True)
    previous = config.CACHE_DIR
    config.CACHE_DIR = folder  # read when the kernels are decorated: never the package folder
    try:
        return importlib.import_module(f".{module}", __package__)  # machine code loaded or compiled on first use
    finally:
        config.CACHE_DIR = previous  # other numba code in the process keeps its own cache


def _build():
    K = _load()
    K.learn_serial(*_probe_args("float64"))  # compiles (or loads) now, so that a failure falls back
    K.schedule_values(np.ones(1), np.ones(1), 1, 0, np.empty((1, 1)))  # every stretch's schedules (schedules.py)
    return K


_lazy = Lazy(_build, "the compiled learning rule",
             "the torch operations run instead (slower, the same results to rounding)")  # fmt: skip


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
    if not available():
        return time.perf_counter() - t0
    K = kernels()
    args = _probe_args(dtype)
    if per_trial:
        import numpy as np

        w, A, theta, u, _, params, shape = args[:7]
        one = theta[0]  # (1, 3)
        s = np.zeros((1, 1), np.int64)
        K.forward(w, A, theta, u, s, True, np.zeros((1, 1, 3), one.dtype))
        K.update_scalars(w, A, one, one, one, one, 0.0, 0.0, 0.0, 0.0, shape, s, True, np.zeros(1, np.bool_), True)
        K.hold(w, w, theta, s, True, np.zeros((1, 1, 3), one.dtype))
        K.gravity(w, A, w.copy(), one, one, np.zeros((1, 2)), 1.0, shape, s, True, True)
        return time.perf_counter() - t0
    K.learn_serial(*args)
    if ensemble:
        K.learn_parallel(*args)
    return time.perf_counter() - t0


# ------------------------------------------------------------------ the lattice's calls
#
# numpy arrays in, numpy arrays out (None, or False, where a kernel refused its inputs, for the
# caller to say why). ``views``: :func:`buffer_views` of the lattice's buffers.

_KERNEL_DTYPES = ("float32", "float64")  # what the kernels take; lattices of other dtypes run on torch


def buffer_views(cache: dict, w, A, g, E: int, shape: tuple[int, ...]):
    """The kernels' numpy views of a lattice's buffers w, A, g: (w (E, R, n), A flattened to
    (E, R, m·k), g (E, R, m), the lattice shape padded to 3 axes), kept in ``cache`` while the
    buffers stay; None where the kernels cannot take them (not contiguous float32/float64 CPU
    tensors, or requiring grad; ``requires_grad_()`` on a buffer is seen at the next call)."""
    grad = w.requires_grad or A.requires_grad or g.requires_grad
    key = (w.data_ptr(), A.data_ptr(), g.data_ptr(), w.shape, A.shape, g.shape, grad)
    got = cache.get("_kernel_views")
    if got is None or got[0] is not w or got[1] is not A or got[2] is not g or got[3] != key:
        views = None
        ok = all(x.is_cpu and x.dtype is w.dtype and x.is_contiguous() and not x.requires_grad for x in (w, A, g))
        if ok and str(w.dtype).removeprefix("torch.") in _KERNEL_DTYPES and g.shape == (*w.shape[:-1], A.shape[-2]):
            R = math.prod(shape)
            shape3 = np.array([*([1] * (3 - len(shape))), *shape], dtype=np.int64)  # the last axis contiguous
            views = (w.numpy().reshape(E, R, -1), A.numpy().reshape(E, R, -1), g.numpy().reshape(E, R, -1), shape3)
        got = cache["_kernel_views"] = (w, A, g, key, views)
    return got[4]


def one_trial(x, dtype, E: int, f: int, single: bool):
    """A numpy (E|1, f) view of a one-trial-per-member input that the kernels take as it is (a
    C-contiguous CPU tensor of the lattice's dtype, of shape (E, f), (1, f) or (f,), only (f,)
    for a ``single`` lattice, not requiring grad), else None."""
    try:
        a = x.numpy()
    except (AttributeError, TypeError, RuntimeError):
        return None
    if a.dtype is not dtype or not a.flags.c_contiguous:
        return None
    if a.ndim == 2 and not single:
        return a if a.shape[1] == f and a.shape[0] in (E, 1) else None
    return a.reshape(1, f) if a.shape == (f,) else None


def to_numpy(x):
    """A C-contiguous numpy view (or copy) of a CPU tensor."""
    return x.detach().contiguous().numpy()


def _sites(s, E: int, B: int):
    """The kernels' (E, B) winners: the given sites s (a tensor, or the (E, B) int64 array of
    :func:`winners`), or an array to search into."""
    if s is None:
        return np.empty((E, B), dtype=np.int64), True
    return (s if isinstance(s, np.ndarray) else to_numpy(s.reshape(E, B))), False


def _param_table(params) -> object:
    """The kernels' (E|1, p) float64 array of parameters given as floats or (E|1, 1) tensors."""
    if all(type(p) is float for p in params):
        return np.array([params], dtype=np.float64)
    cols = [p if isinstance(p, torch.Tensor) else torch.tensor([[p]], dtype=torch.float64) for p in params]
    return torch.cat(torch.broadcast_tensors(*(c.detach().to("cpu", torch.float64) for c in cols)), dim=-1).numpy()


def winners(views, theta):
    """(E, B) winners of theta (E|1, B, n); None if θ is not finite."""
    out = np.empty((views[0].shape[0], theta.shape[1]), dtype=np.int64)
    return out if kernels().winners(views[0], theta, out) else None


def forward(views, theta, u, s, m: int):
    """(13.4) τ = A_s u, (E, B, m), for theta (E|1, B, n), u (E|1, B|1, k), winners s (E, B) or
    None; None if θ or u is not finite."""
    E, B = views[0].shape[0], theta.shape[1]
    sites, search = _sites(s, E, B)
    tau = np.empty((E, B, m), dtype=views[0].dtype)
    return tau if kernels().forward(views[0], views[1], theta, u, sites, search, tau) else None


def readout(views, theta, u, k, linear: bool, bandwidth: float, ridge: float, m: int):
    """τ = A(θ) u of the blend or linear readout over the k nearest sites (E, B, m), and the
    matrices A(θ) (E, B, m, k_vel), for theta (E|1, B, n), u (E|1, B|1, k_vel); k an int or one
    per member; None if θ or u is not finite."""
    E, B, f = views[0].shape[0], theta.shape[1], views[1].shape[2]
    tau = np.empty((E, B, m), dtype=views[0].dtype)
    mat = np.empty((E, B, f), dtype=views[0].dtype)
    Ks = np.array([k] if isinstance(k, int) else k, dtype=np.int64)
    ok = kernels().readout_forward(views[0], views[1], theta, u, Ks, bool(linear), float(bandwidth), float(ridge),
                                   tau, mat)  # fmt: skip
    return (tau, mat.reshape(E, B, m, f // m)) if ok else None


def hold(views, theta, s, m: int):
    """The winners' holding torques g_s, (E, B, m), for theta (E|1, B, n); None if θ is not finite."""
    E, B = views[0].shape[0], theta.shape[1]
    sites, search = _sites(s, E, B)
    out = np.empty((E, B, m), dtype=views[0].dtype)
    return out if kernels().hold(views[0], views[2], theta, sites, search, out) else None


def update(views, theta, u, tau, v, params, s, validate: bool):
    """(13.5)–(13.7) for one trial per member, (E|1, ·) inputs, parameters floats or (E|1, 1)
    tensors; the (E,) skip flags, or None where the kernel refused the inputs or parameters."""
    K, E = kernels(), views[0].shape[0]
    sites, search = _sites(s, E, 1)
    skipped = np.empty(E, dtype=np.bool_)
    if all(type(p) is float for p in params):
        status = K.update_scalars(views[0], views[1], theta, u, tau, v, *params, views[3], sites, search, skipped,
                                  validate)  # fmt: skip
    else:
        status = K.update(views[0], views[1], theta, u, tau, v, _param_table(params), views[3], sites, search,
                          skipped, validate)  # fmt: skip
    return skipped if status == rule.OK else None


def gravity(views, theta, drift, params, inv_hold: float, s, validate: bool) -> bool:
    """The gravity rule for one trial per member; False where the kernel refused the call."""
    sites, search = _sites(s, views[0].shape[0], 1)
    status = kernels().gravity(views[0], views[1], views[2], theta, drift, _param_table(params), inv_hold, views[3],
                               sites, search, validate)  # fmt: skip
    return status == rule.OK


def learn(views, theta, u, P, table, v_out, skipped_out, validate: bool) -> bool:
    """N trials with a linear plant, (N, E, ·) inputs, table (N, E|1, 4); False where the
    kernel refused the call. The members run in parallel threads where there are several."""
    K = kernels()
    kernel = K.learn_parallel if views[0].shape[0] > 1 and threads() > 1 else K.learn_serial
    return kernel(views[0], views[1], theta, u, P, table, views[3], v_out, skipped_out, validate) == rule.OK
