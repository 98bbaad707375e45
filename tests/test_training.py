"""The training loop: fast path against the plain loop, ensembles, resume."""

from __future__ import annotations

import os
import threading

import pytest
import torch
from arms import after_learn_calls

from torch_ballistic import blocks, training
from torch_ballistic.arm import Arm, Table
from torch_ballistic.checkpoints import load_checkpoint, save_checkpoint
from torch_ballistic.lattice import ExtendedKohonenMap
from torch_ballistic.training import Trainer, config_for, plain_loop


def small(preset: str = "ballistic", **kw):
    base = dict(trials=2000, shape=(6, 8), eval_every=500, block=320, figures_at=())
    base.update(kw)
    return config_for(preset, **base)


@pytest.mark.slow
@pytest.mark.parametrize("preset", ["ballistic", "no-lateral", "lateral-range"])
def test_fast_path_equals_plain_loop(preset):
    """Blocked physics and the compiled rule give the lattice of the plain loop on torch
    operations (per-trial physics, forward and update_) to 1e-12."""
    cfg = small(preset, trials=2000, shape=(15, 24) if preset == "ballistic" else (6, 8))
    fast = Trainer(cfg).run()
    ref = plain_loop(cfg, compiled=False)
    assert fast.trial == 2000
    assert float((fast.lattice.w - ref.w).abs().max()) < 1e-12
    assert float((fast.lattice.A - ref.A).abs().max()) < 1e-12
    # and learning happened: the lattice moved away from its start
    start = Trainer(cfg).lattice
    assert float((fast.lattice.A - start.A).abs().max()) > 1e-2


def test_ensemble_member_equals_single_run():
    """Member k of an ensemble is bit for bit the single run with member k's seed."""
    cfg = small(trials=400, seeds=3, seed=5)
    ens = Trainer(cfg).run()
    for k in range(3):
        one = Trainer(small(trials=400, seeds=1, seed=5 + k)).run()
        assert torch.equal(ens.lattice.w[k], one.lattice.w)  # a single run's lattice: no member axis
        assert torch.equal(ens.lattice.A[k], one.lattice.A)
        assert ens.history[-1]["velocity_error"][k] == one.history[-1]["velocity_error"][0]


def test_sweep_members_share_their_initial_state():
    """In lateral-range, the σ′_i values start from the same disordered state."""
    tr = Trainer(small("lateral-range", trials=10, seeds=2))
    assert tr.config.ensemble == 6
    A = tr.lattice.A
    assert torch.equal(A[0], A[2]) and torch.equal(A[0], A[4])  # seed 0 for every σ′_i
    assert not torch.equal(A[0], A[1])


def test_default_is_deterministic():
    a = Trainer(small(trials=300)).run()
    b = Trainer(small(trials=300)).run()
    assert torch.equal(a.lattice.A, b.lattice.A)
    c = Trainer(small(trials=300, seed=1)).run()
    assert not torch.equal(a.lattice.A, c.lattice.A)


def _same_run(a: Trainer, b: Trainer) -> None:
    assert torch.equal(a.lattice.w, b.lattice.w)
    assert torch.equal(a.lattice.A, b.lattice.A)
    # evaluations and skip counts exactly; the running training error up to summation order
    strip = [{k: v for k, v in h.items() if k != "train_velocity_error"} for h in a.history]
    assert strip == [{k: v for k, v in h.items() if k != "train_velocity_error"} for h in b.history]
    for ha, hb in zip(a.history, b.history, strict=True):
        assert (ha["train_velocity_error"] is None) == (hb["train_velocity_error"] is None)
        if ha["train_velocity_error"] is not None:
            assert ha["train_velocity_error"] == pytest.approx(hb["train_velocity_error"], rel=1e-12)


