"""The arm's API: inverse kinematics, batching, dtypes, the table and bad input."""

from __future__ import annotations

import dataclasses
import math

import pytest
import torch
from arms import ARMS, BOX_ARM_URDF, PRISMATIC_ARM_URDF, configurations, make_arm

import torch_ballistic as tb
from torch_ballistic.chain import Chain

F64 = torch.float64


def test_default_arm_geometry():
    """The default (Ritter) arm, read back from the packaged URDF."""
    arm = tb.Arm.default()
    assert arm.n_joints == 3
    assert arm.joint_names == ["yaw", "shoulder", "elbow"]
    assert "<robot" in arm.urdf
    zero = torch.zeros(3, dtype=F64)
    torch.testing.assert_close(arm.forward_kinematics(zero), torch.tensor([1.5, 0.0, 0.5], dtype=F64))
    # a positive shoulder angle raises the upper arm; yaw turns about +z
    up = arm.forward_kinematics(torch.tensor([0.0, math.pi / 2, 0.0], dtype=F64))
    torch.testing.assert_close(up, torch.tensor([0.0, 0.0, 2.0], dtype=F64), atol=1e-15, rtol=0)
    turned = arm.forward_kinematics(torch.tensor([math.pi / 2, 0.0, 0.0], dtype=F64))
    torch.testing.assert_close(turned, torch.tensor([0.0, 1.5, 0.5], dtype=F64), atol=1e-15, rtol=0)
    # the shoulder mass sits on the yaw axis: M(0) = diag of the elbow and tip masses' lever arms
    M = arm.mass_matrix(zero)
    expected = torch.tensor(
        [[0.75**2 + 1.5**2, 0, 0], [0, 0.75**2 + 1.5**2, 1.5 * 0.75], [0, 1.5 * 0.75, 0.75**2]], dtype=F64
    )
    torch.testing.assert_close(M, expected, atol=1e-14, rtol=0)


def test_inverse_kinematics_round_trip_on_the_table():
    arm = tb.Arm.default()
    pts = tb.Table().sample(1000, generator=torch.Generator().manual_seed(0))
    theta = arm.inverse_kinematics(pts)
    assert theta.shape == (1000, 3)
    assert bool((theta[:, 2] < 0).all()), "elbow up: θ3 < 0"
    assert float((arm.forward_kinematics(theta) - pts).abs().max()) < 1e-9


def test_numeric_inverse_kinematics_agrees_with_closed_form():
    closed = tb.Arm.default()
    numeric = tb.Arm.from_urdf(closed.urdf, "tip")  # same arm, no closed form
    pts = tb.Table().sample(200, generator=torch.Generator().manual_seed(1))
    exact = closed.inverse_kinematics(pts)
    noise = 0.2 * torch.rand(200, 3, generator=torch.Generator().manual_seed(2), dtype=F64) - 0.1
    theta = numeric.inverse_kinematics(pts, initial=exact + noise)  # local: start near the branch
    assert float((numeric.forward_kinematics(theta) - pts).abs().max()) < 1e-9
    torch.testing.assert_close(theta, exact, atol=1e-8, rtol=0)


def test_numeric_inverse_kinematics_of_a_user_arm():
    arm = make_arm("boxes")
    q = configurations("boxes", 50, seed=3)
    pts = arm.forward_kinematics(q)
    theta = arm.inverse_kinematics(pts, initial=q + 0.1)
    assert float((arm.forward_kinematics(theta) - pts).abs().max()) < 1e-9


@pytest.mark.parametrize("arm", [tb.Arm.default(), make_arm("boxes")], ids=["closed-form", "numeric"])
def test_unreachable_points_are_named(arm):
    pts = torch.tensor([[0.0, 0.5, 0.0], [0.0, 5.0, 0.0], [3.0, 3.0, 3.0]], dtype=F64)
    why = "are out of the arm's reach" if arm._ik is not None else "were not reached within 100 iterations"
    with pytest.raises(ValueError, match=rf"2 of 3 points {why}.* \(flat indices \[1, 2\]"):
        arm.inverse_kinematics(pts)


