"""Shared test problems: the default arm and user arms from URDF fixtures."""

from __future__ import annotations

import torch

import torch_ballistic as tb

# Three box-shaped links with full (off-diagonal) inertia tensors, rotated
# inertial frames and centres of mass off the joint axes; joint axes tilted.
BOX_ARM_URDF = """<?xml version="1.0"?>
<robot name="box_arm">
  <link name="base"/>
  <link name="link1">
    <inertial>
      <origin xyz="0.02 -0.01 0.15" rpy="0.1 -0.2 0.3"/>
      <mass value="2.5"/>
      <inertia ixx="0.021" ixy="0.002" ixz="-0.001" iyy="0.019" iyz="0.0015" izz="0.008"/>
    </inertial>
  </link>
  <link name="link2">
    <inertial>
      <origin xyz="0.3 0.03 -0.02" rpy="-0.3 0.2 0.1"/>
      <mass value="1.5"/>
      <inertia ixx="0.004" ixy="-0.0005" ixz="0.0003" iyy="0.046" iyz="0.0002" izz="0.047"/>
    </inertial>
  </link>
  <link name="link3">
    <inertial>
      <origin xyz="0.25 -0.02 0.01" rpy="0.2 0.1 -0.4"/>
      <mass value="0.8"/>
      <inertia ixx="0.002" ixy="0.0002" ixz="0.0001" iyy="0.018" iyz="-0.0003" izz="0.0185"/>
    </inertial>
  </link>
  <link name="hand"/>
  <joint name="j1" type="revolute">
    <parent link="base"/><child link="link1"/>
    <origin xyz="0 0 0.1" rpy="0 0 0"/>
    <axis xyz="0 0 1"/>
    <limit lower="-3" upper="3" effort="10" velocity="5"/>
  </joint>
  <joint name="j2" type="revolute">
    <parent link="link1"/><child link="link2"/>
    <origin xyz="0.01 0 0.3" rpy="0.2 0 0.1"/>
    <axis xyz="0.1 1 0.2"/>
    <limit lower="-3" upper="3" effort="10" velocity="5"/>
  </joint>
  <joint name="j3" type="revolute">
    <parent link="link2"/><child link="link3"/>
    <origin xyz="0.6 0 0" rpy="0 0.3 0"/>
    <axis xyz="0 1 -0.1"/>
    <limit lower="-3" upper="3" effort="10" velocity="5"/>
  </joint>
  <joint name="hand_joint" type="fixed">
    <parent link="link3"/><child link="hand"/>
    <origin xyz="0.5 0.05 0" rpy="0 0 0.2"/>
  </joint>
</robot>
"""

# A revolute–prismatic–revolute arm (a telescoping upper arm).
PRISMATIC_ARM_URDF = """<?xml version="1.0"?>
<robot name="telescope">
  <link name="base"/>
  <link name="turret">
    <inertial>
      <origin xyz="0 0.02 0.1" rpy="0 0 0"/>
      <mass value="3"/>
      <inertia ixx="0.03" ixy="0" ixz="0" iyy="0.03" iyz="0" izz="0.01"/>
    </inertial>
  </link>
  <link name="boom">
    <inertial>
      <origin xyz="0.2 0 0.01" rpy="0 0.1 0"/>
      <mass value="1.2"/>
      <inertia ixx="0.002" ixy="0.0001" ixz="0" iyy="0.02" iyz="0" izz="0.02"/>
    </inertial>
  </link>
  <link name="wrist">
    <inertial>
      <origin xyz="0.1 0 0" rpy="0 0 0"/>
      <mass value="0.5"/>
      <inertia ixx="0.001" ixy="0" ixz="0" iyy="0.004" iyz="0" izz="0.004"/>
    </inertial>
  </link>
  <link name="tip"/>
  <joint name="yaw" type="revolute">
    <parent link="base"/><child link="turret"/>
    <origin xyz="0 0 0.2"/><axis xyz="0 0 1"/>
    <limit lower="-3" upper="3" effort="10" velocity="5"/>
  </joint>
  <joint name="extend" type="prismatic">
    <parent link="turret"/><child link="boom"/>
    <origin xyz="0.3 0 0.2" rpy="0 0.4 0"/><axis xyz="1 0 0"/>
    <limit lower="-0.2" upper="0.5" effort="10" velocity="1"/>
  </joint>
  <joint name="pitch" type="revolute">
    <parent link="boom"/><child link="wrist"/>
    <origin xyz="0.4 0 0"/><axis xyz="0 -1 0"/>
    <limit lower="-3" upper="3" effort="10" velocity="5"/>
  </joint>
  <joint name="tip_joint" type="fixed">
    <parent link="wrist"/><child link="tip"/>
    <origin xyz="0.3 0 0"/>
  </joint>
</robot>
"""

