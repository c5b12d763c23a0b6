"""Redundant planar arms: choosing the configuration at a fixed end-point by its mobility.

An N-link planar arm (N ≥ 3) reaching a point in the plane has N − 2 redundant degrees of freedom:
a self-motion manifold of configurations with the same end-point but different mobility
W(θ) = J I⁻¹ J' (Hogan 1985, Part II, Appendix II). :func:`best_configuration` searches that
manifold for the configuration whose W best satisfies an objective, e.g. the largest mobility
normal to a constraint surface (:func:`mobility_along`) or the closest to a wanted W
(:func:`match_mobility`).

The manifold is parameterised exactly: the first N − 2 relative joint angles are free; the last
two links then reach the end-point by two-link inverse kinematics (elbow sign ±1). The search is a
deterministic grid over the free angles followed by a shrinking coordinate search, on both elbow
branches; grid and refinement are bounded, so the cost is known in advance.
"""
from __future__ import annotations

import itertools
import math
from typing import Callable, NamedTuple, Sequence

import numpy as np

from control.mobility import endpoint_mobility
from control.model import RobotModel, TaskSpace

Objective = Callable[[np.ndarray], float]


class RedundantChoice(NamedTuple):
    """q: (N,) relative joint angles [rad]; W: (2, 2) mobility there; cost: objective value;
    elbow: +1 or −1, the branch of the last two links."""

    q: np.ndarray
    W: np.ndarray
    cost: float
    elbow: int


def planar_link_lengths(model: RobotModel) -> tuple[float, ...]:
    """Link lengths of a planar revolute-z chain with an (x, y) task, as built by planar_chain."""
    pm = model.pin_model
    if model.task_space is not TaskSpace.XY:
        raise ValueError(f"a planar (x, y) task space is needed, got {model.task_space.value!r}")
    offsets = []
    for jid in range(1, pm.njoints):
        if pm.joints[jid].shortname() != "JointModelRZ" or pm.parents[jid] != jid - 1:
            raise ValueError("the model must be a serial chain of revolute-z joints (planar_chain)")
        offsets.append(pm.jointPlacements[jid])
    frame = pm.frames[model.tip_id]
    if frame.parentJoint != pm.njoints - 1:
        raise ValueError("the end-point must be on the last link")
    placements = offsets[1:] + [frame.placement]
    lengths = []
    for pl in placements:
        t = pl.translation
        if abs(t[1]) > 1e-12 or abs(t[2]) > 1e-12 or not np.allclose(pl.rotation, np.eye(3)):
            raise ValueError("each link must run along its joint's local x axis (planar_chain)")
        lengths.append(float(t[0]))
    if np.linalg.norm(offsets[0].translation[:2]) > 1e-12:
        raise ValueError("the first joint must be at the origin")
    return tuple(lengths)


def two_link_ik(l1: float, l2: float, x: float, y: float, elbow: int = 1) -> np.ndarray | None:
    """Relative angles (q1 from +x, q2 from link 1) of a two-link arm reaching (x, y), or None.

    elbow: sign of q2 (+1: counter-clockwise elbow). Points at the workspace boundary are accepted
    within rounding.
    """
    r2 = x * x + y * y
    c2 = (r2 - l1 * l1 - l2 * l2) / (2.0 * l1 * l2)
    if c2 > 1.0 + 1e-12 or c2 < -1.0 - 1e-12:
        return None
    c2 = min(1.0, max(-1.0, c2))
    q2 = math.copysign(math.acos(c2), elbow if elbow != 0 else 1)
    q1 = math.atan2(y, x) - math.atan2(l2 * math.sin(q2), l1 + l2 * math.cos(q2))
    return np.array([q1, q2])


