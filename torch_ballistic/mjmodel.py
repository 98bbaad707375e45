"""The MuJoCo model of an arm, built by MuJoCo from the arm's URDF, and its quiet warnings.

What :class:`~torch_ballistic.plants.MujocoPlant` simulates (docs/science.md §6):
:func:`mujoco_model` (also importable from :mod:`torch_ballistic.plants`) and the warning handler
the plant sets while it simulates.
"""

from __future__ import annotations

import contextlib
import ctypes
import glob
import os
import threading
from typing import TYPE_CHECKING

import numpy as np

if TYPE_CHECKING:
    from .arm import Arm

__all__ = ["NEGLIGIBLE", "mujoco_model"]

NEGLIGIBLE = 1e-9
"""Mass [kg] and principal moments of inertia [kg·m²] given to MuJoCo bodies that have
none (point masses, massless links): MuJoCo needs them positive. Their effect on the
readings is of this relative order."""

_quiet = {"depth": 0, "saved": None, "timer": None, "callback": None}
_quiet_lock = threading.Lock()
_timer_slot: list = []  # [the ctypes view of MuJoCo's ``mjcb_time``, or None where it cannot be found]


def _library(mujoco) -> ctypes.CDLL:
    """MuJoCo's C library as the Python bindings load it (the same file, so the same process-wide state)."""
    folder = os.path.dirname(mujoco.__file__)
    found = sorted(glob.glob(os.path.join(folder, "libmujoco.so*"))) or glob.glob(os.path.join(folder, "*.dylib"))
    if not found:
        raise OSError(f"no libmujoco beside the mujoco bindings in {folder}")
    return ctypes.CDLL(found[0])


def _timer(mujoco) -> ctypes.c_void_p | None:
    """MuJoCo's process-wide timer callback ``mjcb_time`` (a C function pointer, as a ctypes
    variable in its library), or None where the library or the symbol cannot be found (the
    timers are then left as they are)."""
    if not _timer_slot:
        try:
            _timer_slot.append(ctypes.c_void_p.in_dll(_library(mujoco), "mjcb_time"))
        except Exception:  # (no library beside the bindings, no such symbol, bindings without a file)
            _timer_slot.append(None)
    return _timer_slot[0]


def _ignore_warning(message: str) -> None:
    """MuJoCo's warning handler while a plant simulates: nothing printed, nothing logged."""


@contextlib.contextmanager
def _quiet_mujoco(mujoco):
    """Within it, MuJoCo's warnings (``mju_warning``: "Nan, Inf or huge value in QACC …") are
    neither printed nor appended to ``MUJOCO_LOG.TXT`` in the current directory, and MuJoCo's
    profiling timers (``MjData.timer``) are not kept.

    The MuJoCo plant reads an unstable motion from the simulation itself (a NaN reading, which
    the trainer takes as a diverged member), so the warning says nothing new, and an unstable
    command would print it once per reading. The timers: MuJoCo 4.1's bindings set a clock
    (``mjcb_time``) as they are imported, and MuJoCo reads it about 25 times in each of the 65
    ``mj_forward`` of a reading: 40 % of the reading here (116 → 68 µs, our measurement). They
    only fill ``MjData.timer``, and no reading depends on them (the same bits,
    tests/test_plants.py). Both are process-wide: they are set when the first block (of any
    thread) begins and the ones before are restored when the last ends, so MuJoCo used elsewhere
    in the process meanwhile keeps no timers either (and a step running elsewhere as the last
    block ends times nonsense). A clock set meanwhile (``mujoco.set_mjcb_time``) is left as set.
    """
    with _quiet_lock:
        if _quiet["depth"] == 0:
            slot = _timer(mujoco)  # (found before anything is changed)
            _quiet["saved"] = mujoco.get_mju_user_warning()
            mujoco.set_mju_user_warning(_ignore_warning)
            if slot is not None:
                _quiet["callback"] = mujoco.get_mjcb_time()
                _quiet["timer"], slot.value = slot.value, None
        _quiet["depth"] += 1
    try:
        yield
    finally:
        with _quiet_lock:
            _quiet["depth"] -= 1
            if _quiet["depth"] == 0:
                mujoco.set_mju_user_warning(_quiet["saved"])
                slot = _timer(mujoco)
                if slot is not None and slot.value is None and mujoco.get_mjcb_time() is _quiet["callback"]:
                    slot.value = _quiet["timer"]  # (not where someone set a clock of their own meanwhile)
                _quiet.update(saved=None, timer=None, callback=None)


