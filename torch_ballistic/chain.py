"""The description of a serial arm as plain data, and its kinematics.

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
  describe a serial chain with finite numbers and masses >= 0.  The links with
  mass that hang from a chain link through fixed joints are that link's rigid
  payload.
- The URDF text itself is read and checked in :mod:`torch_ballistic.urdf`
  (:func:`read_urdf`, :func:`locked_urdf`, :func:`serial_urdf` and the size
  limits :data:`MAX_URDF_SIZE`, :data:`MAX_URDF_LINKS`, :data:`MAX_CHAIN_LINKS`
  are importable from here as well).

Indices: F frames ``k = 0 … F−1`` (frame 0 is the root link, frame F−1 the end
link, the parent of frame k is frame k−1); n degrees of freedom ``j``; L bodies
(links with mass) ``i``.  Units: metres, radians, kilograms.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from typing import NamedTuple

import numpy as np
import torch
from pytorch_kinematics.urdf_parser_py.urdf import URDF

from .urdf import MAX_CHAIN_LINKS as MAX_CHAIN_LINKS
from .urdf import MAX_URDF_LINKS as MAX_URDF_LINKS
from .urdf import MAX_URDF_SIZE as MAX_URDF_SIZE
from .urdf import locked_urdf as locked_urdf
from .urdf import parse_urdf, rpy_matrix, serial_path, urdf_axis, urdf_origin
from .urdf import read_urdf as read_urdf
from .urdf import serial_urdf as serial_urdf

__all__ = [
    "Body",
    "Chain",
    "joint_axes",
    "point_jacobian",
    "tip_jacobian",
    "read_urdf",
    "locked_urdf",
    "serial_urdf",
    "MAX_URDF_SIZE",
    "MAX_URDF_LINKS",
    "MAX_CHAIN_LINKS",
]

_TRIANGLE_TOLERANCE = 1e-9  # of the largest principal moment: room for the rounding of eigvalsh and of URDF numbers


class Body(NamedTuple):
    """Mass data of one link, in its own frame, as read from the URDF (float64).

    A chain link from which links with mass hang through fixed joints carries
    them as rigid payload: its body is then the composite rigid body of the
    link and its payload (total mass, their centre of mass, the inertia tensor
    of all of them about it).

    Attributes:
        frame: index k of the link's frame in the chain.
        mass: [kg], > 0.
        com: (3,) centre of mass in the link frame [m].
        inertia: (3, 3) inertia tensor about the centre of mass, in link-frame
            axes [kg·m²] (the URDF's ``<inertial><origin rpy>`` applied).
        link: the link's name (the chain link's, for a body with payload).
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
        bodies: (L,) the links of the chain with mass or payload, exact float64
            values (:class:`Body`), in URDF order.
        body_mass: (L,) their masses [kg].
        body_com: (L, 3) their centres of mass in their own frames [m].
        body_inertia: (L, 3, 3) their inertia tensors about the centre of mass,
            link-frame axes [kg·m²].
        effort: (n,) the joints' effort limits, ``<limit effort>`` [N·m, or N
            for a prismatic joint]; inf for a joint without ``<limit>``.
        lower, upper: (n,) the joints' position limits, ``<limit lower/upper>``
            [rad, or m]; −inf and inf for a continuous joint and where the URDF
            gives none.  The three default to ``()``: no limits (filled in with
            inf, −inf and inf).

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
    effort: tuple[float, ...] = ()
    lower: tuple[float, ...] = ()
    upper: tuple[float, ...] = ()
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
        for name, fill in (("effort", math.inf), ("lower", -math.inf), ("upper", math.inf)):
            given = getattr(self, name)
            values = tuple(float(v) for v in given) if len(given) else (fill,) * n
            if len(values) != n or any(math.isnan(v) for v in values):
                raise ValueError(f"Chain: {name} needs {n} numbers, not nan (or () for no limits), got {given}")
            object.__setattr__(self, name, values)
        if any(e < 0 for e in self.effort) or any(lo > hi for lo, hi in zip(self.lower, self.upper, strict=True)):
            raise ValueError(
                f"Chain: effort limits must be >= 0 and lower <= upper; got effort {self.effort}, lower "
                f"{self.lower}, upper {self.upper}"
            )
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
        lock: Mapping[str, float] | None = None,
        dtype: torch.dtype = torch.float64,
        device: str | torch.device = "cpu",
    ) -> Chain:
        """The chain from ``root_link`` (default: the URDF's root) to ``end_link`` of URDF text.

        The movable joints off the chain are locked first (:func:`locked_urdf`,
        at the values of ``lock``, default 0); the links with mass they carry
        are payload of the chain link they hang from.

        Raises:
            ValueError: naming the problem and the element, for URDF text that
                does not parse; a missing end or root link; an unsupported
                joint type, or a floating, planar or mimic joint on the chain; a
                joint whose parent or child link is missing; a link that is the
                child of two joints; a cycle; an end link not reached from the
                root link; a non-finite number in an ``<origin xyz/rpy>``,
                ``<axis>``, ``<mass>`` or ``<inertia>``; a negative mass; a zero
                axis; an inertia tensor that is not symmetric positive
                semidefinite, or whose principal moments break the triangle
                inequality (I1 + I2 >= I3); a nan, negative effort or lower >
                upper in a chain joint's ``<limit>``; a ``lock`` that names no
                joint off the chain; a chain without a movable joint or without
                masses; an external DTD or entity (never opened); text longer
                than :data:`MAX_URDF_SIZE`, more than :data:`MAX_URDF_LINKS`
                links or joints, or a chain of more than
                :data:`MAX_CHAIN_LINKS` links.
        """
        robot = parse_urdf(locked_urdf(urdf, end_link, root_link, lock))
        return cls._from_robot(robot, serial_path(robot, end_link, root_link), dtype=dtype, device=device)

    @classmethod
    def _from_robot(cls, robot: URDF, links: Sequence[str], *, dtype: torch.dtype, device: str | torch.device) -> Chain:
        """The chain along ``links`` (root to end link, from :func:`serial_path`) of a checked URDF.

        Links with mass off the chain must hang from a chain link through fixed
        joints (as after :func:`locked_urdf`); they are its payload.  Links that
        hang from no chain link (above ``links[0]``) are fixed in the base frame
        and play no part.
        """
        joint_into = {joint.child: joint for joint in robot.joints}
        frame_joints = [""] + [joint_into[link].name for link in links[1:]]
        origins = [np.eye(4)] + [urdf_origin(joint_into[link]) for link in links[1:]]
        dof_frames, revolute, axes, names, limits = [], [], [], [], []
        for k, link in enumerate(links[1:], start=1):
            joint = joint_into[link]
            if joint.type != "fixed":
                dof_frames.append(k)
                revolute.append(joint.type != "prismatic")
                axes.append(urdf_axis(joint))
                names.append(joint.name)
                limits.append(_joint_limits(joint))
        if not dof_frames:
            raise ValueError(f"the chain from the root to {links[-1]!r} has no movable joint")

        # Payload: links with mass off the chain, with their pose in the chain link they hang from.
        frame_of = {link: k for k, link in enumerate(links)}
        payload: dict[str, list[tuple[float, np.ndarray, np.ndarray]]] = {}
        for link in robot.links:
            if link.name in frame_of:
                continue
            mass_data = _link_mass(link)
            if mass_data is None:
                continue
            path, name = [], link.name
            while name not in frame_of and name in joint_into:
                path.append(joint_into[name])
                name = joint_into[name].parent
            if name not in frame_of:
                continue
            T = np.eye(4)
            for joint in reversed(path):  # from the chain link down
                if joint.type != "fixed":
                    raise ValueError(
                        f"link {link.name!r} carries mass and hangs from chain link {name!r} through the "
                        f"{joint.type} joint {joint.name!r}, which is not on the chain from the root to "
                        f"{links[-1]!r}; lock it (locked_urdf, or the arm's lock) to make it fixed"
                    )
                T = T @ urdf_origin(joint)
            mass, com, inertia = mass_data
            rot = T[:3, :3]
            payload.setdefault(name, []).append((mass, rot @ com + T[:3, 3], rot @ inertia @ rot.T))

        # Bodies: links on the chain that carry mass or payload.
        bodies: list[Body] = []
        for link in robot.links:
            if link.name not in frame_of:
                continue
            mass_data = _link_mass(link)
            parts = payload.get(link.name, [])
            if parts:
                mass_data = _composite(([] if mass_data is None else [mass_data]) + parts)
            if mass_data is None:
                continue
            mass, com, inertia = mass_data
            bodies.append(
                Body(
                    frame=frame_of[link.name],
                    mass=mass,
                    com=tuple(float(v) for v in com),
                    inertia=tuple(tuple(row) for row in inertia.tolist()),
                    link=link.name,
                )
            )
        if not bodies:
            raise ValueError(
                "the URDF gives no link on the chain a mass (<inertial><mass value=.../>); the dynamics need masses"
            )

        kw = dict(dtype=dtype, device=torch.device(device))
        effort, lower, upper = zip(*limits, strict=True)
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
            effort=effort,
            lower=lower,
            upper=upper,
        )


