"""What a run records: its evaluations and where its time went."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, ClassVar

import torch

__all__ = ["Evaluation", "Timing", "Block", "Statistics", "DIVERGED"]

DIVERGED = 1e10
"""A member whose lattice or readings reach this size (or are not finite) has diverged: it is
frozen and its measures are NaN from then on."""


@dataclass
class Evaluation:
    """What :class:`~torch_ballistic.training.Trainer` measures every ``eval_every`` trials
    (per member). The site measures are the lattice's (None for another learner);
    ``table_velocity_error`` is every learner's."""

    trial: int
    velocity_error: torch.Tensor | None  # (E,) ⟨‖v − u‖⟩ over sites and unit directions (None: compliant task)
    site_errors: torch.Tensor | None  # (E, R) e_r (compliant task: ‖B_r − Jᵀ(w_r)‖_F)
    train_velocity_error: torch.Tensor | None  # (E,) mean ‖v − u‖ (‖f − f_d‖ / F_max) of the trials since the last one
    skipped: torch.Tensor  # (E,) trials skipped so far by the ‖v‖² rule
    schedule: dict[str, torch.Tensor]  # eps, eps_out, sigma, sigma_out (E,) at this trial
    quantization_error: torch.Tensor | None = None  # (E,) ⟨‖θ − w_s‖⟩ [rad] (every map_every trials)
    topographic_error: torch.Tensor | None = None  # (E,) fraction of points whose two best sites are apart
    # on a simulated plant, every plant_every trials (docs/science.md §7):
    gravity_error: torch.Tensor | None = None  # (E,) ⟨‖g_r − g(w_r)‖⟩ [N·m]
    drift: torch.Tensor | None = None  # (E,) ⟨‖v_h‖⟩ holding g_r at w_r [m/s]
    plant_velocity_error: torch.Tensor | None = None  # (E,) ⟨‖v − u‖⟩ with v from the plant
    # on the contact plant (docs/science.md §8), every evaluation:
    force_error: torch.Tensor | None = None  # (E,) ⟨‖f − f_d‖⟩ / F_max
    zero_force_error: torch.Tensor | None = None  # (E,) ⟨‖f₀‖⟩ [N] holding g_r
    path_forces: torch.Tensor | None = None  # (E, P, 3) forces along the compliant path [N] (figure trials)
    saturated: torch.Tensor | None = None  # (E,) fraction of the trials since the last one whose command hit an
    # effort limit (a simulated plant on an arm whose URDF gives limits; else None)
    table_velocity_error: torch.Tensor | None = None  # (E,) ⟨‖v − u‖⟩ over fixed table configurations (any
    # learner, ballistic tasks)

    MEASURES: ClassVar[tuple[str, ...]] = (
        "velocity_error", "force_error", "zero_force_error", "quantization_error", "topographic_error",
        "gravity_error", "drift", "plant_velocity_error", "table_velocity_error",
    )  # fmt: skip
    """The (E,) measures, each None where it was not taken."""

    def record(self) -> dict[str, Any]:
        """This evaluation as an entry of a trainer's history: python numbers, lists over members."""

        def listed(x):
            return None if x is None else x.tolist()

        errors = self.site_errors
        return {
            "trial": self.trial,
            **{name: listed(getattr(self, name)) for name in self.MEASURES},
            "path_forces": listed(self.path_forces),
            "site_error_mean": None if errors is None else errors.mean(-1).tolist(),
            "site_error_max": None if errors is None else errors.amax(-1).tolist(),
            "train_velocity_error": listed(self.train_velocity_error),
            "saturated": listed(self.saturated),
            "skipped": self.skipped.tolist(),
        }


@dataclass
class Timing:
    startup: float = 0.0
    loop: float = 0.0
    physics: float = 0.0
    evaluation: float = 0.0  # includes plant_evaluation
    plant_evaluation: float = 0.0
    logging: float = 0.0


@dataclass
class Block:
    """The current block of physics: trials [start, start + len) of the stream."""

    start: int  # first trial of the block
    stream_state: list[torch.Tensor]  # the trial stream's state before the block was drawn
    data: dict[str, torch.Tensor] | None = None  # theta, u, P (linear plant), noise, v, skipped; trial-first


@dataclass
class Statistics:
    """Training statistics: the block's trials [counted_until, trial) are not yet counted."""

    skipped: torch.Tensor  # (E,) trials with ‖v‖² ≤ 1e-12 so far
    since_eval: torch.Tensor  # (E,) Σ ‖v − u‖ since the last evaluation
    since_count: int = 0  # … over this many trials
    counted_until: int = 0
    since_saturated: torch.Tensor | None = None  # (E,) trials since the last evaluation whose command saturated
