"""The locally weighted ridge regression baseline (``--learner lwr``, torch_ballistic.lwr)."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from torch_ballistic import cli
from torch_ballistic.checkpoints import load_checkpoint, save_checkpoint
from torch_ballistic.lwr import LWRLearner, build
from torch_ballistic.rule import SKIP_THRESHOLD
from torch_ballistic.tasks import Ballistic, Compliant
from torch_ballistic.training import Trainer, config_for
from torch_ballistic.trials import initial_map

F64 = torch.float64


def _random_learner(E=2, R=7, n=3, *, k=5, bandwidth=0.7, ridge=0.01, memory=40, seed=0, dtype=F64) -> LWRLearner:
    g = torch.Generator().manual_seed(seed)
    w = torch.rand(E, R, n, generator=g, dtype=dtype)
    A = torch.randn(E, R, n, 3, generator=g, dtype=dtype)
    return LWRLearner(w, A, k=k, bandwidth=bandwidth, ridge=ridge, memory=memory)


def _observe_random(lwr: LWRLearner, trials: int, seed: int = 1, A=None) -> None:
    """``trials`` random trials into every member: θ in [0, 1]ⁿ, v normal, τ normal (or A v)."""
    g = torch.Generator().manual_seed(seed)
    E, n = lwr.ensemble, lwr.n_joints
    for _ in range(trials):
        theta = torch.rand(E, n, generator=g, dtype=lwr.dtype)
        v = torch.randn(E, 3, generator=g, dtype=lwr.dtype)
        tau = torch.randn(E, n, generator=g, dtype=lwr.dtype) if A is None else v @ A.mT
        assert not lwr.observe(theta, v, tau, v).any()


def _numpy_fit(lwr: LWRLearner, e: int, theta: np.ndarray) -> np.ndarray:
    """A(θ) of member e by numpy.linalg.lstsq on the stacked system [√w̃ V; √λ I] Aᵀ = [√w̃ T; √λ A₀ᵀ]."""
    state = lwr.state_dict()
    count = int(lwr.count[e])
    X, V, T = (state[name][e, :count].numpy() for name in ("theta", "v", "tau"))
    A0 = lwr.prior(torch.as_tensor(theta)[None].expand(lwr.ensemble, -1))[e].numpy()
    d = np.linalg.norm(X - theta, axis=1)
    near = np.argsort(d, kind="stable")[: lwr.k]
    h = lwr.bandwidth * d[near].max()
    w = np.exp(-(d[near] ** 2) / (2 * h * h))
    w /= w.sum()
    G = (V[near] * w[:, None]).T @ V[near]
    lam = lwr.ridge + np.finfo(np.float64).eps ** 0.5 / 3 * np.trace(G)  # the documented floor
    lhs = np.vstack([np.sqrt(w)[:, None] * V[near], np.sqrt(lam) * np.eye(3)])
    rhs = np.vstack([np.sqrt(w)[:, None] * T[near], np.sqrt(lam) * A0.T])
    return np.linalg.lstsq(lhs, rhs, rcond=None)[0].T


@pytest.mark.parametrize("stored", [3, 30])  # fewer than k stored (all of them used), and more
def test_the_fit_equals_numpy_least_squares(stored):
    lwr = _random_learner()
    _observe_random(lwr, stored)
    theta = torch.rand(6, 2, 3, generator=torch.Generator().manual_seed(2), dtype=F64)
    A = lwr.matrix(theta)
    assert A.shape == (6, 2, 3, 3)
    for b in range(6):
        for e in range(2):
            np.testing.assert_allclose(A[b, e].numpy(), _numpy_fit(lwr, e, theta[b, e].numpy()), rtol=0, atol=1e-12)
    # act is A(θ) u, over any batch shape
    u = torch.randn(2, 3, 2, 3, generator=torch.Generator().manual_seed(3), dtype=F64)
    tau = lwr.act(theta.reshape(2, 3, 2, 3), u)
    torch.testing.assert_close(tau, (A.reshape(2, 3, 2, 3, 3) @ u[..., None])[..., 0], rtol=0, atol=1e-13)


def test_a_linear_world_is_recovered_exactly():
    A_true = torch.randn(3, 3, generator=torch.Generator().manual_seed(4), dtype=F64)
    theta = torch.rand(20, 2, 3, generator=torch.Generator().manual_seed(5), dtype=F64)
    exact = _random_learner(ridge=0.0)
    _observe_random(exact, 30, A=A_true)
    torch.testing.assert_close(exact.matrix(theta), A_true.expand(20, 2, 3, 3), rtol=0, atol=1e-5)  # √ε floor bias
    # with a ridge: between the truth and the prior, within the ridge's bias λ / (λ + the least eigenvalue of G)
    ridged = _random_learner(ridge=0.05)
    _observe_random(ridged, 30, A=A_true)
    err = (ridged.matrix(theta) - A_true).flatten(-2).norm(dim=-1)
    prior = (ridged.prior(theta) - A_true).flatten(-2).norm(dim=-1)
    assert bool((err > 1e-6).all()) and bool((err < 0.5 * prior).all())


def test_an_empty_memory_gives_the_prior_the_initial_maps_nearest_site():
    cfg = config_for("ballistic", learner="lwr", trials=10, shape=(5, 6), seeds=2, figures_at=())
    tr = Trainer(cfg)
    lwr = tr.learner
    assert isinstance(lwr, LWRLearner) and tr.lattice is None and int(lwr.stored.sum()) == 0
    lattice = initial_map(cfg, tr.arm, tr.table, tr.task)  # the registry's: the prior is the map's start
    w, A = lattice.members_view()
    assert torch.equal(lwr.prior_w, w) and torch.equal(lwr.prior_A, A)
    theta = tr.arm.inverse_kinematics(tr.table.sample(9, generator=torch.Generator().manual_seed(0), dtype=F64))
    theta = theta[:, None].expand(9, 2, 3)
    s = lattice.winner(theta)  # (B, E) the nearest site, the map's own search
    expected = A[torch.arange(2)[None, :], s]
    assert torch.equal(lwr.matrix(theta), expected) and torch.equal(lwr.prior(theta), expected)
    u = torch.randn(9, 2, 3, dtype=F64)
    assert torch.equal(lwr.act(theta, u), (expected @ u[..., None])[..., 0])
    assert torch.equal(lwr.hold_torque(theta[0]), torch.zeros(2, 3, dtype=F64))
    assert lwr.observe_hold(theta[0], u[0], hold_time=0.02, eps_out=1.0, sigma_out=1.0) is None


def test_the_memory_is_a_ring_of_lwr_memory_trials_and_skips_are_not_stored():
    lwr = _random_learner(E=2, k=2, memory=5)
    rows = [torch.full((2, 3), float(i + 1), dtype=F64) for i in range(12)]
    for i, x in enumerate(rows):
        v = x.clone()
        if i == 9:
            v[1] = 0.5e-6  # ‖v‖² = 7.5e-13 ≤ 1e-12: member 1 skips this trial
            assert 3 * 0.5e-6**2 <= SKIP_THRESHOLD
        assert lwr.observe(x, v, -x, v).tolist() == [False, i == 9]
    assert lwr.stored.tolist() == [12, 11] and lwr.count.tolist() == [5, 5] and lwr.n_sites == 5
    state = lwr.state_dict()
    # member 0: trials 7 … 11 (1-based values 8 … 12) in slots i % 5; the oldest is replaced first
    assert state["theta"][0, :, 0].tolist() == [11.0, 12.0, 8.0, 9.0, 10.0]
    # member 1 skipped trial 9 (value 10): its later trials moved up by one slot
    assert state["theta"][1, :, 0].tolist() == [12.0, 7.0, 8.0, 9.0, 11.0]
    assert torch.equal(state["tau"], -state["theta"]) and torch.equal(state["v"], state["theta"])
    with pytest.raises(ValueError, match="theta must be a tensor of shape"):
        lwr.load_state_dict({**state, "theta": state["theta"][:, :4]})
    with pytest.raises(ValueError, match="keys"):
        lwr.load_state_dict({"theta": state["theta"]})
    fresh = _random_learner(E=2, k=2, memory=5)
    fresh.load_state_dict(state)
    assert all(torch.equal(fresh.state_dict()[name], x) for name, x in state.items())


def _history(tr, key="table_velocity_error"):
    return [h[key] for h in tr.history]


def test_runs_are_deterministic_and_resume_bit_exactly(tmp_path):
    cfg = config_for("ballistic", learner="lwr", trials=300, eval_every=100, seeds=2, lwr_memory=200,
                     shape=(5, 6), figures_at=())  # fmt: skip
    full = Trainer(cfg).run()
    assert full.history == Trainer(cfg).run().history  # the same seeds, the same run
    assert full.learner.stored.tolist() == [300, 300] and full.learner.count.tolist() == [200, 200]  # wrapped
    save_checkpoint(tmp_path / "c.pt", Trainer(cfg).run(until=150))
    resumed = load_checkpoint(tmp_path / "c.pt").run()
    assert resumed.history == full.history
    assert all(torch.equal(x, full.learner.state_dict()[name]) for name, x in resumed.learner.state_dict().items())


def test_an_ensemble_member_equals_the_single_run_of_its_seed():
    fields = {"learner": "lwr", "trials": 300, "eval_every": 100, "shape": (5, 6), "figures_at": ()}
    ensemble = Trainer(config_for("ballistic", seed=5, seeds=3, **fields)).run()
    theta = ensemble.arm.inverse_kinematics(ensemble.table.sample(200, generator=torch.Generator().manual_seed(1),
                                                                  dtype=F64))  # fmt: skip
    u = torch.randn(200, 3, generator=torch.Generator().manual_seed(2), dtype=F64)
    tau = ensemble.learner.act(theta[:, None].expand(200, 3, 3), u[:, None].expand(200, 3, 3))
    for k in range(3):
        single = Trainer(config_for("ballistic", seed=5 + k, **fields)).run()
        for name, x in single.learner.state_dict().items():
            assert torch.equal(ensemble.learner.state_dict()[name][k], x[0]), name  # the same trials, bit for bit
        assert torch.equal(tau[:, k], single.learner.act(theta[:, None], u[:, None])[:, 0])  # the same commands
        # the table measure sums the members' errors in another order than a single run's (evaluation.py): last bits
        ours, its = [h[k] for h in _history(ensemble)], [h[0] for h in _history(single)]
        assert ours == pytest.approx(its, rel=1e-14, abs=0)


def test_it_learns_on_a_short_run_in_float64_and_float32():
    for dtype in ("float64", "float32"):
        tr = Trainer(config_for("ballistic", learner="lwr", trials=400, eval_every=200, dtype=dtype,
                                figures_at=())).run()  # fmt: skip
        assert tr.learner.dtype == getattr(torch, dtype) and tr.learner.state_dict()["v"].dtype == tr.learner.dtype
        errors = [h[0] for h in _history(tr)]
        assert errors[-1] < 0.25 * errors[0], (dtype, errors)


@pytest.mark.skipif(not torch.cuda.is_available(), reason="no CUDA device")
def test_it_runs_on_cuda():
    tr = Trainer(config_for("ballistic", learner="lwr", trials=200, eval_every=100, device="cuda",
                            figures_at=())).run()  # fmt: skip
    assert tr.learner.stored.device.type == "cuda"
    errors = [h[0] for h in _history(tr)]
    assert errors[-1] < 0.5 * errors[0]


@pytest.mark.parametrize(
    "argv, message",
    [
        (["--set", "lwr_k=0"], "lwr_k must be an int > 0, got 0"),
        (["--set", "lwr_memory=8", "--set", "lwr_k=16"], "lwr_memory must be an int >= lwr_k (16), got 8"),
        (["--set", "lwr_bandwidth=0"], "lwr_bandwidth must be a finite number > 0"),
        (["--set", "learn_gravity=True"], "learner 'lwr' learns no holding torques: learn_gravity needs the map"),
        (["--preset", "compliant"], "learner 'lwr' learns the ballistic task only, not the 'compliant' one"),
    ],
)
def test_bad_options_exit_2_with_one_line(argv, message, capsys, tmp_path):
    with pytest.raises(SystemExit) as exc:
        cli.main(["--learner", "lwr", *argv, "--logdir", str(tmp_path), "--no-progress"])
    assert exc.value.code == 2
    err = capsys.readouterr().err
    assert message in err and err.strip().count("\n") == 0, err
    assert not any(tmp_path.iterdir())


def test_build_refuses_the_tasks_it_cannot_learn():
    cfg = config_for("ballistic", learner="lwr", trials=10, shape=(4, 5))
    tr = Trainer(cfg)
    assert isinstance(build(cfg, tr.arm, tr.table, Ballistic()), LWRLearner)
    with pytest.raises(ValueError, match="learn_gravity needs the map"):
        build(cfg, tr.arm, tr.table, Ballistic(gravity=True))
    with pytest.raises(ValueError, match="ballistic task only"):
        build(cfg, tr.arm, tr.table, Compliant())


@pytest.mark.slow
def test_acceptance_the_default_experiment_learns():
    tr = Trainer(config_for("ballistic", learner="lwr", figures_at=())).run()
    first, last = tr.history[0]["table_velocity_error"][0], tr.history[-1]["table_velocity_error"][0]
    assert last <= 0.6 * first, (first, last)
