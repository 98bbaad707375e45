"""The compiled physics (fastphysics): frames, J, M, P, A against the torch path, M against the kinetic
energy, float32, batch shapes, refused inputs, the switch, and the benchmark's script."""

from __future__ import annotations

import json
import math
import sys
from pathlib import Path

import numpy as np
import pytest
import torch
from arms import ARMS, configurations, make_arm

import torch_ballistic as tb
from torch_ballistic import compiled, fastphysics, robots

F64, F32 = torch.float64, torch.float32
ROOT = Path(__file__).resolve().parents[1]
TOL = 1e-12  # of the matrices' scale, float64

pytestmark = pytest.mark.skipif(not fastphysics.available(), reason="the compiled physics cannot run here")

_ARMS: dict[str, tb.Arm] = {}


def arm_of(name: str) -> tb.Arm:
    """The test arms of tests/arms.py, and UR5 and Panda (skipped without example-robot-data)."""
    if name not in _ARMS:
        if name in robots.ROBOTS:
            try:
                path = robots.robot_file(name)
            except robots.MissingRobotData:
                pytest.skip("example-robot-data is not installed (the extra: pip install -e '.[robots]')")
            spec = robots.ROBOTS[name]
            _ARMS[name] = tb.Arm.from_urdf(path, spec.end_link, lock=spec.lock, home=spec.home)
        else:
            _ARMS[name] = make_arm(name)
    return _ARMS[name]


ALL = [*ARMS, "ur5", "panda"]


def within_limits(arm: tb.Arm, B: int, seed: int = 0) -> torch.Tensor:
    """B configurations uniform within the joint limits (±π where there are none or wider)."""
    g = torch.Generator().manual_seed(seed)
    lo = torch.tensor([max(v, -math.pi) for v in arm.chain.lower], dtype=F64)
    hi = torch.tensor([min(v, math.pi) for v in arm.chain.upper], dtype=F64)
    return lo + (hi - lo) * torch.rand(B, arm.n_joints, generator=g, dtype=F64)


def well_conditioned(name: str, arm: tb.Arm, B: int) -> torch.Tensor:
    """B configurations with J far from singular (for A, whose error grows with J's condition)."""
    if name in ARMS:
        return configurations(name, B)
    q = within_limits(arm, 4 * B, seed=1)
    good = torch.linalg.cond(arm.jacobian(q)) < 20
    assert int(good.sum()) >= B
    return q[good][:B]


def deviation(x: torch.Tensor, ref: torch.Tensor) -> float:
    """max over the batch of max |x − ref| / max |ref|, matrix by matrix."""
    scale = ref.abs().flatten(-2).amax(-1).clamp_min(1e-300)
    return float(((x - ref).abs().flatten(-2).amax(-1) / scale).max())


@pytest.fixture
def one_torch_thread():
    """torch on one thread meanwhile: its batched ops on 1000 configurations are no faster on two cores
    shared with other work, and much slower where another process holds one of them."""
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        yield
    finally:
        torch.set_num_threads(threads)


@pytest.mark.parametrize("B", [1, 1000])
@pytest.mark.parametrize("name", ALL)
def test_kernels_equal_the_torch_path(name, B, one_torch_thread):
    """frames, J, M, P (at configurations within the limits) and A (away from singular J) to 1e-12 of
    their scale, for one configuration and for many."""
    arm = arm_of(name)
    theta = within_limits(arm, B)
    R, o = fastphysics.frames(arm.chain, theta)
    R_ref, o_ref = arm.frames(theta)
    assert R.shape == R_ref.shape and o.shape == o_ref.shape and R.dtype == F64
    assert float((R - R_ref).abs().max()) < 1e-14 and float((o - o_ref).abs().max()) < 1e-14
    J, M = fastphysics.jacobian_and_mass(arm.chain, theta)
    assert deviation(J, arm.jacobian(theta)) < TOL
    assert deviation(M, arm.mass_matrix(theta)) < TOL
    assert torch.equal(M, M.mT)
    P = fastphysics.pulse_matrix(arm.chain, theta)
    assert P.shape == (B, 3, arm.n_joints) and P.dtype == F64
    assert deviation(P, arm.pulse_matrix(theta)) < TOL
    q = well_conditioned(name, arm, B)
    A = fastphysics.impulse_matrix(arm.chain, q)
    assert A.shape == (B, arm.n_joints, 3)
    assert deviation(A, arm.impulse_matrix(q)) < TOL


