"""Compiled physics of a serial chain (numba): frames, J, M, P = J M⁻¹ and A(θ), batched on the CPU.

The quantities the impulse plant needs at B joint configurations θ, computed straight from
the arm's :class:`~torch_ballistic.chain.Chain` by plain loops compiled by numba
(``torch_ballistic._physics_kernels``), one fused pass per configuration: forward kinematics
of every frame, the tip Jacobian J (3 × n), the mass matrix M (n × n) (the formula of
:func:`~torch_ballistic.dynamics.mass_matrix_from_frames`), a Cholesky factorization of M and
P = J M⁻¹, and the impulse matrix A (M J⁻¹ for n = 3, Jᵀ (J M⁻¹ Jᵀ)⁻¹ for n > 3, as
:meth:`Arm.impulse_matrix <torch_ballistic.arm.Arm.impulse_matrix>`).

- :func:`chain_arrays`: the chain's data as plain float64 numpy arrays (:class:`ChainArrays`),
  once per chain (kept while the chain lives).
- :func:`frames`, :func:`jacobian_and_mass`, :func:`pulse_matrix`, :func:`impulse_matrix`:
  the same results as :meth:`Arm.frames <torch_ballistic.arm.Arm.frames>`,
  :meth:`~torch_ballistic.arm.Arm.jacobian` and :meth:`~torch_ballistic.arm.Arm.mass_matrix`,
  :meth:`~torch_ballistic.arm.Arm.pulse_matrix`, :meth:`~torch_ballistic.arm.Arm.impulse_matrix`
  to rounding (not bit for bit: the solves differ), for ``theta (..., n)`` float64 or float32
  CPU tensors (float32 is computed in float64 and rounded once at the end). Not differentiable.
  Batches of :data:`PARALLEL_MIN_BATCH` or more configurations are split over Python threads
  (as many as ``torch.get_num_threads()``; the kernels release the GIL), with the same
  arithmetic: the same results.
- :func:`available`: whether the kernels run here: numba imports and compiles, and
  ``TORCH_BALLISTIC_NO_COMPILE`` (the switch of :mod:`torch_ballistic.compiled`) is not set to
  a true value. The kernels are cached on disk where :func:`torch_ballistic.compiled.cache_dir`
  says (only a machine's first run compiles them, a few seconds).

The chain's numbers are taken in float64 from its tensors (the masses from its exact
:class:`~torch_ballistic.chain.Body` values): exact for a float64 chain; a float32 chain's
joint origins and axes are its float32-rounded ones (build the chain in float64 for the
exact ones, e.g. ``Chain.from_urdf(urdf, end_link)``).

>>> import torch_ballistic as tb
>>> from torch_ballistic import fastphysics
>>> arm = tb.Arm.default()
>>> theta = arm.inverse_kinematics(tb.Table().sample(4))
>>> P = fastphysics.pulse_matrix(arm.chain, theta)  # (4, 3, 3), arm.pulse_matrix(theta) to ~1e-15
"""

from __future__ import annotations

import contextlib
import os
import threading
import weakref
from collections.abc import Iterator
from concurrent.futures import ThreadPoolExecutor
from typing import NamedTuple

import numpy as np
import torch

from . import compiled
from .chain import Chain

__all__ = [
    "ChainArrays",
    "PARALLEL_MIN_BATCH",
    "applies",
    "arm_frames",
    "arm_impulse_matrix",
    "arm_pulse_matrix",
    "available",
    "chain_arrays",
    "frames",
    "impulse_matrix",
    "jacobian_and_mass",
    "pulse_matrix",
    "serial",
    "unavailable_reason",
    "warm_up",
]

PARALLEL_MIN_BATCH = 1024
"""Batches of at least this many configurations are split over threads (torch's intra-op thread count,
where there are several); smaller ones run in the calling thread."""

_CHUNK_MIN = 256  # configurations per thread, at the least


