"""The model's side of issue 21: inertia tensors no rigid body has, URDF entities, MuJoCo's warnings,
the lattice's inputs, devices and the size of a URDF."""

from __future__ import annotations

import math
import time

import mujoco
import pytest
import torch
from arms import BOX_ARM_URDF

import torch_ballistic as tb
from torch_ballistic import robots
from torch_ballistic.chain import MAX_CHAIN_LINKS, MAX_URDF_LINKS, MAX_URDF_SIZE, Chain, read_urdf, serial_urdf
from torch_ballistic.lattice import ExtendedKohonenMap
from torch_ballistic.plants import MujocoPlant

F64 = torch.float64
LINK1_INERTIA = '<inertia ixx="0.021" ixy="0.002" ixz="-0.001" iyy="0.019" iyz="0.0015" izz="0.008"/>'


def _with_link1_inertia(inertia: str) -> str:
    assert LINK1_INERTIA in BOX_ARM_URDF
    return BOX_ARM_URDF.replace(LINK1_INERTIA, inertia)


def _box_configurations(n: int) -> torch.Tensor:
    g = torch.Generator().manual_seed(3)
    lo, hi = torch.tensor([-2.0, 0.3, -1.8], dtype=F64), torch.tensor([2.0, 1.2, -0.4], dtype=F64)
    return lo + (hi - lo) * torch.rand(n, 3, generator=g, dtype=F64)


# ------------------------------------------------------------------ 7b: the triangle inequality
@pytest.mark.parametrize(
    "inertia, moments",
    [
        ('<inertia ixx="0.01" ixy="0" ixz="0" iyy="0.01" iyz="0" izz="0.05"/>', "0.01, 0.01, 0.05"),
        # diagonal entries that satisfy it, principal moments (0.1, 1, 1.9) that do not
        ('<inertia ixx="1" ixy="0.9" ixz="0" iyy="1" iyz="0" izz="1"/>', "0.1, 1, 1.9"),
    ],
)
def test_inertia_that_breaks_the_triangle_inequality_is_refused(inertia, moments):
    urdf = _with_link1_inertia(inertia)
    message = rf"link 'link1' has an inertia tensor whose principal moments {moments} \[kg·m²\] break the triangle"
    with pytest.raises(ValueError, match=message):
        Chain.from_urdf(urdf, "hand")
    with pytest.raises(ValueError, match=message):
        tb.Arm.from_urdf(urdf, "hand")


@pytest.mark.parametrize(
    "inertia",
    [
        '<inertia ixx="0.01" ixy="0" ixz="0" iyy="0.04" iyz="0" izz="0.05"/>',  # a flat plate: I1 + I2 = I3
        '<inertia ixx="0" ixy="0" ixz="0" iyy="0.02" iyz="0" izz="0.02"/>',  # a thin rod
        '<inertia ixx="0" ixy="0" ixz="0" iyy="0" iyz="0" izz="0"/>',  # a point mass
    ],
)
def test_inertia_on_the_triangle_inequalitys_edge_is_taken(inertia):
    Chain.from_urdf(_with_link1_inertia(inertia), "hand")


@pytest.mark.parametrize("name", ["ur5", "panda"])
def test_the_robot_files_pass_the_inertia_checks(name):
    try:
        path = robots.robot_file(name)
    except robots.MissingRobotData:
        pytest.skip("example-robot-data is not installed (the extra: pip install -e '.[robots]')")
    end = {"ur5": "tool0", "panda": "panda_hand"}[name]
    assert Chain.from_urdf(read_urdf(path), end).n_joints in (6, 7)


# ------------------------------------------------------------------ 13: internal DTD entities
def _with_entities(text: str) -> str:
    """BOX_ARM_URDF with an internal DTD whose entities stand for an origin, a mass and an inertia."""
    body = text.split("?>", 1)[1]
    replaced = (
        body.replace('<origin xyz="0.6 0 0" rpy="0 0.3 0"/>', '<origin xyz="&reach; 0 0" rpy="0 &tilt; 0"/>')
        .replace('<mass value="1.5"/>', '<mass value="&m2;"/>')
        .replace(LINK1_INERTIA, "&inertia1;")
    )
    assert replaced.count("&") == 4
    dtd = (
        '<!DOCTYPE robot [\n  <!ENTITY reach "0.6">\n  <!ENTITY tilt "0.3">\n  <!ENTITY m2 "1.5">\n'
        f"  <!ENTITY inertia1 '{LINK1_INERTIA}'>\n]>"
    )
    return '<?xml version="1.0" encoding="utf-8"?>\n' + dtd + replaced


def test_internal_entities_are_expanded_for_the_arm_and_for_mujoco(tmp_path):
    path = tmp_path / "entities.urdf"
    path.write_bytes(_with_entities(BOX_ARM_URDF).encode("utf-8"))
    arm, plain = tb.Arm.from_urdf(path, "hand"), tb.Arm.from_urdf(BOX_ARM_URDF, "hand")
    assert "<!DOCTYPE" not in arm.model_urdf and "&" not in arm.model_urdf
    assert arm.chain.bodies == plain.chain.bodies
    theta = _box_configurations(8)
    assert torch.equal(arm.frames(theta)[1], plain.frames(theta)[1])
    assert torch.equal(arm.mass_matrix(theta), plain.mass_matrix(theta))
    tau = 0.01 * torch.ones(8, 3, dtype=F64)
    assert torch.equal(MujocoPlant(arm).pulse(theta, tau), MujocoPlant(plain).pulse(theta, tau))


