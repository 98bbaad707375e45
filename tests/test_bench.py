"""The benchmark scripts run (small) and report what they promise; no timing is asserted."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]


@pytest.mark.slow
def test_bench_arm_reports_the_ratio():
    out = subprocess.run(
        [sys.executable, str(ROOT / "bench" / "bench_arm.py"), "--json", "--repeat", "1", "--sizes", "1,64"],
        capture_output=True, text=True, check=True, cwd=ROOT,
    ).stdout  # fmt: skip
    rows = json.loads(out)["rows"]
    assert [r["B"] for r in rows] == [1, 64]
    for r in rows:
        assert r["impulse_matrix_s"] > 0 and r["pk_jacobian_s"] > 0
        assert r["ratio"] == r["impulse_matrix_s"] / r["pk_jacobian_s"]


@pytest.mark.slow
def test_bench_training_rows():
    for kind, e in (("ensemble", 4), ("plain", 1)):
        out = subprocess.run(
            [sys.executable, str(ROOT / "bench" / "bench_training.py"), "--_row", kind, "float64", "cpu", str(e), "40"],
            capture_output=True, text=True, check=True, cwd=ROOT,
        ).stdout  # fmt: skip
        row = json.loads(out.strip().splitlines()[-1])
        assert row["row"] == kind and row["ensemble"] == e and row["trials"] == 40
        assert row["rate"] > 0 and row["peak_rss_mib"] > 0
    out = subprocess.run(
        [sys.executable, str(ROOT / "bench" / "bench_training.py"), "--_row", "sweep", "float64", "cpu", "1", "40"],
        capture_output=True, text=True, check=True, cwd=ROOT,
    ).stdout  # fmt: skip
    row = json.loads(out.strip().splitlines()[-1])
    assert row["row"] == "sweep" and row["ensemble"] == 15 and row["rate"] > 0  # 5 × 3 settings × 1 seed
    out = subprocess.run(
        [sys.executable, str(ROOT / "bench" / "bench_training.py"), "--_row", "step", "float64", "cpu", "1", "40"],
        capture_output=True, text=True, check=True, cwd=ROOT,
    ).stdout  # fmt: skip
    row = json.loads(out.strip().splitlines()[-1])
    assert row["us_per_trial"] > 0 and row["equals_dry_run"]


@pytest.mark.slow
def test_bench_robots_reports_ratios():
    from torch_ballistic import robots

    try:
        robots.robot_file("ur5")
    except robots.MissingRobotData:
        pytest.skip("example-robot-data is not installed")
    out = subprocess.run(
        [sys.executable, str(ROOT / "bench" / "bench_robots.py"), "--json", "--repeat", "1", "--trials", "300",
         "--arms", "chapter,ur5"],
        capture_output=True, text=True, check=True, cwd=ROOT,
    ).stdout  # fmt: skip
    summary = json.loads(out)["summary"]
    assert summary["chapter"]["joints"] == 3 and summary["ur5"]["joints"] == 6
    assert summary["chapter"]["loop_ratio"] == 1.0
    ur5 = summary["ur5"]
    assert ur5["loop_ratio"] == ur5["loop_us_per_trial"] / summary["chapter"]["loop_us_per_trial"] > 0
