"""The registry of learners: what ``TrainConfig.learner`` names.

A learner is any object with the :class:`~torch_ballistic.tasks.Learner` protocol. Each
entry of :data:`LEARNERS` builds one for a run: ``factory(config, arm, table, task, *,
compiled)`` with the run's configuration, arm, working area and task, returning the
learner in its initial state, in the configuration's dtype and device, with one member per
ensemble member (``config.ensemble``). A new learner is a module with its class and
factory, and one line here.

=========  ==================================================================================
``map``    the chapter's extended Kohonen map (:mod:`torch_ballistic.lattice`); ``kohonen`` is
           its former name, kept for the configurations and checkpoints that use it
``mlp``    a multilayer perceptron θ ↦ A(θ) trained by Adam on a replay buffer
           (:mod:`torch_ballistic.mlp`)
``lwr``    locally weighted ridge regression on the stored trials (:mod:`torch_ballistic.lwr`)
=========  ==================================================================================

The baselines start from the map's initial state of (13.8) (same α, same seeds) and learn
from the same training signal, A(θ) v ≈ τ after each trial (docs/science.md §11).
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

from .lattice import ExtendedKohonenMap
from .trials import initial_map

__all__ = ["LEARNERS", "kohonen", "mlp", "lwr", "make_learner"]


def kohonen(config, arm, table, task, *, compiled: bool | None = None) -> ExtendedKohonenMap:
    """The chapter's learner: the extended Kohonen map in its initial state
    (:func:`~torch_ballistic.trials.initial_map`), acting with ``config.readout``."""
    lattice = initial_map(config, arm, table, task, compiled=compiled)
    if config.readout == "winner" and config.readout_learning == "winner":
        return lattice
    ks = [int(k) or None for k in config.member_values("readout_k")]  # one per member (None: the default)
    return lattice.set_readout_(config.readout, ks, learning=config.readout_learning)


def mlp(config, arm, table, task, *, compiled: bool | None = None):
    """The multilayer perceptron baseline (:class:`torch_ballistic.mlp.MLPLearner`)."""
    from .mlp import build

    return build(config, arm, table, task)


def lwr(config, arm, table, task, *, compiled: bool | None = None):
    """Locally weighted ridge regression (:class:`torch_ballistic.lwr.LWRLearner`)."""
    from .lwr import build

    return build(config, arm, table, task)


LEARNERS: dict[str, Callable[..., Any]] = {
    "map": kohonen,
    "kohonen": kohonen,
    "mlp": mlp,
    "lwr": lwr,
}
"""Learners by name: ``factory(config, arm, table, task, *, compiled) -> learner``."""


def make_learner(name: str, config, arm, table, task, *, compiled: bool | None = None):
    """The learner called ``name`` (one of :data:`LEARNERS`) for a run."""
    if name not in LEARNERS:
        raise ValueError(f"learner must be one of {', '.join(LEARNERS)}; got {name!r}")
    return LEARNERS[name](config, arm, table, task, compiled=compiled)