@pytest.mark.parametrize(
    "dtd, message",
    [
        ('<!DOCTYPE robot [<!ENTITY reach SYSTEM "{file}">]>', r"declares the external entity 'reach' \(SYSTEM"),
        ('<!DOCTYPE robot [<!ENTITY % defs SYSTEM "{file}"> %defs;]>', r"external parameter entity 'defs'"),
        ('<!DOCTYPE robot SYSTEM "{file}">', r"<!DOCTYPE robot> names the external DTD SYSTEM"),
        ('<!DOCTYPE robot PUBLIC "-//x//robot" "http://example.com/robot.dtd">', r"external DTD PUBLIC '-//x//robot'"),
    ],
)
def test_external_entities_and_dtds_are_refused(tmp_path, dtd, message):
    secret = tmp_path / "secret.txt"
    secret.write_text("0.6")
    body = BOX_ARM_URDF.split("?>", 1)[1].replace('xyz="0.6 0 0"', 'xyz="&reach; 0 0"')
    urdf = dtd.format(file=secret.as_uri()) + body
    for build in (lambda: tb.Arm(urdf, "hand"), lambda: Chain.from_urdf(urdf, "hand")):
        with pytest.raises(ValueError, match=message):
            build()


# ------------------------------------------------------------------ 15: MuJoCo's warnings
def test_an_unstable_mujoco_plant_reads_nan_quietly(tmp_path, monkeypatch, capfd):
    monkeypatch.chdir(tmp_path)
    before = mujoco.get_mju_user_warning()
    plant = MujocoPlant(tb.Arm.default(), pulse_duration=1e-300)
    theta = torch.tensor([[0.3, 0.4, -0.9]], dtype=F64)
    tau = torch.ones(1, 3, dtype=F64)
    for _ in range(3):  # every unstable command reads NaN, not only the first on this MjData
        assert plant.pulse(theta, tau).isnan().all()
    assert plant.pulse(theta.expand(70, 3), tau.expand(70, 3)).isnan().all()  # MuJoCo's threads
    out, err = capfd.readouterr()
    assert "unstable" not in out + err and not out and not err
    assert not list(tmp_path.iterdir())  # no MUJOCO_LOG.TXT
    assert mujoco.get_mju_user_warning() is before


def test_a_trainer_on_an_unstable_plant_marks_the_member_diverged_quietly(tmp_path, monkeypatch, capfd):
    monkeypatch.chdir(tmp_path)
    cfg = tb.config_for("gravity", trials=5, pulse_duration=1e-300, shape=(4, 6), n_directions=8, plant_directions=4)
    trainer = tb.Trainer(cfg)
    trainer.run()
    assert trainer.diverged.all()
    out, err = capfd.readouterr()
    assert "Nan, Inf or huge value" not in out + err and len((out + err).splitlines()) < 5
    assert not list(tmp_path.iterdir())


# ------------------------------------------------------------------ 16e: the lattice's inputs
def _lattice(ensemble):
    lat = ExtendedKohonenMap((3, 4), ensemble=ensemble)
    g = torch.Generator().manual_seed(0)
    lat.w.copy_(torch.rand(lat.w.shape, generator=g, dtype=F64))
    lat.A.copy_(torch.rand(lat.A.shape, generator=g, dtype=F64))
    return lat


@pytest.mark.parametrize("path", ["compiled", "torch"])
@pytest.mark.parametrize("ensemble", [None, 2])
@pytest.mark.parametrize("bad", [math.nan, math.inf])
@pytest.mark.parametrize("batch", [(), (5,)])
def test_forward_refuses_non_finite_velocities(path, ensemble, bad, batch):
    lat = _lattice(ensemble)
    lead = () if ensemble is None else (ensemble,)
    theta = torch.full((*batch, *lead, 3), 0.5, dtype=F64)
    u = torch.ones(*batch, *lead, 3, dtype=F64)
    u[(..., 1)] = bad
    lat.compiled = path == "compiled"
    with pytest.raises(ValueError, match=r"u must be finite; got \d+ non-finite value"):
        lat(theta, u)
    assert lat(theta, torch.ones_like(u)).isfinite().all()


@pytest.mark.parametrize("path", ["compiled", "torch"])
@pytest.mark.parametrize("ensemble", [None, 2])
def test_forward_refuses_batch_shapes_that_do_not_broadcast(path, ensemble):
    lat = _lattice(ensemble)
    lead = () if ensemble is None else (ensemble,)
    theta = torch.full((5, *lead, 3), 0.5, dtype=F64)
    u = torch.ones(4, *lead, 3, dtype=F64)
    lat.compiled = path == "compiled"
    with pytest.raises(ValueError, match=r"batch shapes.* of theta and u must broadcast; got theta of shape \(5,"):
        lat(theta, u)
    assert lat(theta, u[:1]).shape == (5, *lead, 3)  # a batch of 1 broadcasts


