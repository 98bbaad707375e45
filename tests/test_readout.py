"""The map's interpolating readouts (torch_ballistic.readout, docs/science.md §11): the winner's
readout as their K = 1 case, an affine field reproduced, both executions agreeing, gradients,
errors for bad choices, and acting and learning with them in a trainer."""

from __future__ import annotations

import math

import pytest
import torch

import torch_ballistic as tb
from torch_ballistic import readout as ro
from torch_ballistic.config import config_for
from torch_ballistic.evaluation import table_velocity_error
from torch_ballistic.lattice import ExtendedKohonenMap
from torch_ballistic.training import Trainer


def _lattice(ensemble=None, compiled=None, dtype=torch.float64, shape=(6, 8), seed=0):
    lat = ExtendedKohonenMap(shape, ensemble=ensemble, dtype=dtype, compiled=compiled)
    return lat.initialize_(tb.Arm.default(dtype=dtype), tb.Table(), alpha=0.3,
                           generator=torch.Generator().manual_seed(seed))  # fmt: skip


def _queries(lat, B=40, seed=1):
    g = torch.Generator().manual_seed(seed)
    w = lat.w if lat.ensemble is None else lat.w[0]
    pick = torch.randint(0, w.shape[0], (B,), generator=g)
    theta = w[pick] + 0.05 * torch.randn(B, 3, generator=g, dtype=torch.float64).to(lat.dtype)
    u = torch.randn(B, 3, generator=g, dtype=torch.float64).to(lat.dtype)
    return theta, u


@pytest.mark.parametrize("compiled", [None, False], ids=["kernels", "torch"])
@pytest.mark.parametrize("ensemble", [None, 2], ids=["single", "ensemble"])
def test_blend_of_one_site_is_the_winner_bit_for_bit(compiled, ensemble):
    lat = _lattice(ensemble, compiled)
    theta, u = _queries(lat)
    if ensemble:
        theta, u = theta[:, None].expand(-1, 2, -1), u[:, None].expand(-1, 2, -1)
    assert torch.equal(lat(theta, u, readout="blend", k=1), lat(theta, u))
    assert torch.equal(lat(theta, u, readout="linear", k=1), lat(theta, u))
    # a query exactly at a site: distance 0 is no special case for the weights
    w0 = lat.w[..., 5, :]
    assert torch.equal(lat(w0, torch.ones_like(w0), readout="blend", k=1), lat(w0, torch.ones_like(w0)))


def test_linear_reproduces_an_affine_field_exactly():
    lat = _lattice(compiled=False)
    g = torch.Generator().manual_seed(3)
    C = torch.randn(3, 3, generator=g, dtype=torch.float64)
    B = torch.randn(3, 3, 3, generator=g, dtype=torch.float64)  # ∂A/∂θ_i
    field = lambda th: C + torch.einsum("...i,ijk->...jk", th, B)  # noqa: E731
    lat.A.copy_(field(lat.w))
    theta, u = _queries(lat)
    lat.set_readout_("linear", 12, ridge=0.0)
    for compiled in (False, None):
        lat.compiled = compiled
        torch.testing.assert_close(lat.readout_matrix(theta), field(theta), rtol=0, atol=1e-10)
    # the default ridge biases the slopes a little, the blend a lot (it is no affine fit)
    lat.set_readout_("linear")
    affine = (lat.readout_matrix(theta) - field(theta)).norm() / field(theta).norm()
    lat.set_readout_("blend")
    blend = (lat.readout_matrix(theta) - field(theta)).norm() / field(theta).norm()
    assert affine < 0.1 * blend, (affine, blend)


def test_linear_falls_back_to_the_blend_where_the_sites_coincide():
    lat = _lattice(compiled=False, shape=(3, 4))
    lat.w.copy_(lat.w[:1].expand_as(lat.w))  # every site at one configuration
    theta = lat.w[:3] + torch.tensor([0.01, -0.02, 0.03], dtype=torch.float64)
    for compiled in (False, None):
        lat.compiled = compiled
        blend = lat.readout_matrix(theta, readout="blend", k=6)
        linear = lat.readout_matrix(theta, readout="linear", k=6)
        assert torch.isfinite(linear).all()
        torch.testing.assert_close(linear, blend, rtol=1e-9, atol=1e-12)


