"""Real URDF files: reading, locking the joints off the chain, payload, limits; M, g and J against MuJoCo.

MuJoCo builds its model from the original robot files (fingers as joints, meshes
and geoms deleted), so it checks the locking and the payload independently.
"""

from __future__ import annotations

import math
import re
import xml.etree.ElementTree as ET
from importlib import resources

import mujoco
import numpy as np
import pytest
import torch

import torch_ballistic as tb
from torch_ballistic.chain import Body, Chain, locked_urdf, read_urdf
from torch_ballistic.robots import MissingRobotData, robot_file

F64 = torch.float64
FINGERS = ("panda_finger_joint1", "panda_finger_joint2")


def _robot_file(name: str) -> str:
    try:
        return robot_file(name)
    except MissingRobotData as exc:
        pytest.skip(str(exc))


def _rpy(r: float, p: float, y: float) -> np.ndarray:
    """URDF roll-pitch-yaw: Rz(y) Ry(p) Rx(r)."""
    cr, sr, cp, sp, cy, sy = math.cos(r), math.sin(r), math.cos(p), math.sin(p), math.cos(y), math.sin(y)
    return np.array([
        [cy * cp, cy * sp * sr - sy * cr, cy * sp * cr + sy * sr],
        [sy * cp, sy * sp * sr + cy * cr, sy * sp * cr - cy * sr],
        [-sp, cp * sr, cp * cr],
    ])  # fmt: skip


# ------------------------------------------------------------------ MuJoCo
def _mujoco(text: str, end_link: str):
    """MuJoCo's model of URDF text: geoms and meshes deleted, no armature or damping, a site at the end link."""
    spec = mujoco.MjSpec.from_string(re.sub(r"\A\s*<\?xml[^>]*\?>", "", text))
    for geom in list(spec.geoms):
        spec.delete(geom)
    for mesh in list(spec.meshes):
        spec.delete(mesh)
    spec.compiler.inertiafromgeom = mujoco.mjtInertiaFromGeom.mjINERTIAFROMGEOM_FALSE
    for joint in spec.joints:
        joint.armature = 0.0
        joint.damping = np.zeros_like(np.asarray(joint.damping, dtype=float))
    spec.body(end_link).add_site(name="tip")
    return spec.compile()


def _full_mass_matrix(model, data) -> np.ndarray:
    M = np.zeros((model.nv, model.nv))
    try:
        mujoco.mj_fullM(model, data, M)
    except TypeError:  # MuJoCo 3: mj_fullM(m, dst, qM)
        mujoco.mj_fullM(model, M, data.qM)
    return M


def _errors_against_mujoco(arm: tb.Arm, text: str, held: dict[str, float], seed: int = 0) -> np.ndarray:
    """Largest relative errors (M, g, J) of the arm against MuJoCo's model of ``text`` at 4 random
    configurations, MuJoCo's other joints at ``held``."""
    model = _mujoco(text, arm.end_link)
    data = mujoco.MjData(model)
    qadr = [int(model.joint(name).qposadr[0]) for name in arm.joint_names]
    dadr = [int(model.joint(name).dofadr[0]) for name in arm.joint_names]
    generator = torch.Generator().manual_seed(seed)
    errors = []
    for _ in range(4):
        theta = (2 * torch.rand(arm.n_joints, generator=generator, dtype=F64) - 1) * 2.5
        data.qpos[:] = 0.0
        data.qvel[:] = 0.0
        data.qpos[qadr] = theta.numpy()
        for name, value in held.items():
            data.qpos[model.joint(name).qposadr[0]] = value
        mujoco.mj_forward(model, data)
        M = _full_mass_matrix(model, data)[np.ix_(dadr, dadr)]
        g = data.qfrc_bias[dadr]
        J = np.zeros((3, model.nv))
        mujoco.mj_jacSite(model, data, J, None, model.site("tip").id)
        J = J[:, dadr]
        mine = (arm.mass_matrix(theta).numpy(), arm.gravity_torque(theta).numpy(), arm.jacobian(theta).numpy())
        errors.append([np.abs(a - b).max() / np.abs(b).max() for a, b in zip(mine, (M, g, J), strict=True)])
    return np.max(errors, axis=0)


