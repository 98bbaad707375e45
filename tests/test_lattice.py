"""The extended Kohonen map: equations (13.4)–(13.8), ensembles, checks, state."""

import itertools
import math
import sys

import numpy as np
import pytest
import torch
from arms import FakeArm, FakeTable

from torch_ballistic import compiled
from torch_ballistic.lattice import ExtendedKohonenMap
from torch_ballistic.schedules import ExponentialSchedule

F64 = torch.float64


COMPILED = None  # the execution of the lattices a test makes (set per test by `execution`)


@pytest.fixture(params=[True, False], ids=["compiled", "torch"], autouse=True)
def execution(request, monkeypatch):
    """Every test runs on both executions of the rule: the compiled kernels and torch operations."""
    assert compiled.available()
    monkeypatch.setattr(sys.modules[__name__], "COMPILED", request.param)
    return request.param


def make_lattice(*args, **kwargs) -> ExtendedKohonenMap:
    """A lattice on the test's execution."""
    return ExtendedKohonenMap(*args, compiled=COMPILED, **kwargs)


# ---------------------------------------------------------------- test problems


def random_lattice(shape, ensemble=1, seed=0):
    lat = make_lattice(shape, ensemble=ensemble)
    g = torch.Generator().manual_seed(seed)
    lat.w.copy_(torch.rand(lat.w.shape, generator=g, dtype=F64) * 2 - 1)
    lat.A.copy_(torch.randn(lat.A.shape, generator=g, dtype=F64))
    return lat


def row_major_grid(shape):
    return [list(r) for r in itertools.product(*[range(n) for n in shape])]


# ------------------------------------------------- (13.5)–(13.7), written out


def literal_update(w, A, grid, theta, tau, v, eps, eps_out, sigma, sigma_out):
    """One trial on one lattice, site by site, exactly as the chapter writes it.

    w: (R, 3), A: (R, 3, 3) numpy arrays (not modified); grid: list of R coordinates.
    Returns new w, new A, and whether the trial was skipped.
    """
    R = len(w)
    dist = [math.sqrt(sum((w[r][i] - theta[i]) ** 2 for i in range(3))) for r in range(R)]
    s = 0
    for r in range(1, R):
        if dist[r] < dist[s]:  # strict: ties stay with the lowest index
            s = r
    A_s = A[s]
    vv = float(v[0] * v[0] + v[1] * v[1] + v[2] * v[2])
    skipped = vv <= 1e-12
    if skipped:
        A_star = A_s.copy()
    else:
        A_star = A_s + eps_out / vv * np.outer(tau - A_s @ v, v)  # (13.5)
    w_new, A_new = w.copy(), A.copy()
    for r in range(R):
        d2 = sum((grid[r][k] - grid[s][k]) ** 2 for k in range(len(grid[r])))
        h = math.exp(-d2 / (2 * sigma**2)) if sigma > 0 else float(r == s)
        h_out = math.exp(-d2 / (2 * sigma_out**2)) if sigma_out > 0 else float(r == s)
        w_new[r] = w[r] + eps * h * (theta - w[r])  # (13.6)
        A_new[r] = A[r] + h_out * (A_star - A[r])  # (13.7)
    return w_new, A_new, skipped


SHAPES = [(7,), (4, 5), (2, 3, 4)]
SIGMAS = [(1.3, 0.8), (0.0, 1.1), (1.5, 0.0), (0.0, 0.0), (40.0, 0.3)]


@pytest.mark.parametrize("shape", SHAPES)
@pytest.mark.parametrize("sigma,sigma_out", SIGMAS)
def test_update_equals_literal_loop(shape, sigma, sigma_out):
    lat = random_lattice(shape, seed=1)
    grid = row_major_grid(shape)
    g = torch.Generator().manual_seed(2)
    for trial in range(4):
        theta, u, tau, v = (torch.randn(3, generator=g, dtype=F64) for _ in range(4))
        if trial == 2:
            v = torch.tensor([1e-7, -2e-7, 5e-7], dtype=F64)  # ‖v‖² = 3e-13: skipped
        eps, eps_out = 0.3 + 0.2 * trial, 0.5 + 0.25 * trial
        w_ref, A_ref, skip_ref = literal_update(
            lat.w[0].numpy(), lat.A[0].numpy(), grid, theta.numpy(), tau.numpy(), v.numpy(),
            eps, eps_out, sigma, sigma_out,
        )  # fmt: skip
        A_before = lat.A.clone()
        skipped = lat.update_(theta, u, tau, v, eps=eps, eps_out=eps_out, sigma=sigma, sigma_out=sigma_out)
        assert skipped.shape == (1,) and skipped.dtype == torch.bool
        assert bool(skipped[0]) == skip_ref == (trial == 2)
        np.testing.assert_allclose(lat.w[0].numpy(), w_ref, rtol=0, atol=1e-12)
        np.testing.assert_allclose(lat.A[0].numpy(), A_ref, rtol=0, atol=1e-12)
        changed = (lat.A != A_before).any(-1).any(-1)[0]  # (R,) sites whose A moved
        if sigma_out == 0:
            assert int(changed.sum()) <= 1  # only the winner's A
        if trial == 2 and sigma_out > 0:
            assert bool(changed.any())  # A* = A_s still pulls the neighbours to A_s
        assert torch.isfinite(lat.w).all() and torch.isfinite(lat.A).all()


