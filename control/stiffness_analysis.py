"""Stiffness through actuators (Hogan 1985, Part II, Appendix III).

For small displacements and without the gravity-load term, a joint stiffness K0 and an end-point
stiffness Kx are related by K0 = J' Kx J. For a two-link arm in relative joint angles (θ1 from +x,
θ2 from link 1):

- mono-articular actuators, stiffness Ks about the shoulder and Ke about the elbow, give
  K0 = [[Ks, 0], [0, Ke]];
- a bi-articular actuator spanning both joints with equal moment arms (its length changes with
  θ1 + θ2) adds Kt [[1, 1], [1, 1]].

Actuator stiffnesses cannot be negative, so only some Kx are reachable at a given θ: with
mono-articular actuators only, the off-diagonal of J' Kx J must vanish (a curve in the workspace
for isotropic Kx); with Kt added, the isotropic Kx = k 1 is reachable where
−min(l1/l2, l2/l1) ≤ cos θ2 ≤ 0. Where Kx is not reachable, the closest non-negative actuator
stiffnesses are reported (least squares on the entries of K0, i.e. in the Frobenius norm).
"""
from __future__ import annotations

import itertools
import math
from typing import NamedTuple, Sequence

import numpy as np

from control.model import RobotModel, planar_chain
from control.redundancy import planar_link_lengths, two_link_ik

_SQRT2 = math.sqrt(2.0)
# Rows: K0_11, √2 K0_12, K0_22 (so that the 2-norm is the Frobenius norm); columns: Ks, Ke, Kt.
_ACTUATOR_MAP = np.array([[1.0, 0.0, 1.0], [0.0, 0.0, _SQRT2], [0.0, 1.0, 1.0]])


class ActuatorStiffness(NamedTuple):
    """Non-negative actuator stiffnesses [N m/rad] closest to a wanted joint stiffness.

    reachable: the wanted K0 is met (relative residual ≤ rtol); residual: ‖K0_fit − K0‖_F / ‖K0‖_F;
    K0: (2, 2) the joint stiffness the actuators give; Kx: (2, 2) the end-point stiffness that
    gives, J'⁻¹ K0 J⁻¹ [N/m], or None at a singular J. Kt is 0 for mono-articular actuators only.
    """

    reachable: bool
    Ks: float
    Ke: float
    Kt: float
    residual: float
    K0: np.ndarray
    Kx: np.ndarray | None


class StiffnessAnalysis(NamedTuple):
    """q (2,) [rad]; endpoint (2,) [m]; J (2, 2); Kx, K0 (2, 2) wanted end-point and joint
    stiffness; monoarticular and biarticular: the actuator fits."""

    q: np.ndarray
    endpoint: np.ndarray
    J: np.ndarray
    Kx: np.ndarray
    K0: np.ndarray
    monoarticular: ActuatorStiffness
    biarticular: ActuatorStiffness


def joint_stiffness(J: np.ndarray, Kx: np.ndarray) -> np.ndarray:
    """K0 = J' Kx J (n, n) for J (m, n) and Kx (m, m)."""
    K0 = J.T @ Kx @ J
    return 0.5 * (K0 + K0.T)


def _symmetric_2x2(name: str, K) -> np.ndarray:
    K = np.asarray(K, dtype=float)
    if K.shape != (2, 2) or not np.all(np.isfinite(K)) or not np.allclose(K, K.T):
        raise ValueError(f"{name} must be a finite symmetric 2x2 matrix, got {K.tolist()}")
    return K


def _nnls_biarticular(y: np.ndarray) -> np.ndarray:
    """(Ks, Ke, Kt) ≥ 0 minimising ‖A p − y‖ for the 3×3 actuator map A (exact when feasible)."""
    a, b2, d = y
    b = b2 / _SQRT2
    exact = np.array([a - b, d - b, b])  # A is invertible: the unconstrained solution
    if np.all(exact >= 0.0):
        return exact
    best_res, best_p = math.inf, np.zeros(3)
    for k in (0, 1, 2):  # the optimum lies on a face: try every set of free variables
        for free in itertools.combinations((0, 1, 2), k):
            p = np.zeros(3)
            if free:
                p[list(free)] = np.linalg.lstsq(_ACTUATOR_MAP[:, free], y, rcond=None)[0]
            if np.any(p < 0.0):
                continue
            res = float(np.linalg.norm(_ACTUATOR_MAP @ p - y))
            if res < best_res:
                best_res, best_p = res, p
    return best_p


