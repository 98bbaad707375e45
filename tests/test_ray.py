"""Sweeps on a Ray cluster (``train.py --cluster``): a local Ray instance of 2 CPUs runs the
members as tasks, and the run equals the one-process run bit for bit: with the default chunks,
with one member per task, with a worker killed mid-run, and interrupted and resumed (on Ray or
locally). Bad addresses and a missing Ray are one line; without ``--cluster`` Ray is not imported."""

from __future__ import annotations

import os
import shutil
import signal
import subprocess
import sys
from pathlib import Path

import pytest
import torch
from helpers import assert_same, events

import train
from torch_ballistic import cluster
from torch_ballistic.checkpoints import read_checkpoint

ray = pytest.importorskip("ray", reason="the optional extra 'ray' (pip install -e \".[ray]\")")

pytestmark = pytest.mark.slow  # Ray's start-up and its worker processes take seconds

# the gravity preset's sweep of the issue, small: 3 settings × 2 seeds on the MuJoCo plant
SWEEP = ["--preset", "gravity", "--sweep", "sigma_out_i=0.5,1,2", "--seeds", "2", "--trials", "120",
         "--eval-every", "40", "--set", "shape=(6,8)", "--set", "block=64", "--set", "plant_directions=2",
         "--set", "figures_at=()", "--no-progress"]  # fmt: skip


@pytest.fixture(scope="module")
def local_ray():
    """One local Ray instance of 2 CPUs for the module (``--cluster ray`` uses a running one)."""
    before = signal.getsignal(signal.SIGTERM)
    os.environ.setdefault("RAY_USAGE_STATS_ENABLED", "0")
    ray.init(address="local", num_cpus=2, include_dashboard=False, logging_level="ERROR", log_to_driver=False)
    signal.signal(signal.SIGTERM, before)  # ray.init installs its own
    yield
    ray.shutdown()


@pytest.fixture(scope="module")
def local_run(tmp_path_factory):
    """The sweep run in one process: its folder."""
    logdir = tmp_path_factory.mktemp("local")
    assert train.main([*SWEEP, "--logdir", str(logdir), "--name", "run"]) == 0
    return logdir / "run"


def final_state(folder: Path) -> dict:
    state = read_checkpoint(folder / "checkpoint.pt")
    state.pop("run_id")
    return state


def scalars(folder: Path) -> dict:
    """Every scalar of every member's, setting's and the sweep's events: {(run, tag): [(step, value)]}."""
    out = {}
    for path in sorted({p.parent for p in folder.rglob("events.out.tfevents.*")}):
        acc = events(path)
        for tag in acc.Tags()["scalars"]:
            out[(str(path.relative_to(folder)), tag)] = [(e.step, e.value) for e in acc.Scalars(tag)]
    return out


def assert_same_run(got: Path, want: Path) -> None:
    assert_same(final_state(want), final_state(got))
    a, b = scalars(want), scalars(got)
    assert a.keys() == b.keys() and len(a) > 50
    assert a == b
    final = [s[-1] for (run, tag), s in a.items() if tag == "eval/plant_velocity_error" and run.endswith("seed1")]
    assert len(final) == 3  # three settings' second seeds, measured on the plant


@pytest.mark.parametrize("chunk", [None, 1])
def test_a_run_on_ray_equals_the_local_run(local_ray, local_run, tmp_path, chunk, capsys):
    """The default chunks (3 tasks of 2 members), and 6 of one member each with checkpoints between
    the evaluations (every 60 trials: stretches 0-40-60-80-120) and by the clock (every stretch:
    the runner returns to the command and is called again)."""
    pids = []
    argv = [*SWEEP, "--logdir", str(tmp_path), "--name", "run", "--cluster", "ray"]
    argv += [] if chunk is None else ["--chunk", str(chunk), "--checkpoint-every", "60", "--checkpoint-seconds", "1e-9"]
    cluster_hook = cluster.ON_RESULT
    cluster.ON_RESULT = lambda report: pids.append(report["pid"])
    try:
        assert train.main(argv) == 0
    finally:
        cluster.ON_RESULT = cluster_hook
    out = capsys.readouterr().out
    assert ("on Ray: 3 tasks of up to 2 members" if chunk is None else "on Ray: 6 tasks of up to 1 member at") in out
    assert os.getpid() not in pids and len(pids) == (3 * 3 if chunk is None else 6 * 4)  # tasks × stretches
    assert_same_run(tmp_path / "run", local_run)