def _text(path: str) -> str:
    with open(path, "rb") as f:
        return f.read().decode("utf-8")


def test_ur5_matches_mujoco():
    path = _robot_file("ur5")
    arm = tb.Arm.from_urdf(path, "tool0")
    assert arm.n_joints == 6
    errors = _errors_against_mujoco(arm, _text(path), {})
    assert errors.max() <= 1e-9, errors


@pytest.mark.parametrize("finger", [0.0, 0.02])
def test_panda_matches_mujoco_with_locked_fingers(finger):
    path = _robot_file("panda")
    lock = dict.fromkeys(FINGERS, finger)
    arm = tb.Arm.from_urdf(path, "panda_hand", lock=lock)
    assert arm.n_joints == 7 and not set(FINGERS) & set(arm.joint_names)
    errors = _errors_against_mujoco(arm, _text(path), lock)
    assert errors.max() <= 1e-9, errors
    # the fingers are payload of the hand
    hand = [b for b in arm.chain.bodies if b.link == "panda_hand"]
    assert len(hand) == 1 and hand[0].frame == arm.chain.tip_frame and hand[0].mass == pytest.approx(0.73 + 0.03)


def test_robot_files_load_as_path_bytes_and_text():
    path = _robot_file("ur5")
    with open(path, "rb") as f:
        data = f.read()
    assert data.startswith(b'<?xml version="1.0" encoding="utf-8"?>')
    text = data.decode("utf-8")
    arms = [tb.Arm.from_urdf(source, "tool0") for source in (path, data, text)]
    theta = torch.tensor([0.1, -0.7, 1.1, 0.3, -0.4, 0.9], dtype=F64)
    for arm in arms:
        assert "<?xml" not in arm.urdf and "encoding" not in arm.urdf[:100]
        assert torch.equal(arm.mass_matrix(theta), arms[0].mass_matrix(theta))
        assert torch.equal(arm.jacobian(theta), arms[0].jacobian(theta))
    assert arms[0].chain.effort == (150.0, 150.0, 150.0, 28.0, 28.0, 28.0)
    assert arms[0].chain.lower[2] == -3.14159265359 and arms[0].chain.upper[0] == 6.28318530718
    # bodies without payload keep the URDF's own numbers
    upper_arm = [b for b in arms[0].chain.bodies if b.link == "upper_arm_link"][0]
    assert upper_arm.mass == 8.393 and upper_arm.com == (0.0, 0.0, 0.28)
    assert upper_arm.inertia == ((0.22689067591, 0.0, 0.0), (0.0, 0.22689067591, 0.0), (0.0, 0.0, 0.0151074))
    panda = tb.Arm.from_urdf(_robot_file("panda"), "panda_hand")
    assert panda.n_joints == 7 and panda.chain.effort == (87.0, 87.0, 87.0, 87.0, 12.0, 12.0, 12.0)
    assert panda.chain.lower[3] == -3.0718 and panda.chain.upper[3] == -0.0698


def test_the_panda_fingers_mimic():
    arm = tb.Arm.from_urdf(_robot_file("panda"), "panda_hand", lock={"panda_finger_joint1": 0.01})
    root = ET.fromstring(arm.model_urdf)
    origins = {j.get("name"): j.find("origin").get("xyz") for j in root.iter("joint") if j.get("name") in FINGERS}
    assert origins == {"panda_finger_joint1": "0.0 0.01 0.0584", "panda_finger_joint2": "0.0 -0.01 0.0584"}


