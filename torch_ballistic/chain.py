"""The description of a serial arm as plain data, its kinematics, and the checks of a URDF.

- :class:`Chain`: what the physics needs to know about an arm, read once from
  the URDF: the frames of the serial chain (root first, end link last), the
  joint that moves each frame, joint origins and axes, which joints are
  revolute or prismatic, and the links' masses, centres of mass and inertia
  tensors.  Plain tuples and tensors, no pytorch-kinematics object.
- :func:`joint_axes`, :func:`point_jacobian`, :func:`tip_jacobian`: Jacobians
  from a chain and the frames ``R, o`` of one forward-kinematics pass (which
  :meth:`torch_ballistic.arm.Arm.frames` computes with pytorch-kinematics).
- :meth:`Chain.from_urdf`: a chain from URDF text, refusing with a
  ``ValueError`` that names the problem and the element a URDF that does not
  describe a serial chain with finite numbers and masses >= 0.

Indices: F frames ``k = 0 … F−1`` (frame 0 is the root link, frame F−1 the end
link, the parent of frame k is frame k−1); n degrees of freedom ``j``; L bodies
(links with mass) ``i``.  Units: metres, radians, kilograms.
"""

from __future__ import annotations

import math
import os
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from typing import NamedTuple

import numpy as np
import torch
from pytorch_kinematics.urdf_parser_py.urdf import URDF

__all__ = ["Body", "Chain", "joint_axes", "point_jacobian", "tip_jacobian", "read_urdf", "locked_urdf"]

_JOINT_TYPES = ("revolute", "continuous", "prismatic", "fixed")


class Body(NamedTuple):
    """Mass data of one link, in its own frame, as read from the URDF (float64).

    Attributes:
        frame: index k of the link's frame in the chain.
        mass: [kg], > 0.
        com: (3,) centre of mass in the link frame [m].
        inertia: (3, 3) inertia tensor about the centre of mass, in link-frame
            axes [kg·m²] (the URDF's ``<inertial><origin rpy>`` applied).
        link: the link's name.
    """

    frame: int
    mass: float
    com: tuple[float, float, float]
    inertia: tuple[tuple[float, float, float], tuple[float, float, float], tuple[float, float, float]]
    link: str = ""


