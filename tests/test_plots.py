from concurrent.futures import ThreadPoolExecutor
from types import SimpleNamespace

import numpy as np
import pytest
import torch
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.collections import LineCollection
from matplotlib.colors import to_rgba
from matplotlib.figure import Figure
from matplotlib.patches import Rectangle
from matplotlib.quiver import Quiver

from torch_ballistic import plots

PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"


def grid_tips(n, m, noise=0.004, seed=0):
    """(n·m, 3) tips on the chapter's table, row-major over (n, m), base at the origin."""
    rng = np.random.default_rng(seed)
    gx, gy = np.meshgrid(np.linspace(-0.25, 0.25, n), np.linspace(0.1, 0.9, m), indexing="ij")
    tips = np.stack([gx, gy, np.zeros_like(gx)], axis=-1).reshape(-1, 3)
    tips[:, :2] += rng.normal(scale=noise, size=(n * m, 2))
    return tips


def base_errors(tips):
    """Site errors largest near the base, like Fig 13.8."""
    return 0.05 + 2.0 * np.exp(-np.linalg.norm(tips[:, :2], axis=1) / 0.15)


def only(items, kind):
    found = [item for item in items if isinstance(item, kind)]
    assert len(found) == 1, f"expected one {kind.__name__}, found {len(found)}"
    return found[0]


# --------------------------------------------------------------------------- lattice_map


@pytest.mark.parametrize("shape", [(15, 24), (4, 5), (1, 6), (6, 1), (2, 2)])
def test_lattice_map_draws_every_neighbour_link_once(shape):
    n, m = shape
    tips = grid_tips(n, m)
    fig = plots.lattice_map(tips, shape)
    (ax,) = fig.axes
    links = only(ax.collections, LineCollection).get_segments()
    assert len(links) == n * (m - 1) + m * (n - 1)
    # every segment joins two sites at lattice distance 1 (row-major numbering)
    index = {tuple(np.round(p, 12)): k for k, p in enumerate(tips[:, :2])}
    pairs = {tuple(sorted(index[tuple(np.round(end, 12))] for end in segment)) for segment in links}
    assert len(pairs) == len(links)
    for a, b in pairs:
        (ra, ca), (rb, cb) = divmod(a, m), divmod(b, m)
        assert abs(ra - rb) + abs(ca - cb) == 1


def test_lattice_map_chain_is_a_polyline():
    tips = grid_tips(1, 7)[:, :2]  # (7, 2) also accepted
    fig = plots.lattice_map(tips, (7,))
    segments = only(fig.axes[0].collections, LineCollection).get_segments()
    assert len(segments) == 6
    np.testing.assert_allclose([s[0] for s in segments], tips[:-1])
    np.testing.assert_allclose([s[1] for s in segments], tips[1:])


def test_lattice_map_table_base_and_aspect():
    table = SimpleNamespace(x=(-0.3, 0.2), y=(0.2, 0.7))
    fig = plots.lattice_map(grid_tips(3, 4), (3, 4), table=table, title="t = 500")
    (ax,) = fig.axes
    rect = only(ax.patches, Rectangle)
    assert rect.get_xy() == (-0.3, 0.2)
    assert rect.get_width() == pytest.approx(0.5)
    assert rect.get_height() == pytest.approx(0.5)
    (base,) = [line for line in ax.lines if line.get_label() == "base"]
    assert list(base.get_xdata()) == [0.0] and list(base.get_ydata()) == [0.0]
    assert ax.get_aspect() == 1.0
    assert ax.get_title() == "t = 500"
    assert "[m]" in ax.get_xlabel() and "[m]" in ax.get_ylabel()
    xmin, xmax = ax.get_xlim()
    ymin, ymax = ax.get_ylim()
    assert xmin < -0.3 and xmax > 0.2 and ymin < 0.0 and ymax > 0.7


def test_lattice_map_default_table_is_the_chapters():
    rect = only(plots.lattice_map(grid_tips(2, 3), (2, 3)).axes[0].patches, Rectangle)
    assert rect.get_xy() == (-0.25, 0.10)
    assert (rect.get_width(), rect.get_height()) == pytest.approx((0.5, 0.8))


def test_lattice_map_accepts_tensors_with_grad():
    tips = grid_tips(3, 4)
    tensor = torch.tensor(tips, dtype=torch.float32, requires_grad=True)
    from_tensor = plots.lattice_map(tensor, torch.Size([3, 4]))
    from_numpy = plots.lattice_map(tips.astype(np.float32), (3, 4))
    np.testing.assert_allclose(
        only(from_tensor.axes[0].collections, LineCollection).get_segments(),
        only(from_numpy.axes[0].collections, LineCollection).get_segments(),
    )