# ------------------------------------------------------------------ reading
def test_read_urdf_decodes_and_drops_the_declaration(tmp_path):
    body = '<robot name="r"><!-- café --><link name="a"/></robot>'
    latin = ('<?xml version="1.0" encoding="ISO-8859-1"?>\n' + body).encode("latin-1")
    assert read_urdf(latin) == "\n" + body
    assert read_urdf(b"\xef\xbb\xbf" + body.encode("utf-8")) == body
    assert read_urdf(('<?xml version="1.0" encoding="utf-16"?>' + body).encode("utf-16")) == body
    assert read_urdf('<?xml version="1.0" encoding="utf-8"?>' + body) == body
    assert read_urdf(body) == body
    path = tmp_path / "r.urdf"
    path.write_bytes(latin)
    assert read_urdf(path) == read_urdf(str(path)) == "\n" + body
    with pytest.raises(ValueError, match="must be URDF text .* or the path of a URDF file"):
        read_urdf(str(tmp_path / "missing.urdf"))
    with pytest.raises(ValueError, match="urdf bytes must be URDF text"):
        read_urdf(b"hello")
    with pytest.raises(ValueError, match=r"the URDF bytes: not utf-8 text"):
        read_urdf(body.encode("latin-1"))
    with pytest.raises(ValueError, match="the XML declaration names the encoding 'nonsense-8'"):
        read_urdf(b'<?xml version="1.0" encoding="nonsense-8"?>' + body.encode())
    with pytest.raises(TypeError, match="urdf must be a str, bytes or a path, got int"):
        read_urdf(3)


def test_the_default_arm_is_unchanged():
    text = resources.files("torch_ballistic").joinpath("data", "ritter_arm.urdf").read_text("utf-8")
    assert locked_urdf(text, "tip") is text
    arm = tb.Arm.default()
    assert arm.model_urdf == arm.urdf
    zero = ((0.0, 0.0, 0.0),) * 3
    assert arm.chain.bodies == (
        Body(2, 1.0, (0.0, 0.0, 0.0), zero, "upper_arm"),
        Body(3, 1.0, (0.0, 0.0, 0.0), zero, "forearm"),
        Body(4, 1.0, (0.0, 0.0, 0.0), zero, "tip"),
    )
    assert arm.chain.effort == (math.inf,) * 3 and arm.chain.lower == (-math.inf,) * 3


# ------------------------------------------------------------------ locking
_ARM = """<robot name="small">
  <link name="base"/>
  <link name="link1">
    <inertial><origin xyz="0.01 0.02 0.2" rpy="0.1 0.2 -0.3"/><mass value="2.0"/>
      <inertia ixx="0.03" ixy="0.001" ixz="-0.002" iyy="0.025" iyz="0.0015" izz="0.01"/></inertial>
  </link>
  <link name="link2">
    <inertial><origin xyz="0.25 -0.01 0.02" rpy="-0.2 0.1 0.4"/><mass value="1.2"/>
      <inertia ixx="0.004" ixy="-0.0003" ixz="0.0002" iyy="0.03" iyz="0.0001" izz="0.031"/></inertial>
  </link>
  <link name="link3">
    <inertial><origin xyz="0.2 0.01 -0.01"/><mass value="0.7"/>
      <inertia ixx="0.002" ixy="0" ixz="0" iyy="0.012" iyz="0" izz="0.012"/></inertial>
  </link>
  <link name="hand"/>
  <link name="finger">
    <inertial><origin xyz="0.01 -0.02 0.03" rpy="0.4 -0.3 0.2"/><mass value="0.25"/>
      <inertia ixx="0.0004" ixy="0.00002" ixz="-0.00003" iyy="0.0003" iyz="0.00001" izz="0.0002"/></inertial>
  </link>
  <link name="camera">
    <inertial><origin xyz="0.03 0 0.02" rpy="0 0.3 0"/><mass value="0.4"/>
      <inertia ixx="0.001" ixy="0" ixz="0.0001" iyy="0.002" iyz="0" izz="0.0015"/></inertial>
  </link>
  <joint name="j1" type="revolute">
    <parent link="base"/><child link="link1"/><origin xyz="0 0 0.1"/><axis xyz="0 0 1"/>
    <limit effort="40" lower="-2.5" upper="2.5" velocity="3"/>
  </joint>
  <joint name="j2" type="revolute">
    <parent link="link1"/><child link="link2"/><origin xyz="0.02 0 0.4" rpy="0.3 0 0.1"/><axis xyz="0 1 0"/>
    <limit effort="30" velocity="3"/>
  </joint>
  <joint name="j3" type="continuous">
    <parent link="link2"/><child link="link3"/><origin xyz="0.5 0 0" rpy="0 0.2 0"/><axis xyz="0 1 0.1"/>
    <limit effort="20" lower="-1" upper="1" velocity="3"/>
  </joint>
  <joint name="hand_joint" type="fixed">
    <parent link="link3"/><child link="hand"/><origin xyz="0.4 0.02 0" rpy="0 0 0.3"/>
  </joint>
  <joint name="finger_joint" type="prismatic">
    <parent link="hand"/><child link="finger"/><origin xyz="0.05 0.01 0.02" rpy="0.5 -0.4 0.7"/><axis xyz="0 1 0"/>
    <limit effort="10" lower="0" upper="0.05" velocity="0.1"/>
  </joint>
  <joint name="camera_joint" type="revolute">
    <parent link="link2"/><child link="camera"/><origin xyz="0.1 0.05 0.03" rpy="-0.3 0.2 0.6"/><axis xyz="0 0 1"/>
    <limit effort="1" lower="-1" upper="1" velocity="1"/>
  </joint>
</robot>"""


