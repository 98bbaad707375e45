"""The registry of learners: what ``TrainConfig.learner`` names.

A learner is any object with the :class:`~torch_ballistic.tasks.Learner` protocol. Each
entry of :data:`LEARNERS` builds one for a run: ``factory(config, arm, table, task, *,
compiled)`` with the run's configuration, arm, working area and task, returning the
learner in its initial state, in the configuration's dtype and device, with one member per
ensemble member (``config.ensemble``). A new learner is a module with its class and
factory, and one line here.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

from .lattice import ExtendedKohonenMap
from .trials import initial_generators, member_parameter

__all__ = ["LEARNERS", "kohonen", "make_learner"]


def kohonen(config, arm, table, task, *, compiled: bool | None = None) -> ExtendedKohonenMap:
    """The chapter's learner: an extended Kohonen map of ``config.shape`` sites per member, its
    w_r on the table and A_r near the task's exact matrix with the relative error α (13.8),
    each member drawn from its own seed."""
    lattice = ExtendedKohonenMap(config.shape, arm.n_joints, arm.n_joints, ensemble=config.ensemble,
                                 dtype=arm.dtype, device=arm.device, compiled=compiled)  # fmt: skip
    return lattice.initialize_(
        arm,
        table,
        alpha=member_parameter(config, "alpha"),
        generator=initial_generators(config.member_seeds()),
        matrix=task.initial_matrix(arm),
    )


LEARNERS: dict[str, Callable[..., Any]] = {
    "kohonen": kohonen,
}
"""Learners by name: ``factory(config, arm, table, task, *, compiled) -> learner``."""


def make_learner(name: str, config, arm, table, task, *, compiled: bool | None = None):
    """The learner called ``name`` (one of :data:`LEARNERS`) for a run."""
    if name not in LEARNERS:
        raise ValueError(f"learner must be one of {', '.join(LEARNERS)}; got {name!r}")
    return LEARNERS[name](config, arm, table, task, compiled=compiled)
