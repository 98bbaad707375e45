"""The README's quickstart runs as written, and its set-up commands are the two CI uses."""

from __future__ import annotations

import re
from pathlib import Path

import pytest
import torch

README = (Path(__file__).resolve().parents[1] / "README.md").read_text(encoding="utf-8")


def test_quickstart_runs(capsys):
    code = re.search(r"```python\n(.*?)```", README, re.S).group(1)
    namespace: dict = {}
    exec(compile(code, "README quickstart", "exec"), namespace)
    # the pulse A(θ) u gives exactly u, and the lattice learned one step
    torch.testing.assert_close(namespace["arm"].pulse_response(namespace["theta"], namespace["A"] @ namespace["u"]),
                               namespace["u"].expand(8, 3))  # fmt: skip
    assert namespace["skipped"].shape == (4,)
    assert namespace["v_n"].shape == (100, 4, 3) and namespace["skipped_n"].shape == (100, 4)
    out = capsys.readouterr().out
    assert "torch.Size([4, 360])" in out


def test_two_setup_commands():
    bash = re.search(r"```bash\n(.*?)```", README, re.S).group(1)
    commands = [line for line in bash.splitlines() if line and not line.startswith("#")]
    assert len(commands) == 2
    assert commands[0].endswith("python train.py")
    assert commands[1].endswith("python -m pytest")
    ci = (Path(__file__).resolve().parents[1] / ".ci" / "run").read_text()
    assert "pip install --quiet torch==2.13.0" in ci and "python -m pytest" in ci
    assert '".[test,robots,ray' in commands[1] and '".[test,robots,ray' in ci  # the robots' and Ray's tests run in CI


def test_plant_example_runs(capsys):
    blocks = re.findall(r"```python\n(.*?)```", README, re.S)
    code = next(b for b in blocks if "make_plant" in b)
    namespace: dict = {}
    exec(compile(code, "README plant example", "exec"), namespace)
    lat = namespace["lat"]
    assert float(lat.g.abs().max()) > 1.0  # four trials taught the lattice some compensation
    assert namespace["v"].shape == (3,)
    out = capsys.readouterr().out
    assert "tensor(" in out


@pytest.mark.slow  # a real robot, 2 000 trials
def test_your_own_arm_example_runs(capsys):

    from torch_ballistic import robots

    try:
        robots.robot_file("panda")
    except robots.MissingRobotData:
        pytest.skip("example-robot-data is not installed")
    blocks = re.findall(r"```python\n(.*?)```", README, re.S)
    code = next(b for b in blocks if "tb.robot(" in b)
    namespace: dict = {}
    exec(compile(code, "README your-own-arm example", "exec"), namespace)
    assert namespace["A"].shape == (4, 7, 3)
    trainer = namespace["trainer"]
    assert trainer.lattice.A.shape == (360, 6, 3)
    assert trainer.history[-1]["velocity_error"][0] < trainer.history[0]["velocity_error"][0] / 5
    assert "tensor(" in capsys.readouterr().out


def test_your_own_learner_example_runs(capsys, monkeypatch):
    from torch_ballistic import learners

    monkeypatch.setitem(learners.LEARNERS, "exact", None)  # what the example registers is removed afterwards
    blocks = re.findall(r"```python\n(.*?)```", README, re.S)
    code = next(b for b in blocks if 'LEARNERS["exact"]' in b)
    namespace: dict = {}
    exec(compile(code, "README learner example", "exec"), namespace)
    trainer = namespace["trainer"]
    assert trainer.lattice is None and trainer.trial == 300
    assert max(trainer.history[-1]["table_velocity_error"]) < 1e-12
    assert "[" in capsys.readouterr().out


def test_readout_example_runs(capsys):
    blocks = re.findall(r"```python\n(.*?)```", README, re.S)
    code = next(b for b in blocks if 'readout="linear"' in b and "readout_matrix" not in b)
    namespace: dict = {}
    exec(compile(code, "README readout example", "exec"), namespace)
    lat, theta, u = namespace["lat"], namespace["theta"], namespace["u"]
    assert not torch.equal(lat(theta, u, readout="linear"), lat(theta, u))  # the readouts differ
    assert capsys.readouterr().out.strip().endswith("True")
