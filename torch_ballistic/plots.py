"""Figures of the chapter: lattice maps, test movements, error surfaces, learning curves.

Every function builds a fresh :class:`matplotlib.figure.Figure` with its own Agg
canvas and never touches ``matplotlib.pyplot``, so plotting is headless and safe
from several threads at once (one figure per thread). Such figures are not
registered anywhere global: they are freed as soon as the caller drops the last
reference, and there is nothing to ``close``.

Inputs may be torch tensors (any device, with or without grad) or anything
:func:`numpy.asarray` accepts. Positions are in metres in the arm's base frame:
origin at the base, the xy-plane is the table (docs/science.md §1).

=============================  ==================================================
function                       reproduces
=============================  ==================================================
:func:`lattice_map`            Figs 13.1, 13.3, 13.5 (tips q(w_r), lattice links)
:func:`test_movements`         Figs 13.2, 13.4, 13.6, 13.9 (responses to +x, +y)
:func:`error_surface`          Figs 13.7, 13.8 (e_r above the working surface)
:func:`velocity_error_curves`  Fig 13.10 (⟨‖v − u‖⟩ vs number of trials)
=============================  ==================================================

The checks of the inputs, the headless figure and its output (:func:`figure_to_array`,
:func:`save_figure`) are in :mod:`torch_ballistic.canvas`.  Nothing here uses
``matplotlib.pyplot`` (nor does the package import it: ``import torch_ballistic``
imports no matplotlib at all; this module does, as the figures are drawn).
"""

from __future__ import annotations

import warnings
from collections.abc import Iterable, Mapping, Sequence
from typing import Any

import matplotlib
import numpy as np
from matplotlib import ticker
from matplotlib.collections import LineCollection
from matplotlib.figure import Figure
from matplotlib.lines import Line2D
from mpl_toolkits.mplot3d import art3d

from .canvas import (
    COLOR_BASE,
    COLOR_LATTICE,
    COLOR_TABLE,
    COLOR_X,
    COLOR_Y,
    FIGSIZE_CURVES,
    FIGSIZE_SURFACE,
    FIGSIZE_TABLE,
    as_array,
    check_points,
    check_shape,
    check_table,
    check_tips,
    draw_table_and_base,
    frame_table_axes,
    new_figure,
)
from .canvas import figure_to_array as figure_to_array
from .canvas import lattice_links as lattice_links
from .canvas import save_figure as save_figure

__all__ = [
    "compliant_path",
    "error_surface",
    "free_flight",
    "figure_to_array",
    "lattice_links",
    "lattice_map",
    "save_figure",
    "sweep_figure",
    "test_forces",
    "test_movements",
    "velocity_error_curves",
]

ERROR_LABEL = r"$e_r = \|A_r - A(w_r)\|_F$"
VELOCITY_ERROR_LABEL = r"$\langle\|v - u\|\rangle$"


def lattice_map(
    tips: Any,
    shape: Sequence[int],
    table: Any = None,
    title: str | None = None,
) -> Figure:
    """Tip positions of the lattice sites, joined along lattice neighbours (Figs 13.1/13.3/13.5).

    Args:
        tips: (R, 3) or (R, 2) tip positions q(w_r) [m], sites row-major over ``shape``.
        shape: lattice shape, (n, m) with R = n·m, or (R,) for a chain (drawn as a polyline).
        table: working area with ``x = (xmin, xmax)``, ``y = (ymin, ymax)`` [m];
            default the chapter's table x ∈ [−0.25, 0.25], y ∈ [0.10, 0.90].
        title: axes title.

    Returns:
        A Figure (Agg canvas) with one axes holding a LineCollection of the
        n(m − 1) + m(n − 1) neighbour links, the sites as dots, the table outline and
        the base at the origin.

    Raises:
        ValueError: on a bad ``shape``, ``tips`` not (R, 2|3) with R = prod(shape),
            non-finite tips or a malformed ``table``.
    """
    dims = check_shape(shape)
    xy = check_tips(tips, dims)
    area = check_table(table)

    fig = new_figure(FIGSIZE_TABLE, left=0.17, right=0.96, bottom=0.1, top=0.94)
    ax = fig.add_subplot()
    draw_table_and_base(ax, area)
    links = lattice_links(dims)
    segments = xy[links]  # (L, 2 ends, 2 coordinates)
    ax.add_collection(LineCollection(segments, colors=COLOR_LATTICE, linewidths=0.8, label="lattice links"))
    ax.scatter(xy[:, 0], xy[:, 1], s=6, color=COLOR_LATTICE, zorder=3, label="sites")
    frame_table_axes(ax, area, xy, title)
    return fig


