"""The fused trials of a lattice on the MuJoCo arm (trialloop) give the task's results bit for bit."""

from __future__ import annotations

import pytest
from helpers import assert_same

import torch_ballistic as tb
from torch_ballistic import compiled, mjpair, robots, trialloop

pytestmark = pytest.mark.skipif(not compiled.available(), reason="the compiled kernels cannot run here")

SMALL = {"shape": (4, 6), "block": 64, "eval_every": 50, "plant_every": 100, "plant_directions": 2,
         "n_directions": 8, "figures_at": ()}  # fmt: skip


def _state(trainer: tb.Trainer) -> dict:
    """The trainer's state less its run's own id (a new one per trainer)."""
    return {k: v for k, v in trainer.state_dict().items() if k != "run_id"}


def _both(cfg, monkeypatch, side_by_side: bool = False, compiled_trials: list | None = None):
    """A run fused and the same run through the task's calls; ``side_by_side``: the fused run's
    pulses must have been read in the helper (else they must not); ``compiled_trials`` receives
    the trials of each call of the compiled stretch, and the fused trials run in all."""
    fused = tb.Trainer(cfg)
    assert trialloop.fused_applies(fused)
    calls, helpers, ran = [], [], [] if compiled_trials is None else compiled_trials
    original, enter, stretch = trialloop._Fused.run, mjpair.SideBySide.__enter__, mjpair.run_compiled

    def fused_run(self, start, values, done):
        original(self, start, values, done)
        calls.append(done[0])

    def run_compiled(fused, start, params, done, *args):
        before = done[0]
        stretch(fused, start, params, done, *args)
        ran.append(done[0] - before)

    monkeypatch.setattr(trialloop._Fused, "run", fused_run)
    monkeypatch.setattr(mjpair.SideBySide, "__enter__", lambda self: helpers.append(1) or enter(self))
    monkeypatch.setattr(mjpair, "run_compiled", run_compiled)
    fused.run()
    assert calls  # the fused trials ran
    assert bool(helpers) is side_by_side
    ran.append(sum(calls))
    monkeypatch.setattr(trialloop, "fused_applies", lambda trainer: False)
    plain = tb.Trainer(cfg).run()
    return fused, plain


CASES = {
    "gravity": ("gravity", {"trials": 200}),
    "ballistic": ("gravity", {"trials": 150, "learn_gravity": False}),
    "noise": ("gravity", {"trials": 150, "sensor_noise": 0.02}),
    "held longer": ("gravity", {"trials": 150, "hold_time": 0.05}),
    "diverging": ("gravity", {"trials": 20, "pulse_duration": 1e-300, "eval_every": 10}),
    "hold diverging": ("gravity", {"trials": 20, "hold_time": 1e3, "eval_every": 10}),  # the pulse's reading fine
}
PAIRED = mjpair.applies(tb.Trainer(tb.config_for("gravity", **{**SMALL, "trials": 1})))  # two CPUs, Linux


@pytest.mark.parametrize("case", list(CASES))
def test_fused_trials_equal_the_tasks_calls(case, monkeypatch, tmp_path):
    monkeypatch.chdir(tmp_path)  # (MuJoCo's warnings stay quiet: nothing is written here either)
    preset, overrides = CASES[case]
    cfg = tb.config_for(preset, **{**SMALL, **overrides})
    ran: list[int] = []
    fused, plain = _both(cfg, monkeypatch, side_by_side=PAIRED and cfg.learn_gravity, compiled_trials=ran)
    assert_same(_state(fused), _state(plain))
    assert bool(fused.diverged.all()) is ("diverging" in case)
    compiled_ran, fused_ran = sum(ran[:-1]), ran[-1]
    if "diverging" in case:  # the compiled stretch stops before the trial whose readings diverge
        assert compiled_ran < fused_ran
    else:  # every fused trial compiled
        assert compiled_ran == fused_ran == cfg.trials
    assert not list(tmp_path.iterdir())


@pytest.mark.slow
def test_fused_trials_of_a_robot_with_effort_limits(monkeypatch):
    """UR5 (6 joints, effort limits: commands clipped and the saturation counted, gravity compensated)."""
    try:
        robots.robot_file("ur5")
    except robots.MissingRobotData:
        pytest.skip("example-robot-data is not installed (the extra: pip install -e '.[robots]')")
    cfg = tb.config_for("pulse", **{**SMALL, "trials": 64, "robot": "ur5", "block": 32, "eval_every": 32,
                                      "plant_every": 64})  # fmt: skip
    fused, plain = _both(cfg, monkeypatch, side_by_side=PAIRED and cfg.learn_gravity)
    assert fused.saturating
    assert_same(_state(fused), _state(plain))


def test_fused_applies_only_where_it_may():
    base = {**SMALL, "trials": 10}
    assert trialloop.fused_applies(tb.Trainer(tb.config_for("gravity", **base)))
    assert not trialloop.fused_applies(tb.Trainer(tb.config_for("gravity", **base, seeds=2)))  # an ensemble
    assert not trialloop.fused_applies(tb.Trainer(tb.config_for("gravity", **base), compiled=False))
    assert not trialloop.fused_applies(tb.Trainer(tb.config_for("gravity", **base, readout="linear")))
    assert not trialloop.fused_applies(tb.Trainer(tb.config_for("gravity", **base, dtype="float32")))
    assert not trialloop.fused_applies(tb.Trainer(tb.config_for("gravity", **base, plant="pulse")))
    assert not trialloop.fused_applies(tb.Trainer(tb.config_for("compliant", **base)))
    hooked = tb.Trainer(tb.config_for("gravity", **base))
    handle = hooked.lattice.register_forward_hook(lambda module, args, out: None)
    assert not trialloop.fused_applies(hooked)  # act() runs the hooks: the task's calls
    handle.remove()
    assert trialloop.fused_applies(hooked)


def test_fused_trials_read_one_after_the_other_where_asked(monkeypatch):
    cfg = tb.config_for("gravity", **{**SMALL, "trials": 30})
    fused = tb.Trainer(cfg)
    fused.side_by_side = False
    with monkeypatch.context() as patch:
        patch.setattr(mjpair.SideBySide, "__enter__", lambda self: pytest.fail("read in the helper"))
        fused.run()
    assert_same(_state(fused), _state(tb.Trainer(cfg).run()))


def test_a_stretch_that_cannot_compile_runs_in_python(monkeypatch):
    from numba.core.errors import TypingError

    cfg = tb.config_for("gravity", **{**SMALL, "trials": 30})
    K = mjpair._lazy.get()[0]
    monkeypatch.setitem(mjpair._stretch, "ok", True)
    monkeypatch.setattr(K, "stretch", lambda *a: (_ for _ in ()).throw(TypingError("no")))
    fused = tb.Trainer(cfg)
    with pytest.warns(RuntimeWarning, match="the compiled MuJoCo stretch cannot compile here"):
        fused.run()
    assert not mjpair.compiled_applies(fused)
    monkeypatch.setattr(trialloop, "fused_applies", lambda trainer: False)
    assert_same(_state(fused), _state(tb.Trainer(cfg).run()))
