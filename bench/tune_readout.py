"""How the map's readouts were chosen: K, the bandwidth h / d_K and the ridge λ of the blend and
linear readouts (torch_ballistic.readout, docs/science.md §11), on seeds that are not reported.

For each seed the default experiment's map is learned once with the chapter's rule and
readout (10 000 trials); then every readout setting is applied to the learned map and
measured on the table (``eval/table_velocity_error``'s points and directions). The table
lists the median over the seeds and its ratio to the winner's readout, best first.

    python bench/tune_readout.py                     # seeds 100-102, the default arm
    python bench/tune_readout.py --robot ur5         # a real arm (n joints), its own defaults
    python bench/tune_readout.py --quick             # one seed, fewer settings
"""

from __future__ import annotations

import argparse
import itertools
import statistics

import torch


def learned_map(seed: int, trials: int, robot: str = ""):
    """The trainer of the default experiment (with ``robot``), run to the end, readout 'winner'."""
    from torch_ballistic.config import config_for
    from torch_ballistic.training import Trainer

    tr = Trainer(config_for("ballistic", seed=seed, trials=trials, figures_at=(), eval_every=trials, robot=robot),
                 threads=1)  # fmt: skip
    tr.run()
    return tr


def table_error(tr, readout: str, k: int, bandwidth: float, ridge: float) -> float:
    from torch_ballistic.evaluation import table_velocity_error

    lat = tr.lattice
    lat.set_readout_(readout, k, bandwidth=bandwidth, ridge=ridge)
    theta, P = tr._points["table"], tr._points["table_P"]
    return float(table_velocity_error(tr.learner, theta, P, 1)[0])


def settings(n: int, quick: bool):
    """(readout, K, bandwidth, ridge) to try for configurations of n joints."""
    yield ("winner", 1, 0.5, 0.0)
    ks_blend = (2, n, 2 * n, 3 * n) if not quick else (n, 2 * n)
    ks_linear = (2 * (n + 1), 3 * (n + 1), 4 * (n + 1), 6 * (n + 1)) if not quick else (4 * (n + 1),)
    bands = (0.25, 0.5, 1.0, 2.0) if not quick else (0.5,)
    for k, h in itertools.product(ks_blend, bands):
        yield ("blend", k, h, 0.0)
    for k, h, lam in itertools.product(ks_linear, bands, (1e-5, 1e-4, 1e-3, 1e-2) if not quick else (1e-4,)):
        yield ("linear", k, h, lam)


def main(argv=None) -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--seeds", default="100,101,102")
    p.add_argument("--trials", type=int, default=10_000)
    p.add_argument("--robot", default="", help="ur5 or panda (default: the default arm)")
    p.add_argument("--quick", action="store_true")
    p.add_argument("--top", type=int, default=20, help="rows of the table (best first)")
    a = p.parse_args(argv)
    torch.set_num_threads(1)
    seeds = [int(s) for s in a.seeds.split(",")][: 1 if a.quick else None]
    results: dict[tuple, list[float]] = {}
    for seed in seeds:
        tr = learned_map(seed, a.trials, a.robot)
        n = tr.arm.n_joints
        sites = tr.lattice.n_sites
        for s in settings(n, a.quick):
            if s[1] <= sites:
                results.setdefault(s, []).append(table_error(tr, *s))
    base = statistics.median(results[("winner", 1, 0.5, 0.0)])
    rows = sorted(results.items(), key=lambda kv: statistics.median(kv[1]))
    print(f"arm: {a.robot or 'the chapter'} ({n} joints), seeds {', '.join(map(str, seeds))}, {a.trials} trials")
    print("| readout | K | h / d_K | ridge | table error (median) | ratio to winner |")
    print("|---|---|---|---|---|---|")
    shown = rows[: a.top] + [r for r in rows[a.top :] if r[0][0] == "winner"]
    for (readout, k, h, lam), xs in shown:
        m = statistics.median(xs)
        hs = "-" if readout == "winner" else f"{h:g}"
        ls = "-" if readout != "linear" else f"{lam:g}"
        print(f"| {readout} | {k} | {hs} | {ls} | {m:.5f} | {m / base:.3f} |")
    best_blend = min((kv for kv in rows if kv[0][0] == "blend"), key=lambda kv: statistics.median(kv[1]))
    print(f"best blend: K={best_blend[0][1]} h/d_K={best_blend[0][2]:g}: {statistics.median(best_blend[1]) / base:.3f}")


if __name__ == "__main__":
    main()