def _link_mass(link) -> tuple[float, np.ndarray, np.ndarray] | None:
    """(mass [kg], com (3,) [m], inertia (3, 3) about the com in link axes [kg·m²]) of a link; None without mass.

    ValueError for an inertia tensor that is not symmetric positive semidefinite, or whose principal moments
    break the triangle inequality (I1 + I2 >= I3, to :data:`_TRIANGLE_TOLERANCE` of the largest).
    """
    inertial = link.inertial
    if inertial is None or inertial.mass is None or float(inertial.mass) == 0.0:
        return None
    xyz = inertial.origin.xyz if inertial.origin is not None and inertial.origin.xyz else [0, 0, 0]
    rpy = inertial.origin.rpy if inertial.origin is not None and inertial.origin.rpy else [0, 0, 0]
    inertia = np.array(inertial.inertia.to_matrix() if inertial.inertia else np.zeros((3, 3)), dtype=float)
    low, mid, high = (float(v) for v in np.linalg.eigvalsh(inertia))
    if not (np.allclose(inertia, inertia.T) and low >= -1e-12 * max(1.0, abs(inertia).max())):
        raise ValueError(
            f"link {link.name!r} has an inertia tensor that is not symmetric positive semidefinite: {inertia.tolist()}"
        )
    if low + mid < high - _TRIANGLE_TOLERANCE * high:
        raise ValueError(
            f"link {link.name!r} has an inertia tensor whose principal moments {low:.6g}, {mid:.6g}, {high:.6g} "
            f"[kg·m²] break the triangle inequality: {low:.6g} + {mid:.6g} < {high:.6g}; the moments of a rigid "
            f"body satisfy I1 + I2 >= I3 for each of them (MuJoCo refuses such a body): {inertia.tolist()}"
        )
    rot = rpy_matrix(rpy)
    return float(inertial.mass), np.asarray(xyz, dtype=float), rot @ inertia @ rot.T