@pytest.mark.parametrize("shape", SHAPES)
def test_ensemble_with_per_member_parameters_equals_literal_loop(shape):
    E = 4
    lat = random_lattice(shape, ensemble=E, seed=3)
    grid = row_major_grid(shape)
    g = torch.Generator().manual_seed(4)
    eps = torch.tensor([0.9, 0.5, 0.0, 1.0], dtype=F64)
    eps_out = torch.tensor([1.0, 0.7, 0.5, 0.0], dtype=F64)
    sigma = torch.tensor([2.0, 0.0, 0.7, 1.0], dtype=F64)
    sigma_out = torch.tensor([0.0, 1.5, 3.0, 0.4], dtype=F64)
    for _ in range(3):
        theta, u, tau, v = (torch.randn(E, 3, generator=g, dtype=F64) for _ in range(4))
        v[1] = 0.0  # member 1 is always skipped
        refs = [
            literal_update(
                lat.w[k].numpy(), lat.A[k].numpy(), grid, theta[k].numpy(), tau[k].numpy(),
                v[k].numpy(), float(eps[k]), float(eps_out[k]), float(sigma[k]),
                float(sigma_out[k]),
            )
            for k in range(E)
        ]  # fmt: skip
        skipped = lat.update_(theta, u, tau, v, eps=eps, eps_out=eps_out, sigma=sigma, sigma_out=sigma_out)
        assert skipped.tolist() == [ref[2] for ref in refs] == [False, True, False, False]
        for k, (w_ref, A_ref, _) in enumerate(refs):
            np.testing.assert_allclose(lat.w[k].numpy(), w_ref, rtol=0, atol=1e-12)
            np.testing.assert_allclose(lat.A[k].numpy(), A_ref, rtol=0, atol=1e-12)


def test_broadcast_leading_one_and_1d_inputs():
    lat = random_lattice((3, 4), ensemble=3, seed=5)
    grid = row_major_grid((3, 4))
    theta = torch.tensor([0.1, -0.2, 0.3], dtype=F64)
    tau = torch.tensor([[0.5, 0.1, -0.4]], dtype=F64)  # (1, 3): the same for every member
    v = torch.tensor([[0.2, 0.3, 0.1], [0.0, 0.0, 0.0], [1.0, -1.0, 0.5]], dtype=F64)
    refs = [
        literal_update(
            lat.w[k].numpy(), lat.A[k].numpy(), grid, theta.numpy(), tau[0].numpy(),
            v[k].numpy(), 0.5, 0.8, 1.0, 1.2,
        )
        for k in range(3)
    ]  # fmt: skip
    skipped = lat.update_(theta, theta, tau, v, eps=0.5, eps_out=0.8, sigma=1.0, sigma_out=1.2)
    assert skipped.tolist() == [False, True, False]
    for k, (w_ref, A_ref, _) in enumerate(refs):
        np.testing.assert_allclose(lat.w[k].numpy(), w_ref, rtol=0, atol=1e-12)
        np.testing.assert_allclose(lat.A[k].numpy(), A_ref, rtol=0, atol=1e-12)


def test_large_lattice_without_distance_table_equals_literal_loop():
    shape = (50, 50)  # 2500 sites: the squared distances are computed on the fly
    lat = random_lattice(shape, seed=6)
    assert lat.grid_dist2 is None
    theta, u, tau, v = torch.randn(4, 3, generator=torch.Generator().manual_seed(7), dtype=F64)
    w_ref, A_ref, _ = literal_update(
        lat.w[0].numpy(), lat.A[0].numpy(), row_major_grid(shape), theta.numpy(), tau.numpy(),
        v.numpy(), 0.6, 0.9, 4.0, 2.5,
    )  # fmt: skip
    lat.update_(theta, u, tau, v, eps=0.6, eps_out=0.9, sigma=4.0, sigma_out=2.5)
    np.testing.assert_allclose(lat.w[0].numpy(), w_ref, rtol=0, atol=1e-12)
    np.testing.assert_allclose(lat.A[0].numpy(), A_ref, rtol=0, atol=1e-12)


def test_sigma_zero_moves_only_the_winner():
    lat = random_lattice((5, 6), ensemble=2, seed=8)
    w0, A0 = lat.w.clone(), lat.A.clone()
    theta = lat.w[:, 13] + 1e-3  # member k's winner is site 13
    u, tau, v = torch.randn(3, 2, 3, generator=torch.Generator().manual_seed(9), dtype=F64)
    lat.update_(theta, u, tau, v, eps=1.0, eps_out=1.0, sigma=0.0, sigma_out=0.0)
    moved_w = (lat.w != w0).any(-1)
    moved_A = (lat.A != A0).flatten(2).any(-1)
    expected = torch.zeros(2, 30, dtype=torch.bool)
    expected[:, 13] = True
    assert torch.equal(moved_w, expected) and torch.equal(moved_A, expected)
    assert torch.allclose(lat.w[:, 13], theta, rtol=0, atol=1e-15)  # ε h_ss = 1


