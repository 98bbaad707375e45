"""numba kernels of :mod:`torch_ballistic.mjpair`: a helper thread's loop of MuJoCo readings.

Loaded by :func:`torch_ballistic.compiled._load` (numba's cache in ``compiled.cache_dir()``).
MuJoCo's C functions and the C library's semaphore and ``sched_yield`` come in as arguments
(ctypes function pointers, whose addresses change from one process to the next), so the
machine code is cached like the other kernels'.

``flag`` is one int64 shared by the two threads: 0 idle, k > 0 "read with the k-th model",
:data:`ASLEEP` "the helper waits on the semaphore", :data:`STOP` "return". It is read with
acquire loads and changed with release stores or atomic exchanges, so the MjData's inputs
written before a command is posted are seen by the helper, and its reading by the caller once
the flag has left k (on any processor, not only x86's ordered stores). A helper that finds
nothing to do spins :data:`SPINS` times, then marks itself asleep (a compare-and-swap from 0:
a command posted meanwhile wins) and waits on the semaphore, which :func:`post` raises when it
finds the helper asleep: no wake-up is lost, and an idle helper takes no CPU.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit, types
from numba.extending import intrinsic

from ._kernels import all_finite, params_ok, torque, update_scalars, winner
from ._kernels import gravity as gravity_rule
from .rule import OK

ASLEEP = -2
STOP = -1
SPINS = 50000  # some 20 µs of polling before the helper sleeps: a compiled stretch's gap between pulses
YIELD_AFTER = 20000  # the caller's polls before it lets another thread of its CPU run between polls


def _address(context, builder, signature, args):
    array = context.make_array(signature.args[0])(context, builder, args[0])
    return builder.gep(array.data, [args[1]])


@intrinsic
def _load_acquire(typingctx, arr, index):
    """arr[index] of an int64 array, an acquire load (never hoisted out of a loop)."""

    def codegen(context, builder, signature, args):
        return builder.load_atomic(_address(context, builder, signature, args), "acquire", 8)

    return types.int64(arr, index), codegen


@intrinsic
def _store_release(typingctx, arr, index, value):
    """arr[index] = value of an int64 array, a release store."""

    def codegen(context, builder, signature, args):
        builder.store_atomic(args[2], _address(context, builder, signature, args), "release", 8)
        return context.get_dummy_value()

    return types.void(arr, index, value), codegen


@intrinsic
def _exchange(typingctx, arr, index, value):
    """arr[index] = value of an int64 array, atomically; the value before."""

    def codegen(context, builder, signature, args):
        return builder.atomic_rmw("xchg", _address(context, builder, signature, args), args[2], "acq_rel")

    return types.int64(arr, index, value), codegen


@intrinsic
def _compare_swap(typingctx, arr, index, expected, value):
    """arr[index] = value of an int64 array if it is ``expected``, atomically; whether it was."""

    def codegen(context, builder, signature, args):
        pair = builder.cmpxchg(_address(context, builder, signature, args), args[2], args[3], "acq_rel", "acquire")
        return builder.extract_value(pair, 1)

    return types.boolean(arr, index, expected, value), codegen


@njit(nogil=True, cache=True)
def serve(step, forward, sleep, flag, models, data, steps, semaphore):  # pragma: no cover - the helper thread
    """The helper's loop: for a command k > 0 in ``flag[0]``, ``steps`` calls of ``mj_step`` and
    one of ``mj_forward`` with the model at address ``models[k - 1]`` on the MjData at address
    ``data``, then flag[0] = 0; for :data:`STOP`, return; idle, spin, then sleep on the
    semaphore at address ``semaphore`` (``sleep`` is ``sem_wait``). No Python, no GIL."""
    idle = 0
    while True:
        k = _load_acquire(flag, 0)
        if k == 0:
            idle += 1
            if idle > SPINS and _compare_swap(flag, 0, 0, ASLEEP):
                sleep(semaphore)
                idle = 0
            continue
        if k == ASLEEP:  # (woken spuriously: the flag still says asleep)
            sleep(semaphore)
            continue
        if k == STOP:
            return
        idle = 0
        model = models[k - 1]
        for _ in range(steps):
            step(model, data)
        forward(model, data)
        _store_release(flag, 0, 0)


@njit(nogil=True, cache=True)
def post(wake, flag, k, semaphore):
    """flag[0] = k (a reading, k > 0, or :data:`STOP`); raises the semaphore (``wake`` is
    ``sem_post``) where the helper was asleep."""
    if _exchange(flag, 0, k) == ASLEEP:
        wake(semaphore)


@njit(nogil=True, cache=True)
def wait(flag, pause):
    """Until the helper has finished its reading (flag[0] no longer a command k > 0), without the
    GIL; after :data:`YIELD_AFTER` polls each poll first lets another thread run (``pause`` is
    ``sched_yield``: the helper may wait for this CPU)."""
    polls = 0
    while _load_acquire(flag, 0) > 0:
        polls += 1
        if polls > YIELD_AFTER:
            pause()


# ------------------------------------------------------------------ a fused stretch of MuJoCo trials (trialloop)


@njit(nogil=True, cache=True)
def _rest(set_state, model, data, clock, qpos, qvel, qfrc, warnings, bad, qadr, dadr, q, f):
    """``MujocoPlant._rest``: the MjData at rest at q under the torques f, its clock at 0 (``clock``
    holds 0.0: ``mj_setState`` of the time alone) and its count of unstable accelerations cleared."""
    set_state(model, data, clock.ctypes.data, 1)  # mjSTATE_TIME
    for j in range(q.shape[0]):
        qpos[qadr[j]] = q[j]
        qfrc[dadr[j]] = f[j]
    for j in range(qvel.shape[0]):
        qvel[j] = 0.0
    warnings[bad] = 0


@njit(nogil=True, cache=True)
def _sensed(get_state, model, data, clock, sensordata, warnings, bad, expected, out):
    """``MujocoPlant._sensed`` into out (3,): NaN where the count was raised or the clock is not
    ``expected`` (``math.isclose`` with rel_tol 1e-9)."""
    get_state(model, data, clock.ctypes.data, 1)  # mjSTATE_TIME
    t = clock[0]
    close = t == expected or (abs(t - expected) <= 1e-9 * max(abs(t), abs(expected)) and math.isfinite(t))
    for i in range(3):
        out[i] = sensordata[i] if warnings[bad] == 0 and close else np.nan
    clock[0] = 0.0


@njit(nogil=True, cache=True)
def _read(step, forward, set_state, get_state, model, mine, clock, bad, qadr, dadr, steps, expected, q, f, out):
    """One reading in this thread into out (3,), as ``MujocoPlant._read_one``: :func:`_rest`,
    ``steps`` calls of ``mj_step``, one of ``mj_forward``, :func:`_sensed`."""
    _rest(set_state, model, mine[0], clock, mine[1], mine[2], mine[3], mine[5], bad, qadr, dadr, q, f)
    for _ in range(steps):
        step(model, mine[0])
    forward(model, mine[0])
    _sensed(get_state, model, mine[0], clock, mine[4], mine[5], bad, expected, out)


@njit(nogil=True, cache=True)
def _within(x, limit):
    """Whether every |x_i| < limit (NaN is not): the trainer's guard lets x through unchanged."""
    for i in range(x.shape[0]):
        if not abs(x[i]) < limit:
            return False
    return True