def _urdf_root(urdf: str) -> str:
    """The URDF's root link: the link that is no joint's child."""
    import xml.etree.ElementTree as ET

    robot = ET.fromstring(urdf)
    children = {j.find("child").get("link") for j in robot.iter("joint") if j.find("child") is not None}
    roots = [link.get("name") for link in robot.iter("link") if link.get("name") not in children]
    return roots[0] if roots else ""


def mujoco_model(arm: Arm, timestep: float, compensate_gravity: bool = False):
    """A MuJoCo model of the arm, built by MuJoCo from the arm's URDF.

    Bodies without mass or inertia get ``NEGLIGIBLE`` ones (1e-9); geoms are dropped,
    joint damping, friction, armature and stiffness set to 0 (the torch model has
    none), and contacts and joint limits disabled (the arm moves freely through the air), and
    without gravity compensation MuJoCo's springs and dampers too (none is left);
    gravity is the arm's; RK4 with the given step; a site at the end link's origin
    carries a velocity sensor (``framelinvel``, world frame). With ``compensate_gravity``
    every body's weight is cancelled by MuJoCo's gravity compensation (``gravcomp``), as a
    robot's own controller adds g(θ) to every command. Returns
    (model, qpos addresses, dof addresses) with the addresses in the arm's joint order.
    """
    import mujoco

    root = _urdf_root(arm.model_urdf)
    if arm.root_link not in ("", root):
        raise ValueError(
            f"the MuJoCo plant simulates the whole URDF from its root link {root!r}, in that link's frame; this "
            f"arm's chain starts at {arm.root_link!r}: give the arm the URDF's root (root_link={root!r}) or a URDF "
            "of the chain alone"
        )
    spec = mujoco.MjSpec.from_string(arm.model_urdf)
    for joint in spec.joints:  # the torch model has none of these: neither may MuJoCo
        joint.damping = np.zeros_like(np.asarray(joint.damping, dtype=float))
        joint.stiffness = np.zeros_like(np.asarray(joint.stiffness, dtype=float))
        joint.frictionloss = 0.0
        joint.armature = 0.0
    for geom in list(spec.geoms):
        spec.delete(geom)
    for mesh in list(spec.meshes):
        spec.delete(mesh)
    spec.compiler.inertiafromgeom = mujoco.mjtInertiaFromGeom.mjINERTIAFROMGEOM_FALSE
    end = None
    for body in spec.bodies[1:]:  # [0] is the world
        body.explicitinertial = True
        body.mass = max(float(body.mass), NEGLIGIBLE)
        if np.isnan(body.fullinertia[0]):
            body.inertia = np.maximum(np.asarray(body.inertia, dtype=float), NEGLIGIBLE)
        else:
            full = np.array(body.fullinertia, dtype=float)
            full[:3] = np.maximum(full[:3], NEGLIGIBLE)
            body.fullinertia = full
        if compensate_gravity:
            body.gravcomp = 1.0  # the robot's model compensation: each body's weight cancelled at every step
        if body.name == arm.end_link:
            end = body
    if end is None:
        raise ValueError(f"MuJoCo found no body {arm.end_link!r} (the arm's end link) in the URDF")
    end.add_site(name="torch_ballistic_tip")
    spec.add_sensor(
        name="torch_ballistic_tip_velocity",
        type=mujoco.mjtSensor.mjSENS_FRAMELINVEL,
        objtype=mujoco.mjtObj.mjOBJ_SITE,
        objname="torch_ballistic_tip",
    )
    spec.option.integrator = mujoco.mjtIntegrator.mjINT_RK4
    spec.option.timestep = timestep
    spec.option.gravity = [float(x) for x in arm.gravity.tolist()]
    off = ["mjDSBL_CONTACT", "mjDSBL_LIMIT", "mjDSBL_CONSTRAINT", "mjDSBL_ACTUATION", "mjDSBL_WARMSTART"]
    if not compensate_gravity:  # none is left (zeroed above): MuJoCo skips its passive forces then, 7 % of a
        off += ["mjDSBL_SPRING", "mjDSBL_DAMPER"]  # reading here, the same bits; gravcomp is one of them, kept
    for flag in off:
        spec.option.disableflags |= int(getattr(mujoco.mjtDisableBit, flag))
    model = spec.compile()
    names = [model.joint(j).name for j in range(model.njnt)]
    extra = sorted(set(names) - set(arm.joint_names))
    if extra:
        raise ValueError(
            f"the URDF has movable joints {extra} outside the arm's chain {arm.joint_names}; "
            "the MuJoCo plant simulates the whole URDF, so it needs a URDF of the chain alone"
        )
    ids = [names.index(j) for j in arm.joint_names]
    return model, np.array([model.jnt_qposadr[i] for i in ids]), np.array([model.jnt_dofadr[i] for i in ids])
