"""Hogan's stiffness and damping law (1985, Part II, eq. 4 and 7).

T_act = J'(θ) ( K (X0 − L(θ)) + B (V0 − J(θ) ω) ) + S(θ)

Only forward kinematics and the Jacobian transpose are needed: no inverse kinematics and no
inverse Jacobian, so the law works unchanged on redundant arms.
"""
from __future__ import annotations

from typing import NamedTuple

import numpy as np

from control.model import RobotModel


class Setpoint(NamedTuple):
    """The commanded end-point impedance.

    x0: (m,) virtual position [m, rad]; v0: (m,) virtual velocity [m/s, rad/s];
    K: (m, m) stiffness [N/m]; B: (m, m) damping [N s/m].
    """

    x0: np.ndarray
    v0: np.ndarray
    K: np.ndarray
    B: np.ndarray


class StiffnessTerms(NamedTuple):
    """Every term of the law, for logging. Task-space vectors (m,), joint vectors (n,)."""

    x: np.ndarray  # L(θ)
    v: np.ndarray  # J ω
    f_elastic: np.ndarray  # K (X0 − X) [N]
    f_viscous: np.ndarray  # B (V0 − V) [N]
    tau_impedance: np.ndarray  # J' (f_elastic + f_viscous) [N m]
    tau_gravity: np.ndarray  # S(θ) [N m], zeros when compensation is off
    tau: np.ndarray  # total actuator torque T_act [N m]


def stiffness_damping(
    model: RobotModel,
    q: np.ndarray,
    dq: np.ndarray,
    sp: Setpoint,
    gravity_compensation: bool = True,
) -> StiffnessTerms:
    """Joint torques that make the end-point behave like spring K and damper B about X0, V0."""
    kin = model.kinematics(q, dq)
    f_el = sp.K @ (sp.x0 - kin.x)
    f_vi = sp.B @ (sp.v0 - kin.v)
    tau_imp = kin.J.T @ (f_el + f_vi)
    tau_g = model.gravity(q) if gravity_compensation else np.zeros(model.nv)
    return StiffnessTerms(kin.x, kin.v, f_el, f_vi, tau_imp, tau_g, tau_imp + tau_g)