@pytest.mark.parametrize("stop", [550, 400, 480, 1])  # mid-block and mid-interval, block end, eval, first trial
def test_resume_equals_uninterrupted(tmp_path, stop):
    cfg = small(trials=900, eval_every=80, block=400)
    full = Trainer(cfg).run()
    part = Trainer(cfg).run(until=stop)
    save_checkpoint(tmp_path / "ck.pt", part)
    resumed = load_checkpoint(tmp_path / "ck.pt")
    assert resumed.trial == stop
    resumed.run()
    _same_run(resumed, full)


def test_an_exception_inside_a_block_leaves_the_trainer_consistent(monkeypatch):
    cfg = small(trials=700, eval_every=100, block=320)
    full = Trainer(cfg).run()
    tr = Trainer(cfg)
    real = tr.plant.linear  # the block's physics reads the plant's linear form
    calls = {"n": 0}

    def flaky(theta):
        calls["n"] += theta.shape[0] == 320  # a block's physics (evaluations have 48 sites)
        if calls["n"] == 2:  # the second block's
            raise KeyboardInterrupt
        return real(theta)

    monkeypatch.setattr(tr.plant, "linear", flaky)
    with pytest.raises(KeyboardInterrupt):
        tr.run()
    assert tr.trial == 320
    tr.run()  # carries on where it stopped
    _same_run(tr, full)


def test_checkpoint_keeps_a_custom_table_and_refuses_another(tmp_path):
    table = Table(x=(-0.1, 0.1), y=(0.5, 0.7))
    cfg = small(trials=300, eval_every=100)
    full = Trainer(cfg, table=table).run()
    part = Trainer(cfg, table=table).run(until=150)
    save_checkpoint(tmp_path / "ck.pt", part)
    resumed = load_checkpoint(tmp_path / "ck.pt")
    assert resumed.table.x == (-0.1, 0.1)
    resumed.run()
    _same_run(resumed, full)
    with pytest.raises(ValueError, match="saved with another table"):
        load_checkpoint(tmp_path / "ck.pt", table=Table())
    with pytest.raises(ValueError, match="saved with another arm"):
        load_checkpoint(tmp_path / "ck.pt", arm=Arm.default(gravity=(0.0, 0.0, 0.0)))


def test_run_until_is_checked():
    tr = Trainer(small(trials=100))
    for bad in (5.5, "10", -3):
        with pytest.raises(ValueError, match="until must be an int >= 0"):
            tr.run(until=bad)
    assert tr.trial == 0 and not tr.history


def test_arm_of_another_dtype_is_refused_up_front():
    with pytest.raises(ValueError, match="the arm is torch.float32 on cpu but the configuration asks for float64"):
        Trainer(small(), arm=Arm.default(dtype=torch.float32))


def test_interrupted_checkpoint_write_keeps_the_previous(tmp_path, monkeypatch):
    cfg = small(trials=200, eval_every=100)
    tr = Trainer(cfg).run(until=100)
    path = tmp_path / "checkpoint.pt"
    save_checkpoint(path, tr)
    before = path.read_bytes()
    tr.run()

    def broken_save(obj, f):
        f.write(b"half a checkpoint")
        raise OSError("disk full")

    monkeypatch.setattr(training.torch, "save", broken_save)
    with pytest.raises(OSError, match="disk full"):
        save_checkpoint(path, tr)
    monkeypatch.undo()
    assert path.read_bytes() == before
    assert os.listdir(tmp_path) == ["checkpoint.pt"]  # no temporary file left behind
    assert load_checkpoint(path).trial == 100


def test_skip_rule_is_counted():
    """A lattice whose A is zero produces v = 0: every trial is skipped and counted."""
    tr = Trainer(small(trials=50, eval_every=50))
    tr.lattice.A.zero_()
    tr.run()
    assert tr.history[-1]["skipped"] == [50]
    assert bool((tr.lattice.A == 0).all())