def test_movements(
    tips: Any,
    v_x: Any,
    v_y: Any,
    table: Any = None,
    title: str | None = None,
    scale: float = 0.03,
) -> Figure:
    """Tip velocities produced for desired velocities along +x and +y (Figs 13.2/13.4/13.6/13.9).

    Only the components in the table plane are drawn. A perfect response is an
    arrow of length ``scale`` pointing along +x (red) and +y (blue) at every site.

    Args:
        tips: (R, 3) or (R, 2) tip positions q(w_r) [m], where the arrows start.
        v_x: (R, 3) or (R, 2) tip velocity [m/s] at each site for the desired u = +x.
        v_y: (R, 3) or (R, 2) tip velocity [m/s] at each site for the desired u = +y.
        table: working area, as in :func:`lattice_map`.
        title: axes title.
        scale: arrow length [m] per unit velocity [m/s], > 0.

    Returns:
        A Figure with one axes holding two Quiver collections of R arrows each
        (labels "desired +x", "desired +y"), the sites, the table and the base.

    Raises:
        ValueError: on shapes other than (R, 2|3) for all three arrays with the same R,
            non-finite values, a non-positive ``scale`` or a malformed ``table``.
    """
    xy = check_points(tips, "tips")
    num = len(xy)
    vx = check_points(v_x, "v_x", num)
    vy = check_points(v_y, "v_y", num)
    if not (np.isfinite(scale) and scale > 0):
        raise ValueError(f"scale must be a positive number of metres per m/s; got {scale!r}")
    area = check_table(table)

    fig = new_figure(FIGSIZE_TABLE, left=0.17, right=0.96, bottom=0.17, top=0.94)
    ax = fig.add_subplot()
    draw_table_and_base(ax, area)
    ax.scatter(xy[:, 0], xy[:, 1], s=2, color="0.6", zorder=2)
    quiver_style = dict(
        angles="xy",
        scale_units="xy",
        scale=1.0 / scale,
        width=0.004,
        headwidth=3.5,
        headlength=4.0,
        headaxislength=3.5,
        zorder=3,
    )
    ax.quiver(*xy.T, *vx.T, color=COLOR_X, label="desired +x", **quiver_style)
    ax.quiver(*xy.T, *vy.T, color=COLOR_Y, label="desired +y", **quiver_style)
    frame_table_axes(ax, area, xy, title)
    fig.legend(
        handles=[
            Line2D([], [], color=COLOR_X, linewidth=2, label="desired +x"),
            Line2D([], [], color=COLOR_Y, linewidth=2, label="desired +y"),
        ],
        loc="lower center",
        bbox_to_anchor=(0.5, 0.01),
        ncols=3,
        fontsize=9,
        frameon=False,
        title=f"arrows: {scale:g} m per 1 m/s",
        title_fontsize=8,
    )
    return fig


test_movements.__test__ = False  # not a pytest test despite its name


