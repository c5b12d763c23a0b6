"""The pure per-cycle computation, shared by the loop and by ``hil replay --verify``.

Given the decoded inputs of a cycle and the active setpoint, it returns every term of the law and
the torque after the safety stage. Same code, same config, same inputs → the same bits.
"""
from __future__ import annotations

import math

from typing import NamedTuple

import numpy as np

from control.errors import ControlError
from control.inertia_shaping import inertia_shaping
from control.laws import Law, Setpoint, StiffnessTerms, stiffness_damping
from control.model import RobotModel, TaskSpace, planar_chain
from control.posture import posture_torque
from control.rendering import ForceLoopCheck, GainCheck, PostureCheck, mobility_bound, null_space_mobility_bound
from control.urdf import load_urdf, panda
from hil.errors import ConfigError
from hil.config import Config, parse_config
from hil.safety import Fault, Health, SafetyResult, SafetySpec, SafetyStage, StopCategory
from logs.schema import CycleBuffer


def build_model(cfg: Config) -> RobotModel:
    """The robot model the config names: planar rods, the shipped Panda, or a URDF by path."""
    r = cfg.robot
    space = TaskSpace(r.task_space)
    if r.model == "planar":
        return planar_chain(r.links_m, r.masses_kg, gravity=r.gravity_m_s2, task_space=space, name=r.name)
    if r.model == "panda":
        return panda(task_space=space, gravity=r.gravity_m_s2)
    model = load_urdf(r.urdf, r.tip_frame, space, r.gravity_m_s2, name=r.name)
    if model.nv != r.n_joints:
        raise ConfigError(f"[robot] urdf = {r.urdf!r} has {model.nv} joints; q_init_deg has {r.n_joints}")
    return model


def recorded_model(config_toml: str) -> RobotModel:
    """The robot model of a recorded config (a log's ``config`` metadata): what
    ``logs.identify.identify(..., arm_model=...)`` takes to know the arm's own inertia."""
    return build_model(parse_config(config_toml, "recorded config"))


# (robot, joint range) -> (the diagonal mobility bound, the null-space one or None): a few thousand solves each
_MOBILITY_BOUNDS: dict = {}


def gain_check(cfg: Config, model: RobotModel) -> GainCheck:
    """What the loop at the config's rate can render on this arm (control/rendering.py): the
    lightest apparent mass over the joint range, the config's gain margin; the inertia law's F/T
    loop, at the pose a check is made at (the config's start pose unless one is given); and, on a
    redundant arm, the posture gains on the lightest null-space inertia over the joint range."""
    s = cfg.safety
    key = (cfg.robot, s.joint_min_rad, s.joint_max_rad)
    bounds = _MOBILITY_BOUNDS.get(key)
    if bounds is None:
        lo, hi, start = np.array(s.joint_min_rad), np.array(s.joint_max_rad), (cfg.robot.q_init_rad,)
        D = mobility_bound(model, lo, hi, poses=start)[0]
        w = null_space_mobility_bound(model, lo, hi, poses=start)[0] if model.nv > model.task_dim else None
        bounds = _MOBILITY_BOUNDS[key] = (D, w)
    D, w = bounds
    force = force_loop_check(cfg, model)
    posture = None if w is None else PostureCheck(w, cfg.loop.rate_hz, margin=s.gain_margin)
    return GainCheck(D, cfg.loop.rate_hz, margin=s.gain_margin, force_loop=force, posture=posture)


def force_loop_check(cfg: Config, model: RobotModel) -> ForceLoopCheck:
    """The inertia law's F/T loop check of the config (its rate and margin; at the start pose
    unless a pose is given): a setpoint's, and the safety stage's re-check as the arm moves."""
    return ForceLoopCheck(model, np.array(cfg.robot.q_init_rad), cfg.loop.rate_hz, margin=cfg.safety.force_loop_margin)


def gains_problem(check: GainCheck, law: Law, K, B, M, what: str = "", q=None, force_loop: bool = True) -> str | None:
    """Why the loop cannot render K and B (under ``law``: on the arm's mass, or on M for the
    inertia law, whose M must also keep its F/T loop converging at the pose q: the check's own
    default pose when None; ``force_loop`` False leaves that to the caller), or None."""
    if law == Law.STIFFNESS:
        return check.problem(K, B, what)
    why = check.for_inertia(M).problem(K, B, what)
    if why is None and force_loop and check.force_loop is not None:
        why = check.force_loop.problem(M, q, what)
    return why


def check_config_gains(cfg: Config, check: GainCheck) -> None:
    """The config's initial gains through the same check as a setpoint's: ConfigError naming them."""
    c = cfg.controller
    what = ("[controller] damping_n_s_m / stiffness_n_m / inertia_kg:" if c.law == Law.INERTIA else
            "[controller] damping_n_s_m / stiffness_n_m:")
    why = gains_problem(check, c.law, np.array(c.stiffness_n_m), np.array(c.damping_n_s_m), np.array(c.inertia_kg),
                        what)
    if why:
        raise ConfigError(why)