class ChainArrays(NamedTuple):
    """A chain's data as C-contiguous numpy arrays (float64, int64 indices, bool flags), the kernels' input.

    F frames, n movable joints, L bodies, as in :class:`~torch_ballistic.chain.Chain`.

    Attributes:
        origin_rot: (F, 3, 3) rotation of each joint origin (frame k−1 to k at joint value 0).
        origin_pos: (F, 3) its translation [m].
        frame_dof: (F,) the movable joint of each frame, −1 for a fixed joint (and the root).
        revolute: (n,) True for a revolute joint, False for a prismatic one.
        axes: (n, 3) unit joint axes in the frames they move.
        dof_frames: (n,) the frame each joint moves, increasing.
        body_frame: (L,) the frame of each body.
        body_mass: (L,) masses [kg].
        body_com: (L, 3) centres of mass in their frames [m].
        body_inertia: (L, 3, 3) inertia tensors about the centre of mass, frame axes [kg·m²].
        body_rotational: (L,) whether the inertia tensor is nonzero.
    """

    origin_rot: np.ndarray
    origin_pos: np.ndarray
    frame_dof: np.ndarray
    revolute: np.ndarray
    axes: np.ndarray
    dof_frames: np.ndarray
    body_frame: np.ndarray
    body_mass: np.ndarray
    body_com: np.ndarray
    body_inertia: np.ndarray
    body_rotational: np.ndarray

    @property
    def n_frames(self) -> int:
        """F, the number of frames."""
        return int(self.origin_rot.shape[0])

    @property
    def n_joints(self) -> int:
        """n, the number of movable joints."""
        return int(self.axes.shape[0])


_arrays_of: weakref.WeakKeyDictionary = weakref.WeakKeyDictionary()


def chain_arrays(chain: Chain) -> ChainArrays:
    """The kernels' arrays of ``chain`` (also of an :class:`~torch_ballistic.arm.Arm`: its chain),
    computed once per chain and kept while it lives."""
    chain = getattr(chain, "chain", chain)  # an Arm
    if not isinstance(chain, Chain):
        raise TypeError(f"chain must be a torch_ballistic Chain (or an Arm), got {type(chain).__name__}")
    got = _arrays_of.get(chain)
    if got is None:
        got = _arrays_of[chain] = _build_arrays(chain)
    return got


def _build_arrays(chain: Chain) -> ChainArrays:
    def f64(t: torch.Tensor) -> np.ndarray:
        return np.ascontiguousarray(t.detach().to("cpu", torch.float64).numpy())

    T = f64(chain.joint_origins)
    bodies = chain.bodies
    arrays = ChainArrays(
        origin_rot=np.ascontiguousarray(T[:, :3, :3]),
        origin_pos=np.ascontiguousarray(T[:, :3, 3]),
        frame_dof=np.array(chain.frame_dof, dtype=np.int64),
        revolute=np.array(chain.revolute, dtype=np.bool_),
        axes=f64(chain.axes),
        dof_frames=np.array(chain.dof_frames, dtype=np.int64),
        body_frame=np.array([b.frame for b in bodies], dtype=np.int64),
        body_mass=np.array([b.mass for b in bodies], dtype=np.float64),
        body_com=np.array([b.com for b in bodies], dtype=np.float64).reshape(len(bodies), 3),
        body_inertia=np.array([b.inertia for b in bodies], dtype=np.float64).reshape(len(bodies), 3, 3),
        body_rotational=np.array([bool(np.any(np.asarray(b.inertia))) for b in bodies], dtype=np.bool_),
    )
    _check_arrays(arrays)
    for a in arrays:
        a.flags.writeable = False
    return arrays


