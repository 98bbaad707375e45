"""The learned holding torques of a lattice (docs/science.md §7): the gravity pair of the
:class:`~torch_ballistic.tasks.Learner` protocol, methods of
:class:`~torch_ballistic.lattice.ExtendedKohonenMap` (a mixin; the rule itself is
:func:`torch_ballistic.rule.gravity_` and the kernel ``gravity``)."""

from __future__ import annotations

import math

import torch
from torch import Tensor

from . import compiled as _compiled
from ._checks import check_values, is_real
from ._inputs import _at, _batch, _flat, _one, _param, _public, _ready, _search, _step, _values, _winner
from .compiled import to_numpy

__all__ = ["Holding"]


class Holding:
    """The gravity methods of the lattice: :meth:`hold_torque` and :meth:`update_gravity_`."""

    @torch.no_grad()
    def hold_torque(self, theta: Tensor, *, winner: Tensor | None = None) -> Tensor:
        """The learned holding torque g_s of the winning site [N·m] (docs/science.md §7).

        Args:
            theta: joint configurations θ [rad], as for :meth:`~torch_ballistic.lattice.ExtendedKohonenMap.winner`.
            winner: optionally their winners, as ``winner()`` returns them.

        Returns:
            g_s: (..., out_features) for a single lattice, (..., E, out_features) for an ensemble.
        """
        views = self._views()
        ready = views is not None and winner is None and _ready(self, views, (theta, self.in_features))
        if ready and (out := _compiled.hold(views, ready[0][:, None], None, self.out_features)) is not None:
            return torch.from_numpy(out[0, 0] if self.ensemble is None else out[:, 0])
        th = _batch(self, theta, "theta", self.in_features, "joint")
        batch = tuple(th.shape[1:-1])
        s = _winner(self, winner, batch)
        if views is not None:
            out = _compiled.hold(views, to_numpy(_flat(th)), s, self.out_features)
            if out is None:
                check_values({"theta": th}, {}, failed=True)
            return _public(self, torch.from_numpy(out).reshape(self._E, *batch, self.out_features))
        if s is None:
            _values({"theta": th}, {})
        return _public(self, _at(self, self._gE, _search(self, th) if s is None else s))

    def update_gravity_(self, theta: Tensor, drift: Tensor, *, hold_time: float, eps_out, sigma_out,
                        validate: bool = True, winner: Tensor | None = None) -> None:  # fmt: skip
        """One step of the learned gravity compensation, in place (docs/science.md §7,
        :func:`rule.gravity_`).

        The arm rests at θ holding g_s for T_h and drifts to the tip velocity v_h; then
        g* = g_s − ε′ A_s v_h / T_h and g_r ← g_r + h′_rs (g* − g_r): A_s estimates the M J⁻¹ that
        turns the drift into the torque missing (this project's rule). w and A are not changed.

        Args:
            theta: the trial's configuration θ [rad], one per member as for
                :meth:`~torch_ballistic.lattice.ExtendedKohonenMap.update_`.
            drift: the drift v_h [m/s], likewise with velocity_features.
            hold_time: T_h > 0 [s], a python number.
            eps_out, sigma_out: ε′, σ′ ≥ 0, python numbers (or, for an ensemble, tensors of
                shape (E,)).
            validate, winner: as for :meth:`~torch_ballistic.lattice.ExtendedKohonenMap.update_`.
                Nothing is written unless every check passes.
        """
        if not is_real(hold_time) or not 0 < hold_time < math.inf:  # comparisons only: traceable
            raise ValueError(f"hold_time must be a finite number > 0 [s]; got {hold_time!r}")
        views = self._views()
        ready = views is not None and winner is None and _ready(self, views, (theta, self.in_features),
                                                                     (drift, self.velocity_features))  # fmt: skip
        if ready and type(eps_out) is float and type(sigma_out) is float:
            if _compiled.gravity(views, *ready, [eps_out, sigma_out], 1.0 / hold_time, None, validate):
                return
        arrays = {"theta": _one(self, theta, "theta", self.in_features, "joint"),
                  "drift": _one(self, drift, "drift", self.velocity_features, "velocity")}  # fmt: skip
        params = {"eps_out": (_param(self, eps_out, "eps_out", None), None),
                  "sigma_out": (_param(self, sigma_out, "sigma_out", None), None)}  # fmt: skip
        s = _winner(self, winner, ())
        if views is None:
            _step(self, arrays, params, s, validate, 1.0 / float(hold_time))
        elif not _compiled.gravity(views, *map(to_numpy, arrays.values()), [x for x, _ in params.values()],
                                   1.0 / hold_time, s, validate):  # fmt: skip
            check_values(arrays, params, failed=True)
