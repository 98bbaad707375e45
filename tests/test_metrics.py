"""Velocity and site errors (docs/science.md §4) against answers known by hand."""

import math

import pytest
import torch
from arms import FakeArm

from torch_ballistic.arm import Arm, Table
from torch_ballistic.lattice import ExtendedKohonenMap
from torch_ballistic.metrics import fibonacci_sphere, site_errors, velocity_error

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
