"""The compiled rule: ``learn_`` against ``update_`` trial by trial, thread counts, the torch path."""

from __future__ import annotations

import numba
import pytest
import torch

import torch_ballistic as tb
from torch_ballistic import compiled
from torch_ballistic.lattice import ExtendedKohonenMap
from torch_ballistic.metrics import map_quality
from torch_ballistic.schedules import ExponentialSchedule

F64 = torch.float64
ARM = tb.Arm.default(dtype=F64)
TABLE = tb.Table()

PRESET_SCHEDULES = {  # (σ′_i per member cycle, σ′_f, α) as in the presets; ε, ε′, σ as in `ballistic`
    "ballistic": ((3.0,), 0.2, 0.25),
    "no-lateral": ((0.0,), 0.0, 0.25),
    "lateral-range": ((0.5, 1.0, 2.0), 0.2, 2.0),
}


def problem(preset: str, shape, E: int, N: int, seed: int = 0, skip_every: int = 0):
    """Initial lattice, trials (θ, u, P) and per-trial parameters for ``preset``'s schedules."""
    sig_i, sig_f, alpha = PRESET_SCHEDULES[preset]
    lat = ExtendedKohonenMap(shape, ensemble=E)
    lat.initialize_(ARM, TABLE, alpha=alpha, generator=[torch.Generator().manual_seed(seed + k) for k in range(E)])
    g = torch.Generator().manual_seed(seed + 100)
    theta = ARM.inverse_kinematics(TABLE.sample(N * E, generator=g).reshape(N, E, 3))  # (N, E, 3)
    P = ARM.pulse_matrix(theta)  # (N, E, 3, 3)
    if skip_every:
        P[::skip_every] = 0.0  # v = 0: the skip rule
    d = torch.randn(N, E, 3, generator=g, dtype=F64)
    u = d / d.norm(dim=-1, keepdim=True) * torch.rand(N, E, 1, generator=g, dtype=F64)
    sig_out_i = torch.tensor([sig_i[k % len(sig_i)] for k in range(E)], dtype=F64)
    sched = {
        "eps": ExponentialSchedule(0.8, 0.02, N),
        "eps_out": ExponentialSchedule(1.0, 0.5, N),
        "sigma": ExponentialSchedule(3.0, 0.2, N),
        "sigma_out": ExponentialSchedule(sig_out_i, torch.full_like(sig_out_i, sig_f), N),
    }
    params = {k: s.values(0, N) for k, s in sched.items()}  # (N,) or (N, E)
    return lat, theta, u, P, params


def clone(lat: ExtendedKohonenMap, compiled: bool | None = None) -> ExtendedKohonenMap:
    other = ExtendedKohonenMap(lat.shape, ensemble=lat.ensemble, dtype=lat.dtype, compiled=compiled)
    other.load_state_dict(lat.state_dict())
    return other


def trial_by_trial(lat, theta, u, P, params):
    """The reference: ``forward`` and ``update_`` once per trial (whatever path they take)."""
    vs, skips = [], []
    for t in range(theta.shape[0]):
        tau = lat(theta[t], u[t])
        v = (P[t] @ tau[:, :, None])[..., 0]
        p = {k: (x[t] if x.ndim == 2 else float(x[t])) for k, x in params.items()}
        skips.append(lat.update_(theta[t], u[t], tau, v, **p))
        vs.append(v)
    return torch.stack(vs), torch.stack(skips)


@pytest.mark.parametrize("preset", sorted(PRESET_SCHEDULES))
@pytest.mark.parametrize("shape", [(24,), (15, 24), (4, 5, 6)])
@pytest.mark.parametrize("E", [1, 4])
def test_learn_equals_torch_update_trial_by_trial(preset, shape, E):
    """300 compiled trials give the lattice of 300 torch update_ calls to 1e-12 (the schedules run
    from their initial to their final values over the N trials, whatever N)."""
    lat, theta, u, P, params = problem(preset, shape, E, N=300)
    ref = clone(lat, compiled=False)
    v_ref, skipped_ref = trial_by_trial(ref, theta, u, P, params)
    assert compiled.available()
    v, skipped = lat.learn_(theta, u, P, **params)
    assert float((lat.w - ref.w).abs().max()) < 1e-12
    assert float((lat.A - ref.A).abs().max()) < 1e-12
    assert float((v - v_ref).abs().max()) < 1e-12
    assert torch.equal(skipped, skipped_ref)
    start = problem(preset, shape, E, N=1)[0]
    assert float((lat.A - start.A).abs().max()) > 1e-2  # and it learned


