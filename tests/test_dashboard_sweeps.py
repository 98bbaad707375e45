"""What a sweep shows in TensorBoard without ticking runs (its setting runs, hparams with the swept
fields first), and the printed summary: no line wider than 120 columns, every measure's initial and
final value in it."""

from __future__ import annotations

import contextlib
import io
import math
import statistics

import numpy as np
import pytest
from helpers import events
from tensorboard.plugins.hparams import plugin_data_pb2

import train
from torch_ballistic import dashboard
from torch_ballistic.checkpoints import load_checkpoint
from torch_ballistic.records import Evaluation
from torch_ballistic.tables import ARROW, WIDTH, fmt

TINY = ["--trials", "200", "--eval-every", "100", "--set", "shape=(4,5)", "--set", "block=160",
        "--set", "figures_at=()", "--no-progress"]  # fmt: skip
SWEEP = ["--sweep", "sigma_out_i=0.5,2", "--seeds", "3"]  # 2 settings × 3 seeds: a median that is no mean of two
STATS = {"median": statistics.median, "min": min, "max": max}


def undrawn(mp: pytest.MonkeyPatch) -> None:
    """Figures made but not drawn (a blank image each): what these tests read is the scalars and the text."""
    mp.setattr(dashboard.canvas, "figure_to_array", lambda fig: np.full((4, 4, 3), 255, dtype=np.uint8))


@pytest.fixture(scope="module")
def sweep_run(tmp_path_factory):
    """A small sweep run by the command in this process: (its run folder, what it printed)."""
    logdir = tmp_path_factory.mktemp("runs")
    out = io.StringIO()
    with pytest.MonkeyPatch.context() as mp, contextlib.redirect_stdout(out):
        undrawn(mp)
        assert train.main([*SWEEP, *TINY, "--logdir", str(logdir), "--name", "sw"]) == 0
    return logdir / "sw", out.getvalue()


def scalars(acc, tag: str) -> dict[int, float]:
    return {e.step: e.value for e in acc.Scalars(tag)}


def test_each_setting_run_holds_the_median_min_and_max_over_its_seeds(sweep_run):
    run, _ = sweep_run
    settings = sorted(p.name for p in (run / "sweep").iterdir() if p.is_dir())
    assert settings == ["sigma_out_i=0.5", "sigma_out_i=2"]
    for setting in settings:
        members = [events(run / f"{setting}-seed{k}") for k in range(3)]
        values = [scalars(m, "eval/velocity_error") for m in members]
        acc = events(run / "sweep" / setting)
        tags = set(acc.Tags()["scalars"])
        assert tags == {f"across_seeds/velocity_error/{s}" for s in STATS}  # the impulse plant: no plant measures
        for stat, f in STATS.items():
            logged = scalars(acc, f"across_seeds/velocity_error/{stat}")
            assert sorted(logged) == sorted(values[0]) == [0, 100, 200]
            for t, x in logged.items():
                assert x == pytest.approx(f([v[t] for v in values]), rel=1e-6), (setting, stat, t)
        logged = scalars(acc, "across_seeds/velocity_error/median")
        spread = [scalars(acc, f"across_seeds/velocity_error/{s}") for s in ("min", "max")]
        assert all(spread[0][t] < logged[t] < spread[1][t] for t in (100, 200))  # three different seeds
    # the members and the sweep's own run carry no such tag: a chart of it shows the settings alone
    members = [p for p in run.iterdir() if p.name.endswith(("seed0", "seed1", "seed2"))]
    assert len(members) == 6 and not list(run.glob("events.out.tfevents.*"))  # the sweep's run is sweep/
    for folder in [run / "sweep", *members]:
        assert not [t for t in events(folder).Tags()["scalars"] if t.startswith("across_seeds/")]
    assert {"figures/sweep", "figures/velocity_error_curves"} <= set(events(run / "sweep").Tags()["images"])