def test_table_sampling_and_reachability():
    arm = tb.Arm.default()
    table = tb.Table(arm=arm)
    p = table.sample(500, generator=torch.Generator().manual_seed(0))
    assert p.shape == (500, 3)
    assert float(p[:, 0].min()) >= -0.25 and float(p[:, 0].max()) <= 0.25
    assert float(p[:, 1].min()) >= 0.10 and float(p[:, 1].max()) <= 0.90
    assert bool((p[:, 2] == 0).all())
    same = table.sample(500, generator=torch.Generator().manual_seed(0))
    assert torch.equal(p, same)
    with pytest.raises(ValueError, match="not all within reach"):
        tb.Table(x=(-0.25, 0.25), y=(0.1, 2.0), arm=arm)
    with pytest.raises(ValueError, match=r"Table.x must be \(low, high\)"):
        tb.Table(x=(0.3, -0.3))


@pytest.mark.parametrize("name", ARMS)
def test_batched_equals_per_sample_loop(name):
    arm = make_arm(name)
    q = configurations(name, 8, seed=4).reshape(2, 4, 3)
    tau = torch.randn(2, 4, 3, generator=torch.Generator().manual_seed(5), dtype=F64)
    for fn, args in [
        (arm.forward_kinematics, (q,)),
        (arm.jacobian, (q,)),
        (arm.mass_matrix, (q,)),
        (arm.impulse_matrix, (q,)),
        (arm.pulse_response, (q, tau)),
        (arm.bias_forces, (q, tau)),
        (arm.forward_dynamics, (q, tau, tau)),
    ]:
        batched = fn(*args)
        assert batched.shape[:2] == (2, 4)
        for i in range(2):
            for j in range(4):
                one = fn(*(a[i, j] for a in args))
                torch.testing.assert_close(batched[i, j], one, rtol=1e-13, atol=1e-13)


def test_broadcasting_of_batch_shapes():
    arm = tb.Arm.default()
    q = configurations("ritter", 5)
    tau = torch.randn(3, 1, 3, dtype=F64)
    v = arm.pulse_response(q, tau)
    assert v.shape == (3, 5, 3)
    torch.testing.assert_close(v[2, 4], arm.pulse_response(q[4], tau[2, 0]))


@pytest.mark.parametrize("name", ARMS)
def test_float32_agrees_with_float64(name):
    a64, a32 = make_arm(name), make_arm(name, dtype=torch.float32)
    q = configurations(name, 64, seed=6)
    tau = torch.randn(64, 3, generator=torch.Generator().manual_seed(7), dtype=F64)
    for f64, f32, args in [
        (a64.forward_kinematics, a32.forward_kinematics, (q,)),
        (a64.mass_matrix, a32.mass_matrix, (q,)),
        (a64.impulse_matrix, a32.impulse_matrix, (q,)),
        (a64.pulse_response, a32.pulse_response, (q, tau)),
        (a64.bias_forces, a32.bias_forces, (q, tau)),
    ]:
        r64 = f64(*args)
        r32 = f32(*(a.float() for a in args))
        assert r32.dtype == torch.float32
        scale = r64.abs().amax(dim=tuple(range(1, r64.dim())), keepdim=True).clamp_min(1e-30)
        assert float(((r32.double() - r64).abs() / scale).max()) < 1e-4


def test_to_moves_dtype_and_keeps_the_model():
    arm = tb.Arm.default()
    arm32 = arm.to(dtype=torch.float32)
    assert arm32.dtype == torch.float32 and arm32.n_joints == 3
    q = configurations("ritter", 4)
    torch.testing.assert_close(arm32.impulse_matrix(q.float()).double(), arm.impulse_matrix(q), rtol=1e-4, atol=1e-5)


def test_differentiable():
    arm = tb.Arm.default()
    q = configurations("ritter", 3).requires_grad_(True)
    u = torch.randn(3, 3, dtype=F64)
    loss = (arm.impulse_matrix(q) @ u.unsqueeze(-1)).square().sum()
    (g,) = torch.autograd.grad(loss, q)
    assert g.shape == (3, 3) and bool(torch.isfinite(g).all()) and float(g.abs().max()) > 0
    assert torch.autograd.gradcheck(lambda x: arm.impulse_matrix(x), (q[:1].detach().requires_grad_(),))


# ----------------------------------------------------------------- bad input
def test_wrong_last_dimension():
    arm = tb.Arm.default()
    with pytest.raises(ValueError, match=r"theta must have shape \(\.\.\., 3\), got shape \(5, 4\)"):
        arm.mass_matrix(torch.zeros(5, 4, dtype=F64))
    with pytest.raises(ValueError, match=r"tau must have shape \(\.\.\., 3\), got shape \(2,\)"):
        arm.pulse_response(torch.zeros(3, dtype=F64), torch.zeros(2, dtype=F64))