@pytest.mark.parametrize("dtype", [torch.float64, torch.float32])
@pytest.mark.parametrize("readout", ["blend", "linear"])
def test_kernels_and_torch_agree_and_members_are_independent(readout, dtype):
    lat = _lattice(2, None, dtype)
    with torch.no_grad():
        lat.A[1] *= 1.5  # the members differ
    theta, u = _queries(lat)
    th2, u2 = torch.stack([theta, theta + 0.01], 1), torch.stack([u, -u], 1)
    fast = lat(th2, u2, readout=readout)
    lat.compiled = False
    slow = lat(th2, u2, readout=readout)
    tol = 1e-11 if dtype == torch.float64 else 2e-4
    torch.testing.assert_close(fast, slow, rtol=tol, atol=tol)
    for e in range(2):
        one = lat.member(e)
        one.compiled = None
        torch.testing.assert_close(one(th2[:, e], u2[:, e], readout=readout), fast[:, e], rtol=tol, atol=tol)
    # one query at a time (the trainer's per-trial call) gives the batch's rows
    lat.compiled = None
    row = torch.stack([lat(th2[b], u2[b], readout=readout) for b in range(3)])
    torch.testing.assert_close(row, fast[:3], rtol=tol, atol=tol)
    # and τ = A(θ) u with the matrix readout_matrix returns
    A = lat.readout_matrix(th2, readout=readout)
    torch.testing.assert_close((A @ u2.unsqueeze(-1)).squeeze(-1), fast, rtol=tol, atol=tol)


def test_batch_shapes_broadcast_like_the_winners():
    lat = _lattice()
    theta, u = _queries(lat, B=12)
    out = lat(theta.reshape(3, 4, 3), u[0], readout="linear")
    assert out.shape == (3, 4, 3)
    torch.testing.assert_close(out.reshape(12, 3), lat(theta, u[:1].expand(12, 3), readout="linear"))
    assert lat.readout_matrix(theta.reshape(3, 4, 3), readout="blend").shape == (3, 4, 3, 3)


@pytest.mark.parametrize("readout", ["blend", "linear"])
def test_gradients_through_the_readout(readout):
    lat = _lattice(compiled=False, shape=(4, 5))
    theta, u = _queries(lat, B=3)
    k = 4 if readout == "blend" else 8

    def tau(th, A, uu):
        with torch.no_grad():
            lat.A.copy_(A.detach())
        lat.A.requires_grad_(A.requires_grad)
        return torch.func.functional_call(lat, {"A": A}, (th, uu), {"readout": readout, "k": k})

    th = theta.clone().requires_grad_()
    A = lat.A.detach().clone().requires_grad_()
    uu = u.clone().requires_grad_()
    assert torch.autograd.gradcheck(tau, (th, A, uu), eps=1e-6, atol=1e-6)
    # the compiled execution gives way to torch where a gradient is tracked: the same τ
    lat.compiled = None
    lat.A.requires_grad_(False)
    with torch.no_grad():
        lat.A.copy_(A.detach())
    torch.testing.assert_close(lat(th, uu, readout=readout, k=k), lat(theta, u, readout=readout, k=k).detach())


def test_bad_choices_get_clear_errors():
    lat = _lattice()
    theta, u = _queries(lat, B=2)
    with pytest.raises(ValueError, match=r"readout must be one of 'winner', 'blend', 'linear'; got 'cubic'"):
        lat(theta, u, readout="cubic")
    with pytest.raises(ValueError, match=r"k must be an int in \[1, 48\]"):
        lat(theta, u, readout="blend", k=0)
    with pytest.raises(ValueError, match=r"k must be an int in \[1, 48\].*got 49"):
        lat(theta, u, readout="linear", k=49)
    for bad in (2.5, True, "4"):
        with pytest.raises(TypeError, match="k must be an int"):
            lat.set_readout_("blend", bad)
    with pytest.raises(ValueError, match="k of the winner's readout is 1"):
        lat(theta, u, readout="winner", k=3)
    with pytest.raises(ValueError, match="winner= applies to the winner's readout"):
        lat(theta, u, readout="blend", winner=lat.winner(theta))
    with pytest.raises(ValueError, match="learning must be"):
        lat.set_readout_("linear", learning="both")
    with pytest.raises(ValueError, match="bandwidth must be"):
        lat.set_readout_("linear", bandwidth=0)
    assert lat.readout == "winner"  # a refused setting changes nothing
    for field, value, match in (("readout", "cubic", "readout must be one of"),
                                ("readout_k", 361, r"readout_k must be an int in \[0, 360\]"),
                                ("readout_learning", "x", "readout_learning must be")):  # fmt: skip
        with pytest.raises(ValueError, match=match):
            config_for("ballistic", **{field: value})
    with pytest.raises(ValueError, match="'winner' for learner 'mlp'"):
        config_for("ballistic", learner="mlp", readout="linear")