# ------------------------------------------ an ensemble equals its members


def drive(lat, gens, tables, steps, tensor_params):
    """A plain training loop: θ, u from each member's generator, τ = lat(θ, u),
    v = a fixed linear map of τ (zero every 37th trial, to exercise the skip rule)."""
    mix = torch.tensor([[0.6, 0.1, -0.2], [0.05, 0.8, 0.1], [0.2, -0.1, 0.5]], dtype=F64)
    skipped = torch.zeros(lat.ensemble, dtype=torch.long)
    for t in range(steps):
        theta = torch.stack([torch.rand(3, generator=g, dtype=F64) * 2 - 1 for g in gens])
        u = torch.stack([torch.rand(3, generator=g, dtype=F64) - 0.5 for g in gens])
        tau = lat(theta, u)  # (E, 3)
        v = (mix * tau[:, None, :]).sum(-1) * (t % 37 != 0)
        params = {
            name: (table[t] if tensor_params else float(table[t])) for name, table in tables.items()
        }  # (E,) tensors or python floats
        skipped += lat.update_(theta, u, tau, v, **params)
    return skipped


@pytest.mark.parametrize("shape", [(15, 24), (7,), (3, 4, 5)])
def test_ensemble_equals_single_runs_bitwise(shape):
    E, steps, t_max = 4, 300, 300
    schedules = {
        "eps": ExponentialSchedule(0.8, 0.02, t_max),
        "eps_out": ExponentialSchedule(1.0, 0.5, t_max),
        "sigma": ExponentialSchedule(torch.tensor([3.0, 2.0, 1.0, 3.0]), 0.2, t_max),
        "sigma_out": ExponentialSchedule(torch.tensor([3.0, 0.0, 0.5, 2.0]), torch.tensor([0.2, 0.0, 0.2, 0.2]), t_max),
    }
    tables = {name: s.table() for name, s in schedules.items()}
    for name in ("eps", "eps_out"):
        tables[name] = tables[name][:, None].expand(t_max, E)  # (t_max, E)
    arm, table = FakeArm(), FakeTable()

    ensemble = make_lattice(shape, ensemble=E)
    ensemble.initialize_(arm, table, generator=[torch.Generator().manual_seed(10 + k) for k in range(E)])
    w_init, A_init = ensemble.w.clone(), ensemble.A.clone()
    gens = [torch.Generator().manual_seed(100 + k) for k in range(E)]
    skipped = drive(ensemble, gens, tables, steps, tensor_params=True)

    for k in range(E):
        single = make_lattice(shape, ensemble=1)
        single.initialize_(arm, table, generator=torch.Generator().manual_seed(10 + k))
        assert torch.equal(single.w[0], w_init[k]) and torch.equal(single.A[0], A_init[k])
        member_tables = {name: tab[:, k : k + 1] for name, tab in tables.items()}
        # Even members get (1,) tensors, odd members python floats: both paths agree.
        single_skipped = drive(
            single, [torch.Generator().manual_seed(100 + k)], member_tables, steps, tensor_params=k % 2 == 0
        )
        assert torch.equal(single.w[0], ensemble.w[k])
        assert torch.equal(single.A[0], ensemble.A[k])
        assert int(single_skipped[0]) == int(skipped[k]) == len(range(0, steps, 37))
    assert not torch.equal(ensemble.A[0], ensemble.A[1])  # the members did differ


# ------------------------------------------------------------ (13.8)


def test_initialize_matches_equation_13_8():
    lat = make_lattice((3, 5), ensemble=1)
    arm, table = FakeArm(), FakeTable()
    out = lat.initialize_(arm, table, alpha=0.25, generator=torch.Generator().manual_seed(11))
    assert out is lat
    g = torch.Generator().manual_seed(11)
    points = table.sample(15, generator=g)  # the points first, then η
    eta = torch.rand(15, 3, 3, generator=g, dtype=F64) * 2 - 1
    w = arm.inverse_kinematics(points)
    A_exact = arm.impulse_matrix(w)
    norms = torch.linalg.matrix_norm(A_exact)  # ‖A‖_F
    for r in range(15):
        assert torch.equal(lat.w[0, r], w[r])
        for i, j in itertools.product(range(3), range(3)):
            expected = A_exact[r, i, j] + 0.25 * norms[r] * eta[r, i, j]
            assert abs(float(lat.A[0, r, i, j] - expected)) <= 1e-14
    deviation = (lat.A[0] - A_exact).abs() / norms[:, None, None]
    assert float(deviation.max()) <= 0.25 and float(deviation.max()) > 0.2


