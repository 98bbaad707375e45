"""What each figure shows, computed from one member and drawn with :mod:`torch_ballistic.plots`.

A member is a single lattice (``ensemble=None``, e.g.
:meth:`ExtendedKohonenMap.member <torch_ballistic.lattice.ExtendedKohonenMap.member>`)
with the arm, the plant and the table it learned on; what an evaluation has
measured already (the site errors) is passed in rather than measured again.
Each function returns matplotlib figures by name, the name being the
TensorBoard tag after ``figures/``:

=================================  ===============================================
function                           figures
=================================  ===============================================
:func:`chapter_figures`            ``test_movements``, ``lattice_map``, ``error_surface``
                                   (the last two for 1- and 2-dimensional lattices)
:func:`gravity_figures`            ``gravity_error_surface``, ``free_flight`` (a simulated plant)
:func:`contact_figures`            ``test_forces``, ``compliant_path``, ``lattice_map``,
                                   ``error_surface`` (the compliant task)
:func:`sweep_figure`               ``sweep`` (a sweep's phase diagram, all members)
:func:`error_curves`               ``velocity_error_curves`` (Fig. 13.10, all members)
=================================  ===============================================

:class:`~torch_ballistic.dashboard.TensorBoardLogger` and ``docs/make_figures.py``
both draw with these. Within :func:`deferred` the member figures' functions return
:class:`Recipe` values instead (the data computed, nothing drawn), which :func:`draw` draws:
how the command hands its figures to a drawing process (:mod:`torch_ballistic.drawer`).
"""

from __future__ import annotations

import contextlib
import contextvars
import math
from collections.abc import Iterator, Mapping, Sequence
from typing import TYPE_CHECKING, Any, NamedTuple

import torch

from .canvas import check_table
from .metrics import COMPLIANT_FORCE, COMPLIANT_PATH, COMPLIANT_POINTS, site_errors
from .plants import free_flight, noiseless

if TYPE_CHECKING:
    from matplotlib.figure import Figure

    from .arm import Arm, Table
    from .lattice import ExtendedKohonenMap

__all__ = [
    "FLIGHT_TIME",
    "Recipe",
    "deferred",
    "draw",
    "chapter_data",
    "chapter_figures",
    "contact_figures",
    "error_curves",
    "free_flight_paths",
    "gravity_figures",
    "path_forces",
    "sweep_figure",
]


class Recipe(NamedTuple):
    """A figure not drawn yet: the :mod:`~torch_ballistic.plots` function's name and its arguments
    (CPU tensors, numbers, the table's edges): what a drawing process draws (:mod:`torch_ballistic.drawer`)."""

    function: str
    args: tuple
    kwargs: dict


_DEFERRED = contextvars.ContextVar("torch_ballistic_figures_deferred", default=False)


@contextlib.contextmanager
def deferred() -> Iterator[None]:
    """Within it, the member figures' functions return :class:`Recipe` values instead of figures
    (their data computed, nothing drawn); :func:`draw` draws one."""
    token = _DEFERRED.set(True)
    try:
        yield
    finally:
        _DEFERRED.reset(token)


def _portable(x: Any) -> Any:
    """x with tensors on the CPU and a table as its edges (an Area), recursively: picklable, small."""
    if isinstance(x, torch.Tensor):
        return x.detach().cpu()
    if isinstance(x, dict):
        return {k: _portable(v) for k, v in x.items()}
    if isinstance(x, (tuple, list)):
        return type(x)(_portable(v) for v in x)
    if hasattr(x, "x") and hasattr(x, "y") and hasattr(x, "z"):  # a Table: its edges alone
        return check_table(x)
    return x


def _draw(function: str, *args: Any, **kwargs: Any):
    """The figure of :mod:`~torch_ballistic.plots`' ``function(*args, **kwargs)``; within
    :func:`deferred` its :class:`Recipe`, and matplotlib is not imported."""
    if _DEFERRED.get():
        return Recipe(function, _portable(args), _portable(kwargs))
    return draw(Recipe(function, args, kwargs))


def draw(recipe: Recipe) -> Figure:
    """The figure of a :class:`Recipe` (imports matplotlib, with :mod:`~torch_ballistic.plots`)."""
    from . import plots

    return getattr(plots, recipe.function)(*recipe.args, **recipe.kwargs)


FLIGHT_TIME = 0.3  # [s] of free flight in figures/free_flight
FLIGHT_SPEED = 0.5  # [m/s] desired tip speed of its pulses
FLIGHT_SITES = (4, 6)  # the grid of sites whose paths it draws (every n-th along each lattice axis)


def _single(lattice: ExtendedKohonenMap, what: str) -> None:
    if lattice.ensemble is not None:
        raise ValueError(
            f"{what} takes a single lattice (ensemble=None), one member; got an ensemble of {lattice.ensemble}"
        )


