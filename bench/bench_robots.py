"""Benchmark of a trial on real arms: the chapter's 3-joint arm, the UR5 (6) and the Panda (7).

Each arm runs the ``ballistic`` schedules on the impulse plant (``Trainer`` without
evaluations), in a fresh subprocess, all in the same run, and reports per trial:

- the learning loop (the compiled ``learn_``: winner search over n joint values,
  τ = A_s u with A_s n × 3, v = P τ, the rule);
- the block physics (IK from the workspace, P = J M⁻¹ in batches of 1 024);

and the ratio of each to the 3-joint arm's. Needs the extra ``robots``.

    python bench/bench_robots.py            # a table
    python bench/bench_robots.py --json     # the same as JSON
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys

ARMS = ("chapter", "ur5", "panda")


def run_row(arm: str, trials: int) -> dict:
    """One arm's run in this process: µs per trial of the loop and of the physics."""
    import torch

    from torch_ballistic.training import Trainer, config_for

    torch.set_num_threads(1)  # as train.py runs a single lattice
    cfg = config_for("ballistic", trials=trials, eval_every=trials, figures_at=(),
                     robot="" if arm == "chapter" else arm)  # fmt: skip
    tr = Trainer(cfg)
    tr.run(until=1)  # the first trial: loads the kernels, draws the first block
    loop0 = tr.timing.loop
    tr.run(until=trials)
    blocks = -(-trials // cfg.block)
    return {
        "arm": arm,
        "joints": tr.arm.n_joints,
        "trials": trials,
        "loop_us_per_trial": (tr.timing.loop - loop0) / (trials - 1) * 1e6,
        "physics_us_per_trial": tr.timing.physics / (blocks * cfg.block) * 1e6,
    }


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--json", action="store_true", help="print JSON instead of a table")
    p.add_argument("--trials", type=int, default=10_000)
    p.add_argument("--repeat", type=int, default=3, help="runs per arm (median reported)")
    p.add_argument("--arms", default=",".join(ARMS))
    p.add_argument("--_row", nargs=2, help=argparse.SUPPRESS)
    args = p.parse_args(argv)
    if args._row:
        print(json.dumps(run_row(args._row[0], int(args._row[1]))))
        return 0
    arms = args.arms.split(",")
    rows = []
    for _ in range(args.repeat):
        for arm in arms:  # interleaved, so that a slow spell of the machine hits every arm alike
            out = subprocess.run([sys.executable, os.path.abspath(__file__), "--_row", arm, str(args.trials)],
                                 capture_output=True, text=True, check=True)  # fmt: skip
            rows.append(json.loads(out.stdout.strip().splitlines()[-1]))
    summary = {}
    for arm in arms:
        mine = [r for r in rows if r["arm"] == arm]
        summary[arm] = {
            "joints": mine[0]["joints"],
            "loop_us_per_trial": statistics.median(r["loop_us_per_trial"] for r in mine),
            "physics_us_per_trial": statistics.median(r["physics_us_per_trial"] for r in mine),
        }
    base = summary.get(arms[0])
    for s in summary.values():
        s["loop_ratio"] = s["loop_us_per_trial"] / base["loop_us_per_trial"]
        s["physics_ratio"] = s["physics_us_per_trial"] / base["physics_us_per_trial"]
    if args.json:
        print(json.dumps({"summary": summary, "rows": rows}, indent=2))
        return 0
    ratio = "x " + arms[0]
    print(f"{'arm':8} {'n':>2} {'loop us/trial':>14} {ratio:>10} {'physics us/trial':>17} {ratio:>10}")
    for arm, s in summary.items():
        print(f"{arm:8} {s['joints']:>2} {s['loop_us_per_trial']:>14.2f} {s['loop_ratio']:>10.2f} "
              f"{s['physics_us_per_trial']:>17.2f} {s['physics_ratio']:>10.2f}")  # fmt: skip
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
