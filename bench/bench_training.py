"""Benchmark of learning speed: the book's experiment, ensembles, and the plain loop.

All rows are measured in the same run, each in a fresh subprocess (so that its
peak memory is its own):

(a) ``book``: one 15 × 24 lattice, the 10 000-trial ``ballistic`` experiment,
    physics included (IK and J M⁻¹ in blocks), evaluation excluded: trials/s;
(b) ``ensemble E``: E = 1, 16, 256 lattices learning at once (the first
    ``--ensemble-trials`` trials of the same schedule): lattice-trials/s and
    peak memory;
(c) ``plain``: the reference loop (per-trial IK and pulse response, the
    lattice's own ``forward`` and ``update_``, no blocks, no fused step) as the
    baseline, and the ratio of (a) to it.

For float32 and float64, on the CPU and, when present, CUDA.

    python bench/bench_training.py            # a table
    python bench/bench_training.py --json     # the same as JSON
    python bench/bench_training.py --profile  # where the time of one step goes
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import statistics
import subprocess
import sys
import time

import torch


def _peak_rss_mib() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0


def run_row(kind: str, dtype: str, device: str, ensemble: int, trials: int) -> dict:
    """Measure one row in this process."""
    from torch_ballistic.training import Trainer, config_for, plain_loop

    if device == "cuda":
        torch.cuda.reset_peak_memory_stats()
    base_rss = _peak_rss_mib()
    if kind == "plain":
        cfg = config_for("ballistic", dtype=dtype, device=device, trials=10_000)
        plain_loop(cfg, until=20)  # warm up
        t0 = time.perf_counter()
        plain_loop(cfg, until=trials)
        seconds = time.perf_counter() - t0
        n = trials
    else:
        cfg = config_for(
            "ballistic",
            dtype=dtype,
            device=device,
            trials=10_000,
            seeds=ensemble,
            eval_every=10_000,
            figures_at=(),
        )
        tr = Trainer(cfg)
        tr.run(until=trials)
        if device == "cuda":
            torch.cuda.synchronize()
        seconds = tr.timing.loop + tr.timing.physics
        n = trials * ensemble
    row = {
        "row": kind,
        "dtype": dtype,
        "device": device,
        "ensemble": ensemble,
        "trials": trials,
        "seconds": seconds,
        "rate": n / seconds,
        "peak_rss_mib": _peak_rss_mib(),
        "rss_increase_mib": _peak_rss_mib() - base_rss,
    }
    if kind != "plain":
        row["loop_seconds"] = tr.timing.loop
        row["physics_seconds"] = tr.timing.physics
    if device == "cuda":
        row["peak_cuda_mib"] = torch.cuda.max_memory_allocated() / 2**20
    return row


def profile_step(dtype: str = "float64", ensemble: int = 1) -> None:
    """Where the time of one lean step goes (torch profiler, CPU)."""
    from torch.profiler import ProfilerActivity, profile

    from torch_ballistic.training import Trainer, config_for

    cfg = config_for("ballistic", dtype=dtype, seeds=ensemble, eval_every=10_000, figures_at=())
    tr = Trainer(cfg)
    tr.run(until=1000)
    before = tr.timing.loop
    with profile(activities=[ProfilerActivity.CPU]) as prof:
        tr.run(until=3000)
    print(prof.key_averages().table(sort_by="self_cpu_time_total", row_limit=20))
    per_trial = (tr.timing.loop - before) / 2000 * 1e6
    print(f"lean step: {per_trial:.1f} µs per trial under the profiler (E={ensemble}, {dtype})")


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--json", action="store_true", help="print JSON instead of a table")
    p.add_argument("--repeat", type=int, default=3, help="runs of the book row (median reported)")
    p.add_argument("--ensemble-trials", type=int, default=2000, help="trials per ensemble row")
    p.add_argument("--plain-trials", type=int, default=500, help="trials of the plain loop")
    p.add_argument("--dtypes", default="float64,float32")
    p.add_argument("--devices", default=None, help="default: cpu, and cuda when available")
    p.add_argument("--profile", action="store_true", help="profile one step instead")
    p.add_argument("--_row", nargs=5, help=argparse.SUPPRESS)
    args = p.parse_args(argv)

    if args._row:
        kind, dtype, device, ensemble, trials = args._row
        print(json.dumps(run_row(kind, dtype, device, int(ensemble), int(trials))))
        return 0
    if args.profile:
        profile_step()
        profile_step(ensemble=256)
        return 0

    devices = args.devices.split(",") if args.devices else ["cpu"] + (["cuda"] if torch.cuda.is_available() else [])
    plan = []
    for device in devices:
        for dtype in args.dtypes.split(","):
            plan += [("book", dtype, device, 1, 10_000)] * args.repeat
            plan += [("ensemble", dtype, device, e, args.ensemble_trials) for e in (1, 16, 256)]
            plan += [("plain", dtype, device, 1, args.plain_trials)]
    results = []
    for i, (kind, dtype, device, e, trials) in enumerate(plan):
        if not args.json:
            print(f"[{i + 1}/{len(plan)}] {kind} {dtype} {device} E={e}", file=sys.stderr, flush=True)
        out = subprocess.run(
            [sys.executable, os.path.abspath(__file__), "--_row", kind, dtype, device, str(e), str(trials)],
            capture_output=True,
            text=True,
            check=True,
        )
        results.append(json.loads(out.stdout.strip().splitlines()[-1]))

    summary = []
    for device in devices:
        for dtype in args.dtypes.split(","):
            rows = [r for r in results if r["device"] == device and r["dtype"] == dtype]
            book = [r for r in rows if r["row"] == "book"]
            plain = next(r for r in rows if r["row"] == "plain")
            med = statistics.median(r["rate"] for r in book)
            summary.append(
                {
                    "device": device,
                    "dtype": dtype,
                    "book_trials_per_s": med,
                    "book_runs": [r["rate"] for r in book],
                    "plain_trials_per_s": plain["rate"],
                    "speedup_vs_plain": med / plain["rate"],
                    "ensembles": [
                        {
                            "E": r["ensemble"],
                            "lattice_trials_per_s": r["rate"],
                            "peak_rss_mib": r["peak_rss_mib"],
                            "peak_cuda_mib": r.get("peak_cuda_mib"),
                        }
                        for r in rows
                        if r["row"] == "ensemble"
                    ],
                }
            )
    info = {"torch": torch.__version__, "threads": torch.get_num_threads(), "cpus": os.cpu_count()}
    if args.json:
        print(json.dumps({"machine": info, "summary": summary, "rows": results}, indent=2))
        return 0
    print(f"torch {info['torch']}, {info['threads']} threads")
    print(f"{'device':6} {'dtype':7} {'row':22} {'rate':>14} {'peak RSS':>10}  note")
    for s in summary:
        d, t = s["device"], s["dtype"]
        runs = ", ".join(f"{x:,.0f}" for x in s["book_runs"])
        print(f"{d:6} {t:7} {'(a) book, 1 lattice':22} {s['book_trials_per_s']:>10,.0f} t/s {'':>10}  median of {runs}")
        for e in s["ensembles"]:
            mem = f"{e['peak_rss_mib']:,.0f} MiB"
            cuda = f", CUDA peak {e['peak_cuda_mib']:,.0f} MiB" if e.get("peak_cuda_mib") is not None else ""
            label = f"(b) ensemble E={e['E']}"
            print(f"{d:6} {t:7} {label:22} {e['lattice_trials_per_s']:>10,.0f} l-t/s {mem:>9}{cuda}")
        print(
            f"{d:6} {t:7} {'(c) plain loop':22} {s['plain_trials_per_s']:>10,.0f} t/s {'':>10}  "
            f"(a)/(c) = {s['speedup_vs_plain']:.1f}x"
        )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