def error_surface(
    tips: Any,
    errors: Any,
    shape: Sequence[int],
    table: Any = None,
    title: str | None = None,
    label: str = ERROR_LABEL,
) -> Figure:
    """Site errors as a surface above the working surface (Figs 13.7/13.8).

    The height above each site's tip position is e_r = ‖A_r − A(w_r)‖_F; the mesh
    follows the lattice's own connectivity, so a disordered map shows as a folded
    mesh. The table outline and the base are drawn at z = 0 without entering the
    data limits, so the axes' z data range is exactly [min e_r, max e_r].

    Args:
        tips: (R, 3) or (R, 2) tip positions q(w_r) [m], sites row-major over ``shape``.
        errors: (R,) site errors e_r [kg·m] (or an array of shape ``shape``).
        shape: lattice shape (n, m) or (R,) (a chain: drawn as a 3-D polyline).
        table: working area, as in :func:`lattice_map`.
        title: axes title.
        label: the quantity's axis label (default e_r; e.g. the gravity error).

    Returns:
        A Figure with one 3-D axes (z from 0 to above max e_r) and a colour bar of e_r.

    Raises:
        ValueError: on a bad ``shape``, ``tips`` not (R, 2|3), ``errors`` not (R,),
            non-finite values or a malformed ``table``.
    """
    dims = check_shape(shape)
    xy = check_tips(tips, dims)
    num = len(xy)
    err = as_array(errors, "errors")
    if err.shape not in ((num,), dims):
        raise ValueError(
            f"errors must have shape ({num},) (one e_r per site, R = prod(shape) = {num}); got {tuple(err.shape)}"
        )
    err = err.reshape(-1)
    area = check_table(table)

    fig = new_figure(FIGSIZE_SURFACE)
    ax = fig.add_axes((0.14, 0.07, 0.84, 0.86), projection="3d")
    lo, hi = float(err.min()), float(err.max())
    norm_kw = dict(cmap="viridis", vmin=lo, vmax=hi if hi > lo else lo + 1.0)

    if len(dims) == 2:
        grid_x, grid_y, grid_z = (a.reshape(dims) for a in (xy[:, 0], xy[:, 1], err))
        mappable = ax.plot_surface(
            grid_x,
            grid_y,
            grid_z,
            rstride=1,
            cstride=1,
            edgecolor="0.15",
            linewidth=0.3,
            alpha=0.9,
            antialiased=True,
            **norm_kw,
        )
    else:
        ax.plot(xy[:, 0], xy[:, 1], err, color="0.15", linewidth=0.8)
        mappable = ax.scatter(xy[:, 0], xy[:, 1], err, c=err, s=8, depthshade=False, **norm_kw)

    (x0, x1), (y0, y1) = area
    outline = [(x0, y0, 0.0), (x1, y0, 0.0), (x1, y1, 0.0), (x0, y1, 0.0), (x0, y0, 0.0)]
    ax.add_collection3d(
        art3d.Line3DCollection([outline], colors=COLOR_TABLE, linewidths=1.2, label="table", zorder=0),
        autolim=False,
    )
    base = Line2D([0.0], [0.0], marker="^", markersize=8, color=COLOR_BASE, label="base")
    ax.add_line(base)
    art3d.line_2d_to_3d(base, zs=0.0)
    ax.text(0.04, 0.0, 0.0, "base", fontsize=9, verticalalignment="center")

    xs = np.concatenate([xy[:, 0], [x0, x1, 0.0]])
    ys = np.concatenate([xy[:, 1], [y0, y1, 0.0]])
    ax.set_xlim(xs.min(), xs.max())
    ax.set_ylim(ys.min(), ys.max())
    ax.set_zlim(0.0, hi * 1.05 if hi > 0 else 1.0)
    ax.set_box_aspect((np.ptp(xs), np.ptp(ys), 0.6 * max(np.ptp(xs), np.ptp(ys))))
    ax.view_init(elev=30, azim=-60)
    ax.set_xlabel("x [m]")
    ax.set_ylabel("y [m]")
    ax.set_zlabel(label, labelpad=6)
    fig.colorbar(mappable, cax=fig.add_axes((0.07, 0.22, 0.025, 0.5)), location="left")
    if title is not None:
        ax.set_title(title)
    return fig


