"""The hyper-parameter sweep that chose the defaults of ``--learner mlp`` (``mlp_width``,
``mlp_depth``, ``mlp_lr``, ``mlp_batch`` of :class:`~torch_ballistic.config.TrainConfig`).

The chapter's default experiment (``config_for("ballistic", learner="mlp")``: 10 000 trials on the
ideal arm, no figures), for each setting: one field varied at a time around a base setting
(width {32, 64, 128}, depth {1, 2, 3}, lr {3e-4, 1e-3, 3e-3}, batch {32, 64, 128}), each on the
seeds 100, 101, 102 (not the seeds 0–2 that the docs report), run as one ensemble of three
members (member k equals the single run of its seed, tests/test_mlp.py). Measured: the final
``table_velocity_error`` (median over the seeds, and each seed's), the initial one, and the
learning loop's µs per trial (of the three members together).

    python bench/tune_mlp.py                    # one round around the base 64,2,1e-3,64: a markdown table
    python bench/tune_mlp.py --quick            # every setting for 200 trials on one seed (a smoke test)
    python bench/tune_mlp.py --base 32,1,3e-3,128 --jobs 2 --json

The defaults (width 32, depth 1, lr 3e-3, batch 128) came from four rounds, each around the best of
the one before: ``--base 64,2,1e-3,64`` (the first guess), ``64,1,1e-3,64``, ``32,1,1e-3,128`` and
``32,1,3e-3,128`` (``--jobs 2``: 1–2 min a round on 2 cores for the depth-1 rounds, 5 for the first).
The µs per trial are of runs two at a time on a shared machine: compare them within a round only.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import sys
import time
from concurrent.futures import ProcessPoolExecutor

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
if ROOT not in sys.path:
    sys.path.insert(0, ROOT)

FIELDS = ("mlp_width", "mlp_depth", "mlp_lr", "mlp_batch")
VALUES = {
    "mlp_width": (32, 64, 128),
    "mlp_depth": (1, 2, 3),
    "mlp_lr": (3e-4, 1e-3, 3e-3),
    "mlp_batch": (32, 64, 128),
}
BASE = {"mlp_width": 64, "mlp_depth": 2, "mlp_lr": 1e-3, "mlp_batch": 64}


def settings(base: dict) -> list[dict]:
    """The base setting, then each field's other values with the rest at the base (no repeats)."""
    out = [dict(base)]
    for field in FIELDS:
        for value in VALUES[field]:
            s = {**base, field: value}
            if s not in out:
                out.append(s)
    return out


def run_setting(setting: dict, trials: int, seeds: int, first_seed: int) -> dict:
    """One setting on ``seeds`` seeds (one ensemble): its errors and speed."""
    import torch

    from torch_ballistic.config import config_for
    from torch_ballistic.training import Trainer

    torch.set_num_threads(1)
    cfg = config_for("ballistic", learner="mlp", figures_at=(), trials=trials, seed=first_seed, seeds=seeds,
                     **setting)  # fmt: skip
    t0 = time.perf_counter()
    tr = Trainer(cfg).run()
    final = [float(x) for x in tr.history[-1]["table_velocity_error"]]
    initial = [float(x) for x in tr.history[0]["table_velocity_error"]]
    return {
        **setting,
        "seeds": cfg.member_seeds(),
        "final": final,
        "initial": initial,
        "final_median": statistics.median(final),
        "initial_median": statistics.median(initial),
        "ratio_median": statistics.median(f / i for f, i in zip(final, initial, strict=True)),
        "us_per_trial": tr.timing.loop / trials * 1e6,
        "startup_s": tr.timing.startup,
        "wall_s": time.perf_counter() - t0,
    }


def table(rows: list[dict], base: dict) -> str:
    """The rows as a markdown table, the base setting marked."""
    head = ("| width | depth | lr | batch | final error (median) | per seed |"
            " final / initial | µs / trial (seeds together) |\n"
            "|---:|---:|---:|---:|---:|---|---:|---:|")  # fmt: skip
    lines = [head]
    for r in rows:
        mark = " (base)" if all(r[f] == base[f] for f in FIELDS) else ""
        seeds = ", ".join(f"{x:.4f}" for x in r["final"])
        setting = f"| {r['mlp_width']} | {r['mlp_depth']} | {r['mlp_lr']:g} | {r['mlp_batch']} |"
        rest = f"{r['ratio_median']:.3f} | {r['us_per_trial']:.0f} |"
        lines.append(f"{setting} {r['final_median']:.4f}{mark} | {seeds} | {rest}")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0], formatter_class=argparse.RawTextHelpFormatter)
    p.add_argument("--quick", action="store_true", help="every setting for 200 trials on one seed")
    p.add_argument("--trials", type=int, default=None, help="trials per run (default 10 000; --quick 200)")
    p.add_argument("--seeds", type=int, default=None, help="seeds per setting (default 3; --quick 1)")
    p.add_argument("--first-seed", type=int, default=100, help="the first seed (default 100)")
    p.add_argument("--base", default=None, help="the base setting WIDTH,DEPTH,LR,BATCH (default 64,2,1e-3,64)")
    p.add_argument("--jobs", type=int, default=1, help="settings run in parallel, one process each (default 1)")
    p.add_argument("--json", action="store_true", help="print the rows as JSON instead of a table")
    args = p.parse_args(argv)
    trials = args.trials if args.trials is not None else (200 if args.quick else 10_000)
    seeds = args.seeds if args.seeds is not None else (1 if args.quick else 3)
    base = dict(BASE)
    if args.base:
        w, d, lr, b = args.base.split(",")
        base = {"mlp_width": int(w), "mlp_depth": int(d), "mlp_lr": float(lr), "mlp_batch": int(b)}
    todo = settings(base)
    t0 = time.perf_counter()
    if args.jobs > 1:
        with ProcessPoolExecutor(args.jobs) as pool:
            futures = [pool.submit(run_setting, s, trials, seeds, args.first_seed) for s in todo]
            rows = [f.result() for f in futures]
    else:
        rows = []
        for s in todo:
            rows.append(run_setting(s, trials, seeds, args.first_seed))
            print(f"  {s}: {rows[-1]['final_median']:.4f} ({rows[-1]['wall_s']:.0f} s)", file=sys.stderr, flush=True)
    if args.json:
        print(json.dumps({"trials": trials, "base": base, "rows": rows}, indent=1))
    else:
        print(f"{trials} trials, seeds {rows[0]['seeds']}, base {base}; {time.perf_counter() - t0:.0f} s in all\n")
        print(table(rows, base))
        best = min(rows, key=lambda r: r["final_median"])
        chosen = ", ".join(f"{f}={best[f]}" for f in FIELDS)
        print(f"\nlowest median final error: {chosen} ({best['final_median']:.4f})")
    return 0


if __name__ == "__main__":
    sys.exit(main())