# ------------------------------------------------------------------ 16f: devices
def _unavailable() -> list[tuple[str, str]]:
    cases = [
        ("tpu", r"device 'tpu' is not a torch device; use"),
        ("mps", r"device 'mps' is not available here: this package runs on the CPU and on CUDA devices"),
        ("cpu:1", r"device 'cpu:1' is not available here \(the CPU has no index 1\); use 'cpu'"),
    ]
    if torch.cuda.is_available():
        n = torch.cuda.device_count()
        cases.append((f"cuda:{n}", rf"device 'cuda:{n}' is not available here \(this machine has {n} CUDA devices\)"))
    else:
        cases.append(("cuda", r"device 'cuda' is not available here \(CUDA is not\); use 'cpu'"))
    return cases


@pytest.mark.parametrize("device, message", _unavailable())
def test_a_device_this_machine_lacks_is_refused_first(device, message):
    with pytest.raises(ValueError, match=message):
        tb.Arm("<robot not even a URDF", device=device)  # the device is checked before anything else
    with pytest.raises(ValueError, match=message):
        tb.Arm.default(device=device)
    with pytest.raises(ValueError, match=message):
        ExtendedKohonenMap((3, 4), device=device)


def test_available_devices_are_taken():
    assert tb.Arm.default(device=torch.device("cpu")).device == torch.device("cpu")
    assert ExtendedKohonenMap((3, 4), device="cpu").device == torch.device("cpu")
    with pytest.raises(TypeError, match="device must be a torch.device or a str"):
        tb.Arm.default(device=1.5)


# ------------------------------------------------------------------ 17: the size of a URDF
_INERTIAL = (
    '<inertial><mass value="0.1"/><inertia ixx="1e-4" ixy="0" ixz="0" iyy="1e-4" iyz="0" izz="1e-4"/></inertial>'
)


def _long_chain(n: int) -> str:
    parts = ['<robot name="long">', '<link name="l0"/>']
    for i in range(1, n):
        parts.append(f'<link name="l{i}">{_INERTIAL}</link>')
        parts.append(
            f'<joint name="j{i}" type="revolute"><parent link="l{i - 1}"/><child link="l{i}"/>'
            '<origin xyz="0 0 0.01"/><axis xyz="0 1 0"/></joint>'
        )
    return "\n".join([*parts, "</robot>"])


def test_a_urdf_of_20000_links_is_refused_at_once(tmp_path):
    urdf = _long_chain(20_000)
    t0 = time.perf_counter()
    with pytest.raises(ValueError, match=rf"the URDF has more than {MAX_URDF_LINKS} links; at most"):
        tb.Arm(urdf, "l19999")
    with pytest.raises(ValueError, match=rf"more than {MAX_URDF_LINKS} links"):
        Chain.from_urdf(urdf, "l19999")
    assert time.perf_counter() - t0 < 1.0


def test_a_urdf_beyond_the_size_limit_is_refused_before_it_is_read(tmp_path):
    big = b'<robot name="big">' + b" " * MAX_URDF_SIZE + b"</robot>"
    with pytest.raises(
        ValueError, match=rf"the URDF bytes: {len(big)} bytes, more than the {MAX_URDF_SIZE} a URDF may have"
    ):
        read_urdf(big)
    path = tmp_path / "big.urdf"
    path.write_bytes(big)
    with pytest.raises(ValueError, match=r"the URDF file .*big.urdf': \d+ bytes, more than"):
        tb.Arm.from_urdf(path)
    with pytest.raises(ValueError, match=r"the URDF text: \d+ characters, more than"):
        Chain.from_urdf(big.decode())


def test_a_chain_beyond_the_length_limit_is_refused():
    n = MAX_CHAIN_LINKS + 1
    with pytest.raises(ValueError, match=rf"the chain from the root to 'l{n - 1}' has {n} links; at most"):
        tb.Arm(_long_chain(n), f"l{n - 1}")


def test_pytorch_kinematics_is_given_the_chain_alone():
    side = "".join(
        f'<link name="side{i}"/><joint name="side_joint{i}" type="fixed"><parent link="link3"/>'
        f'<child link="side{i}"/></joint>'
        for i in range(50)
    )
    urdf = BOX_ARM_URDF.replace("</robot>", side + "</robot>")
    links = ["base", "link1", "link2", "link3", "hand"]
    serial = serial_urdf(urdf, links)
    assert "side" not in serial and all(f'name="{link}"' in serial for link in links)
    assert serial_urdf(BOX_ARM_URDF, links) is BOX_ARM_URDF
    arm, plain = tb.Arm(urdf, "hand"), tb.Arm(BOX_ARM_URDF, "hand")
    theta = _box_configurations(4)
    assert torch.equal(arm.frames(theta)[0], plain.frames(theta)[0])
