"""The canvas under the figures of :mod:`torch_ballistic.plots`: checked inputs, headless figures, output.

- :func:`new_figure`: a :class:`matplotlib.figure.Figure` with its own Agg
  canvas, never ``matplotlib.pyplot``, so plotting is headless and safe from
  several threads at once (one figure per thread);
- :func:`as_array`, :func:`check_points`, :func:`check_tips`,
  :func:`check_shape`, :func:`check_table`: inputs (torch tensors on any
  device, with or without grad, or anything :func:`numpy.asarray` accepts)
  as float64 numpy arrays, refused with a ``ValueError`` that names them;
- :func:`draw_table_and_base`, :func:`frame_table_axes`, :func:`lattice_links`:
  the table seen from above, and the lattice's neighbour pairs;
- :func:`figure_to_array`, :func:`save_figure`: an RGB image for TensorBoard, a PNG file.

matplotlib is imported by the functions that draw, not by this module: the checks and the
table's :class:`Area` serve a run that hands its figures to a drawing process
(:mod:`torch_ballistic.drawer`), which alone then pays for importing matplotlib.

Positions are in metres in the arm's base frame: origin at the base, the
xy-plane is the table (docs/science.md §1).
"""

from __future__ import annotations

import os
from collections.abc import Sequence
from typing import TYPE_CHECKING, Any, NamedTuple

import numpy as np
import torch

from .files import write_atomic

if TYPE_CHECKING:
    from matplotlib.figure import Figure

__all__ = [
    "Area",
    "DEFAULT_TABLE",
    "as_array",
    "check_points",
    "check_shape",
    "check_table",
    "check_tips",
    "draw_table_and_base",
    "figure_to_array",
    "frame_table_axes",
    "lattice_links",
    "new_figure",
    "save_figure",
]

FIGSIZE_TABLE = (5.0, 6.0)  # inches; the table is 0.5 × 0.8 m, the base 0.1 m below it
FIGSIZE_SURFACE = (6.0, 5.0)
FIGSIZE_CURVES = (6.0, 4.5)
DPI = 100

COLOR_X = "tab:red"
COLOR_Y = "tab:blue"
COLOR_LATTICE = "tab:blue"
COLOR_TABLE = "0.45"
COLOR_TABLE_FILL = "0.95"
COLOR_BASE = "black"


class Area(NamedTuple):
    """A rectangle on the table: x = (xmin, xmax), y = (ymin, ymax) [m]."""

    x: tuple[float, float]
    y: tuple[float, float]


DEFAULT_TABLE = Area(x=(-0.25, 0.25), y=(0.10, 0.90))
"""The chapter's working area (docs/science.md §1): x ∈ [−0.25, 0.25], y ∈ [0.10, 0.90] m."""

# --------------------------------------------------------------------------- inputs


def as_array(value: Any, name: str, finite: bool = True) -> np.ndarray:
    """Any tensor or array-like as a float64 numpy array; non-finite entries rejected (with
    ``finite``)."""
    if isinstance(value, torch.Tensor):
        array = value.detach().to(device="cpu", dtype=torch.float64).numpy()
    else:
        try:
            array = np.asarray(value, dtype=np.float64)
        except (TypeError, ValueError) as err:
            raise ValueError(f"{name} must be a tensor or an array of numbers; got {type(value).__name__}") from err
    bad = int(np.size(array) - np.count_nonzero(np.isfinite(array)))
    if bad and finite:
        raise ValueError(
            f"{name} must be finite; got {bad} non-finite value(s) (NaN or inf) "
            f"in an array of shape {tuple(array.shape)}"
        )
    return array


def check_shape(shape: Any) -> tuple[int, ...]:
    """A 1-D (R,) or 2-D (n, m) lattice shape of positive ints."""
    from ._checks import lattice_shape

    if isinstance(shape, np.ndarray | np.integer):
        shape = shape.tolist()
    return lattice_shape(shape, dims=(1, 2))


def check_points(value: Any, name: str, num: int | None = None) -> np.ndarray:
    """(R, 2) or (R, 3) positions or velocities; returns the (R, 2) xy part."""
    array = as_array(value, name)
    expected = "(R, 2) or (R, 3)" if num is None else f"({num}, 2) or ({num}, 3)"
    if array.ndim != 2 or array.shape[1] not in (2, 3) or (num is not None and len(array) != num):
        meaning = "" if num is None else f" (R = {num} lattice sites)"
        raise ValueError(f"{name} must have shape {expected}{meaning}; got {tuple(array.shape)}")
    if len(array) == 0:
        raise ValueError(f"{name} must hold at least one site; got shape {tuple(array.shape)}")
    return array[:, :2]


def check_tips(tips: Any, shape: tuple[int, ...]) -> np.ndarray:
    num = int(np.prod(shape))
    array = as_array(tips, "tips")
    if array.ndim != 2 or array.shape[1] not in (2, 3) or len(array) != num:
        raise ValueError(
            f"tips must have shape ({num}, 2) or ({num}, 3) (R = prod(shape) = {num} for "
            f"shape {shape}); got {tuple(array.shape)}"
        )
    return array[:, :2]


