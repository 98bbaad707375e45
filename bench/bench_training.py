"""Benchmark of learning speed: the compiled rule against the torch step and the plain loop.

Every row is measured in the same run, each in a fresh subprocess (so that its
peak memory and start-up are its own). CPU rows; CUDA rows too when present.

(a) ``book``: one 15 × 24 lattice, the 10 000-trial ``ballistic`` experiment
    (``Trainer`` without evaluations): the learning loop alone (compiled
    ``learn_``) and with the block physics (IK and J M⁻¹ in batches), trials/s
    of wall time, the next block drawn ahead in a helper thread where it applies
    (``torch_ballistic/blocks.py``); ``book_in_place`` the same with
    ``Trainer.draw_ahead = False`` (each block's physics in the run's thread);
(b) ``ensemble E``: E = 1, 16, 256 lattices learning at once (the first
    ``--ensemble-trials`` trials of the same schedule): lattice-trials/s, loop
    and physics apart, peak memory; ``sweep``: the README's example sweep
    (σ′_i × α, 5 × 3 settings × 4 seeds = 60 lattices, 10 000 trials);
(c) ``torch``: (a)'s trials with the compiled kernels switched off — the same
    rule as a loop of torch operations (what runs on CUDA): trials/s;
(d) ``plain``: the reference loop (per-trial IK and pulse response, the
    lattice's ``forward`` and ``update_``, torch operations only): trials/s;
(e) ``step``: ``forward`` then ``update_`` for one trial at a time (E = 1,
    R = 360, the ``ballistic`` schedules, v = P τ precomputed per trial, not
    timed): µs per trial — what a non-linear plant pays per trial; ``step1``
    the same on a single lattice (no member axis);
(f) ``compile``: the first call of every kernel with an empty numba cache
    (compilation), and a fresh process's ``import numba`` plus first calls with
    the cache filled (what every run pays);
(g) ``train.py``: ``python train.py --no-progress`` as a new user runs it,
    whole process (median of ``--train-runs``).

Ratios: (a) loop / (c), (a) / (d).

    python bench/bench_training.py            # a table
    python bench/bench_training.py --json     # the same as JSON
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import statistics
import subprocess
import sys
import tempfile
import time

import torch

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def _peak_rss_mib() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0


EXAMPLE_SWEEP = (("sigma_out_i", (0.25, 0.5, 1.0, 2.0, 4.0)), ("alpha", (0.25, 1.0, 2.0)))
"""The README's example sweep (× 4 seeds: 60 lattices)."""