def test_initialize_generators():
    arm, table = FakeArm(), FakeTable()
    shared = make_lattice((4,), ensemble=3).initialize_(arm, table, generator=torch.Generator().manual_seed(12))
    g = torch.Generator().manual_seed(12)
    for k in range(3):  # one generator: the members draw from it in turn
        single = make_lattice((4,), ensemble=1).initialize_(arm, table, generator=g)
        assert torch.equal(single.w[0], shared.w[k]) and torch.equal(single.A[0], shared.A[k])
    assert not torch.equal(shared.w[0], shared.w[1])
    alpha0 = make_lattice((4,), ensemble=2).initialize_(arm, table, alpha=0.0)
    assert torch.equal(alpha0.A, arm.impulse_matrix(alpha0.w))
    per_member = make_lattice((4,), ensemble=2).initialize_(
        arm, table, alpha=torch.tensor([0.0, 2.0]), generator=torch.Generator().manual_seed(1)
    )
    assert torch.equal(per_member.A[0], arm.impulse_matrix(per_member.w[0]))
    assert not torch.allclose(per_member.A[1], arm.impulse_matrix(per_member.w[1]))


# --------------------------------------------------- forward, winner, grads


def test_forward_and_gradient_after_update():
    lat = random_lattice((4, 6), ensemble=2, seed=13)
    g = torch.Generator().manual_seed(14)
    for _ in range(5):
        theta, u, tau, v = torch.randn(4, 2, 3, generator=g, dtype=F64)
        theta.requires_grad_(True)  # must not leak into the buffers
        lat.update_(theta, u, tau, v, eps=0.5, eps_out=0.5, sigma=1.0, sigma_out=1.0)
    assert not any(b.requires_grad for b in lat.buffers())
    assert lat.w.grad_fn is None and lat.A.grad_fn is None
    theta = torch.randn(2, 3, generator=g, dtype=F64)
    u = torch.randn(2, 3, generator=g, dtype=F64, requires_grad=True)
    tau = lat(theta, u)
    assert tau.shape == (2, 3) and tau.grad_fn is not None
    weight = torch.randn(2, 3, generator=g, dtype=F64)
    tau.backward(weight)
    s = lat.winner(theta)
    A_s = torch.stack([lat.A[k, s[k]] for k in range(2)])
    assert torch.allclose(u.grad, (A_s.mT @ weight[..., None])[..., 0], rtol=0, atol=1e-14)
    assert torch.allclose(tau, (A_s @ u[..., None])[..., 0], rtol=0, atol=1e-14)
    assert not any(b.requires_grad for b in lat.buffers())


def test_forward_batches_broadcast_like_a_loop():
    """Batch-first inputs (..., E, features): the batch shapes of θ and u broadcast, a member
    axis of 1 serves every member."""
    lat = random_lattice((3, 3), ensemble=2, seed=15)
    g = torch.Generator().manual_seed(16)
    theta = torch.randn(5, 2, 3, generator=g, dtype=F64)  # (B, E, 3)
    u = torch.randn(4, 5, 1, 3, generator=g, dtype=F64)  # extra batch dim, member axis of 1
    tau = lat(theta, u)
    assert tau.shape == (4, 5, 2, 3)
    s = lat.winner(theta)
    assert s.shape == (5, 2)
    for k, i, j in itertools.product(range(2), range(4), range(5)):
        dist = [float(torch.linalg.vector_norm(lat.w[k, r] - theta[j, k])) for r in range(9)]
        assert int(s[j, k]) == dist.index(min(dist))
        expected = lat.A[k, s[j, k]] @ u[i, j, 0]
        assert torch.allclose(tau[i, j, k], expected, rtol=0, atol=1e-14)
    point = torch.tensor([0.2, 0.1, -0.3], dtype=F64)  # 1-D: the same for every member
    assert lat(point, point).shape == (2, 3)
    assert torch.equal(lat.winner(point), lat.winner(point.expand(2, 3)))


@pytest.mark.parametrize("shape", SHAPES)
def test_grid_winner_and_neighbourhood_in_every_dimension(shape):
    lat = make_lattice(shape, ensemble=2)
    R = math.prod(shape)
    assert lat.grid.dtype == torch.int64 and lat.grid.shape == (R, len(shape))
    assert lat.grid.tolist() == row_major_grid(shape)
    brute = [
        [sum((a - b) ** 2 for a, b in zip(p, q, strict=True)) for q in lat.grid.tolist()] for p in lat.grid.tolist()
    ]
    assert lat.grid_dist2.tolist() == brute
    # w_r = the site's own coordinates: the winner of a grid point is that site.
    lat.w.zero_()
    lat.w[:, :, : len(shape)] = lat.grid.to(F64)
    site = R - 2
    assert lat.winner(lat.w[:, site] + 0.1).tolist() == [site, site]
    # Ties go to the lowest index.
    lat.w[1, 0] = lat.w[1, site]
    assert lat.winner(lat.w[:, site]).tolist() == [site, 0]
    # One update with σ = 1 from site 0 moves w_r by ε exp(−‖r‖² / 2) of the way.
    lat.w.zero_()
    theta = torch.tensor([1.0, 0.0, 0.0], dtype=F64)
    lat.update_(theta, theta, theta, theta, eps=0.5, eps_out=0.0, sigma=1.0, sigma_out=0.0)
    d2 = torch.tensor([sum(c * c for c in r) for r in row_major_grid(shape)], dtype=F64)
    assert torch.allclose(lat.w[:, :, 0], 0.5 * torch.exp(-d2 / 2).expand(2, R), rtol=0, atol=1e-15)