def free_flight(
    paths: Mapping[str, tuple[Any, Any]],
    table: Any = None,
    title: str | None = None,
) -> Figure:
    """Tip paths in free flight after pulses, side view of the table (y horizontal, z up).

    Args:
        paths: ``{label: (compensated (S, T, 3), uncompensated (S, T, 3))}``: per
            desired direction (e.g. "+y", "+z"), the tip positions [m] of S paths over
            T times, with the learned holding torque and without one.
        table: working area, as in :func:`lattice_map` (drawn as the line z = its z).
        title: the figure's title.

    Returns:
        A Figure with one axes per entry of ``paths``: solid lines with compensation,
        dashed without, a dot at each start.
    """
    if not isinstance(paths, Mapping) or not paths:
        raise ValueError("paths must map a label to (compensated, uncompensated) tip paths; got none")
    area = check_table(table)
    z_table = float(getattr(table, "z", 0.0)) if table is not None else 0.0
    panels = []
    for label, pair in paths.items():
        if not (isinstance(pair, Sequence) and len(pair) == 2):
            raise ValueError(f"paths[{label!r}] must be a pair (compensated, uncompensated); got {pair!r:.80}")
        a, b = (as_array(x, f"paths[{label!r}]") for x in pair)
        if a.ndim != 3 or a.shape[-1] != 3 or b.shape != a.shape:
            raise ValueError(
                f"paths[{label!r}] must be two arrays of one shape (S, T, 3); got {tuple(a.shape)}, {tuple(b.shape)}"
            )
        panels.append((str(label), a, b))
    fig = new_figure((4.2 * len(panels), 4.2), left=0.09, right=0.98, bottom=0.12, top=0.86, wspace=0.25)
    (_, _), (y0, y1) = area
    everything = np.concatenate([np.concatenate([a, b]).reshape(-1, 3) for _, a, b in panels])
    lo = min(float(everything[:, 2].min()), z_table) - 0.05
    hi = max(float(everything[:, 2].max()), 0.5) + 0.05
    for k, (label, a, b) in enumerate(panels):
        ax = fig.add_subplot(1, len(panels), k + 1)
        ax.plot([y0, y1], [z_table, z_table], color=COLOR_TABLE, linewidth=3, solid_capstyle="butt", label="table")
        ax.plot([0.0], [z_table], marker="^", markersize=9, color=COLOR_BASE, linestyle="")
        for path in b:
            ax.plot(path[:, 1], path[:, 2], color=COLOR_X, linestyle="--", linewidth=0.9)
        for path in a:
            ax.plot(path[:, 1], path[:, 2], color=COLOR_Y, linewidth=1.2)
        ax.plot(a[:, 0, 1], a[:, 0, 2], "k.", markersize=4)
        ax.plot([], [], color=COLOR_Y, label="learned compensation")
        ax.plot([], [], color=COLOR_X, linestyle="--", label="none")
        ax.set_xlim(min(-0.05, float(everything[:, 1].min()) - 0.05), max(y1, float(everything[:, 1].max())) + 0.05)
        ax.set_ylim(lo, hi)
        ax.set_aspect("equal", adjustable="box")
        ax.set_xlabel("y [m]")
        ax.set_ylabel("z [m]")
        ax.set_title(f"desired velocity {label}", fontsize=10)
        if k == 0:
            ax.legend(loc="upper left", fontsize=8, frameon=False)
    if title is not None:
        fig.suptitle(title, fontsize=11)
    return fig