@dataclass(frozen=True, eq=False, repr=False)
class Chain:
    """A serial chain of revolute and prismatic joints with masses, as plain data.

    Built once from the URDF by :class:`~torch_ballistic.arm.Arm` (its
    ``chain`` attribute) or by :meth:`Chain.from_urdf`.  Tensors are in one
    dtype and on one device (those of the arm).

    Attributes:
        frame_names: (F,) the links of the chain, root first, end link last.
        frame_joints: (F,) the URDF joint from frame k−1 to frame k ("" for the root).
        joint_origins: (F, 4, 4) transform from frame k−1 to frame k at joint
            value 0 (the joint's ``<origin>``; identity for the root) [m].
        joint_names: (n,) the movable joints, root to tip.
        dof_frames: (n,) the frame each movable joint moves, increasing.
        revolute: (n,) True for a revolute or continuous joint, False for a prismatic one.
        axes: (n, 3) unit joint axes in the frame they move (the URDF's ``<axis>``, normalized).
        bodies: (L,) the links with mass, exact float64 values (:class:`Body`), in URDF order.
        body_mass: (L,) their masses [kg].
        body_com: (L, 3) their centres of mass in their own frames [m].
        body_inertia: (L, 3, 3) their inertia tensors about the centre of mass,
            link-frame axes [kg·m²].

    Derived: ``frame_dof`` (F,) the movable joint j of frame k, −1 for a frame
    moved by a fixed joint (and the root); ``axis_columns`` (n,) ``(c, ±1.0)``
    where axis j is ± the coordinate axis c, ``(None, 0.0)`` otherwise (so its
    world axis is a signed column of R); ``has_rotational_inertia``, whether any
    body has a nonzero inertia tensor (else all are point masses); properties
    :attr:`n_frames`, :attr:`n_joints`, :attr:`tip_frame`, :attr:`parents`,
    :attr:`body_frames`, :attr:`dtype`, :attr:`device`.
    """

    frame_names: tuple[str, ...]
    frame_joints: tuple[str, ...]
    joint_origins: torch.Tensor
    joint_names: tuple[str, ...]
    dof_frames: tuple[int, ...]
    revolute: tuple[bool, ...]
    axes: torch.Tensor
    bodies: tuple[Body, ...]
    body_mass: torch.Tensor
    body_com: torch.Tensor
    body_inertia: torch.Tensor
    frame_dof: tuple[int, ...] = field(init=False)
    axis_columns: tuple[tuple[int | None, float], ...] = field(init=False, repr=False)
    has_rotational_inertia: bool = field(init=False, repr=False)

    def __post_init__(self) -> None:
        F, n, L = len(self.frame_names), len(self.joint_names), len(self.bodies)
        if len(self.frame_joints) != F or tuple(self.joint_origins.shape) != (F, 4, 4):
            raise ValueError(
                f"Chain: {F} frame names need {F} frame joints and joint_origins of shape ({F}, 4, 4); got "
                f"{len(self.frame_joints)} and {tuple(self.joint_origins.shape)}"
            )
        if n == 0 or len(self.dof_frames) != n or len(self.revolute) != n or tuple(self.axes.shape) != (n, 3):
            raise ValueError(
                f"Chain: {n} joint names need as many dof_frames, revolute flags and axes rows (n >= 1); got "
                f"{len(self.dof_frames)}, {len(self.revolute)} and axes of shape {tuple(self.axes.shape)}"
            )
        if list(self.dof_frames) != sorted(set(self.dof_frames)) or not all(0 < k < F for k in self.dof_frames):
            raise ValueError(f"Chain: dof_frames must increase within 1 … {F - 1}, got {self.dof_frames}")
        if (
            L == 0
            or tuple(self.body_mass.shape) != (L,)
            or tuple(self.body_com.shape) != (L, 3)
            or tuple(self.body_inertia.shape) != (L, 3, 3)
        ):
            raise ValueError(
                f"Chain: {L} bodies (L >= 1) need body_mass (L,), body_com (L, 3) and body_inertia (L, 3, 3); got "
                f"{tuple(self.body_mass.shape)}, {tuple(self.body_com.shape)}, {tuple(self.body_inertia.shape)}"
            )
        if not all(0 <= b.frame < F for b in self.bodies):
            raise ValueError(f"Chain: body frames must lie within 0 … {F - 1}, got {[b.frame for b in self.bodies]}")
        frame_dof = [-1] * F
        for j, k in enumerate(self.dof_frames):
            frame_dof[k] = j
        object.__setattr__(self, "frame_dof", tuple(frame_dof))
        columns = []
        for a in self.axes.detach().cpu().double().tolist():
            nz = [c for c in range(3) if a[c] != 0.0]
            ok = len(nz) == 1 and abs(a[nz[0]]) == 1.0
            columns.append((nz[0], float(a[nz[0]])) if ok else (None, 0.0))
        object.__setattr__(self, "axis_columns", tuple(columns))
        object.__setattr__(self, "has_rotational_inertia", any(_nonzero(b.inertia) for b in self.bodies))

    def __repr__(self) -> str:
        kinds = ["revolute" if r else "prismatic" for r in self.revolute]
        return (
            f"Chain(frames={list(self.frame_names)}, joints={list(zip(self.joint_names, kinds, strict=True))}, "
            f"masses={ {b.link: b.mass for b in self.bodies} }, dtype={self.dtype}, device={self.device})"
        )

    # ---------------------------------------------------------- derived
    @property
    def n_frames(self) -> int:
        """F, the number of frames (links) of the chain."""
        return len(self.frame_names)

    @property
    def n_joints(self) -> int:
        """n, the number of movable joints."""
        return len(self.joint_names)

    @property
    def tip_frame(self) -> int:
        """Index of the end link's frame (the last one), whose origin is the tip."""
        return len(self.frame_names) - 1

    @property
    def parents(self) -> tuple[int, ...]:
        """(F,) parent frame of each frame: k−1, and −1 for the root."""
        return tuple(range(-1, len(self.frame_names) - 1))

    @property
    def body_frames(self) -> tuple[int, ...]:
        """(L,) the frame of each body."""
        return tuple(b.frame for b in self.bodies)

    @property
    def dtype(self) -> torch.dtype:
        return self.axes.dtype

    @property
    def device(self) -> torch.device:
        return self.axes.device

    # ------------------------------------------------------------ build
    @classmethod
    def from_urdf(
        cls,
        urdf: str,
        end_link: str = "tip",
        *,
        root_link: str = "",
        dtype: torch.dtype = torch.float64,
        device: str | torch.device = "cpu",
    ) -> Chain:
        """The chain from ``root_link`` (default: the URDF's root) to ``end_link`` of URDF text.

        Raises:
            ValueError: naming the problem and the element, for URDF text that
                does not parse; a missing end or root link; an unsupported
                joint type; a joint whose parent or child link is missing; a
                link that is the child of two joints; a cycle; an end link not
                reached from the root link; a non-finite number in an
                ``<origin xyz/rpy>``, ``<axis>``, ``<mass>`` or ``<inertia>``; a
                negative mass; a zero axis; an inertia tensor that is not
                symmetric positive semidefinite; a chain without a movable
                joint or without masses, or a link with mass off the chain.
        """
        robot = parse_urdf(urdf)
        return cls._from_robot(robot, serial_path(robot, end_link, root_link), dtype=dtype, device=device)

    @classmethod
    def _from_robot(cls, robot: URDF, links: Sequence[str], *, dtype: torch.dtype, device: str | torch.device) -> Chain:
        """The chain along ``links`` (root to end link, from :func:`serial_path`) of a checked URDF."""
        joint_into = {joint.child: joint for joint in robot.joints}
        frame_joints = [""] + [joint_into[link].name for link in links[1:]]
        origins = [np.eye(4)] + [urdf_origin(joint_into[link]) for link in links[1:]]
        dof_frames, revolute, axes, names = [], [], [], []
        for k, link in enumerate(links[1:], start=1):
            joint = joint_into[link]
            if joint.type != "fixed":
                dof_frames.append(k)
                revolute.append(joint.type != "prismatic")
                axes.append(urdf_axis(joint))
                names.append(joint.name)
        if not dof_frames:
            raise ValueError(f"the chain from the root to {links[-1]!r} has no movable joint")

        # Bodies: links on the chain that carry mass.
        on_chain = list(links)
        bodies: list[Body] = []
        for link in robot.links:
            inertial = link.inertial
            if inertial is None or inertial.mass is None or float(inertial.mass) == 0.0:
                continue
            if link.name not in on_chain:
                raise ValueError(
                    f"link {link.name!r} carries mass but is not on the chain from the root to "
                    f"{links[-1]!r}; only serial chains are supported"
                )
            xyz = inertial.origin.xyz if inertial.origin is not None and inertial.origin.xyz else [0, 0, 0]
            rpy = inertial.origin.rpy if inertial.origin is not None and inertial.origin.rpy else [0, 0, 0]
            inertia = np.array(inertial.inertia.to_matrix() if inertial.inertia else np.zeros((3, 3)), dtype=float)
            if not (
                np.allclose(inertia, inertia.T)
                and np.linalg.eigvalsh(inertia).min() >= -1e-12 * max(1.0, abs(inertia).max())
            ):
                raise ValueError(
                    f"link {link.name!r} has an inertia tensor that is not symmetric positive semidefinite: "
                    f"{inertia.tolist()}"
                )
            rot = rpy_matrix(rpy)
            bodies.append(
                Body(
                    frame=on_chain.index(link.name),
                    mass=float(inertial.mass),
                    com=tuple(float(v) for v in np.asarray(xyz, dtype=float)),
                    inertia=tuple(tuple(row) for row in (rot @ inertia @ rot.T).tolist()),
                    link=link.name,
                )
            )
        if not bodies:
            raise ValueError(
                "the URDF gives no link on the chain a mass (<inertial><mass value=.../>); the dynamics need masses"
            )

        kw = dict(dtype=dtype, device=torch.device(device))
        return cls(
            frame_names=tuple(links),
            frame_joints=tuple(frame_joints),
            joint_origins=torch.tensor(np.stack(origins), **kw),
            joint_names=tuple(names),
            dof_frames=tuple(dof_frames),
            revolute=tuple(revolute),
            axes=torch.tensor(np.stack(axes), **kw),
            bodies=tuple(bodies),
            body_mass=torch.tensor([b.mass for b in bodies], **kw),
            body_com=torch.tensor([b.com for b in bodies], **kw),
            body_inertia=torch.tensor([b.inertia for b in bodies], **kw),
        )


