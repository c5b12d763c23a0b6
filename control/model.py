"""The one adapter between the laws and Pinocchio.

A :class:`RobotModel` wraps a Pinocchio model, the frame that is the end-point, and the task space
in which the impedance is expressed. It answers the questions the laws ask — forward kinematics
L(θ), the Jacobian J(θ), the drift J̇ω, the joint inertia I(θ), the Coriolis/centrifugal vector
C(θ, ω), gravity S(θ) and forward dynamics — and nothing else. Pinocchio's mutable ``Data`` lives
inside the object, so one instance must not be shared between threads.
"""
from __future__ import annotations

import enum
from typing import NamedTuple, Sequence

import numpy as np
import pinocchio as pin


class TaskSpace(enum.Enum):
    """Coordinates of the end-point in which X, V, K, B and M are expressed."""

    XY = "xy"  # planar position (x, y) [m]
    XYPHI = "xyphi"  # planar position and orientation (x [m], y [m], φ [rad])

    @property
    def dim(self) -> int:
        return {TaskSpace.XY: 2, TaskSpace.XYPHI: 3}[self]


class Kinematics(NamedTuple):
    """End-point kinematics at one joint state.

    x: (m,) end-point coordinates L(θ); J: (m, n) Jacobian; v: (m,) end-point velocity J ω;
    dJ_dq: (m,) drift term J̇ ω.
    """

    x: np.ndarray
    J: np.ndarray
    v: np.ndarray
    dJ_dq: np.ndarray


_LWA = pin.ReferenceFrame.LOCAL_WORLD_ALIGNED


class RobotModel:
    """A rigid-body arm with a designated end-point frame and task space."""

    def __init__(self, model: pin.Model, tip_frame: str, task_space: TaskSpace, name: str = "arm"):
        if not model.existFrame(tip_frame):
            names = [f.name for f in model.frames]
            raise ValueError(f"tip frame {tip_frame!r} not in the model; frames are {names}")
        self.name = name
        self.pin_model = model
        self.data = model.createData()
        self.tip_id = model.getFrameId(tip_frame)
        self.task_space = task_space
        if task_space is TaskSpace.XY:
            self._rows = np.array([0, 1])
        else:
            self._rows = np.array([0, 1, 5])

    @property
    def nq(self) -> int:
        return self.pin_model.nq

    @property
    def nv(self) -> int:
        return self.pin_model.nv

    @property
    def task_dim(self) -> int:
        return self.task_space.dim

    def _pose(self) -> np.ndarray:
        oMf = self.data.oMf[self.tip_id]
        p = oMf.translation
        if self.task_space is TaskSpace.XY:
            return np.array([p[0], p[1]])
        R = oMf.rotation
        return np.array([p[0], p[1], np.arctan2(R[1, 0], R[0, 0])])

    def endpoint(self, q: np.ndarray) -> np.ndarray:
        """L(θ): end-point coordinates, shape (m,)."""
        pin.framesForwardKinematics(self.pin_model, self.data, q)
        return self._pose()

    def kinematics(self, q: np.ndarray, dq: np.ndarray) -> Kinematics:
        """L(θ), J(θ), V = J ω and J̇ ω in one pass."""
        m, d, fid = self.pin_model, self.data, self.tip_id
        pin.forwardKinematics(m, d, q, dq, np.zeros(m.nv))
        pin.updateFramePlacement(m, d, fid)
        J6 = pin.computeFrameJacobian(m, d, q, fid, _LWA)
        J = J6[self._rows]
        drift = pin.getFrameClassicalAcceleration(m, d, fid, _LWA).vector[self._rows]
        return Kinematics(self._pose(), J, J @ dq, drift)

    def gravity(self, q: np.ndarray) -> np.ndarray:
        """S(θ): joint torques that hold the arm against gravity, shape (n,)."""
        return pin.computeGeneralizedGravity(self.pin_model, self.data, q).copy()

    def mass_matrix(self, q: np.ndarray) -> np.ndarray:
        """I(θ): joint-space inertia, symmetric (n, n)."""
        M = pin.crba(self.pin_model, self.data, q)
        return np.triu(M) + np.triu(M, 1).T

    def coriolis(self, q: np.ndarray, dq: np.ndarray) -> np.ndarray:
        """C(θ, ω): Coriolis and centrifugal joint torques, shape (n,)."""
        nle = pin.nonLinearEffects(self.pin_model, self.data, q, dq)
        return nle - self.gravity(q)

    def forward_dynamics(self, q: np.ndarray, dq: np.ndarray, tau: np.ndarray) -> np.ndarray:
        """dω/dt from I dω/dt + C + S = tau (articulated-body algorithm)."""
        return pin.aba(self.pin_model, self.data, q, dq, tau).copy()