def test_forces(
    tips: Any,
    f_x: Any,
    f_z: Any,
    force: float,
    table: Any = None,
    title: str | None = None,
    scale: float = 0.02,
) -> Figure:
    """Contact forces produced for desired forces along +x and −z (compliant motion, like
    the chapter's test movements).

    Left, the table seen from above: the force produced for the desired ``force`` · (+x)
    at each site's tip position (its x–y components). Right, the side view (y
    horizontal, z up): the force produced for ``force`` · (−z) (its y–z components). A
    perfect response is the same arrow at every site.

    Args:
        tips: (R, 3) tip positions q(w_r) [m].
        f_x, f_z: (R, 3) the forces produced [N].
        force: the desired force's magnitude [N] (for the legend).
        table: working area, as in :func:`lattice_map`.
        title: the figure's title.
        scale: arrow length [m] per N, > 0.
    """
    xyz = as_array(tips, "tips")
    num = len(xyz)
    fx, fz = (as_array(f, name) for f, name in ((f_x, "f_x"), (f_z, "f_z")))
    for name, a in (("tips", xyz), ("f_x", fx), ("f_z", fz)):
        if a.shape != (num, 3):
            raise ValueError(f"{name} must have shape ({num}, 3) (R sites, x y z); got {tuple(a.shape)}")
    if not (np.isfinite(scale) and scale > 0):
        raise ValueError(f"scale must be a positive number of metres per N; got {scale!r}")
    area = check_table(table)
    quiver_style = dict(angles="xy", scale_units="xy", scale=1.0 / scale, width=0.005, headwidth=3.5,
                        headlength=4.0, headaxislength=3.5, zorder=3)  # fmt: skip
    fig = new_figure((9.0, 5.2), left=0.08, right=0.98, bottom=0.16, top=0.88, wspace=0.28)
    ax = fig.add_subplot(1, 2, 1)
    draw_table_and_base(ax, area)
    ax.scatter(xyz[:, 0], xyz[:, 1], s=2, color="0.6", zorder=2)
    ax.quiver(xyz[:, 0], xyz[:, 1], fx[:, 0], fx[:, 1], color=COLOR_X, **quiver_style)
    ends = np.concatenate([xyz[:, :2], xyz[:, :2] + scale * fx[:, :2]])
    frame_table_axes(ax, area, ends, f"desired {force:g} N along +x (from above)")
    ax = fig.add_subplot(1, 2, 2)
    (_, _), (y0, y1) = area
    ax.plot([y0, y1], [0.0, 0.0], color=COLOR_TABLE, linewidth=3, solid_capstyle="butt")
    ax.scatter(xyz[:, 1], xyz[:, 2], s=2, color="0.6", zorder=2)
    ax.quiver(xyz[:, 1], xyz[:, 2], fz[:, 1], fz[:, 2], color=COLOR_Y, **quiver_style)
    reach = scale * max(float(np.abs(fz[:, 2]).max()), force)
    ax.set_xlim(min(0.0, y0) - 0.05, y1 + 0.05)
    ax.set_ylim(-reach - 0.05, 0.1)
    ax.set_aspect("equal", adjustable="box")
    ax.set_xlabel("y [m]")
    ax.set_ylabel("z [m]")
    ax.set_title(f"desired {force:g} N along −z (side view)", fontsize=10)
    fig.text(0.5, 0.02, f"arrows: {scale:g} m per N", ha="center", fontsize=8)
    if title is not None:
        fig.suptitle(title, fontsize=11)
    return fig


test_forces.__test__ = False  # not a pytest test despite its name