def test_skip_rule_and_sigma_out_zero():
    """Trials with v = 0 teach A nothing (A* = A_s), with and without lateral interaction."""
    for preset in ("ballistic", "no-lateral"):
        lat, theta, u, P, params = problem(preset, (6, 8), 2, N=300, skip_every=7)
        ref = clone(lat, compiled=False)
        _, skipped_ref = trial_by_trial(ref, theta, u, P, params)
        _, skipped = lat.learn_(theta, u, P, **params)
        assert bool(skipped[::7].all())  # every v = 0 trial (and any with a tiny u)
        assert torch.equal(skipped, skipped_ref)
        assert float((lat.A - ref.A).abs().max()) < 1e-12
        assert float((lat.w - ref.w).abs().max()) < 1e-12


def test_compiled_update_is_learn_bit_for_bit():
    """The compiled single-trial path and the multi-trial kernel run the same arithmetic."""
    lat, theta, u, P, params = problem("lateral-range", (15, 24), 3, N=500)
    one = clone(lat)
    trial_by_trial(one, theta, u, P, params)
    lat.learn_(theta, u, P, **params)
    assert torch.equal(lat.w, one.w) and torch.equal(lat.A, one.A)


def test_results_do_not_depend_on_the_thread_count():
    lat, theta, u, P, params = problem("lateral-range", (15, 24), 6, N=1000)
    other = clone(lat)
    before = numba.get_num_threads()
    try:
        numba.set_num_threads(1)
        v1, s1 = lat.learn_(theta, u, P, **params)
        numba.set_num_threads(numba.config.NUMBA_NUM_THREADS)
        assert compiled.threads() == numba.config.NUMBA_NUM_THREADS
        v2, s2 = other.learn_(theta, u, P, **params)
    finally:
        numba.set_num_threads(before)
    assert torch.equal(lat.w, other.w) and torch.equal(lat.A, other.A)
    assert torch.equal(v1, v2) and torch.equal(s1, s2)


def test_torch_learn_equals_compiled_learn():
    """learn_'s torch path (the one CUDA runs) equals its compiled path."""
    lat, theta, u, P, params = problem("lateral-range", (6, 8), 3, N=2000)
    ref = clone(lat, compiled=False)
    v_ref, s_ref = ref.learn_(theta, u, P, **params)
    v, s = lat.learn_(theta, u, P, **params)
    assert not torch.equal(lat.A, ref.A)  # two executions: they differ in the last bits
    assert float((lat.w - ref.w).abs().max()) < 1e-12
    assert float((lat.A - ref.A).abs().max()) < 1e-12
    assert float((v - v_ref).abs().max()) < 1e-12 and torch.equal(s, s_ref)


def test_learn_takes_numbers_and_per_member_parameters():
    lat, theta, u, P, _ = problem("ballistic", (4, 5), 2, N=50)
    a, b = clone(lat), clone(lat)
    a.learn_(theta, u, P, eps=0.3, eps_out=0.7, sigma=1.0, sigma_out=0.5)
    per_member = torch.tensor([[0.3, 0.3]], dtype=F64)
    b.learn_(theta, u, P, eps=per_member, eps_out=torch.full((50,), 0.7, dtype=F64), sigma=1.0, sigma_out=0.5)
    assert torch.equal(a.A, b.A) and torch.equal(a.w, b.w)


def test_learn_writes_into_out():
    lat, theta, u, P, params = problem("ballistic", (4, 5), 2, N=30)
    v = torch.full((30, 2, 3), float("nan"), dtype=F64)
    skipped = torch.ones(30, 2, dtype=torch.bool)
    got = lat.learn_(theta, u, P, **params, out=(v, skipped))
    assert got[0] is v and got[1] is skipped
    assert bool(torch.isfinite(v).all()) and not bool(skipped.any())