def _rod_inertia(mass: float, length: float) -> pin.Inertia:
    """Uniform thin rod along local x, pivot at the origin; about its centre I = m L² / 12."""
    i_c = mass * length**2 / 12.0
    # A thin rod has no inertia about its own axis; a tiny value keeps the tensor positive.
    eps = 1e-9 * max(mass, 1e-9)
    return pin.Inertia(mass, np.array([length / 2.0, 0.0, 0.0]), np.diag([eps, i_c + eps, i_c]))


def planar_chain(
    lengths: Sequence[float],
    masses: Sequence[float] | None = None,
    density: float | None = None,
    gravity: Sequence[float] = (0.0, -9.81, 0.0),
    task_space: TaskSpace = TaskSpace.XY,
    name: str = "planar",
) -> RobotModel:
    """A planar serial arm of uniform rods, revolute joints about z, moving in the x-y plane.

    lengths: link lengths [m]. masses: link masses [kg], or ``density`` [kg/m] to derive them
    (default 1 kg/m). gravity: [m/s²] in the world frame; (0, -9.81, 0) is a vertical plane,
    (0, 0, -9.81) a horizontal (SCARA-like) one. Joint i is measured from link i−1 (joint 1 from
    +x). The end-point frame ``tip`` is at the far end of the last link.
    """
    lengths = [float(v) for v in lengths]
    if not lengths or any(not np.isfinite(v) or v <= 0 for v in lengths):
        raise ValueError(f"link lengths must be a non-empty list of positive metres, got {lengths}")
    if masses is None:
        rho = 1.0 if density is None else float(density)
        if not np.isfinite(rho) or rho <= 0:
            raise ValueError(f"density must be a positive number of kg/m, got {density}")
        masses = [rho * length for length in lengths]
    masses = [float(v) for v in masses]
    if len(masses) != len(lengths) or any(not np.isfinite(v) or v <= 0 for v in masses):
        raise ValueError(
            f"masses must be {len(lengths)} positive kg values (one per link), got {masses}"
        )
    model = pin.Model()
    model.name = name
    model.gravity = pin.Motion(np.array([float(g) for g in gravity]), np.zeros(3))
    parent = 0
    offset = 0.0
    for i, (length, mass) in enumerate(zip(lengths, masses), start=1):
        placement = pin.SE3(np.eye(3), np.array([offset, 0.0, 0.0]))
        jid = model.addJoint(parent, pin.JointModelRZ(), placement, f"joint{i}")
        model.appendBodyToJoint(jid, _rod_inertia(mass, length), pin.SE3.Identity())
        model.addFrame(pin.Frame(f"link{i}", jid, 0, pin.SE3.Identity(), pin.FrameType.BODY))
        parent, offset = jid, length
    tip = pin.SE3(np.eye(3), np.array([offset, 0.0, 0.0]))
    model.addFrame(pin.Frame("tip", parent, 0, tip, pin.FrameType.OP_FRAME))
    return RobotModel(model, "tip", task_space, name=name)
