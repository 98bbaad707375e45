"""The multilayer-perceptron baseline (``--learner mlp``, torch_ballistic.mlp): its update is Adam on
the stated loss, it starts fitted to the map's initial state, it is deterministic, resumes bit for bit,
its members are their single runs, it learns, in float32 too; bad options are refused."""

from __future__ import annotations

import copy

import pytest
import torch

from torch_ballistic import cli
from torch_ballistic.checkpoints import load_checkpoint, save_checkpoint
from torch_ballistic.config import config_for
from torch_ballistic.mlp import MLPLearner, build
from torch_ballistic.training import Trainer
from torch_ballistic.trials import initial_map


def mlp_config(**kw):
    return config_for("ballistic", learner="mlp", figures_at=(), **{"trials": 300, "eval_every": 100, **kw})


def state_equal(a: dict, b: dict) -> bool:
    """Two learner states hold the same numbers, bit for bit."""
    if a.keys() != b.keys():
        return False
    for key in a:
        x, y = a[key], b[key]
        if isinstance(x, torch.Tensor):
            if not (x.dtype == y.dtype and x.shape == y.shape and torch.equal(x, y)):
                return False
        elif isinstance(x, list) and x and isinstance(x[0], torch.Tensor):
            if len(x) != len(y) or not all(torch.equal(p, q) for p, q in zip(x, y, strict=True)):
                return False
        elif x != y:
            return False
    return True


def member_state(state: dict, k: int) -> dict:
    """Member k's part of a learner state, as a single run's (E = 1)."""
    out = {}
    for key, x in state.items():
        if isinstance(x, torch.Tensor):
            out[key] = x[k : k + 1]
        elif key in ("seen", "generators"):
            out[key] = [x[k]]
        else:
            out[key] = x
    if "memory" in out:  # a single run keeps only its own stored rows
        out["memory"] = out["memory"][:, : out["seen"][0]]
    return out


@pytest.fixture(scope="module")
def trained():
    """A learner of one member after 100 trials (more than a minibatch), and its trainer."""
    tr = Trainer(mlp_config(trials=200)).run(until=100)
    return tr


def hand_network(L: MLPLearner, params: torch.Tensor, theta: torch.Tensor) -> torch.Tensor:
    """A(θ) (E, B, n, 3) of the flat parameters, as the module's docstring states it: θ̃ standardized,
    tanh layers, a linear output y, A = Ā + ρ y (written out here, independently of the module)."""
    E, B, n = theta.shape
    h = (theta - L.theta_mean[:, None]) / L.theta_std[:, None]
    a = 0
    for j, (i, o) in enumerate(L.sizes):
        W = params[:, a : a + i * o].reshape(E, i, o)
        b = params[:, a + i * o : a + (i + 1) * o]
        a += (i + 1) * o
        h = h @ W + b[:, None]
        if j < len(L.sizes) - 1:
            h = torch.tanh(h)
    return L.A_mean[:, None] + L.A_scale[:, None, :, None] * h.reshape(E, B, n, 3)