def test_batch_shapes_that_do_not_broadcast():
    arm = tb.Arm.default()
    with pytest.raises(ValueError, match=r"batch shapes do not broadcast: theta \(4, 3\), tau \(5, 3\)"):
        arm.pulse_response(torch.zeros(4, 3, dtype=F64), torch.zeros(5, 3, dtype=F64))


@pytest.mark.parametrize("bad", [math.nan, math.inf, -math.inf])
def test_non_finite_input(bad):
    arm = tb.Arm.default()
    q = configurations("ritter", 4)
    q[2, 1] = bad
    with pytest.raises(ValueError, match=r"theta contains NaN or inf \(in 1 of its 4 rows\)"):
        arm.impulse_matrix(q)
    with pytest.raises(ValueError, match="points contains NaN or inf"):
        arm.inverse_kinematics(torch.tensor([0.0, bad, 0.0], dtype=F64))


def test_wrong_type_and_dtype():
    arm = tb.Arm.default()
    with pytest.raises(TypeError, match="theta must be a torch.Tensor, got list"):
        arm.mass_matrix([0.0, 0.0, 0.0])
    with pytest.raises(TypeError, match="theta has dtype torch.float32 but the arm is torch.float64"):
        arm.mass_matrix(torch.zeros(3))


def test_urdf_without_the_end_link():
    with pytest.raises(ValueError, match=r"end_link 'gripper' is not a link of the URDF; its links are \['base'"):
        tb.Arm.from_urdf(BOX_ARM_URDF, "gripper")


def test_urdf_without_masses():
    massless = BOX_ARM_URDF
    while "<inertial>" in massless:
        a = massless.index("<inertial>")
        b = massless.index("</inertial>") + len("</inertial>")
        massless = massless[:a] + massless[b:]
    with pytest.raises(ValueError, match="gives no link on the chain a mass"):
        tb.Arm.from_urdf(massless, "hand")


def test_urdf_path_and_garbage(tmp_path):
    path = tmp_path / "box.urdf"
    path.write_text(BOX_ARM_URDF)
    assert tb.Arm.from_urdf(path, "hand").n_joints == 3
    assert tb.Arm.from_urdf(str(path), "hand").n_joints == 3
    with pytest.raises(ValueError, match="must be URDF text"):
        tb.Arm.from_urdf(tmp_path / "missing.urdf")


def test_impulse_matrix_needs_three_joints():
    two = """<robot name="two"><link name="a"/><link name="b"><inertial><mass value="1"/>
    <inertia ixx="0" ixy="0" ixz="0" iyy="0" iyz="0" izz="0"/></inertial></link><link name="tip"/>
    <joint name="j1" type="continuous"><parent link="a"/><child link="b"/><axis xyz="0 0 1"/></joint>
    <joint name="j2" type="fixed"><parent link="b"/><child link="tip"/><origin xyz="1 0 0"/></joint></robot>"""
    arm = tb.Arm.from_urdf(two, "tip")
    assert arm.n_joints == 1
    assert arm.mass_matrix(torch.zeros(1, dtype=F64)).shape == (1, 1)
    with pytest.raises(ValueError, match="impulse_matrix needs an arm with at least 3 joints"):
        arm.impulse_matrix(torch.zeros(1, dtype=F64))


def test_simulate_rejects_bad_durations():
    arm = tb.Arm.default()
    q, tau = configurations("ritter", 1)[0], torch.ones(3, dtype=F64)
    with pytest.raises(ValueError, match=r"pulse_duration must be a finite number > 0 \[s\], got 0"):
        arm.simulate(q, tau, 0)
    with pytest.raises(ValueError, match="t_end must be >= pulse_duration"):
        arm.simulate(q, tau, 0.01, t_end=0.001)


def test_inverse_kinematics_options_are_checked():
    arm = make_arm("boxes")
    pts = arm.forward_kinematics(configurations("boxes", 5, seed=3))
    with pytest.raises(ValueError, match=r"tol must be a finite number > 0 \[m\], got -1"):
        arm.inverse_kinematics(pts, tol=-1)
    with pytest.raises(ValueError, match="max_iter must be an int >= 1, got 0"):
        arm.inverse_kinematics(pts, max_iter=0)
    with pytest.raises(ValueError, match="initial must broadcast to the points' batch"):
        arm.inverse_kinematics(pts, initial=torch.zeros(2, 3, dtype=F64))