def compliant_path(
    positions: Any,
    desired: Any,
    produced: Mapping[str, Any],
    title: str | None = None,
) -> Figure:
    """Desired and produced contact force along a path of tip positions (compliant motion).

    Args:
        positions: (P,) where along the path each point lies [m].
        desired: (3,) the desired force f_d [N].
        produced: ``{label: (P, 3) forces [N]}``, e.g. one entry per number of trials.
        title: the figure's title.

    Returns:
        A Figure with three axes (f_x, f_y, f_z against the position), the desired
        component dashed, one line per entry of ``produced``.
    """
    s = as_array(positions, "positions")
    fd = as_array(desired, "desired").reshape(-1)
    if s.ndim != 1 or fd.shape != (3,):
        raise ValueError(f"positions must be (P,) and desired (3,); got {tuple(s.shape)} and {tuple(fd.shape)}")
    curves = []
    for label, f in produced.items():
        f = as_array(f, f"produced[{label!r}]")
        if f.shape != (len(s), 3):
            raise ValueError(f"produced[{label!r}] must have shape ({len(s)}, 3); got {tuple(f.shape)}")
        curves.append((str(label), f))
    if not curves:
        raise ValueError("produced must hold at least one (label, forces) entry; got none")
    fig = new_figure((9.0, 3.6), left=0.07, right=0.98, bottom=0.16, top=0.82, wspace=0.3)
    colors = ["0.65", "tab:orange", "tab:blue", "tab:green", "tab:red", "tab:purple"]
    for i, comp in enumerate("xyz"):
        ax = fig.add_subplot(1, 3, i + 1)
        ax.axhline(fd[i], color="black", linestyle="--", linewidth=1.0, label="desired")
        for k, (label, f) in enumerate(curves):
            ax.plot(s, f[:, i], color=colors[k % len(colors)], linewidth=1.3, label=label)
        ax.set_xlabel("position along the path [m]")
        ax.set_title(f"$f_{comp}$ [N]", fontsize=10)
        lo = min(float(fd[i]), *(float(f[:, i].min()) for _, f in curves))
        hi = max(float(fd[i]), *(float(f[:, i].max()) for _, f in curves))
        pad = max(0.5, 0.1 * (hi - lo))
        ax.set_ylim(lo - pad, hi + pad)
        if i == 0:
            ax.legend(fontsize=7, frameon=False)
    if title is not None:
        fig.suptitle(title, fontsize=11)
    return fig