def test_the_statistics_skip_the_members_that_diverged():
    nan = float("nan")
    assert dashboard.across_seeds([1.0, 5.0, 2.0, nan, 4.0, 3.0, nan, nan, nan], 3) == [
        {"median": 2.0, "min": 1.0, "max": 5.0},
        {"median": 3.5, "min": 3.0, "max": 4.0},
        None,
    ]


def test_hparams_list_the_swept_field_member_and_seed_first_as_the_fields_that_differ(sweep_run):
    run, _ = sweep_run
    content = events(run / "sigma_out_i=2-seed1").PluginTagToContent("hparams")
    experiment = plugin_data_pb2.HParamsPluginData.FromString(content["_hparams_/experiment"]).experiment
    names = [h.name for h in experiment.hparam_infos]
    assert names[:3] == ["sigma_out_i", "member", "seed"] and "alpha" in names[3:] and "trials" in names
    assert [h.name for h in experiment.hparam_infos if h.differs] == ["sigma_out_i", "member", "seed"]
    start = plugin_data_pb2.HParamsPluginData.FromString(content["_hparams_/session_start_info"]).session_start_info
    assert start.hparams["sigma_out_i"].number_value == 2.0 and start.hparams["seed"].number_value == 1
    assert start.hparams["member"].string_value == "sigma_out_i=2 seed 1"
    # TensorBoard's hparams backend serves the fields that differ first (its rule, where this version has it)
    from tensorboard.plugins.hparams import backend_context

    order = getattr(backend_context, "_sort_and_reduce_to_hparams_limit", None)
    if order is not None:
        order(experiment)
        assert [h.name for h in experiment.hparam_infos][:3] == ["member", "seed", "sigma_out_i"]


def test_hparams_dict_puts_the_swept_fields_first():
    from torch_ballistic.config import config_for

    cfg = config_for("ballistic", sweep=(("alpha", (0.25, 2.0)), ("eps_f", (0.02, 0.1))), seeds=2)
    h = dashboard.hparams_dict(cfg, 7)
    assert list(h)[:4] == ["alpha", "eps_f", "member", "seed"]
    assert h["alpha"] == 2.0 and h["eps_f"] == 0.1 and h["seed"] == 1 and h["member"] == "alpha=2 eps_f=0.1 seed 1"
    assert list(dashboard.hparams_dict(cfg))[:2] == ["alpha", "eps_f"]
    assert set(h) == set(cfg.to_dict()) | {"member"}


# ---------------------------------------------------------------- the printed summary


def change(first: float | None, last: float | None) -> str:
    return f"{fmt(first)}{ARROW}{fmt(last)}"


def measures(history: list[dict]) -> dict[str, tuple[list[float], list[float]]]:
    """Every measure the run took: (its values at the first, at the last evaluation that took it)."""
    out = {}
    for name in (*Evaluation.MEASURES, "site_error_mean", "site_error_max"):
        taken = [h[name] for h in history if h.get(name) is not None]
        if taken:
            out[name] = (taken[0], taken[-1])
    return out


RUNS = {
    "ballistic": ["--seeds", "2"],
    "gravity": ["--preset", "gravity", "--set", "plant_every=200", "--set", "plant_directions=6"],
    "compliant": ["--preset", "compliant"],
}