def test_a_worker_killed_mid_run_is_retried_and_the_run_is_the_same(local_ray, local_run, tmp_path, monkeypatch):
    reports, killed = [], []

    def kill_the_first_worker(report):
        reports.append(report)
        if not killed:  # the worker that just reported takes the next task at once: kill it
            os.kill(report["pid"], signal.SIGKILL)
            killed.append(report["pid"])

    monkeypatch.setattr(cluster, "ON_RESULT", kill_the_first_worker)
    assert train.main([*SWEEP, "--logdir", str(tmp_path), "--name", "run", "--cluster", "ray"]) == 0
    later = {r["pid"] for r in reports[1:]}
    assert killed[0] not in later  # it is gone, and other workers ran the rest
    assert len(reports) == 9
    assert_same_run(tmp_path / "run", local_run)


def test_the_driver_interrupted_checkpoints_every_member_and_resumes_on_ray_or_locally(
    local_ray, local_run, tmp_path, monkeypatch, capsys
):
    at_80 = []

    def interrupt(report):  # Ctrl-C once every chunk has reached trial 80
        at_80.extend([report["chunk"]] * (report["trial"] == 80))
        if len(at_80) == 3:
            os.kill(os.getpid(), signal.SIGINT)

    monkeypatch.setattr(cluster, "ON_RESULT", interrupt)
    assert train.main([*SWEEP, "--logdir", str(tmp_path), "--name", "run", "--cluster", "ray"]) == 130
    out = capsys.readouterr().out
    assert "interrupted (SIGINT) at trial" in out and "--resume" in out
    state = read_checkpoint(tmp_path / "run" / "checkpoint.pt")
    assert state["trial"] == 80 and len(state["learner"]["w"]) == 6  # every member, at the evaluation all passed
    assert [h["trial"] for h in state["history"]] == [0, 40, 80]
    monkeypatch.setattr(cluster, "ON_RESULT", None)
    shutil.copytree(tmp_path / "run", tmp_path / "copy")
    assert train.main(["--resume", str(tmp_path / "run" / "checkpoint.pt"), "--cluster", "ray", "--no-progress"]) == 0
    assert train.main(["--resume", str(tmp_path / "copy" / "checkpoint.pt"), "--no-progress"]) == 0
    for folder in ("run", "copy"):
        assert_same(final_state(local_run), final_state(tmp_path / folder))
    assert scalars(tmp_path / "run") == scalars(local_run)