def test_closed_form_ik_is_refused_for_other_arms():
    with pytest.raises(ValueError, match="analytic_ik: this arm is not a yaw-pitch-pitch arm"):
        tb.Arm(BOX_ARM_URDF, "hand", analytic_ik=True)


def test_inertia_must_be_positive_semidefinite():
    bad = BOX_ARM_URDF.replace('ixx="0.021"', 'ixx="-0.5"')
    with pytest.raises(
        ValueError, match="link 'link1' has an inertia tensor that is not symmetric positive semidefinite"
    ):
        tb.Arm.from_urdf(bad, "hand")


def test_table_rejects_malformed_ranges():
    with pytest.raises(ValueError, match=r"Table.x must be \(low, high\)"):
        tb.Table(x=0.3)


# ------------------------------------------------------- the chain description
def test_chain_of_the_default_arm():
    arm = tb.Arm.default()
    c = arm.chain
    assert isinstance(c, Chain)
    assert c.frame_names == ("base", "column", "upper_arm", "forearm", "tip")
    assert c.frame_joints == ("", "yaw", "shoulder", "elbow", "tip_joint")
    assert c.parents == (-1, 0, 1, 2, 3)
    assert c.joint_names == ("yaw", "shoulder", "elbow") and list(c.joint_names) == arm.joint_names
    assert c.n_joints == arm.n_joints == 3 and c.n_frames == 5 and c.tip_frame == 4
    assert c.dof_frames == (1, 2, 3) and c.frame_dof == (-1, 0, 1, 2, -1)
    assert c.revolute == (True, True, True)
    assert torch.equal(c.axes, torch.tensor([[0.0, 0.0, 1.0], [0.0, -1.0, 0.0], [0.0, -1.0, 0.0]], dtype=F64))
    assert c.axis_columns == ((2, 1.0), (1, -1.0), (1, -1.0))
    assert torch.equal(
        c.joint_origins[:, :3, 3],
        torch.tensor([[0, 0, 0], [0, 0, 0], [0, 0, 0.5], [0.75, 0, 0], [0.75, 0, 0]], dtype=F64),
    )
    assert torch.equal(c.joint_origins[:, :3, :3], torch.eye(3, dtype=F64).expand(5, 3, 3))
    # three unit point masses: at the shoulder, the elbow and the tip
    assert [(b.link, b.frame, b.mass) for b in c.bodies] == [
        ("upper_arm", 2, 1.0),
        ("forearm", 3, 1.0),
        ("tip", 4, 1.0),
    ]
    assert c.body_frames == (2, 3, 4) and not c.has_rotational_inertia
    assert torch.equal(c.body_mass, torch.ones(3, dtype=F64))
    assert torch.equal(c.body_com, torch.zeros(3, 3, dtype=F64))
    assert torch.equal(c.body_inertia, torch.zeros(3, 3, 3, dtype=F64))
    assert c.dtype == F64 and c.device == torch.device("cpu")
    with pytest.raises(dataclasses.FrozenInstanceError):
        c.revolute = (False, False, False)
    assert repr(c).startswith(
        "Chain(frames=['base', 'column', 'upper_arm', 'forearm', 'tip'], joints=[('yaw', 'revolute')"
    )


def test_chain_of_user_arms():
    boxes = make_arm("boxes", dtype=torch.float32).chain
    assert boxes.frame_names == ("base", "link1", "link2", "link3", "hand") and boxes.tip_frame == 4
    assert boxes.dtype == torch.float32 and boxes.body_inertia.dtype == torch.float32
    assert boxes.has_rotational_inertia and [b.mass for b in boxes.bodies] == [2.5, 1.5, 0.8]
    torch.testing.assert_close(boxes.axes.norm(dim=-1), torch.ones(3))
    assert boxes.axis_columns[0] == (2, 1.0) and boxes.axis_columns[1] == (None, 0.0)
    assert boxes.bodies[0].com == (0.02, -0.01, 0.15)  # exact URDF numbers, float64
    telescope = make_arm("prismatic").chain
    assert telescope.revolute == (True, False, True)
    assert telescope.joint_names == ("yaw", "extend", "pitch")


