"""Two MuJoCo readings side by side: the pulse and the hold of a fused MuJoCo trial, in two threads.

A trial of the gravity task reads the MuJoCo arm twice from the same rest state at θ: the
hold (g_s alone, for T_h) and the pulse (τ = A_s u on g_s, for Δt). Both commands are known
before either reading (A_s and g_s as they stand before the trial's gravity step), so the
readings are independent. Where :func:`applies`, the compiled stretch of fused trials
(:func:`run_compiled`, ``_mjkernels.stretch``, for :mod:`torch_ballistic.trialloop`) posts the
pulse's reading to a helper thread and reads the hold in its own thread meanwhile: a trial
then waits for one reading instead of two (MuJoCo's 16 RK4 steps cost about 60 µs here, each).
A trial the stretch leaves to Python reads one reading after the other.

The helper is a numba loop (``torch_ballistic._mjkernels``) that calls MuJoCo's C functions
``mj_step`` and ``mj_forward`` (from the ``libmujoco`` the bindings load) on its own MjData and
never takes the GIL: a hand-over is an atomic flag and, where the helper had gone to sleep, a
POSIX semaphore (a wake-up of about 6 µs here, our measurement; a Python thread's hand-over,
through the GIL, cost about 50 µs, measured when a reading cost 110). An idle helper sleeps, so
it leaves its CPU to the drawing process and the rest of the run; the stretch ends it. The helper's
MjData is set and read by the caller exactly as the plant's direct path sets and reads its
own (``MujocoPlant._rest`` and ``_sensed``), and the same MuJoCo calls run on the same
inputs: the same readings, bit for bit (``tests/test_mjpair.py``, and whole runs in
``tests/test_trialloop.py``).

Off (one reading after the other) with fewer than two CPUs, a plant or trainer given one
thread, in Ray's tasks, with ``Trainer.side_by_side = False``, outside Linux (the semaphores),
and where numba or MuJoCo's library cannot be loaded (a RuntimeWarning says so once). MuJoCo's fatal errors
(``mju_error``, e.g. out of memory) are not warnings: in the helper they would end the
process, as they do in MuJoCo's own C programs; the plant's model (no contact, constraint or
plugin) needs the same memory in every state.
"""

from __future__ import annotations

import contextlib
import ctypes
import sys
import threading
import warnings
from typing import Any, NamedTuple

import numpy as np

from . import compiled, fastphysics, mjmodel

__all__ = ["SideBySide", "applies", "compiled_applies", "run_compiled", "side_by_side"]


def _build():
    import mujoco

    if not sys.platform.startswith("linux"):
        raise OSError("the readings side by side use the C library's POSIX semaphores, on Linux")
    K = compiled._load("_mjkernels")
    lib, libc = mjmodel._library(mujoco), ctypes.CDLL(None, use_errno=True)
    function = ctypes.CFUNCTYPE(None, ctypes.c_void_p, ctypes.c_void_p)
    semaphore = ctypes.CFUNCTYPE(ctypes.c_int, ctypes.c_void_p)
    state = ctypes.CFUNCTYPE(None, ctypes.c_void_p, ctypes.c_void_p, ctypes.c_void_p, ctypes.c_int)
    calls = _Calls(function(("mj_step", lib)), function(("mj_forward", lib)), semaphore(("sem_wait", libc)),
                   semaphore(("sem_post", libc)), ctypes.CFUNCTYPE(ctypes.c_int)(("sched_yield", libc)),
                   libc.sem_init, libc.sem_destroy, state(("mj_setState", lib)),
                   state(("mj_getState", lib)))  # fmt: skip
    calls.init.argtypes, calls.destroy.argtypes = [ctypes.c_void_p, ctypes.c_int, ctypes.c_uint], [ctypes.c_void_p]
    flag = np.full(1, K.STOP, np.int64)
    K.serve(calls.step, calls.forward, calls.sleep, flag, np.zeros(1, np.int64), 0, 1, 0)  # returns at once:
    K.wait(flag, calls.pause)  # (each kernel compiled or loaded now, so that a failure falls back)
    K.post(calls.wake, flag, K.STOP, 0)
    return K, calls