def _nonzero(values) -> bool:
    """Whether a (nested) tuple of floats has a nonzero entry (like numpy's ``any``)."""
    return any(_nonzero(v) if isinstance(v, tuple) else bool(v) for v in values)


# ------------------------------------------------------------------ kinematics
def joint_axes(chain: Chain, R: torch.Tensor, o: torch.Tensor) -> tuple[list[torch.Tensor], list[torch.Tensor]]:
    """World axes z_j = R_k a_j and origins p_j = o_k of the joints (k = their frames).

    An axis along ± a coordinate axis is a (signed) column of R, no arithmetic.

    Args:
        chain: the arm's chain.
        R: (F, B, 3, 3) frame orientations; o: (F, B, 3) frame origins [m].
    Returns:
        zs, ps: two lists of n tensors (B, 3): unit axes and origins [m].
    """
    zs, ps = [], []
    for j, k in enumerate(chain.dof_frames):
        col, sign = chain.axis_columns[j]
        if col is None:
            zs.append((R[k] * chain.axes[j]).sum(-1))
        else:
            zs.append(R[k, :, :, col] if sign > 0 else -R[k, :, :, col])
        ps.append(o[k])
    return zs, ps


def point_jacobian(
    chain: Chain, zs: Sequence[torch.Tensor], ps: Sequence[torch.Tensor], x: torch.Tensor, frame: int
) -> torch.Tensor:
    """Linear Jacobian ∂x/∂θ of a point x rigidly attached to frame ``frame``.

    Column j: z_j × (x − p_j) for a revolute joint [m/rad], z_j for a prismatic
    one [m/m], zero for joints after the frame.

    Args:
        chain: the arm's chain.
        zs, ps: the joints' world axes and origins from :func:`joint_axes`, n × (B, 3).
        x: (B, 3) the point in the base frame [m].
        frame: index k of the frame the point moves with.
    Returns:
        (B, 3, n).
    """
    cols = []
    for j, k in enumerate(chain.dof_frames):
        if k > frame:
            cols.append(torch.zeros_like(x))
        elif chain.revolute[j]:
            cols.append(torch.linalg.cross(zs[j], x - ps[j], dim=-1))
        else:
            cols.append(zs[j])
    return torch.stack(cols, dim=-1)


