"""Every preset, a sweep, each plant and a robot give the same bits as the stored reference.

The reference (``tests/data/reference_runs.json``, see ``reference_runs.py``) was computed
before the library's layout changed; the final lattice buffers and every series of the
evaluation history that it holds must come out bit for bit, on both executions of the rule.
"""

from __future__ import annotations

import json

import pytest
from reference_runs import DATA, RUNS, fingerprint, run

STORED = json.loads(DATA.read_text())


@pytest.mark.parametrize("path", ["compiled", "torch"])
@pytest.mark.parametrize("name", list(RUNS))
def test_run_is_bit_identical_to_the_stored_reference(name, path):
    stored = STORED[f"{name}/{path}"]
    got = fingerprint(run(name, path == "compiled"))
    assert got["numbers"]["trial"] == stored["numbers"]["trial"]
    differ = sorted(k for k in stored if k != "numbers" and got.get(k) != stored[k])
    assert not differ, (differ, got["numbers"], stored["numbers"])
