"""The null-space posture torque of a redundant arm: N' (k (q_d - q) - d ω), the joint torque a
posture adds without changing the end-point's impedance (it lies in the null space of J')."""
from __future__ import annotations

import math

import numpy as np

from control._linalg import quiet, solve


def posture_torque(J: np.ndarray, q: np.ndarray, dq: np.ndarray, posture: np.ndarray,
                   k: float, d: float) -> np.ndarray:
    """N' (k (q_d − q) − d ω) with N = 1 − J⁺J, J⁺ = J'(J J')⁻¹: joint torque in the null space of
    J', which changes no end-point force at rest (J'⁺ N' = 0), so a redundant arm can hold a
    posture while the end-point keeps its impedance. Zero for a square J (no null space).

    Formed as y − J' (J J' + ε1)⁻¹ J y with y = k (q_d − q) − d ω (N' = 1 − J'(J J' + ε1)⁻¹ J,
    ε = 1e-9): one solve of a vector, no explicit inverse or n×n projector. Non-finite inputs
    give a non-finite torque (no exception): the safety stage latches it."""
    m, n = J.shape
    if n <= m:
        return np.zeros(n)
    y = posture - q
    y *= k
    y -= d * dq  # k (q_d − q) − d ω, the same bits as the expression (in place: ~6k instructions less)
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