@pytest.mark.slow
def test_pulse_plant_without_gravity_runs_and_learns_like_the_impulse_model():
    cfg = small(trials=60, eval_every=30, plant="pulse", pulse_duration=1e-3)
    tr = Trainer(cfg, arm=Arm.default(dtype=torch.float64, gravity=(0.0, 0.0, 0.0))).run()
    ref = Trainer(small(trials=60, eval_every=30)).run()
    # a finite pulse is close to the impulse model: the lattices stay close on the whole
    assert float((tr.lattice.A - ref.lattice.A).abs().mean()) < 0.02
    assert not torch.equal(tr.lattice.A, ref.lattice.A)
    ve, ve_ref = tr.history[-1]["velocity_error"][0], ref.history[-1]["velocity_error"][0]
    assert ve < tr.history[0]["velocity_error"][0]  # it learns
    assert abs(ve - ve_ref) < 0.1 * ve_ref


@pytest.mark.parametrize(
    "field, value, message",
    [
        ("trials", 0, "trials must be an int > 0"),
        ("eps_i", 1.5, r"eps_i must be a number in \[0, 1\]"),
        ("plant", "euler", "plant must be one of 'impulse', 'pulse', 'mujoco'"),
        ("pulse_duration", 0.0, r"pulse_duration must be a finite number > 0 \[s\]"),
        ("hold_time", -0.02, r"hold_time must be a finite number > 0 \[s\]"),
        ("sensor_noise", -0.1, r"sensor_noise must be a finite number >= 0 \[m/s, or N\]"),
        ("learn_gravity", "yes", "learn_gravity must be True or False"),
        ("physics", "impulse", r"unknown configuration keys \['physics'\]"),
        ("sigma_out_i", (0.5, -1.0), "sigma_out_i must be a finite number >= 0"),
        ("shape", (0, 3), "shape must be 1 to 3 positive ints"),
        ("shape", 10, "shape must be 1 to 3 positive ints"),
        ("sigma_out_i", "abc", "sigma_out_i must be a finite number >= 0"),
        ("seed", True, "seed must be an int >= 0"),
        ("device", "tpu:x", "device must be a torch device"),
        ("device", "meta", "device must be one of the device types cpu, cuda"),
        ("device", "mps", "device must be one of the device types cpu, cuda"),
        ("device", "cpu:3", "device must be 'cpu'"),
        ("device", 3, "device must be a torch device"),
        ("sigma_out_f", 0.0, "sigma_out_i → sigma_out_f = 3.0 → 0.0"),
        ("figures_at", 5, "figures_at must be a tuple of trial counts"),
    ],
)
def test_bad_configuration(field, value, message):
    with pytest.raises(ValueError, match=message):
        config_for("ballistic", **{field: value})


def test_unknown_keys_and_presets():
    with pytest.raises(ValueError, match=r"unknown configuration keys \['sigmaa'\]; valid keys are"):
        config_for("ballistic", sigmaa=1.0)
    with pytest.raises(ValueError, match=r"unknown preset 'fast'; valid presets are \['ballistic'"):
        config_for("fast")


def test_resume_twice_across_a_block_boundary(tmp_path):
    cfg = small(trials=900, eval_every=80, block=400)
    full = Trainer(cfg).run()
    save_checkpoint(tmp_path / "a.pt", Trainer(cfg).run(until=400))
    save_checkpoint(tmp_path / "b.pt", load_checkpoint(tmp_path / "a.pt"))  # load, save again, load
    resumed = load_checkpoint(tmp_path / "b.pt").run()
    _same_run(resumed, full)


def test_checkpoint_at_trial_zero_after_the_first_block_was_drawn(tmp_path, monkeypatch):
    cfg = small(trials=300, eval_every=100, block=160)
    full = Trainer(cfg).run()
    tr = Trainer(cfg)

    def interrupted(*args, **kwargs):
        raise KeyboardInterrupt

    monkeypatch.setattr(ExtendedKohonenMap, "learn_linear_", interrupted)
    with pytest.raises(KeyboardInterrupt):
        tr.run()
    monkeypatch.undo()
    assert tr.trial == 0
    save_checkpoint(tmp_path / "ck.pt", tr)
    _same_run(load_checkpoint(tmp_path / "ck.pt").run(), full)


