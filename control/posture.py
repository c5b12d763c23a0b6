"""The null-space posture torque of a redundant arm: N' (k (q_d - q) - d ω), the joint torque a
posture adds without changing the end-point's impedance.

Two projectors. Given the joint inertia I(θ), the dynamically consistent one (Khatib 1987):
N' = 1 − J' J̄', J̄ = I⁻¹ J' (J I⁻¹ J')⁻¹, whose torque does not accelerate the end-point
(J I⁻¹ N' y = 0), which is what the loop uses. Without it, the static one: N' = 1 − J'(J J')⁻¹ J,
whose torque makes no end-point force at rest (J'⁺ N' = 0) but does accelerate the end-point
through the arm's inertia (on the planar 3-link, 32 m/s² for a posture gain of 50)."""
from __future__ import annotations

import math

import numpy as np

from control._linalg import quiet, solve


def posture_torque(J: np.ndarray, q: np.ndarray, dq: np.ndarray, posture: np.ndarray,
                   k: float, d: float, inertia: np.ndarray | None = None) -> np.ndarray:
    """N' (k (q_d − q) − d ω): joint torque in a null space of J', so a redundant arm can hold a
    posture while the end-point keeps its impedance. Zero for a square J (no null space).

    With ``inertia`` (I(θ), (n, n)): the dynamically consistent projector (module doc), formed
    as y − J' (J X + ε1)⁻¹ X' y with X = I⁻¹ J' (one solve with m right-hand sides, one m × m
    solve). Without: the static N = 1 − J⁺J, J⁺ = J'(J J')⁻¹, as below.

    Formed as y − J' (J J' + ε1)⁻¹ J y with y = k (q_d − q) − d ω (N' = 1 − J'(J J' + ε1)⁻¹ J,
    ε = 1e-9): one solve of a vector, no explicit inverse or n×n projector. Non-finite inputs
    give a non-finite torque (no exception): the safety stage latches it."""
    m, n = J.shape
    if n <= m:
        return np.zeros(n)
    y = posture - q
    y *= k
    y -= d * dq  # k (q_d − q) − d ω, the same bits as the expression (in place: ~6k instructions less)
    if inertia is not None:
        with quiet():  # non-finite inputs: NaN out, no warning (the safety stage latches it)
            X = solve(inertia, J.T)  # I⁻¹ J' (n, m)
            W = J.dot(X)  # J I⁻¹ J', the end-point mobility
            W += _eps_eye(m)
            return y - J.T.dot(solve(W, X.T.dot(y)[:, None])[:, 0])
    JJt = J.dot(J.T)
    JJt += _eps_eye(m)  # (JJt.flat[::m + 1] += ε: the same diagonal, ~9k instructions more)
    Jy = J.dot(y)
    # Finite inputs cannot make the solve warn: no errstate (~9k instructions) unless one is not,
    # whose NaN the safety stage then latches. A non-finite entry of J or y makes one of J y
    # (NaN · 0 and inf · 0 are NaN): a finite sum of J y says both are finite. (A J J' that
    # overflows from finite J, an entry past ~1e154, would warn once from the solve, NaN as ever.)
    if math.isfinite(sum(Jy.tolist())):
        return y - J.T.dot(solve(JJt, Jy[:, None])[:, 0])
    with quiet():
        return y - J.T.dot(solve(JJt, Jy[:, None])[:, 0])


_EPS_EYE: dict[int, np.ndarray] = {}


def _eps_eye(m: int) -> np.ndarray:
    """1e-9 I (m × m), read-only, one per m: posture_torque's regularisation of J J'."""
    e = _EPS_EYE.get(m)
    if e is None:
        e = _EPS_EYE[m] = np.eye(m) * 1e-9
        e.setflags(write=False)
    return e
