"""The robot arm: kinematics from pytorch-kinematics, masses from the URDF.

An :class:`Arm` is built from a URDF (a serial chain of revolute or prismatic
joints whose links carry ``<inertial>`` masses), which it checks and reads once
into a :class:`~torch_ballistic.chain.Chain` (``arm.chain``: plain tuples and
tensors).  Its kinematics — every frame in one forward pass — comes from
:mod:`pytorch_kinematics`; the Jacobians (:mod:`torch_ballistic.chain`) and the
dynamics (mass matrix, recursive Newton–Euler, pulse simulation, in
:mod:`torch_ballistic.dynamics`) are functions of the chain and those frames,
reached through the methods here.

The default arm (:meth:`Arm.default`) is the three-link arm of Ritter,
Martinetz & Schulten, ch. 13, shipped as ``data/ritter_arm.urdf``.

Shapes follow the PyTorch3D convention: ``theta: (..., n)`` means any number of
leading batch dimensions.  Units: metres, radians, kilograms, seconds.
"""

from __future__ import annotations

import functools
import math
import os
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from importlib import resources
from typing import TYPE_CHECKING

import torch

from . import _pk, dynamics, fastphysics
from ._checks import available_device
from .chain import Chain, joint_axes, tip_jacobian
from .ik import YawPitchPitchIK, check_options, solve
from .urdf import locked_urdf, parse_urdf, quiet_parser, read_urdf, serial_path, serial_urdf

if TYPE_CHECKING:
    from pytorch_kinematics.chain import SerialChain

__all__ = ["Arm", "Table", "DEFAULT_GRAVITY"]

DEFAULT_GRAVITY = (0.0, 0.0, -9.81)
"""Gravitational acceleration in the base frame [m/s²] (z up)."""

_DEFAULT_URDF = "ritter_arm.urdf"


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


def _finite(
    value: Sequence[float] | torch.Tensor, name: str, shape: tuple[int, ...], what: str, dtype, device
) -> torch.Tensor:
    """``value`` as a tensor of ``shape``, dtype and device; ValueError unless it is ``what`` (finite)."""
    t = torch.as_tensor(value, dtype=dtype, device=device)
    if t.shape != shape or not bool(torch.isfinite(t).all()):
        raise ValueError(f"{name} must be {what}, got {value!r}")
    return t


def _check(x: torch.Tensor, name: str, last: int, dtype: torch.dtype, device: torch.device) -> torch.Tensor:
    """Validate one input tensor of an arm: type, dtype, device, last dimension, finiteness."""
    if not isinstance(x, torch.Tensor):
        raise TypeError(f"{name} must be a torch.Tensor, got {type(x).__name__}")
    if x.dtype != dtype:
        raise TypeError(
            f"{name} has dtype {x.dtype} but the arm is {dtype}; convert the input or use arm.to(dtype={x.dtype})"
        )
    if x.device != device:
        raise TypeError(f"{name} is on {x.device} but the arm is on {device}")
    if x.dim() == 0 or x.shape[-1] != last:
        raise ValueError(
            f"{name} must have shape (..., {last}), got shape {tuple(x.shape)} "
            f"(last dimension {x.shape[-1] if x.dim() else 'missing'})"
        )
    if not bool(torch.isfinite(x).all()):
        bad = int((~torch.isfinite(x)).any(-1).sum())
        raise ValueError(f"{name} contains NaN or inf (in {bad} of its {x[..., 0].numel()} rows)")
    return x


def _broadcast(
    named: Sequence[tuple[torch.Tensor, str, int]], dtype: torch.dtype, device: torch.device
) -> tuple[tuple[int, ...], list[torch.Tensor]]:
    """Check several inputs (tensor, name, last dimension) and broadcast their batch shapes;
    returns the batch shape and flat (B, k) views."""
    tensors = [_check(x, name, last, dtype, device) for x, name, last in named]
    batch = _broadcast_shapes([tuple(t.shape[:-1]) for t in tensors])
    if batch is None:
        shapes = ", ".join(f"{name} {tuple(x.shape)}" for x, name, _ in named)
        raise ValueError(f"batch shapes do not broadcast: {shapes}")
    flat = [t.expand(*batch, t.shape[-1]).reshape(-1, t.shape[-1]) for t in tensors]
    return tuple(batch), flat


