"""The trials of a run: each member's random stream of trial movements, its initial state and
the schedules of its learning parameters.

The trial stream is drawn in blocks of ``block`` trials, so ``block`` is part of the run's
definition: another block size draws other (equally distributed) random trials.
"""

from __future__ import annotations

import copy
from collections.abc import Sequence

import torch

from . import fastphysics
from .arm import Table
from .lattice import ExtendedKohonenMap
from .schedules import ExponentialSchedule

PARALLEL_MEMBERS = 32  # members from which a block is drawn in two threads

__all__ = ["TrialStream", "initial_generators", "initial_map", "schedules", "member_parameter"]


class TrialStream:
    """The random trial movements of each member, reproducible and resumable.

    Member k draws from its own generator, seeded with its seed, in blocks of
    ``block`` trials: the block's table points (block × 2 uniforms), then the
    directions of u (block × 3 normals), then the lengths |u| (block uniforms
    in [0, 1]), then, with ``noise``, the sensor noise of the block's two
    readings (block × 2 × 3 normals: the pulse's, then the hold's).  The stream
    is the same whatever else the loop does, so the fast path and
    :func:`plain_loop` see identical trials.
    """

    def __init__(self, seeds: Sequence[int], table: Table, block: int, dtype: torch.dtype,
                 noise: bool = False) -> None:  # fmt: skip
        self.table = table
        self.block = block
        self.dtype = dtype
        self.noise = noise
        self.generators = [torch.Generator().manual_seed(int(s) + 1_000_003) for s in seeds]

    def state(self) -> list[torch.Tensor]:
        return [g.get_state() for g in self.generators]

    def copy(self) -> TrialStream:
        """A stream of its own where this one is now: it draws the same blocks, this one unmoved."""
        other = copy.copy(self)
        other.generators = [_copy(g) for g in self.generators]
        return other

    def set_state(self, states: Sequence[torch.Tensor]) -> None:
        for g, s in zip(self.generators, states, strict=True):
            g.set_state(s)

    def next_block(self) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor | None]:
        """Returns points (E, block, 3) on the table, u (E, block, 3) and the noise
        (E, block, 2, 3) (None without ``noise``). Many members are drawn in two threads (each
        member's generator in one of them: the same numbers)."""
        gens = self.generators
        threads = fastphysics._threads() if len(gens) >= PARALLEL_MEMBERS else 1
        if threads < 2:
            drawn = [self._member(g) for g in gens]
        else:  # the second half from copies of its generators, their states kept only once all is drawn:
            half = len(gens) // 2  # an exception here (Ctrl-C) leaves them as they were, whatever the helper does
            copies = [_copy(g) for g in gens[half:]]
            rest = fastphysics._executor().submit(self._members, copies)
            drawn = [self._member(g) for g in gens[:half]] + rest.result()
            for g, c in zip(gens[half:], copies, strict=True):
                g.set_state(c.get_state())
        pts, us, noise = zip(*drawn, strict=True)
        return torch.stack(pts), torch.stack(us), torch.stack(noise) if self.noise else None

    def _members(self, gens: Sequence[torch.Generator]) -> list:  # in a helper thread
        fastphysics._follow_threads()  # this thread's OpenMP and MKL settings as the run's
        return [self._member(g) for g in gens]

    def _member(self, g: torch.Generator) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor | None]:
        p = self.table.sample(self.block, generator=g, dtype=self.dtype)
        d = torch.randn(self.block, 3, generator=g, dtype=self.dtype)
        n = torch.rand(self.block, generator=g, dtype=self.dtype)
        noise = torch.randn(self.block, 2, 3, generator=g, dtype=self.dtype) if self.noise else None
        return p, d / d.norm(dim=-1, keepdim=True) * n[:, None], noise


def _copy(g: torch.Generator) -> torch.Generator:
    h = torch.Generator()
    h.set_state(g.get_state())
    return h


def initial_generators(seeds: Sequence[int]) -> list[torch.Generator]:
    """The generators that draw each member's initial state (13.8)."""
    return [torch.Generator().manual_seed(int(s)) for s in seeds]


def schedules(config) -> dict[str, ExponentialSchedule]:
    """The run's four schedules x_i (x_f/x_i)^(t/t_max): eps, eps_out, sigma, sigma_out; per
    member (of shape (E,)) where a sweep makes the members' ends differ, else python numbers."""
    return {
        name: ExponentialSchedule(
            member_parameter(config, f"{name}_i"), member_parameter(config, f"{name}_f"), config.trials
        )  # fmt: skip
        for name in ("eps", "eps_out", "sigma", "sigma_out")
    }


def member_parameter(config, field: str) -> float | torch.Tensor:
    """A sweepable field's value: a python number if every member has it, else (E,) float64."""
    values = config.member_values(field)
    return values[0] if all(v == values[0] for v in values) else torch.tensor(values, dtype=torch.float64)


def initial_map(config, arm, table, task, *, compiled: bool | None = None) -> ExtendedKohonenMap:
    """The map's initial state of a run (13.8): ``config.shape`` sites per member, w_r on the
    table and A_r near the task's exact matrix with the relative error α, each member drawn from
    its own seed. The baselines start from it too."""
    lattice = ExtendedKohonenMap(config.shape, arm.n_joints, arm.n_joints, ensemble=config.ensemble,
                                 dtype=arm.dtype, device=arm.device, compiled=compiled)  # fmt: skip
    return lattice.initialize_(
        arm,
        table,
        alpha=member_parameter(config, "alpha"),
        generator=initial_generators(config.member_seeds()),
        matrix=task.initial_matrix(arm),
    )