def self_motion_configuration(
    lengths: Sequence[float], endpoint: Sequence[float], free: Sequence[float], elbow: int
) -> np.ndarray | None:
    """The configuration with the first N − 2 relative angles ``free`` reaching ``endpoint``."""
    n = len(lengths)
    if len(free) != n - 2:
        raise ValueError(f"{n} links need {n - 2} free angles, got {len(free)}")
    x, y, phi = 0.0, 0.0, 0.0
    for length, angle in zip(lengths[: n - 2], free):
        phi += angle
        x += length * math.cos(phi)
        y += length * math.sin(phi)
    last = two_link_ik(lengths[-2], lengths[-1], endpoint[0] - x, endpoint[1] - y, elbow)
    if last is None:
        return None
    return np.concatenate((np.asarray(free, dtype=float), [last[0] - phi, last[1]]))


def mobility_along(u: Sequence[float], maximise: bool = True) -> Objective:
    """Objective: largest (or smallest) mobility u'Wu along the unit direction u."""
    u = np.asarray(u, dtype=float)
    n = float(np.linalg.norm(u))
    if u.shape != (2,) or not math.isfinite(n) or n == 0.0:
        raise ValueError(f"u must be a non-zero planar direction (2 values), got {u.tolist()}")
    u = u / n
    sign = -1.0 if maximise else 1.0
    return lambda W: sign * float(u @ W @ u)


def match_mobility(W_target: np.ndarray) -> Objective:
    """Objective: relative Frobenius distance ‖W − W*‖ / ‖W*‖ to a wanted mobility W*."""
    Wt = np.asarray(W_target, dtype=float)
    scale = float(np.linalg.norm(Wt))
    if Wt.shape != (2, 2) or not math.isfinite(scale) or scale == 0.0:
        raise ValueError(f"the wanted mobility must be a non-zero finite 2x2 matrix, got {Wt.tolist()}")
    return lambda W: float(np.linalg.norm(W - Wt)) / scale


def best_configuration(
    model: RobotModel,
    endpoint: Sequence[float],
    objective: Objective,
    samples: int = 181,
    tolerance: float = 1e-7,
    max_evaluations: int = 20000,
) -> RedundantChoice:
    """The configuration reaching ``endpoint`` that minimises ``objective(W)``.

    samples: grid points over [−π, π) for each free angle (fewer per angle beyond one free angle,
    so that the grid stays within ``max_evaluations``); tolerance: final step of the refinement
    [rad]. Raises ValueError if the end-point is out of reach on the whole grid.
    """
    lengths = planar_link_lengths(model)
    n = len(lengths)
    if n < 2:
        raise ValueError("a planar arm needs at least two links")
    target = np.asarray(endpoint, dtype=float)
    if target.shape != (2,) or not np.all(np.isfinite(target)):
        raise ValueError(f"endpoint must be a finite (x, y), got {target.tolist()}")
    free_dim = n - 2
    per_dim = samples if free_dim <= 1 else max(5, int((max_evaluations / 4) ** (1.0 / free_dim)))
    grid = np.linspace(-math.pi, math.pi, per_dim, endpoint=False)

    def cost(free, elbow):
        q = self_motion_configuration(lengths, target, free, elbow)
        if q is None:
            return math.inf, None
        return float(objective(endpoint_mobility(model, q))), q

    best = (math.inf, None, None, 1)  # cost, free, q, elbow
    for elbow in (1, -1):
        for free in itertools.product(grid, repeat=free_dim):
            c, q = cost(free, elbow)
            if c < best[0]:
                best = (c, np.array(free, dtype=float), q, elbow)
    if best[2] is None:
        raise ValueError(f"end-point {target.tolist()} is out of reach of links {list(lengths)}")
    c_best, free, q_best, elbow = best
    step = 2.0 * math.pi / per_dim
    evaluations = 0
    while free_dim and step > tolerance and evaluations < max_evaluations:
        improved = False
        for i in range(free_dim):
            for sgn in (1.0, -1.0):
                trial = free.copy()
                trial[i] += sgn * step
                c, q = cost(trial, elbow)
                evaluations += 1
                if c < c_best:
                    c_best, free, q_best, improved = c, trial, q, True
        if not improved:
            step *= 0.5
    q_best = np.arctan2(np.sin(q_best), np.cos(q_best))  # angles in (−π, π]
    return RedundantChoice(q_best, endpoint_mobility(model, q_best), c_best, elbow)