def _merged_by_hand(finger: float, camera: float) -> str:
    """The small arm with finger and camera attached by fixed joints at the locked values."""
    offset = (np.array([0.05, 0.01, 0.02]) + _rpy(0.5, -0.4, 0.7) @ np.array([0.0, finger, 0.0])).tolist()
    urdf = _ARM.replace(
        '<joint name="finger_joint" type="prismatic">\n    <parent link="hand"/><child link="finger"/>'
        '<origin xyz="0.05 0.01 0.02" rpy="0.5 -0.4 0.7"/>',
        '<joint name="finger_joint" type="fixed">\n    <parent link="hand"/><child link="finger"/>'
        f'<origin xyz="{offset[0]!r} {offset[1]!r} {offset[2]!r}" rpy="0.5 -0.4 0.7"/>',
    )
    urdf = urdf.replace(
        '<joint name="camera_joint" type="revolute">\n    <parent link="link2"/><child link="camera"/>',
        '<joint name="camera_mount_joint" type="fixed">\n    <parent link="link2"/><child link="camera_mount"/>',
    )
    mount = f"""<link name="camera_mount"/><joint name="camera_joint" type="fixed">
    <parent link="camera_mount"/><child link="camera"/><origin rpy="0 0 {camera!r}"/></joint>"""
    assert urdf.count('type="fixed"') == 3
    return urdf.replace("</robot>", mount + "</robot>")


@pytest.mark.parametrize(("finger", "camera"), [(0.0, 0.0), (0.03, 0.4)])
def test_locked_joints_equal_a_urdf_merged_by_hand(finger, camera):
    lock = {"finger_joint": finger, "camera_joint": camera}
    arm = tb.Arm.from_urdf(_ARM, "hand", lock=lock)
    hand = tb.Arm.from_urdf(_merged_by_hand(finger, camera), "hand")
    assert arm.joint_names == hand.joint_names == ["j1", "j2", "j3"]
    assert [b.link for b in arm.chain.bodies] == ["link1", "link2", "link3", "hand"]  # the hand carries the finger
    assert Chain.from_urdf(_ARM, "hand", lock=lock).bodies == arm.chain.bodies
    theta = torch.tensor([[0.3, -0.8, 1.2], [-1.1, 0.4, -0.6], [2.0, 1.5, 0.2]], dtype=F64)
    for name in ("mass_matrix", "gravity_torque", "jacobian"):
        torch.testing.assert_close(getattr(arm, name)(theta), getattr(hand, name)(theta), rtol=1e-12, atol=1e-12)
    # and both as MuJoCo has them, from the URDF with the finger and the camera on their joints
    errors = _errors_against_mujoco(arm, _ARM, lock)
    assert errors.max() <= 1e-9, errors


_WITHOUT_DEFAULT = (
    "frame_names",
    "frame_joints",
    "joint_origins",
    "joint_names",
    "dof_frames",
    "revolute",
    "axes",
    "bodies",
    "body_mass",
    "body_com",
    "body_inertia",
)


