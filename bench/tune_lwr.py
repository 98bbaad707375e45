"""The hyper-parameter sweep that chose the defaults of ``--learner lwr`` (lwr_k, lwr_bandwidth,
lwr_ridge, lwr_memory).

The measure: the final ``table_velocity_error`` (median over the seeds 100, 101, 102; seeds 0–2
are the ones reported elsewhere) of the chapter's default experiment with the lwr learner,
``config_for("ballistic", learner="lwr", figures_at=())``, 10 000 trials.

How: the error at the end depends only on the stored trials and the query rule. So each seed
runs once with the current defaults (a Trainer, evaluated at the start and the end only: the
evaluations change nothing that is learned), its memory is kept, and every (k, bandwidth, ridge)
is measured on that memory; a smaller memory cap keeps the last M trials of it, as the ring
would. This is an approximation (another setting would have sent other commands, hence stored
other (τ, v) pairs at the same θ), so the best settings are then confirmed by full Trainer runs.

The µs per trial of the confirming runs are the Trainer's loop (the learner and the per-trial physics);
on a shared machine they vary with its load.

    python bench/tune_lwr.py            # the sweep (about 5 minutes on 2 cores)
    python bench/tune_lwr.py --quick    # a smoke test: 2 000 trials, one seed, a few settings
"""

from __future__ import annotations

import argparse
import itertools
import statistics
import time

import torch

from torch_ballistic import metrics
from torch_ballistic.evaluation import TABLE_POINTS, TABLE_SEED, table_velocity_error
from torch_ballistic.lwr import LWRLearner
from torch_ballistic.training import Trainer, config_for

SEEDS = (100, 101, 102)
KS = (8, 16, 32, 64, 128)
BANDWIDTHS = (0.125, 0.25, 0.5, 1.0)  # 2 measured like 1 (the weights are then nearly flat), a little worse
RIDGES = (0.0, 1e-4, 1e-3, 1e-2)  # 0.1 measured far worse everywhere (0.27 or more)
PREVIOUS = (32, 0.5, 1e-3)  # the defaults before this sweep (k, bandwidth, ridge), confirmed for comparison
MEMORIES = (1000, 2500, 5000, 10_000)


def _config(seed: int, trials: int, **fields):
    return config_for("ballistic", learner="lwr", figures_at=(), seed=seed, trials=trials, eval_every=trials,
                      **fields)  # fmt: skip


def _table(trainer: Trainer) -> tuple[torch.Tensor, torch.Tensor]:
    """The table measure's configurations and the ideal arm's P(θ) there (as the Trainer makes them)."""
    theta = metrics.map_points(trainer.arm, trainer.table, n=TABLE_POINTS, seed=TABLE_SEED)
    return theta, trainer.arm.pulse_matrix(theta)


def _learner(trained: LWRLearner, *, k: int, bandwidth: float, ridge: float, memory: int) -> LWRLearner:
    """A learner of these settings holding the last ``memory`` trials of ``trained``'s (full-length) memory."""
    out = LWRLearner(trained.prior_w, trained.prior_A, k=k, bandwidth=bandwidth, ridge=ridge, memory=memory)
    state = trained.state_dict()
    if memory == trained.memory:
        out.load_state_dict(state)
        return out
    n = int(trained.count[0])  # the trained memory never wrapped (memory ≥ trials): slots in order of the trials
    for i in range(max(0, n - memory), n):
        th, v, tau = state["theta"][:, i], state["v"][:, i], state["tau"][:, i]
        out.observe(th, v, tau, v)
    return out