@torch.no_grad()
def chapter_data(lattice: ExtendedKohonenMap, arm: Arm, errors: torch.Tensor | None = None) -> dict[str, torch.Tensor]:
    """What the chapter's figures show for one member: tip positions q(w_r) (R, 3) [m],
    the velocities (R, 3) [m/s] produced for desired +x and +y, τ = A_r u (13.4), and
    the site errors e_r (R,) (computed unless given), all on the CPU."""
    _single(lattice, "chapter_data")
    w, A = lattice.w, lattice.A  # (R, n), (R, n, 3)
    tips = arm.forward_kinematics(w)
    ex = torch.zeros(3, dtype=w.dtype, device=w.device)
    ex[0] = 1.0
    ey = ex.roll(1)
    v_x = arm.pulse_response(w, A @ ex)
    v_y = arm.pulse_response(w, A @ ey)
    if errors is None:
        errors = site_errors(lattice, arm)
    return {"tips": tips.cpu(), "v_x": v_x.cpu(), "v_y": v_y.cpu(), "errors": errors.cpu()}


def chapter_figures(
    lattice: ExtendedKohonenMap,
    arm: Arm,
    table: Table,
    what: str,
    errors: torch.Tensor | None = None,
) -> dict[str, Figure]:
    """The chapter's figures of one member: test movements (Figs 13.2, 13.4, 13.6, 13.9) and, for
    a 1- or 2-dimensional lattice, the lattice map (Figs 13.1, 13.3, 13.5) and the error surface
    (Figs 13.7, 13.8), titled "<figure> ``what``" (e.g. "after 500 trials").

    Args:
        lattice: one member (a single lattice); arm, table: those it learned on.
        errors: (R,) the site errors, as an evaluation measured them (else measured here).
    """
    d = chapter_data(lattice, arm, errors)
    figs = {"test_movements": _draw("test_movements", d["tips"], d["v_x"], d["v_y"], table,
                                    title=f"Test movements {what}")}  # fmt: skip
    if len(lattice.shape) <= 2:
        figs["lattice_map"] = _draw("lattice_map", d["tips"], lattice.shape, table, title=f"Lattice map {what}")
        figs["error_surface"] = _draw(
            "error_surface", d["tips"], d["errors"], lattice.shape, table, title=f"Error surface {what}"
        )
    return figs


