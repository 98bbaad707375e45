"""The robot arm: kinematics from pytorch-kinematics, masses from the URDF.

An :class:`Arm` is built from a URDF (a serial chain of revolute or prismatic
joints whose links carry ``<inertial>`` masses).  Its kinematics — every frame
in one forward pass — comes from :mod:`pytorch_kinematics`; the dynamics
(mass matrix, recursive Newton–Euler, pulse simulation) live in
:mod:`torch_ballistic.dynamics` and are reached through the methods here.

The default arm (:meth:`Arm.default`) is the three-link arm of Ritter,
Martinetz & Schulten, ch. 13, shipped as ``data/ritter_arm.urdf``.

Shapes follow the PyTorch3D convention: ``theta: (..., n)`` means any number of
leading batch dimensions.  Units: metres, radians, kilograms, seconds.
"""

from __future__ import annotations

import math
import os
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from importlib import resources
from typing import NamedTuple

import numpy as np
import pytorch_kinematics as pk
import torch
from pytorch_kinematics.urdf_parser_py.urdf import URDF

from . import dynamics

__all__ = ["Arm", "Table", "DEFAULT_GRAVITY"]

DEFAULT_GRAVITY = (0.0, 0.0, -9.81)
"""Gravitational acceleration in the base frame [m/s²] (z up)."""

_DEFAULT_URDF = "ritter_arm.urdf"


class _Body(NamedTuple):
    """Mass data of one link, in its own frame (float64 numpy)."""

    frame: int  # index of the link's frame in the serial chain
    mass: float  # [kg]
    com: np.ndarray  # (3,) centre of mass in the link frame [m]
    inertia: np.ndarray  # (3, 3) inertia about the com, link-frame axes [kg·m²]


def _rpy_matrix(rpy: Sequence[float]) -> np.ndarray:
    """URDF roll-pitch-yaw (fixed axes x, y, z) to a rotation matrix."""
    r, p, y = (float(a) for a in rpy)
    cr, sr, cp, sp, cy, sy = math.cos(r), math.sin(r), math.cos(p), math.sin(p), math.cos(y), math.sin(y)
    rz = np.array([[cy, -sy, 0.0], [sy, cy, 0.0], [0.0, 0.0, 1.0]])
    ry = np.array([[cp, 0.0, sp], [0.0, 1.0, 0.0], [-sp, 0.0, cp]])
    rx = np.array([[1.0, 0.0, 0.0], [0.0, cr, -sr], [0.0, sr, cr]])
    return rz @ ry @ rx


def _read_urdf(urdf: str | os.PathLike) -> str:
    """Return URDF text given either the text itself or a path to a file."""
    if isinstance(urdf, os.PathLike) or (isinstance(urdf, str) and "<robot" not in urdf):
        path = os.fspath(urdf)
        if not os.path.isfile(path):
            raise ValueError(
                f"urdf must be URDF text (containing '<robot') or the path of a URDF file; "
                f"got {str(urdf)[:80]!r}, which is neither"
            )
        with open(path, encoding="utf-8") as f:
            return f.read()
    if not isinstance(urdf, str):
        raise TypeError(f"urdf must be a str or a path, got {type(urdf).__name__}")
    return urdf


def _urdf_axis(joint) -> np.ndarray:
    axis = np.asarray(joint.axis if joint.axis is not None else (1.0, 0.0, 0.0), dtype=float)
    norm = np.linalg.norm(axis)
    if not norm > 0:
        raise ValueError(f"joint {joint.name!r} has a zero axis")
    return axis / norm


def _urdf_origin(joint) -> np.ndarray:
    """(4, 4) float64 transform of a URDF joint origin."""
    T = np.eye(4)
    if joint.origin is not None:
        T[:3, :3] = _rpy_matrix(joint.origin.rpy or (0.0, 0.0, 0.0))
        T[:3, 3] = np.asarray(joint.origin.xyz or (0.0, 0.0, 0.0), dtype=float)
    return T


def _broadcast_shapes(shapes: list[tuple[int, ...]]) -> tuple[int, ...] | None:
    """The broadcast of several shapes (numpy rules), or None if they do not broadcast.

    Plain python: ``torch.broadcast_shapes`` imports sympy on first use (~0.4 s).
    """
    ndim = max(len(s) for s in shapes)
    out = [1] * ndim
    for s in shapes:
        for i, n in enumerate(s, start=ndim - len(s)):
            if n != 1:
                if out[i] not in (1, n):
                    return None
                out[i] = n
    return tuple(out)


