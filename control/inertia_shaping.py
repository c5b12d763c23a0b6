"""Hogan's inertia-shaping law with force feedback (1985, Part II, eq. 15 and Appendix I).

    T_act = I J⁻¹ M⁻¹ K[X0 − L(θ)] + S(θ)
          + I J⁻¹ M⁻¹ B[V0 − J ω]  + V(ω)
          + I J⁻¹ M⁻¹ F_int − J' F_int
          − I J⁻¹ G(θ, ω) + C(θ, ω),        G(θ, ω) = J̇ ω

Sign convention. F_int is the force the environment exerts ON the end-point, in task coordinates
(a wrist force/torque reading mapped to the task frame), and the arm is
I dω/dt + C + V + S = T_act + J' F_int. With this law the end-point obeys
M dV/dt = K[X0 − X] + B[V0 − V] + F_int (eq. 11, whose F_int is the force the arm exerts, the
negative of this one). Holding a rigid body Me on which an external force F_ext acts,
F_int = F_ext − Me dV/dt, hence (Me + M) dV/dt = K[X0 − X] + B[V0 − V] + F_ext (eq. 12–13).

Inverting J (:class:`InversePolicy`). With σ_min the smallest singular value of J (of its m rows)
and σ_th = ``sigma_threshold``, the law uses J⁺ = J'(J J' + λ² 1)⁻¹ with

- σ_min ≥ σ_th: λ = 0. Square J: J⁺ = J⁻¹, exactly eq. 15 (mode EXACT). Redundant J (n > m):
  the Moore–Penrose inverse (PSEUDOINVERSE); the end-point behaviour is the same, and joint
  motion in the null space of J, which eq. 15 leaves undetermined, is damped by
  τ_null = −k_null I (1 − J⁺J) ω.
- σ_min < σ_th: damped least squares (DAMPED), λ² = λ_max² (1 − σ_min²/σ_th²) (Nakamura &
  Hanafusa 1986; Chiaverini 1997). λ grows continuously from 0 at σ_th to λ_max at the singularity,
  so the torque stays continuous, and ‖J⁺‖ ≤ 1/(2λ) keeps it bounded: near a singularity the
  target inertia is rendered only approximately in the near-singular direction, never as a NaN.
  Fewer joints than task coordinates (n < m) means σ_min = 0: always DAMPED.
- or, with ``fallback=Fallback.STIFFNESS``, σ_min < σ_th switches to the stiffness law
  T = J'(K[·] + B[·]) + S + V, which needs no inverse (mode STIFFNESS). The switch is a step in
  torque at σ_th; F_int, G and C are not used while it lasts.

The function is pure and deterministic: the same inputs give bit-identical torques.
"""
from __future__ import annotations

import enum
import math
from dataclasses import dataclass
from typing import NamedTuple

import numpy as np

from control._linalg import quiet, smallest_eigenvalue_sym, solve
from control.errors import UnusableSetpoint, finite_or_raise
from control.laws import FrictionModel, Setpoint
from control.model import RobotModel
from control.relations import apply_relation


class Fallback(enum.Enum):
    """What the law does when σ_min(J) < σ_th."""

    DAMPED_LEAST_SQUARES = "dls"
    STIFFNESS = "stiffness"


class InverseMode(str, enum.Enum):
    """How J⁻¹ was formed on this call (logged with the terms)."""

    EXACT = "exact"
    PSEUDOINVERSE = "pseudoinverse"
    DAMPED = "damped"
    STIFFNESS = "stiffness"


