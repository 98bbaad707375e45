"""The benchmark scripts run (small) and report what they promise; no timing is asserted."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

from torch_ballistic import compiled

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
    cores = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count() or 1
    for kind in ("book", "book_in_place"):  # three blocks: two drawn after the first
        out = subprocess.run(
            [sys.executable, str(ROOT / "bench" / "bench_training.py"), "--_row", kind, "float64", "cpu", "1", "2100"],
            capture_output=True, text=True, check=True, cwd=ROOT,
        ).stdout  # fmt: skip
        row = json.loads(out.strip().splitlines()[-1])
        assert row["rate"] > 0 and row["wall_seconds"] > 0
        assert row["drawn_ahead"] == (kind == "book" and cores >= 2 and compiled.available())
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


def test_bench_learners_rows_tables_and_figure(tmp_path):
    """Every learner's row runs on the same trials (small here) and the table and figure show them."""
    sys.path.insert(0, str(ROOT / "bench"))
    try:
        import bench_learners as bl
    finally:
        sys.path.remove(str(ROOT / "bench"))
    results = [bl.worker(row, [0, 1], 200) for row in ("map", "map, linear readout", "lwr")]
    for r in results:
        assert [t for t, _ in r["curves"][0]][:3] == [0, 100, 200] and len(r["curves"]) == 2
        assert r["us_per_trial"][0] > 0 and r["state_mib"] > 0 and r["peak_rss_mib"] > 0
    # the same prior: the map and lwr start from the same initial state, the readout reads it otherwise
    assert results[0]["curves"][0][0] == results[2]["curves"][0][0]
    assert results[1]["curves"][0][0][1] != results[0]["curves"][0][0][1]
    s = bl.summary(results[0], at=(100, 200))
    errors = [e for t, e in results[0]["curves"][0] if t == 200] + [e for t, e in results[0]["curves"][1] if t == 200]
    assert s["errors"][200]["min"] == min(errors) and s["errors"][200]["max"] == max(errors)
    text = bl.table(results, at=(100, 200))
    assert text.count("\n") == len(results) + 1 and "| map, linear readout |" in text
    bl.figure(results, str(tmp_path / "learners.png"))
    assert (tmp_path / "learners.png").stat().st_size > 10_000 and not list(tmp_path.glob("*.tmp.png"))


@pytest.mark.slow
def test_bench_cluster_compares_a_ray_run_with_the_local_one():
    out = subprocess.run([sys.executable, str(ROOT / "bench" / "bench_cluster.py"), "--quick", "--json"],
                         capture_output=True, text=True, check=True, cwd=ROOT).stdout  # fmt: skip
    (row,) = json.loads(out)["rows"]
    assert row["row"] == "quick" and row["members"] == 2 and row["same"] is True
    assert row["local_s"] > 0 and row["ray_s"] > 0 and row["ratio"] == pytest.approx(row["local_s"] / row["ray_s"])


def test_bench_around_rows(capsys):
    """bench_around's rows in this process (few trials), its table from given rows, and a bad --rows."""
    sys.path.insert(0, str(ROOT / "bench"))
    try:
        import bench_around
    finally:
        sys.path.remove(str(ROOT / "bench"))
    row = bench_around.physics_row("chapter", 2, 3)
    assert row["n"] == 3 and row["E"] == 2 and row["us_per_lattice_trial"] > 0
    trial = bench_around.mujoco_row(5, 1)
    assert trial["us_per_trial"] > 0 and trial["us_per_trial_one_after_the_other"] > 0
    assert trial["bare_readings_us"] == pytest.approx(2 * trial["bare_reading_us"]) and trial["bare_reading_us"] > 0
    waited = trial["bare_reading_us"] if trial["side_by_side"] else trial["bare_readings_us"]
    assert trial["python_us"] == pytest.approx(trial["us_per_trial"] - waited)
    with pytest.raises(SystemExit):
        bench_around.main(["--rows", "physics,nope"])
    assert "--rows must name some of physics, mujoco, process; got nope" in capsys.readouterr().err