@pytest.mark.parametrize(
    "change, error, match",
    [
        (lambda a: a.update(theta=a["theta"][:, :, :2]), ValueError, r"theta must have shape \(30, 2, 3\)"),
        (lambda a: a.update(theta=a["theta"][0]), ValueError, r"theta must have shape \(N, E, 3\)"),
        (lambda a: a.update(u=a["u"][:, :1]), ValueError, r"u must have shape \(30, 2, 3\)"),
        (lambda a: a.update(P=a["P"][..., :2]), ValueError, r"P must have shape \(30, 2, 3, 3\)"),
        (lambda a: a["theta"].__setitem__((4, 1, 0), float("nan")), ValueError, "theta must be finite"),
        (lambda a: a["P"].__setitem__((7, 0, 1, 1), float("inf")), ValueError, "P must be finite"),
        (lambda a: a.update(eps=1.5), ValueError, r"eps must be a finite number in \[0, 1\]"),
        (
            lambda a: a.update(eps=torch.full((30,), 0.5, dtype=F64).index_fill_(0, torch.tensor([9]), 2.0)),
            ValueError,
            r"eps must be finite and in \[0, 1\]; got 2.0 at trial 9",
        ),  # fmt: skip
        (lambda a: a.update(sigma=torch.full((30, 2), -1.0, dtype=F64)), ValueError, "sigma must be finite and in"),
        (lambda a: a.update(sigma_out=torch.ones(7, dtype=F64)), ValueError, r"sigma_out must be .* got shape \(7,\)"),
        (lambda a: a.update(eps_out="big"), TypeError, "eps_out must be a python number or a tensor"),
        (lambda a: a.update(theta=a["theta"].long()), TypeError, "theta must be a floating tensor"),
    ],
)
def test_bad_learn_inputs_leave_the_lattice_unchanged(change, error, match):
    lat, theta, u, P, params = problem("ballistic", (4, 5), 2, N=30)
    args = {"theta": theta.clone(), "u": u.clone(), "P": P.clone(), **params}
    change(args)
    w0, A0 = lat.w.clone(), lat.A.clone()
    for backend in (True, False):
        lat.compiled = backend
        with pytest.raises(error, match=match):
            lat.learn_(**args)
        assert torch.equal(lat.w, w0) and torch.equal(lat.A, A0)


def test_each_lattice_chooses_its_execution(monkeypatch):
    """compiled=False runs torch operations only, whatever other lattices do; the choice is an
    attribute that can change; only None, True and False are choices."""
    lat, theta, u, P, params = problem("ballistic", (4, 5), 2, N=30)
    assert lat.compiled is None and "compiled=None" in repr(lat)
    on, off = clone(lat, compiled=True), clone(lat, compiled=False)
    assert on.compiled is True and off.compiled is False

    def no_kernels():
        raise AssertionError("the kernels were asked for")

    monkeypatch.setattr(compiled, "kernels", no_kernels)
    off.learn_(theta, u, P, **params)
    other = clone(off, compiled=False)
    other.update_(theta[0], u[0], u[0], u[0], eps=0.5, eps_out=0.5, sigma=1.0, sigma_out=1.0)
    other.update_gravity_(theta[0], u[0], hold_time=0.1, eps_out=0.5, sigma_out=1.0)
    other.hold_torque(theta), other.winner(theta), other(theta, u), map_quality(other, theta[:, 0])
    with pytest.raises(AssertionError, match="the kernels were asked for"):
        on.learn_(theta, u, P, **params)
    monkeypatch.undo()
    on.learn_(theta, u, P, **params)
    assert not torch.equal(on.A, off.A)  # the last bits of the two executions
    torch.testing.assert_close(on.A, off.A, rtol=0, atol=1e-12)
    for bad in ("yes", 1, 0):
        with pytest.raises(TypeError, match="compiled must be None, True or False"):
            ExtendedKohonenMap((4, 5), compiled=bad)
        with pytest.raises(TypeError, match="compiled must be None, True or False"):
            off.compiled = bad
    assert off.compiled is False