def fit_actuators(K0: np.ndarray, J: np.ndarray | None = None, biarticular: bool = True,
                  rtol: float = 1e-9) -> ActuatorStiffness:
    """Non-negative (Ks, Ke[, Kt]) whose K0 is closest to the wanted one (exact when reachable).

    Mono-articular only: Ks = max(K0_11, 0), Ke = max(K0_22, 0) (the two unknowns decouple).
    With Kt: exact if Kt = K0_12, Ks = K0_11 − Kt, Ke = K0_22 − Kt are all ≥ 0; otherwise a
    non-negative least-squares problem in 3 unknowns, solved exactly over its faces.
    """
    K0 = _symmetric_2x2("K0", K0)
    y = np.array([K0[0, 0], _SQRT2 * K0[0, 1], K0[1, 1]])
    scale = float(np.linalg.norm(y))
    if biarticular:
        p = _nnls_biarticular(y)
    else:
        p = np.array([max(y[0], 0.0), max(y[2], 0.0), 0.0])
    Ks, Ke, Kt = (float(v) for v in p)
    res = float(np.linalg.norm(_ACTUATOR_MAP @ p - y))
    rel = res / scale if scale > 0 else 0.0
    K0_fit = np.array([[Ks + Kt, Kt], [Kt, Ke + Kt]])
    Kx = None
    if J is not None and abs(float(np.linalg.det(J))) > 1e-12:
        Jinv = np.linalg.inv(J)
        Kx = Jinv.T @ K0_fit @ Jinv
        Kx = 0.5 * (Kx + Kx.T)
    return ActuatorStiffness(rel <= rtol, Ks, Ke, Kt, rel, K0_fit, Kx)


def _check_two_link(model: RobotModel) -> tuple[float, float]:
    lengths = planar_link_lengths(model)
    if len(lengths) != 2:
        raise ValueError(f"Appendix III is for a two-link arm; this one has {len(lengths)} links")
    return lengths


def analyse_stiffness(model: RobotModel, q: Sequence[float], Kx: np.ndarray | None = None,
                      rtol: float = 1e-9) -> StiffnessAnalysis:
    """K0 = J' Kx J at q and the actuator stiffnesses that give it (two-link planar arm).

    Kx: wanted end-point stiffness [N/m], default the identity (isotropic, 1 N/m)."""
    _check_two_link(model)
    q = np.asarray(q, dtype=float)
    if q.shape != (2,) or not np.all(np.isfinite(q)):
        raise ValueError(f"q must be two finite joint angles in rad, got {q.tolist()}")
    Kx = _symmetric_2x2("Kx", np.eye(2) if Kx is None else Kx)
    kin = model.kinematics(q, np.zeros(2))
    K0 = joint_stiffness(kin.J, Kx)
    mono = fit_actuators(K0, kin.J, biarticular=False, rtol=rtol)
    bi = fit_actuators(K0, kin.J, biarticular=True, rtol=rtol)
    return StiffnessAnalysis(q, kin.x, kin.J, Kx, K0, mono, bi)


class ReachabilityMap(NamedTuple):
    """Where in the workspace an end-point stiffness is reachable, on a grid.

    xs (nx,), ys (ny,) [m]; inside (ny, nx): the point is reachable by the arm; monoarticular,
    biarticular (ny, nx) bool: Kx reachable there; mono_residual, bi_residual (ny, nx): relative
    residual of the closest fit (NaN outside the workspace); elbow: the IK branch used (±1).
    """

    xs: np.ndarray
    ys: np.ndarray
    inside: np.ndarray
    monoarticular: np.ndarray
    biarticular: np.ndarray
    mono_residual: np.ndarray
    bi_residual: np.ndarray
    elbow: int


def reachability_map(lengths: Sequence[float], Kx: np.ndarray | None = None, elbow: int = 1,
                     resolution: int = 81, rtol: float = 1e-9) -> ReachabilityMap:
    """Reachability of Kx over a resolution×resolution grid covering the two-link workspace."""
    if len(lengths) != 2:
        raise ValueError(f"the reachability map is for a two-link arm, got {len(lengths)} links")
    if int(resolution) < 3:
        raise ValueError(f"resolution must be at least 3 grid points, got {resolution}")
    model = planar_chain(lengths)
    l1, l2 = _check_two_link(model)
    Kx = _symmetric_2x2("Kx", np.eye(2) if Kx is None else Kx)
    reach = l1 + l2
    xs = np.linspace(-reach, reach, int(resolution))
    ys = np.linspace(-reach, reach, int(resolution))
    shape = (ys.size, xs.size)
    inside = np.zeros(shape, dtype=bool)
    mono, bi = np.zeros(shape, dtype=bool), np.zeros(shape, dtype=bool)
    mono_res, bi_res = np.full(shape, np.nan), np.full(shape, np.nan)
    zero = np.zeros(2)
    for i, y in enumerate(ys):
        for j, x in enumerate(xs):
            q = two_link_ik(l1, l2, x, y, elbow)
            if q is None or math.hypot(x, y) < abs(l1 - l2) + 1e-9:
                continue
            J = model.kinematics(q, zero).J
            K0 = joint_stiffness(J, Kx)
            fm = fit_actuators(K0, None, biarticular=False, rtol=rtol)
            fb = fit_actuators(K0, None, biarticular=True, rtol=rtol)
            inside[i, j] = True
            mono[i, j], bi[i, j] = fm.reachable, fb.reachable
            mono_res[i, j], bi_res[i, j] = fm.residual, fb.residual
    return ReachabilityMap(xs, ys, inside, mono, bi, mono_res, bi_res, 1 if elbow >= 0 else -1)