def check_table(table: Any) -> Area:
    """Any object with ``x = (xmin, xmax)`` and ``y = (ymin, ymax)`` [m]."""
    if table is None:
        return DEFAULT_TABLE
    edges = []
    for axis in ("x", "y"):
        if not hasattr(table, axis):
            raise ValueError(
                f"table must have attributes x=(xmin, xmax) and y=(ymin, ymax); "
                f"{type(table).__name__} has no attribute {axis!r}"
            )
        lo_hi = as_array(getattr(table, axis), f"table.{axis}").reshape(-1)
        if lo_hi.shape != (2,) or not lo_hi[0] < lo_hi[1]:
            raise ValueError(
                f"table.{axis} must be ({axis}min, {axis}max) with {axis}min < {axis}max; got {getattr(table, axis)!r}"
            )
        edges.append((float(lo_hi[0]), float(lo_hi[1])))
    return Area(x=edges[0], y=edges[1])


# --------------------------------------------------------------------------- helpers


def new_figure(figsize: tuple[float, float], **margins: float) -> Figure:
    """A figure with its own Agg canvas and fixed margins (fractions of the figure).

    Fixed margins instead of a layout engine: constrained layout measures every
    text on every draw and doubled the cost of drawing these figures."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    fig = Figure(figsize=figsize, dpi=DPI)
    fig.subplots_adjust(**margins)
    FigureCanvasAgg(fig)
    return fig


def lattice_links(shape: Sequence[int]) -> np.ndarray:
    """Index pairs of lattice neighbours for sites numbered row-major over ``shape``.

    Args:
        shape: (R,) or (n, m) lattice shape.

    Returns:
        (L, 2) int64 site indices, L = R − 1 for (R,), L = n(m − 1) + m(n − 1) for (n, m):
        first all links along the last axis, then those along the first.
    """
    dims = check_shape(shape)
    index = np.arange(int(np.prod(dims))).reshape(dims)
    pairs = [np.stack([index[..., :-1].ravel(), index[..., 1:].ravel()], axis=1)]
    if len(dims) == 2:
        pairs.append(np.stack([index[:-1, :].ravel(), index[1:, :].ravel()], axis=1))
    return np.concatenate(pairs).astype(np.int64)


def draw_table_and_base(ax: Any, table: Area) -> None:
    from matplotlib.patches import Rectangle

    (x0, x1), (y0, y1) = table
    ax.add_patch(
        Rectangle(
            (x0, y0),
            x1 - x0,
            y1 - y0,
            facecolor=COLOR_TABLE_FILL,
            edgecolor=COLOR_TABLE,
            linewidth=1.2,
            label="table",
            zorder=1,
        )
    )
    ax.plot([0.0], [0.0], marker="^", markersize=9, color=COLOR_BASE, linestyle="", label="base")
    ax.annotate(
        "base",
        (0.0, 0.0),
        xytext=(8, -3),
        textcoords="offset points",
        fontsize=9,
        verticalalignment="center",
    )


def frame_table_axes(ax: Any, table: Area, xy: np.ndarray, title: str | None) -> None:
    """Equal aspect, limits covering table, base and all points, labels in metres."""
    (x0, x1), (y0, y1) = table
    xs = np.concatenate([xy[:, 0], [x0, x1, 0.0]])
    ys = np.concatenate([xy[:, 1], [y0, y1, 0.0]])
    pad = 0.04 * max(np.ptp(xs), np.ptp(ys), 1e-3)
    ax.set_xlim(xs.min() - pad, xs.max() + pad)
    ax.set_ylim(ys.min() - pad, ys.max() + pad)
    ax.set_aspect("equal", adjustable="box")
    ax.set_xlabel("x [m]")
    ax.set_ylabel("y [m]")
    if title is not None:
        ax.set_title(title)


# --------------------------------------------------------------------------- figures


# --------------------------------------------------------------------------- output


def figure_to_array(fig: Figure) -> np.ndarray:
    """Render a figure to an RGB image, for ``add_image(tag, img, dataformats="HWC")``.

    Draws the figure with its Agg canvas (a figure from elsewhere without one
    gets an Agg canvas attached). Transparent pixels are composited over white.
    The result is a fresh array that shares no memory with the renderer; the
    figure is neither closed nor kept alive, so dropping it frees everything.

    Returns:
        (H, W, 3) uint8 RGB, H × W = figure size in inches × dpi.
    """
    from matplotlib.backends.backend_agg import FigureCanvasAgg

    canvas = fig.canvas if isinstance(fig.canvas, FigureCanvasAgg) else FigureCanvasAgg(fig)
    canvas.draw()
    buffer = np.asarray(canvas.buffer_rgba())  # (H, W, 4) uint8, straight alpha
    if bool((buffer[..., 3] == 255).all()):  # opaque (the usual white figure): no compositing
        return np.ascontiguousarray(buffer[..., :3])
    rgba = buffer.astype(np.float32)
    alpha = rgba[..., 3:] / 255.0
    rgb = rgba[..., :3] * alpha + 255.0 * (1.0 - alpha)
    return np.ascontiguousarray(np.rint(rgb).astype(np.uint8))


def save_figure(fig: Figure, path: str | os.PathLike[str]) -> None:
    """Write the figure as a PNG to ``path`` atomically.

    The image goes to a hidden temporary file in the same folder, which then
    replaces ``path`` in one step (:func:`torch_ballistic.files.write_atomic`),
    so readers never see a partial file. Missing parent folders are created. On any
    failure the temporary file is removed and the error is raised; an existing
    ``path`` is left untouched. The file is PNG whatever the suffix of ``path``.
    """
    write_atomic(path, lambda handle: fig.savefig(handle, format="png", dpi="figure"))