@pytest.mark.slow  # a fresh process
def test_compiled_true_without_the_kernels_is_refused():
    """compiled=True is refused where the kernels cannot run (TORCH_BALLISTIC_NO_COMPILE set);
    None runs torch operations there."""
    import os
    import subprocess
    import sys

    code = (
        "import torch\n"
        "import torch_ballistic as tb\n"
        "from torch_ballistic import compiled\n"
        "assert not compiled.available() and 'TORCH_BALLISTIC_NO_COMPILE' in compiled.unavailable_reason()\n"
        "one = torch.ones(3, dtype=torch.float64)\n"
        "tb.ExtendedKohonenMap((3, 4)).update_(one, one, one, one, eps=0.5, eps_out=0.5, sigma=1.0, sigma_out=1.0)\n"
        "try:\n"
        "    tb.ExtendedKohonenMap((3, 4), compiled=True)\n"
        "except RuntimeError as exc:\n"
        "    print(exc)\n"
    )
    env = {**os.environ, "TORCH_BALLISTIC_NO_COMPILE": "1"}
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True, env=env).stdout
    assert "compiled=True, but the compiled kernels cannot run here" in out


@pytest.mark.slow  # a fresh process
def test_the_kernel_cache_is_in_the_user_cache_folder(tmp_path, monkeypatch):
    """numba caches the kernels under $XDG_CACHE_HOME/torch_ballistic/numba (or $NUMBA_CACHE_DIR
    where it is set, else ~/.cache/torch_ballistic/numba), never in the package folder."""
    import os
    import pathlib
    import subprocess
    import sys

    monkeypatch.delenv("NUMBA_CACHE_DIR", raising=False)
    monkeypatch.delenv("XDG_CACHE_HOME", raising=False)
    monkeypatch.setenv("HOME", str(tmp_path / "home"))
    assert compiled.cache_dir() == str(tmp_path / "home" / ".cache" / "torch_ballistic" / "numba")
    monkeypatch.setenv("NUMBA_CACHE_DIR", str(tmp_path / "mine"))
    assert compiled.cache_dir() == str(tmp_path / "mine")
    assert compiled._cache_folder() == str(tmp_path / "mine")
    (tmp_path / "file").write_text("")  # a cache folder that cannot be made: a temporary one, never the package's
    monkeypatch.setenv("NUMBA_CACHE_DIR", str(tmp_path / "file" / "numba"))
    chosen = pathlib.Path(compiled._cache_folder())
    assert chosen.is_dir() and pathlib.Path(compiled.__file__).parent not in chosen.parents
    monkeypatch.delenv("NUMBA_CACHE_DIR")
    # a kernel compiled in a fresh process lands in the XDG folder, nothing in the package's
    package = pathlib.Path(compiled.__file__).parent
    before = set(package.rglob("*.nb[ic]"))
    code = "from torch_ballistic import compiled\nassert compiled._load().params_ok(0.5, 0.5, 1.0, 1.0)\n"
    env = dict(os.environ, XDG_CACHE_HOME=str(tmp_path / "xdg"))
    subprocess.run([sys.executable, "-c", code], check=True, env=env, capture_output=True)
    where = tmp_path / "xdg" / "torch_ballistic" / "numba"
    assert any(p.name.startswith("_kernels.params_ok") for p in where.rglob("*.nbi"))
    assert set(package.rglob("*.nb[ic]")) == before


def test_float32_lattice_learns_like_float64():
    lat, theta, u, P, params = problem("ballistic", (6, 8), 1, N=500)
    lat32 = ExtendedKohonenMap((6, 8), ensemble=1, dtype=torch.float32)
    lat32.load_state_dict({k: v.float() for k, v in lat.state_dict().items() if v.is_floating_point()}, strict=False)
    lat32.grid.copy_(lat.grid)
    lat.learn_(theta, u, P, **params)
    lat32.learn_(theta.float(), u.float(), P.float(), **params)
    assert lat32.A.dtype == torch.float32
    assert float((lat32.A.double() - lat.A).abs().max()) < 1e-4


@pytest.mark.slow
def test_full_ballistic_run_equals_its_torch_execution():
    """The whole `ballistic` experiment: the compiled Trainer and the Trainer on torch
    operations give the same lattice and the same learning curve, to rounding."""
    cfg = tb.config_for("ballistic", figures_at=())
    fast = tb.Trainer(cfg).run()
    ref = tb.Trainer(cfg, compiled=False).run()
    assert float((fast.lattice.A - ref.lattice.A).abs().max()) < 1e-10
    curve = torch.tensor([h["velocity_error"][0] for h in fast.history])
    curve_ref = torch.tensor([h["velocity_error"][0] for h in ref.history])
    assert float((curve - curve_ref).abs().max()) < 1e-10
    assert curve[-1] < curve[0] / 20  # it learned (0.55 → 0.014 here)