@pytest.mark.parametrize("stored", [100, 10])
def test_the_update_is_a_hand_written_adam_step_on_the_minibatch_loss(trained, stored):
    """One trial: stored, then one Adam step (own m, v, bias correction here) on the mean over the
    minibatch of Σ_i ((A(θ) v − τ)_i / ρ_i)², the minibatch drawn uniformly by the member's generator
    (all stored trials while fewer than a batch are stored)."""
    tr = trained if stored == 100 else Trainer(mlp_config(trials=200)).run(until=stored)
    L = copy.deepcopy(tr.learner)
    assert L.seen == [stored] and L.step == stored
    p0, m0, v0, t0 = L.params.clone(), L.exp_avg.clone(), L.exp_avg_sq.clone(), L.step
    gen = torch.Generator()
    gen.set_state(L.generators[0].get_state())
    theta = tr.arm.inverse_kinematics(torch.tensor([[0.3, 0.2, 0.0]], dtype=torch.float64))  # (1, n)
    u = torch.tensor([[0.2, -0.5, 0.3]], dtype=torch.float64)
    tau = L.act(theta, u)
    v = (tr.arm.pulse_matrix(theta) @ tau.unsqueeze(-1)).squeeze(-1)
    assert not bool(L.observe(theta, u, tau, v, eps=0.5, eps_out=0.5, sigma=1.0, sigma_out=1.0)[0])
    assert torch.equal(L.memory[0, stored], torch.cat([theta[0], v[0], tau[0]]))  # the trial is stored
    n, B, count = 3, L.batch, stored + 1
    idx = torch.randint(count, (B,), generator=gen) if count >= B else torch.arange(count)
    rows = L.memory[0, idx][None]
    th_b, v_b, tau_b = rows[..., :n], rows[..., n : n + 3], rows[..., n + 3 :]
    p = p0.clone().requires_grad_()
    A = hand_network(L, p, th_b)
    r = ((A @ v_b.unsqueeze(-1)).squeeze(-1) - tau_b) / L.A_scale[:, None]
    r.square().sum(-1).mean(-1).sum().backward()
    g = p.grad
    # Adam by hand: β = (0.9, 0.999), ε = 1e-8
    t = t0 + 1
    m = 0.9 * m0 + 0.1 * g
    s = 0.999 * v0 + 0.001 * g * g
    expected = p0 - L.lr * (m / (1 - 0.9**t)) / ((s / (1 - 0.999**t)).sqrt() + 1e-8)
    assert L.step == t
    assert float(g.abs().max()) > 1e-3  # a real step
    torch.testing.assert_close(L.exp_avg, m, rtol=1e-10, atol=1e-17)
    torch.testing.assert_close(L.exp_avg_sq, s, rtol=1e-10, atol=1e-22)
    torch.testing.assert_close(L.params - p0, expected - p0, rtol=1e-9, atol=1e-15)
    if count < B:  # no draw while fewer than a batch are stored
        assert torch.equal(L.generators[0].get_state(), tr.learner.generators[0].get_state())


def test_a_skipped_trial_is_not_stored_and_holding_torques_are_zero(trained):
    L = copy.deepcopy(trained.learner)
    theta = L.memory[:, 0, :3]
    skipped = L.observe(theta, torch.zeros(1, 3), torch.zeros(1, 3), torch.full((1, 3), 1e-7))
    assert skipped.tolist() == [True] and L.seen == [100] and L.step == 101  # ‖v‖² = 3e-14 ≤ 1e-12
    assert torch.equal(L.hold_torque(theta), torch.zeros(1, 3, dtype=torch.float64))
    L.observe_hold(theta, torch.ones(1, 3), hold_time=0.02)  # does nothing


def test_it_starts_fitted_to_the_maps_initial_state():
    """The network of each member fits its own member of the initial map (13.8): A(w_r) ≈ A_r."""
    cfg = mlp_config(seeds=2)
    tr = Trainer(cfg)
    w, A = initial_map(cfg, tr.arm, tr.table, tr.task).members_view()  # the map's initial state, as build draws it
    err = tr.learner.prior_error(w, A)  # mean ‖A(w_r) − A_r‖²_F / mean ‖A_r‖²_F per member
    assert float(err.max()) < 0.17  # measured 0.139, 0.138, 0.144 (seeds 0, 1, 2): (13.8)'s noise is not fitted
    unfitted = MLPLearner(w, A, cfg.member_seeds(), prior_steps=0).prior_error(w, A)  # A(θ) = mean A_r
    assert float(unfitted.min()) > 1.8 * float(err.max())  # measured 0.30, 0.32
    # each member fitted its own map, not the other's (both near the same A(θ): measured 1.25 times worse)
    swapped = tr.learner.prior_error(w.flip(0), A.flip(0))
    assert float(swapped.min()) > 1.15 * float(err.max())
    # the smooth fit is nearer the exact A(w_r) than the A_r themselves (measured 0.022 against 0.189)
    exact = tr.arm.impulse_matrix(w)
    fit = tr.learner.matrices(w.transpose(0, 1)).transpose(0, 1)
    assert (fit - exact).square().sum() < 0.25 * (A - exact).square().sum()


def test_runs_are_deterministic_and_the_seed_matters():
    cfg = mlp_config(trials=100)
    a, b = Trainer(cfg).run(), Trainer(cfg).run()
    assert state_equal(a.learner.state_dict(), b.learner.state_dict()) and a.history == b.history
    c = Trainer(mlp_config(trials=100, seed=1)).run()
    assert not torch.equal(a.learner.params, c.learner.params)
    assert a.history[-1]["table_velocity_error"] != c.history[-1]["table_velocity_error"]


