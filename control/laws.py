"""Hogan's stiffness and damping law (1985, Part II, eq. 4 and 7).

T_act = J'(θ) ( K[X0 − L(θ)] + B[V0 − J(θ) ω] ) + S(θ) + V(ω)

Only forward kinematics and the Jacobian transpose are needed: no inverse kinematics and no
inverse Jacobian, so the law works unchanged on redundant arms and through singularities.
K[·] and B[·] are matrices or nonlinear callables (see :mod:`control.relations`); S(θ) is gravity
compensation and V(ω) an optional friction-compensation callable.
"""
from __future__ import annotations

import enum
import math
from typing import Callable, NamedTuple, Optional

import numpy as np

from control.errors import finite_or_raise
from control.model import RobotModel
from control.relations import Relation, apply_relation


class Law(enum.IntEnum):
    """Which law computes the torques: the cycle record keeps the number, JSON (setpoints,
    status, config) the lower-case name."""

    STIFFNESS = 0  # Jacobian-transpose stiffness and damping (eq. 4, 7), this module
    INERTIA = 1  # inertia shaping with force feedback (eq. 15), control.inertia_shaping

    @property
    def label(self) -> str:
        """The name JSON and the config use: "stiffness", "inertia"."""
        return self.name.lower()

    @classmethod
    def labels(cls) -> tuple[str, ...]:
        return tuple(law.label for law in cls)

    @classmethod
    def of(cls, label: str) -> "Law":
        """The law named ``label``; ValueError naming the allowed names otherwise."""
        for law in cls:
            if law.label == label:
                return law
        raise ValueError(f"{label!r}: allowed are {list(cls.labels())}")


class Setpoint(NamedTuple):
    """The commanded end-point impedance.

    x0: (m,) virtual position [m, rad]; v0: (m,) virtual velocity [m/s, rad/s];
    K: (m, m) stiffness [N/m] or a callable K[e]; B: (m, m) damping [N s/m] or a callable B[ė];
    M: (m, m) apparent inertia [kg, kg m²], used by the inertia-shaping law only
    (diag(m, m, m, I, I, I) in 6-D, eq. 8, or its planar reduction).
    """

    x0: np.ndarray
    v0: np.ndarray
    K: Relation
    B: Relation
    M: Optional[np.ndarray] = None


class StiffnessTerms(NamedTuple):
    """Every term of the law, for logging. Task-space vectors (m,), joint vectors (n,)."""

    x: np.ndarray  # L(θ)
    v: np.ndarray  # J ω
    f_elastic: np.ndarray  # K[X0 − X] [N]
    f_viscous: np.ndarray  # B[V0 − V] [N]
    tau_impedance: np.ndarray  # J' (f_elastic + f_viscous) [N m]
    tau_gravity: np.ndarray  # S(θ) [N m], zeros when compensation is off
    tau: np.ndarray  # total actuator torque T_act [N m]
    tau_friction: Optional[np.ndarray] = None  # V(ω) [N m], zeros when compensation is off
    J: Optional[np.ndarray] = None  # J(θ) (m, n) the law used, for terms that need it too (posture)


FrictionModel = Callable[[np.ndarray], np.ndarray]
_new_tuple = tuple.__new__  # a named tuple made as a tuple is (its own __new__ is Python code)
_ZEROS: dict[int, np.ndarray] = {}


def _zeros(n: int) -> np.ndarray:
    """A read-only (n,) array of zeros, one per n, shared by every call: tau_friction without a
    friction model (~1.9k instructions a cycle less than np.zeros)."""
    z = _ZEROS.get(n)
    if z is None:
        z = _ZEROS[n] = np.zeros(n)
        z.setflags(write=False)
    return z


def stiffness_damping(
    model: RobotModel,
    q: np.ndarray,
    dq: np.ndarray,
    sp: Setpoint,
    gravity_compensation: bool = True,
    friction: FrictionModel | None = None,
    out: StiffnessTerms | None = None,
) -> StiffnessTerms:
    """Joint torques that make the end-point behave like spring K and damper B about X0, V0.

    friction: V(ω) → (n,) joint friction torques to compensate, or None. Raises
    :class:`control.errors.NonFiniteTorque` rather than return a NaN.

    out: optional arrays to compute into, a StiffnessTerms whose first seven fields (x, v,
    f_elastic, f_viscous, tau_impedance, tau_gravity, tau) are float64 C-contiguous arrays of
    their shapes (the rest is ignored): every term is then written there (the same bits as
    without), and the terms returned are those arrays, overwritten by the next call with the
    same ``out`` (the loop passes views into its cycle record, so the record needs no packing).
    After an exception their contents are undefined.
    """
    if out is None:
        m, n = model.task_dim, model.nv
        out = StiffnessTerms(np.empty(m), np.empty(m), np.empty(m), np.empty(m), np.empty(n), np.empty(n),
                             np.empty(n))
    x, v, f_el, f_vi, tau_imp, tau_g, tau = out[:7]
    kin = model.kinematics(q, dq, drift=False, out=(x, v))  # the law needs no J̇ω
    K, B = sp.K, sp.B
    e = model.task_error(sp.x0, x, kin.R)
    if type(K) is np.ndarray:  # (apply_relation, inline)
        K.dot(e, out=f_el)
    else:
        f_el[...] = apply_relation(K, e)
    de = sp.v0 - v
    if type(B) is np.ndarray:
        B.dot(de, out=f_vi)
    else:
        f_vi[...] = apply_relation(B, de)
    kin.J.T.dot(f_el + f_vi, out=tau_imp)  # ndarray.dot: the same bits as @, half the call overhead
    if gravity_compensation:
        model.gravity(q, out=tau_g)
    else:
        tau_g.fill(0.0)
    np.add(tau_imp, tau_g, out=tau)
    if friction is None:
        tau_f = _zeros(model.nv)
    else:
        tau_f = np.asarray(friction(dq), dtype=float)
        np.add(tau, tau_f, out=tau)
    # A finite sum means every τ is finite (finite_or_raise's own first test, without its call):
    # the sum of the list, ~2.5k instructions less than math.isfinite(tau.dot(tau)) for 7 joints.
    if not math.isfinite(sum(tau.tolist())):
        finite_or_raise(tau, q, dq, "stiffness_damping")
    return _new_tuple(StiffnessTerms, (x, v, f_el, f_vi, tau_imp, tau_g, tau, tau_f, kin.J))