def test_defaults_follow_the_joints():
    assert ro.default_k("blend", 3, 360) == 6 and ro.default_k("linear", 3, 360) == 16
    assert ro.default_k("linear", 7, 360) == 32 and ro.default_k("linear", 3, 10) == 10
    lat = _lattice().set_readout_("linear")
    assert (lat.readout, lat.readout_k, lat.readout_learning) == ("linear", 16, "winner")


def test_the_trainer_acts_and_measures_with_the_readout():
    cfg = config_for("ballistic", trials=300, eval_every=150, shape=(6, 8), figures_at=(), readout="linear")
    tr = Trainer(cfg)
    assert not tr.linear  # the fused stretch acts with the winner: trials one by one
    assert tr.lattice.readout == "linear" and tr.lattice.readout_k == 16
    tr.run()
    theta, P = tr._points["table"], tr._points["table_P"]
    with_linear = float(table_velocity_error(tr.learner, theta, P, 1)[0])
    assert tr.history[-1]["table_velocity_error"][0] == pytest.approx(with_linear, rel=1e-12)
    tr.lattice.set_readout_("winner")
    assert float(table_velocity_error(tr.learner, theta, P, 1)[0]) != pytest.approx(with_linear, rel=1e-3)
    # the trial-by-trial loop of the same trials with the same readout: the same lattice
    from torch_ballistic.training import plain_loop

    plain = plain_loop(cfg)
    torch.testing.assert_close(plain.A, tr.lattice.A, rtol=0, atol=1e-9)


def test_learning_from_the_readout_starts_a_star_from_its_matrix():
    lat = _lattice(compiled=False)
    theta, u = _queries(lat, B=1)
    th = theta[0]
    tau = torch.tensor([0.3, -0.2, 0.1], dtype=torch.float64)
    v = torch.tensor([0.5, 0.1, -0.3], dtype=torch.float64)
    par = {"eps": 0.5, "eps_out": 0.8, "sigma": 1.0, "sigma_out": 1.0}
    a, b = _lattice(compiled=False), _lattice(compiled=False)
    s = int(a.winner(th))
    a.update_(th, u[0], tau, v, **par)
    b.update_(th, u[0], tau, v, matrix=b.A[s].clone(), **par)  # A_s given: the chapter's update
    assert torch.equal(a.A, b.A) and torch.equal(a.w, b.w)
    # from another matrix M: A* = M + ε′ (τ − M v) vᵀ / ‖v‖², spread by h′ from the winner
    c = _lattice(compiled=False).set_readout_("linear", learning="readout")
    M = c.readout_matrix(th)
    before = c.A.clone()
    c.observe(th, u[0], tau, v, **par)
    A_star = M + par["eps_out"] * torch.outer(tau - M @ v, v) / v.dot(v)
    d2 = (c.grid - c.grid[s]).square().sum(-1).to(torch.float64)
    h = torch.exp(-d2 / (2 * par["sigma_out"] ** 2))
    torch.testing.assert_close(c.A, before + h[:, None, None] * (A_star - before), rtol=0, atol=1e-13)
    with pytest.raises(ValueError, match=r"matrix must have shape \(3, 3\)"):
        c.update_(th, u[0], tau, v, matrix=M[None], **par)


@pytest.mark.slow
def test_linear_readout_of_the_learned_map_beats_the_winner_on_the_table():
    """Acceptance: the default experiment, 10 000 trials, seeds 0–2: the linear readout applied to
    the learned map gives at most 0.6× the winner's table error (our measurement: about 0.3×)."""
    ratios = []
    for seed in (0, 1, 2):
        tr = Trainer(config_for("ballistic", seed=seed, figures_at=(), eval_every=10_000))
        tr.run()
        theta, P = tr._points["table"], tr._points["table_P"]
        winner = float(table_velocity_error(tr.learner, theta, P, 1)[0])
        tr.lattice.set_readout_("linear")
        linear = float(table_velocity_error(tr.learner, theta, P, 1)[0])
        assert math.isfinite(linear)
        ratios.append(linear / winner)
    assert max(ratios) <= 0.6, ratios