def sweep_figure(
    sweeps: Sequence[tuple[str, Sequence[float]]],
    errors: Any,
    title: str | None = None,
    quantity: str = r"final $\langle\|v - u\|\rangle$",
) -> Figure:
    """Where learning succeeds: the final error of a sweep against its settings.

    Args:
        sweeps: the swept fields and their values, ``[(field, values), …]`` (the settings
            are their cross product, the first field varying slowest).
        errors: (settings, seeds) the final error of every member, settings in that order;
            NaN for a member that diverged (a setting whose seeds all did is marked so).
        title: axes title.
        quantity: what ``errors`` measures (the colour bar's or the y axis's label).

    Returns:
        One swept field: the median over seeds against the value (log axes where all
        values are positive), the seeds' range shaded and each seed a dot. Two or more: a
        heat map of the median over seeds (and over the fields after the first two) for
        the first two fields, a logarithmic colour scale, the value printed in each cell.
    """
    from matplotlib.colors import LogNorm

    sweeps = [(str(f), [float(v) for v in values]) for f, values in sweeps]
    if not sweeps:
        raise ValueError("sweeps must name at least one swept field; got none")
    shape = [len(v) for _, v in sweeps]
    err = as_array(errors, "errors", finite=False)
    n_settings = int(np.prod(shape))
    if err.ndim != 2 or err.shape[0] != n_settings:
        raise ValueError(
            f"errors must have shape ({n_settings}, seeds) (one row per setting of {shape}); got {tuple(err.shape)}"
        )
    err = np.where(np.isfinite(err), err, np.nan)  # members that diverged: NaN, left out
    if np.any(err[np.isfinite(err)] <= 0):
        raise ValueError("errors must be > 0 (logarithmic scale)")
    if not np.isfinite(err).any():
        raise ValueError("errors has no finite value (every member diverged)")
    fig = new_figure(FIGSIZE_CURVES, left=0.15, right=0.95, bottom=0.13, top=0.9)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)  # settings where every seed diverged: NaN
        med_all = np.nanmedian(err, axis=1)
        lo_all, hi_all = np.nanmin(err, axis=1), np.nanmax(err, axis=1)
    if len(sweeps) == 1:
        field, values = sweeps[0]
        order = np.argsort(values)
        x = np.asarray(values)[order]
        med, lo, hi, e = med_all[order], lo_all[order], hi_all[order], err[order]
        ax = fig.add_subplot()
        ok = np.isfinite(med)
        ax.fill_between(x[ok], lo[ok], hi[ok], color=COLOR_Y, alpha=0.2, label="range over seeds")
        for j in range(e.shape[1]):
            ax.plot(x, e[:, j], ".", color=COLOR_Y, markersize=5, alpha=0.7)
        ax.plot(x[ok], med[ok], "-o", color=COLOR_Y, label=f"median of {err.shape[1]} seed(s)")
        for xv in x[~ok]:
            ax.axvline(xv, color=COLOR_X, linestyle=":", linewidth=1.0)
            ax.text(xv, 0.98, "diverged", transform=ax.get_xaxis_transform(), rotation=90, va="top", fontsize=7)
        if np.all(x > 0):
            ax.set_xscale("log")
            ax.set_xticks(x)
            ax.set_xticklabels([f"{v:g}" for v in x])
            ax.minorticks_off()
        ax.set_yscale("log")
        ax.set_xlabel(field)
        ax.set_ylabel(quantity)
        ax.grid(True, alpha=0.3)
        ax.legend(fontsize=8, frameon=False)
    else:
        (f0, v0), (f1, v1) = sweeps[0], sweeps[1]
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", RuntimeWarning)
            grid = np.nanmedian(err.reshape(len(v0), len(v1), -1), axis=2)  # over the rest and the seeds
        fig.set_size_inches(FIGSIZE_CURVES[0] + 1.0, FIGSIZE_CURVES[1])
        ax = fig.add_subplot()
        fig.subplots_adjust(left=0.13, right=0.8)
        finite = grid[np.isfinite(grid)]
        lo, hi = float(finite.min()), max(float(finite.max()), float(finite.min()) * 1.01)
        cmap = matplotlib.colormaps["viridis_r"].with_extremes(bad="0.8")  # grey: every seed diverged
        image = ax.imshow(np.ma.masked_invalid(grid), origin="lower", aspect="auto", cmap=cmap,
                          norm=LogNorm(vmin=lo, vmax=hi))  # fmt: skip
        for i in range(len(v0)):
            for j in range(len(v1)):
                value = grid[i, j]
                if not np.isfinite(value):
                    ax.text(j, i, "diverged", ha="center", va="center", fontsize=7, color="black")
                    continue
                dark = np.log(value / lo) < 0.5 * np.log(max(hi / lo, 1.0001))
                ax.text(
                    j, i, f"{value:.3g}", ha="center", va="center", fontsize=8, color="white" if not dark else "black"
                )
        ax.set_xticks(range(len(v1)))
        ax.set_xticklabels([f"{v:g}" for v in v1])
        ax.set_yticks(range(len(v0)))
        ax.set_yticklabels([f"{v:g}" for v in v0])
        ax.set_xlabel(f1)
        ax.set_ylabel(f0)
        bar = fig.colorbar(image, cax=fig.add_axes((0.83, 0.13, 0.025, 0.77)))
        rest = "" if len(sweeps) == 2 else " and " + ", ".join(f for f, _ in sweeps[2:])
        bar.set_label(f"{quantity}, median over seeds{rest}", fontsize=8)
    if title is not None:
        ax.set_title(title, fontsize=10)
    return fig


def _group_of(label: str) -> str:
    """Ensemble members "<group> seed <k>" share the group's colour."""
    return label.partition(" seed")[0]


def _plain_log_label(value: float, _position: Any = None) -> str:
    """'0.03' rather than '3 × 10⁻²', and only for 1, 2, 3, 5 × 10^k."""
    if not value > 0:
        return ""
    mantissa = value / 10.0 ** np.floor(np.log10(value))
    return f"{value:g}" if any(np.isclose(mantissa, (1.0, 2.0, 3.0, 5.0, 10.0))) else ""