@torch.no_grad()
def free_flight_paths(
    lattice: ExtendedKohonenMap, arm: Arm, pulse_duration: float
) -> dict[str, tuple[torch.Tensor, torch.Tensor]]:
    """figures/free_flight's data: for desired +y and +z velocities of FLIGHT_SPEED at a
    grid of sites, tip paths (S, T, 3) with the learned compensation and without.

    Args: lattice: one member (a single lattice); arm: its arm; pulse_duration: Δt [s].
    """
    _single(lattice, "free_flight_paths")
    d = len(lattice.shape)
    wanted = (*(1,) * max(0, d - 2), *FLIGHT_SITES)[-d:]  # sites per axis
    keep = torch.ones(lattice.n_sites, dtype=torch.bool, device=lattice.grid.device)
    for axis, (n, k) in enumerate(zip(lattice.shape, wanted, strict=True)):
        step = max(1, -(-n // k))
        keep &= lattice.grid[:, axis] % step == step // 2
    theta = lattice.w[keep.nonzero().reshape(-1).to(lattice.w.device)]
    S = theta.shape[0]
    # one batch: (+y, compensated), (+y, none), (+z, compensated), (+z, none)
    u = torch.zeros(4, S, 3, dtype=theta.dtype, device=theta.device)
    u[:2, :, 1] = FLIGHT_SPEED
    u[2:, :, 2] = FLIGHT_SPEED
    compensate = torch.tensor([True, False, True, False], device=theta.device).repeat_interleave(S)
    tips = free_flight(lattice, arm, theta.repeat(4, 1), u.reshape(-1, 3), flight_time=FLIGHT_TIME,
                       pulse_duration=pulse_duration, compensate=compensate)  # fmt: skip
    paths = tips.transpose(0, 1).reshape(4, S, -1, 3).cpu()  # (4, S, T, 3)
    return {"+y": (paths[0], paths[1]), "+z": (paths[2], paths[3])}


@torch.no_grad()
def gravity_figures(
    lattice: ExtendedKohonenMap, arm: Arm, table: Table, what: str, pulse_duration: float, flight: bool = True
) -> dict[str, Figure]:
    """The gravity error surface ‖g_r − g(w_r)‖ of one member (a 1- or 2-dimensional lattice)
    and, with ``flight``, its free flight (:func:`free_flight_paths`; pulses of ``pulse_duration`` [s])."""
    _single(lattice, "gravity_figures")
    figs: dict[str, Figure] = {}
    if len(lattice.shape) <= 2:
        w = lattice.w
        tips = arm.forward_kinematics(w).cpu()
        errors = (lattice.g - arm.gravity_torque(w)).norm(dim=-1).cpu()
        figs["gravity_error_surface"] = _draw(
            "error_surface",
            tips,
            errors,
            lattice.shape,
            table,
            title=f"Gravity error {what}",
            label=r"$\|g_r - g(w_r)\|$ [N·m]",
        )
    if flight:
        figs["free_flight"] = _draw(
            "free_flight",
            free_flight_paths(lattice, arm, pulse_duration),
            table,
            title=f"Free flight ({FLIGHT_TIME:g} s) {what}",
        )
    return figs


@torch.no_grad()
def contact_figures(
    lattice: ExtendedKohonenMap,
    arm: Arm,
    plant: Any,
    table: Table,
    what: str,
    errors: torch.Tensor,
    force_max: float,
    path_forces: Mapping[str, torch.Tensor],
) -> dict[str, Figure]:
    """The compliant-motion task's figures of one member: test forces (the forces produced for
    desired +x and −z of ``force_max``/2 at every site), the forces along the compliant path,
    and for a 1- or 2-dimensional lattice the lattice map and the error surface of
    ‖B_r − Jᵀ(w_r)‖_F (docs/science.md §8).

    Args:
        lattice: one member (a single lattice); arm, plant, table: those it learned on.
        errors: (R,) its site errors ‖B_r − Jᵀ(w_r)‖_F, as an evaluation measured them.
        force_max: F_max [N]; path_forces: ``{label: (P, 3) forces [N] along the path}``, as
            evaluations measured them.
    """
    _single(lattice, "contact_figures")
    (x0, y0), (x1, y1) = COMPLIANT_PATH
    positions = torch.linspace(0.0, ((x1 - x0) ** 2 + (y1 - y0) ** 2) ** 0.5, COMPLIANT_POINTS)
    force = 0.5 * force_max
    w, B, g = lattice.w, lattice.A, lattice.g
    tips = arm.forward_kinematics(w)
    fd = torch.zeros(2, 3, dtype=w.dtype, device=w.device)
    fd[0, 0], fd[1, 2] = force, -force
    f = noiseless(plant.pulse, w[:, None, :], g[:, None, :] + torch.einsum("rij,dj->rdi", B, fd))
    figs = {
        "test_forces": _draw("test_forces", tips.cpu(), f[:, 0].cpu(), f[:, 1].cpu(), force, table,
                             title=f"Test forces {what}"),
        "compliant_path": _draw("compliant_path", positions, COMPLIANT_FORCE, dict(path_forces),
                                title=f"Pressing f_d = {COMPLIANT_FORCE} N along a line across the table"),
    }  # fmt: skip
    if len(lattice.shape) <= 2:
        figs["lattice_map"] = _draw("lattice_map", tips.cpu(), lattice.shape, table, title=f"Lattice map {what}")
        figs["error_surface"] = _draw("error_surface", tips.cpu(), errors.cpu(), lattice.shape, table,
                                      title=f"Error surface {what}", label=r"$\|B_r - J^T(w_r)\|_F$")  # fmt: skip
    return figs


def path_forces(history: Sequence[Mapping[str, Any]], member: int, until: int) -> dict[str, torch.Tensor]:
    """The forces (P, 3) [N] along the compliant path that a run's evaluations measured for one
    member up to trial ``until``, by label ("after 500 trials"): :func:`contact_figures`' ``path_forces``."""
    return {
        f"after {h['trial']} trials": h["path_forces"][member]
        for h in history
        if h.get("path_forces") is not None and h["trial"] <= until
    }


def sweep_figure(config: Any, final_errors: Sequence[float], contact: bool = False) -> Figure:
    """The phase diagram of a sweep: the final error of every member (E,) against the swept
    values (figures/sweep); ``contact``: the errors are force errors / F_max."""
    errors = torch.tensor(final_errors, dtype=torch.float64).reshape(len(config.settings()), config.seeds)
    kw = {"quantity": r"final $\langle\|f - f_d\|\rangle / F_{max}$"} if contact else {}
    title = f"{config.preset}: {config.trials} trials, {config.seeds} seed(s) per setting"
    from . import plots

    return plots.sweep_figure(config.sweeps(), errors, title=title, **kw)


def error_curves(
    history: Sequence[Mapping[str, Any]], labels: Sequence[str], key: str, contact: bool = False
) -> Figure:
    """Fig. 13.10: the error ``key`` of every member against trials, one line per member
    labelled ``labels[k]``, from a run's history (its finite points: a member that diverged ends early)."""
    steps = [h["trial"] for h in history]
    curves = {}
    for k, lab in enumerate(labels):
        points = [(t, h[key][k]) for t, h in zip(steps, history, strict=True) if math.isfinite(h[key][k])]
        if points:
            curves[lab] = ([p[0] for p in points], [p[1] for p in points])
    title = "Force error ⟨‖f − f_d‖⟩ / F_max" if contact else "Velocity error ⟨‖v − u‖⟩ (Fig. 13.10)"
    from . import plots

    return plots.velocity_error_curves(curves, title=title)
