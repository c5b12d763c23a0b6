"""The one adapter between the laws and Pinocchio.

A :class:`RobotModel` wraps a Pinocchio model, the frame that is the end-point, and the task space
in which the impedance is expressed. It answers the questions the laws ask — forward kinematics
L(θ), the Jacobian J(θ), the drift J̇ω, the joint inertia I(θ), the Coriolis/centrifugal vector
C(θ, ω), gravity S(θ) and forward dynamics — and nothing else. Pinocchio's mutable ``Data`` lives
inside the object, so one instance must not be shared between threads.

Task-space coordinates X (shape (m,)):

- ``XY``: (x, y) [m]; ``XYPHI``: (x, y, φ) [m, m, rad], φ the rotation about world z;
- ``SPATIAL``: (x, y, z, rx, ry, rz) [m, rad]: position and the rotation vector log3(R) of the
  end-point orientation R in the world frame.

Velocities V = J ω are (linear, angular) in world-aligned axes at the end-point. The difference
X0 − X is :meth:`RobotModel.task_error`: a plain difference for positions, wrapped to (−π, π] for
φ, and log3(R0 Rᵀ) (world frame) for a spatial orientation, so orientation errors live on SO(3).
"""
from __future__ import annotations

import enum
import math
from typing import NamedTuple, Sequence

import numpy as np
import pinocchio as pin


class TaskSpace(enum.StrEnum):
    """Coordinates of the end-point in which X, V, K, B and M are expressed."""

    XY = "xy"  # planar position (x, y) [m]
    XYPHI = "xyphi"  # planar position and orientation (x [m], y [m], φ [rad])
    SPATIAL = "spatial"  # position [m] and rotation vector [rad], 6-D

    @property
    def dim(self) -> int:
        return _DIMS[self]


_DIMS = {TaskSpace.XY: 2, TaskSpace.XYPHI: 3, TaskSpace.SPATIAL: 6}
_ROWS = {TaskSpace.XY: [0, 1], TaskSpace.XYPHI: [0, 1, 5], TaskSpace.SPATIAL: [0, 1, 2, 3, 4, 5]}


class Kinematics(NamedTuple):
    """End-point kinematics at one joint state.

    x: (m,) end-point coordinates L(θ); J: (m, n) Jacobian; v: (m,) end-point velocity J ω;
    dJ_dq: (m,) drift term J̇ ω (None from ``kinematics(..., drift=False)``); R: (3, 3) the
    end-point rotation whose log3 is x[3:] (SPATIAL; None otherwise), for :meth:`RobotModel.task_error`.
    """

    x: np.ndarray
    J: np.ndarray
    v: np.ndarray
    dJ_dq: np.ndarray
    R: np.ndarray | None = None


class Dynamics(NamedTuple):
    """Everything the inertia-shaping law needs at one joint state, from one Pinocchio pass.

    kin: end-point kinematics; mass: (n, n) I(θ); nle: (n,) C(θ, ω) + S(θ); gravity: (n,) S(θ).
    """

    kin: Kinematics
    mass: np.ndarray
    nle: np.ndarray
    gravity: np.ndarray


_LWA = pin.ReferenceFrame.LOCAL_WORLD_ALIGNED
_F8 = np.dtype(np.float64)
_TWO_PI = 2.0 * math.pi
# Enum members as module constants: ``TaskSpace.XY`` looked up on the class costs ~850
# instructions a time (an Enum class attribute is not a cached look-up), a module constant ~50.
_XY, _XYPHI, _SPATIAL = TaskSpace.XY, TaskSpace.XYPHI, TaskSpace.SPATIAL
_new_tuple = tuple.__new__  # a named tuple made as a tuple is (its own __new__ is Python code)