@pytest.mark.parametrize("at_calls", [(1,), (3, 7, 12, 20, 33)])
def test_ctrl_c_waits_for_the_end_of_a_stretch(monkeypatch, at_calls):
    """SIGINT arriving inside a stretch of trials leaves lattice, trial count and statistics
    in step (the signal is sent by a hook after the k-th call of the learning rule)."""
    import signal

    # Python's own Ctrl-C handler, as in a terminal: a process started in the background by a
    # non-interactive shell inherits SIGINT ignored, and then the deferred signal is (rightly) dropped
    previous = signal.signal(signal.SIGINT, signal.default_int_handler)
    try:
        _interrupted_run_equals_the_full_run(monkeypatch, at_calls)
    finally:
        signal.signal(signal.SIGINT, previous)


def test_an_ignored_sigint_stays_ignored_with_defer_sigint(monkeypatch):
    """Where the process ignores SIGINT (started in the background, nohup), deferring does not
    turn it into an interruption, and the ignoring is restored after each stretch."""
    import signal

    previous = signal.signal(signal.SIGINT, signal.SIG_IGN)
    try:
        after_learn_calls(monkeypatch, lambda n: n == 1 and signal.raise_signal(signal.SIGINT))
        tr = Trainer(small(trials=600, eval_every=300)).run(defer_sigint=True)
        assert tr.trial == 600 and signal.getsignal(signal.SIGINT) == signal.SIG_IGN
    finally:
        signal.signal(signal.SIGINT, previous)


def _interrupted_run_equals_the_full_run(monkeypatch, at_calls):
    import signal

    cfg = small(trials=3000, eval_every=100, block=320)
    full = Trainer(cfg).run()
    tr = Trainer(cfg)

    def interrupt(n):
        if n in at_calls:
            signal.raise_signal(signal.SIGINT)  # to this thread, now (os.kill may land on a worker thread, late)

    after_learn_calls(monkeypatch, interrupt)
    interrupts = 0
    while tr.trial < cfg.trials:
        try:
            tr.run(defer_sigint=True)
        except KeyboardInterrupt:
            interrupts += 1
            assert 0 < tr.trial < cfg.trials
    assert interrupts == len(at_calls)
    _same_run(tr, full)


def test_a_failed_evaluation_stays_due(monkeypatch):
    cfg = small(trials=600, eval_every=100)
    full = Trainer(cfg).run()
    tr = Trainer(cfg)
    real = tr.evaluate
    state = {"failed": False}

    def flaky():
        if tr.trial == 300 and not state["failed"]:
            state["failed"] = True
            raise RuntimeError("disk full")
        return real()

    monkeypatch.setattr(tr, "evaluate", flaky)
    with pytest.raises(RuntimeError, match="disk full"):
        tr.run()
    assert tr.trial == 300 and tr.history[-1]["trial"] == 200
    tr.run()
    _same_run(tr, full)


def test_figures_at_trials_are_evaluated():
    tr = Trainer(small(trials=400, eval_every=100, figures_at=(0, 250))).run()
    assert [h["trial"] for h in tr.history] == [0, 100, 200, 250, 300, 400]


def test_a_large_lattice_trains():
    """No site limit: a 50 × 50 lattice (2 500 sites, beyond the old distance table) learns."""
    tr = Trainer(small(trials=200, shape=(50, 50), eval_every=100)).run()
    assert tr.trial == 200 and tr.lattice.n_sites == 2500
    assert tr.history[-1]["velocity_error"][0] < tr.history[0]["velocity_error"][0]


def test_a_billion_trials_allocates_nothing_per_trial():
    """Nothing is sized by t_max: a run of 10⁹ trials starts and runs its first trials at once
    (a table of 10⁹ schedule values would need 8 GB per schedule)."""
    tr = Trainer(small(trials=10**9, eval_every=10**6))
    tr.run(until=300)
    assert tr.trial == 300


