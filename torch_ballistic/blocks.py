"""A block of trials and its physics, and the next block drawn ahead on the other core.

A block is ``TrainConfig.block`` trials drawn from the trainer's
:class:`~torch_ballistic.trials.TrialStream`, with their physics computed in one batched call
(:func:`block_data`): each trial's θ (the inverse kinematics of its table point) and, where the
task reads the plant's linear form, P(θ) (and the offset c of a plant that has one). None of it
depends on the learner, so it can be computed before the trials are run.

**Drawn ahead.** Where :func:`ahead_applies` (one lattice on the numba kernels in the fused linear
stretch, on the CPU, a machine of two cores or more, ``Trainer.draw_ahead``), the trainer, having
taken block k, starts drawing block k + 1 in a helper thread, on a copy of its stream, while
block k's trials learn (the stretch is a kernel call that releases the GIL): the book experiment's
physics then costs the run only what it waits for it. The trainer takes the block when it reaches
it if its stream is still where the copy started, else drops it and draws the block itself (a
state loaded meanwhile, a block drawn again). The same computation on the same inputs (the helper
computes P in its own thread alone; the kernels' rows do not depend on the split): the same
numbers bit for bit (``tests/test_training.py`` compares whole runs with and without it).
"""

from __future__ import annotations

import os
from concurrent.futures import Future
from typing import Any, NamedTuple

import torch

from . import fastphysics
from .metrics import ARM_BATCH
from .trials import TrialStream

__all__ = ["block_data", "next_block", "ahead_applies", "draw_ahead", "Ahead"]


