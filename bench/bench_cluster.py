"""Benchmark of ``train.py --cluster ray`` against the same command in one process.

Each row runs a command twice, as a user would, each a fresh process: without ``--cluster``, then
with ``--cluster ray`` (a local Ray instance of a worker per CPU, started by the command). It
reports the whole processes' seconds, members per second and their ratio, and checks that the two
runs' final checkpoints are equal bit for bit (the configuration's member states, the history,
the streams; not the run id).

Rows:

- ``gravity``: ``--preset gravity --sweep sigma_out_i=0.5,1,2 --seeds 2 --trials 3000`` (the
  cluster issue's acceptance command: 6 members on the MuJoCo plant);
- ``gravity-long``: the same with 10 000 trials, measured on the plant at the start and the end;
- ``mlp``: ``--learner mlp --seeds 4 --trials 3000``.

    python bench/bench_cluster.py              # a table (about 5 minutes on 2 cores)
    python bench/bench_cluster.py --json
    python bench/bench_cluster.py --quick      # a small sweep, to check the script
"""

from __future__ import annotations

import argparse
import json
import math
import os
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import torch

ROOT = Path(__file__).resolve().parents[1]

ROWS = {
    "gravity": ["--preset", "gravity", "--sweep", "sigma_out_i=0.5,1,2", "--seeds", "2", "--trials", "3000"],
    "gravity-long": [
        "--preset",
        "gravity",
        "--sweep",
        "sigma_out_i=0.5,1,2",
        "--seeds",
        "2",
        "--trials",
        "10000",
        "--set",
        "plant_every=10000",
    ],  # fmt: skip
    "mlp": ["--learner", "mlp", "--seeds", "4", "--trials", "3000"],
}
QUICK = {"quick": ["--sweep", "alpha=0.25,2", "--seeds", "1", "--trials", "60", "--set", "shape=(4,5)",
                   "--set", "block=32", "--set", "figures_at=()"]}  # fmt: skip


def _same(a, b) -> bool:
    """Equal bit for bit (NaN equal to NaN): tensors, lists, dicts, numbers."""
    if isinstance(a, dict):
        return isinstance(b, dict) and list(a) == list(b) and all(_same(a[k], b[k]) for k in a)
    if isinstance(a, (list, tuple)):
        return isinstance(b, (list, tuple)) and len(a) == len(b) and all(map(_same, a, b))
    if isinstance(a, torch.Tensor):
        return isinstance(b, torch.Tensor) and a.dtype == b.dtype and torch.equal(a, b)
    if isinstance(a, float) and math.isnan(a):
        return isinstance(b, float) and math.isnan(b)
    return a == b


def _run(argv: list[str], logdir: str, name: str) -> float:
    """Seconds of ``train.py argv`` as a whole process (it must succeed)."""
    t0 = time.perf_counter()
    subprocess.run([sys.executable, str(ROOT / "train.py"), *argv, "--logdir", logdir, "--name", name,
                    "--no-progress"], check=True, capture_output=True, cwd=ROOT)  # fmt: skip
    return time.perf_counter() - t0


def measure(row: str, argv: list[str], repeat: int) -> dict:
    from torch_ballistic.checkpoints import read_checkpoint
    from torch_ballistic.cli import config_from_argv

    members = config_from_argv(argv).ensemble
    local, ray = [], []
    with tempfile.TemporaryDirectory() as logdir:
        for k in range(repeat):
            local.append(_run(argv, logdir, f"local{k}"))
            ray.append(_run([*argv, "--cluster", "ray"], logdir, f"ray{k}"))
        a, b = (read_checkpoint(os.path.join(logdir, name, "checkpoint.pt")) for name in ("local0", "ray0"))
    a.pop("run_id")
    b.pop("run_id")
    t_local, t_ray = statistics.median(local), statistics.median(ray)
    return {"row": row, "members": members, "local_s": t_local, "ray_s": t_ray,
            "local_members_per_s": members / t_local, "ray_members_per_s": members / t_ray,
            "ratio": t_local / t_ray, "same": _same(a, b), "repeat": repeat}  # fmt: skip


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--json", action="store_true", help="print JSON instead of a table")
    p.add_argument("--repeat", type=int, default=1, help="runs of each command (median reported)")
    p.add_argument("--rows", default=",".join(ROWS), help=f"rows to run, of {', '.join(ROWS)}")
    p.add_argument("--quick", action="store_true", help="a small sweep only (checks the script)")
    args = p.parse_args(argv)
    if args.repeat < 1:
        p.error(f"--repeat must be >= 1, got {args.repeat}")
    rows = QUICK if args.quick else {}
    if not args.quick:
        unknown = [r for r in args.rows.split(",") if r not in ROWS]
        if unknown:
            p.error(f"--rows: unknown rows {unknown}; the rows are {', '.join(ROWS)}")
        rows = {r: ROWS[r] for r in args.rows.split(",")}
    results = []
    for i, (row, row_argv) in enumerate(rows.items()):
        if not args.json:
            print(f"[{i + 1}/{len(rows)}] {row}", file=sys.stderr, flush=True)
        results.append(measure(row, row_argv, args.repeat))
    if args.json:
        print(json.dumps({"cpus": os.cpu_count(), "rows": results}, indent=2))
        return 0
    print(f"whole processes on {os.cpu_count()} CPU(s); --cluster ray: a local Ray instance started by the command")
    print(f"{'row':<14} {'members':>7} {'local s':>8} {'ray s':>8} {'members/s local':>16} {'ray':>8} "
          f"{'ray / local':>11}  same")  # fmt: skip
    for r in results:
        print(
            f"{r['row']:<14} {r['members']:>7} {r['local_s']:>8.1f} {r['ray_s']:>8.1f} "
            f"{r['local_members_per_s']:>16.3f} {r['ray_members_per_s']:>8.3f} {r['ratio']:>10.2f}x  {r['same']}"
        )
    return 0


if __name__ == "__main__":
    sys.exit(main())