def test_limits_of_the_chain():
    chain = tb.Arm.from_urdf(_ARM, "hand").chain
    assert chain.effort == (40.0, 30.0, 20.0)
    assert chain.lower == (-2.5, -math.inf, -math.inf) and chain.upper == (2.5, math.inf, math.inf)
    c = tb.Arm.default().chain
    fields = {name: getattr(c, name) for name in _WITHOUT_DEFAULT}
    direct = Chain(**fields)  # as code that predates the limits builds one
    assert direct.effort == (math.inf,) * 3 and direct.lower == (-math.inf,) * 3 and direct.upper == (math.inf,) * 3
    with pytest.raises(ValueError, match=r"Chain: effort needs 3 numbers"):
        Chain(**fields, effort=(1.0, 2.0))
    with pytest.raises(ValueError, match=r"Chain: effort limits must be >= 0 and lower <= upper"):
        Chain(**fields, lower=(0.0, 0.0, 1.0), upper=(1.0, 1.0, 0.0))
    with pytest.raises(ValueError, match=r"joint 'j1' has <limit effort=40.0 lower=2.5 upper=-2.5>"):
        tb.Arm.from_urdf(_ARM.replace('lower="-2.5" upper="2.5"', 'lower="2.5" upper="-2.5"'), "hand")


def test_lock_refuses_what_it_cannot_lock():
    refused = r"lock names 'thumb', which is not a joint of the URDF; .* are \['finger_joint', 'camera_joint'\]"
    with pytest.raises(ValueError, match=refused):
        tb.Arm.from_urdf(_ARM, "hand", lock={"thumb": 0.0})
    with pytest.raises(ValueError, match=r"lock names 'j2', which is a joint of the chain from the root to 'hand'"):
        tb.Arm.from_urdf(_ARM, "hand", lock={"j2": 0.1})
    with pytest.raises(ValueError, match=r"lock names 'hand_joint', which is a fixed joint"):
        tb.Arm.from_urdf(_ARM, "hand", lock={"hand_joint": 0.0})
    with pytest.raises(ValueError, match=r"lock value of joint 'finger_joint' is nan; it must be finite"):
        tb.Arm.from_urdf(_ARM, "hand", lock={"finger_joint": math.nan})
    # the finger's own chain: the finger joint is the arm's, the camera stays locked
    arm = tb.Arm.from_urdf(_ARM, "finger", lock={"camera_joint": 0.2})
    assert arm.joint_names == ["j1", "j2", "j3", "finger_joint"] and arm.chain.effort[-1] == 10.0


def test_floating_and_planar_joints_only_off_the_chain():
    for kind in ("floating", "planar"):
        on_chain = _ARM.replace('name="j3" type="continuous"', f'name="j3" type="{kind}"')
        with pytest.raises(ValueError, match=rf"joint 'j3' on the chain from the root to 'hand' is of type '{kind}'"):
            tb.Arm.from_urdf(on_chain, "hand")
        off_chain = _ARM.replace('name="camera_joint" type="revolute"', f'name="camera_joint" type="{kind}"')
        arm = tb.Arm.from_urdf(off_chain, "hand")
        reference = tb.Arm.from_urdf(_ARM, "hand")  # the camera locked at 0: the same pose
        theta = torch.tensor([0.3, -0.8, 1.2], dtype=F64)
        torch.testing.assert_close(arm.mass_matrix(theta), reference.mass_matrix(theta), rtol=1e-14, atol=0)
        assert 'type="fixed"' in re.search(r'<joint name="camera_joint"[^>]*>', arm.model_urdf).group()
        with pytest.raises(ValueError, match=rf"lock names 'camera_joint', which is a {kind} joint"):
            tb.Arm.from_urdf(off_chain, "hand", lock={"camera_joint": 0.0})
    for kind, match in (("unknown", r"joint 'j3' is of type 'unknown'"), ("ball", r"Invalid joint type: ball")):
        with pytest.raises(ValueError, match=match):
            tb.Arm.from_urdf(_ARM.replace('name="j3" type="continuous"', f'name="j3" type="{kind}"'), "hand")