@dataclass(frozen=True)
class InversePolicy:
    """sigma_threshold: σ_th in task units (m, or rad for angular rows); max_damping: λ_max at
    σ_min = 0, same units; null_damping: k_null [1/s], the decay rate of null-space joint motion."""

    fallback: Fallback = Fallback.DAMPED_LEAST_SQUARES
    sigma_threshold: float = 0.02
    max_damping: float = 0.05
    null_damping: float = 5.0

    def __post_init__(self):
        if not isinstance(self.fallback, Fallback):
            raise ValueError(
                f"fallback must be one of {[f.value for f in Fallback]}, got {self.fallback!r}"
            )
        for name in ("sigma_threshold", "max_damping"):
            v = getattr(self, name)
            if not (isinstance(v, (int, float)) and math.isfinite(v) and v > 0):
                raise ValueError(f"InversePolicy.{name} must be a positive finite number, got {v!r}")
        v = self.null_damping
        if not (isinstance(v, (int, float)) and math.isfinite(v) and v >= 0):
            raise ValueError(
                f"InversePolicy.null_damping must be a finite number >= 0 [1/s], got {v!r}"
            )

    def schedule(self, JJt: np.ndarray, n: int) -> tuple[float, float, InverseMode]:
        """(λ², σ_min, mode) from J J' (m, m) of a J with n columns (see module doc).

        A non-finite J J' gives σ_min = 0 and mode DAMPED (or STIFFNESS): the law's final
        finiteness check then reports the non-finite state. Call inside ``_linalg.quiet()``."""
        s2 = smallest_eigenvalue_sym(JJt)
        s2 = s2 if s2 > 0.0 else 0.0  # also maps NaN to 0
        thr = self.sigma_threshold
        if s2 >= thr * thr:
            mode = InverseMode.EXACT if n == JJt.shape[0] else InverseMode.PSEUDOINVERSE
            return 0.0, math.sqrt(s2), mode
        if self.fallback is Fallback.STIFFNESS:
            return 0.0, math.sqrt(s2), InverseMode.STIFFNESS
        lam = self.max_damping
        return lam * lam * (1.0 - s2 / (thr * thr)), math.sqrt(s2), InverseMode.DAMPED


DEFAULT_POLICY = InversePolicy()


class InertiaShapingTerms(NamedTuple):
    """Every term of eq. 15, for logging. Task-space (m,), joint-space (n,) [N, N m]."""

    x: np.ndarray  # L(θ)
    v: np.ndarray  # J ω
    drift: np.ndarray  # G = J̇ ω
    f_elastic: np.ndarray  # K[X0 − X]
    f_viscous: np.ndarray  # B[V0 − V]
    f_int: np.ndarray  # measured interface force (on the end-point)
    tau_elastic: np.ndarray  # I J⁻¹ M⁻¹ K[X0 − X]
    tau_viscous: np.ndarray  # I J⁻¹ M⁻¹ B[V0 − V]
    tau_force: np.ndarray  # I J⁻¹ M⁻¹ F_int − J' F_int
    tau_drift: np.ndarray  # −I J⁻¹ G
    tau_coriolis: np.ndarray  # C(θ, ω)
    tau_gravity: np.ndarray  # S(θ), zeros when compensation is off
    tau_friction: np.ndarray  # V(ω), zeros without a friction model
    tau_null: np.ndarray  # null-space damping, zeros for an exact square inverse
    tau: np.ndarray  # total T_act, the sum of the eight tau_* terms above
    mode: InverseMode
    damping: float  # λ² used in J⁺
    sigma_min: float  # smallest singular value of J
    J: np.ndarray | None = None  # J(θ) (m, n) the law used, for terms that need it too (posture)


def damped_inverse(J: np.ndarray, policy: InversePolicy = DEFAULT_POLICY):
    """(J⁺ (n, m), λ², σ_min, mode) for a finite J (m, n) under ``policy`` (see module doc).

    J⁺ is None in mode STIFFNESS. The law folds J⁺ into one solve; this is the same inverse,
    spelled out for analyses and tests.
    """
    m, n = J.shape
    JJt = J @ J.T
    with quiet():
        lam2, smin, mode = policy.schedule(JJt, n)
    if mode is InverseMode.STIFFNESS:
        return None, lam2, smin, mode
    JJt.flat[:: m + 1] += lam2
    return np.linalg.solve(JJt, J).T, lam2, smin, mode


def _check_inertia(M: np.ndarray) -> None:
    """Raise UnusableSetpoint when M is not a finite positive-definite matrix (error path only)."""
    M = np.asarray(M, dtype=float)
    ok = bool(np.isfinite(M).all()) and np.allclose(M, M.T)
    if ok:
        ok = float(np.linalg.eigvalsh(M)[0]) > 0.0
    if not ok:
        raise UnusableSetpoint(f"Setpoint.M must be a finite positive-definite matrix, got {M.tolist()}")