ARMS = ["ritter", "boxes", "prismatic"]


def make_arm(name: str, dtype: torch.dtype = torch.float64, gravity=tb.DEFAULT_GRAVITY) -> tb.Arm:
    if name == "ritter":
        return tb.Arm.default(dtype=dtype, gravity=gravity)
    if name == "boxes":
        return tb.Arm.from_urdf(BOX_ARM_URDF, "hand", dtype=dtype, gravity=gravity)
    if name == "prismatic":
        return tb.Arm.from_urdf(PRISMATIC_ARM_URDF, "tip", dtype=dtype, gravity=gravity)
    raise KeyError(name)


def configurations(name: str, n: int, seed: int = 0, dtype: torch.dtype = torch.float64) -> torch.Tensor:
    """n well-conditioned configurations of the named arm (J far from singular)."""
    g = torch.Generator().manual_seed(seed)
    if name == "ritter":
        pts = tb.Table().sample(n, generator=g, dtype=dtype)
        return tb.Arm.default(dtype=dtype).inverse_kinematics(pts)
    lo = torch.tensor([-2.0, -0.1 if name == "prismatic" else 0.3, -1.8], dtype=dtype)
    hi = torch.tensor([2.0, 0.4 if name == "prismatic" else 1.2, -0.4], dtype=dtype)
    q = lo + (hi - lo) * torch.rand(20 * n, 3, generator=g, dtype=dtype)
    J = make_arm(name).jacobian(q.double())
    good = torch.linalg.cond(J) < 10
    return q[good][:n]


# A stand-in arm with a closed-form A(θ), for the lattice and the metrics.
F64 = torch.float64


class FakeArm:
    """A well-conditioned, configuration-dependent A(θ) with a closed form."""

    n_joints = 3
    dtype = F64
    device = torch.device("cpu")
    base = torch.tensor([[2.0, 0.3, -0.2], [0.1, 1.5, 0.4], [-0.3, 0.2, 1.8]], dtype=F64)

    def impulse_matrix(self, theta):  # (..., 3) -> (..., 3, 3)
        return self.base + torch.diag_embed(theta * theta) + 0.1 * theta[..., None, :]

    def pulse_response(self, theta, tau):  # v = A(θ)⁻¹ τ, batch shapes broadcast
        return torch.linalg.solve(self.impulse_matrix(theta), tau[..., None])[..., 0]

    def inverse_kinematics(self, points):  # a smooth bijection of the table onto θ
        x, y, z = points.unbind(-1)
        return torch.stack([2.0 * x, y - 0.5, 0.3 * x + y * y + z], dim=-1)


class FakeTable:
    def sample(self, n, generator=None, dtype=F64, device="cpu"):
        uv = torch.rand(n, 2, generator=generator, dtype=dtype, device=device)
        x, y = -0.25 + 0.5 * uv[:, 0], 0.1 + 0.8 * uv[:, 1]
        return torch.stack([x, y, torch.zeros_like(x)], dim=-1)


def after_learn_calls(monkeypatch, action) -> None:
    """Patch ``ExtendedKohonenMap.learn_linear_`` (the fused stretch the Trainer calls) so that
    ``action(n)`` runs after its n-th call returns (n = 1, 2, …): a trial-count hook for
    interrupting a run at a known point."""
    from torch_ballistic.lattice import ExtendedKohonenMap

    learn = ExtendedKohonenMap.learn_linear_
    calls = {"n": 0}

    def learn_then_act(self, *args, **kwargs):
        out = learn(self, *args, **kwargs)
        calls["n"] += 1
        action(calls["n"])
        return out

    monkeypatch.setattr(ExtendedKohonenMap, "learn_linear_", learn_then_act)