@pytest.mark.slow  # a fresh process
def test_without_numba_the_torch_path_runs():
    """Where numba cannot be imported, the same API runs on torch operations."""
    import subprocess
    import sys

    code = (
        "import sys; sys.modules['numba'] = None\n"
        "import torch, torch_ballistic as tb\n"
        "from torch_ballistic import compiled\n"
        "assert not compiled.available() and 'numba' in compiled.unavailable_reason()\n"
        "tr = tb.Trainer(tb.config_for('ballistic', trials=300, shape=(4, 5), eval_every=100)).run()\n"
        "print(tr.history[-1]['velocity_error'][0] < tr.history[0]['velocity_error'][0])\n"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout
    assert out.strip() == "True"


def test_a_lattice_first_used_with_the_kernels_off_uses_them_after():
    lat, theta, u, P, params = problem("ballistic", (4, 5), 2, N=40)
    ref = clone(lat)
    lat.compiled = False
    lat(theta[0], u[0])  # the buffers are used while the kernels are off
    lat.compiled = None
    v, _ = lat.learn_(theta, u, P, **params)  # … and the kernels' views work once they are back
    v_ref, _ = ref.learn_(theta, u, P, **params)
    assert torch.equal(v, v_ref) and torch.equal(lat.A, ref.A)


def test_a_tiny_sigma_is_a_delta_neighbourhood():
    """σ so small that σ² underflows acts as σ = 0 (h = δ_rs) on both executions."""
    lat, theta, u, P, _ = problem("ballistic", (4, 5), 1, N=20)
    ref = clone(lat, compiled=False)
    par = dict(eps=0.5, eps_out=0.8, sigma=1e-160, sigma_out=1e-170)
    lat.learn_(theta, u, P, **par)
    ref.learn_(theta, u, P, **par)
    assert float((lat.A - ref.A).abs().max()) < 1e-12 and float((lat.w - ref.w).abs().max()) < 1e-12
    start = problem("ballistic", (4, 5), 1, N=1)[0]
    assert not torch.equal(lat.w, start.w)  # the winners did move


@pytest.mark.parametrize("dtype", [torch.float16, torch.bfloat16])
def test_lattices_of_other_dtypes_run_on_torch(dtype):
    lat = ExtendedKohonenMap((3, 4), dtype=dtype)
    lat.w.copy_(torch.rand(12, 3))
    lat.A.copy_(torch.eye(3).expand(12, 3, 3))
    theta, u = torch.rand(3, dtype=dtype), torch.rand(3, dtype=dtype)
    tau = lat(theta, u)
    assert tau.dtype == dtype
    lat.update_(theta, u, tau, u, eps=0.5, eps_out=0.5, sigma=1.0, sigma_out=1.0)


def test_buffers_that_require_grad_take_the_torch_path():
    lat, theta, u, _, _ = problem("ballistic", (4, 5), 1, N=2)
    lat.A.requires_grad_(True)
    assert lat(theta[0], u[0]).shape == (1, 3)


def test_the_cache_folder_is_named_by_the_kernels_sources(tmp_path):
    """numba checks only a cached function's own file: a kernel inlining another module's would keep
    its old code, so the cache folder changes with any kernel source or the rule's constants."""
    import pathlib
    import shutil

    package = pathlib.Path(compiled.__file__).parent
    for name in ("_kernels.py", "_mjkernels.py", "_physics_kernels.py", "rule.py"):
        shutil.copy(package / name, tmp_path / name)
    first = compiled._sources_digest(str(tmp_path))
    assert first == compiled._sources_digest(str(package))
    for name in ("_kernels.py", "rule.py"):
        (tmp_path / name).write_text((tmp_path / name).read_text() + "\n# changed\n")
        assert compiled._sources_digest(str(tmp_path)) != first
        first = compiled._sources_digest(str(tmp_path))