def test_float32_inputs_are_cast():
    lat64 = random_lattice((3, 4), seed=17)
    lat32in = random_lattice((3, 4), seed=17)
    theta, u, tau, v = torch.randn(4, 1, 3, generator=torch.Generator().manual_seed(18))
    kw = dict(eps=0.5, eps_out=0.5, sigma=1.0, sigma_out=1.0)
    lat64.update_(theta.double(), u.double(), tau.double(), v.double(), **kw)
    lat32in.update_(theta, u, tau, v, **kw)
    assert torch.equal(lat64.w, lat32in.w) and torch.equal(lat64.A, lat32in.A)
    assert lat32in(theta, u).dtype == F64


# ------------------------------------------------------------- bad inputs


def _trial(E=2):
    g = torch.Generator().manual_seed(19)
    return dict(
        theta=torch.randn(E, 3, generator=g, dtype=F64),
        u=torch.randn(E, 3, generator=g, dtype=F64),
        tau=torch.randn(E, 3, generator=g, dtype=F64),
        v=torch.randn(E, 3, generator=g, dtype=F64),
        eps=0.5,
        eps_out=0.5,
        sigma=1.0,
        sigma_out=1.0,
    )


def _with(name, value):
    def make():
        kw = _trial()
        kw[name] = value(kw[name]) if callable(value) else value
        return kw

    return make


def _nan_at(x):
    x = x.clone()
    x[1, 2] = float("nan")
    return x


def _inf_at(x):
    x = x.clone()
    x[0, 0] = float("inf")
    return x


BAD_UPDATES = [
    ("theta", lambda x: x[:, :2], ValueError, r"theta must have shape \(E, 3\) = \(2, 3\).*got shape \(2, 2\)"),
    ("tau", lambda x: torch.randn(2, 4, dtype=F64), ValueError, r"tau must have shape .*meaning 4 components"),
    ("v", lambda x: x[None], ValueError, r"v must have shape .*got shape \(1, 2, 3\)"),
    ("theta", lambda x: torch.randn(3, 3, dtype=F64), ValueError, r"theta must have shape .*for 3 members"),
    ("u", lambda x: torch.randn(5, 3, dtype=F64), ValueError, r"u must have shape \(E, 3\) = \(2, 3\)"),
    ("theta", _nan_at, ValueError, r"theta must be finite; got 1 non-finite"),
    ("u", _inf_at, ValueError, r"u must be finite"),
    ("tau", _nan_at, ValueError, r"tau must be finite"),
    ("v", _inf_at, ValueError, r"v must be finite"),
    ("theta", lambda x: x.long(), TypeError, r"theta must be a floating tensor .*got dtype torch.int64"),
    ("v", lambda x: x.tolist(), TypeError, r"v must be a torch.Tensor; got list"),
    ("eps", -0.1, ValueError, r"eps must be a finite number in \[0, 1\]; got -0.1"),
    ("eps", 1.5, ValueError, r"eps must be a finite number in \[0, 1\]; got 1.5"),
    ("eps_out", -1.0, ValueError, r"eps_out must be a finite number in \[0, inf\)"),
    ("sigma", -2.0, ValueError, r"sigma must be a finite number in \[0, inf\); got -2.0"),
    ("sigma_out", float("nan"), ValueError, r"sigma_out must be a finite number in \[0, inf\)"),
    ("sigma", float("inf"), ValueError, r"sigma must be a finite number"),
    ("eps", torch.tensor([0.5, -0.5], dtype=F64), ValueError, r"eps must be finite and in \[0, 1\]; got \[0.5, -0.5"),
    ("eps", torch.tensor([0.5, 2.0], dtype=F64), ValueError, r"eps must be finite and in \[0, 1\]"),
    ("sigma_out", torch.tensor([1.0, float("nan")], dtype=F64), ValueError, r"sigma_out must be finite"),
    ("sigma", torch.tensor([1.0, 2.0, 3.0], dtype=F64), ValueError, r"sigma must be .*shape \(2,\).*got shape \(3,\)"),
    ("eps_out", torch.tensor([1, 2]), TypeError, r"eps_out must be a floating tensor"),
    ("eps", "0.5", TypeError, r"eps must be a python number or a tensor"),
]  # fmt: skip