@njit(nogil=True, cache=True)
def stretch(calls, mine, helper, pulse_k, bad, qadr, dadr, models, steps, expected, views, theta, u, params, first,
            count, dt, inv_hold, gravity_on, noise, sensor_noise, limit, v_out, skipped_out, progress):  # fmt: skip
    """Trials first … first + count − 1 of a block, as ``trialloop._Fused.run`` runs them, for one
    lattice on the MuJoCo plant: the same kernels on the same numbers and MuJoCo's same calls,
    the hold read in this thread and the pulse in the helper (its reading ``pulse_k``; where its
    flag ``helper[6]`` is empty, both here). Stops before a trial whose numbers a guard or check
    would change or refuse (nothing of it written; the caller runs it its own way): returns the
    trials done.

    calls: (step, forward, set_state, get_state, wake, pause); mine, helper: (address, qpos,
    qvel, qfrc_applied, sensordata, warning counts) of this thread's MjData and the helper's
    (helper also (flag, semaphore, clock)); bad: the index of mjWARN_BADQACC; models: addresses
    (pulse, hold); expected: their clocks after ``steps`` steps; views: (w, A, g, shape); params
    (count, 4): ε, ε′, σ, σ′ of each trial; limit: the guard's DIVERGED; progress[0]: the trials
    done so far (kept as each finishes, for a caller that an exception interrupts)."""
    step, forward, set_state, get_state, wake, pause = calls
    w, A, g, shape = views
    flag, semaphore = helper[6], helper[7]
    paired = flag.shape[0] == 1
    m = g.shape[2]
    clock = np.zeros(1)
    s = np.zeros((1, 1), np.int64)
    tau = np.empty((1, m))
    hold = np.empty(m)
    f = np.empty(m)
    v = np.empty((1, 3))
    v_h = np.empty((1, 3))
    skipped = np.empty(1, np.bool_)
    par_g = np.empty((1, 2))
    for i in range(count):
        k = first + i
        th, uu = theta[k], u[k]  # (1, n), (1, 3)
        if not (all_finite(th) and all_finite(uu)):
            return i
        s[0, 0] = winner(w[0], th[0])
        torque(A[0, s[0, 0]], uu[0], tau[0])
        if gravity_on:
            for j in range(m):
                hold[j] = g[0, s[0, 0], j]
            if not (_within(hold, limit) and _within(tau[0], limit)):
                return i
            for j in range(m):
                f[j] = tau[0, j] / dt + hold[j]
        else:
            if not _within(tau[0], limit):
                return i
            for j in range(m):
                f[j] = tau[0, j] / dt + 0.0
        if paired and gravity_on:  # the pulse in the helper, the hold here
            _rest(set_state, models[0], helper[0], helper[8], helper[1], helper[2], helper[3], helper[5], bad,
                  qadr, dadr, th[0], f)  # fmt: skip
            post(wake, flag, pulse_k, semaphore)
        else:
            _read(step, forward, set_state, get_state, models[0], mine, clock, bad, qadr, dadr, steps, expected[0],
                  th[0], f, v[0])  # fmt: skip
        if gravity_on:  # the hold: g_s alone
            _read(step, forward, set_state, get_state, models[1], mine, clock, bad, qadr, dadr, steps, expected[1],
                  th[0], hold, v_h[0])  # fmt: skip
            if paired:
                wait(flag, pause)
                _sensed(get_state, models[0], helper[0], helper[8], helper[4], helper[5], bad, expected[0], v[0])
        if sensor_noise != 0.0:
            for j in range(3):
                v[0, j] = v[0, j] + sensor_noise * noise[k, 0, 0, j]
                v_h[0, j] = v_h[0, j] + sensor_noise * noise[k, 0, 1, j]
        if not (_within(v[0], limit) and (not gravity_on or _within(v_h[0], limit))):
            return i
        if not params_ok(params[i, 0], params[i, 1], params[i, 2], params[i, 3]):
            return i  # (the update would refuse them: nothing written, the caller's calls say so)
        if gravity_on:
            par_g[0, 0], par_g[0, 1] = params[i, 1], params[i, 3]
            if gravity_rule(w, A, g, th, v_h, par_g, inv_hold, shape, s, False, True) != OK:
                return i  # (cannot happen: finite inputs and the schedules' parameters)
        if update_scalars(w, A, th, uu, tau, v, params[i, 0], params[i, 1], params[i, 2], params[i, 3], shape, s,
                          False, skipped, True) != OK:  # fmt: skip
            return i  # (cannot happen: parameters and inputs checked)
        for j in range(3):
            v_out[k, 0, j] = v[0, j]
        skipped_out[k, 0] = skipped[0]
        progress[0] = i + 1
    return count