def velocity_error_curves(
    curves: Mapping[str, tuple[Any, Any]] | Iterable[tuple[str, Any, Any]],
    title: str | None = None,
    logy: bool = True,
) -> Figure:
    """Mean velocity error ⟨‖v − u‖⟩ against the number of trials, one line per run (Fig 13.10).

    Runs whose labels agree up to " seed" (e.g. "σ′_i=0.5 seed 0", "σ′_i=0.5 seed 1")
    are members of one ensemble: they share a colour and one legend entry.

    Args:
        curves: ``{label: (steps (T,), errors (T,))}`` or a list of
            ``(label, steps (T,), errors (T,))``; T may differ between runs.
        title: axes title.
        logy: logarithmic error axis (then all errors must be > 0).

    Returns:
        A Figure with one axes holding one Line2D per run, labelled with the run's label.

    Raises:
        ValueError: on no curves, steps/errors not 1-D of one length, non-finite values
            or, with ``logy``, non-positive errors.
    """
    if isinstance(curves, Mapping):
        items = []
        for label, pair in curves.items():
            if not (isinstance(pair, Sequence) and len(pair) == 2):
                raise ValueError(f"curves[{label!r}] must be a pair (steps (T,), errors (T,)); got {pair!r:.80}")
            items.append((label, *pair))
    else:
        items = list(curves)
        for k, item in enumerate(items):
            if not (isinstance(item, Sequence) and len(item) == 3):
                raise ValueError(f"curves[{k}] must be a triple (label, steps (T,), errors (T,)); got {item!r:.80}")
    if not items:
        raise ValueError("curves must hold at least one (label, steps, errors) run; got none")

    runs = []
    for label, steps, errors in items:
        label = str(label)
        t = as_array(steps, f"steps of curve {label!r}")
        e = as_array(errors, f"errors of curve {label!r}")
        if t.ndim != 1 or e.shape != t.shape or len(t) == 0:
            raise ValueError(
                f"curve {label!r} must have steps and errors of the same shape (T,), T ≥ 1; "
                f"got steps {tuple(t.shape)} and errors {tuple(e.shape)}"
            )
        if logy and np.any(e <= 0):
            raise ValueError(
                f"errors of curve {label!r} must be > 0 for logy=True; got min {e.min():g} "
                f"(pass logy=False to plot them on a linear axis)"
            )
        runs.append((label, t, e))

    groups = list(dict.fromkeys(_group_of(label) for label, _, _ in runs))
    colors = [f"C{k % 10}" for k in range(len(groups))]
    color_of = dict(zip(groups, colors, strict=True))
    members = {g: sum(_group_of(label) == g for label, _, _ in runs) for g in groups}

    fig = new_figure(FIGSIZE_CURVES, left=0.13, right=0.97, bottom=0.12, top=0.92)
    ax = fig.add_subplot()
    handles = {}
    for label, t, e in runs:
        group = _group_of(label)
        alpha = 0.85 if members[group] > 1 else 1.0
        (line,) = ax.plot(t, e, color=color_of[group], linewidth=1.2, alpha=alpha, label=label)
        handles.setdefault(group, line)
    legend_labels = [g if members[g] == 1 else f"{g} ({members[g]} seeds)" for g in groups]
    ax.legend(list(handles.values()), legend_labels, fontsize=9)
    if logy:
        ax.set_yscale("log")
        low = min(float(e.min()) for _, _, e in runs)
        high = max(float(e.max()) for _, _, e in runs)
        ax.yaxis.set_major_formatter(ticker.FuncFormatter(_plain_log_label))
        if high / low <= 100.0:  # label 2, 3, 5 × 10^k too when at most two decades show
            ax.yaxis.set_minor_formatter(ticker.FuncFormatter(_plain_log_label))
    ax.set_xlabel("number of trials")
    ax.set_ylabel(VELOCITY_ERROR_LABEL)
    ax.grid(True, which="major", alpha=0.3)
    if title is not None:
        ax.set_title(title)
    return fig
