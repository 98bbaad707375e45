"""The learners side by side: the map (with each readout), the map without lateral interaction,
an MLP and locally weighted regression, on the chapter's default experiment.

Every learner runs the same trials (the trial stream depends on the seed alone), starts from
the same prior (the map's initial state of (13.8), same α and seeds) and is measured the same
way: ``eval/table_velocity_error``, ⟨‖v − u‖⟩ of its command at 64 fixed table configurations
× 16 unit directions, v the ideal arm's response (docs/science.md §11). Each row runs in a
fresh subprocess (its peak memory is its own), seeds one after another, torch on 1 thread.

Per row it reports the table error at 500, 2 000 and 10 000 trials (median over the seeds,
with the lowest and highest), µs per trial (the learning loop and the trial physics, without
the evaluations), the learner's state in MiB and the process's peak resident memory. The
baselines' hyper-parameters were chosen on seeds 100–102 (bench/tune_mlp.py,
bench/tune_lwr.py, bench/tune_readout.py); the reported seeds are 0–2.

    python bench/bench_learners.py                       # the table, seeds 0-2, 10 000 trials
    python bench/bench_learners.py --json                # the same as JSON
    python bench/bench_learners.py --figure docs/figures/learners.png
    python bench/bench_learners.py --quick               # 2 000 trials, one seed: a smoke run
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

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))

ROWS: dict[str, dict] = {
    "map": {},
    "map, blend readout": {"readout": "blend"},
    "map, linear readout": {"readout": "linear"},
    "map, linear readout, A* from it": {"readout": "linear", "readout_learning": "readout"},
    "no-lateral map": {"sigma_out_i": 0.0, "sigma_out_f": 0.0},
    "mlp": {"learner": "mlp"},
    "lwr": {"learner": "lwr"},
}
"""The rows: configuration fields over the ``ballistic`` preset."""

AT = (500, 2_000, 10_000)
"""The trials at which the table error is reported."""


def _state_bytes(state) -> int:
    import torch

    if isinstance(state, torch.Tensor):
        return state.numel() * state.element_size()
    if isinstance(state, dict):
        return sum(_state_bytes(v) for v in state.values())
    if isinstance(state, (list, tuple)):
        return sum(_state_bytes(v) for v in state)
    return 0


def worker(row: str, seeds: list[int], trials: int) -> dict:
    """One row in this process: every seed's table-error curve, µs per trial and state size
    (torch on one thread while each trainer runs)."""
    from torch_ballistic.config import config_for
    from torch_ballistic.training import Trainer

    out = {"row": row, "seeds": seeds, "curves": [], "us_per_trial": [], "state_mib": None}
    for seed in seeds:
        cfg = config_for("ballistic", seed=seed, trials=trials, figures_at=(), map_every=trials, **ROWS[row])
        tr = Trainer(cfg, threads=1)
        tr.run()
        out["curves"].append([(h["trial"], h["table_velocity_error"][0]) for h in tr.history])
        out["us_per_trial"].append((tr.timing.loop + tr.timing.physics) / trials * 1e6)
        out["state_mib"] = _state_bytes(tr.learner.state_dict()) / 2**20
    out["peak_rss_mib"] = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0
    return out


def _run_row(row: str, seeds: list[int], trials: int) -> dict:
    cmd = [sys.executable, __file__, "--worker", row, "--seeds", ",".join(map(str, seeds)), "--trials", str(trials)]
    t0 = time.perf_counter()
    done = subprocess.run(cmd, capture_output=True, text=True, cwd=ROOT)
    if done.returncode != 0:
        raise SystemExit(f"bench_learners: row {row!r} failed:\n{done.stderr[-3000:]}")
    result = json.loads(done.stdout.strip().splitlines()[-1])
    result["wall_seconds"] = time.perf_counter() - t0
    return result


def _at(curve, trial: int) -> float | None:
    got = [e for t, e in curve if t == trial]
    return got[0] if got else None


def summary(result: dict, at=AT) -> dict:
    """Median, lowest and highest table error over the seeds at each of ``at``."""
    errors = {}
    for t in at:
        xs = [x for x in (_at(c, t) for c in result["curves"]) if x is not None]
        if xs:
            errors[t] = {"median": statistics.median(xs), "min": min(xs), "max": max(xs)}
    initial = statistics.median(c[0][1] for c in result["curves"])
    return {"initial": initial, "errors": errors, "us_per_trial": statistics.median(result["us_per_trial"]),
            "state_mib": result["state_mib"], "peak_rss_mib": result["peak_rss_mib"]}  # fmt: skip


def table(results: list[dict], at=AT) -> str:
    """The markdown table of the rows."""
    head = ["learner", *(f"error at {t:,}" for t in at), "µs / trial", "state MiB", "peak RSS MiB"]
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for r in results:
        s = summary(r, at)
        cells = [r["row"]]
        for t in at:
            e = s["errors"].get(t)
            cells.append("-" if e is None else f"{e['median']:.4f} ({e['min']:.4f}–{e['max']:.4f})")
        cells += [f"{s['us_per_trial']:.0f}", f"{s['state_mib']:.2f}", f"{s['peak_rss_mib']:.0f}"]
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines)


def figure(results: list[dict], path: str) -> None:
    """Table error against trials, log–log, every row: the median over the seeds, the seeds'
    spread (lowest to highest) shaded."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import numpy as np

    fig, ax = plt.subplots(figsize=(7.5, 4.8), dpi=120)
    for r in results:
        curves = r["curves"]
        trials = np.array([t for t, _ in curves[0]], dtype=float)
        errors = np.array([[e for _, e in c] for c in curves])
        keep = trials > 0
        med = np.median(errors, axis=0)
        (line,) = ax.plot(trials[keep], med[keep], label=r["row"], lw=1.4)
        if len(curves) > 1:
            ax.fill_between(trials[keep], errors.min(0)[keep], errors.max(0)[keep], color=line.get_color(), alpha=0.18)
    ax.set_xscale("log")
    ax.set_yscale("log")
    ax.set_xlabel("trials")
    ax.set_ylabel("table velocity error ⟨‖v − u‖⟩")
    seeds = ", ".join(map(str, results[0]["seeds"]))
    ax.set_title(f"Learners on the same trials (seeds {seeds}; median, spread shaded; our measurements)", fontsize=9)
    ax.grid(True, which="both", alpha=0.3)
    ax.legend(fontsize=8)
    fig.tight_layout()
    tmp = path + ".tmp.png"
    fig.savefig(tmp)
    plt.close(fig)
    os.replace(tmp, path)