class _Calls(NamedTuple):
    step: Any  # mj_step(m, d)
    forward: Any  # mj_forward(m, d)
    sleep: Any  # sem_wait(sem)
    wake: Any  # sem_post(sem)
    pause: Any  # sched_yield()
    init: Any  # sem_init(sem, 0, 0)
    destroy: Any  # sem_destroy(sem)
    set_state: Any  # mj_setState(m, d, state, sig)
    get_state: Any  # mj_getState(m, d, state, sig)


_lazy = compiled.Lazy(_build, "the MuJoCo readings side by side", "the two readings run one after the other")


def applies(trainer: Any) -> bool:
    """Whether a fused MuJoCo stretch of ``trainer`` reads side by side (see the module docstring):
    it runs compiled (:func:`compiled_applies`), with gravity (two readings a trial), and two
    threads are allowed and there."""
    if not (compiled_applies(trainer) and trainer.side_by_side and trainer.task.gravity):
        return False
    return trainer.plant.threads >= 2 and (trainer.threads is None or trainer.threads >= 2) and fastphysics.cores() >= 2


_abandoned: list = []  # helpers whose thread could not be joined (see SideBySide.__exit__)


class SideBySide:
    """The helper of one MuJoCo plant (its own MjData), started for a stretch by ``with``; the
    compiled stretch (``_mjkernels.stretch``) posts it one reading at a time."""

    def __init__(self, plant, steps: int) -> None:
        self.kernels, self._calls = _lazy.get()
        self.steps = steps  # a reading's steps (``plants.STEPS_PER_PHASE``)
        mj = plant._mj
        self.plant = plant
        self.data = mj.MjData(plant.model)
        self._bad = self.data.warning[mj.mjtWarning.mjWARN_BADQACC]
        durations = list(plant._models)  # a plant's models: one per phase duration
        self._k = {t: i + 1 for i, t in enumerate(durations)}
        self._addresses = np.array([plant._models[t]._address for t in durations], np.int64)
        self._flag = np.zeros(1, np.int64)
        self._semaphore = np.zeros(8, np.int64)  # a sem_t (32 bytes on Linux), aligned
        self.clock = np.zeros(1)  # the helper's MjData's time, for the compiled stretch
        self._thread: threading.Thread | None = None

    def __enter__(self) -> SideBySide:
        c = self._calls
        if c.init(self._semaphore.ctypes.data, 0, 0) != 0:
            raise OSError(ctypes.get_errno(), "sem_init failed")
        self._flag[0] = 0
        self._thread = threading.Thread(target=self._serve, name="torch_ballistic-mujoco", daemon=True)
        try:
            self._thread.start()
        except BaseException:  # (a signal's exception while it starts: the helper may run already)
            self.__exit__()
            raise
        return self

    def _serve(self) -> None:
        """The helper thread (a bound method: this object, its MjData and semaphore, live as long)."""
        c = self._calls
        self.kernels.serve(c.step, c.forward, c.sleep, self._flag, self._addresses, self.data._address, self.steps,
                           self._semaphore.ctypes.data)  # fmt: skip

    def __exit__(self, *exc) -> None:
        if self._thread is None:
            return
        K, c = self.kernels, self._calls
        K.wait(self._flag, c.pause)  # a reading posted and never taken back (an exception in between): let it end
        K.post(c.wake, self._flag, K.STOP, self._semaphore.ctypes.data)
        thread, self._thread = self._thread, None
        try:
            thread.join()
        except RuntimeError:  # its start interrupted before it said so: it returns on its own (STOP is
            _abandoned.append(self)  # posted), with this semaphore and MjData, kept for it
            return
        c.destroy(self._semaphore.ctypes.data)