def tip_jacobian(
    chain: Chain,
    R: torch.Tensor,
    o: torch.Tensor,
    axes: tuple[Sequence[torch.Tensor], Sequence[torch.Tensor]] | None = None,
) -> torch.Tensor:
    """Linear Jacobian J(θ) of the tip (the end link's origin), base frame.

    Args:
        chain: the arm's chain.
        R: (F, B, 3, 3) frame orientations; o: (F, B, 3) frame origins [m].
        axes: ``joint_axes(chain, R, o)`` if already computed.
    Returns:
        (B, 3, n) [m/rad, or m/m for prismatic joints].
    """
    zs, ps = axes if axes is not None else joint_axes(chain, R, o)
    return point_jacobian(chain, zs, ps, o[chain.tip_frame], chain.tip_frame)


# ------------------------------------------------------------------ the URDF
def read_urdf(source: str | bytes | os.PathLike) -> str:
    """URDF text from text, bytes or the path of a file (an XML declaration is fine).

    TODO: decode bytes, strip the declaration.
    """
    if isinstance(source, os.PathLike) or (isinstance(source, str) and "<robot" not in source):
        path = os.fspath(source)
        if not os.path.isfile(path):
            raise ValueError(
                f"urdf must be URDF text (containing '<robot') or the path of a URDF file; "
                f"got {str(source)[:80]!r}, which is neither"
            )
        with open(path, encoding="utf-8") as f:
            return f.read()
    if not isinstance(source, str):
        raise TypeError(f"urdf must be a str or a path, got {type(source).__name__}")
    return source