def inertia_shaping(
    model: RobotModel,
    q: np.ndarray,
    dq: np.ndarray,
    sp: Setpoint,
    f_int: np.ndarray | None = None,
    *,
    gravity_compensation: bool = True,
    friction: FrictionModel | None = None,
    policy: InversePolicy = DEFAULT_POLICY,
) -> InertiaShapingTerms:
    """Joint torques that give the end-point the apparent inertia ``sp.M`` with K and B (eq. 15).

    f_int: (m,) force on the end-point from the environment, or None for zero. Raises
    :class:`UnusableSetpoint` without a usable M, :class:`NonFiniteTorque` rather than return NaN.
    """
    M = sp.M
    dyn = model.dynamics_views(q, dq)
    kin = dyn.kin
    J = kin.J
    m_dim, nv = J.shape
    if getattr(M, "shape", None) != (m_dim, m_dim):
        raise UnusableSetpoint(
            f"inertia shaping needs Setpoint.M, a positive-definite {m_dim}x{m_dim} array for task "
            f"space {model.task_space.value!r}; got {None if M is None else np.shape(M)}"
        )
    K, B = sp.K, sp.B
    e = model.task_error(sp.x0, kin.x)
    f_el = apply_relation(K, e)
    de = sp.v0 - kin.v
    f_vi = apply_relation(B, de)
    F = np.zeros(m_dim) if f_int is None else np.asarray(f_int, dtype=float)
    zeros = np.zeros(nv)
    tau_g = dyn.gravity.copy() if gravity_compensation else zeros
    tau_fr = zeros if friction is None else np.asarray(friction(dq), dtype=float)
    Jt = J.T
    JJt = J.dot(Jt)  # ndarray.dot throughout: the same bits as @, half the call overhead
    with quiet():  # a singular M or a NaN state gives NaN below, reported by the final check
        lam2, smin, mode = policy.schedule(JJt, nv)
        if mode is InverseMode.STIFFNESS:  # near a singularity: the stiffness law, no inverse
            tau_el, tau_vi = Jt.dot(f_el), Jt.dot(f_vi)
            tau = tau_el + tau_vi + tau_g + tau_fr
            finite_or_raise(tau, q, dq, "inertia_shaping")
            return InertiaShapingTerms(
                kin.x, kin.v, kin.dJ_dq, f_el, f_vi, F, tau_el, tau_vi, zeros, zeros, zeros,
                tau_g, tau_fr, zeros, tau, mode, lam2, smin, J,
            )
        if lam2 > 0.0:
            JJt.flat[:: m_dim + 1] += lam2
        # I J⁺ M⁻¹ f = I J' (M (J J' + λ²1))⁻¹ f, and I J⁺ G = I J' (M (J J' + λ²1))⁻¹ (M G):
        # one LU solve for all five right-hand sides instead of forming J⁺ and M⁻¹ separately.
        # J J' + λ²1 is well conditioned by construction: only a singular M can fail here.
        X = solve(M @ JJt, np.array((f_el, f_vi, F, M @ kin.dJ_dq, M @ kin.v)).T)
    T = dyn.mass.dot(Jt.dot(X))  # columns: I J⁺ M⁻¹ (Fk, Fb, Fint), I J⁺ G, I J⁺ V
    tau_el = T[:, 0]
    tau_vi = T[:, 1]
    tau_fi = T[:, 2] if f_int is None else T[:, 2] - Jt.dot(F)
    tau_dr = -T[:, 3]
    tau_c = dyn.nle - dyn.gravity
    if (nv > m_dim or lam2 > 0.0) and policy.null_damping > 0.0:
        tau_null = -policy.null_damping * (dyn.mass.dot(dq) - T[:, 4])  # −k I (1 − J⁺J) ω
    else:
        tau_null = zeros
    tau = tau_el + tau_vi + tau_fi + tau_dr + tau_c + tau_g
    if friction is not None:  # adding the zero terms would change nothing but the time
        tau = tau + tau_fr
    if tau_null is not zeros:
        tau = tau + tau_null
    if not math.isfinite(tau.dot(tau)):  # cheap screen; an overflow of |τ|² alone passes below
        _check_inertia(M)
        finite_or_raise(tau, q, dq, "inertia_shaping")
    return InertiaShapingTerms(
        kin.x, kin.v, kin.dJ_dq, f_el, f_vi, F, tau_el, tau_vi, tau_fi, tau_dr, tau_c,
        tau_g, tau_fr, tau_null, tau, mode, lam2, smin, J,
    )
