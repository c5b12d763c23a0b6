"""End-point mobility (Hogan 1985, Part II, Appendix II, eq. 16–21).

Joint mobility Y(θ) = I(θ)⁻¹; end-point mobility W(θ) = J Y J' (m, m), defined for any J,
square or not, even where the end-point inertia W⁻¹ is not. At rest, dV/dt = W F. The apparent
mass along a unit direction u is 1 / (u' W u). The ellipsoid of gyration {x : x' W x = 1} has its
axes along W's eigenvectors, of lengths 1/√eigenvalue [√kg]: its radius along u is √(apparent
mass along u), so it is long where the arm feels heavy and short where it is easy to accelerate.
"""
from __future__ import annotations

import math
from typing import NamedTuple

import numpy as np

from control.model import RobotModel


class Mobility(NamedTuple):
    """W (m, m) symmetric PSD [1/kg]; eigenvalues (m,) ascending; eigenvectors (m, m), columns;
    axis_mass (m,) apparent mass along each eigenvector [kg] (inf for a zero eigenvalue);
    gyration_radii (m,) semi-axes of the ellipsoid of gyration [√kg] (inf likewise)."""

    W: np.ndarray
    eigenvalues: np.ndarray
    eigenvectors: np.ndarray
    axis_mass: np.ndarray
    gyration_radii: np.ndarray


def endpoint_mobility(model: RobotModel, q: np.ndarray) -> np.ndarray:
    """W(θ) = J I⁻¹ J', symmetric (m, m) [1/kg]."""
    q = np.asarray(q, dtype=float)
    J = model.kinematics(q, np.zeros(model.nv)).J
    W = J @ np.linalg.solve(model.mass_matrix(q), J.T)
    return 0.5 * (W + W.T)


def _inverse_or_inf(values: np.ndarray, scale: float) -> np.ndarray:
    """1/values, with values negligible against ``scale`` (rounding of a singular W) → inf."""
    out = np.full(values.shape, np.inf)
    ok = values > 1e-12 * scale
    out[ok] = 1.0 / values[ok]
    return out


def analyse_mobility(W: np.ndarray) -> Mobility:
    """Eigen-decomposition, apparent masses along the axes and the ellipsoid of gyration of W."""
    W = np.asarray(W, dtype=float)
    if W.ndim != 2 or W.shape[0] != W.shape[1] or not np.all(np.isfinite(W)):
        raise ValueError(f"W must be a finite square matrix, got {W.tolist()}")
    lam, vec = np.linalg.eigh(0.5 * (W + W.T))
    scale = max(float(np.max(np.abs(lam))), np.finfo(float).tiny)
    lam = np.where(lam < 1e-12 * scale, np.maximum(lam, 0.0), lam)  # −1e-17 rounding → 0
    axis_mass = _inverse_or_inf(lam, scale)
    return Mobility(W, lam, vec, axis_mass, np.sqrt(axis_mass))


def mobility(model: RobotModel, q: np.ndarray) -> Mobility:
    """:func:`analyse_mobility` of :func:`endpoint_mobility` at q."""
    return analyse_mobility(endpoint_mobility(model, q))


def effective_mass(W: np.ndarray, u: np.ndarray) -> float:
    """Apparent mass 1 / (u' W u) along direction u (normalised here) [kg]; inf if u' W u = 0."""
    u = np.asarray(u, dtype=float)
    n = float(np.linalg.norm(u))
    if u.shape != (np.shape(W)[0],) or not math.isfinite(n) or n == 0.0:
        raise ValueError(
            f"direction u must be a non-zero finite vector of length {np.shape(W)[0]}, got {u.tolist()}"
        )
    u = u / n
    w = float(u @ W @ u)
    scale = float(np.max(np.abs(W))) if np.size(W) else 0.0
    return math.inf if w <= 1e-12 * scale else 1.0 / w


def gyration_ellipse(W: np.ndarray, points: int = 121) -> np.ndarray:
    """(points, 2) boundary of the planar ellipse of gyration {x : x' W x = 1} [√kg].

    W must be 2×2. A zero eigenvalue (singular arm) has an unbounded axis: ValueError.
    """
    mob = analyse_mobility(W)
    if mob.W.shape != (2, 2):
        raise ValueError(f"the ellipse of gyration is drawn for planar (2x2) W, got {mob.W.shape}")
    if not np.all(np.isfinite(mob.gyration_radii)):
        raise ValueError("W is singular here: the ellipse of gyration is unbounded along an axis")
    t = np.linspace(0.0, 2.0 * math.pi, points)
    circle = np.stack((np.cos(t), np.sin(t)))
    return (mob.eigenvectors @ (mob.gyration_radii[:, None] * circle)).T
