"""The arm and its environment: Pinocchio forward dynamics (ABA) with a spring-damper wall."""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from control.model import RobotModel


@dataclass(frozen=True)
class WallSpec:
    """A plane x = x_m; the end-point is in contact where x > x_m.

    The wall pushes back along −x with stiffness [N/m] times penetration plus damping [N s/m]
    times penetration rate, and never pulls. ``x_m = None`` means free space.
    """

    x_m: float | None = None
    stiffness_n_m: float = 5000.0
    damping_n_s_m: float = 20.0


class Plant:
    """A planar arm integrated with semi-implicit Euler at ``substeps`` steps per period.

    State: q [rad], dq [rad/s], t [s]. Forces on the end-point from the environment are applied
    through J' (x, y rows of the end-point Jacobian).
    """

    def __init__(self, model: RobotModel, q0, wall: WallSpec, substeps: int = 4):
        if substeps < 1:
            raise ValueError(f"substeps must be >= 1, got {substeps}")
        self.model = model
        self.q = np.array(q0, dtype=float)
        self.dq = np.zeros(model.nv)
        self.t = 0.0
        self.wall = wall
        self.substeps = substeps
        self.last_contact_force = np.zeros(3)

    def contact_force(self, x: np.ndarray, v: np.ndarray) -> np.ndarray:
        """World force [N] (fx, fy, fz) that the environment applies to the end-point."""
        w = self.wall
        if w.x_m is None:
            return np.zeros(3)
        pen = x[0] - w.x_m
        if pen <= 0.0:
            return np.zeros(3)
        push = w.stiffness_n_m * pen + w.damping_n_s_m * v[0]
        return np.array([-max(push, 0.0), 0.0, 0.0])

    def step(self, tau: np.ndarray, dt: float) -> None:
        """Advance by ``dt`` seconds under joint torques ``tau`` held constant."""
        h = dt / self.substeps
        model = self.model
        for _ in range(self.substeps):
            kin = model.kinematics(self.q, self.dq)
            f = self.contact_force(kin.x, kin.v)
            tau_ext = kin.J[:2].T @ f[:2]
            ddq = model.forward_dynamics(self.q, self.dq, tau + tau_ext)
            self.dq = self.dq + h * ddq
            self.q = self.q + h * self.dq
        self.t += dt
        kin = model.kinematics(self.q, self.dq)
        self.last_contact_force = self.contact_force(kin.x, kin.v)