def _trainer_rates(dtype: str, device: str, ensemble: int, trials: int, compiled_on: bool = True,
                   sweep: tuple = (), ahead: bool = True) -> dict:  # fmt: skip
    from torch_ballistic.blocks import ahead_applies
    from torch_ballistic.training import Trainer, config_for

    cfg = config_for(
        "ballistic", dtype=dtype, device=device, trials=10_000, seeds=ensemble, eval_every=10_000, figures_at=(),
        sweep=sweep,
    )  # fmt: skip
    ensemble = cfg.ensemble
    tr = Trainer(cfg, compiled=None if compiled_on else False)
    tr.draw_ahead = ahead  # (blocks.py: the next block's physics in a helper thread, for one lattice)
    tr.run(until=1)  # the first trial: loads the kernels, draws the first block
    loop0, phys0, eval0 = tr.timing.loop, tr.timing.physics, tr.timing.evaluation
    t0 = time.perf_counter()
    tr.run(until=trials)
    if device == "cuda":
        torch.cuda.synchronize()
    wall = time.perf_counter() - t0 - (tr.timing.evaluation - eval0)  # the trials, their physics, the bookkeeping
    # the loop without its first trial (kernel loading); the physics of every block drawn after the first
    # (what the run spent on it, or waited for where it is drawn ahead)
    n = (trials - 1) * ensemble
    loop, phys = tr.timing.loop - loop0, tr.timing.physics - phys0
    physics_trials = max(1, -(-trials // cfg.block) - 1) * cfg.block * ensemble
    loop_us, phys_us = loop / n * 1e6, phys / physics_trials * 1e6
    return {
        "loop_seconds": loop,
        "physics_seconds": phys,
        "wall_seconds": wall,
        "loop_rate": 1e6 / loop_us,
        "rate": n / wall,
        "loop_us_per_lattice_trial": loop_us,
        "physics_us_per_lattice_trial": phys_us,
        "drawn_ahead": ahead_applies(tr),
    }


def _step_us(dtype: str, trials: int, single: bool = False) -> dict:
    """forward then update_ per trial, R = 360, ballistic schedules: an ensemble of one
    member (inputs (1, 3)), or with ``single`` a lattice without member axis (inputs (3,))."""
    import torch_ballistic as tb
    from torch_ballistic.trials import TrialStream, initial_generators, schedules

    cfg = tb.config_for("ballistic", dtype=dtype, trials=10_000)
    dt = getattr(torch, dtype)
    arm, table = tb.Arm.default(dtype=dt), tb.Table()
    lat = tb.ExtendedKohonenMap(cfg.shape, ensemble=None if single else 1, dtype=dt)
    lat.initialize_(
        arm, table, alpha=cfg.alpha, generator=initial_generators([0])[0] if single else initial_generators([0])
    )
    pts, u, _ = TrialStream([0], table, 1024, dt).next_block()
    theta = arm.inverse_kinematics(pts[0])[:, None, :]  # (1024, 1, 3)
    P = arm.pulse_matrix(theta)  # (1024, 1, 3, 3)
    u = u[0][:, None, :]
    if single:
        theta, P, u = theta[:, 0].contiguous(), P[:, 0].contiguous(), u[:, 0].contiguous()
    sched = schedules(cfg)
    par = [
        (float(sched["eps"](t)), float(sched["eps_out"](t)), float(sched["sigma"](t)), float(sched["sigma_out"](t)))
        for t in range(trials)
    ]
    # v = P τ for each trial's τ is computed before the timing, from a dry run on a copy
    dry = tb.ExtendedKohonenMap(cfg.shape, ensemble=None if single else 1, dtype=dt)
    dry.load_state_dict(lat.state_dict())
    vs = []
    for t in range(trials):
        k = t % 1024
        tau = dry(theta[k], u[k])
        v = (P[k] @ tau[..., None])[..., 0]
        e, eo, s, so = par[t]
        dry.update_(theta[k], u[k], tau, v, eps=e, eps_out=eo, sigma=s, sigma_out=so)
        vs.append(v)
    trial_inputs = [(theta[t % 1024], u[t % 1024], vs[t], *par[t]) for t in range(trials)]
    t0 = time.perf_counter()
    for th, uu, v, e, eo, s, so in trial_inputs:
        tau = lat(th, uu)
        lat.update_(th, uu, tau, v, eps=e, eps_out=eo, sigma=s, sigma_out=so)
    seconds = time.perf_counter() - t0
    same = bool(torch.equal(lat.A, dry.A))
    return {"us_per_trial": seconds / trials * 1e6, "trials": trials, "equals_dry_run": same}


def _compile_seconds() -> dict:
    """The first call of each kernel in a process with the current numba cache."""
    t0 = time.perf_counter()
    import numba  # noqa: F401

    t_import = time.perf_counter() - t0
    import torch_ballistic as tb

    lat = tb.ExtendedKohonenMap((15, 24), ensemble=2)
    th = torch.zeros(4, 2, 3, dtype=torch.float64)
    u = torch.full((4, 2, 3), 0.1, dtype=torch.float64)
    P = torch.eye(3, dtype=torch.float64).expand(4, 2, 3, 3).contiguous()
    t1 = time.perf_counter()
    lat.learn_(
        th[:, :1].contiguous().expand(4, 2, 3).contiguous(), u, P, eps=0.5, eps_out=0.5, sigma=1.0, sigma_out=1.0
    )
    one = tb.ExtendedKohonenMap((15, 24), ensemble=1)
    one.learn_(th[:, :1].contiguous(), u[:, :1].contiguous(), P[:, :1].contiguous(), eps=0.5, eps_out=0.5, sigma=1.0,
               sigma_out=1.0)  # fmt: skip
    tau = one(th[0, :1], u[0, :1])
    one.update_(th[0, :1], u[0, :1], tau, u[0, :1], eps=0.5, eps_out=0.5, sigma=1.0, sigma_out=1.0)
    one.winner(th[0, :1])
    return {"import_numba_s": t_import, "first_calls_s": time.perf_counter() - t1}


def run_row(kind: str, dtype: str, device: str, ensemble: int, trials: int) -> dict:
    """Measure one row in this process."""
    from torch_ballistic.training import config_for, plain_loop, run_threads

    members = ensemble * (15 if kind == "sweep" else 1)
    threads = run_threads(config_for("ballistic", device=device, seeds=members))  # the library's own policy
    if threads is not None:  # (the Trainer rows apply it themselves; the plain loop and the step rows here)
        torch.set_num_threads(threads)
    if device == "cuda":
        torch.cuda.reset_peak_memory_stats()
    base_rss = _peak_rss_mib()
    row: dict = {"row": kind, "dtype": dtype, "device": device, "ensemble": ensemble, "trials": trials}
    if kind == "plain":
        cfg = config_for("ballistic", dtype=dtype, device=device, trials=10_000)
        plain_loop(cfg, until=20, compiled=False)  # warm up
        t0 = time.perf_counter()
        plain_loop(cfg, until=trials, compiled=False)
        seconds = time.perf_counter() - t0
        row.update(seconds=seconds, rate=trials / seconds)
    elif kind in ("step", "step1"):
        row.update(_step_us(dtype, trials, single=kind == "step1"))
    elif kind == "compile":
        row.update(_compile_seconds())
    elif kind == "sweep":  # the example sweep: `ensemble` seeds per setting, the whole run without evaluations
        row.update(_trainer_rates(dtype, device, ensemble, trials, sweep=EXAMPLE_SWEEP))
        row["ensemble"] = ensemble * 15
    else:  # book, book_in_place, ensemble, torch
        row.update(_trainer_rates(dtype, device, ensemble, trials, compiled_on=kind != "torch",
                                  ahead=kind != "book_in_place"))  # fmt: skip
    row["peak_rss_mib"] = _peak_rss_mib()
    row["rss_increase_mib"] = _peak_rss_mib() - base_rss
    if device == "cuda":
        row["peak_cuda_mib"] = torch.cuda.max_memory_allocated() / 2**20
    return row


def _subprocess_row(kind: str, dtype: str, device: str, e: int, trials: int, env: dict | None = None) -> dict:
    out = subprocess.run(
        [sys.executable, os.path.abspath(__file__), "--_row", kind, dtype, device, str(e), str(trials)],
        capture_output=True,
        text=True,
        check=True,
        env=env,
    )
    return json.loads(out.stdout.strip().splitlines()[-1])


def _train_py_seconds(runs: int) -> list[float]:
    times = []
    with tempfile.TemporaryDirectory() as logdir:
        for _ in range(runs):
            t0 = time.perf_counter()
            subprocess.run(
                [sys.executable, os.path.join(ROOT, "train.py"), "--no-progress", "--logdir", logdir],
                check=True,
                capture_output=True,
                cwd=ROOT,
            )
            times.append(time.perf_counter() - t0)
    return times


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--json", action="store_true", help="print JSON instead of a table")
    p.add_argument("--repeat", type=int, default=3, help="runs of the book row (median reported)")
    p.add_argument("--ensemble-trials", type=int, default=2000, help="trials per ensemble row")
    p.add_argument("--torch-trials", type=int, default=1000, help="trials of the torch-step row")
    p.add_argument("--plain-trials", type=int, default=300, help="trials of the plain loop")
    p.add_argument("--step-trials", type=int, default=5000, help="trials of the single-trial step row")
    p.add_argument("--train-runs", type=int, default=3, help="runs of train.py (median reported; 0: none)")
    p.add_argument("--dtypes", default="float64,float32")
    p.add_argument("--devices", default=None, help="default: cpu, and cuda when available")
    p.add_argument("--_row", nargs=5, help=argparse.SUPPRESS)
    args = p.parse_args(argv)

    if args._row:
        kind, dtype, device, ensemble, trials = args._row
        print(json.dumps(run_row(kind, dtype, device, int(ensemble), int(trials))))
        return 0

    devices = args.devices.split(",") if args.devices else ["cpu"] + (["cuda"] if torch.cuda.is_available() else [])
    plan = []
    for device in devices:
        for dtype in args.dtypes.split(","):
            plan += [("book", dtype, device, 1, 10_000), ("book_in_place", dtype, device, 1, 10_000)] * args.repeat
            plan += [("ensemble", dtype, device, e, args.ensemble_trials) for e in (1, 16, 256)]
            plan += [("sweep", dtype, device, 4, 10_000)]
            plan += [("torch", dtype, device, 1, args.torch_trials), ("plain", dtype, device, 1, args.plain_trials)]
            if device == "cpu":
                plan += [("step", dtype, device, 1, args.step_trials), ("step1", dtype, device, 1, args.step_trials)]
    results = []
    for i, (kind, dtype, device, e, trials) in enumerate(plan):
        if not args.json:
            print(f"[{i + 1}/{len(plan)}] {kind} {dtype} {device} E={e}", file=sys.stderr, flush=True)
        results.append(_subprocess_row(kind, dtype, device, e, trials))
    # compilation: an empty numba cache, then the cache it filled
    with tempfile.TemporaryDirectory() as cache:
        env = dict(os.environ, NUMBA_CACHE_DIR=cache)
        cold = _subprocess_row("compile", "float64", "cpu", 1, 0, env)
        warm = _subprocess_row("compile", "float64", "cpu", 1, 0, env)
    compile_info = {
        "first_call_compile_s": cold["first_calls_s"],
        "cached_import_numba_s": warm["import_numba_s"],
        "cached_first_calls_s": warm["first_calls_s"],
    }
    train = _train_py_seconds(args.train_runs) if args.train_runs > 0 else []

    summary = []
    for device in devices:
        for dtype in args.dtypes.split(","):
            rows = [r for r in results if r["device"] == device and r["dtype"] == dtype]
            book = [r for r in rows if r["row"] == "book"]
            loop_med = statistics.median(r["loop_rate"] for r in book)
            rate_med = statistics.median(r["rate"] for r in book)
            in_place = [r for r in rows if r["row"] == "book_in_place"]
            in_place_us = statistics.median(r["physics_us_per_lattice_trial"] for r in in_place) if in_place else None
            torch_row = next(r for r in rows if r["row"] == "torch")
            plain = next(r for r in rows if r["row"] == "plain")
            step = next((r for r in rows if r["row"] == "step"), None)
            step1 = next((r for r in rows if r["row"] == "step1"), None)
            summary.append(
                {
                    "device": device,
                    "dtype": dtype,
                    "book_loop_trials_per_s": loop_med,
                    "book_trials_per_s": rate_med,
                    "book_runs": [[r["loop_rate"], r["rate"]] for r in book],
                    "book_physics_us_per_trial": statistics.median(r["physics_us_per_lattice_trial"] for r in book),
                    "book_drawn_ahead": all(r["drawn_ahead"] for r in book),
                    "book_in_place_trials_per_s": statistics.median(r["rate"] for r in in_place) if in_place else None,
                    "book_in_place_physics_us_per_trial": in_place_us,
                    "torch_step_trials_per_s": torch_row["loop_rate"],
                    "plain_trials_per_s": plain["rate"],
                    "compiled_over_torch": loop_med / torch_row["loop_rate"],
                    "compiled_over_plain": rate_med / plain["rate"],
                    "step_us_per_trial": None if step is None else step["us_per_trial"],
                    "step_single_us_per_trial": None if step1 is None else step1["us_per_trial"],
                    "sweep": next(
                        (
                            {
                                "lattices": r["ensemble"],
                                "lattice_trials_per_s": r["rate"],
                                "seconds": r["loop_seconds"] + r["physics_seconds"],
                                "peak_rss_mib": r["peak_rss_mib"],
                            }
                            for r in rows
                            if r["row"] == "sweep"
                        ),
                        None,
                    ),
                    "ensembles": [
                        {
                            "E": r["ensemble"],
                            "lattice_trials_per_s": r["rate"],
                            "loop_lattice_trials_per_s": r["loop_rate"],
                            "loop_us_per_lattice_trial": r["loop_us_per_lattice_trial"],
                            "physics_us_per_lattice_trial": r["physics_us_per_lattice_trial"],
                            "peak_rss_mib": r["peak_rss_mib"],
                            "peak_cuda_mib": r.get("peak_cuda_mib"),
                        }
                        for r in rows
                        if r["row"] == "ensemble"
                    ],
                }
            )
    import numba

    info = {
        "torch": torch.__version__,
        "numba": numba.__version__,
        "torch_threads": torch.get_num_threads(),
        "numba_threads": numba.get_num_threads(),
        "cpus": os.cpu_count(),
    }
    out = {
        "machine": info,
        "summary": summary,
        "compile": compile_info,
        "train_py_seconds": train,
        "train_py_median_s": statistics.median(train) if train else None,
        "rows": results,
    }
    if args.json:
        print(json.dumps(out, indent=2))
        return 0
    print(f"torch {info['torch']}, numba {info['numba']}, {info['cpus']} CPUs")
    print(f"{'device':6} {'dtype':7} {'row':30} {'rate':>16} {'peak RSS':>10}  note")
    for s in summary:
        d, t = s["device"], s["dtype"]
        print(
            f"{d:6} {t:7} {'(a) book, loop alone':30} {s['book_loop_trials_per_s']:>12,.0f} t/s {'':>10}  "
            f"{s['compiled_over_torch']:.0f}x the torch step"
        )
        waited = "waited for (drawn ahead)" if s["book_drawn_ahead"] else "(in place)"
        print(
            f"{d:6} {t:7} {'(a) book, physics included':30} {s['book_trials_per_s']:>12,.0f} t/s {'':>10}  "
            f"physics {waited} {s['book_physics_us_per_trial']:.2f} us/trial; {s['compiled_over_plain']:.0f}x the "
            f"plain loop"
        )
        if s["book_in_place_trials_per_s"] is not None:
            ratio = s["book_trials_per_s"] / s["book_in_place_trials_per_s"]
            print(
                f"{d:6} {t:7} {'(a) book, physics in place':30} {s['book_in_place_trials_per_s']:>12,.0f} t/s "
                f"{'':>10}  physics {s['book_in_place_physics_us_per_trial']:.2f} us/trial in the run's thread; "
                f"drawn ahead {ratio:.2f}x this"
            )
        for e in s["ensembles"]:
            mem = f"{e['peak_rss_mib']:,.0f} MiB"
            cuda = f", CUDA peak {e['peak_cuda_mib']:,.0f} MiB" if e.get("peak_cuda_mib") is not None else ""
            label = f"(b) ensemble E={e['E']}"
            print(
                f"{d:6} {t:7} {label:30} {e['lattice_trials_per_s']:>10,.0f} l-t/s {mem:>10}  loop "
                f"{e['loop_us_per_lattice_trial']:.2f} + physics {e['physics_us_per_lattice_trial']:.2f} us{cuda}"
            )
        if s["sweep"] is not None:
            w = s["sweep"]
            label = f"(b) example sweep, {w['lattices']} lattices"
            print(
                f"{d:6} {t:7} {label:30} {w['lattice_trials_per_s']:>10,.0f} l-t/s {w['peak_rss_mib']:>6,.0f} MiB  "
                f"10 000 trials in {w['seconds']:.1f} s (learning and physics, no evaluations)"
            )
        print(f"{d:6} {t:7} {'(c) torch step':30} {s['torch_step_trials_per_s']:>12,.0f} t/s")
        print(f"{d:6} {t:7} {'(d) plain loop':30} {s['plain_trials_per_s']:>12,.0f} t/s")
        if s["step_us_per_trial"] is not None:
            print(f"{d:6} {t:7} {'(e) forward + update_, E = 1':30} {s['step_us_per_trial']:>11.1f} us/trial")
            print(f"{d:6} {t:7} {'(e) the same, single lattice':30} {s['step_single_us_per_trial']:>11.1f} us/trial")
    c = compile_info
    print(
        f"(f) compile: first calls {c['first_call_compile_s']:.1f} s with an empty cache; cached: import numba "
        f"{c['cached_import_numba_s']:.2f} s + first calls {c['cached_first_calls_s']:.2f} s"
    )
    if train:
        print(f"(g) python train.py: {statistics.median(train):.2f} s whole process (median of {len(train)})")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