@pytest.mark.parametrize("name,value,error,match", BAD_UPDATES)
def test_bad_update_inputs_are_refused_before_any_write(name, value, error, match):
    lat = random_lattice((3, 4), ensemble=2, seed=20)
    w0, A0 = lat.w.clone(), lat.A.clone()
    kw = _with(name, value)()
    with pytest.raises(error, match=match):
        lat.update_(**kw)
    assert torch.equal(lat.w, w0) and torch.equal(lat.A, A0)


def test_validate_false_skips_only_the_value_checks():
    lat = random_lattice((3, 4), ensemble=2, seed=21)
    kw = _trial()
    kw["eps"] = torch.tensor([0.5, 0.25], dtype=F64)
    twin = random_lattice((3, 4), ensemble=2, seed=21)
    lat.update_(**kw, validate=False)
    twin.update_(**kw)
    assert torch.equal(lat.w, twin.w) and torch.equal(lat.A, twin.A)
    w0 = lat.w.clone()
    with pytest.raises(ValueError, match=r"theta must have shape"):
        lat.update_(**{**kw, "theta": kw["theta"][:, :2]}, validate=False)
    with pytest.raises(ValueError, match=r"eps must be a finite number"):
        lat.update_(**{**kw, "eps": -1.0}, validate=False)
    assert torch.equal(lat.w, w0)


@pytest.mark.parametrize(
    "kwargs,error,match",
    [
        (dict(shape=(0, 3)), ValueError, r"shape must be 1 to 3 positive ints .*got \(0, 3\)"),
        (dict(shape=(2, 3, 4, 5)), ValueError, r"shape must be 1 to 3 positive ints"),
        (dict(shape=()), ValueError, r"shape must be 1 to 3 positive ints"),
        (dict(shape=(2.5, 3)), ValueError, r"shape must be 1 to 3 positive ints"),
        (dict(shape=(-4,)), ValueError, r"shape must be 1 to 3 positive ints"),
        (dict(ensemble=0), ValueError, r"ensemble must be None \(a single lattice\) or a positive int; got 0"),
        (dict(in_features=-3), ValueError, r"in_features must be a positive int"),
        (dict(dtype=torch.int32), TypeError, r"dtype must be a floating torch.dtype"),
    ],
)
def test_bad_constructor_arguments(kwargs, error, match):
    with pytest.raises(error, match=match):
        make_lattice(**kwargs)


class TwoJointArm(FakeArm):
    n_joints = 2


class WrongMatrixArm(FakeArm):
    def impulse_matrix(self, theta):
        return super().impulse_matrix(theta)[..., :2]


class UnreachableArm(FakeArm):
    def inverse_kinematics(self, points):
        return torch.full_like(points, float("nan"))


@pytest.mark.parametrize(
    "arm,kwargs,error,match",
    [
        (TwoJointArm(), {}, ValueError, r"arm does not fit this lattice: arm.n_joints = 2"),
        (WrongMatrixArm(), {}, ValueError, r"impulse_matrix returned shape \(12, 3, 2\).*expected \(12, 3, 3\)"),
        (UnreachableArm(), {}, ValueError, r"initial state of member 0 is not finite"),
        (FakeArm(), dict(alpha=-1.0), ValueError, r"alpha must be a finite number >= 0; got -1.0"),
        (FakeArm(), dict(generator=[torch.Generator()]), ValueError, r"sequence of 2 torch.Generators .*of 1"),
        (FakeArm(), dict(generator=7), TypeError, r"generator must be None, a torch.Generator"),
    ],
)  # fmt: skip
def test_bad_initialize_arguments_leave_the_state(arm, kwargs, error, match):
    lat = random_lattice((3, 4), ensemble=2, seed=22)
    w0, A0 = lat.w.clone(), lat.A.clone()
    with pytest.raises(error, match=match):
        lat.initialize_(arm, FakeTable(), **kwargs)
    assert torch.equal(lat.w, w0) and torch.equal(lat.A, A0)


def test_bad_forward_inputs():
    lat = random_lattice((3, 4), ensemble=2, seed=23)
    u = torch.zeros(2, 3, dtype=F64)
    with pytest.raises(ValueError, match=r"theta must have shape \(\.\.\., 2, 3\) or \(3,\).*meaning 4 components"):
        lat(torch.zeros(2, 4, dtype=F64), u)
    with pytest.raises(ValueError, match=r"u must have shape \(\.\.\., 2, 3\): a member axis of size 2"):
        lat(torch.zeros(2, 3, dtype=F64), torch.zeros(3, 3, dtype=F64))
    with pytest.raises(TypeError, match=r"theta must be a floating tensor"):
        lat.winner(torch.zeros(2, 3, dtype=torch.int64))


# ------------------------------------------------------------ module state