# --------------------------------------------------------------------------- test_movements


def test_test_movements_two_quivers_of_r_arrows():
    n, m = 5, 8
    tips = grid_tips(n, m)
    rng = np.random.default_rng(1)
    v_x = np.array([1.0, 0.0, 0.0]) + 0.2 * rng.normal(size=(n * m, 3))
    v_y = np.array([0.0, 1.0, 0.0]) + 0.2 * rng.normal(size=(n * m, 3))
    fig = plots.test_movements(torch.tensor(tips), v_x, torch.tensor(v_y), scale=0.05)
    (ax,) = fig.axes
    quivers = [c for c in ax.collections if isinstance(c, Quiver)]
    assert [q.get_label() for q in quivers] == ["desired +x", "desired +y"]
    for q, v in zip(quivers, (v_x, v_y), strict=True):
        assert q.N == n * m
        np.testing.assert_allclose(q.U, v[:, 0])
        np.testing.assert_allclose(q.V, v[:, 1])
        np.testing.assert_allclose(q.get_offsets(), tips[:, :2])
        assert q.scale == pytest.approx(1 / 0.05)  # 0.05 m of arrow per 1 m/s
    assert to_rgba(quivers[0].get_facecolor()[0]) != to_rgba(quivers[1].get_facecolor()[0])
    (legend,) = fig.legends
    assert [t.get_text() for t in legend.get_texts()] == ["desired +x", "desired +y"]
    assert ax.get_aspect() == 1.0


def test_test_movements_is_not_collected_as_a_test():
    assert plots.test_movements.__test__ is False


# --------------------------------------------------------------------------- error_surface


def test_error_surface_heights_are_the_errors():
    n, m = 6, 9
    tips = grid_tips(n, m)
    errors = base_errors(tips)
    fig = plots.error_surface(tips, torch.tensor(errors), (n, m))
    ax = next(a for a in fig.axes if a.name == "3d")
    np.testing.assert_allclose(ax.zz_dataLim.intervalx, [errors.min(), errors.max()])
    np.testing.assert_allclose(ax.xy_dataLim.intervalx, [tips[:, 0].min(), tips[:, 0].max()])
    zlo, zhi = ax.get_zlim()
    assert zlo == 0.0 and zhi >= errors.max()  # the working surface is the floor
    assert "e_r" in ax.get_zlabel()


def test_error_surface_accepts_chain_and_lattice_shaped_errors():
    tips = grid_tips(1, 10)
    errors = base_errors(tips)
    fig = plots.error_surface(tips, errors, (10,))
    ax = next(a for a in fig.axes if a.name == "3d")
    np.testing.assert_allclose(ax.zz_dataLim.intervalx, [errors.min(), errors.max()])
    grid = grid_tips(3, 4)
    fig = plots.error_surface(grid, base_errors(grid).reshape(3, 4), (3, 4))
    assert any(a.name == "3d" for a in fig.axes)


# --------------------------------------------------------------------------- curves


def test_velocity_error_curves_colour_by_member_group():
    steps = np.arange(0, 1001, 100)
    curves = {
        f"σ′_i={s} seed {k}": (steps, 0.5 * np.exp(-steps * float(s) / 500) + 0.01 * (k + 1))
        for s in ("0.5", "1", "2")
        for k in range(2)
    }
    fig = plots.velocity_error_curves(curves, title="Fig 13.10")
    (ax,) = fig.axes
    lines = {line.get_label(): line for line in ax.lines}
    assert set(lines) == set(curves)
    colour = {label: to_rgba(line.get_color()) for label, line in lines.items()}
    for s in ("0.5", "1", "2"):
        assert colour[f"σ′_i={s} seed 0"] == colour[f"σ′_i={s} seed 1"]
    assert len({colour[f"σ′_i={s} seed 0"] for s in ("0.5", "1", "2")}) == 3
    np.testing.assert_allclose(lines["σ′_i=2 seed 1"].get_ydata(), curves["σ′_i=2 seed 1"][1])
    assert ax.get_yscale() == "log"
    legend_texts = [t.get_text() for t in ax.get_legend().get_texts()]
    assert legend_texts == [f"σ′_i={s} (2 seeds)" for s in ("0.5", "1", "2")]
    assert ax.get_xlabel() == "number of trials"