def _refine_chain(pk_chain: SerialChain, frames: list, chain: Chain) -> None:
    """Give pytorch-kinematics' chain the joint origins and axes of ``chain`` (in its dtype).

    pytorch-kinematics parses URDF numbers in float32 (and normalizes axes
    there), so a float64 chain would carry rotations that are orthogonal only
    to ~1e-7.  Taking the static offsets and axes that :class:`Chain` built
    from the URDF's own numbers makes a float64 arm exact.  (Only for the
    pytorch-kinematics layout that keeps them in ``_static_offsets``, and only
    without ``<link><origin>`` offsets; otherwise nothing changes.)
    """
    if not hasattr(pk_chain, "_static_offsets") or pk_chain._static_offsets.shape[0] != len(frames):
        return
    for f in frames[1:]:
        if f.link.offset is not None and not torch.allclose(
            f.link.offset.get_matrix().double(), torch.eye(4, dtype=torch.float64)
        ):
            return
    pk_chain._static_offsets = chain.joint_origins.clone()
    names = pk_chain.get_joint_parameter_names()
    axes = pk_chain.axes.clone()
    for name, row in zip(chain.joint_names, chain.axes, strict=True):
        axes[names.index(name)] = row
    pk_chain.axes = axes
    if hasattr(pk_chain, "_serial_dof_axes"):
        pk_chain._serial_dof_axes = torch.stack([axes[names.index(name)] for name in chain.joint_names])


def _serial_chain(
    urdf: str, links: list[str], chain: Chain, end_link: str, root_link: str, dtype: torch.dtype, device: torch.device
) -> SerialChain:
    """pytorch-kinematics' SerialChain of the chain ``links`` of a model URDF, in ``dtype`` on ``device``,
    with the joint origins and axes of ``chain`` (:func:`_refine_chain`).

    pytorch-kinematics parses URDF numbers in float32 and cannot build a
    SerialChain from a chain already moved to float64: build, then move.
    It is given the chain alone: it copies every link below each chain frame.
    """
    with quiet_parser():
        build = _pk.install().urdf.build_serial_chain_from_urdf  # the submodule (_pk.py)
        pk_chain = build(serial_urdf(urdf, links), end_link, root_link)
    frames = pk_chain._serial_frames
    if [f.name.strip("\n") for f in frames] != list(chain.frame_names):
        raise RuntimeError(
            f"pytorch-kinematics built the chain {[f.name for f in frames]}, but the URDF's chain from the "
            f"root to {end_link!r} is {list(chain.frame_names)}"
        )
    pk_chain = pk_chain.to(dtype=dtype, device=device)
    _refine_chain(pk_chain, frames, chain)
    return pk_chain


