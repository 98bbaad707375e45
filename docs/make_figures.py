"""Regenerate the chapter's figures shown in the README: ``python docs/make_figures.py``.

Runs the three presets with their default seed and writes PNGs to
``docs/figures/``:

- ``ballistic``: lattice map, test movements and error surface after 0, 500
  and 10 000 trials (Figs 13.1–13.8);
- ``no-lateral``: the test movements after 10 000 trials (Fig. 13.9);
- ``lateral-range``: the velocity error of σ′_i = 0.5, 1, 2 against trials
  (Fig. 13.10), three seeds each;
- beyond the chapter, ``pulse`` and ``gravity`` (the MuJoCo arm, 20 ms pulses under
  gravity, without and with learned compensation): their velocity errors on the
  plant against trials in one plot, and the free flight after the ``gravity`` run;
- ``compliant`` (torques ↔ contact force): the force errors against trials, the test
  forces after 10 000 trials and the forces along the compliant path;
- the README's example sweep (σ′_i × α × 4 seeds, 60 lattices as one ensemble): its
  phase diagram;
- real arms (needs the extra ``robots``): the UR5 and the Panda on the ``ballistic``
  schedules, their velocity errors against trials in one plot, and the test movements
  and lattice map of each after 10 000 trials (``--robots-only`` makes just these).
"""

from __future__ import annotations

import argparse
import os
import shutil
import tempfile

from torch_ballistic import plots
from torch_ballistic.dashboard import FLIGHT_TIME, TensorBoardLogger, figure_data, free_flight_paths, sweep_figure
from torch_ballistic.training import Trainer, config_for

HERE = os.path.dirname(os.path.abspath(__file__))


def snapshot(trainer: Trainer, out: str, prefix: str, what: tuple[str, ...]) -> None:
    d = figure_data(trainer, 0)
    t, shape, table = trainer.trial, trainer.config.shape, trainer.table
    figs = {
        "lattice_map": lambda: plots.lattice_map(d["tips"], shape, table, title=f"Lattice map after {t} trials"),
        "test_movements": lambda: plots.test_movements(
            d["tips"], d["v_x"], d["v_y"], table, title=f"Test movements after {t} trials"
        ),
        "error_surface": lambda: plots.error_surface(
            d["tips"], d["errors"], shape, table, title=f"Error surface after {t} trials"
        ),
    }
    for name in what:
        path = os.path.join(out, f"{prefix}_{name}_{t:05d}.png")
        plots.save_figure(figs[name](), path)
        print("wrote", os.path.relpath(path))


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--out", default=os.path.join(HERE, "figures"))
    p.add_argument("--robots-only", action="store_true", help="only the real arms' figures")
    args = p.parse_args(argv)
    os.makedirs(args.out, exist_ok=True)
    everything = ("lattice_map", "test_movements", "error_surface")
    if args.robots_only:
        return robot_figures(args.out)

    tr = Trainer(config_for("ballistic", figures_at=()))
    for until in (0, 500, 10_000):
        tr.run(until=until)
        snapshot(tr, args.out, "ballistic", everything)

    tr = Trainer(config_for("no-lateral", figures_at=())).run()
    snapshot(tr, args.out, "no-lateral", ("test_movements",))

    tr = Trainer(config_for("lateral-range", seeds=3, figures_at=())).run()
    labels = tr.config.member_labels()
    curves = {
        lab.replace("sigma_out_i=", "σ′_i = "): (
            [h["trial"] for h in tr.history],
            [h["velocity_error"][k] for h in tr.history],
        )
        for k, lab in enumerate(labels)
    }
    fig = plots.velocity_error_curves(curves, title="Velocity error ⟨‖v − u‖⟩ (Fig. 13.10)")
    path = os.path.join(args.out, "lateral-range_velocity_error.png")
    plots.save_figure(fig, path)
    print("wrote", os.path.relpath(path))

    runs = {name: Trainer(config_for(name, figures_at=())).run() for name in ("pulse", "gravity")}
    labels = {"pulse": "pulse: no compensation", "gravity": "gravity: learned compensation"}
    curves = {}
    for name, run in runs.items():
        hist = [h for h in run.history if h["plant_velocity_error"] is not None]
        curves[labels[name]] = ([h["trial"] for h in hist], [h["plant_velocity_error"][0] for h in hist])
    fig = plots.velocity_error_curves(curves, title="Velocity error on the MuJoCo arm (20 ms pulses, gravity)")
    path = os.path.join(args.out, "plants_velocity_error.png")
    plots.save_figure(fig, path)
    print("wrote", os.path.relpath(path))
    gravity = runs["gravity"]
    fig = plots.free_flight(
        free_flight_paths(gravity, 0), gravity.table, title=f"Free flight ({FLIGHT_TIME:g} s) after 10000 trials"
    )
    path = os.path.join(args.out, "gravity_free_flight.png")
    plots.save_figure(fig, path)
    print("wrote", os.path.relpath(path))

    compliant = Trainer(config_for("compliant", figures_at=(0, 500)))
    logger = TensorBoardLogger(tempfile.mkdtemp(), compliant, png_dir=tempfile.mkdtemp())
    compliant.run(callback=logger)
    for name in ("test_forces", "compliant_path"):
        src = os.path.join(logger.png_dir, f"{name}_10000.png")
        path = os.path.join(args.out, f"compliant_{name}.png")
        shutil.copyfile(src, path)
        print("wrote", os.path.relpath(path))
    logger.close(compliant)
    hist = compliant.history
    curves = {
        "force error ⟨‖f − f_d‖⟩ / F_max": ([h["trial"] for h in hist], [h["force_error"][0] for h in hist]),
        "zero-force error ⟨‖f₀‖⟩ / F_max": (
            [h["trial"] for h in hist],
            [h["zero_force_error"][0] / compliant.config.force_max for h in hist],
        ),
    }
    fig = plots.velocity_error_curves(curves, title="Compliant motion: learning the contact forces")
    fig.axes[0].set_ylabel("error / F_max")
    path = os.path.join(args.out, "compliant_errors.png")
    plots.save_figure(fig, path)
    print("wrote", os.path.relpath(path))

    sweep = (("sigma_out_i", (0.25, 0.5, 1.0, 2.0, 4.0)), ("alpha", (0.25, 1.0, 2.0)))
    tr = Trainer(config_for("ballistic", sweep=sweep, seeds=4, eval_every=10_000, figures_at=())).run()
    path = os.path.join(args.out, "sweep_sigma_out_i_alpha.png")
    plots.save_figure(sweep_figure(tr), path)
    print("wrote", os.path.relpath(path))
    return robot_figures(args.out)


def robot_figures(out: str) -> int:
    curves = {}
    for name, label in (("ur5", "UR5 (6 joints)"), ("panda", "Franka Panda (7 joints)")):
        tr = Trainer(config_for("ballistic", robot=name, figures_at=())).run()
        snapshot(tr, out, name, ("lattice_map", "test_movements"))
        curves[label] = ([h["trial"] for h in tr.history], [h["velocity_error"][0] for h in tr.history])
    fig = plots.velocity_error_curves(curves, title="Velocity error ⟨‖v − u‖⟩ on real arms (ballistic schedules)")
    path = os.path.join(out, "robots_velocity_error.png")
    plots.save_figure(fig, path)
    print("wrote", os.path.relpath(path))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
