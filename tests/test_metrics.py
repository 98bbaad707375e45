"""Velocity and site errors (docs/science.md §4) against answers known by hand."""

import math

import pytest
import torch
from arms import FakeArm

import torch_ballistic as tb
from torch_ballistic.arm import Arm, Table
from torch_ballistic.lattice import ExtendedKohonenMap
from torch_ballistic.metrics import (
    fibonacci_sphere,
    map_points,
    map_quality,
    quantization_error,
    site_errors,
    topographic_error,
    velocity_error,
)

F64 = torch.float64


def lattice_with(factors, shape=(3, 4), seed=0):
    """Member k: random w_r, A_r = A(w_r) @ factors[k]."""
    E = len(factors)
    lat = ExtendedKohonenMap(shape, ensemble=E)
    g = torch.Generator().manual_seed(seed)
    lat.w.copy_(torch.rand(lat.w.shape, generator=g, dtype=F64) * 2 - 1)
    exact = FakeArm().impulse_matrix(lat.w)
    lat.A.copy_(exact @ torch.stack(factors)[:, None])
    return lat


def test_fibonacci_sphere():
    for n in (1, 2, 64, 128, 129):
        u = fibonacci_sphere(n)
        assert u.shape == (n, 3) and u.dtype == F64
        assert torch.allclose(torch.linalg.vector_norm(u, dim=-1), torch.ones(n, dtype=F64), atol=1e-15)
    u = fibonacci_sphere(128)
    assert float(torch.linalg.vector_norm(u.mean(0))) < 0.01  # no preferred direction
    assert torch.allclose(torch.diff(u[:, 2]), torch.full((127,), -2 / 128, dtype=F64), atol=1e-15)
    nearest = torch.cdist(u, u).fill_diagonal_(math.inf).min(-1).values
    assert float(nearest.min()) > 0.5 * float(nearest.max())  # evenly spread
    assert fibonacci_sphere(8, dtype=torch.float32).dtype == torch.float32
    with pytest.raises(ValueError, match=r"n must be a positive int .*got 0"):
        fibonacci_sphere(0)


def test_exact_matrices_have_zero_error():
    eye = torch.eye(3, dtype=F64)
    lat = lattice_with([eye, eye])
    assert velocity_error(lat, FakeArm()).shape == (2,)
    assert float(velocity_error(lat, FakeArm()).abs().max()) < 1e-13
    assert site_errors(lat, FakeArm()).shape == (2, 12)
    assert float(site_errors(lat, FakeArm()).max()) < 1e-13


def test_known_velocity_errors_per_member():
    eye = torch.eye(3, dtype=F64)
    stretch_z = torch.diag(torch.tensor([1.0, 1.0, 2.0], dtype=F64))
    lat = lattice_with([eye, 2 * eye, 3 * eye, stretch_z])
    # A_r = c A(w_r) → v = c u, ‖v − u‖ = |c − 1|; A_r = A(w_r) diag(1, 1, 2) → ‖v − u‖ =
    # |u_z|, whose mean over the Fibonacci set (z_i = ±(2k + 1)/n) is exactly 1/2.
    errors = velocity_error(lat, FakeArm(), n_directions=128)
    assert torch.allclose(errors, torch.tensor([0.0, 1.0, 2.0, 0.5], dtype=F64), rtol=0, atol=1e-12)
    assert abs(float(velocity_error(lat, FakeArm(), n_directions=64)[3]) - 0.5) < 1e-12


def test_velocity_error_equals_a_literal_loop_over_sites_and_directions():
    lat = ExtendedKohonenMap((2, 3), ensemble=2)
    g = torch.Generator().manual_seed(1)
    lat.w.copy_(torch.rand(lat.w.shape, generator=g, dtype=F64) * 2 - 1)
    lat.A.copy_(FakeArm().impulse_matrix(lat.w) + 0.3 * torch.randn(lat.A.shape, generator=g, dtype=F64))
    arm, n = FakeArm(), 16
    directions = fibonacci_sphere(n)
    for k in range(2):
        total = 0.0
        for r in range(6):
            for u in directions:
                v = arm.pulse_response(lat.w[k, r], lat.A[k, r] @ u)  # one pulse at a time
                total += float(torch.linalg.vector_norm(v - u))
        assert abs(float(velocity_error(lat, arm, n_directions=n)[k]) - total / (6 * n)) < 1e-13


def test_site_errors_are_frobenius_distances():
    lat = lattice_with([torch.eye(3, dtype=F64)], shape=(5,))
    offsets = torch.tensor([0.0, 1.0, -2.0, 0.5, 3.0], dtype=F64)
    lat.A.add_(offsets[None, :, None, None] * torch.eye(3, dtype=F64))  # A_r = A(w_r) + c_r I
    expected = offsets.abs() * math.sqrt(3.0)
    assert torch.allclose(site_errors(lat, FakeArm())[0], expected, rtol=0, atol=1e-13)


def test_metrics_refuse_an_arm_that_does_not_fit():
    class TwoJoints(FakeArm):
        n_joints = 2

    lat = lattice_with([torch.eye(3, dtype=F64)])
    with pytest.raises(ValueError, match=r"velocity_error: the arm does not fit .*n_joints = 2"):
        velocity_error(lat, TwoJoints())
    with pytest.raises(ValueError, match=r"site_errors: the arm does not fit"):
        site_errors(lat, TwoJoints())
    with pytest.raises(TypeError, match=r"lattice must be an ExtendedKohonenMap"):
        site_errors(torch.zeros(3), FakeArm())
    with pytest.raises(ValueError, match=r"n_directions must be a positive int"):
        velocity_error(lat, FakeArm(), n_directions=0)