def test_a_checkpoint_resumes_bit_exactly(tmp_path):
    cfg = mlp_config(seeds=2)
    full = Trainer(cfg).run()
    save_checkpoint(tmp_path / "c.pt", Trainer(cfg).run(until=150))
    resumed = load_checkpoint(tmp_path / "c.pt").run()  # weights_only loading: tensors, ints and lists
    assert resumed.history == full.history
    assert state_equal(resumed.learner.state_dict(), full.learner.state_dict())
    assert resumed.learner.seen == [300, 300] and resumed.learner.step == 300


def test_an_ensemble_member_is_its_single_run():
    ens = Trainer(mlp_config(trials=200, seed=5, seeds=3)).run()
    one = Trainer(mlp_config(trials=200, seed=6)).run()
    assert state_equal(member_state(ens.learner.state_dict(), 1), one.learner.state_dict())  # bit for bit
    # the table measure sums the members' errors in another order: equal to rounding
    for h, g in zip(ens.history, one.history, strict=True):
        assert h["table_velocity_error"][1] == pytest.approx(g["table_velocity_error"][0], rel=1e-13)


def test_it_learns():
    tr = Trainer(mlp_config(trials=2000, eval_every=1000)).run()
    first, last = tr.history[0]["table_velocity_error"][0], tr.history[-1]["table_velocity_error"][0]
    assert last < 0.6 * first, (first, last)


def test_float32_runs_and_keeps_its_dtype():
    tr = Trainer(mlp_config(trials=200, dtype="float32")).run()
    L = tr.learner
    assert L.params.dtype == L.memory.dtype == torch.float32
    assert L.act(torch.zeros(1, 3), torch.ones(1, 3)).dtype == torch.float32
    ref = Trainer(mlp_config(trials=200)).run()
    # float32 follows the float64 run (Adam's first steps, about lr · sign(g), amplify rounding: not closely)
    for h, g in zip(tr.history, ref.history, strict=True):
        assert h["table_velocity_error"][0] == pytest.approx(g["table_velocity_error"][0], rel=0.2)


@pytest.mark.skipif(not torch.cuda.is_available(), reason="no CUDA device")
def test_cuda_runs_as_the_cpu():
    gpu = Trainer(mlp_config(trials=100, device="cuda")).run()
    cpu = Trainer(mlp_config(trials=100)).run()
    assert gpu.learner.params.device.type == "cuda"
    torch.testing.assert_close(gpu.learner.params.cpu(), cpu.learner.params, rtol=1e-6, atol=1e-8)


@pytest.mark.parametrize(
    "argv, message",
    [
        (["--set", "mlp_width=0"], "mlp_width must be an int > 0, got 0"),
        (["--set", "mlp_lr=2"], r"mlp_lr must be a number in (0, 1], got 2"),
        (["--set", "learn_gravity=True"], "no holding torques (learn_gravity=True); learn_gravity needs the map"),
        (["--plant", "contact"], "the mlp learner learns the ballistic task only"),
    ],
)
def test_bad_options_exit_2_with_one_line(argv, message, capsys, tmp_path):
    with pytest.raises(SystemExit) as exc:
        cli.main(["--learner", "mlp", *argv, "--logdir", str(tmp_path)])
    assert exc.value.code == 2
    err = capsys.readouterr().err
    assert message in err and len(err.strip().splitlines()) == 1, err
    assert not any(tmp_path.iterdir())


def test_build_refuses_the_tasks_it_cannot_learn():
    tr = Trainer(mlp_config(trials=10))
    tr.task.gravity = True
    with pytest.raises(ValueError, match="learn_gravity needs the map"):
        build(tr.config, tr.arm, tr.table, tr.task)


@pytest.mark.slow
def test_the_default_experiment_learns():
    """``python train.py --learner mlp``'s experiment (10 000 trials): the table error falls below 0.6 × its start."""
    tr = Trainer(config_for("ballistic", learner="mlp")).run()
    first, last = tr.history[0]["table_velocity_error"][0], tr.history[-1]["table_velocity_error"][0]
    assert last <= 0.6 * first, (first, last)