def test_velocity_error_curves_list_input_linear_axis_allows_zero():
    t = torch.arange(5.0)
    fig = plots.velocity_error_curves(
        [("a", t, torch.tensor([0.4, 0.2, 0.1, 0.0, 0.0])), ("b", t[:3], [0.5, 0.3, 0.2])],
        logy=False,
    )
    (ax,) = fig.axes
    assert ax.get_yscale() == "linear"
    assert [line.get_label() for line in ax.lines] == ["a", "b"]
    assert to_rgba(ax.lines[0].get_color()) != to_rgba(ax.lines[1].get_color())
    with pytest.raises(ValueError, match=r"curve 'a' must be > 0 for logy=True.*logy=False"):
        plots.velocity_error_curves([("a", t, [0.4, 0.2, 0.1, 0.0, 0.0])])


# --------------------------------------------------------------------------- output


def test_figure_to_array_is_an_rgb_image_of_the_figure_size():
    fig = plots.lattice_map(grid_tips(15, 24), (15, 24))
    img = plots.figure_to_array(fig)
    width, height = fig.get_size_inches() * fig.dpi
    assert img.dtype == np.uint8
    assert img.shape == (round(height), round(width), 3)
    assert img.flags["C_CONTIGUOUS"] and img.flags["OWNDATA"]  # no view of the renderer
    assert img.std() > 10  # drawn content, not a blank canvas
    assert (img[0, 0] == 255).all()  # white background


def test_figure_to_array_composites_transparency_over_white_and_adds_a_canvas():
    fig = Figure(figsize=(1, 1), dpi=50, facecolor="none")  # no Agg canvas yet
    img = plots.figure_to_array(fig)
    assert img.shape == (50, 50, 3)
    assert (img == 255).all()
    assert isinstance(fig.canvas, FigureCanvasAgg)
    half_black = plots.figure_to_array(Figure(figsize=(1, 1), dpi=50, facecolor=(0, 0, 0, 0.5)))
    assert np.abs(half_black.astype(int) - 128).max() <= 1  # 50 % black over white


def test_figures_render_identically_from_threads():
    tips = grid_tips(15, 24)
    errors = base_errors(tips)
    makers = [
        lambda: plots.lattice_map(tips, (15, 24)),
        lambda: plots.error_surface(tips, errors, (15, 24)),
        lambda: plots.test_movements(tips, tips * 0 + [1, 0, 0], tips * 0 + [0, 1, 0]),
    ]
    serial = [plots.figure_to_array(make()) for make in makers]
    with ThreadPoolExecutor(max_workers=3) as pool:
        threaded = list(pool.map(lambda make: plots.figure_to_array(make()), makers))
    for a, b in zip(serial, threaded, strict=True):
        np.testing.assert_array_equal(a, b)


def test_save_figure_writes_png_atomically(tmp_path):
    target = tmp_path / "new" / "deeper" / "lattice.png"
    fig = plots.lattice_map(grid_tips(3, 4), (3, 4))
    plots.save_figure(fig, target)
    assert target.read_bytes()[:8] == PNG_SIGNATURE
    assert sorted(p.name for p in target.parent.iterdir()) == ["lattice.png"]
    first = target.read_bytes()
    plots.save_figure(plots.lattice_map(grid_tips(3, 4, seed=1), (3, 4)), str(target))
    assert target.read_bytes() != first  # replaced
    assert sorted(p.name for p in target.parent.iterdir()) == ["lattice.png"]


def test_save_figure_onto_a_directory_fails_cleanly(tmp_path):
    (tmp_path / "taken.png").mkdir()
    fig = plots.lattice_map(grid_tips(3, 4), (3, 4))
    with pytest.raises(OSError):
        plots.save_figure(fig, tmp_path / "taken.png")
    assert sorted(p.name for p in tmp_path.iterdir()) == ["taken.png"]
    assert (tmp_path / "taken.png").is_dir()


def test_save_figure_failure_keeps_the_old_file(tmp_path, monkeypatch):
    target = tmp_path / "fig.png"
    target.write_bytes(b"old")
    fig = plots.lattice_map(grid_tips(3, 4), (3, 4))

    def broken_savefig(handle, **kwargs):
        handle.write(PNG_SIGNATURE + b"partial")
        raise RuntimeError("disk full")

    monkeypatch.setattr(fig, "savefig", broken_savefig)
    with pytest.raises(RuntimeError, match="disk full"):
        plots.save_figure(fig, target)
    assert target.read_bytes() == b"old"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["fig.png"]