def locked_urdf(urdf: str, end_link: str, root_link: str = "", lock: Mapping[str, float] | None = None) -> str:
    """The URDF with every movable joint off the chain from ``root_link`` to ``end_link`` made
    fixed at its locked value (``lock``, default 0), and visuals and collisions dropped.

    TODO: implement; returns the text unchanged when there is nothing to change.
    """
    return urdf


def parse_urdf(urdf: str) -> URDF:
    """Parse URDF text (pytorch-kinematics' parser); ValueError if it does not parse."""
    try:
        return URDF.from_xml_string(urdf)
    except Exception as exc:  # the parser raises many kinds of errors
        raise ValueError(f"could not parse the URDF: {exc}") from exc


def rpy_matrix(rpy: Sequence[float]) -> np.ndarray:
    """URDF roll-pitch-yaw [rad] (fixed axes x, y, z) to a (3, 3) float64 rotation matrix."""
    r, p, y = (float(a) for a in rpy)
    cr, sr, cp, sp, cy, sy = math.cos(r), math.sin(r), math.cos(p), math.sin(p), math.cos(y), math.sin(y)
    rz = np.array([[cy, -sy, 0.0], [sy, cy, 0.0], [0.0, 0.0, 1.0]])
    ry = np.array([[cp, 0.0, sp], [0.0, 1.0, 0.0], [-sp, 0.0, cp]])
    rx = np.array([[1.0, 0.0, 0.0], [0.0, cr, -sr], [0.0, sr, cr]])
    return rz @ ry @ rx


def urdf_axis(joint) -> np.ndarray:
    """(3,) float64 unit axis of a URDF joint (default x); ValueError for a zero axis."""
    axis = np.asarray(joint.axis if joint.axis is not None else (1.0, 0.0, 0.0), dtype=float)
    norm = np.linalg.norm(axis)
    if not norm > 0:
        raise ValueError(f"joint {joint.name!r} has a zero axis")
    return axis / norm


def urdf_origin(joint) -> np.ndarray:
    """(4, 4) float64 transform of a URDF joint origin [m]."""
    T = np.eye(4)
    if joint.origin is not None:
        T[:3, :3] = rpy_matrix(joint.origin.rpy or (0.0, 0.0, 0.0))
        T[:3, 3] = np.asarray(joint.origin.xyz or (0.0, 0.0, 0.0), dtype=float)
    return T


def _check_finite(values, element: str, owner: str) -> None:
    if values is None:
        return
    numbers = [float(v) for v in values]
    if not all(math.isfinite(v) for v in numbers):
        raise ValueError(f"{owner} has a non-finite {element}: {numbers}; every number in the URDF must be finite")


def _check_pose(pose, element: str, owner: str) -> None:
    if pose is not None:
        _check_finite(pose.xyz, f"<{element} xyz>", owner)
        _check_finite(pose.rpy, f"<{element} rpy>", owner)


def _check_numbers(robot: URDF) -> None:
    """ValueError for a non-finite origin, axis, mass or inertia, or a negative mass, anywhere in the URDF."""
    for joint in robot.joints:
        owner = f"joint {joint.name!r}"
        _check_pose(joint.origin, "origin", owner)
        _check_finite(joint.axis, "<axis xyz>", owner)
    for link in robot.links:
        owner = f"link {link.name!r}"
        _check_pose(getattr(link, "origin", None), "origin", owner)
        for tag in ("visual", "collision"):
            for item in getattr(link, tag + "s", None) or []:
                _check_pose(getattr(item, "origin", None), f"{tag}><origin", owner)
        inertial = link.inertial
        if inertial is None:
            continue
        _check_pose(inertial.origin, "inertial><origin", owner)
        if inertial.mass is not None:
            _check_finite([inertial.mass], "<mass value>", owner)
            if float(inertial.mass) < 0:
                raise ValueError(
                    f"link {link.name!r} has a negative <mass value>: {float(inertial.mass)} [kg]; a mass must be >= 0"
                )
        if inertial.inertia is not None:
            keys = ("ixx", "ixy", "ixz", "iyy", "iyz", "izz")
            numbers = [float(getattr(inertial.inertia, key)) for key in keys]
            if not all(math.isfinite(v) for v in numbers):
                shown = " ".join(f'{key}="{v}"' for key, v in zip(keys, numbers, strict=True))
                raise ValueError(
                    f"link {link.name!r} has a non-finite <inertia {shown}>; every number in the URDF must be finite"
                )


