"""Plants and the learned gravity compensation (docs/science.md §6–§7).

The torch equations of motion and MuJoCo are independent implementations of the
same arm: they must agree. Both must approach the chapter's impulse model as the
pulse gets short. The gravity rule is checked against a literal per-site loop,
and the Trainer's plant loop against a plain loop of public calls.
"""

from __future__ import annotations

import math

import pytest
import torch
from arms import ARMS, configurations, make_arm
from helpers import run_and_resume

import torch_ballistic as tb
from torch_ballistic import plots
from torch_ballistic.lattice import ExtendedKohonenMap
from torch_ballistic.metrics import drift, gravity_error, plant_velocity_error
from torch_ballistic.plants import MujocoPlant, PulsePlant, free_flight, make_plant, mujoco_model
from torch_ballistic.training import Trainer, config_for, plain_loop

F64 = torch.float64


def _commands(n: int, seed: int):
    g = torch.Generator().manual_seed(seed)
    tau = 0.4 * torch.randn(n, 3, generator=g, dtype=F64)  # pulses [N·m·s]
    hold = 5.0 * torch.randn(n, 3, generator=g, dtype=F64)  # holding torques [N·m]
    return tau, hold


def _relative(a: torch.Tensor, b: torch.Tensor) -> float:
    return float(((a - b).norm(dim=-1) / b.norm(dim=-1)).max())


@pytest.mark.parametrize("name", ARMS)
def test_torch_and_mujoco_plants_agree(name):
    """100 random configurations (on the table for the default arm) and commands, Δt = T_h = 20 ms."""
    arm = make_arm(name)
    theta = configurations(name, 100, seed=1)
    tau, hold = _commands(100, seed=2)
    torch_plant, mujoco = PulsePlant(arm), MujocoPlant(arm)
    v_t, v_m = torch_plant.pulse(theta, tau, hold), mujoco.pulse(theta, tau, hold)
    assert _relative(v_m, v_t) < 1e-6
    h_t, h_m = torch_plant.hold(theta, hold), mujoco.hold(theta, hold)
    assert _relative(h_m, h_t) < 1e-6
    assert float(v_t.norm(dim=-1).min()) > 1e-2  # the readings are not trivially small


def test_mujoco_models_the_same_arm_whatever_the_urdf_adds():
    """Joint damping and friction in the URDF are not in the torch model: MuJoCo drops them;
    a chain that does not start at the URDF's root is refused (MuJoCo simulates it all)."""
    from arms import BOX_ARM_URDF

    damped = BOX_ARM_URDF.replace('<axis xyz="0 0 1"/>', '<axis xyz="0 0 1"/><dynamics damping="2" friction="1"/>', 1)
    arm = tb.Arm.from_urdf(damped, "hand", dtype=F64)
    for compensated in (False, True):  # (without compensation MuJoCo's dampers are off too: the zeros checked)
        model = mujoco_model(arm, 1e-3, compensate_gravity=compensated)[0]
        assert not model.dof_damping.any() and not model.jnt_stiffness.any() and not model.dof_frictionloss.any()
    theta = configurations("boxes", 20, seed=1)
    tau, hold = _commands(20, seed=2)
    assert _relative(MujocoPlant(arm).pulse(theta, tau, hold), PulsePlant(arm).pulse(theta, tau, hold)) < 1e-6
    mounted = BOX_ARM_URDF.replace(
        '<link name="base"/>',
        '<link name="world"/><link name="base"/><joint name="mount" type="fixed"><parent link="world"/>'
        '<child link="base"/><origin rpy="0 1.0 0"/></joint>',
    )
    arm = tb.Arm.from_urdf(mounted, "hand", root_link="base", dtype=F64)
    with pytest.raises(ValueError, match="the MuJoCo plant simulates the whole URDF from its root link 'world'"):
        MujocoPlant(arm)


def test_mujoco_reads_one_command_and_batches_alike():
    arm = tb.Arm.default(dtype=F64)
    theta = configurations("ritter", 80, seed=3)
    tau, hold = _commands(80, seed=4)
    plant = MujocoPlant(arm, threads=2)
    batch = plant.pulse(theta, tau, hold)  # ≥ 64 commands: MuJoCo's threads
    one_by_one = torch.stack([plant.pulse(theta[i : i + 1], tau[i : i + 1], hold[i : i + 1])[0] for i in range(80)])
    assert torch.equal(batch, one_by_one)
    assert torch.equal(MujocoPlant(arm, threads=1).pulse(theta, tau, hold), batch)  # thread count changes nothing