@pytest.mark.parametrize("dtype", [F64, torch.float32])
def test_chain_from_urdf_equals_the_arms(dtype):
    arm = make_arm("boxes", dtype=dtype)
    chain = Chain.from_urdf(BOX_ARM_URDF, "hand", dtype=dtype)
    for f in dataclasses.fields(Chain):
        mine, theirs = getattr(chain, f.name), getattr(arm.chain, f.name)
        assert torch.equal(mine, theirs) if isinstance(mine, torch.Tensor) else mine == theirs, f.name


def test_chain_checks_its_fields():
    c = tb.Arm.default().chain
    with pytest.raises(ValueError, match="Chain: 3 joint names need as many dof_frames"):
        dataclasses.replace(c, revolute=(True, True))
    with pytest.raises(ValueError, match=r"Chain: dof_frames must increase within 1 … 4"):
        dataclasses.replace(c, dof_frames=(2, 1, 3))
    with pytest.raises(ValueError, match=r"Chain: 3 bodies \(L >= 1\) need body_mass \(L,\)"):
        dataclasses.replace(c, body_mass=torch.ones(2, dtype=F64))


# ------------------------------------------------------------------ bad URDFs
def _broken(old: str, new: str, urdf: str = BOX_ARM_URDF) -> str:
    """The URDF with one defect: ``old`` (which must occur once) replaced by ``new``."""
    assert urdf.count(old) == 1, old
    return urdf.replace(old, new)


_LONE_TREE = (
    '<link name="f1"/><link name="f2"/>'
    '<joint name="fj" type="revolute"><parent link="f1"/><child link="f2"/><axis xyz="0 0 1"/></joint>'
)

BAD_URDFS = {
    # non-finite numbers
    "nan joint origin": (
        _broken('<origin xyz="0.01 0 0.3"', '<origin xyz="nan 0 0.3"'),
        r"joint 'j2' has a non-finite <origin xyz>: \[nan, 0.0, 0.3\]",
    ),
    "inf joint rpy": (
        _broken('rpy="0.2 0 0.1"', 'rpy="0.2 inf 0.1"'),
        r"joint 'j2' has a non-finite <origin rpy>: \[0.2, inf, 0.1\]",
    ),
    "-inf fixed joint origin": (
        _broken('<origin xyz="0.5 0.05 0" rpy="0 0 0.2"/>', '<origin xyz="0.5 -inf 0" rpy="0 0 0.2"/>'),
        r"joint 'hand_joint' has a non-finite <origin xyz>: \[0.5, -inf, 0.0\]",
    ),
    "nan axis": (
        _broken('<axis xyz="0 1 -0.1"/>', '<axis xyz="0 nan -0.1"/>'),
        r"joint 'j3' has a non-finite <axis xyz>: \[0.0, nan, -0.1\]",
    ),
    "nan mass": (_broken('<mass value="1.5"/>', '<mass value="nan"/>'), r"link 'link2' has a non-finite <mass value>"),
    "inf inertia": (
        _broken('iyy="0.046"', 'iyy="inf"'),
        r"link 'link2' has a non-finite <inertia ixx=\"0.004\" .*iyy=\"inf\"",
    ),
    "nan inertial origin": (
        _broken('<origin xyz="0.25 -0.02 0.01"', '<origin xyz="0.25 -0.02 nan"'),
        r"link 'link3' has a non-finite <inertial><origin xyz>",
    ),
    "negative mass": (
        _broken('<mass value="1.5"/>', '<mass value="-1.5"/>'),
        r"link 'link2' has a negative <mass value>: -1.5 \[kg\]; a mass must be >= 0",
    ),
    # links and joints that are not a serial chain
    "missing child link": (
        _broken('<child link="link3"/>', '<child link="link9"/>'),
        r"joint 'j3' names child link 'link9', which is not a link of the URDF; its links are \['base'",
    ),
    "missing parent link": (
        _broken('<parent link="link2"/>', '<parent link="linkX"/>'),
        r"joint 'j3' names parent link 'linkX', which is not a link of the URDF",
    ),
    "cycle": (
        _broken('<parent link="base"/><child link="link1"/>', '<parent link="link3"/><child link="link1"/>'),
        r"the joints \['j2', 'j3', 'j1'\] form a cycle: link1 -> link2 -> link3 -> link1 \(parent -> child\)",
    ),
    "joint onto itself": (
        _broken('<parent link="link2"/><child link="link3"/>', '<parent link="link3"/><child link="link3"/>'),
        r"the joints \['j3'\] form a cycle: link3 -> link3",
    ),
    "two parents": (
        _broken('<parent link="link2"/><child link="link3"/>', '<parent link="link1"/><child link="link2"/>'),
        r"link 'link2' is the child of two joints, 'j2' and 'j3'; the links and joints of a URDF must form a tree",
    ),
    "end link in a second tree": (
        _broken('<link name="base"/>', '<link name="base"/>' + _LONE_TREE),
        r"the URDF is not one tree: its joints hang from several root links \['f1', 'base'\]; end_link 'hand'",
    ),
    "duplicate link": (
        _broken('<link name="hand"/>', '<link name="hand"/><link name="link2"/>'),
        r"the URDF names more than one link 'link2'",
    ),
}


