"""The active setpoint's motion toward the target: rate-limited, no Zenoh, no clock.

The :class:`Smoother` moves the active setpoint toward the target along the straight segment
between them, at most ``max_x0_speed`` for X0 and ``max_*_rate`` per second for the largest
element change of K and B; a convex combination of PSD matrices stays PSD, so every
intermediate gain is valid. The targets it takes were validated by :mod:`hil.setpoint`, and the
gains of the whole ramp to them by :meth:`Smoother.step_error` (docs/safety.md: the vertices of the
ramp, which bound it where the renderable region is convex).
"""
from __future__ import annotations

import math
from typing import TYPE_CHECKING

import numpy as np

from control.laws import Setpoint

if TYPE_CHECKING:
    from hil.config import ControllerConfig
    from hil.setpoint import SetpointRequest

def _frozen(a: np.ndarray) -> np.ndarray:
    """``a``, made read-only (a value that is replaced, never changed in place)."""
    a.flags.writeable = False
    return a


def _toward(active: np.ndarray, target: np.ndarray, max_step: float) -> np.ndarray:
    """Along the segment active → target, at most ``max_step`` in any element. Once there it
    returns ``target`` itself, so a settled gain costs one identity test a cycle (the arrays
    are never modified in place)."""
    if active is target:
        return target
    delta = target - active
    size = float(np.abs(delta).max()) if delta.size else 0.0
    if size <= max_step:
        return target
    return active + (max_step / size) * delta


def _toward_orientation(ra: np.ndarray, rt: np.ndarray, max_angle: float) -> np.ndarray:
    """Step from orientation ``ra`` toward ``rt`` by at most ``max_angle`` [rad] along the
    shortest way: φ on the circle (1 value), or the geodesic on SO(3) (rotation vectors, 3 values).
    Interpolating rotation vectors linearly would swing the wrong way round near |r| = π."""
    if ra.size == 1:
        d = math.remainder(float(rt[0] - ra[0]), 2 * math.pi)
        if abs(d) <= max_angle:
            return rt.copy()
        return np.array([ra[0] + math.copysign(max_angle, d)])
    import pinocchio as pin

    Ra = pin.exp3(ra)
    dr = pin.log3(pin.exp3(rt).dot(Ra.T))
    angle = float(np.linalg.norm(dr))
    if angle <= max_angle:
        return rt.copy()
    return pin.log3(pin.exp3(dr * (max_angle / angle)).dot(Ra))


RAMP_SAMPLES = 4  # pieces each straight part of a ramp the proof does not cover is checked in


def ramp_vertices(start: tuple, end: tuple, rates: tuple) -> list[tuple]:
    """The corners of the path :meth:`Smoother.step` takes from the gains ``start`` (K, B, M) to
    ``end``: each moves along its own segment at its own rate (``rates``, per second, of the
    largest element change), so the path is straight until the first of them arrives, then
    bends. Returns start, a point at each arrival, end (a gain whose rate is 0 never moves)."""
    durations = []
    for x0, x1, rate in zip(start, end, rates):
        size = float(np.abs(np.asarray(x1) - np.asarray(x0)).max()) if np.size(x1) else 0.0
        durations.append(0.0 if size == 0.0 else (size / rate if rate > 0 else math.inf))
    times = sorted({d for d in durations if 0.0 < d < math.inf})
    points = [tuple(np.asarray(x, dtype=float) for x in start)]
    for s in times[:-1]:
        points.append(tuple(x0 + (min(1.0, s / d) if d > 0 else 1.0) * (x1 - x0)
                            for x0, x1, d in zip(points[0], end, durations)))
    points.append(tuple(np.asarray(x, dtype=float) for x in end))
    return points


def _diagonal(x) -> bool:
    x = np.asarray(x)
    return not np.count_nonzero(x - np.diag(np.diag(x)))


def ramp_is_convex(start: tuple, end: tuple, inertia: bool = False) -> bool:
    """Whether the renderable region is convex along this ramp (docs/safety.md): diagonal K and
    B at both ends (then along it), and under the inertia law (K and B act on M) diagonal M too
    (each axis then a scalar loop of its own)."""
    return all(_diagonal(x) for x in (*start[:2], *end[:2])) and (
        not inertia or (_diagonal(start[2]) and _diagonal(end[2])))


def _lighter(M0: np.ndarray, M1: np.ndarray) -> np.ndarray:
    """Per axis the lighter of two diagonal inertias: the one whose K, B region is smallest."""
    return np.diag(np.minimum(np.diag(M0), np.diag(M1)))


def _inertias_along(M0: np.ndarray, M1: np.ndarray) -> list[np.ndarray]:
    """The M of the ramp M0 → M1 the F/T loop is checked at: both ends, and points between
    unless both are multiples of 1 (μ = Λ/m then moves monotonically from one end to the other)."""
    if np.array_equal(M0, M1):
        return [M1]
    scalar = all(_diagonal(M) and np.all(np.diag(M) == M[0, 0]) for M in (M0, M1))
    n = 1 if scalar else RAMP_SAMPLES
    return [M0 + (i / n) * (M1 - M0) for i in range(n + 1)]