def _refine_chain(chain: pk.SerialChain, frames: list, robot: URDF) -> None:
    """Recompute the chain's constant transforms and joint axes in the chain's dtype.

    pytorch-kinematics parses URDF numbers in float32 (and normalizes axes
    there), so a float64 chain would carry rotations that are orthogonal only
    to ~1e-7.  Rebuilding the static offsets and axes from the URDF's own
    numbers makes a float64 arm exact.  (Only for the pytorch-kinematics
    layout that keeps them in ``_static_offsets``; otherwise nothing changes.)
    """
    if not hasattr(chain, "_static_offsets") or chain._static_offsets.shape[0] != len(frames):
        return
    offsets = [np.eye(4)]
    for f in frames[1:]:
        if f.link.offset is not None and not torch.allclose(
            f.link.offset.get_matrix().double(), torch.eye(4, dtype=torch.float64)
        ):
            return
        offsets.append(_urdf_origin(robot.joint_map[f.joint.name]))
    kw = dict(dtype=chain.dtype, device=chain.device)
    chain._static_offsets = torch.tensor(np.stack(offsets), **kw)
    axes = chain.axes.clone()
    for f in frames[1:]:
        if f.joint.joint_type != "fixed":
            j = chain.get_joint_parameter_names().index(f.joint.name)
            axes[j] = torch.tensor(_urdf_axis(robot.joint_map[f.joint.name]), **kw)
    chain.axes = axes
    if hasattr(chain, "_serial_dof_axes"):
        chain._serial_dof_axes = torch.stack(
            [
                axes[chain.get_joint_parameter_names().index(f.joint.name)]
                for f in frames
                if f.joint.joint_type != "fixed"
            ]
        )


