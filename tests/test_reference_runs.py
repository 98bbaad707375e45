"""Every preset, a sweep, each plant and a robot give the same bits as the stored reference.

The reference (``tests/data/reference_runs.json``, see ``reference_runs.py``) was computed
before the library's layout changed (and re-recorded once, for the compiled physics: see there);
the final lattice buffers and every series of the evaluation history that it holds must come out
bit for bit, on both executions of the rule.
"""

from __future__ import annotations

import json

import pytest
from reference_runs import DATA, RUNS, fingerprint, run

STORED = json.loads(DATA.read_text())

# The cases that take seconds each (the MuJoCo plant, a robot, the rule in torch operations on the
# longer runs) run with the slow tests: `-m "not slow"` keeps every preset on one path at least,
# except the MuJoCo plants, whose runs the plant tests cover.
SLOW = {"pulse", "gravity", "torch-pulse-gravity", "ur5-mujoco"}
SLOW_TORCH = {"ballistic", "sensor-noise", "compliant", "ur5"}
CASES = [
    pytest.param(
        name, path, marks=[pytest.mark.slow] if name in SLOW or (path == "torch" and name in SLOW_TORCH) else []
    )
    for name in RUNS
    for path in ("compiled", "torch")
]


@pytest.mark.parametrize("name, path", CASES, ids=[f"{p.values[0]}-{p.values[1]}" for p in CASES])
def test_run_is_bit_identical_to_the_stored_reference(name, path):
    stored = STORED[f"{name}/{path}"]
    got = fingerprint(run(name, path == "compiled"))
    assert got["numbers"]["trial"] == stored["numbers"]["trial"]
    differ = sorted(k for k in stored if k != "numbers" and got.get(k) != stored[k])
    assert not differ, (differ, got["numbers"], stored["numbers"])


@pytest.mark.parametrize("name", ["ballistic", pytest.param("ur5", marks=pytest.mark.slow)])
def test_the_compiled_physics_moves_the_runs_by_rounding_only(name, monkeypatch):
    """The impulse plant's P and the measures' A(w_r) and P(θ) from the compiled physics or from
    the arm's torch operations: the same run to 1e-12 (relative; our measurements when the
    reference was re-recorded: ≤ 1e-15 and ≤ 5.6e-16)."""
    import torch

    from torch_ballistic import fastphysics

    if not fastphysics.available():
        pytest.skip(f"the compiled physics is unavailable: {fastphysics.unavailable_reason()}")
    fast = run(name, True)
    monkeypatch.setattr(fastphysics, "applies", lambda theta: False)
    slow = run(name, True)
    for key in ("w", "A"):
        a, b = getattr(fast.lattice, key), getattr(slow.lattice, key)
        assert float((a - b).abs().max()) <= 1e-12 * float(b.abs().max())
    assert not torch.equal(fast.lattice.A, slow.lattice.A)  # two computations indeed
    for h_fast, h_slow in zip(fast.history, slow.history, strict=True):
        for key in ("velocity_error", "table_velocity_error", "site_error_max"):
            assert h_fast[key] == pytest.approx(h_slow[key], rel=1e-12, abs=0)