def test_metrics_with_the_real_arm():
    arm, table = Arm.default(), Table()
    lat = ExtendedKohonenMap((3, 4), ensemble=2)
    lat.initialize_(arm, table, alpha=0.0, generator=torch.Generator().manual_seed(2))
    assert float(site_errors(lat, arm).max()) < 1e-9
    assert float(velocity_error(lat, arm, n_directions=64).max()) < 1e-9
    tips = arm.forward_kinematics(lat.w)  # the sites sit above the table
    assert torch.allclose(tips[..., 2], torch.zeros(2, 12, dtype=tips.dtype), atol=1e-9)
    lat.initialize_(arm, table, alpha=0.25, generator=torch.Generator().manual_seed(2))
    errors = velocity_error(lat, arm, n_directions=64)
    assert bool((errors > 0.01).all()) and bool((errors < 5).all())
    # Against pulses executed one direction at a time.
    u = fibonacci_sphere(64, dtype=arm.dtype)
    v = arm.pulse_response(lat.w[0, :, None, :].expand(12, 64, 3), (lat.A[0, :, None] @ u[:, :, None])[..., 0])
    literal = torch.linalg.vector_norm(v - u, dim=-1).mean()
    assert abs(float(errors[0] - literal)) < 1e-12


# ------------------------------------------------------------------ map quality


def chain_lattice(positions):
    """A 1-D lattice whose sites sit at x = positions along the first joint axis."""
    lat = ExtendedKohonenMap((len(positions),))
    lat.w.zero_()
    lat.w[:, 0] = torch.tensor(positions, dtype=torch.float64)
    return lat


def points(xs):
    p = torch.zeros(len(xs), 3, dtype=torch.float64)
    p[:, 0] = torch.tensor(xs, dtype=torch.float64)
    return p


def test_map_quality_of_an_ordered_chain():
    lat = chain_lattice([0.0, 1.0, 2.0, 3.0])
    q, t = map_quality(lat, points([0.25, 1.5 - 0.1, 2.9, 3.5]))
    assert float(q) == pytest.approx((0.25 + 0.4 + 0.1 + 0.5) / 4, abs=1e-15)
    assert float(t) == 0.0  # best and second best are neighbours everywhere
    assert q.shape == () and t.shape == ()


def test_map_quality_of_a_folded_chain():
    """Sites 1 and 2 swapped (x = 0, 2, 1, 3): hand-counted, 3 of 4 points have their two
    best sites two lattice steps apart."""
    lat = chain_lattice([0.0, 2.0, 1.0, 3.0])
    th = points([0.4, 0.6, 1.4, 2.6])
    # best/second: 0.4 → r0/r2 (apart), 0.6 → r2/r0 (apart), 1.4 → r2/r1 (neighbours), 2.6 → r3/r1 (apart)
    assert float(topographic_error(lat, th)) == 0.75
    assert float(quantization_error(lat, th)) == pytest.approx(0.4, abs=1e-15)


def test_map_quality_of_a_2d_grid_and_an_ensemble():
    ens = ExtendedKohonenMap((3, 4), ensemble=2)
    coords = ens.grid.to(torch.float64)  # (12, 2) grid coordinates as positions: ordered
    ens.w.zero_()
    ens.w[:, :, :2] = coords * 0.1
    ens.w[1, [0, 11]] = ens.w[1, [11, 0]]  # member 1: two far corners swapped
    th = torch.zeros(12, 3, dtype=torch.float64)
    th[:, :2] = coords * 0.1 + 0.02  # near each site, towards the next along both axes
    q, t = map_quality(ens, th)
    assert q.shape == (2,) and float(t[0]) == 0.0 and float(t[1]) > 0.0
    assert float(q[0]) == pytest.approx(0.02 * 2**0.5, abs=1e-12)


def test_map_points_are_fixed_and_on_the_table():
    arm = tb.Arm.default(dtype=torch.float64)
    a, b = map_points(arm, tb.Table()), map_points(arm, tb.Table())
    assert a.shape == (4096, 3) and torch.equal(a, b)
    tips = arm.forward_kinematics(a)
    assert float(tips[:, 0].min()) >= -0.25 - 1e-9 and float(tips[:, 1].max()) <= 0.9 + 1e-9


def test_map_quality_checks_its_input():
    lat = chain_lattice([0.0, 1.0])
    with pytest.raises(ValueError, match=r"theta must have shape \(B, 3\)"):
        map_quality(lat, torch.zeros(4, 2, dtype=torch.float64))
    with pytest.raises(ValueError, match="theta must be finite"):
        map_quality(lat, torch.full((2, 3), float("nan"), dtype=torch.float64))


def test_map_quality_is_the_same_on_both_executions():
    ens = ExtendedKohonenMap((5, 6), ensemble=3)
    g = torch.Generator().manual_seed(7)
    ens.w.copy_(torch.rand(ens.w.shape, generator=g, dtype=torch.float64))
    th = torch.rand(500, 3, generator=g, dtype=torch.float64)
    q, t = map_quality(ens, th)
    ens.compiled = False
    q_ref, t_ref = map_quality(ens, th)
    torch.testing.assert_close(q, q_ref, rtol=0, atol=1e-14)
    assert torch.equal(t, t_ref) and float(t.min()) > 0  # a random map is folded