@pytest.mark.parametrize("compiled", [None, False], ids=["kernels", "torch"])
def test_members_may_read_with_their_own_k(compiled):
    lat = _lattice(3, compiled)
    with torch.no_grad():
        lat.A[1:] *= torch.tensor([1.5, 0.7], dtype=torch.float64)[:, None, None, None]
    theta, u = _queries(lat, B=6)
    th3, u3 = theta[:, None].expand(-1, 3, -1), u[:, None].expand(-1, 3, -1)
    lat.set_readout_("linear", (1, 8, 16))
    assert lat.readout_k == (1, 8, 16)
    got = lat(th3, u3)
    for e, k in enumerate((1, 8, 16)):
        one = lat.member(e)
        torch.testing.assert_close(got[:, e], one(theta, u, readout="linear", k=k), rtol=1e-12, atol=1e-14)
    assert torch.equal(got[:, 0], lat.member(0)(theta, u))  # K = 1: the winner's readout, bit for bit
    assert lat.set_readout_("blend", [4, 4, 4]).readout_k == 4  # one K for all: an int
    with pytest.raises(ValueError, match=r"one per member \(3\); got 2 values"):
        lat.set_readout_("blend", (4, 5))


def test_k_is_swept_in_one_ensemble():
    cfg = config_for("ballistic", trials=200, eval_every=100, shape=(6, 8), figures_at=(), readout="linear",
                     sweep=(("readout_k", (1, 12)),))  # fmt: skip
    tr = Trainer(cfg).run()
    assert tr.lattice.readout_k == (1, 12)
    winner = Trainer(config_for("ballistic", trials=200, eval_every=100, shape=(6, 8), figures_at=())).run()
    # K = 1 learns and measures exactly as the winner's map (trial by trial here, fused there: to rounding)
    torch.testing.assert_close(tr.lattice.A[0], winner.lattice.A, rtol=0, atol=1e-12)
    first = [h["table_velocity_error"] for h in tr.history]
    assert first[-1][0] == pytest.approx(winner.history[-1]["table_velocity_error"][0], rel=1e-9)
    alone = Trainer(config_for("ballistic", trials=200, eval_every=100, shape=(6, 8), figures_at=(), readout="linear",
                               readout_k=12)).run()  # fmt: skip
    assert [h[1] for h in first] == pytest.approx([h["table_velocity_error"][0] for h in alone.history], rel=1e-12)
    torch.testing.assert_close(tr.lattice.A[1], alone.lattice.A, rtol=0, atol=1e-13)
    with pytest.raises(ValueError, match="readout_k is the K of the blend or linear readout"):
        config_for("ballistic", sweep=(("readout_k", (1, 12)),))
    with pytest.raises(ValueError, match=r"'readout_k' must be ints in \[0, 48\]"):
        config_for("ballistic", shape=(6, 8), readout="blend", sweep=(("readout_k", (1, 2.5)),))


@pytest.mark.parametrize(
    "argv, message",
    [
        (["--learner", "xyz"], "learner must be one of 'map', 'kohonen', 'mlp', 'lwr', got 'xyz'"),
        (["--readout", "cubic"], "readout must be one of 'winner', 'blend', 'linear', got 'cubic'"),
        (["--readout", "linear", "--set", "readout_k=400"], "readout_k must be an int in [0, 360]"),
        (["--learner", "lwr", "--readout", "linear"], "readout must be 'winner' for learner 'lwr'"),
        (["--sweep", "readout_k=1,8"], "sweep: readout_k is the K of the blend or linear readout"),
    ],
)
def test_bad_learner_and_readout_options_exit_2_with_one_line(argv, message, capsys, tmp_path):
    from torch_ballistic import cli

    with pytest.raises(SystemExit) as exc:
        cli.main([*argv, "--logdir", str(tmp_path), "--no-progress"])
    assert exc.value.code == 2
    err = capsys.readouterr().err
    assert message in err and len(err.strip().splitlines()) == 1, err
    assert not any(tmp_path.iterdir())