def subdivide(points: list[tuple], n: int) -> list[tuple]:
    """``points`` with n − 1 evenly spaced points inserted on each straight piece between them."""
    out = [points[0]]
    for p, q in zip(points, points[1:]):
        out.extend(tuple(x + (i / n) * (y - x) for x, y in zip(p, q)) for i in range(1, n + 1))
    return out


class Smoother:
    """Rate-limited motion of the active setpoint toward the target."""

    def __init__(self, cfg: ControllerConfig, x_start: np.ndarray, gain_check=None):
        m = len(cfg.x0_m)
        K = np.array(cfg.stiffness_n_m, dtype=float)
        B = np.array(cfg.damping_n_s_m, dtype=float)
        M = np.array(cfg.inertia_kg, dtype=float)
        self.active = Setpoint(np.array(x_start, dtype=float), np.zeros(m), K, B, M)
        self.target = Setpoint(np.array(cfg.x0_m, dtype=float), np.zeros(m), K.copy(), B.copy(), M.copy())
        self.law = cfg.law  # switches at once; the torque-rate limit smooths the change
        self.wrench_target = np.zeros(m)
        self.wrench = np.zeros(m)  # active feed-forward force, rate-limited like the gains
        self.posture: np.ndarray | None = None  # null-space posture target (q_d)
        # k [N m/rad], d [N m s/rad]: read-only, replaced by a new array when a gain changes (like
        # every value here), so posture_args can hand out the same tuple while nothing changed
        self.posture_gains = _frozen(np.zeros(2))
        self._posture_args: tuple = (None, None)  # (the gains array it was made of, the tuple)
        self.cfg = cfg
        # control.rendering.GainCheck of the loop's rate and arm: what a setpoint's gains must pass
        self.gain_check = gain_check
        # The measured q of the latest cycle (posture_args takes it every cycle): the pose the
        # inertia law's F/T loop is checked at (None before the first: the check's own pose)
        self.q_now: np.ndarray | None = None

    def rebase(self, x_now: np.ndarray) -> None:
        """A bumpless enable: X0 (active and target) at the measured end-point, V0 = 0, the
        active K and B (and the feed-forward force) from zero, ramping to the target gains at
        their rates. The arm holds where it is until an operator sends a new X0."""
        a, t = self.active, self.target
        x = np.array(x_now, dtype=float)
        self.active = Setpoint(x, np.zeros_like(a.v0), np.zeros_like(a.K), np.zeros_like(a.B), a.M)
        self.target = Setpoint(x.copy(), np.zeros_like(t.v0), t.K, t.B, t.M)
        self.wrench = np.zeros_like(self.wrench)

    def step_error(self, req: SetpointRequest, max_step_m: float) -> str | None:
        """Why ``req`` cannot be taken, or None: it moves the target X0 too far at once (position
        part), or its gains (with the ones it keeps, along the whole ramp to them) or its posture
        gains are more than the sampled loop renders."""
        if self.gain_check is not None and (req.K is not None or req.B is not None or req.M is not None
                                            or req.law is not None):
            why = self._gains_error(req)
            if why is not None:
                return why
        if (self.gain_check is not None and self.gain_check.posture is not None
                and (req.posture_stiffness is not None or req.posture_damping is not None)):
            why = self.posture_error(req.posture_stiffness, req.posture_damping)
            if why is not None:
                return why
        if req.x0 is None:
            return None
        npos = 3 if len(req.x0) == 6 else 2
        # math.dist on lists: a fifth of np.linalg.norm's cost, on the loop thread per setpoint
        step = math.dist(req.x0[:npos].tolist(), self.target.x0[:npos].tolist())
        if step > max_step_m:
            return (f"x0 = {req.x0.tolist()}: a step of {step:.4g} m from the current target "
                    f"{self.target.x0.tolist()}; at most {max_step_m:g} m is allowed in one setpoint")
        return None

    def _gains_error(self, req: SetpointRequest) -> str | None:
        """The gains of every cycle of the ramp from the active ones to the new ones, under the law
        the setpoint leaves in force (docs/safety.md, "The ramp between the corners"). K and B
        move at their own rates, so their path bends where the first arrives: its vertices are
        checked, which bounds the whole path where the region is convex (diagonal K and B), on
        the lighter M of the ramp's two ends (per axis, for diagonal M: the region only grows with
        M). Elsewhere points along each piece are checked too, on the M of the same cycle. The
        inertia law's F/T loop is checked at the arm's pose for M at both ends, and between them
        unless M is a multiple of 1 at both (then the loop gain is monotone along the ramp)."""
        from control.laws import Law
        from hil.controller import gains_problem  # (hil.controller imports the config; not at load)

        t, a, c = self.target, self.active, self.cfg
        end = (t.K if req.K is None else req.K, t.B if req.B is None else req.B, t.M if req.M is None else req.M)
        law = self.law if req.law is None else req.law
        start = (a.K, a.B, a.M)
        check, what = self.gain_check, "setpoint refused:"
        points = ramp_vertices(start, end, (c.max_stiffness_rate_n_m_s, c.max_damping_rate_n_s_m_s,
                                            c.max_inertia_rate_kg_s))
        inertia = law == Law.INERTIA
        if inertia and check.force_loop is not None:
            for m in _inertias_along(start[2], end[2]):
                why = check.force_loop.problem(m, self.q_now, what)
                if why is not None:
                    return why
        if ramp_is_convex(start, end, inertia):
            light = _lighter(start[2], end[2]) if inertia else None
            kb = [(k, b, light) for k, b, _m in points]
        else:
            kb = subdivide(points, RAMP_SAMPLES)
        if not (np.any(a.K) or np.any(a.B)):
            kb = kb[1:]  # (no spring, no damper: nothing to render, e.g. right after an enable)
        for k, b, m in kb:
            why = gains_problem(check, law, k, b, m, what, self.q_now, force_loop=False)
            if why is not None:
                return why
        return None

    def posture_error(self, k: float | None = None, d: float | None = None, check=None,
                      what: str = "setpoint refused:") -> str | None:
        """Why the null-space posture gains (k, d) — None keeps the running one — are more than
        the loop renders in the null space (control.rendering.PostureCheck, of ``check`` or the
        smoother's own), or None. They take effect at once (no ramp), so the pair is all there is
        to check. With no gains given: the running ones, e.g. against a reloaded config's check."""
        check = self.gain_check if check is None else check
        posture = None if check is None else check.posture
        if posture is None:
            return None
        k0, d0 = self.posture_gains.tolist()
        return posture.problem(k0 if k is None else float(k), d0 if d is None else float(d), what)

    def hold(self) -> None:
        """Stop where the active X0 is now: target X0 = active X0, V0 = 0 (a stale stream)."""
        a, t = self.active, self.target
        self.target = Setpoint(a.x0.copy(), np.zeros_like(t.v0), t.K, t.B, t.M)

    def apply(self, req: SetpointRequest) -> None:
        t = self.target
        self.target = Setpoint(
            t.x0 if req.x0 is None else req.x0, t.v0 if req.v0 is None else req.v0,
            t.K if req.K is None else req.K, t.B if req.B is None else req.B,
            t.M if req.M is None else req.M,
        )
        if req.law is not None:
            self.law = req.law
        if req.wrench is not None:
            self.wrench_target = req.wrench
        if req.posture is not None:
            self.posture = req.posture
        if req.posture_stiffness is not None or req.posture_damping is not None:
            k, d = self.posture_gains.tolist()
            self.posture_gains = _frozen(np.array([
                k if req.posture_stiffness is None else req.posture_stiffness,
                d if req.posture_damping is None else req.posture_damping]))

    def posture_args(self, q_now: np.ndarray) -> tuple:
        """(q_d, k, d) for the law; without a posture target the current q is held softly. The
        same tuple while the target and the gains are the same objects (a new one when either
        is replaced): the loop's recorder tests it by identity, and it saves the gains'
        conversion to floats a cycle."""
        self.q_now = q_now
        if self.posture is None:
            self.posture = np.array(q_now, dtype=float)
        gains, args = self._posture_args
        if gains is not self.posture_gains or args[0] is not self.posture:
            gains = self.posture_gains
            args = (self.posture, *gains.tolist())
            self._posture_args = (gains, args)
        return args

    def step(self, dt_s: float) -> Setpoint:
        a, t, c = self.active, self.target, self.cfg
        if (a.x0 is t.x0 and a.v0 is t.v0 and a.K is t.K and a.B is t.B and a.M is t.M
                and self.wrench is self.wrench_target):
            return a  # settled: the steps below would rebuild this very setpoint
        m = len(t.x0)
        npos = 3 if m == 6 else 2
        dx = t.x0[:npos] - a.x0[:npos]
        dist = math.sqrt(float(dx.dot(dx)))
        max_dx = c.max_x0_speed_m_s * dt_s
        if dist == 0.0 and (m == npos or a.x0 is t.x0):
            x0 = t.x0
        else:
            x0 = t.x0.copy()
        if dist > max_dx:
            x0[:npos] = a.x0[:npos] + (max_dx / dist) * dx
        if m > npos and x0 is not t.x0:
            x0[npos:] = _toward_orientation(a.x0[npos:], t.x0[npos:], c.max_rotation_speed_rad_s * dt_s)
            if np.array_equal(x0, t.x0):
                x0 = t.x0
        self.active = Setpoint(
            x0, t.v0,
            _toward(a.K, t.K, c.max_stiffness_rate_n_m_s * dt_s),
            _toward(a.B, t.B, c.max_damping_rate_n_s_m_s * dt_s),
            _toward(a.M, t.M, c.max_inertia_rate_kg_s * dt_s),
        )
        self.wrench = _toward(self.wrench, self.wrench_target, c.max_wrench_rate_n_s * dt_s)
        return self.active