def serial_path(robot: URDF, end_link: str, root_link: str = "") -> list[str]:
    """Check a parsed URDF; return the links from the root (or ``root_link``) to ``end_link``.

    The URDF must be a tree of known joint types whose joints name existing
    links, with finite numbers and masses >= 0, and ``end_link`` must hang
    below ``root_link``.  The root (``root_link == ""``) is the one
    pytorch-kinematics builds from: the parent of the first joint whose parent
    is no joint's child.

    Raises: ValueError naming the problem and the offending link or joint.
    """
    link_names = [link.name for link in robot.links]
    for kind, names in (("link", link_names), ("joint", [joint.name for joint in robot.joints])):
        twice = sorted({name for name in names if names.count(name) > 1})
        if twice:
            raise ValueError(f"the URDF names more than one {kind} {twice[0]!r}; names must be unique")
    if end_link not in link_names:
        raise ValueError(f"end_link {end_link!r} is not a link of the URDF; its links are {link_names}")
    if root_link and root_link not in link_names:
        raise ValueError(f"root_link {root_link!r} is not a link of the URDF; its links are {link_names}")
    for joint in robot.joints:
        if joint.type not in _JOINT_TYPES:
            raise ValueError(
                f"joint {joint.name!r} is of type {joint.type!r}; only revolute, continuous, "
                "prismatic and fixed joints are supported"
            )
    if not robot.joints:
        raise ValueError(f"the URDF has no joints; the chain from the root to {end_link!r} has no movable joint")

    # The joints must name existing links and form a tree: one parent joint per link, no cycle.
    known = set(link_names)
    parent_joint = {}
    for joint in robot.joints:
        for role, name in (("parent", joint.parent), ("child", joint.child)):
            if name not in known:
                raise ValueError(
                    f"joint {joint.name!r} names {role} link {name!r}, which is not a link of the URDF; "
                    f"its links are {link_names}"
                )
        if joint.child in parent_joint:
            raise ValueError(
                f"link {joint.child!r} is the child of two joints, {parent_joint[joint.child].name!r} and "
                f"{joint.name!r}; the links and joints of a URDF must form a tree"
            )
        parent_joint[joint.child] = joint
    done: set[str] = set()
    for start in link_names:
        path: list[str] = []  # child to parent
        link = start
        while link in parent_joint and link not in done:
            if link in path:
                cycle = path[path.index(link) :]  # each link's parent is the next one, the last's is the first
                down = [cycle[0], *cycle[:0:-1], cycle[0]]  # parent to child
                joints = [parent_joint[c].name for c in down[1:]]
                raise ValueError(
                    f"the joints {joints} form a cycle: {' -> '.join(down)} (parent -> child); "
                    "the links and joints of a URDF must form a tree"
                )
            path.append(link)
            link = parent_joint[link].parent
        done.update(path)

    # The chain from end_link up to its root.
    up = [end_link]
    while up[-1] in parent_joint and up[-1] != root_link:
        up.append(parent_joint[up[-1]].parent)
    if root_link and up[-1] != root_link:
        raise ValueError(
            f"end_link {end_link!r} is not reached from root_link {root_link!r}: the links above "
            f"{end_link!r} are {' <- '.join(up)}"
        )
    roots = list(dict.fromkeys(joint.parent for joint in robot.joints if joint.parent not in parent_joint))
    top = up[-1]
    while top in parent_joint:
        top = parent_joint[top].parent
    if top != roots[0]:
        if top not in roots:
            raise ValueError(f"end_link {end_link!r} is not connected to the tree of root link {roots[0]!r}")
        raise ValueError(
            f"the URDF is not one tree: its joints hang from several root links {roots}; end_link {end_link!r} "
            f"is below {top!r}, but only the first root's tree ({roots[0]!r}) is built"
        )
    _check_numbers(robot)
    return up[::-1]
