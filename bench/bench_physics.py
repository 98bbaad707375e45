"""Benchmark: P(θ) = J M⁻¹ by the torch path against the compiled kernels.

For the default arm (n = 3) and UR5 (n = 6, where ``example-robot-data`` is installed), at
B = 1, 64, 1 024 and 16 384 configurations in float64 on the CPU, prints the time per
configuration of ``Arm.pulse_matrix`` (pytorch-kinematics' forward kinematics, J, M and a
solve in torch) and of :func:`torch_ballistic.fastphysics.pulse_matrix` (the numba kernels,
one fused pass per configuration, split over threads from B = 1 024), and their ratio, all measured in the
same run (the minimum of repeated timings: another job on the machine only ever slows a run).

    python bench/bench_physics.py [--json] [--repeat N] [--sizes 1,64,1024,16384] [--arms chapter,ur5]
                                  [--torch-threads T]
"""

from __future__ import annotations

import argparse
import json
import time

import torch

import torch_ballistic as tb
from torch_ballistic import fastphysics, robots


def min_time(fn, repeat: int, min_time: float = 0.05) -> float:
    """The least seconds per call over ``repeat`` timings of ≥ ``min_time`` each."""
    fn()
    best = float("inf")
    for _ in range(repeat):
        n, t0 = 0, time.perf_counter()
        while True:
            fn()
            n += 1
            dt = time.perf_counter() - t0
            if dt >= min_time or n >= 10_000:
                break
        best = min(best, dt / n)
    return best


def arm_of(name: str) -> tb.Arm | None:
    """The default arm, or a robot of :data:`torch_ballistic.robots.ROBOTS` (None where its files are missing)."""
    if name == "chapter":
        return tb.Arm.default()
    try:
        path = robots.robot_file(name)
    except robots.MissingRobotData:
        return None
    spec = robots.ROBOTS[name]
    return tb.Arm.from_urdf(path, spec.end_link, lock=spec.lock, home=spec.home)


def configurations(arm: tb.Arm, B: int, generator: torch.Generator) -> torch.Tensor:
    """B configurations uniform within the joint limits (±π where a joint has none)."""
    lo = torch.tensor([max(v, -torch.pi) for v in arm.chain.lower], dtype=torch.float64)
    hi = torch.tensor([min(v, torch.pi) for v in arm.chain.upper], dtype=torch.float64)
    return lo + (hi - lo) * torch.rand(B, arm.n_joints, generator=generator, dtype=torch.float64)


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--json", action="store_true", help="print JSON instead of a table")
    p.add_argument("--repeat", type=int, default=7, help="timings per row (the minimum is reported)")
    p.add_argument("--sizes", default="1,64,1024,16384", help="batch sizes B, comma-separated")
    p.add_argument("--arms", default="chapter,ur5", help="arms: chapter, ur5, panda (comma-separated)")
    p.add_argument("--min-time", type=float, default=0.05, help="seconds per timing, at the least")
    p.add_argument("--torch-threads", type=int, default=0, help="torch's intra-op threads (default: as it is)")
    args = p.parse_args(argv)
    if args.torch_threads > 0:
        torch.set_num_threads(args.torch_threads)
    if not fastphysics.available():
        raise SystemExit(f"the compiled physics cannot run here: {fastphysics.unavailable_reason()}")
    fastphysics.warm_up()

    rows, skipped = [], []
    g = torch.Generator().manual_seed(0)
    for name in args.arms.split(","):
        arm = arm_of(name)
        if arm is None:
            skipped.append(name)
            continue
        chain = arm.chain
        for B in (int(x) for x in args.sizes.split(",")):
            theta = configurations(arm, B, g)
            dev = float((fastphysics.pulse_matrix(chain, theta) - arm.pulse_matrix(theta)).abs().max())
            torch_path = lambda theta=theta, arm=arm: arm.pulse_matrix(theta)  # noqa: E731
            kernels = lambda theta=theta, chain=chain: fastphysics.pulse_matrix(chain, theta)  # noqa: E731
            t_torch = min_time(torch_path, args.repeat, args.min_time)
            t_kernel = min_time(kernels, args.repeat, args.min_time)
            rows.append({
                "arm": name, "n": arm.n_joints, "B": B,
                "torch_us": t_torch / B * 1e6, "kernel_us": t_kernel / B * 1e6,
                "ratio": t_torch / t_kernel, "max_abs_deviation": dev,
            })  # fmt: skip

    info = {"torch_threads": torch.get_num_threads(), "kernel_threads": fastphysics._threads(),
            "parallel_min_batch": fastphysics.PARALLEL_MIN_BATCH, "repeat": args.repeat}  # fmt: skip
    if args.json:
        print(json.dumps({**info, "rows": rows, "skipped": skipped}, indent=2))
    else:
        print(f"P(θ) = J M⁻¹, float64 on the CPU: µs per configuration, minimum of {args.repeat} "
              f"(torch {info['torch_threads']} threads, kernels {info['kernel_threads']}, threaded from "
              f"B = {info['parallel_min_batch']})")  # fmt: skip
        print(f"{'arm':>8} {'n':>2} {'B':>7}  {'torch':>9}  {'kernels':>9}  {'ratio':>7}  {'max |ΔP|':>9}")
        for r in rows:
            print(f"{r['arm']:>8} {r['n']:>2} {r['B']:>7}  {r['torch_us']:>9.3f}  {r['kernel_us']:>9.3f}  "
                  f"{r['ratio']:>7.1f}  {r['max_abs_deviation']:>9.1e}")  # fmt: skip
        for name in skipped:
            print(f"{name}: skipped (example-robot-data is not installed)")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