def safety_spec(cfg: Config) -> SafetySpec:
    s = cfg.safety
    names = {f.name.lower(): f for f in Fault}
    return SafetySpec(
        torque_limit_nm=cfg.limits.torque_nm, torque_rate_nm_s=s.torque_rate_nm_s,
        joint_min_rad=s.joint_min_rad, joint_max_rad=s.joint_max_rad, stale_cycles=s.stale_cycles,
        ramp_time_s=s.ramp_time_s, hold_damping_nm_s=s.hold_damping_nm_s,
        brakes=s.brakes, joint_speed_max_rad_s=s.joint_speed_max_rad_s,
        oscillation_reversals=s.oscillation_reversals, oscillation_window_s=s.oscillation_window_s,
        oscillation_min_speed_rad_s=s.oscillation_min_speed_rad_s,
        recovery_margin_rad=math.radians(s.recovery_margin_deg),
        endpoint_speed_max_m_s=s.endpoint_speed_max_m_s, contact_force_max_n=s.contact_force_max_n,
        linear_dims=cfg.robot.position_dim,
        force_oscillation_reversals=s.force_oscillation_reversals,
        force_oscillation_window_s=s.force_oscillation_window_s,
        force_oscillation_min_step_n=s.force_oscillation_min_step_n, force_loop_recheck_hz=s.force_loop_recheck_hz,
        reactions={names[name]: StopCategory(cat) for name, cat in s.reactions},
    )


_new_tuple = tuple.__new__
_INERTIA = Law.INERTIA  # (a module global: no attribute look-up a cycle)


class LawTerms(NamedTuple):
    """The terms of either law in one shape, for the loop, the log and replay."""

    law: int  # a Law (the record keeps its number)
    x: np.ndarray  # L(θ) (m,)
    v: np.ndarray  # J ω (m,)
    f_elastic: np.ndarray  # K (X0 − X) (m,)
    f_viscous: np.ndarray  # B (V0 − V) (m,)
    tau_impedance: np.ndarray  # torque of spring and damper (n,)
    tau_force: np.ndarray  # F_int feedback torques, inertia shaping only (n,)
    tau_dynamics: np.ndarray  # −I J⁻¹ G + C + null space, inertia shaping only (n,)
    tau_gravity: np.ndarray  # S(θ) (n,)
    tau: np.ndarray  # T_act (n,)
    tau_posture: np.ndarray | None = None  # null-space posture torque (n,), zeros when off


def task_force(f_int: np.ndarray, task_dim: int) -> np.ndarray:
    """The F/T sample (fx, fy, fz, tx, ty, tz, world frame, on the end-point) in task coordinates."""
    if task_dim == 2:
        return f_int[:2].copy()
    if task_dim == 3:
        return np.array([f_int[0], f_int[1], f_int[5]])
    return f_int[:6].copy()


class CycleOutput(NamedTuple):
    terms: LawTerms
    safety: SafetyResult

    @property
    def tau_limited(self) -> np.ndarray:
        return self.safety.tau