def _check_arrays(ca: ChainArrays) -> None:
    """ValueError unless ``ca`` has the shapes, dtypes and index ranges the kernels rely on (they
    check no bounds)."""
    if not isinstance(ca, ChainArrays):
        raise TypeError(f"chain must be a Chain, an Arm or ChainArrays, got {type(ca).__name__}")
    F, n, L = ca.origin_rot.shape[0], ca.axes.shape[0], ca.body_frame.shape[0]
    expected = {
        "origin_rot": ((F, 3, 3), np.float64),
        "origin_pos": ((F, 3), np.float64),
        "frame_dof": ((F,), np.int64),
        "revolute": ((n,), np.bool_),
        "axes": ((n, 3), np.float64),
        "dof_frames": ((n,), np.int64),
        "body_frame": ((L,), np.int64),
        "body_mass": ((L,), np.float64),
        "body_com": ((L, 3), np.float64),
        "body_inertia": ((L, 3, 3), np.float64),
        "body_rotational": ((L,), np.bool_),
    }
    for name, (shape, dtype) in expected.items():
        a = getattr(ca, name)
        if not isinstance(a, np.ndarray) or a.shape != shape or a.dtype != dtype or not a.flags.c_contiguous:
            got = f"{type(a).__name__} {getattr(a, 'shape', '')} {getattr(a, 'dtype', '')}"
            raise ValueError(f"ChainArrays.{name} must be a C-contiguous {np.dtype(dtype)} array of shape {shape} "
                             f"(F={F} frames, n={n} joints, L={L} bodies), got {got}")  # fmt: skip
    dof = ca.dof_frames.tolist()
    if F < 2 or n < 1 or dof != sorted(set(dof)) or not all(0 < k < F for k in dof):
        raise ValueError(f"ChainArrays.dof_frames must increase within 1 … {F - 1} (n >= 1), got {dof}")
    frame_dof = [-1] * F
    for j, k in enumerate(dof):
        frame_dof[k] = j
    if ca.frame_dof.tolist() != frame_dof:
        raise ValueError(f"ChainArrays.frame_dof must be {frame_dof} for dof_frames {dof}, got {ca.frame_dof.tolist()}")
    if L < 1 or not all(0 <= k < F for k in ca.body_frame.tolist()):
        raise ValueError(f"ChainArrays.body_frame must lie within 0 … {F - 1} (L >= 1), got {ca.body_frame.tolist()}")


_checked: dict[int, ChainArrays] = {}  # ChainArrays given as such, by id, once checked (kept alive here)


def _arrays(chain) -> ChainArrays:
    if isinstance(chain, ChainArrays):
        if _checked.get(id(chain)) is not chain:
            _check_arrays(chain)
            if len(_checked) >= 64:
                _checked.clear()
            _checked[id(chain)] = chain
        return chain
    got = _arrays_of.get(chain) if isinstance(chain, Chain) else None
    return got if got is not None else chain_arrays(chain)


# ------------------------------------------------------------------ loading the kernels


def _probe(K) -> None:
    """Compile (or load) the serial kernels now, on the smallest chain, so that a failure falls back."""
    ca = chain_arrays(_tiny_chain())
    theta = np.zeros((1, 1))
    out = np.empty((1, 3, 1)), np.empty((1, 1, 1)), np.empty((1, 3, 1)), np.empty((0, 1, 3))
    status = np.empty(1, dtype=np.int8)
    K.physics_range(theta, 0, 1, *ca, K.WANT_J | K.WANT_M | K.WANT_P, *out, status)
    K.frames_range(theta, 0, 1, *ca[:5], np.empty((3, 1, 3, 3)), np.empty((3, 1, 3)), status)
    if status[0] != K.OK or abs(out[2][0, 1, 0] - 1.0) > 1e-12:  # a unit point mass 1 m out: P = (0, 1, 0)
        raise RuntimeError(f"the compiled physics failed its probe (status {status[0]}, P {out[2].ravel()})")


def _build():
    K = compiled._load("_physics_kernels")  # with the cache folder of torch_ballistic.compiled: never the package's
    _probe(K)
    return K