class Arm:
    """A serial robot arm: kinematics, masses and dynamics, batched in torch.

    Build one with :meth:`Arm.default` (the chapter's arm) or
    :meth:`Arm.from_urdf`.  All methods take joint configurations
    ``theta: (..., n)`` [rad, or m for prismatic joints] with any leading batch
    dimensions, in the arm's dtype and on its device, and are differentiable.

    The URDF is read once into :attr:`chain`, a :class:`~torch_ballistic.chain.Chain`
    (frames, joint axes and types, masses, centres of mass and inertia tensors
    as plain tuples and tensors); forward kinematics of all frames comes from
    pytorch-kinematics (:meth:`frames`), and the Jacobians and dynamics are
    functions of the chain and those frames (:mod:`torch_ballistic.chain`,
    :mod:`torch_ballistic.dynamics`).

    Attributes:
        urdf: the URDF text the arm was built from.
        model_urdf: the URDF every model of the arm is built from (this one's
            kinematics, the MuJoCo plant's model): ``urdf`` with the joints off
            the chain locked, visuals and collisions dropped, internal entities
            expanded and any DOCTYPE dropped (:func:`~torch_ballistic.chain.locked_urdf`).
        end_link: name of the link whose origin is the end effector ("tip").
        root_link: name of the chain's first link ("" for the URDF's root).
        chain: the chain description from ``root_link`` to ``end_link``, in
            the arm's dtype and on its device.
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
        lock: Mapping[str, float] | None = None,
        home: Sequence[float] | torch.Tensor | None = None,
        gravity: Sequence[float] | torch.Tensor = DEFAULT_GRAVITY,
        dtype: torch.dtype = torch.float64,
        device: str | torch.device = "cpu",
        analytic_ik: bool = False,
    ) -> None:
        """An arm from URDF text; see :meth:`from_urdf` (which also takes a path).

        Raises:
            ValueError: naming the problem and the offending link or joint, for a
                URDF that does not describe a serial chain from ``root_link`` to
                ``end_link`` with finite numbers and masses (see
                :meth:`Chain.from_urdf <torch_ballistic.chain.Chain.from_urdf>`);
                a ``device`` this machine does not have (the message says which
                it has), before any tensor is made.
        """
        if not isinstance(dtype, torch.dtype) or not dtype.is_floating_point:
            raise TypeError(f"dtype must be a floating torch.dtype, got {dtype!r}")
        self.device = available_device(device)
        urdf = read_urdf(urdf)
        self.urdf = urdf
        self.end_link = end_link
        self.root_link = root_link
        self.lock = {str(k): float(v) for k, v in (lock or {}).items()}
        self.dtype = dtype
        # The URDF the models are built from: joints off the chain locked, meshes dropped.
        self.model_urdf = locked_urdf(urdf, end_link, root_link, self.lock)
        urdf = self.model_urdf

        # Check the URDF and read it into the chain description, before
        # pytorch-kinematics sees it (whose errors come from deep inside).
        robot = parse_urdf(urdf)
        links = serial_path(robot, end_link, root_link)
        self.chain: Chain = Chain._from_robot(robot, links, dtype=dtype, device=self.device)
        self.joint_names = list(self.chain.joint_names)
        self.n_joints = self.chain.n_joints
        # pytorch-kinematics' SerialChain, which computes frames() (read by bench/bench_arm.py)
        self._pk_chain = _serial_chain(urdf, links, self.chain, end_link, root_link, dtype, self.device)
        self.gravity = self._as_vector(gravity, "gravity")
        self.home = None if home is None else self._as_joints(home, "home")
        self.tool_orientation: torch.Tensor | None = None  # (3, 3) the end link's orientation at home
        if self.home is not None:
            self.tool_orientation = self.frames(self.home[None])[0][self.chain.tip_frame, 0]
        self._ik: YawPitchPitchIK | None = None  # the closed form, if any
        if analytic_ik:
            self._ik = YawPitchPitchIK.from_chain(self.chain, self.frames)

    # ------------------------------------------------------------------ build
    @classmethod
    def default(
        cls,
        dtype: torch.dtype = torch.float64,
        device: str | torch.device = "cpu",
        gravity: Sequence[float] | torch.Tensor = DEFAULT_GRAVITY,
    ) -> Arm:
        """The default arm: the three-link Ritter arm (see the package README), from the packaged URDF.

        A yaw joint at the base, a 0.5 m column, shoulder and elbow about −y,
        two 0.75 m links, unit point masses at the shoulder, the elbow and the
        tip.  Inverse kinematics is in closed form (elbow up).

        Args:
            dtype, device: of all tensors.
            gravity: (3,) [m/s²] in the base frame.
        """
        text = resources.files("torch_ballistic").joinpath("data", _DEFAULT_URDF).read_text("utf-8")
        return cls(text, "tip", gravity=gravity, dtype=dtype, device=device, analytic_ik=True)

    @classmethod
    def from_urdf(
        cls,
        urdf: str | bytes | os.PathLike,
        end_link: str = "tip",
        *,
        root_link: str = "",
        lock: Mapping[str, float] | None = None,
        home: Sequence[float] | torch.Tensor | None = None,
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
            dtype, device: of all tensors; the device is the CPU or, where CUDA
                is available, a CUDA device.  pytorch-kinematics reads URDF
                numbers in float32; the arm rebuilds the joint origins and axes
                from the URDF text in its own dtype, so a float64 arm is exact
                (for the pytorch-kinematics layouts it knows; otherwise the
                float32-rounded numbers stay).

        Raises:
            ValueError: naming the problem and the offending link or joint, for
                a URDF that :meth:`Chain.from_urdf <torch_ballistic.chain.Chain.from_urdf>`
                refuses (text that does not parse, a missing or unreached link,
                an unsupported joint, links and joints that are not a tree, a
                non-finite number, a negative mass or a bad inertia tensor, a
                chain without a movable joint or without masses, an external
                DTD or entity, a URDF beyond the size limits of
                :mod:`torch_ballistic.urdf`), or a link with mass off the chain
                hanging from a movable joint; a ``device``
                this machine does not have.
        """
        return cls(urdf, end_link, root_link=root_link, lock=lock, home=home, gravity=gravity, dtype=dtype,
                   device=device)  # fmt: skip

    def to(self, dtype: torch.dtype | None = None, device: str | torch.device | None = None) -> Arm:
        """A copy of this arm in another dtype and/or on another device."""
        return Arm(
            self.urdf,
            self.end_link,
            root_link=self.root_link,
            lock=self.lock,
            home=None if self.home is None else self.home.tolist(),
            gravity=self.gravity.tolist(),
            dtype=dtype or self.dtype,
            device=device if device is not None else self.device,
            analytic_ik=self._ik is not None,
        )

    def __repr__(self) -> str:
        return (
            f"Arm(joints={self.joint_names}, end_link={self.end_link!r}, "
            f"masses={[b.mass for b in self.chain.bodies]}, dtype={self.dtype}, device={self.device})"
        )

    # ------------------------------------------------------------- checking
    def _as_vector(self, value: Sequence[float] | torch.Tensor, name: str) -> torch.Tensor:
        return _finite(value, name, (3,), "3 finite numbers", self.dtype, self.device)

    def _as_joints(self, value: Sequence[float] | torch.Tensor, name: str) -> torch.Tensor:
        what = f"{self.n_joints} finite joint values (one per joint)"
        return _finite(value, name, (self.n_joints,), what, self.dtype, self.device)

    def _broadcast(self, *named: tuple[torch.Tensor, str, int]) -> tuple[tuple[int, ...], list[torch.Tensor]]:
        """Check several inputs (:func:`_check`) and broadcast their batch shapes; returns flat (B, k) views."""
        return _broadcast(named, self.dtype, self.device)

    # ----------------------------------------------------------- kinematics
    def frames(self, theta: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """World rotation and origin of every frame of the chain, one FK pass.

        Args:
            theta: (B, n) joint values (already validated and flattened).
        Returns:
            R: (F, B, 3, 3) frame orientations; o: (F, B, 3) frame origins [m].
        """
        T = self._pk_chain.forward_kinematics_tensor(theta, analytical_grad=False)  # (F, B, 4, 4)
        return T[..., :3, :3], T[..., :3, 3]

    def forward_kinematics(self, theta: torch.Tensor) -> torch.Tensor:
        """Tip position q(θ).

        Args: theta: (..., n) joint values.
        Returns: (..., 3) end-effector position in the base frame [m].
        """
        batch, (th,) = self._broadcast((theta, "theta", self.n_joints))
        _, o = self.frames(th)
        return o[self.chain.tip_frame].reshape(*batch, 3)

    def jacobian(self, theta: torch.Tensor) -> torch.Tensor:
        """Linear Jacobian J(θ) = ∂q/∂θ of the tip, base frame.

        Args: theta: (..., n).
        Returns: (..., 3, n) [m/rad].
        """
        batch, (th,) = self._broadcast((theta, "theta", self.n_joints))
        R, o = self.frames(th)
        return tip_jacobian(self.chain, R, o).reshape(*batch, 3, self.n_joints)

    def _jacobian_and_mass(self, R: torch.Tensor, o: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """J (B, 3, n) and M (B, n, n) from one FK pass, sharing the joint axes."""
        axes = joint_axes(self.chain, R, o)
        J = tip_jacobian(self.chain, R, o, axes=axes)
        return J, dynamics.mass_matrix_from_frames(self.chain, R, o, axes=axes, tip_jacobian=J)

    # ------------------------------------------------------------- dynamics
    def mass_matrix(self, theta: torch.Tensor) -> torch.Tensor:
        """Joint-space inertia matrix M(θ), symmetric positive definite.

        M = Σ_links m Jᵥᵀ Jᵥ + J_ωᵀ R I Rᵀ J_ω over the links' centres of mass.

        Args: theta: (..., n).
        Returns: (..., n, n) [kg·m², per joint unit].
        """
        batch, (th,) = self._broadcast((theta, "theta", self.n_joints))
        R, o = self.frames(th)
        return dynamics.mass_matrix_from_frames(self.chain, R, o).reshape(*batch, self.n_joints, self.n_joints)

    def impulse_matrix(self, theta: torch.Tensor) -> torch.Tensor:
        """The torque pulse per tip velocity, τ = A(θ) v, for the tip at rest at θ.

        For n = 3 joints, A(θ) = M(θ) J(θ)⁻¹ of equation (13.3).  For n > 3 the
        pulses that give the tip the velocity v form an affine space; A(θ) =
        Jᵀ (J M⁻¹ Jᵀ)⁻¹ picks the one of least kinetic energy ½ τᵀ M⁻¹ τ
        (the dynamically consistent inverse; J M⁻¹ Jᵀ is the inverse of the
        operational-space inertia), which equals M J⁻¹ for n = 3.

        Args: theta: (..., n).
        Returns: (..., n, 3) [kg·m]: N·m·s of torque pulse per m/s of tip velocity.
        """
        n = self.n_joints
        if n < 3:
            raise ValueError(f"impulse_matrix needs an arm with at least 3 joints (J of rank 3), this one has {n}")
        batch, (th,) = self._broadcast((theta, "theta", n))
        R, o = self.frames(th)
        return dynamics.impulse_matrix(*self._jacobian_and_mass(R, o)).reshape(*batch, n, 3)

    def pulse_matrix(self, theta: torch.Tensor) -> torch.Tensor:
        """P(θ) = J(θ) M(θ)⁻¹: the tip velocity per unit torque pulse, v = P τ.

        Args: theta: (..., n).
        Returns: (..., 3, n).
        """
        batch, (th,) = self._broadcast((theta, "theta", self.n_joints))
        R, o = self.frames(th)
        return dynamics.pulse_matrix(*self._jacobian_and_mass(R, o)).reshape(*batch, 3, self.n_joints)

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
        R, o = self.frames(th)
        return dynamics.rnea(self.chain, R, o, dth, torch.zeros_like(dth), self.gravity).reshape(*batch, n)

    def inverse_dynamics(self, theta: torch.Tensor, dtheta: torch.Tensor, ddtheta: torch.Tensor) -> torch.Tensor:
        """τ = M θ̈ + C θ̇ + g (13.1), by recursive Newton–Euler.

        Args: theta, dtheta, ddtheta: (..., n).  Returns: (..., n) [N·m].
        """
        n = self.n_joints
        batch, (th, dth, ddth) = self._broadcast((theta, "theta", n), (dtheta, "dtheta", n), (ddtheta, "ddtheta", n))
        R, o = self.frames(th)
        return dynamics.rnea(self.chain, R, o, dth, ddth, self.gravity).reshape(*batch, n)

    def forward_dynamics(self, theta: torch.Tensor, dtheta: torch.Tensor, tau: torch.Tensor) -> torch.Tensor:
        """Joint accelerations θ̈ = M⁻¹ (τ − C θ̇ − g).

        Args: theta, dtheta, tau: (..., n).  Returns: (..., n) [rad/s²].
        """
        n = self.n_joints
        batch, (th, dth, ta) = self._broadcast((theta, "theta", n), (dtheta, "dtheta", n), (tau, "tau", n))
        R, o = self.frames(th)
        return dynamics.forward_dynamics(self.chain, R, o, dth, ta, self.gravity).reshape(*batch, n)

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
        hold: torch.Tensor | Callable[[torch.Tensor], torch.Tensor] | None = None,
    ) -> dynamics.Trajectory:
        """Integrate the full equations of motion (13.1) through a finite pulse.

        A constant torque τ/Δt acts for t ∈ [0, Δt] (so its impulse is τ), then the
        arm moves freely under gravity until ``t_end``; a holding torque τ_hold acts
        throughout if given.  Classical Runge–Kutta.

        Args:
            theta: (..., n) start configuration; tau: (..., n) pulse [N·m·s].
            pulse_duration: Δt > 0 [s].
            dtheta: (..., n) start velocities (default: at rest).
            t_end: end time [s], ≥ Δt (default Δt: stop when the pulse ends).
            steps_per_pulse: RK4 steps during the pulse.
            dt: step of the free phase (default Δt / steps_per_pulse).
            hold: τ_hold [N·m]: a (..., n) tensor, or a function of the configuration
                (B, n) → (B, n) (B the flattened batch) evaluated at every stage.
        Returns:
            :class:`~torch_ballistic.dynamics.Trajectory` with t (T,), theta and
            dtheta (T, ..., n), tip and tip_velocity (T, ..., 3).
        """
        n = self.n_joints
        if dtheta is None:
            dtheta = torch.zeros_like(theta) if isinstance(theta, torch.Tensor) else theta
        named = [(theta, "theta", n), (tau, "tau", n), (dtheta, "dtheta", n)]
        if isinstance(hold, torch.Tensor):
            named.append((hold, "hold", n))
        elif hold is not None and not callable(hold):
            raise TypeError(f"hold must be a tensor of torques, a function of θ, or None; got {type(hold).__name__}")
        batch, (th, ta, dth, *rest) = self._broadcast(*named)
        return dynamics.simulate(self.chain, self.frames, self.gravity, th, dth, ta, pulse_duration, batch, t_end=t_end,
                                 steps_per_pulse=steps_per_pulse, dt=dt, hold=rest[0] if rest else hold)  # fmt: skip

    def gravity_torque(self, theta: torch.Tensor) -> torch.Tensor:
        """g(θ): the joint torques that hold the arm at rest at θ against gravity [N·m].

        Args: theta: (..., n).  Returns: (..., n).
        """
        return self.bias_forces(theta, torch.zeros_like(theta) if isinstance(theta, torch.Tensor) else theta)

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

        Closed form for the default arm (elbow up, θ3 < 0).  For an arm with a
        home posture (:attr:`home`, e.g. a robot of :mod:`torch_ballistic.robots`):
        damped least squares from the home posture on the tip position and, for
        n ≥ 6 joints, the tool orientation of the home posture
        (:attr:`tool_orientation`), a posture term toward home in the null space,
        steps limited to 0.2 rad, the URDF's joint limits enforced: the table
        maps to one smooth branch of solutions.  Otherwise damped Newton
        (Levenberg–Marquardt) on the position from ``initial`` (default: the zero pose).

        Args:
            points: (..., 3) tip positions in the base frame [m].
            initial: (..., n) start of the numeric solver (ignored in closed form).
            tol: position tolerance of the numeric solver [m] (default 1e-10 in
                float64, 1e-5 in float32).
        Returns: (..., n).
        Raises: ValueError naming how many and which points are out of reach.
        """
        check_options(tol, max_iter)
        batch, (pts,) = self._broadcast((points, "points", 3))
        if initial is not None and self._ik is None and self.home is None:  # the numeric solver's start
            _, (initial,) = self._broadcast((initial, "initial", self.n_joints))
            if initial.shape[0] not in (1, pts.shape[0]):
                raise ValueError(
                    f"initial must broadcast to the points' batch {tuple(batch)}: got "
                    f"{initial.shape[0]} configurations for {pts.shape[0]} points"
                )
        home = None if self.home is None else (self.home, self.tool_orientation)
        theta = solve(self.chain, _ik_frames(self, pts), pts, closed_form=self._ik, home=home, initial=initial,
                      tol=tol, max_iter=max_iter)  # fmt: skip
        return theta.reshape(*batch, self.n_joints)


def _ik_frames(arm: Arm, pts: torch.Tensor) -> Callable[[torch.Tensor], tuple[torch.Tensor, torch.Tensor]]:
    """The forward kinematics the numeric solvers iterate on: the compiled kernels' where they
    apply to these points (a CPU float tensor without a gradient to track; the same frames to
    ~1e-15), else :meth:`Arm.frames`. (The closed form takes neither.)"""
    if arm._ik is None and fastphysics.applies(pts):
        return functools.partial(fastphysics.arm_frames, arm)  # (an Arm's own frames only; refusals: torch)
    return arm.frames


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
