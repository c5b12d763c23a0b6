"""The arm and its environment: Pinocchio forward dynamics (ABA) at fixed sub-steps.

Plant state: q [rad], dq [rad/s], t [s]. Per sub-step, the joint torques are the drives'
torques, joint friction (viscous + Coulomb) and J' F_env for the force F_env that the
environment applies at the end-point: a spring-damper wall, scripted external force pulses.
A rigid body of mass Me held at the end-point is part of the multibody model (a point mass at
the tip), so its inertia and weight act through ABA exactly.

Integrators: ``semi_implicit_euler`` (default: dq += h ddq(q, dq); q += h dq — one ABA a
sub-step, symplectic for a constant mass matrix, a bounded energy error in practice) and
``rk4`` (classical Runge-Kutta, four ABA a sub-step, for reference runs). The tests state the
energy drift of each over 10 s.

The F/T sensor sits between the arm and the world: :attr:`Plant.last_contact_force` is the
force [N] on the end-point from everything outside the arm — wall, pulses and the held body's
reaction −Me (a_tip − g) — in world axes.
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Sequence

import numpy as np
import pinocchio as pin

from control.model import RobotModel

INTEGRATORS = ("semi_implicit_euler", "rk4")


@dataclass(frozen=True)
class WallSpec:
    """A plane x = x_m; the end-point is in contact where x > x_m.

    The wall pushes back along −x with stiffness [N/m] times penetration plus damping [N s/m]
    times penetration rate, and never pulls. ``x_m = None`` means free space.
    """

    x_m: float | None = None
    stiffness_n_m: float = 5000.0
    damping_n_s_m: float = 20.0


@dataclass(frozen=True)
class FrictionSpec:
    """Joint friction τ_f = −b ω − c tanh(ω / ω_s): viscous b [N m s/rad], Coulomb c [N m],
    smoothed over ω_s [rad/s] (a stiff sign function that the fixed step can integrate)."""

    viscous_nm_s_rad: float = 0.0
    coulomb_nm: float = 0.0
    smoothing_rad_s: float = 1e-2

    def torque(self, dq: np.ndarray) -> np.ndarray:
        out = -self.viscous_nm_s_rad * dq
        if self.coulomb_nm:
            out = out - self.coulomb_nm * np.tanh(dq / self.smoothing_rad_s)
        return out

    @property
    def active(self) -> bool:
        return bool(self.viscous_nm_s_rad or self.coulomb_nm)


@dataclass(frozen=True)
class ForcePulse:
    """An external force [N] (world x, y, z) on the end-point during [start_s, start_s + duration_s)."""

    start_s: float
    duration_s: float
    force_n: tuple[float, float, float]

    def active(self, t: float) -> bool:
        return self.start_s <= t < self.start_s + self.duration_s


def with_payload(model: RobotModel, mass_kg: float) -> RobotModel:
    """A copy of ``model`` holding a point mass ``mass_kg`` at its end-point frame."""
    pm = pin.Model(model.pin_model)
    frame = pm.frames[model.tip_id]
    parent = frame.parentJoint if hasattr(frame, "parentJoint") else frame.parent
    tiny = 1e-9 * mass_kg * np.eye(3)
    pm.appendBodyToJoint(parent, pin.Inertia(mass_kg, frame.placement.translation.copy(), tiny),
                         pin.SE3.Identity())
    return RobotModel(pm, frame.name, model.task_space, name=f"{model.name}+payload")


class Plant:
    """An arm integrated at ``substeps`` steps per :meth:`step` (see the module doc)."""

    def __init__(self, model: RobotModel, q0, wall: WallSpec, substeps: int = 4,
                 friction: FrictionSpec | None = None, payload_kg: float = 0.0,
                 pulses: Sequence[ForcePulse] = (), integrator: str = "semi_implicit_euler"):
        if substeps < 1:
            raise ValueError(f"substeps must be >= 1, got {substeps}")
        if integrator not in INTEGRATORS:
            raise ValueError(f"integrator must be one of {INTEGRATORS}, got {integrator!r}")
        if payload_kg < 0 or not math.isfinite(payload_kg):
            raise ValueError(f"payload_kg must be a finite mass >= 0, got {payload_kg}")
        self.arm = model
        self.model = with_payload(model, payload_kg) if payload_kg > 0 else model
        self.q = np.array(q0, dtype=float)
        if self.q.shape != (model.nv,):
            raise ValueError(f"q0 must have {model.nv} joint angles, got {list(q0)}")
        self.dq = np.zeros(model.nv)
        self.t = 0.0
        self.wall = wall
        self.substeps = substeps
        self.friction = friction or FrictionSpec()
        self.payload_kg = float(payload_kg)
        self.pulses = tuple(pulses)
        self.integrator = integrator
        self.gravity = np.array(self.model.pin_model.gravity.linear)
        self.last_contact_force = np.zeros(3)
        self._planar_rows = model.task_dim  # rows of J that carry x, y (, φ)

    # --- environment -----------------------------------------------------------------------------
    def contact_force(self, x: np.ndarray, v: np.ndarray) -> np.ndarray:
        """World force [N] (fx, fy, fz) that the wall applies to the end-point."""
        w = self.wall
        if w.x_m is None:
            return np.zeros(3)
        pen = x[0] - w.x_m
        if pen <= 0.0:
            return np.zeros(3)
        push = w.stiffness_n_m * pen + w.damping_n_s_m * v[0]
        return np.array([-max(push, 0.0), 0.0, 0.0])

    def pulse_force(self, t: float) -> np.ndarray:
        f = np.zeros(3)
        for p in self.pulses:
            if p.active(t):
                f += p.force_n
        return f

    def _env_active(self, t: float) -> bool:
        return self.wall.x_m is not None or any(p.active(t) for p in self.pulses)

    def _env_force_possible(self, q: np.ndarray, t: float) -> bool:
        """Whether the environment can push at (q, t): a pulse is on, or the end-point is past
        the wall. False means the force is exactly zero (the wall never pulls), so the
        kinematics and J' F, which would add zeros, are skipped: a free arm near a wall costs
        one placement pass (~1 us) a sub-step instead of full kinematics (~9 us)."""
        if any(p.active(t) for p in self.pulses):
            return True
        x_m = self.wall.x_m
        if x_m is None:
            return False
        return self.model.tip_position(q)[0] - x_m > 0.0  # the pen > 0 of contact_force

    def _ddq(self, q: np.ndarray, dq: np.ndarray, tau: np.ndarray, t: float) -> np.ndarray:
        tau_total = tau
        if self.friction.active:
            tau_total = tau_total + self.friction.torque(dq)
        if self._env_force_possible(q, t):
            kin = self.model.kinematics(q, dq)
            f = self.contact_force(kin.x, kin.v) + self.pulse_force(t)
            tau_total = tau_total + kin.J[:2].T @ f[:2]
        return self.model.forward_dynamics(q, dq, tau_total)

    # --- integration -----------------------------------------------------------------------------
    def step(self, tau: np.ndarray, dt: float) -> None:
        """Advance by ``dt`` seconds under joint torques ``tau`` [N m] held constant."""
        h = dt / self.substeps
        q, dq, t = self.q, self.dq, self.t
        if self.integrator == "rk4":
            for _ in range(self.substeps):
                k1v = self._ddq(q, dq, tau, t)
                k1q = dq
                k2v = self._ddq(q + 0.5 * h * k1q, dq + 0.5 * h * k1v, tau, t + 0.5 * h)
                k2q = dq + 0.5 * h * k1v
                k3v = self._ddq(q + 0.5 * h * k2q, dq + 0.5 * h * k2v, tau, t + 0.5 * h)
                k3q = dq + 0.5 * h * k2v
                k4v = self._ddq(q + h * k3q, dq + h * k3v, tau, t + h)
                k4q = dq + h * k3v
                q = q + (h / 6.0) * (k1q + 2 * k2q + 2 * k3q + k4q)
                dq = dq + (h / 6.0) * (k1v + 2 * k2v + 2 * k3v + k4v)
                t += h
        else:
            for _ in range(self.substeps):
                dq = dq + h * self._ddq(q, dq, tau, t)
                q = q + h * dq
                t += h
        self.q, self.dq = q, dq
        self.t += dt
        self._sense(tau)

    def _sense(self, tau: np.ndarray) -> None:
        """The interface force at the end of the step, for the F/T sensor."""
        f = np.zeros(3)
        if self.payload_kg > 0 or self._env_force_possible(self.q, self.t):
            kin = self.model.kinematics(self.q, self.dq)
            f = self.contact_force(kin.x, kin.v) + self.pulse_force(self.t)
            if self.payload_kg > 0:
                ddq = self._ddq(self.q, self.dq, tau, self.t)
                a = np.zeros(3)
                a[:2] = kin.J[:2] @ ddq + kin.dJ_dq[:2]
                f = f - self.payload_kg * (a - self.gravity)
        self.last_contact_force = f

    def energy(self) -> float:
        """Kinetic + potential energy [J] of the arm (and payload) at the current state."""
        m, d = self.model.pin_model, self.model.pin_model.createData()
        return float(pin.computeKineticEnergy(m, d, self.q, self.dq)
                     + pin.computePotentialEnergy(m, d, self.q))