def _row(errors: list[float], initial: list[float]) -> tuple[float, float]:
    return statistics.median(errors), statistics.median(e / i for e, i in zip(errors, initial, strict=True))


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--quick", action="store_true", help="2 000 trials, one seed, a few settings")
    args = parser.parse_args(argv)
    torch.set_num_threads(1)
    t_start = time.perf_counter()
    seeds = SEEDS[:1] if args.quick else SEEDS
    trials = 2000 if args.quick else 10_000
    ks, bws, ridges = ((32, 64), (0.25, 0.5), (0.0, 1e-3)) if args.quick else (KS, BANDWIDTHS, RIDGES)
    memories = (500, 2000) if args.quick else MEMORIES
    base = _config(seeds[0], trials)
    defaults = (base.lwr_k, base.lwr_bandwidth, base.lwr_ridge, base.lwr_memory)
    print(f"lwr sweep: {trials} trials, seeds {', '.join(map(str, seeds))}; memories recorded with the defaults "
          f"k={defaults[0]}, bandwidth={defaults[1]:g}, ridge={defaults[2]:g}, memory={defaults[3]}")  # fmt: skip
    runs = []
    for seed in seeds:
        t0 = time.perf_counter()
        tr = Trainer(_config(seed, trials)).run()
        theta, P = _table(tr)
        runs.append((tr, theta, P, tr.history[0]["table_velocity_error"][0], tr.history[-1]["table_velocity_error"][0]))
        print(f"  seed {seed}: initial {runs[-1][3]:.4f}, final {runs[-1][4]:.4f} "
              f"({time.perf_counter() - t0:.0f} s, {tr.timing.loop / trials * 1e6:.0f} µs per trial)")  # fmt: skip
    initial = [r[3] for r in runs]

    def measure(**settings) -> list[float]:
        return [float(table_velocity_error(_learner(tr.learner, **settings), theta, P, 1)[0])
                for tr, theta, P, _, _ in runs]  # fmt: skip

    results = {}
    for k, bw, ridge in itertools.product(ks, bws, ridges):
        results[k, bw, ridge] = _row(measure(k=k, bandwidth=bw, ridge=ridge, memory=trials), initial)
    best = sorted(results, key=lambda s: results[s][0])
    print(f"\n### (k, bandwidth, ridge) on the stored memories (memory {trials}); median over seeds "
          f"{', '.join(map(str, seeds))}\n")  # fmt: skip
    print("| k | bandwidth | " + " | ".join(f"ridge {r:g}" for r in ridges) + " |")
    print("|---:|---:|" + "---:|" * len(ridges))
    for k, bw in itertools.product(ks, bws):
        cells = []
        for r in ridges:
            e, _ = results[k, bw, r]
            cells.append(f"**{e:.4f}**" if (k, bw, r) == best[0] else f"{e:.4f}")
        print(f"| {k} | {bw:g} | " + " | ".join(cells) + " |")
    k, bw, ridge = best[0]
    print(f"\nbest: k={k}, bandwidth={bw:g}, ridge={ridge:g}: table error {results[best[0]][0]:.4f} "
          f"(final/initial {results[best[0]][1]:.3f})")  # fmt: skip

    print(f"\n### memory cap (the last M trials; k={k}, bandwidth={bw:g}, ridge={ridge:g})\n")
    print("| memory | table error | final / initial |")
    print("|---:|---:|---:|")
    for m in memories:
        if m >= k:
            e, q = _row(measure(k=k, bandwidth=bw, ridge=ridge, memory=m), initial)
            print(f"| {m} | {e:.4f} | {q:.3f} |")

    if not args.quick:
        print("\n### confirmed by Trainer runs (each setting learns from its own commands)\n")
        print("| k | bandwidth | ridge | memory | table error | final / initial | µs per trial |")
        print("|---:|---:|---:|---:|---:|---:|---:|")
        confirm = list(dict.fromkeys([best[0], best[1], PREVIOUS]))
        for k_, bw_, r_ in confirm:
            errors, rates = [], []
            for seed in seeds:
                tr = Trainer(_config(seed, trials, lwr_k=k_, lwr_bandwidth=bw_, lwr_ridge=r_)).run()
                errors.append(tr.history[-1]["table_velocity_error"][0])
                rates.append(tr.timing.loop / trials * 1e6)
            e, q = _row(errors, initial)
            print(f"| {k_} | {bw_:g} | {r_:g} | {trials} | {e:.4f} | {q:.3f} | {statistics.median(rates):.0f} |")
    print(f"\n({time.perf_counter() - t_start:.0f} s)")


if __name__ == "__main__":
    main()
