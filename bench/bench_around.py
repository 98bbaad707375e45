"""Benchmark of the time around the learning loop: the block physics, the MuJoCo trial, whole processes.

Every row is measured in the same run, on this machine:

(a) ``physics``: the block physics of a ``ballistic`` run (inverse kinematics of the trial
    points and P = J M⁻¹, by the compiled kernels where they apply) per lattice-trial, at
    E = 1, 16, 256 members, for the default arm (n = 3) and UR5 (n = 6, where
    ``example-robot-data`` is installed), each in a fresh subprocess; with the torch
    operations alone (``TORCH_BALLISTIC_NO_COMPILE=1``) beside it for the ratio;
(b) ``mujoco trial``: one trial of ``--preset gravity`` (the MuJoCo arm, both readings, the
    learning of A and g) in µs, without evaluations, with its two readings side by side where
    that applies (``torch_ballistic.mjpair``) and one after the other, alternated; beside it a
    reading's bare MuJoCo calls (16 RK4 steps and the sensor, from rest, in one reused MjData),
    as the plant runs them (MuJoCo's profiling timers off) and as MuJoCo comes (timers kept):
    what is left beyond the readings a trial waits for is the kernels and Python;
(c) ``process``: ``python train.py`` and ``python train.py --preset gravity`` as whole
    processes, median of ``--runs``, after a first run that fills the kernel cache.

All figures are ours, on whatever machine runs this (timings: the minimum of repeated ones in
(a) and (b), since another job only ever slows a run; the median in (c)).

    python bench/bench_around.py [--json] [--quick] [--runs N] [--rows physics,mujoco,process]
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import tempfile
import time

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
ROWS = ("physics", "mujoco", "process")


def physics_row(robot: str, ensemble: int, trials: int) -> dict:
    """Block physics µs per lattice-trial of a ballistic run of ``ensemble`` seeds (this process)."""
    from torch_ballistic.training import Trainer, config_for

    extra = {} if robot == "chapter" else {"robot": robot, "shape": (6, 8)}
    cfg = config_for("ballistic", trials=max(trials, 2), seeds=ensemble, eval_every=10**9, figures_at=(), **extra)
    tr = Trainer(cfg)
    tr.draw_ahead = False  # its cost in the run's thread (drawn ahead, E = 1 waits for less: bench_training's book)
    tr.run(until=1)  # kernels loaded, the first block drawn
    first = tr.timing.physics
    tr.run(until=trials)
    blocks = -(-trials // cfg.block) - 1  # the blocks drawn after the first
    phys = tr.timing.physics - first
    per = phys / max(1, blocks * cfg.block * cfg.ensemble) * 1e6 if blocks > 0 else first / (cfg.block * ensemble) * 1e6
    return {"row": "physics", "arm": robot, "n": tr.arm.n_joints, "E": ensemble, "us_per_lattice_trial": per}


def mujoco_row(trials: int, repeat: int) -> dict:
    """µs per trial of --preset gravity (no evaluations), with the two readings side by side where
    they apply (mjpair) and one after the other (``Trainer.side_by_side = False``), alternated in
    one trainer; and the bare MuJoCo calls of one reading and of two."""
    import mujoco
    import torch

    from torch_ballistic import mjpair
    from torch_ballistic.mjmodel import _quiet_mujoco
    from torch_ballistic.training import Trainer, config_for

    cfg = config_for("gravity", trials=10**6, eval_every=10**9, plant_every=10**9, figures_at=())
    tr = Trainer(cfg)
    tr.run(until=1)
    paired = mjpair.applies(tr)
    best = {True: float("inf"), False: float("inf")}
    for _ in range(repeat):
        for side_by_side in (True, False):
            tr.side_by_side = side_by_side
            t0 = time.perf_counter()
            tr.run(until=tr.trial + trials)
            best[side_by_side] = min(best[side_by_side], (time.perf_counter() - t0) / trials)
    plant = tr.plant
    m, d = plant.model, mujoco.MjData(plant.model)
    q = tr.lattice.w[0].detach().to(torch.float64).numpy()

    def reading() -> float:
        best = float("inf")
        for _ in range(repeat):
            t0 = time.perf_counter()
            for _ in range(trials):
                d.time = 0.0
                d.qpos[:] = q
                d.qvel[:] = 0.0
                d.qfrc_applied[:] = 0.1
                mujoco.mj_step(m, d, 16)
                mujoco.mj_forward(m, d)
            best = min(best, (time.perf_counter() - t0) / trials)
        return best

    timed = reading()  # MuJoCo as it comes: its profiling timers kept
    with _quiet_mujoco(mujoco):  # as the plant reads: no timers (mjmodel._quiet_mujoco)
        bare = reading()
    waited = bare if paired else 2 * bare  # what a trial waits for MuJoCo
    return {"row": "mujoco", "us_per_trial": best[True] * 1e6, "side_by_side": paired,
            "us_per_trial_one_after_the_other": best[False] * 1e6, "bare_reading_us": bare * 1e6,
            "bare_reading_timers_kept_us": timed * 1e6, "bare_readings_us": 2 * bare * 1e6,
            "python_us": (best[True] - waited) * 1e6}  # fmt: skip


def process_seconds(args: list[str], runs: int) -> list[float]:
    """Whole-process seconds of ``python train.py <args>`` (a new run folder each time)."""
    times = []
    with tempfile.TemporaryDirectory() as logdir:
        for _ in range(runs):
            t0 = time.perf_counter()
            subprocess.run([sys.executable, os.path.join(ROOT, "train.py"), "--no-progress", "--logdir", logdir, *args],
                           check=True, capture_output=True, cwd=ROOT)  # fmt: skip
            times.append(time.perf_counter() - t0)
    return times


def _subprocess(kind: str, *values: str, env: dict | None = None) -> dict:
    out = subprocess.run([sys.executable, os.path.abspath(__file__), "--_row", kind, *values], capture_output=True,
                         text=True, check=True, env=env)  # fmt: skip
    return json.loads(out.stdout.strip().splitlines()[-1])


def _have_ur5() -> bool:
    from torch_ballistic import robots

    try:
        robots.robot_file("ur5")
    except robots.MissingRobotData:
        return False
    return True


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--json", action="store_true", help="print JSON instead of a table")
    p.add_argument("--quick", action="store_true", help="a few trials and one process run per row (a smoke test)")
    p.add_argument("--runs", type=int, default=3, help="whole-process runs per command (median reported)")
    p.add_argument("--rows", default=",".join(ROWS), help=f"rows to run, of {', '.join(ROWS)}")
    p.add_argument("--_row", nargs="+", help=argparse.SUPPRESS)
    args = p.parse_args(argv)
    if args._row:
        kind, *values = args._row
        if kind == "physics":
            row = physics_row(values[0], int(values[1]), int(values[2]))
        else:
            row = mujoco_row(int(values[0]), int(values[1]))
        print(json.dumps(row))
        return 0
    rows = [r for r in args.rows.split(",") if r]
    unknown = sorted(set(rows) - set(ROWS))
    if unknown:
        p.error(f"--rows must name some of {', '.join(ROWS)}; got {', '.join(unknown)}")
    out: dict = {"physics": [], "mujoco": None, "process": {}}
    log = (lambda *a: None) if args.json else (lambda *a: print(*a, file=sys.stderr, flush=True))
    if "physics" in rows:
        arms = ["chapter", *(["ur5"] if _have_ur5() else [])]
        for arm in arms:
            for E in (1, 16, 256):
                trials = 2 if args.quick else (2048 if arm == "chapter" else 1024)
                log(f"physics {arm} E={E}")
                fast = _subprocess("physics", arm, str(E), str(trials))
                off = dict(os.environ, TORCH_BALLISTIC_NO_COMPILE="1")
                slow = _subprocess("physics", arm, str(E), str(min(trials, 1024)), env=off)
                fast["torch_us_per_lattice_trial"] = slow["us_per_lattice_trial"]
                out["physics"].append(fast)
    if "mujoco" in rows:
        log("mujoco trial")
        out["mujoco"] = _subprocess("mujoco", "20" if args.quick else "1000", "1" if args.quick else "3")
    if "process" in rows:
        runs = 1 if args.quick else args.runs
        quick = ["--trials", "200"] if args.quick else []
        process_seconds(quick, 1)  # the kernel cache filled, as after a machine's first run
        for name, cmd in (("train.py", []), ("train.py --preset gravity", ["--preset", "gravity"])):
            log(name)
            times = process_seconds([*cmd, *quick], runs)
            out["process"][name] = {"median_s": statistics.median(times), "runs_s": times}
    if args.json:
        print(json.dumps(out, indent=1))
        return 0
    if out["physics"]:
        print("block physics, µs per lattice-trial (IK and P = J M⁻¹; torch operations alone beside it)")
        print(f"{'arm':8s} {'n':>2s} {'E':>4s} {'compiled':>9s} {'torch':>9s} {'ratio':>6s}")
        for r in out["physics"]:
            ratio = r["torch_us_per_lattice_trial"] / r["us_per_lattice_trial"]
            print(f"{r['arm']:8s} {r['n']:2d} {r['E']:4d} {r['us_per_lattice_trial']:9.2f} "
                  f"{r['torch_us_per_lattice_trial']:9.2f} {ratio:5.1f}x")  # fmt: skip
    if out["mujoco"]:
        m = out["mujoco"]
        how = "side by side" if m["side_by_side"] else "one after the other (side by side does not apply here)"
        print(f"MuJoCo trial (--preset gravity, 3 joints): {m['us_per_trial']:.0f} µs, its readings {how}; "
              f"one after the other {m['us_per_trial_one_after_the_other']:.0f} µs; a reading's bare MuJoCo calls "
              f"{m['bare_reading_us']:.0f} µs ({m['bare_reading_timers_kept_us']:.0f} µs with MuJoCo's timers); "
              f"the rest (kernels, Python) {m['python_us']:.0f} µs")  # fmt: skip
    for name, r in out["process"].items():
        runs = ", ".join(f"{t:.2f}" for t in r["runs_s"])
        print(f"{name}: {r['median_s']:.2f} s whole process (median of {len(r['runs_s'])}: {runs})")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