def test_should_stop_ends_a_run_between_stretches():
    cfg = small(trials=3000, eval_every=1000, block=320)
    full = Trainer(cfg).run()
    tr = Trainer(cfg)
    calls = {"n": 0}

    def stop():
        calls["n"] += 1
        return calls["n"] == 3  # before the third stretch

    tr.run(should_stop=stop)
    assert 0 < tr.trial < 1000  # within the first evaluation interval
    tr.run()
    _same_run(tr, full)


def test_trainer_installs_no_signal_handler_unless_asked(monkeypatch):
    import signal

    installed = []
    real = signal.signal
    monkeypatch.setattr(signal, "signal", lambda *a: installed.append(a) or real(*a))
    Trainer(small(trials=200)).run()
    assert installed == []
    Trainer(small(trials=200)).run(defer_sigint=True)
    assert installed and installed[0][0] == signal.SIGINT


def test_an_interrupt_right_after_the_kernel_keeps_the_trainer_consistent(monkeypatch):
    """KeyboardInterrupt arriving after the learning rule ran a stretch (no deferral asked):
    the trainer counts the trials that ran, and carries on to the uninterrupted result."""
    cfg = small(trials=900, eval_every=300, block=320)
    full = Trainer(cfg).run()
    tr = Trainer(cfg)

    def interrupt(n):
        if n == 2:
            raise KeyboardInterrupt

    after_learn_calls(monkeypatch, interrupt)
    with pytest.raises(KeyboardInterrupt):
        tr.run()
    assert tr.trial == 320  # the first two stretches (300 + 20 trials) ran and are counted
    monkeypatch.undo()
    tr.run()
    _same_run(tr, full)


def test_a_refused_state_changes_nothing(tmp_path):
    tr = Trainer(small(trials=300)).run(until=140)
    state = tr.state_dict()
    other = Trainer(small(trials=300)).run(until=40)
    w, A, trial, history = other.lattice.w.clone(), other.lattice.A.clone(), other.trial, list(other.history)
    for key, bad in (("stream_now", [torch.zeros(3, dtype=torch.uint8)]), ("learner", {"w": torch.zeros(2, 2)})):
        broken = dict(state, **{key: bad})
        with pytest.raises(ValueError):
            other.load_state_dict(broken)
        assert torch.equal(other.lattice.w, w) and torch.equal(other.lattice.A, A)
        assert other.trial == trial and other.history == history


def _ahead_taken(monkeypatch) -> list[int]:
    """The starts of the blocks a trainer took as drawn ahead (blocks.Ahead.take, recorded)."""
    taken: list[int] = []
    real = blocks.Ahead.take

    def take(self, start, state):
        got = real(self, start, state)
        if got is not None:
            taken.append(start)
        return got

    monkeypatch.setattr(blocks.Ahead, "take", take)
    return taken


@pytest.mark.parametrize("block, threads", [(160, None), (1024, 2)])  # (1024, 2): P split over threads in place
def test_blocks_drawn_ahead_give_the_run_bit_for_bit(monkeypatch, block, threads):
    cfg = small(trials=6 * block + 40, eval_every=80, block=block)
    here = Trainer(cfg, threads=threads)
    here.draw_ahead = False
    here.run()
    taken = _ahead_taken(monkeypatch)
    ahead = Trainer(cfg, threads=threads)
    if not blocks.ahead_applies(ahead):
        pytest.skip("no second core (or no compiled kernels) here: nothing is drawn ahead")
    ahead.run()
    assert taken == list(range(block, cfg.trials, block))  # every block after the first, in the helper thread
    assert here.trial == ahead.trial == cfg.trials
    assert torch.equal(here.lattice.w, ahead.lattice.w) and torch.equal(here.lattice.A, ahead.lattice.A)
    assert here.history == ahead.history  # the measures and the running training error, exactly
    assert all(torch.equal(a, b) for a, b in zip(here.stream.state(), ahead.stream.state(), strict=True))
    assert not blocks.ahead_applies(Trainer(cfg, threads=1))  # a run given one thread keeps to it