@pytest.mark.slow
@pytest.mark.parametrize("name", sorted(RUNS))
def test_the_summary_fits_120_columns_and_holds_every_measures_initial_and_final(name, tmp_path, capsys, monkeypatch):
    undrawn(monkeypatch)
    assert train.main([*RUNS[name], *TINY, "--logdir", str(tmp_path), "--name", name]) == 0
    out = capsys.readouterr().out
    assert max(len(line) for line in out.splitlines()) <= WIDTH, out
    history = load_checkpoint(tmp_path / name / "checkpoint.pt").history
    taken = measures(history)
    expected = {
        "ballistic": {"velocity_error", "table_velocity_error", "site_error_mean", "site_error_max",
                      "quantization_error", "topographic_error"},
        "gravity": {"velocity_error", "table_velocity_error", "site_error_mean", "site_error_max",
                    "quantization_error", "topographic_error", "gravity_error", "drift", "plant_velocity_error"},
        "compliant": {"force_error", "site_error_mean", "site_error_max", "quantization_error", "topographic_error",
                      "zero_force_error", "gravity_error"},
    }[name]  # fmt: skip
    assert set(taken) == expected
    lines = out.splitlines()
    for member in range(len(history[0]["skipped"])):
        label = f"seed {member}"
        rows = " ".join(line for line in lines if line.startswith(label + " "))
        for measure, (first, last) in taken.items():
            assert change(first[member], last[member]) in rows, (measure, label)
    assert f"at trials 0 and {history[-1]['trial']}" in out


def test_a_sweep_summary_fits_120_columns_and_holds_the_medians_initial_and_final(sweep_run):
    run, out = sweep_run
    assert max(len(line) for line in out.splitlines()) <= WIDTH, out
    history = load_checkpoint(run / "checkpoint.pt").history
    lines = out.splitlines()
    for j, label in enumerate(["sigma_out_i=0.5", "sigma_out_i=2"]):
        members = range(3 * j, 3 * j + 3)
        rows = " ".join(line for line in lines if line.startswith(label + " "))
        for measure, (first, last) in measures(history).items():
            median = [statistics.median(x[k] for k in members) for x in (first, last)]
            assert change(*median) in rows, (measure, label)
        final = [history[-1]["velocity_error"][k] for k in members]
        assert f" {fmt(min(final))} " in rows and f" {fmt(max(final))} " in rows
    assert f"tensorboard --logdir {run / 'sweep'}" in " ".join(out.split())  # the sweep's own view


@pytest.mark.slow
def test_the_readme_sweep_and_a_plant_sweep_fit_120_columns(tmp_path, capsys, monkeypatch):
    """The README's grid (the longest setting labels), and a sweep on the MuJoCo plant (the most columns)."""
    undrawn(monkeypatch)
    grid = ["--sweep", "sigma_out_i=0.25,0.5,1,2,4", "--sweep", "alpha=0.25,1,2", "--seeds", "2"]
    assert train.main([*grid, *TINY, "--trials", "100", "--logdir", str(tmp_path), "--name", "grid"]) == 0
    plant = ["--preset", "gravity", "--sweep", "sigma_out_i=0.25,4", "--sweep", "alpha=0.25,2",
             "--set", "plant_directions=6", "--trials", "100"]  # fmt: skip
    assert train.main([*plant, *TINY[2:], "--logdir", str(tmp_path), "--name", "plant"]) == 0
    out = capsys.readouterr().out
    assert max(len(line) for line in out.splitlines()) <= WIDTH, out
    assert "sigma_out_i=0.25 alpha=0.25" in out and "plant velocity error" in out and "drift" in out
    acc = events(tmp_path / "plant" / "sweep" / "sigma_out_i=4-alpha=2")
    assert {f"across_seeds/{m}/median" for m in ("velocity_error", "gravity_error", "drift",
                                                 "plant_velocity_error")} <= set(acc.Tags()["scalars"])  # fmt: skip


def test_a_wide_table_continues_below_with_its_first_column():
    from torch_ballistic.tables import table

    rows = [("name", *(f"column {i}" for i in range(20)))] + [("row", *(f"{i:.4f}" for i in range(20)))]
    text = table(rows)
    lines = text.splitlines()
    assert max(len(line) for line in lines) <= WIDTH and len(lines) > 4
    assert sum(line.startswith("name ") for line in lines) >= 2  # the header repeated in every part
    assert all(f"column {i}" in text for i in range(20)) and math.isfinite(float(lines[2].split()[-1]))