_lazy = compiled.Lazy(_build, "the compiled physics", "use the arm's torch methods instead")


def kernels():
    """The module of compiled kernels, or None where numba is unavailable (or fails to compile here)."""
    return _lazy.get()


def available() -> bool:
    """Whether the compiled physics can run: numba imports (and compiles here), and
    ``TORCH_BALLISTIC_NO_COMPILE`` is not set to a true value."""
    if compiled._env_off():
        return False
    return kernels() is not None


def unavailable_reason() -> str | None:
    """Why the compiled physics cannot run (switched off, numba missing, or failing here), or None."""
    return _lazy.reason()


def _need():
    """The kernels' module; RuntimeError where they cannot run."""
    if _lazy.module is not None and not compiled._env_off():
        return _lazy.module
    if not available():
        raise RuntimeError(f"the compiled physics cannot run here: {unavailable_reason()}")
    return _lazy.module


_local = threading.local()  # serial: this thread's calls run in it alone (serial())


@contextlib.contextmanager
def serial() -> Iterator[None]:
    """Within it, this thread's calls run every batch in this thread alone (no helper threads):
    the same numbers (each configuration's row is computed the same way whatever the split)."""
    before = getattr(_local, "serial", False)
    _local.serial = True
    try:
        yield
    finally:
        _local.serial = before


def _follow_threads() -> None:
    """In a helper thread, before its torch work: torch's own set-up of this thread's threading
    (``torch.get_num_threads()`` runs it once per thread: the thread's OpenMP and MKL settings from
    the process's count; nothing of the process changes). Without it, torch's vectorized functions
    (acos, sin, cos) in a helper thread ran up to ten times slower beside a run of one torch thread
    that kept the other core busy: our measurement."""
    torch.get_num_threads()


def _threads() -> int:
    """The threads a large batch is split over: torch's intra-op thread count (``torch.get_num_threads()``,
    the threads the torch path would use), 1 within :func:`serial`. Not numba's: asking numba starts its
    threading layer, which sets the OpenMP thread count that torch shares."""
    return 1 if getattr(_local, "serial", False) else torch.get_num_threads()


_pools: dict[str, tuple[int, ThreadPoolExecutor]] = {}  # name -> (process id, pool)
_pool_lock = threading.Lock()


def cores() -> int:
    """The CPUs this process may run on (its affinity where the system tells it, else the count)."""
    return len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else (os.cpu_count() or 1)


def _lazy_pool(name: str, workers: int) -> ThreadPoolExecutor:
    """The package's pool of helper threads ``name``, made on first use (again in a forked child, whose
    copy has no threads); it starts threads as tasks come, up to ``workers``."""
    with _pool_lock:
        held = _pools.get(name)
        if held is None or held[0] != os.getpid():
            pool = ThreadPoolExecutor(workers, thread_name_prefix=f"torch_ballistic-{name}")
            held = _pools[name] = (os.getpid(), pool)
        return held[1]


def _executor() -> ThreadPoolExecutor:
    """The physics' helper threads: up to one fewer than the CPUs."""
    return _lazy_pool("physics", max(1, (os.cpu_count() or 2) - 1))