def _composite(parts: Sequence[tuple[float, np.ndarray, np.ndarray]]) -> tuple[float, np.ndarray, np.ndarray]:
    """The rigid body of several (mass, com, inertia about the com) in one frame: total mass, centre of
    mass, and the inertia tensor about it (each part's shifted by the parallel-axis theorem)."""
    mass = sum(m for m, _, _ in parts)
    com = sum(m * c for m, c, _ in parts) / mass
    inertia = np.zeros((3, 3))
    for m, c, i in parts:
        d = c - com
        inertia = inertia + i + m * (float(d @ d) * np.eye(3) - np.outer(d, d))
    return mass, com, inertia


def _joint_limits(joint) -> tuple[float, float, float]:
    """(effort, lower, upper) of a movable joint's ``<limit>``: inf, −inf, inf where not given (and for a
    continuous joint's position); ValueError for a nan, a negative effort or lower > upper."""
    limit = joint.limit
    effort = math.inf if limit is None or limit.effort is None else float(limit.effort)
    lower, upper = -math.inf, math.inf
    if limit is not None and joint.type != "continuous":
        lower = -math.inf if limit.lower is None else float(limit.lower)
        upper = math.inf if limit.upper is None else float(limit.upper)
    if math.isnan(effort) or math.isnan(lower) or math.isnan(upper) or effort < 0 or lower > upper:
        raise ValueError(
            f"joint {joint.name!r} has <limit effort={effort} lower={lower} upper={upper}>; the effort must be >= 0 "
            "and lower <= upper"
        )
    return effort, lower, upper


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