def test_threads_give_the_serial_results(monkeypatch):
    """Bit for bit: each configuration's arithmetic is the same in the threads a large batch is split over."""
    arm = arm_of("boxes")
    theta = within_limits(arm, 1100)
    assert fastphysics.PARALLEL_MIN_BATCH <= 1100
    monkeypatch.setattr(fastphysics, "_threads", lambda: 3)  # three parts, whatever torch's thread count
    threaded = fastphysics.pulse_matrix(arm.chain, theta), fastphysics.frames(arm.chain, theta)[0]
    monkeypatch.setattr(fastphysics, "PARALLEL_MIN_BATCH", 10**9)
    serial = fastphysics.pulse_matrix(arm.chain, theta), fastphysics.frames(arm.chain, theta)[0]
    assert torch.equal(threaded[0], serial[0]) and torch.equal(threaded[1], serial[1])


@pytest.mark.parametrize("name", ["boxes", "prismatic", "ur5"])
def test_mass_matrix_is_the_kinetic_energy(name):
    """½ q̇ᵀ M q̇ = Σ_l ½ m |v_l|² + ½ ωᵀ (R I Rᵀ) ω, the links' velocities by central differences
    (Richardson-extrapolated) of the compiled forward kinematics: M independently of its formula."""
    arm = arm_of(name)
    ca = fastphysics.chain_arrays(arm.chain)
    g = torch.Generator().manual_seed(3)
    theta = within_limits(arm, 8, seed=2)
    qd = torch.randn(8, arm.n_joints, generator=g, dtype=F64)

    def coms(q):
        R, o = fastphysics.frames(ca, q)
        k = torch.tensor(ca.body_frame)
        c = torch.tensor(ca.body_com)
        return R[k], o[k] + (R[k] @ c[:, None, :, None])[..., 0]  # (L, B, 3, 3), (L, B, 3)

    def rates(h):
        (Rp, xp), (Rm, xm) = coms(theta + h * qd), coms(theta - h * qd)
        return (Rp - Rm) / (2 * h), (xp - xm) / (2 * h)

    (dR1, v1), (dR2, v2) = rates(1e-3), rates(5e-4)
    dR, v = (4 * dR2 - dR1) / 3, (4 * v2 - v1) / 3  # error O(h⁴)
    R, _ = coms(theta)
    W = dR @ R.mT  # skew(ω) = Ṙ Rᵀ
    w = torch.stack([W[..., 2, 1], W[..., 0, 2], W[..., 1, 0]], dim=-1)  # (L, B, 3)
    I_world = R @ torch.tensor(ca.body_inertia)[:, None] @ R.mT
    m = torch.tensor(ca.body_mass)[:, None]
    T = 0.5 * (m * (v * v).sum(-1)).sum(0) + 0.5 * (w[..., None, :] @ I_world @ w[..., None])[..., 0, 0].sum(0)
    _, M = fastphysics.jacobian_and_mass(ca, theta)
    T_M = 0.5 * (qd[:, None, :] @ M @ qd[:, :, None])[:, 0, 0]
    assert float(((T - T_M).abs() / T_M).max()) < 1e-9


def test_float32_is_computed_in_float64_and_rounded_once():
    arm = arm_of("ritter")
    theta = configurations("ritter", 50).to(F32)
    P = fastphysics.pulse_matrix(arm.chain, theta)
    assert P.dtype == F32 and torch.equal(P, fastphysics.pulse_matrix(arm.chain, theta.double()).float())
    A = fastphysics.impulse_matrix(arm.chain, theta)
    assert A.dtype == F32 and torch.equal(A, fastphysics.impulse_matrix(arm.chain, theta.double()).float())
    J, M = fastphysics.jacobian_and_mass(arm.chain, theta)
    assert J.dtype == M.dtype == F32
    R, o = fastphysics.frames(arm.chain, theta)
    assert R.dtype == o.dtype == F32
    ref = arm.to(dtype=F32).pulse_matrix(theta)  # the float32 torch path: to its rounding
    assert deviation(P, ref) < 1e-5