@pytest.mark.parametrize("case", list(BAD_URDFS))
def test_bad_urdf_is_refused_with_a_clear_error(case):
    urdf, match = BAD_URDFS[case]
    with pytest.raises(ValueError, match=match):
        tb.Arm(urdf, "hand")


def test_bad_urdf_file_is_refused(tmp_path):
    path = tmp_path / "nan.urdf"
    path.write_text(_broken('<origin xyz="0 0 0.1"', '<origin xyz="0 0 nan"'))
    with pytest.raises(ValueError, match=r"joint 'j1' has a non-finite <origin xyz>: \[0.0, 0.0, nan\]"):
        tb.Arm.from_urdf(path, "hand")
    with pytest.raises(ValueError, match=r"joint 'j1' has a non-finite <origin xyz>"):
        Chain.from_urdf(path.read_text(), "hand")


def test_end_link_must_be_reached_from_root_link():
    with pytest.raises(
        ValueError,
        match=r"end_link 'link1' is not reached from root_link 'link3': the links above 'link1' are link1 <- base",
    ):
        tb.Arm.from_urdf(BOX_ARM_URDF, "link1", root_link="link3")
    side = _broken('<parent link="link3"/><child link="hand"/>', '<parent link="link1"/><child link="hand"/>')
    with pytest.raises(ValueError, match=r"end_link 'hand' is not reached from root_link 'link2'"):
        tb.Arm.from_urdf(side, "hand", root_link="link2")
    # from the middle of the chain it is fine
    arm = tb.Arm.from_urdf(BOX_ARM_URDF, "hand", root_link="link1")
    assert arm.joint_names == ["j2", "j3"] and arm.chain.frame_names[0] == "link1"


def test_unconnected_end_link_and_no_joints():
    lonely = _broken('<link name="hand"/>', '<link name="hand"/><link name="lonely"/>')
    with pytest.raises(ValueError, match=r"end_link 'lonely' is not connected to the tree of root link 'base'"):
        tb.Arm.from_urdf(lonely, "lonely")
    with pytest.raises(ValueError, match=r"the URDF has no joints"):
        tb.Arm.from_urdf('<robot name="r"><link name="tip"/></robot>', "tip")
    with pytest.raises(ValueError, match=r"the chain from the root to 'base' has no movable joint"):
        tb.Arm.from_urdf(BOX_ARM_URDF, "base")


def test_a_nan_in_an_unused_arm_part_is_still_refused():
    """Numbers are checked everywhere: a second tree, a visual, the prismatic arm's joints."""
    visual = _broken(
        '<link name="hand"/>',
        '<link name="hand"><visual><origin xyz="0 nan 0"/><geometry><sphere radius="0.1"/></geometry></visual></link>',
    )
    with pytest.raises(ValueError, match=r"link 'hand' has a non-finite <visual><origin xyz>"):
        tb.Arm.from_urdf(visual, "hand")
    tele = _broken(
        '<origin xyz="0.3 0 0.2" rpy="0 0.4 0"/>', '<origin xyz="0.3 0 0.2" rpy="0 nan 0"/>', PRISMATIC_ARM_URDF
    )
    with pytest.raises(ValueError, match=r"joint 'extend' has a non-finite <origin rpy>"):
        tb.Arm.from_urdf(tele, "tip")