def test_a_block_drawn_ahead_is_dropped_when_the_trainer_moves_elsewhere(monkeypatch):
    cfg = small(trials=900, eval_every=80, block=160)
    full = Trainer(cfg).run()
    taken = _ahead_taken(monkeypatch)
    tr = Trainer(cfg).run(until=500)  # the block at 640 is being drawn ahead
    if tr._ahead is None:
        pytest.skip("no second core (or no compiled kernels) here: nothing is drawn ahead")
    tr.load_state_dict(Trainer(cfg).run(until=250).state_dict())  # back to trial 250, in the block at 160
    taken.clear()
    tr.run()
    assert taken == list(range(320, 900, 160))  # the block at 160 drawn again in place, the later ones ahead
    _same_run(tr, full)
    other = Trainer(cfg)
    ahead = blocks.Ahead.submit(other, 0)
    moved = Trainer(small(trials=900, eval_every=80, block=160, seed=3)).stream.state()
    assert ahead.take(0, moved) is None and ahead.take(160, other.stream.state()) is None  # not this block
    assert ahead._replace(pid=ahead.pid + 1).take(0, other.stream.state()) is None  # asked by another process
    data, after = ahead.take(0, other.stream.state())
    assert torch.equal(data["theta"], blocks.block_data(other, other.stream)["theta"])
    assert all(torch.equal(a, b) for a, b in zip(after, other.stream.state(), strict=True))


def test_a_block_of_many_members_is_drawn_in_two_threads_as_in_one(monkeypatch):
    from torch_ballistic import fastphysics
    from torch_ballistic.trials import PARALLEL_MEMBERS, TrialStream

    if fastphysics._threads() < 2:
        pytest.skip("one torch thread here: the block is drawn in one")
    stream = TrialStream(range(PARALLEL_MEMBERS + 1), Table(), 50, torch.float64, noise=True)
    alone = stream.copy()
    with fastphysics.serial():
        one = alone.next_block()
    pool, submitted = fastphysics._executor(), []
    monkeypatch.setattr(fastphysics, "_executor", lambda: submitted.append(1) or pool)
    two = stream.next_block()
    assert submitted == [1]  # the second half of the members in the helper thread
    assert all(torch.equal(a, b) for a, b in zip(one, two, strict=True))
    assert all(torch.equal(a, b) for a, b in zip(alone.state(), stream.state(), strict=True))


def test_an_interrupted_block_of_many_members_leaves_the_stream_to_be_rewound(monkeypatch):
    """The helper thread draws its half from copies of the generators: an exception in this thread's
    half (Ctrl-C) leaves nothing that moves the stream after the caller rewound it."""
    import time

    from torch_ballistic import fastphysics
    from torch_ballistic.trials import PARALLEL_MEMBERS, TrialStream

    if fastphysics._threads() < 2:
        pytest.skip("one torch thread here: the block is drawn in one")
    stream = TrialStream(range(2 * PARALLEL_MEMBERS), Table(), 2000, torch.float64, noise=True)
    before = stream.state()
    real, calls = TrialStream._member, []

    def member(self, g):
        if threading.current_thread() is threading.main_thread():
            calls.append(1)
            if len(calls) == 3:
                raise KeyboardInterrupt
        return real(self, g)

    monkeypatch.setattr(TrialStream, "_member", member)
    with pytest.raises(KeyboardInterrupt):
        stream.next_block()
    stream.set_state(before)  # what Trainer._physics_block does
    time.sleep(0.5)  # the helper's half, had it drawn from the stream's own generators, would move it now
    assert all(torch.equal(a, b) for a, b in zip(before, stream.state(), strict=True))