def test_state_dict_round_trip_and_shape_mismatch():
    lat = random_lattice((3, 5), ensemble=2, seed=24)
    lat.g.normal_(generator=torch.Generator().manual_seed(3))
    state = lat.state_dict()
    assert set(state) == {"w", "A", "g", "grid"}
    other = make_lattice((3, 5), ensemble=2)
    other.load_state_dict(state)
    assert torch.equal(other.w, lat.w) and torch.equal(other.A, lat.A) and torch.equal(other.g, lat.g)
    with pytest.raises(RuntimeError, match=r'Missing key\(s\) in state_dict: "g"'):
        other.load_state_dict({k: v for k, v in state.items() if k != "g"})
    theta = torch.randn(2, 3, dtype=F64)
    assert torch.equal(other(theta, theta), lat(theta, theta))
    with pytest.raises(RuntimeError, match=r"lattice grid mismatch"):
        make_lattice((5, 3), ensemble=2).load_state_dict(state)
    with pytest.raises(RuntimeError, match=r"size mismatch for w"):
        make_lattice((3, 5), ensemble=3).load_state_dict(state)


def test_to_float32_moves_every_buffer_and_repr():
    lat = random_lattice((15, 24), ensemble=3, seed=25)
    lat32 = lat.to(torch.float32)
    assert lat32.w.dtype == lat32.A.dtype == lat32.grid_dist2.dtype == torch.float32
    assert lat32.grid.dtype == torch.int64
    assert lat32.dtype == torch.float32
    theta = torch.randn(3, 3)
    skipped = lat32.update_(theta, theta, theta, theta, eps=0.5, eps_out=1.0, sigma=0.0, sigma_out=0.0)
    assert skipped.tolist() == [False] * 3
    assert torch.isfinite(lat32.w).all() and torch.isfinite(lat32.A).all()
    text = repr(lat32)
    for part in ("shape=(15, 24)", "in_features=3", "out_features=3", "velocity_features=3", "ensemble=3"):
        assert part in text
    assert not any(b.requires_grad for b in lat32.buffers())


# ------------------------------------------------- a single lattice: no member axis


def test_a_single_lattice_has_no_member_axis_and_equals_a_one_member_ensemble():
    arm, table = FakeArm(), FakeTable()
    one = make_lattice((4, 5)).initialize_(arm, table, generator=torch.Generator().manual_seed(3))
    ens = make_lattice((4, 5), ensemble=1).initialize_(arm, table, generator=[torch.Generator().manual_seed(3)])
    assert one.ensemble is None and one.w.shape == (20, 3) and one.A.shape == (20, 3, 3)
    assert torch.equal(one.w, ens.w[0]) and torch.equal(one.A, ens.A[0])
    g = torch.Generator().manual_seed(4)
    for _ in range(50):
        theta, u = torch.randn(3, generator=g, dtype=F64) * 0.3, torch.randn(3, generator=g, dtype=F64)
        tau = one(theta, u)  # (3,)
        assert tau.shape == (3,) and torch.equal(tau, ens(theta[None], u[None])[0])
        v = tau * 0.7
        skipped = one.update_(theta, u, tau, v, eps=0.5, eps_out=0.8, sigma=1.0, sigma_out=1.5)
        assert skipped.shape == () and not bool(skipped)
        ens.update_(theta[None], u[None], tau[None], v[None], eps=0.5, eps_out=0.8, sigma=1.0, sigma_out=1.5)
    assert torch.equal(one.w, ens.w[0]) and torch.equal(one.A, ens.A[0])


def test_a_single_lattice_takes_plain_batches():
    """(B, 3) is a batch of B points for a single lattice, whatever B is."""
    lat = random_lattice((3, 4), ensemble=None, seed=5)
    ens = random_lattice((3, 4), ensemble=1, seed=5)
    theta = torch.randn(7, 2, 3, dtype=F64)
    u = torch.randn(7, 2, 3, dtype=F64)
    assert lat.winner(theta).shape == (7, 2)
    assert torch.equal(lat.winner(theta), ens.winner(theta[:, :, None, :])[..., 0])  # batch-first, member axis 1
    tau = lat(theta, u)
    assert tau.shape == (7, 2, 3)
    s = lat.winner(theta)
    torch.testing.assert_close(tau, (lat.A[s] @ u[..., None])[..., 0], rtol=0, atol=1e-15)
    N = 30
    th_n, u_n = torch.randn(N, 3, dtype=F64) * 0.3, torch.randn(N, 3, dtype=F64)
    P = torch.eye(3, dtype=F64).expand(N, 3, 3) * 0.9
    v, skipped = lat.learn_(th_n, u_n, P, eps=0.3, eps_out=0.5, sigma=1.0, sigma_out=1.0)
    assert v.shape == (N, 3) and skipped.shape == (N,)


