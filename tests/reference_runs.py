"""Short runs of every preset, a sweep, the plants and a robot, fingerprinted bit for bit.

``tests/data/reference_runs.json`` holds the fingerprints of these runs: the final buffers of
the lattice and every series of the evaluation history, as SHA-256 digests of their bytes, with
a few plain numbers to read when a digest differs. ``test_reference_runs.py`` runs them again
and compares, on the compiled and on the torch execution of the rule. They were computed before
the library's layout changed (module layout, plant protocol, learner seam), and re-recorded once
since, on 2026-12-17, when the impulse plant's linear form P = J M⁻¹ moved to the compiled
physics (:mod:`torch_ballistic.fastphysics`): measured before re-recording, the runs on the
impulse plant moved by at most 1e-15 (relative, final buffers and every history series) in
float64 and 2.5e-7 in float32, the printed digits not at all, and every other run kept its bits
(``test_the_compiled_physics_moves_the_runs_by_rounding_only`` keeps checking the float64
bound); the table measure's series joined the fingerprints then. That series was re-recorded
alone once more, the same day, when the table measure came to sum each member's errors along
a row of its own (so that a member of an ensemble measures as its single run, which a run in
chunks on a cluster needs): it moved by at most 3.4e-16 relative in float64 and 1.7e-7 in
float32; nothing else moved. The measures' series were re-recorded once more when the measures'
A(w_r) and P(θ) (:mod:`torch_ballistic.metrics`, the table's P) came to be computed by the
compiled physics too (``fastphysics.arm_impulse_matrix`` / ``arm_pulse_matrix``): measured
before re-recording, every final buffer kept its bits, and the history series moved by at most
5.6e-16 relative in float64 and 8.3e-7 in float32. The UR5 runs alone were re-recorded once more
when the numeric inverse kinematics came to iterate on the compiled forward kinematics: their final
buffers moved by at most 7.3e-16 relative and their history series by 7.3e-16, except the drift
of the run on the gravity-compensated plant, a measure of zero at 2e-17 m/s, which moved by 2e-18
m/s (8 % of itself).

Regenerate (only when a change of results is intended and explained)::

    python tests/reference_runs.py --write
"""

from __future__ import annotations

import hashlib
import json
import sys
from pathlib import Path
from typing import Any

import torch

DATA = Path(__file__).with_name("data") / "reference_runs.json"

# name: (preset, overrides); short runs that still cross a block boundary where it is cheap
RUNS: dict[str, tuple[str, dict[str, Any]]] = {
    "ballistic": ("ballistic", {"trials": 1300, "map_every": 500}),
    "ballistic-float32": ("ballistic", {"trials": 1100, "dtype": "float32", "block": 512}),
    "no-lateral": ("no-lateral", {"trials": 1100}),
    "lateral-range": ("lateral-range", {"trials": 700}),
    "sweep-alpha-eps": ("ballistic", {"trials": 600, "sweep": (("alpha", (0.25, 1.0)), ("eps_f", (0.02, 0.1)))}),
    "sensor-noise": ("ballistic", {"trials": 300, "sensor_noise": 0.01, "block": 256}),
    "pulse": ("pulse", {"trials": 200, "plant_every": 100, "block": 128, "figures_at": (0, 100)}),
    "gravity": ("gravity", {"trials": 200, "plant_every": 100, "block": 128, "figures_at": (0, 100)}),
    "torch-pulse-gravity": (
        "gravity",
        {
            "trials": 24,
            "plant": "pulse",
            "shape": (4, 5),
            "block": 8,
            "eval_every": 12,
            "plant_every": 24,
            "plant_directions": 6,
            "figures_at": (0,),
            "sensor_noise": 0.005,
        },
    ),  # fmt: skip
    "compliant": ("compliant", {"trials": 500, "block": 256, "figures_at": (0, 300)}),
    "compliant-noise": ("compliant", {"trials": 200, "block": 128, "sensor_noise": 0.05, "figures_at": (0,)}),
    "ur5": ("ballistic", {"trials": 200, "robot": "ur5", "shape": (6, 8), "block": 128, "map_every": 100}),
    "ur5-mujoco": (
        "pulse",
        {
            "trials": 64,
            "robot": "ur5",
            "shape": (4, 5),
            "block": 32,
            "plant_every": 32,
            "figures_at": (0,),
            "eval_every": 32,
        },
    ),  # fmt: skip
}


def _digest(x: Any) -> str:
    if isinstance(x, torch.Tensor):
        data = x.detach().cpu().contiguous().numpy().tobytes()
    else:
        data = json.dumps(x, sort_keys=True).encode()
    return hashlib.sha256(data).hexdigest()[:32]


def run(name: str, compiled: bool):
    """The trainer of run ``name`` after all its trials, on the compiled or the torch path."""
    from torch_ballistic.config import config_for

    preset, overrides = RUNS[name]
    return trainer_on_path(config_for(preset, **overrides), compiled)


REFERENCE_THREADS = 2
"""torch's threads of the reference runs (torch's default where they were computed: 2 cores). The
learning does not depend on them, but torch sums a mean of more than 32 768 terms (the velocity
error's 360 sites × 128 directions) in parts that depend on the thread count, so its last bits do;
by default a run of a small ensemble takes 1 thread (``Trainer(threads=None)``)."""


def trainer_on_path(config, compiled: bool):
    """A Trainer of ``config`` run to the end with the compiled kernels or the torch operations,
    on :data:`REFERENCE_THREADS` threads."""
    from torch_ballistic.training import Trainer

    trainer = Trainer(config, compiled=compiled, threads=REFERENCE_THREADS)
    assert trainer.lattice.compiled is compiled
    return trainer.run()


def fingerprint(trainer) -> dict[str, Any]:
    """Digests of the final buffers and of every history series, and a few plain numbers."""
    lat = trainer.lattice
    buffers = {"w": lat.w, "A": lat.A, "g": lat.g}
    out: dict[str, Any] = {f"buffer/{k}": _digest(v) for k, v in buffers.items()}
    keys = sorted({k for h in trainer.history for k in h})
    for k in keys:
        out[f"history/{k}"] = _digest([h.get(k) for h in trainer.history])
    out["numbers"] = {
        "trial": trainer.trial,
        "evaluations": len(trainer.history),
        "w_sum": float(lat.w.double().sum()),
        "A_sum": float(lat.A.double().sum()),
        "last": {k: v for k, v in trainer.history[-1].items() if k != "path_forces"},
    }
    return out


def main(argv: list[str]) -> int:
    result = {}
    for name in RUNS:
        for compiled in (True, False):
            key = f"{name}/{'compiled' if compiled else 'torch'}"
            result[key] = fingerprint(run(name, compiled))
            print(key, result[key]["numbers"]["last"].get("velocity_error"), flush=True)
    if "--write" in argv:
        DATA.parent.mkdir(exist_ok=True)
        DATA.write_text(json.dumps(result, indent=1, sort_keys=True) + "\n")
        print(f"wrote {DATA}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main(sys.argv[1:]))