class Arm:
    """A serial robot arm: kinematics, masses and dynamics, batched in torch.

    Build one with :meth:`Arm.default` (the chapter's arm) or
    :meth:`Arm.from_urdf`.  All methods take joint configurations
    ``theta: (..., n)`` [rad, or m for prismatic joints] with any leading batch
    dimensions, in the arm's dtype and on its device, and are differentiable.

    Attributes:
        urdf: the URDF text the arm was built from.
        end_link: name of the link whose origin is the end effector ("tip").
        n_joints: number of actuated joints n.
        joint_names: their names, in order.
        dtype, device: of every tensor the arm returns.
        gravity: (3,) gravitational acceleration in the base frame [m/s²].
    """

    def __init__(
        self,
        urdf: str,
        end_link: str = "tip",
        *,
        root_link: str = "",
        gravity: Sequence[float] | torch.Tensor = DEFAULT_GRAVITY,
        dtype: torch.dtype = torch.float64,
        device: str | torch.device = "cpu",
        analytic_ik: bool = False,
    ) -> None:
        if not isinstance(dtype, torch.dtype) or not dtype.is_floating_point:
            raise TypeError(f"dtype must be a floating torch.dtype, got {dtype!r}")
        self.urdf = urdf
        self.end_link = end_link
        self.root_link = root_link
        self.dtype = dtype
        self.device = torch.device(device)

        try:
            robot = URDF.from_xml_string(urdf)
        except Exception as exc:  # the parser raises many kinds of errors
            raise ValueError(f"could not parse the URDF: {exc}") from exc
        link_names = [link.name for link in robot.links]
        if end_link not in link_names:
            raise ValueError(f"end_link {end_link!r} is not a link of the URDF; its links are {link_names}")
        if root_link and root_link not in link_names:
            raise ValueError(f"root_link {root_link!r} is not a link of the URDF; its links are {link_names}")
        for joint in robot.joints:
            if joint.type not in ("revolute", "continuous", "prismatic", "fixed"):
                raise ValueError(
                    f"joint {joint.name!r} is of type {joint.type!r}; only revolute, continuous, "
                    "prismatic and fixed joints are supported"
                )

        # pytorch-kinematics parses URDF numbers in float32 and cannot build a
        # SerialChain from a chain already moved to float64: build, then move.
        chain = pk.build_serial_chain_from_urdf(urdf, end_link, root_link)
        self._chain = chain.to(dtype=dtype, device=self.device)
        frames = chain._serial_frames
        self._frame_names = [f.name.strip("\n") for f in frames]
        _refine_chain(self._chain, frames, robot)
        self.joint_names = [f.joint.name for f in frames if f.joint.joint_type != "fixed"]
        self.n_joints = len(self.joint_names)
        if self.n_joints == 0:
            raise ValueError(f"the chain from the root to {end_link!r} has no movable joint")

        # Per degree of freedom: the frame it moves, its type and its local axis.
        dof_frames, revolute, axes = [], [], []
        for k, f in enumerate(frames):
            if f.joint.joint_type != "fixed":
                dof_frames.append(k)
                revolute.append(f.joint.joint_type == "revolute")
                axes.append(_urdf_axis(robot.joint_map[f.joint.name]))
        self._dof_frames = dof_frames
        self._revolute = revolute
        self._frame_dof = [-1] * len(frames)
        for j, k in enumerate(dof_frames):
            self._frame_dof[k] = j

        # Bodies: links on the chain that carry mass.
        on_chain = set(self._frame_names)
        bodies: list[_Body] = []
        for link in robot.links:
            inertial = link.inertial
            if inertial is None or inertial.mass is None or float(inertial.mass) == 0.0:
                continue
            if link.name not in on_chain:
                raise ValueError(
                    f"link {link.name!r} carries mass but is not on the chain from the root to "
                    f"{end_link!r}; only serial chains are supported"
                )
            mass = float(inertial.mass)
            if not math.isfinite(mass) or mass < 0:
                raise ValueError(f"link {link.name!r} has mass {mass}; expected a finite mass >= 0")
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
            rot = _rpy_matrix(rpy)
            bodies.append(
                _Body(
                    frame=self._frame_names.index(link.name),
                    mass=mass,
                    com=np.asarray(xyz, dtype=float),
                    inertia=rot @ inertia @ rot.T,
                )
            )
        if not bodies:
            raise ValueError(
                "the URDF gives no link on the chain a mass (<inertial><mass value=.../>); the dynamics need masses"
            )
        self._bodies = bodies

        # Tensors the physics uses, on the arm's device and dtype.
        kw = dict(dtype=dtype, device=self.device)
        self._axes = torch.tensor(np.stack(axes), **kw)  # (n, 3) local joint axes
        self._axis_columns = []  # (column, sign) where an axis is ± a coordinate axis
        for a in axes:
            nz = np.flatnonzero(a)
            ok = len(nz) == 1 and abs(a[nz[0]]) == 1.0
            self._axis_columns.append((int(nz[0]), float(a[nz[0]])) if ok else (None, 0.0))
        self._body_frames = [b.frame for b in bodies]
        self._body_mass = torch.tensor([b.mass for b in bodies], **kw)  # (L,)
        self._body_com = torch.tensor(np.stack([b.com for b in bodies]), **kw)  # (L, 3)
        self._body_inertia = torch.tensor(np.stack([b.inertia for b in bodies]), **kw)  # (L, 3, 3)
        self._has_rotational_inertia = any(b.inertia.any() for b in bodies)
        self._tip_frame = len(frames) - 1
        self.gravity = self._as_vector(gravity, "gravity")
        self._ik: Callable[[torch.Tensor], torch.Tensor] | None = None
        if analytic_ik:
            self._ik = _YawPitchPitchIK.from_arm(self)

    # ------------------------------------------------------------------ build
    @classmethod
    def default(
        cls,
        dtype: torch.dtype = torch.float64,
        device: str | torch.device = "cpu",
        gravity: Sequence[float] | torch.Tensor = DEFAULT_GRAVITY,
    ) -> Arm:
        """The Ritter arm of DESIGN.md §1, from the URDF shipped in the package.

        Inverse kinematics is in closed form (elbow up).
        """
        text = resources.files("torch_ballistic").joinpath("data", _DEFAULT_URDF).read_text("utf-8")
        return cls(text, "tip", gravity=gravity, dtype=dtype, device=device, analytic_ik=True)

    @classmethod
    def from_urdf(
        cls,
        urdf: str | os.PathLike,
        end_link: str = "tip",
        *,
        root_link: str = "",
        gravity: Sequence[float] | torch.Tensor = DEFAULT_GRAVITY,
        dtype: torch.dtype = torch.float64,
        device: str | torch.device = "cpu",
    ) -> Arm:
        """An arm from URDF text or a URDF file path.

        Args:
            urdf: URDF text, or the path of a ``.urdf`` file.
            end_link: the link whose frame origin is the end effector.
            root_link: first link of the chain (default: the URDF's root).
            gravity: (3,) [m/s²] in the root frame; ``(0, 0, 0)`` switches it off.
            dtype, device: of all tensors.  pytorch-kinematics reads URDF
                numbers in float32; the arm rebuilds the joint origins and axes
                from the URDF text in its own dtype, so a float64 arm is exact
                (for the pytorch-kinematics layouts it knows; otherwise the
                float32-rounded numbers stay).
        """
        return cls(_read_urdf(urdf), end_link, root_link=root_link, gravity=gravity, dtype=dtype, device=device)

    def to(self, dtype: torch.dtype | None = None, device: str | torch.device | None = None) -> Arm:
        """A copy of this arm in another dtype and/or on another device."""
        arm = Arm(
            self.urdf,
            self.end_link,
            root_link=self.root_link,
            gravity=self.gravity.tolist(),
            dtype=dtype or self.dtype,
            device=device if device is not None else self.device,
            analytic_ik=self._ik is not None,
        )
        return arm

    def __repr__(self) -> str:
        return (
            f"Arm(joints={self.joint_names}, end_link={self.end_link!r}, "
            f"masses={[b.mass for b in self._bodies]}, dtype={self.dtype}, device={self.device})"
        )

    # ------------------------------------------------------------- checking
    def _as_vector(self, value: Sequence[float] | torch.Tensor, name: str) -> torch.Tensor:
        t = torch.as_tensor(value, dtype=self.dtype, device=self.device)
        if t.shape != (3,) or not bool(torch.isfinite(t).all()):
            raise ValueError(f"{name} must be 3 finite numbers, got {value!r}")
        return t

    def _check(self, x: torch.Tensor, name: str, last: int) -> torch.Tensor:
        """Validate one input tensor: type, dtype, device, last dimension, finiteness."""
        if not isinstance(x, torch.Tensor):
            raise TypeError(f"{name} must be a torch.Tensor, got {type(x).__name__}")
        if x.dtype != self.dtype:
            raise TypeError(
                f"{name} has dtype {x.dtype} but the arm is {self.dtype}; convert the input or use "
                f"arm.to(dtype={x.dtype})"
            )
        if x.device != self.device:
            raise TypeError(f"{name} is on {x.device} but the arm is on {self.device}")
        if x.dim() == 0 or x.shape[-1] != last:
            raise ValueError(
                f"{name} must have shape (..., {last}), got shape {tuple(x.shape)} "
                f"(last dimension {x.shape[-1] if x.dim() else 'missing'})"
            )
        if not bool(torch.isfinite(x).all()):
            bad = int((~torch.isfinite(x)).any(-1).sum())
            raise ValueError(f"{name} contains NaN or inf (in {bad} of its {x[..., 0].numel()} rows)")
        return x

    def _broadcast(self, *named: tuple[torch.Tensor, str, int]) -> tuple[tuple[int, ...], list[torch.Tensor]]:
        """Check several inputs and broadcast their batch shapes; returns flat (B, k) views."""
        tensors = [self._check(x, name, last) for x, name, last in named]
        batch = _broadcast_shapes([tuple(t.shape[:-1]) for t in tensors])
        if batch is None:
            shapes = ", ".join(f"{name} {tuple(x.shape)}" for x, name, _ in named)
            raise ValueError(f"batch shapes do not broadcast: {shapes}")
        flat = [t.expand(*batch, t.shape[-1]).reshape(-1, t.shape[-1]) for t in tensors]
        return tuple(batch), flat

    # ----------------------------------------------------------- kinematics
    def frames(self, theta: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """World rotation and origin of every frame of the chain, one FK pass.

        Args:
            theta: (B, n) joint values (already validated and flattened).
        Returns:
            R: (F, B, 3, 3) frame orientations; o: (F, B, 3) frame origins [m].
        """
        T = self._chain.forward_kinematics_tensor(theta, analytical_grad=False)  # (F, B, 4, 4)
        return T[..., :3, :3], T[..., :3, 3]

    def _joint_axes(self, R: torch.Tensor, o: torch.Tensor) -> tuple[list[torch.Tensor], list[torch.Tensor]]:
        """World axes z_j = R_j a_j and origins p_j of the joints: two lists of n (B, 3).

        An axis along ± a coordinate axis is a (signed) column of R, no arithmetic.
        """
        zs, ps = [], []
        for j, k in enumerate(self._dof_frames):
            col, sign = self._axis_columns[j]
            if col is None:
                zs.append((R[k] * self._axes[j]).sum(-1))
            else:
                zs.append(R[k, :, :, col] if sign > 0 else -R[k, :, :, col])
            ps.append(o[k])
        return zs, ps

    def _point_columns(
        self, zs: list[torch.Tensor], ps: list[torch.Tensor], x: torch.Tensor, frame: int
    ) -> torch.Tensor:
        """Linear Jacobian of a point x (B, 3) rigidly attached to ``frame``.

        Column j: revolute z_j × (x − p_j), prismatic z_j; zero for joints after
        the frame.  Returns (B, 3, n).
        """
        cols = []
        for j, k in enumerate(self._dof_frames):
            if k > frame:
                cols.append(torch.zeros_like(x))
            elif self._revolute[j]:
                cols.append(torch.linalg.cross(zs[j], x - ps[j], dim=-1))
            else:
                cols.append(zs[j])
        return torch.stack(cols, dim=-1)

    def forward_kinematics(self, theta: torch.Tensor) -> torch.Tensor:
        """Tip position q(θ).

        Args: theta: (..., n) joint values.
        Returns: (..., 3) end-effector position in the base frame [m].
        """
        batch, (th,) = self._broadcast((theta, "theta", self.n_joints))
        _, o = self.frames(th)
        return o[self._tip_frame].reshape(*batch, 3)

    def jacobian(self, theta: torch.Tensor) -> torch.Tensor:
        """Linear Jacobian J(θ) = ∂q/∂θ of the tip, base frame.

        Args: theta: (..., n).
        Returns: (..., 3, n) [m/rad].
        """
        batch, (th,) = self._broadcast((theta, "theta", self.n_joints))
        R, o = self.frames(th)
        return self._tip_jacobian(R, o).reshape(*batch, 3, self.n_joints)

    def _tip_jacobian(self, R: torch.Tensor, o: torch.Tensor) -> torch.Tensor:
        """(B, 3, n) linear Jacobian of the tip from the frames of one FK pass."""
        zs, ps = self._joint_axes(R, o)
        return self._point_columns(zs, ps, o[self._tip_frame], self._tip_frame)

    def _jacobian_and_mass(self, R: torch.Tensor, o: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """J (B, 3, n) and M (B, n, n) from one FK pass, sharing the joint axes."""
        axes = self._joint_axes(R, o)
        J = self._point_columns(*axes, o[self._tip_frame], self._tip_frame)
        return J, dynamics.mass_matrix_from_frames(self, R, o, axes=axes, tip_jacobian=J)

    # ------------------------------------------------------------- dynamics
    def mass_matrix(self, theta: torch.Tensor) -> torch.Tensor:
        """Joint-space inertia matrix M(θ), symmetric positive definite.

        M = Σ_links m Jᵥᵀ Jᵥ + J_ωᵀ R I Rᵀ J_ω over the links' centres of mass.

        Args: theta: (..., n).
        Returns: (..., n, n) [kg·m², per joint unit].
        """
        batch, (th,) = self._broadcast((theta, "theta", self.n_joints))
        R, o = self.frames(th)
        return dynamics.mass_matrix_from_frames(self, R, o).reshape(*batch, self.n_joints, self.n_joints)

    def _require_square(self, what: str) -> None:
        if self.n_joints != 3:
            raise ValueError(f"{what} needs an arm with 3 joints (J must be square), this arm has {self.n_joints}")

    def impulse_matrix(self, theta: torch.Tensor) -> torch.Tensor:
        """A(θ) = M(θ) J(θ)⁻¹ of equation (13.3): the torque pulse τ = A v that gives
        the tip, at rest at θ, the velocity v.

        Args: theta: (..., 3).
        Returns: (..., 3, 3) [kg·m]: N·m·s of torque pulse per m/s of tip velocity.
        """
        self._require_square("impulse_matrix")
        batch, (th,) = self._broadcast((theta, "theta", self.n_joints))
        R, o = self.frames(th)
        J, M = self._jacobian_and_mass(R, o)
        # A = M J⁻¹  ⇔  Jᵀ Aᵀ = Mᵀ = M
        A = torch.linalg.solve(J.transpose(-1, -2), M).transpose(-1, -2)
        return A.reshape(*batch, 3, 3)

    def pulse_matrix(self, theta: torch.Tensor) -> torch.Tensor:
        """P(θ) = J(θ) M(θ)⁻¹: the tip velocity per unit torque pulse, v = P τ.

        Args: theta: (..., n).
        Returns: (..., 3, n).
        """
        batch, (th,) = self._broadcast((theta, "theta", self.n_joints))
        R, o = self.frames(th)
        J, M = self._jacobian_and_mass(R, o)
        # P = J M⁻¹  ⇔  M Pᵀ = Jᵀ  (M symmetric)
        P = torch.linalg.solve(M, J.transpose(-1, -2)).transpose(-1, -2)
        return P.reshape(*batch, 3, self.n_joints)

    def pulse_response(self, theta: torch.Tensor, tau: torch.Tensor) -> torch.Tensor:
        """Tip velocity right after a torque pulse τ·δ(t) on the arm at rest at θ.

        v = J M⁻¹ τ (by a linear solve, not an explicit inverse).

        Args: theta: (..., n) [rad]; tau: (..., n) pulse [N·m·s]; batch shapes broadcast.
        Returns: (..., 3) [m/s].
        """
        batch, (th, ta) = self._broadcast((theta, "theta", self.n_joints), (tau, "tau", self.n_joints))
        R, o = self.frames(th)
        J, M = self._jacobian_and_mass(R, o)
        dq = torch.linalg.solve(M, ta.unsqueeze(-1))  # (B, n, 1) joint velocity change
        return (J @ dq).squeeze(-1).reshape(*batch, 3)

    def bias_forces(self, theta: torch.Tensor, dtheta: torch.Tensor) -> torch.Tensor:
        """C(θ, θ̇) θ̇ + g(θ) by recursive Newton–Euler (with this arm's gravity).

        Args: theta, dtheta: (..., n) joint values and velocities.
        Returns: (..., n) joint torques [N·m] that hold the arm at zero acceleration.
        """
        n = self.n_joints
        batch, (th, dth) = self._broadcast((theta, "theta", n), (dtheta, "dtheta", n))
        return dynamics.rnea(self, th, dth, torch.zeros_like(dth)).reshape(*batch, n)

    def inverse_dynamics(self, theta: torch.Tensor, dtheta: torch.Tensor, ddtheta: torch.Tensor) -> torch.Tensor:
        """τ = M θ̈ + C θ̇ + g (13.1), by recursive Newton–Euler.

        Args: theta, dtheta, ddtheta: (..., n).  Returns: (..., n) [N·m].
        """
        n = self.n_joints
        batch, (th, dth, ddth) = self._broadcast((theta, "theta", n), (dtheta, "dtheta", n), (ddtheta, "ddtheta", n))
        return dynamics.rnea(self, th, dth, ddth).reshape(*batch, n)

    def forward_dynamics(self, theta: torch.Tensor, dtheta: torch.Tensor, tau: torch.Tensor) -> torch.Tensor:
        """Joint accelerations θ̈ = M⁻¹ (τ − C θ̇ − g).

        Args: theta, dtheta, tau: (..., n).  Returns: (..., n) [rad/s²].
        """
        n = self.n_joints
        batch, (th, dth, ta) = self._broadcast((theta, "theta", n), (dtheta, "dtheta", n), (tau, "tau", n))
        return dynamics.forward_dynamics(self, th, dth, ta).reshape(*batch, n)

    def simulate(
        self,
        theta: torch.Tensor,
        tau: torch.Tensor,
        pulse_duration: float,
        *,
        dtheta: torch.Tensor | None = None,
        t_end: float | None = None,
        steps_per_pulse: int = 16,
        dt: float | None = None,
    ) -> dynamics.Trajectory:
        """Integrate the full equations of motion (13.1) through a finite pulse.

        A constant torque τ/Δt acts for t ∈ [0, Δt] (so its impulse is τ), then the
        arm moves freely under gravity until ``t_end``.  Classical Runge–Kutta.

        Args:
            theta: (..., n) start configuration; tau: (..., n) pulse [N·m·s].
            pulse_duration: Δt > 0 [s].
            dtheta: (..., n) start velocities (default: at rest).
            t_end: end time [s], ≥ Δt (default Δt: stop when the pulse ends).
            steps_per_pulse: RK4 steps during the pulse.
            dt: step of the free phase (default Δt / steps_per_pulse).
        Returns:
            :class:`~torch_ballistic.dynamics.Trajectory` with t (T,), theta and
            dtheta (T, ..., n), tip and tip_velocity (T, ..., 3).
        """
        n = self.n_joints
        if dtheta is None:
            dtheta = torch.zeros_like(theta) if isinstance(theta, torch.Tensor) else theta
        batch, (th, ta, dth) = self._broadcast((theta, "theta", n), (tau, "tau", n), (dtheta, "dtheta", n))
        return dynamics.simulate(
            self, th, dth, ta, pulse_duration, batch, t_end=t_end, steps_per_pulse=steps_per_pulse, dt=dt
        )

    # ------------------------------------------------------ inverse kinematics
    def inverse_kinematics(
        self,
        points: torch.Tensor,
        *,
        initial: torch.Tensor | None = None,
        tol: float | None = None,
        max_iter: int = 100,
    ) -> torch.Tensor:
        """Joint values that put the tip at the given points.

        Closed form for the default arm (elbow up, θ3 < 0); damped Newton
        (Levenberg–Marquardt) from ``initial`` (default: the zero pose) otherwise.

        Args:
            points: (..., 3) tip positions in the base frame [m].
            initial: (..., n) start of the numeric solver (ignored in closed form).
            tol: position tolerance of the numeric solver [m] (default 1e-10 in
                float64, 1e-5 in float32).
        Returns: (..., n).
        Raises: ValueError naming how many and which points are out of reach.
        """
        if tol is not None and not (isinstance(tol, (int, float)) and math.isfinite(tol) and tol > 0):
            raise ValueError(f"tol must be a finite number > 0 [m], got {tol!r}")
        if not isinstance(max_iter, int) or isinstance(max_iter, bool) or max_iter < 1:
            raise ValueError(f"max_iter must be an int >= 1, got {max_iter!r}")
        batch, (pts,) = self._broadcast((points, "points", 3))
        if self._ik is not None:
            theta, ok = self._ik(pts)
            why = "are out of the arm's reach"
        else:
            if initial is not None:
                _, (initial,) = self._broadcast((initial, "initial", self.n_joints))
                if initial.shape[0] not in (1, pts.shape[0]):
                    raise ValueError(
                        f"initial must broadcast to the points' batch {tuple(batch)}: got "
                        f"{initial.shape[0]} configurations for {pts.shape[0]} points"
                    )
            theta, ok = self._numeric_ik(pts, initial, tol, max_iter)
            why = f"were not reached within {max_iter} iterations (out of reach, or too far from `initial`)"
        if not bool(ok.all()):
            bad = (~ok).nonzero().flatten()
            shown = ", ".join(str(tuple(round(v, 4) for v in pts[i].tolist())) for i in bad[:5])
            raise ValueError(
                f"inverse_kinematics: {len(bad)} of {len(ok)} points {why} "
                f"(flat indices {bad[:5].tolist()}{' ...' if len(bad) > 5 else ''}: {shown})"
            )
        return theta.reshape(*batch, self.n_joints)

    def _numeric_ik(
        self, pts: torch.Tensor, initial: torch.Tensor | None, tol: float | None, max_iter: int
    ) -> tuple[torch.Tensor, torch.Tensor]:
        n = self.n_joints
        if tol is None:
            tol = 1e-10 if self.dtype == torch.float64 else 1e-5
        if initial is None:
            theta = torch.zeros(pts.shape[0], n, dtype=self.dtype, device=self.device)
        else:
            theta = initial.expand(pts.shape[0], n).clone()
        eye = torch.eye(n, dtype=self.dtype, device=self.device)
        lam = torch.full((pts.shape[0], 1, 1), 1e-3, dtype=self.dtype, device=self.device)
        with torch.no_grad():
            for _ in range(max_iter):
                R, o = self.frames(theta)
                err = pts - o[self._tip_frame]  # (B, 3)
                if bool((err.norm(dim=-1) < tol).all()):
                    break
                J = self._tip_jacobian(R, o)  # (B, 3, n)
                Jt = J.transpose(-1, -2)
                step = torch.linalg.solve(Jt @ J + lam * eye, (Jt @ err.unsqueeze(-1))).squeeze(-1)
                cand = theta + step
                _, oc = self.frames(cand)
                better = (pts - oc[self._tip_frame]).norm(dim=-1) < err.norm(dim=-1)
                theta = torch.where(better[:, None], cand, theta)
                lam = torch.where(better[:, None, None], lam * 0.3, lam * 10.0).clamp(1e-12, 1e6)
            _, o = self.frames(theta)
            ok = (pts - o[self._tip_frame]).norm(dim=-1) < tol
        return theta, ok


@dataclass
class _YawPitchPitchIK:
    """Closed-form IK of a yaw–pitch–pitch arm (the chapter's arm), elbow up.

    Geometry read off the chain at the zero pose: the shoulder height h and the
    two link lengths l1, l2.  θ1 = atan2(y, x); in the arm's vertical plane the
    elbow angle θ3 = −acos((ρ² − l1² − l2²)/(2 l1 l2)) (elbow up) and
    θ2 = atan2(z − h, r) − atan2(l2 sin θ3, l1 + l2 cos θ3).
    """

    h: float
    l1: float
    l2: float

    @classmethod
    def from_arm(cls, arm: Arm) -> _YawPitchPitchIK:
        zero = torch.zeros(1, arm.n_joints, dtype=arm.dtype, device=arm.device)
        o = arm.frames(zero)[1].double().cpu()  # (F, 1, 3)
        if arm.n_joints != 3 or not all(arm._revolute):
            raise ValueError("analytic_ik needs a yaw-pitch-pitch arm with 3 revolute joints")
        sh, el, tip = (o[k, 0] for k in (arm._dof_frames[1], arm._dof_frames[2], arm._tip_frame))
        ik = cls(h=float(sh[2]), l1=float((el - sh).norm()), l2=float((tip - el).norm()))
        # check the closed form on a few elbow-up poses: this arm must be of that kind
        probe = torch.tensor(
            [[0.3, 0.2, -0.9], [1.7, -0.4, -1.6], [-2.0, 0.6, -0.5], [2.5, 0.1, -2.2]],
            dtype=arm.dtype,
            device=arm.device,
        )
        pts = arm.frames(probe)[1][arm._tip_frame]
        theta, ok = ik(pts)
        err = float((arm.frames(theta)[1][arm._tip_frame] - pts).norm(dim=-1).max())
        if not bool(ok.all()) or err > (1e-6 if arm.dtype == torch.float64 else 1e-3):
            raise ValueError(
                "analytic_ik: this arm is not a yaw-pitch-pitch arm like the default one (the closed form "
                f"misses the tip by {err:.3g} m); leave analytic_ik off to use the numeric solver"
            )
        return ik

    def __call__(self, pts: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        x, y, z = pts.unbind(-1)
        r = torch.hypot(x, y)
        zz = z - self.h
        c3 = (r * r + zz * zz - self.l1**2 - self.l2**2) / (2 * self.l1 * self.l2)
        ok = (c3.abs() <= 1.0) & (r > 0)
        t3 = -torch.acos(c3.clamp(-1.0, 1.0))
        t2 = torch.atan2(zz, r) - torch.atan2(self.l2 * torch.sin(t3), self.l1 + self.l2 * torch.cos(t3))
        t1 = torch.atan2(y, x)
        return torch.stack([t1, t2, t3], dim=-1), ok


@dataclass(frozen=True)
class Table:
    """The working area: a rectangle on the table z = const in the base frame.

    Defaults: x ∈ [−0.25, 0.25] (short edge), y ∈ [0.10, 0.90] (long edge),
    z = 0 [m], the 15:24 aspect of the chapter's lattice.

    If ``arm`` is given, the table is refused unless every point of it is
    reachable (checked on a dense grid including its edges and corners).
    """

    x: tuple[float, float] = (-0.25, 0.25)
    y: tuple[float, float] = (0.10, 0.90)
    z: float = 0.0
    arm: Arm | None = field(default=None, repr=False, compare=False)

    def __post_init__(self) -> None:
        for name in ("x", "y"):
            lo_hi = getattr(self, name)
            if (
                not isinstance(lo_hi, (tuple, list))
                or len(lo_hi) != 2
                or not all(math.isfinite(float(v)) for v in lo_hi)
                or not lo_hi[0] < lo_hi[1]
            ):
                raise ValueError(f"Table.{name} must be (low, high) with finite low < high, got {lo_hi!r}")
            object.__setattr__(self, name, (float(lo_hi[0]), float(lo_hi[1])))
        if not math.isfinite(float(self.z)):
            raise ValueError(f"Table.z must be finite, got {self.z!r}")
        if self.arm is not None:
            pts = self.grid(41, 41, dtype=self.arm.dtype, device=self.arm.device).reshape(-1, 3)
            try:
                self.arm.inverse_kinematics(pts)
            except ValueError as exc:
                raise ValueError(
                    f"the table x={self.x}, y={self.y}, z={self.z} is not all within reach: {exc}"
                ) from None

    def sample(
        self,
        n: int,
        generator: torch.Generator | None = None,
        dtype: torch.dtype = torch.float64,
        device: str | torch.device = "cpu",
    ) -> torch.Tensor:
        """n points uniform on the table.

        Returns: (n, 3) [m].
        """
        if not isinstance(n, int) or n < 0:
            raise ValueError(f"n must be a non-negative int, got {n!r}")
        uv = torch.rand(n, 2, generator=generator, dtype=dtype, device=device)
        x = self.x[0] + (self.x[1] - self.x[0]) * uv[:, 0]
        y = self.y[0] + (self.y[1] - self.y[0]) * uv[:, 1]
        return torch.stack([x, y, torch.full_like(x, self.z)], dim=-1)

    def grid(
        self, nx: int, ny: int, dtype: torch.dtype = torch.float64, device: str | torch.device = "cpu"
    ) -> torch.Tensor:
        """A regular nx × ny grid over the table, edges included.

        Returns: (nx, ny, 3) [m].
        """
        xs = torch.linspace(*self.x, nx, dtype=dtype, device=device)
        ys = torch.linspace(*self.y, ny, dtype=dtype, device=device)
        gx, gy = torch.meshgrid(xs, ys, indexing="ij")
        return torch.stack([gx, gy, torch.full_like(gx, self.z)], dim=-1)