def test_batch_shapes_and_arrays():
    arm = arm_of("prismatic")
    theta = within_limits(arm, 10).reshape(2, 5, 3)
    P = fastphysics.pulse_matrix(arm, theta)  # an arm, its chain or its arrays
    assert P.shape == (2, 5, 3, 3)
    assert torch.equal(P.reshape(10, 3, 3), fastphysics.pulse_matrix(arm.chain, theta.reshape(10, 3)))
    ca = fastphysics.chain_arrays(arm.chain)
    assert fastphysics.chain_arrays(arm.chain) is ca and fastphysics.chain_arrays(arm) is ca
    assert (ca.n_frames, ca.n_joints) == (arm.chain.n_frames, 3)
    assert ca.revolute.tolist() == [True, False, True] and not ca.axes.flags.writeable
    assert torch.equal(fastphysics.pulse_matrix(ca, theta[0, 0]), P[0, 0])  # (n,) -> (3, n)
    J, M = fastphysics.jacobian_and_mass(ca, theta)
    assert J.shape == (2, 5, 3, 3) and M.shape == (2, 5, 3, 3)
    assert fastphysics.impulse_matrix(ca, theta).shape == (2, 5, 3, 3)
    assert fastphysics.pulse_matrix(ca, torch.zeros(0, 3, dtype=F64)).shape == (0, 3, 3)
    theta_t = within_limits(arm, 10).T.contiguous().T  # not contiguous
    assert torch.equal(fastphysics.pulse_matrix(ca, theta_t), fastphysics.pulse_matrix(ca, theta_t.contiguous()))


# an arm whose second joint moves no mass: M(θ) is singular
MASSLESS_URDF = """<?xml version="1.0"?>
<robot name="massless">
  <link name="base"/>
  <link name="l1"><inertial><origin xyz="0.5 0 0"/><mass value="1"/>
    <inertia ixx="0" ixy="0" ixz="0" iyy="0" iyz="0" izz="0"/></inertial></link>
  <link name="tip"/>
  <joint name="j1" type="revolute"><parent link="base"/><child link="l1"/><axis xyz="0 0 1"/>
    <limit lower="-3" upper="3" effort="1" velocity="1"/></joint>
  <joint name="j2" type="revolute"><parent link="l1"/><child link="tip"/><origin xyz="1 0 0"/><axis xyz="0 0 1"/>
    <limit lower="-3" upper="3" effort="1" velocity="1"/></joint>
</robot>
"""


def test_bad_inputs_are_refused():
    arm = arm_of("ritter")
    good = configurations("ritter", 4)
    with pytest.raises(ValueError, match=r"theta must have shape \(B, 3\).*got shape \(4, 2\)"):
        fastphysics.pulse_matrix(arm.chain, good[:, :2])
    with pytest.raises(ValueError, match=r"theta must have shape \(B, 3\).*got shape \(\)"):
        fastphysics.impulse_matrix(arm.chain, torch.tensor(1.0, dtype=F64))
    with pytest.raises(TypeError, match="theta must be a torch.Tensor"):
        fastphysics.pulse_matrix(arm.chain, good.numpy())
    with pytest.raises(TypeError, match="theta must be float64 or float32, got torch.int64"):
        fastphysics.jacobian_and_mass(arm.chain, torch.zeros(4, 3, dtype=torch.int64))
    with pytest.raises(ValueError, match="requires grad"):
        fastphysics.pulse_matrix(arm.chain, good.clone().requires_grad_())
    bad = good.clone()
    bad[1, 2] = math.nan
    bad[3, 0] = math.inf
    with pytest.raises(ValueError, match=r"theta contains NaN or inf \(in 2 of its 4 rows\)"):
        fastphysics.pulse_matrix(arm.chain, bad)
    with pytest.raises(ValueError, match="NaN or inf"):
        fastphysics.frames(arm.chain, bad)
    with pytest.raises(TypeError, match="chain must be"):
        fastphysics.pulse_matrix("ritter", good)
    ca = fastphysics.chain_arrays(arm.chain)
    with pytest.raises(ValueError, match=r"body_com must be a C-contiguous float64 array of shape \(3, 3\)"):
        fastphysics.pulse_matrix(ca._replace(body_com=ca.body_com[:2]), good)
    with pytest.raises(ValueError, match="ChainArrays.frame_dof"):
        fastphysics.pulse_matrix(ca._replace(frame_dof=np.roll(ca.frame_dof, 1)), good)
    with pytest.raises(torch.linalg.LinAlgError, match="J.*rank < 3.*1 of 1 configurations"):
        fastphysics.impulse_matrix(arm.chain, torch.zeros(1, 3, dtype=F64))  # stretched out, the tip on the yaw axis
    two = tb.Arm.from_urdf(MASSLESS_URDF, "tip")
    with pytest.raises(torch.linalg.LinAlgError, match="not positive definite at 3 of 3 configurations"):
        fastphysics.pulse_matrix(two.chain, torch.zeros(3, 2, dtype=F64))
    with pytest.raises(ValueError, match="at least 3 joints"):
        fastphysics.impulse_matrix(two.chain, torch.zeros(3, 2, dtype=F64))
    J, M = fastphysics.jacobian_and_mass(two.chain, torch.zeros(3, 2, dtype=F64))  # no solve: no error
    assert float(M[:, 1].abs().max()) == 0.0


