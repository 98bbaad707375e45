"""The MuJoCo readings side by side (mjpair): the helper's readings are the direct path's, bit for bit."""

from __future__ import annotations

import threading

import numpy as np
import pytest

import torch_ballistic as tb
from torch_ballistic import compiled, mjpair
from torch_ballistic.mjmodel import _quiet_mujoco
from torch_ballistic.plants import MujocoPlant

pytestmark = pytest.mark.skipif(not compiled.available() or mjpair._lazy.get() is None,
                                reason="the readings side by side cannot run here")  # fmt: skip

SMALL = {"shape": (4, 6), "block": 64, "eval_every": 50, "plant_every": 100, "plant_directions": 2,
         "n_directions": 8, "figures_at": (), "trials": 10}  # fmt: skip


def _plant(**kw) -> MujocoPlant:
    """The gravity preset's MuJoCo plant (the chapter's arm)."""
    plant = tb.Trainer(tb.config_for("gravity", **{**SMALL, **kw})).plant
    assert type(plant) is MujocoPlant
    return plant


def _start(pair: mjpair.SideBySide, q: np.ndarray, f: np.ndarray, duration: float) -> None:
    """Post a reading to the helper as the compiled stretch does: its MjData at rest, the flag set."""
    pair.plant._rest(pair.data, pair._bad, q, f)
    pair.kernels.post(pair._calls.wake, pair._flag, pair._k[duration], pair._semaphore.ctypes.data)


def _finish(pair: mjpair.SideBySide, duration: float) -> np.ndarray:
    """Wait for the helper's reading and read its sensor as the compiled stretch does."""
    pair.kernels.wait(pair._flag, pair._calls.pause)
    return pair.plant._sensed(pair.data, pair._bad, pair.plant._models[duration])


def _commands(plant, count: int, seed: int) -> tuple[np.ndarray, np.ndarray]:
    rng = np.random.default_rng(seed)
    n = plant.arm.n_joints
    return rng.uniform(-2.0, 2.0, (count, n)), rng.normal(0.0, 20.0, (count, n))


@pytest.mark.parametrize("hold_time", [None, 0.05])
def test_the_helpers_readings_are_the_direct_paths(hold_time, tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)  # (MuJoCo's warnings quiet: no MUJOCO_LOG.TXT written anywhere)
    plant = _plant(hold_time=hold_time) if hold_time else _plant()
    q, f = _commands(plant, 40, seed=3)
    f[7] = 1e30  # an unstable motion: NaN both ways
    with plant._lock, _quiet_mujoco(plant._mj), mjpair.SideBySide(plant, 16) as pair:
        for duration in (plant.pulse_duration, plant.hold_time):
            model = plant._models[duration]
            for b in range(len(q)):
                _start(pair, q[b], f[b], duration)
                mine = plant._read_one(model, q[(b + 1) % len(q)], f[(b + 1) % len(q)])  # meanwhile, here
                got = _finish(pair, duration)
                np.testing.assert_array_equal(got, plant._read_one(model, q[b], f[b]))
                np.testing.assert_array_equal(mine, plant._read_one(model, q[(b + 1) % len(q)], f[(b + 1) % len(q)]))
                assert bool(np.isnan(got).any()) is (b == 7)
        assert np.isnan(plant._read_one(plant.model, q[7], f[7])).all()
    assert not list(tmp_path.iterdir())


def test_the_helper_ends_with_its_stretch_even_after_an_exception():
    plant = _plant()
    q, f = _commands(plant, 1, seed=4)
    before = threading.active_count()
    with pytest.raises(KeyboardInterrupt), mjpair.SideBySide(plant, 16) as pair:
        _start(pair, q[0], f[0], plant.pulse_duration)
        raise KeyboardInterrupt  # a reading posted, never taken back
    assert threading.active_count() == before
    with mjpair.SideBySide(plant, 16) as pair:  # and it starts again
        _start(pair, q[0], f[0], plant.pulse_duration)
        np.testing.assert_array_equal(_finish(pair, plant.pulse_duration), plant._read_one(plant.model, q[0], f[0]))


def test_a_helper_whose_start_is_interrupted_ends(monkeypatch):
    """A signal's exception while the thread starts (Thread.start waits for it) ends the helper too."""
    plant = _plant()
    q, f = _commands(plant, 1, seed=6)
    before = threading.active_count()
    start = threading.Thread.start

    def interrupted(self):
        start(self)
        raise KeyboardInterrupt

    with monkeypatch.context() as patch:
        patch.setattr(threading.Thread, "start", interrupted)
        with pytest.raises(KeyboardInterrupt), mjpair.SideBySide(plant, 16):
            pytest.fail("entered")
    for _ in range(100):
        if threading.active_count() == before:
            break
        threading.Event().wait(0.02)
    assert threading.active_count() == before
    for _ in range(3):  # new helpers (their semaphores perhaps where the old one was) read as ever
        with mjpair.SideBySide(plant, 16) as pair:
            threading.Event().wait(0.01)  # asleep
            _start(pair, q[0], f[0], plant.pulse_duration)
            np.testing.assert_array_equal(_finish(pair, plant.pulse_duration), plant._read_one(plant.model, q[0], f[0]))


def test_nothing_compiled_with_the_kernels_switched_off(monkeypatch):
    trainer = tb.Trainer(tb.config_for("gravity", **SMALL))
    monkeypatch.setitem(compiled._env, "off", True)  # TORCH_BALLISTIC_NO_COMPILE=1
    assert not mjpair.applies(trainer) and not mjpair.compiled_applies(trainer)


def test_side_by_side_applies_only_where_it_may(monkeypatch):
    def trainer(**kw):
        return tb.Trainer(tb.config_for("gravity", **{**SMALL, **kw.pop("cfg", {})}), **kw)

    assert mjpair.applies(trainer()) is (mjpair.fastphysics.cores() >= 2)
    monkeypatch.setattr(mjpair.fastphysics, "cores", lambda: 2)
    assert mjpair.applies(trainer())
    off = trainer()
    off.side_by_side = False
    assert not mjpair.applies(off)
    assert not mjpair.applies(trainer(threads=1))  # a run given one thread
    assert not mjpair.applies(trainer(cfg={"learn_gravity": False}))  # no hold: one reading a trial
    one = trainer()
    one.plant.threads = 1  # a plant given one thread
    assert not mjpair.applies(one)
    monkeypatch.setattr(mjpair.fastphysics, "cores", lambda: 1)
    assert not mjpair.applies(trainer())