@pytest.mark.parametrize(
    "address, message",
    [
        ("ray://127.0.0.1:1", "cannot reach the Ray cluster at ray://127.0.0.1:1: Connection refused"),
        ("127.0.0.1:1", "cannot reach the Ray cluster at 127.0.0.1:1: Connection refused"),
        ("nowhere", "--cluster: expected ray, auto, ray://HOST:PORT or HOST:PORT, got 'nowhere'"),
    ],
)
def test_an_unreachable_address_is_one_line_and_writes_nothing(address, message, tmp_path, capsys):
    assert train.main([*SWEEP, "--logdir", str(tmp_path), "--cluster", address]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and message in err and "Traceback" not in err, err
    assert not any(tmp_path.iterdir())


def test_without_ray_installed_the_option_says_how_to_install_it(tmp_path, capsys, monkeypatch):
    monkeypatch.setitem(sys.modules, "ray", None)  # `import ray` fails
    assert train.main([*SWEEP, "--logdir", str(tmp_path), "--cluster", "ray"]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and 'pip install -e ".[ray]"' in err
    assert not any(tmp_path.iterdir())


@pytest.mark.parametrize(
    "argv, message",
    [
        (["--chunk", "2"], "--chunk sets the members of a Ray task: it needs --cluster"),
        (["--chunk", "0", "--cluster", "ray"], "--chunk must be >= 1 (members per task), got 0"),
        (["--cluster", " "], "--cluster needs an address"),
    ],
)
def test_bad_cluster_options_exit_with_status_2(argv, message, tmp_path, capsys):
    with pytest.raises(SystemExit) as exc:
        train.main([*SWEEP, "--logdir", str(tmp_path), *argv])
    assert exc.value.code == 2 and message in capsys.readouterr().err


def test_a_cuda_run_is_refused_before_ray_starts(tmp_path, capsys, monkeypatch):
    monkeypatch.setattr(torch.cuda, "is_available", lambda: True)  # as on a machine with a GPU
    with pytest.raises(SystemExit) as exc:
        train.main([*SWEEP, "--logdir", str(tmp_path), "--cluster", "ray", "--device", "cuda"])
    assert exc.value.code == 2 and "it takes no --device cuda" in capsys.readouterr().err
    assert not any(tmp_path.iterdir())


def test_ray_is_imported_only_with_the_cluster_option(tmp_path):
    code = (
        "import sys, train\n"
        "status = train.main(['--trials', '20', '--set', 'shape=(4,5)', '--no-progress', '--logdir', "
        f"{str(tmp_path)!r}])\n"
        "assert status == 0, status\n"
        "print('ray' in sys.modules)\n"
    )
    root = Path(__file__).resolve().parents[1]
    out = subprocess.run([sys.executable, "-c", code], cwd=root, capture_output=True, text=True, timeout=300)
    assert out.returncode == 0, out.stderr
    assert out.stdout.strip().splitlines()[-1] == "False"


def test_a_task_that_fails_is_one_line_with_a_checkpoint(local_ray, tmp_path, monkeypatch, capfd):
    """An error inside a task (not a lost worker) is not retried: the run stops with one line and
    a checkpoint of every member at the last evaluation all of them passed."""

    def fail_late(config, start, stop, state, until, whole=None):
        if until > 40 and start == 0:
            raise ValueError("a deliberate failure")
        return real(config, start, stop, state, until, whole)

    real = cluster.run_chunk
    ray.cloudpickle.register_pickle_by_value(sys.modules[__name__])  # the workers cannot import this file
    monkeypatch.setattr(cluster, "run_chunk", fail_late)
    monkeypatch.setenv("RAY_IGNORE_UNHANDLED_ERRORS", "1")  # as the command sets it where it starts Ray
    assert train.main([*SWEEP, "--logdir", str(tmp_path), "--name", "run", "--cluster", "ray"]) == 1
    err = capfd.readouterr().err
    assert err.count("\n") == 1 and "failed on the cluster: ValueError: a deliberate failure" in err, err
    state = read_checkpoint(tmp_path / "run" / "checkpoint.pt")  # where the slowest chunk was: trial 0 or 40
    assert state["trial"] in (0, 40) and len(state["history"]) == state["trial"] // 40 + (state["trial"] > 0)
    assert state["learner"]["w"].shape[0] == 6


def test_the_runner_in_your_own_code_equals_the_trainer(local_ray):
    """RayRunner on a trainer of your own (no command, no files): the callback sees the trainer as
    a local run's callback sees it at every evaluation (its trial, lattice and history: what the
    figures are drawn from), and the trainer ends as its own run."""
    from torch_ballistic.config import config_for
    from torch_ballistic.training import Trainer

    cfg = config_for("ballistic", trials=200, shape=(6, 8), block=64, eval_every=50, figures_at=(),
                     sweep=(("alpha", (0.25, 2.0)),), seeds=2)  # fmt: skip

    def seen(into):
        return lambda tr, ev: into.append((tr.trial, ev.trial, tr.lattice.A.clone(), [h["trial"] for h in tr.history]))

    on_ray, local = [], []
    trainer = Trainer(cfg)
    runner = cluster.RayRunner(trainer, chunk=1)
    assert runner.run(callback=seen(on_ray)) is trainer
    local_trainer = Trainer(cfg).run(callback=seen(local))
    assert [x[:2] for x in on_ray] == [(t, t) for t in (0, 50, 100, 150, 200)]
    for a, b in zip(on_ray, local, strict=True):
        assert a[:2] == b[:2] and torch.equal(a[2], b[2]) and a[3] == b[3]
    for name in ("w", "A", "g"):
        assert torch.equal(getattr(trainer.lattice, name), getattr(local_trainer.lattice, name))
    assert trainer.history == local_trainer.history and len(runner.pids) >= 1


def test_the_runner_refuses_a_trainer_the_workers_would_not_rebuild(local_ray):
    from torch_ballistic.arm import Table
    from torch_ballistic.config import config_for
    from torch_ballistic.training import Trainer

    cfg = config_for("ballistic", trials=20, shape=(4, 5), figures_at=(), seeds=2)
    own = Trainer(cfg)
    with pytest.raises(cluster.ClusterError, match="given a learner of its own"):
        cluster.RayRunner(Trainer(cfg, learner=own.learner))
    with pytest.raises(cluster.ClusterError, match="the trainer's are other ones"):
        cluster.RayRunner(Trainer(cfg, table=Table(x=(-0.2, 0.2), y=(0.2, 0.8))))


def test_the_runner_evaluates_trial_0_and_refuses_to_go_back(local_ray):
    from torch_ballistic.config import config_for
    from torch_ballistic.training import Trainer

    cfg = config_for("ballistic", trials=100, shape=(4, 5), block=32, eval_every=50, figures_at=(), seeds=2)
    runner = cluster.RayRunner(Trainer(cfg), chunk=1)
    seen = []
    runner.run(until=0, callback=lambda tr, ev: seen.append(ev.trial))
    assert seen == [0] and runner.trainer.trial == 0 and len(runner.trainer.history) == 1  # as Trainer.run(until=0)
    runner.run(until=70)  # stretches end at 50 and at 70
    assert runner.trainer.trial == 70
    with pytest.raises(ValueError, match="until never goes back"):
        runner.run(until=60)
    local = Trainer(cfg).run()
    assert runner.run().history == local.history


def test_sigterm_while_ray_starts_exits_143_and_writes_nothing(tmp_path, capsys, monkeypatch):
    def ray_init_exits(address):  # what ray.init's own SIGTERM handler does: sys.exit(15)
        raise SystemExit(signal.SIGTERM)

    monkeypatch.setattr(cluster, "connect", ray_init_exits)
    assert train.main([*SWEEP, "--logdir", str(tmp_path), "--cluster", "ray"]) == 143
    assert "interrupted (SIGTERM) during set-up" in capsys.readouterr().out
    assert not any(tmp_path.iterdir())


def test_a_trainer_the_runner_refuses_is_one_line_from_the_command(local_ray, tmp_path, capfd, monkeypatch):
    def refuse(trainer):
        raise cluster.ClusterError("--cluster runs the members on the cluster's CPUs; this run is on 'cuda'")

    monkeypatch.setattr(cluster, "_check_trainer", refuse)
    assert train.main([*SWEEP, "--logdir", str(tmp_path), "--name", "run", "--cluster", "ray"]) == 2
    err = capfd.readouterr().err
    assert err.count("\n") == 1 and "this run is on 'cuda'" in err and "Traceback" not in err, err