class RobotModel:
    """A rigid-body arm with a designated end-point frame and task space."""

    def __init__(self, model: pin.Model, tip_frame: str, task_space: TaskSpace, name: str = "arm"):
        if not model.existFrame(tip_frame):
            names = [f.name for f in model.frames]
            raise ValueError(f"tip frame {tip_frame!r} not in the model; frames are {names}")
        if not isinstance(task_space, TaskSpace):
            raise ValueError(
                f"task_space must be one of {[t.value for t in TaskSpace]}, got {task_space!r}"
            )
        self.name = name
        self.pin_model = model
        self.data = model.createData()
        self.tip_id = model.getFrameId(tip_frame)
        self.task_space = task_space
        self._rows = np.array(_ROWS[task_space])
        self._all_rows = task_space is TaskSpace.SPATIAL
        self._zero_v = np.zeros(model.nv)
        self._x0_key, self._R0 = None, None  # _rotation_of's last x0 and its rotation
        # Live views into ``data`` (Pinocchio updates them in place): no per-call lookups (each
        # ``SE3.translation`` / ``.rotation`` makes a new view, ~0.2 us).
        self._oMf = self.data.oMf[self.tip_id]
        self._p, self._R = self._oMf.translation, self._oMf.rotation
        self._M, self._nle, self._g = self.data.M, self.data.nle, self.data.g
        for view in (self._p, self._R, self._M, self._nle, self._g):
            view.setflags(write=False)
        # Whether pin.aba hands back an array of its own (this Pinocchio copies Data.ddq out) or
        # a view into Data, which forward_dynamics must copy: asked once, at the neutral pose.
        z = np.zeros(model.nv)
        self._aba_owns = not np.shares_memory(pin.aba(model, self.data, pin.neutral(model), z, z), self.data.ddq)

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
        p = self._p
        if self.task_space is _XY:
            return p[:2].copy()  # p is a live view into Data: copy
        R = self._R
        if self.task_space is _XYPHI:
            return np.array([p[0], p[1], math.atan2(R[1, 0], R[0, 0])])
        return np.concatenate((p, pin.log3(R)))

    def task_error(self, x0: np.ndarray, x: np.ndarray, R: np.ndarray | None = None) -> np.ndarray:
        """X0 − X in the task space, shape (m,): orientation parts on S¹ or SO(3), see module doc.

        R: for SPATIAL, the rotation that x[3:] is the log3 of, when at hand (``Kinematics.R``):
        the error is then log3(R0 Rᵀ) from R itself, one exp3 fewer (the same error to rounding)."""
        d = x0 - x
        if self.task_space is _XYPHI:
            phi = d[2]
            if phi > math.pi or phi <= -math.pi:  # only out-of-range values are touched
                d[2] = phi - _TWO_PI * math.floor((phi + math.pi) / _TWO_PI)
                if d[2] <= -math.pi:
                    d[2] += _TWO_PI
        elif self.task_space is _SPATIAL:
            Rt = pin.exp3(-x[3:]) if R is None else R.T  # exp3(−r) = exp3(r)ᵀ
            d[3:] = pin.log3(self._rotation_of(x0).dot(Rt))
        return d

    def _rotation_of(self, x0: np.ndarray) -> np.ndarray:
        """exp3(x0[3:]), kept for the last x0 seen (compared by value: a settled setpoint is the
        same x0 cycle after cycle, so the law makes one Pinocchio call fewer; the same bits)."""
        if x0.dtype is not _F8:  # (bytes compare values only within one dtype)
            return pin.exp3(x0[3:])
        key = x0.tobytes()
        if key != self._x0_key:
            R0 = pin.exp3(x0[3:])
            R0.setflags(write=False)  # (handed out again: nobody may change it)
            self._x0_key, self._R0 = key, R0
        return self._R0

    def endpoint(self, q: np.ndarray) -> np.ndarray:
        """L(θ): end-point coordinates, shape (m,)."""
        pin.framesForwardKinematics(self.pin_model, self.data, q)
        return self._pose()

    def tip_position(self, q: np.ndarray) -> np.ndarray:
        """The end-point's position [m] in world axes, (3,), from one placement pass (no
        velocities, no Jacobian): the same numbers as ``kinematics(q, ·)`` gives (a copy)."""
        m, d = self.pin_model, self.data
        pin.forwardKinematics(m, d, q)
        pin.updateFramePlacement(m, d, self.tip_id)
        # The live view of the placement just updated: no SE3.translation view made a call (the
        # simulated plant asks this every sub-step)
        return self._p.copy()

    def tip_rotation(self, q: np.ndarray) -> np.ndarray:
        """The end-point frame's axes in world axes, (3, 3) (a copy): the flange a force/torque
        sensor is mounted on (drivers.ft_device.task_wrench)."""
        m, d = self.pin_model, self.data
        pin.forwardKinematics(m, d, q)
        return pin.updateFramePlacement(m, d, self.tip_id).rotation.copy()

    def kinematics(self, q: np.ndarray, dq: np.ndarray, drift: bool = True,
                   out: tuple[np.ndarray, np.ndarray] | None = None) -> Kinematics:
        """L(θ), J(θ), V = J ω and J̇ ω in one pass.

        drift=False: without J̇ ω (``dJ_dq`` is None), from one ``computeJointJacobians`` pass
        (placements and joint Jacobians, no velocities or accelerations): all the stiffness law
        needs, ~1.5 us less for the 7-DOF arm. x is the same either way; J and v agree to
        rounding (~1e-16: Pinocchio forms the frame Jacobian by another route).

        out: with drift=False, (x, v) float64 C-contiguous arrays of shape (m,) to write L(θ) and
        J ω into (the same bits as without; the returned x and v are those arrays, and R is then
        a read-only live view into Data, rewritten by the next kinematics pass, not a copy)."""
        m, d, fid = self.pin_model, self.data, self.tip_id
        if not drift:
            pin.computeJointJacobians(m, d, q)
            pin.updateFramePlacement(m, d, fid)
            J = pin.getFrameJacobian(m, d, fid, _LWA)
            if self._all_rows:  # SPATIAL, inline (_select_rows, _pose): the 7-DOF cycle's case
                R = self._R
                if out is None:
                    R = R.copy()  # (a live view into Data otherwise)
                    return Kinematics(np.concatenate((self._p, pin.log3(R))), J, J.dot(dq), None, R)
                x, v = out
                np.concatenate((self._p, pin.log3(R)), out=x)
                # R: the read-only live view, valid until the next Pinocchio pass on this model
                # (the law uses it at once; ~2.7k instructions less than a copy)
                return _new_tuple(Kinematics, (x, J, J.dot(dq, out=v), None, R))  # (~1.5k instructions less)
            J = self._select_rows(J)
            if out is None:
                return Kinematics(self._pose(), J, J.dot(dq), None)
            x, v = out
            x[...] = self._pose()
            return Kinematics(x, J, J.dot(dq, out=v), None)
        if out is not None:
            raise ValueError("kinematics: out is for drift=False")
        pin.forwardKinematics(m, d, q, dq, self._zero_v)
        pin.updateFramePlacement(m, d, fid)
        J = self._select_rows(pin.computeFrameJacobian(m, d, q, fid, _LWA))
        drift = self._drift()
        return Kinematics(self._pose(), J, J.dot(dq), drift)

    def _select_rows(self, J6: np.ndarray) -> np.ndarray:
        """The task rows of a fresh 6×n frame Jacobian (``take``: 3× cheaper than fancy indexing)."""
        if self._all_rows:
            return J6
        if self.task_space is _XY:
            return J6[:2]
        return J6.take(self._rows, axis=0)

    def _drift(self) -> np.ndarray:
        """J̇ω from the frame's classical acceleration at zero dω/dt, a copy of the task rows."""
        acc = pin.getFrameClassicalAcceleration(self.pin_model, self.data, self.tip_id, _LWA)
        # Motion.vector is a view into ``acc`` that does not keep it alive: copy before ``acc`` dies.
        return np.array(acc.vector) if self._all_rows else acc.vector[self._rows]

    def dynamics(self, q: np.ndarray, dq: np.ndarray) -> Dynamics:
        """Kinematics, I(θ), C + S and S(θ) from one ``pin.computeAllTerms`` pass (copies)."""
        dyn = self.dynamics_views(q, dq)
        return Dynamics(dyn.kin, dyn.mass.copy(), dyn.nle.copy(), dyn.gravity.copy())

    def dynamics_views(self, q: np.ndarray, dq: np.ndarray) -> Dynamics:
        """As :meth:`dynamics`, but mass, nle and gravity are read-only views into this model's
        Pinocchio Data, overwritten by the next call on the model: for the laws, which use them
        at once and copy what they return. Kinematics arrays are fresh."""
        m, d, fid = self.pin_model, self.data, self.tip_id
        pin.computeAllTerms(m, d, q, dq)  # fills oMi, J, a (at zero dω/dt), M (symmetric), nle, g
        pin.updateFramePlacement(m, d, fid)
        J = self._select_rows(pin.getFrameJacobian(m, d, fid, _LWA))
        return Dynamics(Kinematics(self._pose(), J, J.dot(dq), self._drift()), self._M, self._nle, self._g)

    def gravity(self, q: np.ndarray, out: np.ndarray | None = None) -> np.ndarray:
        """S(θ): joint torques that hold the arm against gravity, shape (n,) (written into
        ``out`` and returned, when given)."""
        g = pin.computeGeneralizedGravity(self.pin_model, self.data, q)
        if out is None:
            return g.copy()
        out[...] = g
        return out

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
        ddq = pin.aba(self.pin_model, self.data, q, dq, tau)
        # (the simulated plant asks this every sub-step: no second copy when aba made one)
        return ddq if self._aba_owns else ddq.copy()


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
    if masses is not None and density is not None:
        raise ValueError("give link masses or a density, not both")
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
    gravity = [float(g) for g in gravity]
    if len(gravity) != 3 or not all(np.isfinite(gravity)):
        raise ValueError(f"gravity must be 3 finite values in m/s², got {gravity}")
    model = pin.Model()
    model.name = name
    model.gravity = pin.Motion(np.array(gravity), np.zeros(3))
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