def test_an_ensemble_reads_the_member_axis_just_before_the_features():
    """For an ensemble the member axis is explicit: (B, E, 3) is B points for each member,
    (E, 3) one trial per member, and a batch without a member axis is refused."""
    E = 3
    lat = random_lattice((3, 4), ensemble=E, seed=6)
    theta = torch.randn(5, E, 3, dtype=F64)
    s = lat.winner(theta)
    assert s.shape == (5, E)
    for k in range(E):
        single = make_lattice((3, 4))
        single.w.copy_(lat.w[k])
        single.A.copy_(lat.A[k])
        assert torch.equal(s[:, k], single.winner(theta[:, k]))
    assert lat(theta, theta).shape == (5, E, 3)
    assert lat(theta[:, :1], theta).shape == (5, E, 3)  # a member axis of 1 broadcasts
    with pytest.raises(ValueError, match=r"theta must have shape \(\.\.\., 3, 3\): a member axis of size 3"):
        lat.winner(torch.randn(5, 3, dtype=F64)[:, None, :].expand(5, 2, 3))


@pytest.mark.parametrize("ensemble", [None, 2])
def test_nan_configurations_are_refused_not_sent_to_site_0(ensemble):
    lat = random_lattice((3, 4), ensemble=ensemble, seed=8)
    w0, A0 = lat.w.clone(), lat.A.clone()
    bad = torch.tensor([0.1, float("nan"), 0.2], dtype=F64)
    u = torch.ones(3, dtype=F64)
    batch = bad.expand(5, 3) if ensemble is None else bad.expand(5, ensemble, 3)
    for call in (lambda: lat.winner(bad), lambda: lat(bad, u), lambda: lat(batch, u), lambda: lat.winner(batch)):
        with pytest.raises(ValueError, match="theta must be finite"):
            call()
    with pytest.raises(ValueError, match="theta must be finite"):
        lat.update_(bad, u, u, u, eps=0.5, eps_out=0.5, sigma=1.0, sigma_out=1.0)
    assert torch.equal(lat.w, w0) and torch.equal(lat.A, A0)


# ------------------------------------------------- a given winner, one member


@pytest.mark.parametrize("ensemble", [None, 3])
def test_a_given_winner_gives_what_the_search_gives(ensemble):
    """forward, hold_torque, update_ and update_gravity_ take the winner that winner() returns
    and give the same bits as when they search; a site the search would not pick is used as given."""
    lat = random_lattice((4, 5), ensemble=ensemble, seed=30)
    lat.g.normal_(generator=torch.Generator().manual_seed(31))
    twin = random_lattice((4, 5), ensemble=ensemble, seed=30)
    twin.g.copy_(lat.g)
    lead = () if ensemble is None else (ensemble,)
    g = torch.Generator().manual_seed(32)
    batch = torch.randn(6, *lead, 3, generator=g, dtype=F64)
    s = lat.winner(batch)
    assert torch.equal(lat(batch, batch, winner=s), lat(batch, batch))
    assert torch.equal(lat.hold_torque(batch, winner=s), lat.hold_torque(batch))
    other = (s + 1) % lat.n_sites  # not the winners
    tau = lat(batch, batch, winner=other)
    for b, k in itertools.product(range(6), range(ensemble or 1)):
        at = (b, k) if ensemble else (b,)
        A_k = lat.A[k] if ensemble else lat.A
        torch.testing.assert_close(tau[at], A_k[int(other[at])] @ batch[at], rtol=0, atol=1e-15)
    par = dict(eps=0.5, eps_out=0.7, sigma=1.0, sigma_out=1.2)
    for _ in range(3):
        theta, u, tau, v = torch.randn(4, *lead, 3, generator=g, dtype=F64)
        s = lat.winner(theta)
        assert torch.equal(lat.update_(theta, u, tau, v, **par, winner=s), twin.update_(theta, u, tau, v, **par))
        lat.update_gravity_(theta, v, hold_time=0.1, eps_out=0.5, sigma_out=1.0, winner=lat.winner(theta))
        twin.update_gravity_(theta, v, hold_time=0.1, eps_out=0.5, sigma_out=1.0)
    for name in ("w", "A", "g"):
        assert torch.equal(getattr(lat, name), getattr(twin, name)), name
    with pytest.raises(ValueError, match=r"winner must be int64 sites of shape"):
        lat(batch, batch, winner=s)  # the winners of one trial, not of the batch
    with pytest.raises(ValueError, match=r"winner must hold sites in \[0, 20\)"):
        lat.hold_torque(batch, winner=torch.full_like(lat.winner(batch), 20))


def test_member_is_a_single_lattice_holding_a_copy():
    lat = random_lattice((3, 4), ensemble=3, seed=33)
    lat.g.normal_(generator=torch.Generator().manual_seed(34))
    one = lat.member(1)
    assert one.ensemble is None and one.compiled is lat.compiled and one.shape == lat.shape
    assert torch.equal(one.w, lat.w[1]) and torch.equal(one.A, lat.A[1]) and torch.equal(one.g, lat.g[1])
    theta = torch.randn(5, 3, dtype=F64)
    assert torch.equal(one(theta, theta), lat(theta[:, None, :], theta[:, None, :])[:, 1])
    one.w.zero_()  # a copy: the ensemble keeps its member
    assert lat.w[1].abs().sum() > 0
    for k in (3, -1, 1.0):
        with pytest.raises(IndexError, match=r"member must be an int in \[0, 3\)"):
            lat.member(k)