def main(argv=None) -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0], formatter_class=argparse.RawTextHelpFormatter)
    p.add_argument("--seeds", default="0,1,2", help="seeds, comma-separated (default 0,1,2)")
    p.add_argument("--trials", type=int, default=10_000)
    p.add_argument("--rows", default=";".join(ROWS), help="rows, separated by ';', of: " + "; ".join(ROWS))
    p.add_argument("--json", action="store_true", help="print JSON instead of the table")
    p.add_argument("--figure", metavar="PNG", help="also draw the error curves into this file")
    p.add_argument("--quick", action="store_true", help="2 000 trials, seed 0")
    p.add_argument("--worker", help=argparse.SUPPRESS)
    a = p.parse_args(argv)
    seeds = [int(s) for s in a.seeds.split(",")]
    if a.worker:
        print(json.dumps(worker(a.worker, seeds, a.trials)))
        return
    if a.quick:
        a.trials, seeds = 2_000, [0]
    rows = [r.strip() for r in a.rows.split(";") if r.strip()]
    unknown = [r for r in rows if r not in ROWS]
    if unknown:
        p.error(f"--rows: unknown {unknown}; the rows are: {'; '.join(ROWS)}")
    results = []
    for row in rows:
        print(f"  {row} ...", file=sys.stderr, flush=True)
        results.append(_run_row(row, seeds, a.trials))
    at = tuple(t for t in AT if t <= a.trials) or (a.trials,)
    if a.figure:
        figure(results, a.figure)
    if a.json:
        rows_out = [dict(r, summary=summary(r, at)) for r in results]
        print(json.dumps({"trials": a.trials, "seeds": seeds, "rows": rows_out}))
    else:
        print(table(results, at))


if __name__ == "__main__":
    main()
