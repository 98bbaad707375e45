"""x(t) = x_i (x_f / x_i)^(t / t_max), scalar and per member."""

import math

import pytest
import torch

from torch_ballistic.schedules import ExponentialSchedule


@pytest.mark.parametrize("initial,final", [(0.8, 0.02), (1.0, 0.5), (3.0, 0.2), (0.2, 3.0), (1.0, 1.0)])
def test_endpoints_and_formula(initial, final):
    t_max = 10_000
    x = ExponentialSchedule(initial, final, t_max)
    assert x(0) == initial
    assert math.isclose(x(t_max), final, rel_tol=1e-14)
    assert math.isclose(x(t_max - 1), final * (initial / final) ** (1 / t_max), rel_tol=1e-13)
    assert math.isclose(x(t_max // 2), math.sqrt(initial * final), rel_tol=1e-14)
    values = x.table()
    assert values.shape == (t_max,) and values.dtype == torch.float64
    steps = torch.diff(values)
    if initial > final:
        assert bool((steps < 0).all())  # strictly decreasing towards x_f
    elif initial < final:
        assert bool((steps > 0).all())
    else:
        assert bool((steps == 0).all())


def test_table_equals_calls_exactly():
    x = ExponentialSchedule(0.8, 0.02, 1000)
    table = x.table()
    assert all(float(table[t]) == x(t) for t in range(0, 1000, 7))
    assert torch.equal(x(torch.arange(0, 1000, 7)), table[::7])
    assert x.table(3).shape == (3,) and x.table(2000).shape == (2000,)
    assert math.isclose(float(x.table(1001)[1000]), 0.02, rel_tol=1e-14)
    assert x.table(dtype=torch.float32).dtype == torch.float32


def test_per_member_schedule_equals_scalar_schedules():
    initial = torch.tensor([0.5, 1.0, 2.0])
    x = ExponentialSchedule(initial, 0.2, 500)
    assert x.ensemble == 3
    table = x.table()
    assert table.shape == (500, 3) and table.dtype == torch.float64
    assert torch.equal(x(0), initial.double())
    for k, x_i in enumerate([0.5, 1.0, 2.0]):
        scalar = ExponentialSchedule(x_i, 0.2, 500)
        assert torch.equal(table[:, k], scalar.table())
        assert float(x(123)[k]) == scalar(123)
    assert x(torch.tensor([[0, 1], [2, 3]])).shape == (2, 2, 3)
    assert torch.allclose(x(500), torch.full((3,), 0.2, dtype=torch.float64), rtol=1e-14, atol=0)


def test_zero_stays_zero():
    x = ExponentialSchedule(0.0, 0.0, 100)
    assert x(0) == 0.0 and x(57) == 0.0 and x(100) == 0.0
    assert torch.equal(x.table(), torch.zeros(100, dtype=torch.float64))
    mixed = ExponentialSchedule(torch.tensor([0.0, 0.5, 1.0]), torch.tensor([0.0, 0.2, 0.2]), 10)
    table = mixed.table()
    assert torch.equal(table[:, 0], torch.zeros(10, dtype=torch.float64))
    assert float(table[0, 1]) == 0.5 and bool(torch.isfinite(table).all())


@pytest.mark.parametrize(
    "args,error,match",
    [
        ((0.8, 0.02, 0), ValueError, r"t_max must be a positive int \(t_max >= 1\); got 0"),
        ((0.8, 0.02, -5), ValueError, r"t_max must be a positive int"),
        ((0.8, 0.02, 2.5), TypeError, r"t_max must be a positive int .*got 2.5"),
        ((0.8, 0.02, True), TypeError, r"t_max must be a positive int"),
        ((0.0, 1.0, 10), ValueError, r"must both be finite and positive .*or both exactly 0.*initial=0.0, final=1.0"),
        ((1.0, 0.0, 10), ValueError, r"must both be finite and positive"),
        ((-1.0, -0.5, 10), ValueError, r"x_i > 0, x_f > 0.*initial=-1.0"),
        ((-1.0, 1.0, 10), ValueError, r"must both be finite and positive"),
        ((float("nan"), 1.0, 10), ValueError, r"must both be finite and positive"),
        ((1.0, float("inf"), 10), ValueError, r"must both be finite and positive"),
        ((torch.tensor([1.0, 0.0]), 0.5, 10), ValueError, r"invalid at member\(s\) \[1\]"),
        ((torch.tensor([1.0, -2.0]), torch.tensor([0.5, 0.1]), 10), ValueError, r"invalid at member\(s\) \[1\]"),
        ((torch.ones(2, 2), 0.5, 10), ValueError, r"scalars or of shape \(E,\); got shape \(2, 2\)"),
        ((torch.ones(2), torch.ones(3), 10), ValueError, r"must broadcast to one shape"),
        (("0.8", 0.02, 10), TypeError, r"initial must be a python number or a tensor"),
    ],
)  # fmt: skip
def test_invalid_parameters_are_refused_with_the_valid_range(args, error, match):
    with pytest.raises(error, match=match):
        ExponentialSchedule(*args)


def test_invalid_steps():
    x = ExponentialSchedule(1.0, 0.5, 10)
    with pytest.raises(ValueError, match=r"t must be >= 0; got -1"):
        x(-1)
    with pytest.raises(TypeError, match=r"t must be an int or a tensor"):
        x(1.5)
    with pytest.raises(ValueError, match=r"t must be finite and >= 0"):
        x(torch.tensor([0, -3]))
    with pytest.raises(ValueError, match=r"steps must be an int >= 0"):
        x.table(-2)
    assert "t_max=10" in repr(x) and "initial=1.0" in repr(x)


@pytest.mark.parametrize("kernels", [True, False])
def test_stretch_values_equal_calls_exactly_with_and_without_the_kernels(kernels, monkeypatch):
    """A stretch long enough for the compiled kernels (where loaded) gives the python floats' bits."""
    from torch_ballistic import compiled
    from torch_ballistic.schedules import COMPILED_STEPS

    if kernels:
        if not compiled.available() or compiled.kernels().SVML:
            pytest.skip("no compiled kernels here, or numba's SVML (the python floats serve then)")
        assert compiled.loaded() is not None
    else:
        monkeypatch.setattr(compiled, "loaded", lambda: None)
    schedules = [ExponentialSchedule(0.8, 0.02, 10_000), ExponentialSchedule(1.0, 0.5, 7),
                 ExponentialSchedule(0.0, 0.0, 100), ExponentialSchedule(3.0, 0.2, 1_000_000_007),
                 ExponentialSchedule(torch.tensor([0.5, 1.0, 2.0]), 0.2, 10_000),
                 ExponentialSchedule(torch.linspace(0.25, 4.0, 9), torch.linspace(0.1, 0.3, 9), 3_000)]  # fmt: skip
    for s in schedules:
        for start, n in ((0, COMPILED_STEPS), (9_000, 2_000), (123_456, 1024), (5, COMPILED_STEPS - 1)):
            got = s.values(start, start + n, dtype=torch.float32 if n == 1024 else torch.float64)
            want = torch.stack([torch.as_tensor(s(t), dtype=torch.float64) for t in range(start, start + n)])
            assert got.dtype == (torch.float32 if n == 1024 else torch.float64)
            assert torch.equal(got, want.to(got.dtype)), (s, start, n)