def _split(kernel, th: np.ndarray, *args) -> int:
    """``kernel(th, lo, hi, *args)`` over the whole batch, in parts run in threads where the batch is
    large (the kernels release the GIL and write disjoint rows); the number of failed configurations."""
    B = th.shape[0]
    threads = _threads() if B >= PARALLEL_MIN_BATCH else 1
    parts = min(threads, B // _CHUNK_MIN)
    if parts < 2:
        return kernel(th, 0, B, *args)
    bounds = [B * i // parts for i in range(parts + 1)]
    pool = _executor()
    futures = [pool.submit(kernel, th, lo, hi, *args) for lo, hi in zip(bounds[1:-1], bounds[2:], strict=True)]
    failed = kernel(th, 0, bounds[1], *args)  # the first part in this thread
    return failed + sum(f.result() for f in futures)


def warm_up() -> float:
    """Load the kernels now (from numba's disk cache, or compile them on a machine's first run: a few
    seconds) rather than at the first call; returns the seconds taken (0 where they cannot run)."""
    import time

    t0 = time.perf_counter()
    available()
    return time.perf_counter() - t0


_tiny: list[Chain] = []


def _tiny_chain() -> Chain:
    """One revolute joint about z and a unit point mass at the tip, 1 m along x (kept: its arrays stay cached)."""
    if _tiny:
        return _tiny[0]
    from .chain import Body

    origins = torch.eye(4, dtype=torch.float64).repeat(3, 1, 1)
    origins[2, 0, 3] = 1.0
    body = Body(frame=2, mass=1.0, com=(0.0, 0.0, 0.0), inertia=((0.0,) * 3,) * 3, link="tip")
    _tiny.append(
        Chain(
            frame_names=("base", "arm", "tip"),
            frame_joints=("", "j", "tip_joint"),
            joint_origins=origins,
            joint_names=("j",),
            dof_frames=(1,),
            revolute=(True,),
            axes=torch.tensor([[0.0, 0.0, 1.0]], dtype=torch.float64),
            bodies=(body,),
            body_mass=torch.tensor([1.0], dtype=torch.float64),
            body_com=torch.zeros(1, 3, dtype=torch.float64),
            body_inertia=torch.zeros(1, 3, 3, dtype=torch.float64),
        )
    )
    return _tiny[0]


# ------------------------------------------------------------------ the calls


_EMPTY = np.empty((0, 1, 1))  # the outputs a call does not want


def _theta(theta, n: int, name: str = "theta") -> tuple[tuple[int, ...], np.ndarray, torch.dtype]:
    """(batch shape, a C-contiguous float64 (B, n) numpy array, the result dtype) of ``theta``."""
    if not isinstance(theta, torch.Tensor):
        raise TypeError(f"{name} must be a torch.Tensor of shape (B, {n}), got {type(theta).__name__}")
    dtype = theta.dtype
    if dtype is not torch.float64 and dtype is not torch.float32:
        raise TypeError(f"{name} must be float64 or float32, got {dtype}")
    shape = tuple(theta.shape)
    if not shape or shape[-1] != n:
        raise ValueError(
            f"{name} must have shape (B, {n}) (or (..., {n})) for this chain of {n} joints, got shape {shape}"
        )
    if theta.device.type != "cpu":
        raise ValueError(f"{name} must be on the CPU (the compiled physics runs there), got a tensor on {theta.device}")
    if theta.requires_grad:
        raise ValueError(
            f"{name} requires grad, but the compiled physics is not differentiable; use the arm's torch methods "
            f"(or pass {name}.detach())"
        )
    x = theta if len(shape) == 2 else theta.reshape(-1, n)
    if dtype is not torch.float64:
        x = x.to(torch.float64)
    if not x.is_contiguous():
        x = x.contiguous()
    return shape[:-1], x.numpy(), dtype


def _raise_status(K, status: np.ndarray, theta: np.ndarray, name: str, what: str) -> None:
    """Raise for the configurations whose status is not OK."""
    bad = np.flatnonzero(status != K.OK)
    B = status.shape[0]
    codes = status[bad]
    if (codes == K.BAD_THETA).any():
        k = int((codes == K.BAD_THETA).sum())
        raise ValueError(f"{name} contains NaN or inf (in {k} of its {B} rows)")
    i = int(bad[0])
    where = f"{bad.size} of {B} configurations (the first: row {i}, {name} = {theta[i].tolist()})"
    if (codes == K.NOT_POSITIVE_DEFINITE).any():
        raise torch.linalg.LinAlgError(f"{what}: the mass matrix M(θ) is not positive definite at {where}")
    raise torch.linalg.LinAlgError(f"{what}: J(θ) has rank < 3 (a singular solve) at {where}")


def _run(K, chain, theta, want: int, what: str) -> tuple[tuple[int, ...], torch.dtype, list]:
    """(batch shape, result dtype, [J, M, P, A] as float64 numpy arrays: those ``want`` names, else None)."""
    ca = _arrays(chain)
    n = ca.n_joints
    if want & K.WANT_A and n < 3:
        raise ValueError(f"impulse_matrix needs an arm with at least 3 joints (J of rank 3), this one has {n}")
    batch, th, dtype = _theta(theta, n)
    B = th.shape[0]
    shapes = ((K.WANT_J, (B, 3, n)), (K.WANT_M, (B, n, n)), (K.WANT_P, (B, 3, n)), (K.WANT_A, (B, n, 3)))
    outs = [np.empty(shape) if want & flag else None for flag, shape in shapes]
    args = [_EMPTY if x is None else x for x in outs]
    status = np.empty(B, dtype=np.int8)
    failed = _split(K.physics_range, th, *ca, want, *args, status)
    if failed:
        _raise_status(K, status, th, "theta", what)
    return batch, dtype, outs


def _tensor(x: np.ndarray, batch: tuple[int, ...], dtype: torch.dtype) -> torch.Tensor:
    t = torch.from_numpy(x)
    if len(batch) != 1:
        t = t.reshape(*batch, *x.shape[1:])
    return t if dtype is torch.float64 else t.to(dtype)


def pulse_matrix(chain: Chain | ChainArrays, theta: torch.Tensor) -> torch.Tensor:
    """P(θ) = J(θ) M(θ)⁻¹: the tip velocity per unit torque pulse, v = P τ.

    Args:
        chain: the arm's :class:`~torch_ballistic.chain.Chain` (or the arm, or :func:`chain_arrays` of it).
        theta: (B, n) (or (..., n)) joint values, float64 or float32, on the CPU.
    Returns:
        (..., 3, n) in theta's dtype.
    Raises:
        TypeError: theta not a float64/float32 tensor.
        ValueError: theta of the wrong shape, on another device, requiring grad, or not finite.
        torch.linalg.LinAlgError: M(θ) not positive definite at some configuration.
    """
    K = _need()
    batch, dtype, outs = _run(K, chain, theta, K.WANT_P, "pulse_matrix")
    return _tensor(outs[2], batch, dtype)


def impulse_matrix(chain: Chain | ChainArrays, theta: torch.Tensor) -> torch.Tensor:
    """A(θ) of τ = A v: M J⁻¹ for n = 3, Jᵀ (J M⁻¹ Jᵀ)⁻¹ for n > 3 (:meth:`Arm.impulse_matrix
    <torch_ballistic.arm.Arm.impulse_matrix>`).

    Args: as :func:`pulse_matrix` (a chain of n >= 3 joints).
    Returns: (..., n, 3) in theta's dtype.
    Raises: as :func:`pulse_matrix`; ValueError for a chain of fewer than 3 joints;
        torch.linalg.LinAlgError where J (or J M⁻¹ Jᵀ) is singular.
    """
    K = _need()
    batch, dtype, outs = _run(K, chain, theta, K.WANT_A, "impulse_matrix")
    return _tensor(outs[3], batch, dtype)


def jacobian_and_mass(chain: Chain | ChainArrays, theta: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """(J, M): the tip's linear Jacobian (..., 3, n) and the mass matrix (..., n, n), in theta's dtype.

    Args and raises: as :func:`pulse_matrix` (no solve: no LinAlgError).
    """
    K = _need()
    batch, dtype, outs = _run(K, chain, theta, K.WANT_J | K.WANT_M, "jacobian_and_mass")
    return _tensor(outs[0], batch, dtype), _tensor(outs[1], batch, dtype)


def frames(chain: Chain | ChainArrays, theta: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """World rotation and origin of every frame, as :meth:`Arm.frames <torch_ballistic.arm.Arm.frames>`.

    Args: as :func:`pulse_matrix`, theta (B, n).
    Returns: R (F, B, 3, 3), o (F, B, 3) [m], in theta's dtype (B the flattened batch).
    """
    K = _need()
    ca = _arrays(chain)
    _, th, dtype = _theta(theta, ca.n_joints)
    B, F = th.shape[0], ca.n_frames
    R = np.empty((F, B, 3, 3))
    o = np.empty((F, B, 3))
    status = np.empty(B, dtype=np.int8)
    failed = _split(K.frames_range, th, *ca[:5], R, o, status)
    if failed:
        _raise_status(K, status, th, "theta", "frames")
    return _tensor(R, (F,), dtype), _tensor(o, (F,), dtype)


def applies(theta) -> bool:
    """Whether the compiled physics may compute at θ in place of the torch operations: a float CPU
    tensor with no gradient to track, outside torch.compile and torch.func transforms, with the
    kernels available (``TORCH_BALLISTIC_NO_COMPILE=1`` switches them off)."""
    from ._inputs import _tracing

    if not isinstance(theta, torch.Tensor) or theta.device.type != "cpu":
        return False
    if theta.dtype not in (torch.float32, torch.float64) or (theta.requires_grad and torch.is_grad_enabled()):
        return False
    return not _tracing() and available()


def _compiled_for(arm, name: str, theta) -> bool:
    """Whether the kernels may stand in for ``arm.<name>`` at θ: an :class:`~torch_ballistic.arm.Arm`
    whose method is the library's own (not a subclass's or a stand-in's, whose physics may differ),
    where they apply (:func:`applies`)."""
    method = getattr(type(arm), name, None)  # (by name: this module comes below the arm's)
    own = getattr(method, "__module__", None) == "torch_ballistic.arm" and method.__qualname__ == f"Arm.{name}"
    return own and isinstance(getattr(arm, "chain", None), Chain) and applies(theta)


def _arm_call(arm, name: str, kernel, theta: torch.Tensor):
    """``kernel(arm.chain, θ)`` where the kernels may stand in for ``arm.<name>`` (:func:`_compiled_for`)
    and take θ; else, or where they refuse θ (not finite, a singular M), ``arm.<name>(θ)``, which
    computes or refuses it as it always did."""
    if _compiled_for(arm, name, theta):
        try:
            return kernel(arm.chain, theta)
        except (ValueError, torch.linalg.LinAlgError):
            pass
    return getattr(arm, name)(theta)


def arm_pulse_matrix(arm, theta: torch.Tensor) -> torch.Tensor:
    """P(θ) = J M⁻¹ of ``arm`` (..., 3, n): by the kernels where they apply (:func:`applies`; the
    same to ~1e-15 relative), else, or where they refuse θ (not finite, a singular M), by the arm's
    torch operations (``arm.pulse_matrix``), which compute or refuse it as they always did. What the
    impulse plant's linear form, and so a run's block physics, and the measures of
    :mod:`torch_ballistic.metrics` use (any object with ``pulse_matrix`` there: its own)."""
    return _arm_call(arm, "pulse_matrix", pulse_matrix, theta)


def arm_impulse_matrix(arm, theta: torch.Tensor) -> torch.Tensor:
    """A(θ) of ``arm`` (..., n, 3), as :func:`arm_pulse_matrix` does P: by the kernels where they
    apply, else (or where they refuse θ) by ``arm.impulse_matrix``. What the measures use."""
    return _arm_call(arm, "impulse_matrix", impulse_matrix, theta)


def arm_frames(arm, theta: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """The frames of ``arm`` at θ (B, n), as :func:`arm_pulse_matrix` does P: by the kernels where
    they apply, else (or where they refuse θ) by ``arm.frames``. What the numeric inverse
    kinematics iterates on."""
    return _arm_call(arm, "frames", frames, theta)
