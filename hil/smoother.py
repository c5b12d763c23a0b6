"""The active setpoint's motion toward the target: rate-limited, no Zenoh, no clock.

The :class:`Smoother` moves the active setpoint toward the target along the straight segment
between them, at most ``max_x0_speed`` for X0 and ``max_*_rate`` per second for the largest
element change of K and B; a convex combination of PSD matrices stays PSD, so every
intermediate gain is valid. The targets it takes were validated by :mod:`hil.setpoint`.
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
        part), or its gains (with the ones it keeps) are more than the sampled loop renders."""
        if self.gain_check is not None and (req.K is not None or req.B is not None or req.M is not None
                                            or req.law is not None):
            why = self._gains_error(req)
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
        """The new gains, and the corners of the ramp to them from the active ones (K and B move
        at their own rates, so the path passes near (new K, active B) and (active K, new B); the
        stable region is convex, so its corners inside mean the whole ramp is)."""
        from hil.controller import gains_problem  # (hil.controller imports the config; not at load)

        t, a = self.target, self.active
        K = t.K if req.K is None else req.K
        B = t.B if req.B is None else req.B
        M = t.M if req.M is None else req.M
        law = self.law if req.law is None else req.law
        for k, b in ((K, B), (K, a.B), (a.K, B)):
            why = gains_problem(self.gain_check, law, k, b, M, "setpoint refused:")
            if why is not None:
                return why
        return None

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