class Controller:
    """The law, then the safety stage (stateful: latched faults, rate limit, ramps)."""

    def __init__(self, cfg: Config, model: RobotModel | None = None):
        self.cfg = cfg
        self.model = model if model is not None else build_model(cfg)
        self.safety = SafetyStage(safety_spec(cfg), 1.0 / cfg.loop.rate_hz)
        self.safety.set_force_loop(force_loop_check(cfg, self.model))
        self.gravity_compensation = cfg.controller.gravity_compensation
        self._nv = self.model.nv
        self._redundant = self.model.nv > self.model.task_dim  # a null space for the posture
        self._out: tuple | None = None  # (CycleBuffer, its StiffnessTerms views), see _into

    def apply_live_config(self, cfg: Config) -> None:
        """Take a reloaded config's limits, safety reactions and gravity compensation (the loop
        at a reload and replay at the recorded cycle: the same torques from the same cycle on).
        The safety stage keeps its state (latched faults, the last torque, a ramp)."""
        self.cfg = cfg
        self.safety.set_limits(safety_spec(cfg))
        self.safety.set_force_loop(force_loop_check(cfg, self.model))
        self.gravity_compensation = cfg.controller.gravity_compensation

    def law(self, q: np.ndarray, dq: np.ndarray, f_int: np.ndarray, sp: Setpoint,
            law: int = Law.STIFFNESS, wrench: np.ndarray | None = None,
            posture: tuple | None = None, out: CycleBuffer | None = None) -> LawTerms:
        """Every term of the chosen law, plus the null-space posture torque when ``posture`` is
        (q_d, k, d) with k or d > 0; NaN-filled terms when no finite torque results (the safety
        stage then latches NON_FINITE).

        out: the loop's cycle record (:class:`logs.schema.CycleBuffer` of this model's layout).
        The stiffness law then writes its terms straight into it (x, v, f_elastic, f_viscous,
        tau_impedance, tau_gravity, tau_cmd, zeros in tau_force and tau_dynamics, the posture
        torque or zeros in tau_posture: the same bits as without) and the terms returned are its
        views, overwritten by the next call: ``terms.tau is out.tau_cmd`` says the record holds
        them. Other laws, and a law that fails, return arrays of their own and leave ``out``'s
        terms undefined."""
        terms, J = self._law(q, dq, f_int, sp, law, wrench, out)
        if posture is None or (posture[1] == 0.0 and posture[2] == 0.0) or not self._redundant:
            if out is not None and not out.posture_zero and terms.tau is out.tau_cmd:
                out.tau_posture.fill(0.0)
                out.posture_zero = True
            return terms  # tau_posture: zeros
        if J is None:  # the law failed (NaN terms); the posture torque is still logged
            J = self.model.kinematics(q, dq).J
        # The law's own J(θ): one kinematics pass a cycle, shared by both terms; I(θ) for the
        # dynamically consistent projector (a posture must not accelerate the end-point).
        tp = posture_torque(J, q, dq, posture[0], posture[1], posture[2], self.model.mass_matrix(q))
        if out is not None and terms.tau is out.tau_cmd:
            np.add(terms.tau, tp, out=out.tau_cmd)  # the same bits as terms.tau + tp
            out.tau_posture[...] = tp
            out.posture_zero = False
            return terms._replace(tau_posture=out.tau_posture)
        return terms._replace(tau=terms.tau + tp, tau_posture=tp)

    def _into(self, out: CycleBuffer) -> StiffnessTerms:
        """The views of ``out`` the stiffness law writes into (built once per buffer)."""
        if self._out is None or self._out[0] is not out:
            self._out = (out, StiffnessTerms(out.x, out.v, out.f_elastic, out.f_viscous, out.tau_impedance,
                                             out.tau_gravity, out.tau_cmd))
        return self._out[1]

    def _law(self, q, dq, f_int, sp, law, wrench, out=None) -> tuple[LawTerms, np.ndarray | None]:
        """(terms with zero tau_posture, the J(θ) the law used or None when it failed)."""
        n = self._nv
        # any() of the list: ~2k instructions less than np.count_nonzero on (m,) (NaN counts as
        # non-zero in both)
        if wrench is not None and any(wrench.tolist()):
            # The feed-forward force joins the spring: K[e] + F_ff, inside either law, so with
            # inertia shaping it too goes through I J⁻¹ M⁻¹ (not a bare J' F_ff).
            K, f_ff = sp.K, wrench
            sp = sp._replace(K=lambda e: (K(e) if callable(K) else K @ e) + f_ff)
        try:
            if law == _INERTIA:
                t = inertia_shaping(self.model, q, dq, sp, task_force(f_int, self.model.task_dim),
                                    gravity_compensation=self.gravity_compensation)
                return LawTerms(law, t.x, t.v, t.f_elastic, t.f_viscous, t.tau_elastic + t.tau_viscous,
                                t.tau_force, t.tau_drift + t.tau_coriolis + t.tau_null, t.tau_gravity, t.tau,
                                np.zeros(n)), t.J
            if out is not None:  # tau_force, tau_dynamics: zeros in the record (nothing else writes them)
                t = stiffness_damping(self.model, q, dq, sp, self.gravity_compensation, out=self._into(out))
                # (made as a tuple is: LawTerms(...) runs the named tuple's Python __new__, ~1.5k
                # instructions more)
                return _new_tuple(LawTerms, (law, t.x, t.v, t.f_elastic, t.f_viscous, t.tau_impedance, out.tau_force,
                                             out.tau_dynamics, t.tau_gravity, t.tau, out.tau_posture)), t.J
            t = stiffness_damping(self.model, q, dq, sp, self.gravity_compensation)
            zero = np.zeros(n)
            return LawTerms(law, t.x, t.v, t.f_elastic, t.f_viscous, t.tau_impedance, zero, zero,
                            t.tau_gravity, t.tau, np.zeros(n)), t.J
        except ControlError:
            m = self.model.task_dim
            nan_m, nan_n = np.full(m, np.nan), np.full(n, np.nan)
            return LawTerms(law, nan_m, nan_m, nan_m, nan_m, nan_n, nan_n, nan_n, nan_n, nan_n,
                            np.zeros(n)), None

    def compute(self, q: np.ndarray, dq: np.ndarray, f_int: np.ndarray, sp: Setpoint,
                health: Health, law: int = Law.STIFFNESS, wrench: np.ndarray | None = None,
                posture: tuple | None = None) -> CycleOutput:
        terms = self.law(q, dq, f_int, sp, law, wrench, posture)
        return CycleOutput(terms, self.safety.step(terms.tau, q, dq, terms.tau_gravity, health, v_task=terms.v,
                                                   f_int=f_int, law=law, inertia=sp.M))