def test_figures_stay_out_of_pyplot():
    import matplotlib.pyplot as plt

    before = plt.get_fignums()
    tips = grid_tips(3, 4)
    figs = [
        plots.lattice_map(tips, (3, 4)),
        plots.test_movements(tips, tips, tips),
        plots.error_surface(tips, base_errors(tips), (3, 4)),
        plots.velocity_error_curves({"a": ([0, 1], [0.5, 0.4])}),
    ]
    assert plt.get_fignums() == before
    assert all(isinstance(fig.canvas, FigureCanvasAgg) for fig in figs)


def test_lattice_map_takes_the_packages_table():
    from torch_ballistic import Table

    rect = only(
        plots.lattice_map(grid_tips(2, 3), (2, 3), table=Table(x=(-0.2, 0.3))).axes[0].patches,
        Rectangle,
    )
    assert rect.get_xy() == (-0.2, 0.1)


# --------------------------------------------------------------------------- validation

TIPS = grid_tips(3, 4)
NAN_TIPS = TIPS.copy()
NAN_TIPS[5, 1] = np.nan


@pytest.mark.parametrize(
    ("call", "match"),
    [
        (
            lambda: plots.lattice_map(TIPS[:, :1], (3, 4)),
            r"tips must have shape \(12, 2\) or \(12, 3\).*got \(12, 1\)",
        ),
        (lambda: plots.lattice_map(TIPS, (3, 5)), r"R = prod\(shape\) = 15 .*got \(12, 3\)"),
        (
            lambda: plots.lattice_map(TIPS.reshape(3, 4, 3), (3, 4)),
            r"tips must have shape.*got \(3, 4, 3\)",
        ),
        (lambda: plots.lattice_map(NAN_TIPS, (3, 4)), r"tips must be finite; got 1 non-finite"),
        (
            lambda: plots.lattice_map(TIPS, (2, 2, 3)),
            r"shape must be a lattice shape \(R,\) or \(n, m\)",
        ),
        (lambda: plots.lattice_map(TIPS, (0, 12)), r"shape must be .*positive ints; got \(0, 12\)"),
        (
            lambda: plots.lattice_map(TIPS, (3, 4), table=object()),
            r"table must have attributes x=.*'x'",
        ),
        (
            lambda: plots.lattice_map(TIPS, (3, 4), table=SimpleNamespace(x=(1, 0), y=(0, 1))),
            r"table.x must be \(xmin, xmax\) with xmin < xmax",
        ),
        (
            lambda: plots.test_movements(TIPS, TIPS[:-1], TIPS),
            r"v_x must have shape \(12, 2\) or \(12, 3\).*got \(11, 3\)",
        ),
        (lambda: plots.test_movements(TIPS, TIPS, NAN_TIPS), r"v_y must be finite"),
        (lambda: plots.test_movements(TIPS, TIPS, TIPS, scale=0.0), r"scale must be a positive"),
        (
            lambda: plots.test_movements(TIPS[:, :1], TIPS, TIPS),
            r"tips must have shape \(R, 2\) or \(R, 3\); got \(12, 1\)",
        ),
        (
            lambda: plots.error_surface(TIPS, np.ones(11), (3, 4)),
            r"errors must have shape \(12,\).*got \(11,\)",
        ),
        (
            lambda: plots.error_surface(TIPS, np.full(12, np.inf), (3, 4)),
            r"errors must be finite; got 12 non-finite",
        ),
        (lambda: plots.error_surface(TIPS, np.ones(12), (4, 4)), r"tips must have shape \(16, 2\)"),
        (lambda: plots.velocity_error_curves({}), r"curves must hold at least one"),
        (
            lambda: plots.velocity_error_curves({"a": ([0, 1], [0.5])}),
            r"curve 'a' must have steps and errors of the same shape.*got steps \(2,\) and errors "
            r"\(1,\)",
        ),
        (
            lambda: plots.velocity_error_curves({"a": ([0, 1], [0.5, np.nan])}),
            r"errors of curve 'a' must be finite",
        ),
        (
            lambda: plots.velocity_error_curves({"a": [0.5, 0.4, 0.3]}),
            r"curves\['a'\] must be a pair",
        ),
        (lambda: plots.velocity_error_curves([("a", [0, 1])]), r"curves\[0\] must be a triple"),
    ],
)
def test_bad_inputs_raise_value_error_naming_the_argument(call, match):
    with pytest.raises(ValueError, match=match):
        call()