def block_data(tr: Any, stream: TrialStream) -> dict[str, torch.Tensor]:
    """The trials of the next block of ``stream`` and their physics, trial-first: theta (N, E, n),
    u (N, E, 3), P (N, E, 3, n) and c (N, E, 3) where the task reads the plant's linear form (c
    where the plant has an offset), the sensor noise (N, E, 2, 3) where there is noise, and the
    outputs v (N, E, 3), skipped (N, E). Changes nothing of the trainer's."""
    pts, u, noise = stream.next_block()  # (E, N, 3) each; (E, N, 2, 3) or None
    E, N = pts.shape[:2]
    pts, u = pts.to(tr.device), u.to(tr.device)
    n = tr.arm.n_joints
    theta = torch.empty(N, E, n, dtype=tr.dtype, device=tr.device)
    # the plant's linear form at each trial's θ, where the stretch is fused or the task reads it so
    # (a learner that runs no fused stretch reads a linear, noiseless plant through it too: the
    # physics of the block in one batched call, as the fused stretch has it)
    linear = (tr.task.linear_readings or tr.task.fused_on(tr.plant)) and callable(getattr(tr.plant, "linear", None))
    P = c = None
    group = max(1, ARM_BATCH // N)  # members per batched call, bounding memory
    for e0 in range(0, E, group):
        e1 = min(E, e0 + group)
        th = tr.arm.inverse_kinematics(pts[e0:e1].reshape(-1, 3))  # ((e1-e0) N, n)
        theta[:, e0:e1] = th.reshape(e1 - e0, N, n).transpose(0, 1)
        if linear:
            P_g, c_g = tr.plant.linear(th)  # ((e1-e0) N, 3, n), ((e1-e0) N, 3) or None
            if P is None:
                P = torch.empty(N, E, *P_g.shape[1:], dtype=tr.dtype, device=tr.device)
                c = None if c_g is None else torch.empty(N, E, 3, dtype=tr.dtype, device=tr.device)
            P[:, e0:e1] = P_g.reshape(e1 - e0, N, *P_g.shape[1:]).transpose(0, 1)
            if c is not None:
                c[:, e0:e1] = c_g.reshape(e1 - e0, N, 3).transpose(0, 1)
    data = {"theta": theta, "u": tr.task.targets(u).transpose(0, 1).contiguous()}
    if P is not None:
        data["P"] = P  # (N, E, 3, n): the reading is P τ (+ c) at each trial's θ
    if c is not None:
        data["c"] = c  # v = P τ + c: no fused stretch, the trials one by one (the trainer's ``linear``)
    if noise is not None:
        data["noise"] = noise.transpose(0, 1).contiguous().to(tr.device)  # (N, E, 2, 3)
    data["v"] = torch.zeros(N, E, 3, dtype=tr.dtype, device=tr.device)
    data["skipped"] = torch.zeros(N, E, dtype=torch.bool, device=tr.device)
    return data


def next_block(tr: Any, start: int, state: list[torch.Tensor], ahead: Ahead | None) -> dict[str, torch.Tensor]:
    """The data of the trainer's block at trial ``start``, its stream at ``state``: the block drawn
    ahead where ``ahead`` is it (the stream then moved past it, as drawing it here would), else
    drawn here (:func:`block_data`)."""
    taken = None if ahead is None else ahead.take(start, state)
    if taken is None:
        return block_data(tr, tr.stream)
    tr.stream.set_state(taken[1])
    return taken[0]


def draw_ahead(tr: Any, start: int) -> Ahead | None:
    """The block at trial ``start`` being drawn ahead, where :func:`ahead_applies` and the run has it."""
    return Ahead.submit(tr, start) if start < tr.config.trials and ahead_applies(tr) else None


def ahead_applies(tr: Any) -> bool:
    """Whether the trainer draws its next block ahead (see the module docstring)."""
    lat = tr.lattice
    if not (tr.draw_ahead and tr.linear and tr.config.ensemble == 1 and tr.device.type == "cpu"):
        return False
    if (tr.threads is not None and tr.threads < 2) or _autocast():  # one thread given; autocast: this thread's
        return False
    if lat is None or getattr(tr.learner, "lattice", None) is not lat or lat._views() is None:
        return False  # the stretch is the lattice's kernel call (nogil), not torch work holding the GIL
    return fastphysics.cores() >= 2


def _draw(tr: Any, stream: TrialStream, grad: bool) -> tuple[dict[str, torch.Tensor], list[torch.Tensor]]:
    fastphysics._follow_threads()  # this thread's OpenMP and MKL settings as the run's
    with fastphysics.serial(), torch.set_grad_enabled(grad):  # this thread alone (the other core learns),
        data = block_data(tr, stream)  # under the grad mode of the thread that asked for it
    return data, stream.state()


def _autocast() -> bool:
    """Whether torch's CPU autocast is on in this thread (a helper thread would not have it)."""
    try:
        return bool(torch.is_autocast_enabled("cpu"))
    except TypeError:  # pragma: no cover - torch before 2.4
        return bool(torch.is_autocast_cpu_enabled())


class Ahead(NamedTuple):
    """A block being drawn ahead: its first trial, the stream state it is drawn from, the future
    of (its data, the stream state after it), and the process that asked (a forked child has no
    helper thread to finish it)."""

    start: int
    stream_state: list[torch.Tensor]
    future: Future
    pid: int

    @classmethod
    def submit(cls, tr: Any, start: int) -> Ahead:
        """Draw the block that starts at trial ``start`` from a copy of the trainer's stream as it is now."""
        stream = tr.stream.copy()
        state = stream.state()  # the trainer's stream's, read before the helper moves the copy
        future = fastphysics._lazy_pool("blocks", 1).submit(_draw, tr, stream, torch.is_grad_enabled())
        return cls(start, state, future, os.getpid())

    def take(self, start: int, state: list[torch.Tensor]):
        """(data, stream state after the block) where this is the block at ``start`` drawn from
        ``state``; None where it is not, or drawing it failed (the caller draws it itself)."""
        if os.getpid() != self.pid or start != self.start or len(state) != len(self.stream_state):
            return None
        if not all(torch.equal(a, b) for a, b in zip(state, self.stream_state, strict=True)):
            return None
        try:
            return self.future.result()
        except Exception:  # drawn again by the caller, which fails (or not) as it always did
            return None