def _two_fingers(mimic: str) -> str:
    second = """<link name="finger2"><inertial><origin xyz="0 0 0.01"/><mass value="0.5"/>
      <inertia ixx="0" ixy="0" ixz="0" iyy="0" iyz="0" izz="0"/></inertial></link>
      <joint name="finger2_joint" type="prismatic"><parent link="hand"/><child link="finger2"/>
      <origin xyz="0 0 0.02"/><axis xyz="0 -1 0"/><limit effort="10" lower="0" upper="0.05" velocity="0.1"/>
      MIMIC</joint>""".replace("MIMIC", mimic)
    one = _ARM.replace('xyz="0.05 0.01 0.02" rpy="0.5 -0.4 0.7"', 'xyz="0 0 0.02"')  # the finger joint's origin
    one = one.replace('"0.01 -0.02 0.03" rpy="0.4 -0.3 0.2"/><mass value="0.25"', '"0 0 0.01"/><mass value="0.5"')
    return one.replace("</robot>", second + "</robot>")


def _hand_com_y(arm: tb.Arm) -> float:
    hand = [b for b in arm.chain.bodies if b.link == "hand"]
    assert len(hand) == 1 and hand[0].mass == pytest.approx(1.0)
    return hand[0].com[1]


def test_a_mimic_joint_follows_its_master():
    urdf = _two_fingers('<mimic joint="finger_joint"/>')
    # finger 2 at +0.02 along −y, finger 1 at +0.02 along +y: the hand's centre of mass stays at y = 0
    assert _hand_com_y(tb.Arm.from_urdf(urdf, "hand", lock={"finger_joint": 0.02})) == pytest.approx(0.0, abs=1e-15)
    # named in lock, it does not follow
    alone = tb.Arm.from_urdf(urdf, "hand", lock={"finger_joint": 0.02, "finger2_joint": 0.0})
    assert _hand_com_y(alone) == pytest.approx(0.01, abs=1e-15)
    scaled = _two_fingers('<mimic joint="finger_joint" multiplier="-2" offset="0.01"/>')
    arm = tb.Arm.from_urdf(scaled, "hand", lock={"finger_joint": 0.02})  # finger 2 at −0.03 along −y: +0.03
    assert _hand_com_y(arm) == pytest.approx((0.02 + 0.03) / 2, abs=1e-15)
    assert "<mimic" not in arm.model_urdf
    # on the chain, or off it following a chain joint
    with pytest.raises(ValueError, match=r"joint 'finger2_joint' on the chain from the root to 'finger2' mimics"):
        tb.Arm.from_urdf(urdf, "finger2")
    follows = r"joint 'finger2_joint' \(off the chain, locked\) mimics joint 'finger_joint', which is on the chain"
    with pytest.raises(ValueError, match=follows):
        tb.Arm.from_urdf(urdf, "finger")
    assert tb.Arm.from_urdf(urdf, "finger", lock={"finger2_joint": 0.01}).n_joints == 4


def test_meshes_are_never_opened():
    mesh = '<geometry><mesh filename="package://nothing/mesh.stl"/></geometry>'
    hand = f'<link name="hand"><visual>{mesh}</visual><collision><origin xyz="0 0 0.123"/>{mesh}</collision></link>'
    urdf = _ARM.replace('<link name="hand"/>', hand)
    urdf = urdf.replace('<link name="base"/>', f'<link name="base"><visual>{mesh}</visual></link>')
    arm = tb.Arm.from_urdf(urdf, "hand")
    assert arm.n_joints == 3
    for tag in ("<visual", "<collision", "mesh", "<geometry"):
        assert tag not in arm.model_urdf and tag not in locked_urdf(urdf, "hand")
    model = mujoco.MjSpec.from_string(arm.model_urdf).compile()  # nothing left to load
    assert model.njnt == 3
    # a non-finite number in a visual is still refused
    with pytest.raises(ValueError, match=r"link 'hand' has a non-finite <collision><origin xyz>"):
        locked_urdf(urdf.replace('<origin xyz="0 0 0.123"/>', '<origin xyz="0 0 nan"/>'), "hand")