def side_by_side(trainer: Any, steps: int):
    """A context of a stretch: a :class:`SideBySide` of the trainer's plant running where
    :func:`applies`, else None (an MjData and a thread per stretch: about 0.1 ms)."""
    return SideBySide(trainer.plant, steps) if applies(trainer) else contextlib.nullcontext()


_stretch = {"ok": True}  # False once the compiled stretch failed to compile here (warned once)


def compiled_applies(trainer: Any) -> bool:
    """Whether a fused MuJoCo stretch of ``trainer`` runs compiled (:func:`run_compiled`): no effort
    limits (their saturation is counted in torch), the plant's batches from two readings on (one
    reading is read directly), and the helper's kernels load here."""
    plant = trainer.plant
    if compiled._env_off() or plant._effort_np is not None or trainer.saturating or plant.batch_threshold <= 1:
        return False  # (a threshold of 1 would send one reading to MuJoCo's rollout, which reads otherwise)
    return _stretch["ok"] and _lazy.get() is not None


def _views(d) -> tuple:
    """An MjData as the compiled stretch takes it: its address and the arrays it sets and reads."""
    return d._address, d.qpos, d.qvel, d.qfrc_applied, d.sensordata, d.warning.number


def run_compiled(fused: Any, start: int, params: np.ndarray, done: list[int], steps: int, limit: float) -> None:
    """The trials (from ``start``) of a ``trialloop._Fused`` stretch, ``params`` (trials, 4) their
    ε, ε′, σ, σ′, in one compiled call (``_mjkernels.stretch``), up to the first that a guard or
    check would change; ``done[0]`` counts those run. The same kernels and MuJoCo calls on the
    same numbers as ``_Fused.run`` (tests/test_trialloop.py compares whole runs); ``steps`` a
    reading's steps, ``limit`` the trainer's guard (``records.DIVERGED``)."""
    from numba.core.errors import NumbaError

    K, c = _lazy.get()
    trainer, plant, pair = fused.trainer, fused.plant, fused.pair
    mj = plant._mj
    params = params[done[0] :]
    mine = _views(plant._data)
    if pair is not None:
        helper = (*_views(pair.data), pair._flag, pair._semaphore.ctypes.data, pair.clock)
        pulse_k = pair._k[plant.pulse_duration]
    else:
        helper = (*mine, np.zeros(0, np.int64), 0, np.zeros(1))
        pulse_k = 0
    models = [plant._models[plant.pulse_duration], plant._models[plant.hold_time]]
    addresses = np.array([m._address for m in models], np.int64)
    expected = np.array([steps * m.opt.timestep for m in models])
    noise = fused.noise if fused.noise is not None else np.zeros((1, 1, 2, 3))
    views = fused.views
    first = start + done[0] - trainer._block.start
    progress = np.zeros(1, np.int64)
    try:
        K.stretch(
            (c.step, c.forward, c.set_state, c.get_state, c.wake, c.pause), mine, helper, pulse_k,
            int(mj.mjtWarning.mjWARN_BADQACC), plant._qadr.astype(np.int64), plant._dadr.astype(np.int64), addresses,
            steps, expected, (views[0], views[1], views[2], views[3]), fused.theta, fused.u, params, first,
            params.shape[0],
            float(plant.pulse_duration), 1.0 / plant.hold_time, bool(trainer.task.gravity), noise,
            float(plant.sensor_noise), float(limit), fused.v_out, fused.skipped_out, progress,
        )  # fmt: skip
    except NumbaError as exc:  # it could not compile here: the Python loop runs the fused trials
        _stretch["ok"] = False
        warnings.warn(f"the compiled MuJoCo stretch cannot compile here ({type(exc).__name__}); its trials run in "
                      "Python instead (the same results, slower)", RuntimeWarning, stacklevel=2)  # fmt: skip
    finally:  # (also where a signal's exception comes as the call returns)
        done[0] += int(progress[0])
