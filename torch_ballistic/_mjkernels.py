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

from numba import njit, types
from numba.extending import intrinsic

ASLEEP = -2
STOP = -1
SPINS = 2000  # about a microsecond of polling before the helper sleeps (our choice: a wake-up costs ~6 µs here)
YIELD_AFTER = 1000000000000  # the caller's polls before it lets another thread of its CPU run between polls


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