@pytest.fixture
def mujoco_clock():
    """MuJoCo's clock slot (``mjcb_time``), a clock in it: MuJoCo 4.1's bindings set one as they are
    imported; where none is set, a Python clock for the test."""
    import time

    import mujoco

    from torch_ballistic import mjmodel

    slot = mjmodel._timer(mujoco)
    assert slot is not None  # found beside the bindings
    own = not slot.value
    if own:
        mujoco.set_mjcb_time(time.perf_counter)
    yield slot
    if own:
        mujoco.set_mjcb_time(None)


def test_mujoco_reads_without_its_timers_the_same_bits_and_restores_them(mujoco_clock):
    """The plant turns MuJoCo's profiling timers off while it reads (mjmodel._quiet_mujoco):
    the readings are those of MuJoCo's own calls with the timers kept, one by one and in
    MuJoCo's threads, and the timers run again after the block."""
    import mujoco
    import numpy as np

    arm = tb.Arm.default(dtype=F64)
    theta = configurations("ritter", 70, seed=7)
    tau, hold = _commands(70, seed=8)
    plant = MujocoPlant(arm, threads=2)
    slot, before = mujoco_clock, mujoco_clock.value
    m, d = plant.model, mujoco.MjData(plant.model)
    f = (tau / plant.pulse_duration + hold).numpy()
    timed = np.empty((70, 3))
    for i in range(70):  # MuJoCo's own calls, timers kept, in the plant's order (16 steps, then the sensor)
        d.time, d.qpos[:], d.qvel[:], d.qfrc_applied[:] = 0.0, theta[i].numpy(), 0.0, f[i]
        mujoco.mj_step(m, d, 16)
        mujoco.mj_forward(m, d)
        timed[i] = d.sensordata[:3]
    step = int(mujoco.mjtTimer.mjTIMER_STEP)
    assert d.timer[step].duration > 0
    one = torch.stack([plant.pulse(theta[i : i + 1], tau[i : i + 1], hold[i : i + 1])[0] for i in range(70)])
    assert torch.equal(one, torch.from_numpy(timed))
    assert plant._data.timer[step].number > 0 and plant._data.timer[step].duration == 0.0  # timed nothing
    assert torch.equal(plant.pulse(theta, tau, hold), one)  # a batch, in MuJoCo's threads
    assert all(p.timer[step].number > 0 and p.timer[step].duration == 0.0 for p in plant._pool)
    assert slot.value == before  # restored: MuJoCo elsewhere keeps its timers again
    spent = d.timer[step].duration
    mujoco.mj_step(m, d)
    assert d.timer[step].duration > spent


