"""Benchmark: A(θ) = M J⁻¹ against one pytorch-kinematics Jacobian call.

For B = 1, 1 024 and 100 000 configurations in float64 on the CPU, prints the
time of ``Arm.impulse_matrix`` (forward kinematics of all frames, J, M and a
solve) next to one ``pytorch_kinematics.SerialChain.jacobian`` call on the same
batch (forward kinematics and the geometric Jacobian, nothing else), and their
ratio, measured in the same run (median of repeated timings).

    python bench/bench_arm.py [--json] [--repeat N]
"""

from __future__ import annotations

import argparse
import json
import statistics
import time

import torch

import torch_ballistic as tb


def median_time(fn, repeat: int, min_time: float = 0.2) -> float:
    fn()
    times = []
    for _ in range(repeat):
        n, t0 = 0, time.perf_counter()
        while True:
            fn()
            n += 1
            dt = time.perf_counter() - t0
            if dt >= min_time or n >= 1000:
                break
        times.append(dt / n)
    return statistics.median(times)


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--json", action="store_true", help="print JSON instead of a table")
    p.add_argument("--repeat", type=int, default=5, help="timings per row (the median is reported)")
    p.add_argument("--device", default="cpu")
    p.add_argument("--sizes", default="1,1024,100000", help="batch sizes B, comma-separated")
    args = p.parse_args(argv)

    arm = tb.Arm.default(dtype=torch.float64, device=args.device)
    chain = arm._pk_chain  # the pytorch-kinematics SerialChain the arm was built from
    table = tb.Table()
    g = torch.Generator().manual_seed(0)
    rows = []
    for B in (int(x) for x in args.sizes.split(",")):
        theta = arm.inverse_kinematics(table.sample(B, generator=g).to(args.device))
        sync = torch.cuda.synchronize if theta.is_cuda else (lambda: None)

        def ours(theta=theta, sync=sync):
            arm.impulse_matrix(theta)
            sync()

        def theirs(theta=theta, sync=sync):
            chain.jacobian(theta)
            sync()

        t_ours = median_time(ours, args.repeat)
        t_pk = median_time(theirs, args.repeat)
        rows.append({"B": B, "impulse_matrix_s": t_ours, "pk_jacobian_s": t_pk, "ratio": t_ours / t_pk})

    if args.json:
        print(json.dumps({"device": args.device, "threads": torch.get_num_threads(), "rows": rows}, indent=2))
    else:
        print(f"float64 on {args.device}, {torch.get_num_threads()} threads, median of {args.repeat}")
        print(f"{'B':>8}  {'impulse_matrix':>15}  {'pk jacobian':>12}  {'ratio':>6}")
        for r in rows:
            print(
                f"{r['B']:>8}  {r['impulse_matrix_s'] * 1e3:>12.3f} ms  "
                f"{r['pk_jacobian_s'] * 1e3:>9.3f} ms  {r['ratio']:>6.2f}"
            )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