def test_switched_off(monkeypatch):
    monkeypatch.setitem(compiled._env, "off", True)  # TORCH_BALLISTIC_NO_COMPILE=1, as compiled reads it
    assert not fastphysics.available()
    assert "TORCH_BALLISTIC_NO_COMPILE" in fastphysics.unavailable_reason()
    with pytest.raises(RuntimeError, match="cannot run here"):
        fastphysics.pulse_matrix(arm_of("ritter").chain, torch.zeros(1, 3, dtype=F64))


def test_the_measures_take_the_kernels_only_for_the_arms_own_physics(monkeypatch):
    """metrics' A(w_r) and P(θ) come from the kernels for an Arm (the same to 1e-12), from the arm's
    own method for a subclass that overrides it, with a gradient to track and with the kernels off."""
    from torch_ballistic import metrics

    arm = arm_of("ritter")
    lat = tb.ExtendedKohonenMap((3, 4)).initialize_(arm, tb.Table(), generator=torch.Generator().manual_seed(0))
    w = lat.w.reshape(-1, 3)
    calls = []

    class Shifted(tb.Arm):  # other physics: the kernels must not stand in for it
        def impulse_matrix(self, theta):
            calls.append("A")
            return super().impulse_matrix(theta) + 1.0

        def pulse_matrix(self, theta):
            calls.append("P")
            return super().pulse_matrix(theta) * 2.0

    shifted = Shifted(arm.urdf, "tip")
    assert deviation(fastphysics.arm_impulse_matrix(arm, w), arm.impulse_matrix(w)) < TOL
    assert deviation(fastphysics.arm_pulse_matrix(arm, w), arm.pulse_matrix(w)) < TOL
    torch.testing.assert_close(metrics.impulse_matrices(lat, shifted), arm.impulse_matrix(w) + 1.0)  # (R, 3, 3)
    assert metrics.velocity_error(lat, shifted) > metrics.velocity_error(lat, arm) + 0.5  # P doubled
    assert calls.count("A") >= 1 and calls.count("P") >= 1
    kernel_calls = []
    monkeypatch.setattr(fastphysics, "impulse_matrix", lambda *a: kernel_calls.append(a) or arm.impulse_matrix(w))
    metrics.impulse_matrices(lat, arm)
    assert len(kernel_calls) == 1  # an Arm: the kernels
    fastphysics.arm_impulse_matrix(arm, w.clone().requires_grad_())
    monkeypatch.setitem(compiled._env, "off", True)
    metrics.impulse_matrices(lat, arm)
    assert len(kernel_calls) == 1  # a gradient to track, the kernels switched off: the arm's torch operations


def test_bench_physics_reports_rows(capsys):
    sys.path.insert(0, str(ROOT / "bench"))
    try:
        import bench_physics
    finally:
        sys.path.remove(str(ROOT / "bench"))
    assert bench_physics.main(["--json", "--repeat", "1", "--sizes", "1,8", "--arms", "chapter,ur5",
                               "--min-time", "0"]) == 0  # fmt: skip
    out = json.loads(capsys.readouterr().out)
    rows = out["rows"]
    assert [(r["arm"], r["B"]) for r in rows][:2] == [("chapter", 1), ("chapter", 8)]
    for r in rows:
        assert r["torch_us"] > 0 and r["kernel_us"] > 0 and r["ratio"] == r["torch_us"] / r["kernel_us"]
        assert r["max_abs_deviation"] < 1e-12
    assert len(rows) == 4 or out["skipped"] == ["ur5"]