def test_mujocos_timers_off_in_nested_blocks_threads_and_errors_and_a_clock_set_meanwhile_stays(mujoco_clock):
    import threading
    import time

    import mujoco

    from torch_ballistic.mjmodel import _quiet_mujoco

    slot, before, warning = mujoco_clock, mujoco_clock.value, mujoco.get_mju_user_warning()
    with _quiet_mujoco(mujoco):
        with _quiet_mujoco(mujoco):
            assert slot.value is None
        assert slot.value is None  # the outer block still reads untimed
    assert slot.value == before and mujoco.get_mju_user_warning() is warning
    with pytest.raises(RuntimeError, match="inside"):
        with _quiet_mujoco(mujoco):
            raise RuntimeError("inside")
    assert slot.value == before and mujoco.get_mju_user_warning() is warning
    barrier, seen = threading.Barrier(4), []

    def block():  # four threads within blocks at once, leaving one after another
        with _quiet_mujoco(mujoco):
            barrier.wait()
            seen.append(slot.value)
        barrier.wait()
        seen.append(slot.value)

    threads = [threading.Thread(target=block) for _ in range(4)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert seen[:4] == [None] * 4 and seen[4:] == [before] * 4 and slot.value == before
    m = mujoco.MjModel.from_xml_string('<mujoco><worldbody><body><joint/><geom size=".1"/></body></worldbody></mujoco>')
    d, step = mujoco.MjData(m), int(mujoco.mjtTimer.mjTIMER_STEP)
    try:
        clock = time.perf_counter
        mujoco.set_mjcb_time(clock)  # a Python clock, set outside a block
        python_clock = slot.value
        with _quiet_mujoco(mujoco):
            mujoco.set_mjcb_time(None)  # the bindings' own again (none, before MuJoCo 4.1), set meanwhile: it stays
        assert mujoco.get_mjcb_time() is None and slot.value != python_clock
        mujoco.mj_step(m, d)  # (the Python clock's pointer put back would raise "py_mjcb_time is null")
        with _quiet_mujoco(mujoco):
            mujoco.set_mjcb_time(clock)  # a clock of one's own, set meanwhile: it stays
        assert mujoco.get_mjcb_time() is clock and slot.value == python_clock
        mujoco.mj_step(m, d)
        assert d.timer[step].duration > 0
    finally:
        mujoco.set_mjcb_time(None)


@pytest.mark.parametrize("kind", ["pulse", "mujoco"])
def test_plants_converge_to_the_impulse_model_without_gravity(kind):
    arm = tb.Arm.default(dtype=F64, gravity=(0.0, 0.0, 0.0))
    theta = configurations("ritter", 20, seed=5)
    tau, _ = _commands(20, seed=6)
    impulse = arm.pulse_response(theta, tau)
    errors = [
        _relative(make_plant(kind, arm, pulse_duration=dt).pulse(theta, tau), impulse) for dt in (1e-2, 1e-3, 1e-4)
    ]
    assert errors[2] < 1e-3
    assert errors[0] > errors[1] > errors[2]
    assert 5 < errors[0] / errors[1] < 20 and 5 < errors[1] / errors[2] < 20  # first order in Δt


@pytest.mark.parametrize("kind", ["pulse", "mujoco"])
def test_drift_under_gravity_matches_the_first_order_formula(kind):
    """docs/science.md §6–§7: at rest, v_h ≈ J M⁻¹ (τ_hold − g(θ)) T_h; the configuration moves
    by O(T_h²) meanwhile, so the error is of third order."""
    arm = tb.Arm.default(dtype=F64)
    theta = configurations("ritter", 20, seed=7)
    _, hold = _commands(20, seed=8)
    errors = []
    for T in (4e-3, 2e-3):
        v_h = make_plant(kind, arm, hold_time=T).hold(theta, hold)
        first_order = arm.pulse_response(theta, (hold - arm.gravity_torque(theta)) * T)
        errors.append(float((v_h - first_order).norm(dim=-1).max()))
    assert 7 < errors[0] / errors[1] < 9  # O(T_h³)


@pytest.mark.parametrize("name", ARMS)
def test_holding_the_gravity_torque_keeps_the_arm_at_rest(name):
    arm = make_arm(name)
    theta = configurations(name, 30, seed=9)
    g = arm.gravity_torque(theta)
    # g(θ) is the torque of (13.1) at rest: autograd of the potential energy Σ m g·p
    theta_req = theta.clone().requires_grad_(True)
    R, o = arm.frames(theta_req)
    chain = arm.chain
    com = torch.stack(
        [o[f] + (R[f] @ chain.body_com[k].to(F64)[:, None])[..., 0] for k, f in enumerate(chain.body_frames)]
    )
    potential = -(chain.body_mass.to(F64)[:, None, None] * (com @ arm.gravity)[..., None]).sum()
    (grad,) = torch.autograd.grad(potential, theta_req)
    torch.testing.assert_close(g, grad, rtol=1e-10, atol=1e-10)
    for plant in (PulsePlant(arm), MujocoPlant(arm)):
        assert float(plant.hold(theta, g).norm(dim=-1).max()) < 1e-8
        assert float(plant.hold(theta, None).norm(dim=-1).mean()) > 1e-2  # without it the arm falls


def test_impulse_plant_is_the_chapters_model_and_never_drifts():
    arm = tb.Arm.default(dtype=F64)
    theta = configurations("ritter", 10, seed=10)
    tau, hold = _commands(10, seed=11)
    plant = make_plant("impulse", arm)
    assert torch.equal(plant.pulse(theta, tau, hold), arm.pulse_response(theta, tau))
    assert not plant.hold(theta, hold).any()
    P, c = plant.linear(theta)
    assert c is None
    torch.testing.assert_close(P @ tau[..., None], arm.pulse_response(theta, tau)[..., None])


def test_sensor_noise_is_gaussian_with_the_given_deviation():
    arm = tb.Arm.default(dtype=F64)
    theta = configurations("ritter", 1, seed=12).expand(20_000, 3)
    tau, _ = _commands(1, seed=13)
    clean = make_plant("impulse", arm).pulse(theta[:1], tau)
    noisy = make_plant("impulse", arm, sensor_noise=0.05, generator=torch.Generator().manual_seed(0))
    v = noisy.pulse(theta, tau.expand(20_000, 3))
    assert abs(float((v - clean).std()) - 0.05) < 0.002
    assert float((v - clean).mean(0).abs().max()) < 0.002
    z = torch.randn(20_000, 3, generator=torch.Generator().manual_seed(1), dtype=F64)
    torch.testing.assert_close(noisy.pulse(theta, tau.expand(20_000, 3), noise=z), clean + 0.05 * z)


@pytest.mark.parametrize(
    "make, message",
    [
        (lambda arm: make_plant("euler", arm), "plant must be one of impulse, pulse, mujoco, contact; got 'euler'"),
        (lambda arm: make_plant("pulse", arm, pulse_duration=0.0), r"pulse_duration must be a finite number > 0"),
        (lambda arm: make_plant("mujoco", arm, hold_time=-1.0), r"hold_time must be a finite number > 0"),
        (lambda arm: make_plant("pulse", arm, sensor_noise=-0.1), r"sensor_noise must be a finite number >= 0"),
    ],
)
def test_bad_plants_are_refused(make, message):
    with pytest.raises(ValueError, match=message):
        make(tb.Arm.default(dtype=F64))


def test_plant_readings_check_their_inputs():
    plant = make_plant("mujoco", tb.Arm.default(dtype=F64))
    theta = configurations("ritter", 2, seed=14)
    with pytest.raises(ValueError, match=r"tau contains NaN or inf"):
        plant.pulse(theta, torch.full((2, 3), math.nan, dtype=F64))
    with pytest.raises(ValueError, match=r"tau_hold must have shape \(\.\.\., 3\)"):
        plant.hold(theta, torch.zeros(2, 2, dtype=F64))


# ------------------------------------------------------------ the gravity rule


def _literal_gravity_rule(lattice, theta, drift_, hold_time, eps_out, sigma_out):
    """docs/science.md §7 site by site, in plain Python floats."""
    g, A, w, grid = lattice.g.tolist(), lattice.A.tolist(), lattice.w.tolist(), lattice.grid.tolist()
    R, m, k = lattice.n_sites, lattice.out_features, lattice.velocity_features
    s = min(range(R), key=lambda r: (sum((w[r][j] - float(theta[j])) ** 2 for j in range(len(theta))), r))
    g_star = [g[s][i] - eps_out * sum(A[s][i][j] * float(drift_[j]) for j in range(k)) / hold_time for i in range(m)]
    out = []
    for r in range(R):
        d2 = sum((a - b) ** 2 for a, b in zip(grid[r], grid[s], strict=True))
        h = (1.0 if r == s else 0.0) if sigma_out == 0 else math.exp(-d2 / (2 * sigma_out**2))
        out.append([g[r][i] + h * (g_star[i] - g[r][i]) for i in range(m)])
    return torch.tensor(out, dtype=F64)


def _random_single(shape, seed):
    gen = torch.Generator().manual_seed(seed)
    lat = ExtendedKohonenMap(shape)
    R = lat.n_sites
    lat.w.copy_(torch.randn(R, 3, generator=gen, dtype=F64))
    lat.A.copy_(torch.randn(R, 3, 3, generator=gen, dtype=F64))
    lat.g.copy_(3 * torch.randn(R, 3, generator=gen, dtype=F64))
    return lat, gen


@pytest.mark.parametrize("path", ["compiled", "torch"])
@pytest.mark.parametrize("shape, sigma_out", [((15, 24), 2.5), ((7,), 1.0), ((3, 4, 5), 0.7), ((5, 6), 0.0)])
def test_gravity_rule_equals_a_literal_loop(path, shape, sigma_out):
    lat, gen = _random_single(shape, seed=15)
    for _ in range(20):
        theta = torch.randn(3, generator=gen, dtype=F64)
        v_h = 0.2 * torch.randn(3, generator=gen, dtype=F64)
        expected = _literal_gravity_rule(lat, theta, v_h, 0.02, 0.8, sigma_out)
        w, A = lat.w.clone(), lat.A.clone()
        lat.compiled = path == "compiled"
        lat.update_gravity_(theta, v_h, hold_time=0.02, eps_out=0.8, sigma_out=sigma_out)
        torch.testing.assert_close(lat.g, expected, rtol=0, atol=1e-12)
        assert torch.equal(lat.w, w) and torch.equal(lat.A, A)  # only g learns here


def test_gravity_rule_of_an_ensemble_equals_its_members_alone():
    E = 4
    ens = ExtendedKohonenMap((6, 8), ensemble=E)
    singles = [_random_single((6, 8), seed=20 + e)[0] for e in range(E)]
    for e, one in enumerate(singles):
        for name in ("w", "A", "g"):
            getattr(ens, name)[e] = getattr(one, name)
    gen = torch.Generator().manual_seed(5)
    eps_out = torch.tensor([0.5, 1.0, 0.8, 0.0], dtype=F64)
    sigma_out = torch.tensor([0.0, 1.0, 2.0, 3.0], dtype=F64)
    for _ in range(10):
        theta = torch.randn(E, 3, generator=gen, dtype=F64)
        v_h = torch.randn(E, 3, generator=gen, dtype=F64)
        ens.update_gravity_(theta, v_h, hold_time=0.03, eps_out=eps_out, sigma_out=sigma_out)
        for e, one in enumerate(singles):
            one.update_gravity_(theta[e], v_h[e], hold_time=0.03, eps_out=float(eps_out[e]),
                                sigma_out=float(sigma_out[e]))  # fmt: skip
    for e, one in enumerate(singles):
        torch.testing.assert_close(ens.g[e], one.g, rtol=0, atol=1e-12)
        assert torch.equal(ens.hold_torque(theta)[e], one.hold_torque(theta[e]))


@pytest.mark.parametrize("path", ["compiled", "torch"])
@pytest.mark.parametrize(
    "change, message",
    [
        (dict(theta=torch.tensor([math.nan, 0.0, 0.0], dtype=F64)), "theta must be finite"),
        (dict(drift=torch.tensor([0.0, math.inf, 0.0], dtype=F64)), "drift must be finite"),
        (dict(drift=torch.zeros(2, dtype=F64)), r"drift must have shape \(3,\)"),
        (dict(hold_time=0.0), r"hold_time must be a finite number > 0"),
        (dict(eps_out=-1.0), r"eps_out must be a finite number in \[0, inf\)"),
        (dict(sigma_out=math.nan), r"sigma_out must be a finite number"),
    ],
)
def test_rejected_gravity_input_leaves_the_lattice_unchanged(path, change, message):
    lat, _ = _random_single((5, 6), seed=30)
    before = {k: v.clone() for k, v in lat.state_dict().items()}
    args = dict(theta=torch.zeros(3, dtype=F64), drift=torch.ones(3, dtype=F64), hold_time=0.02, eps_out=0.5,
                sigma_out=1.0)  # fmt: skip
    args.update(change)
    lat.compiled = path == "compiled"
    with pytest.raises(ValueError, match=message):
        lat.update_gravity_(args.pop("theta"), args.pop("drift"), **args)
    for k, v in lat.state_dict().items():
        assert torch.equal(v, before[k]), k


def test_hold_torque_is_the_winners_g():
    lat, gen = _random_single((5, 6), seed=31)
    theta = torch.randn(7, 3, generator=gen, dtype=F64)
    s = lat.winner(theta)
    assert torch.equal(lat.hold_torque(theta), lat.g[s])
    assert torch.equal(lat.hold_torque(theta[0]), lat.g[s[0]])
    with pytest.raises(ValueError, match="theta must be finite"):
        lat.hold_torque(torch.full((3,), math.nan, dtype=F64))


# ------------------------------------------------------------ training on plants


def _plant_config(**overrides):
    base = dict(trials=300, eval_every=100, plant_every=200, shape=(6, 8), block=160, figures_at=())
    return config_for("gravity", **{**base, **overrides})


def test_trainer_on_a_plant_equals_the_plain_loop():
    """The Trainer's plant loop against the algorithm written out with the public API
    (plain_loop, on the torch execution of the rules), trial by trial, with sensor noise."""
    cfg = _plant_config(trials=200, sensor_noise=0.01)
    tr = Trainer(cfg).run()
    lat = plain_loop(cfg, compiled=False)
    for name in ("w", "A", "g"):
        torch.testing.assert_close(getattr(tr.lattice, name), getattr(lat, name), rtol=0, atol=1e-10)
    assert float(lat.g.abs().max()) > 1.0  # it learned some compensation
    quiet = Trainer(_plant_config(trials=200)).run()
    assert not torch.equal(quiet.lattice.A, tr.lattice.A)  # the noise reached the readings


def test_per_trial_plant_loop_equals_the_compiled_block_loop_on_the_impulse_plant():
    cfg = config_for("ballistic", trials=300, shape=(6, 8), block=160, eval_every=100, figures_at=())
    fast = Trainer(cfg).run()
    slow = Trainer(cfg)
    slow.linear = False  # the plant's readings one trial at a time
    slow.run()
    for name in ("w", "A"):
        torch.testing.assert_close(getattr(slow.lattice, name), getattr(fast.lattice, name), rtol=0, atol=1e-12)
    assert not slow.lattice.g.any()  # learn_gravity is off


def test_plant_measures_are_logged_every_plant_every_and_at_the_end():
    tr = Trainer(_plant_config()).run()
    measured = [h["trial"] for h in tr.history if h["plant_velocity_error"] is not None]
    assert measured == [0, 200, 300]  # evaluations at multiples of plant_every, and the end
    first, last = (h for h in tr.history if h["plant_velocity_error"] is not None and h["trial"] in (0, 300))
    assert last["gravity_error"][0] < first["gravity_error"][0]
    assert last["drift"][0] < first["drift"][0]
    # the measures of the trainer are the public functions'
    lat = tr.lattice
    assert [gravity_error(lat, tr.arm).tolist()] == last["gravity_error"]  # a single lattice: 0-d
    assert [drift(lat, tr.plant).tolist()] == last["drift"]
    assert [plant_velocity_error(lat, tr.plant).tolist()] == last["plant_velocity_error"]
    assert tr.timing.plant_evaluation > 0


def test_plant_velocity_error_on_the_impulse_plant_is_the_velocity_error():
    tr = Trainer(config_for("ballistic", trials=100, shape=(6, 8), block=160, eval_every=100, figures_at=())).run()
    impulse = make_plant("impulse", tr.arm)
    torch.testing.assert_close(
        plant_velocity_error(tr.lattice, impulse, n_directions=64),
        tb.metrics.velocity_error(tr.lattice, tr.arm, n_directions=64),
        rtol=1e-12,
        atol=1e-12,
    )


def test_a_plant_run_with_noise_resumes_bit_exactly(tmp_path):
    # the plant's velocity error over 2 directions (not 26): its measurements at trials 0, 200 and 300 took
    # most of the test's time
    cfg = _plant_config(sensor_noise=0.02, plant_directions=2)
    # two trainers of one configuration (the uninterrupted run and the one stopped at 230): the same seed gives
    # the same noise, else they would differ
    full, resumed = run_and_resume(cfg, 230, tmp_path / "c.pt")
    for name in ("w", "A", "g"):
        assert torch.equal(getattr(full.lattice, name), getattr(resumed.lattice, name))
    assert full.history == resumed.history
    quiet = Trainer(_plant_config(plant_directions=2)).run()
    assert not torch.equal(quiet.lattice.A, full.lattice.A)  # the noise reached the readings


@pytest.mark.slow
def test_learned_compensation_makes_the_map_learn_on_the_mujoco_arm():
    """The chapter's closing remark, tested: with 20 ms pulses under gravity the ballistic
    map alone learns nothing; with learned holding torques its error on the plant falls
    at least tenfold below that (the `gravity` and `pulse` presets, seed 0)."""
    quick = dict(eval_every=10_000, plant_every=10_000, figures_at=())
    gravity = Trainer(config_for("gravity", **quick)).run()
    pulse = Trainer(config_for("pulse", **quick)).run()
    g_first, g_last = gravity.history[0], gravity.history[-1]
    p_first, p_last = pulse.history[0], pulse.history[-1]
    assert g_last["plant_velocity_error"][0] * 10 <= p_last["plant_velocity_error"][0]
    assert p_last["plant_velocity_error"][0] > 0.8 * p_first["plant_velocity_error"][0]  # learns (almost) nothing
    assert g_last["gravity_error"][0] < 0.02 * g_first["gravity_error"][0]
    assert g_last["drift"][0] < 0.05 * p_last["drift"][0]


def test_free_flight_keeps_its_course_with_the_compensation():
    arm = tb.Arm.default(dtype=F64)
    lat = ExtendedKohonenMap((15, 24))
    lat.initialize_(arm, tb.Table(), alpha=0.0, generator=torch.Generator().manual_seed(0))
    lat.g.copy_(arm.gravity_torque(lat.w))  # the exact compensation at every site
    theta = lat.w[::60]
    u = torch.zeros_like(theta)
    u[:, 1] = 0.3
    held = free_flight(lat, arm, theta, u, pulse_duration=0.02, flight_time=0.3)
    fallen = free_flight(lat, arm, theta, u, pulse_duration=0.02, flight_time=0.3, compensate=False)
    sink_held = float((held[0, :, 2] - held[:, :, 2]).max())
    sink_fallen = float((fallen[0, :, 2] - fallen[-1, :, 2]).min())
    assert sink_fallen > 0.2 and sink_held < 0.2 * sink_fallen
    mixed = free_flight(lat, arm, theta, u, pulse_duration=0.02, compensate=torch.tensor([True, False] * 3))
    assert torch.equal(mixed[:, 0::2], held[:, 0::2]) and torch.equal(mixed[:, 1::2], fallen[:, 1::2])
    fig = plots.free_flight({"+y": (held.transpose(0, 1), fallen.transpose(0, 1))}, tb.Table())
    assert len(fig.axes) == 1 and len(fig.axes[0].lines) >= 2 * theta.shape[0]
    with pytest.raises(ValueError, match=r"must be two arrays of one shape \(S, T, 3\)"):
        plots.free_flight({"+y": (held, held[..., :2])})


@pytest.mark.parametrize("name", ARMS)
def test_mujoco_models_without_springs_and_dampers_read_the_same_bits(name):
    """mujoco_model turns MuJoCo's springs and dampers off where gravity is not compensated (none
    is left): every reading, unstable ones included, is the same as with them on."""
    import mujoco
    import numpy as np

    from torch_ballistic.mjmodel import _quiet_mujoco, mujoco_model

    arm = make_arm(name)
    bits = int(mujoco.mjtDisableBit.mjDSBL_SPRING) | int(mujoco.mjtDisableBit.mjDSBL_DAMPER)
    model, qadr, dadr = mujoco_model(arm, 0.02 / 16)
    assert model.opt.disableflags & bits == bits
    assert mujoco_model(arm, 0.02 / 16, compensate_gravity=True)[0].opt.disableflags & bits == 0  # gravcomp is passive
    plain = mujoco_model(arm, 0.02 / 16)[0]
    plain.opt.disableflags &= ~bits
    g = np.random.default_rng(11)
    q = g.uniform(-2.5, 2.5, (300, arm.n_joints))
    f = g.normal(0.0, 30.0, (300, arm.n_joints)) * np.logspace(0, 8, 300)[:, None]  # up to unstable commands
    out = {}
    with _quiet_mujoco(mujoco):
        for key, m in (("off", model), ("on", plain)):
            d, rows = mujoco.MjData(m), []
            for i in range(300):
                mujoco.mj_resetData(m, d)
                d.qpos[qadr], d.qfrc_applied[dadr] = q[i], f[i]
                mujoco.mj_step(m, d, 16)
                mujoco.mj_forward(m, d)
                rows.append(np.concatenate([d.sensordata[:3], d.qpos, d.qvel, [d.time]]))
            out[key] = np.array(rows)
    assert np.isfinite(out["on"]).all(axis=1).sum() > 100 and (out["on"][:, -1] < 0.019).any()  # both kinds
    assert np.array_equal(out["off"], out["on"], equal_nan=True)
