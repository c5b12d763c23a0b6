"""What a running loop may take (:data:`hil.config.LIVE_SECTIONS`): ``[controller]`` (the law and
its first setpoint), ``[limits]`` (what every setpoint must meet) and ``[safety]`` (the safety
stage, :mod:`hil.safety`), each a frozen dataclass with one reader, and ``[safety]``'s tables back.
"""
from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np

from control.laws import Law
from control.rendering import FORCE_LOOP_STEPS
from hil.config_fields import REQUIRED, Section, degrees_back
from hil.errors import ConfigError, SetpointError
from hil.safety import StopCategory
from hil.setpoint import parse_setpoint

if TYPE_CHECKING:
    from hil.config_arm import RobotConfig
    from hil.config_service import LoopConfig


@dataclass(frozen=True)
class ControllerConfig:
    law: Law
    gravity_compensation: bool
    x0_m: tuple[float, ...]
    stiffness_n_m: tuple[tuple[float, ...], ...]
    damping_n_s_m: tuple[tuple[float, ...], ...]
    max_x0_speed_m_s: float
    max_stiffness_rate_n_m_s: float
    max_damping_rate_n_s_m_s: float
    inertia_kg: tuple[tuple[float, ...], ...]
    max_inertia_rate_kg_s: float
    setpoint_timeout_s: float  # a moving stream (V0 != 0) silent this long → hold the pose
    max_rotation_speed_rad_s: float = 1.0  # smoothing of the orientation part of X0
    max_wrench_rate_n_s: float = 200.0  # smoothing of the feed-forward wrench


@dataclass(frozen=True)
class LimitsConfig:
    torque_nm: tuple[float, ...]
    stiffness_max_n_m: float
    damping_max_n_s_m: float
    inertia_min_kg: float
    inertia_max_kg: float
    wrench_max_n: float
    posture_gain_max: float
    max_x0_step_m: float
    workspace_min_m: tuple[float, ...]
    workspace_max_m: tuple[float, ...]


@dataclass(frozen=True)
class SafetyConfig:
    torque_rate_nm_s: tuple[float, ...]
    joint_min_rad: tuple[float, ...]
    joint_max_rad: tuple[float, ...]
    stale_cycles: int
    ramp_time_s: float
    hold_damping_nm_s: tuple[float, ...]
    reactions: tuple[tuple[str, StopCategory], ...]  # (fault name, its stop category)
    max_cycle_gap_ms: float = 20.0  # longer without a torque command latches schedule_slip
    # Beyond torque (docs/safety.md). Not given: no joint has a brake, and the limits below.
    brakes: tuple[bool, ...] = ()  # per joint: a holding brake (else a stop holds gravity)
    joint_speed_max_rad_s: tuple[float, ...] = ()
    endpoint_speed_max_m_s: float = 1.0
    contact_force_max_n: float = 100.0
    oscillation_reversals: int = 10  # velocity reversals in a window that latch oscillation; 0: off
    oscillation_window_s: float = 0.5
    oscillation_min_speed_rad_s: float = 0.05
    recovery_margin_deg: float = 1.0  # how much further out a joint recovering its range may go
    gain_margin: float = 2.0  # of the gains the sampled loop renders (control/rendering.py)
    force_loop_margin: float = 1.25  # of the inertia law's F/T loop gain (control/rendering.py)
    # F/T force changes reversing in a window that latch force_oscillation; 0: off (docs/safety.md)
    force_oscillation_reversals: int = 40
    force_oscillation_window_s: float = 0.5
    force_oscillation_min_step_n: float = 0.5  # smaller cycle-to-cycle changes are noise, not counted
    force_loop_recheck_hz: float = 4.0  # the inertia law's F/T loop re-checked at the measured pose; 0: off


_T, _R, _H = StopCategory.TORQUE_OFF, StopCategory.RAMP_DOWN, StopCategory.HOLD
REACTION_DEFAULTS = {"stale_state": _R, "stale_ft": _H, "non_finite": _T, "drive_fault": _T,
                     "joint_limit": _H, "bus_error": _R, "schedule_slip": _T, "joint_speed": _H, "oscillation": _H,
                     "endpoint_speed": _H, "contact_force": _H, "ft_overload": _H, "force_oscillation": _H,
                     "force_loop_gain": _H}


# --- the readers ------------------------------------------------------------------------------
def read_limits(s: Section, robot: RobotConfig) -> LimitsConfig:
    n, pd = robot.n_joints, robot.position_dim
    limits = LimitsConfig(
        torque_nm=s.vec("torque_nm", n=n, lo=0, lo_open=True),
        stiffness_max_n_m=s.num("stiffness_max_n_m", 5000.0, lo=0, lo_open=True),
        damping_max_n_s_m=s.num("damping_max_n_s_m", 500.0, lo=0, lo_open=True),
        inertia_min_kg=s.num("inertia_min_kg", 0.2, lo=0, lo_open=True),
        inertia_max_kg=s.num("inertia_max_kg", 50.0, lo=0, lo_open=True),
        wrench_max_n=s.num("wrench_max_n", 50.0, lo=0),
        posture_gain_max=s.num("posture_gain_max", 100.0, lo=0),
        max_x0_step_m=s.num("max_x0_step_m", 0.3, lo=0, lo_open=True),
        workspace_min_m=s.vec("workspace_min_m", [-2.0] * pd, n=pd),
        workspace_max_m=s.vec("workspace_max_m", [2.0] * pd, n=pd),
    )
    if any(lo >= hi for lo, hi in zip(limits.workspace_min_m, limits.workspace_max_m)):
        raise ConfigError(f"[limits] workspace_min_m = {list(limits.workspace_min_m)} must be below "
                          f"workspace_max_m = {list(limits.workspace_max_m)} on every axis")
    return limits


def read_controller(s: Section, robot: RobotConfig, limits: LimitsConfig) -> ControllerConfig:
    m = robot.task_dim
    controller = ControllerConfig(
        law=s.choice("law", Law.STIFFNESS, Law),
        gravity_compensation=s.flag("gravity_compensation", True),
        x0_m=s.vec("x0_m", n=m),
        stiffness_n_m=s.gain("stiffness_n_m", REQUIRED, m),
        damping_n_s_m=s.gain("damping_n_s_m", REQUIRED, m),
        max_x0_speed_m_s=s.num("max_x0_speed_m_s", 0.5, lo=0, lo_open=True),
        max_stiffness_rate_n_m_s=s.num("max_stiffness_rate_n_m_s", 2000.0, lo=0, lo_open=True),
        max_damping_rate_n_s_m_s=s.num("max_damping_rate_n_s_m_s", 200.0, lo=0, lo_open=True),
        inertia_kg=s.gain("inertia_kg", (2.0 * np.eye(m)).tolist(), m),
        max_inertia_rate_kg_s=s.num("max_inertia_rate_kg_s", 10.0, lo=0, lo_open=True),
        setpoint_timeout_s=s.num("setpoint_timeout_s", 0.2, lo=0.001, hi=60.0),
        max_rotation_speed_rad_s=s.num("max_rotation_speed_rad_s", 1.0, lo=0, lo_open=True),
        max_wrench_rate_n_s=s.num("max_wrench_rate_n_s", 200.0, lo=0, lo_open=True),
    )
    _initial_setpoint_within_limits(controller, limits, m, robot.n_joints)
    return controller


def _initial_setpoint_within_limits(controller: ControllerConfig, limits: LimitsConfig, task_dim: int,
                                    n_joints: int) -> None:
    """The configured X0, K, B and M are the loop's first setpoint, and a reload (SIGHUP) makes them
    live at once: they must meet the limits every setpoint message meets (the same validation,
    hil.setpoint.parse_setpoint), each refusal naming its [controller] key."""
    for key, name in (("x0", "x0_m"), ("K", "stiffness_n_m"), ("B", "damping_n_s_m"), ("M", "inertia_kg")):
        value = np.array(getattr(controller, name), dtype=float).tolist()
        try:
            parse_setpoint({key: value}, limits, task_dim, n_joints)
        except SetpointError as exc:
            raise ConfigError(f"[controller] {name}: {exc} (the first setpoint must meet the [limits] every "
                              "setpoint meets)") from None


def _reactions(s: Section) -> tuple[tuple[str, StopCategory], ...]:
    r = s.value("reactions", {})
    if not isinstance(r, dict):
        raise ConfigError(f"[safety.reactions]: must be a table of fault = category, got {r!r}")
    unknown = sorted(set(r) - set(REACTION_DEFAULTS))
    if unknown:
        raise ConfigError(f"[safety.reactions] unknown fault(s) {unknown}; allowed are {sorted(REACTION_DEFAULTS)}")
    reactions = []
    for name, default in REACTION_DEFAULTS.items():
        v = r.get(name, default)
        if v not in (0, 1, 2) or isinstance(v, bool):
            raise ConfigError(f"[safety.reactions] {name} = {v!r}: allowed stop categories are 0 (torque off), "
                              "1 (ramp down then disable), 2 (hold with damping)")
        reactions.append((name, StopCategory(int(v))))
    return tuple(reactions)


def read_safety(s: Section, robot: RobotConfig, loop: LoopConfig) -> SafetyConfig:
    n = robot.n_joints
    reactions = _reactions(s)
    safety = SafetyConfig(
        torque_rate_nm_s=s.vec("torque_rate_nm_s", [2000.0] * n, n=n, lo=0, lo_open=True),
        joint_min_rad=s.radians("joint_min_deg", [-180.0] * n, n=n),
        joint_max_rad=s.radians("joint_max_deg", [180.0] * n, n=n),
        stale_cycles=s.whole("stale_cycles", 3, lo=1, hi=1000),
        ramp_time_s=s.num("ramp_time_s", 0.2, lo=0, hi=10.0, lo_open=True),
        hold_damping_nm_s=s.vec("hold_damping_nm_s", [1.0] * n, n=n, lo=0),
        reactions=reactions,
        # (the drives' watchdog time, 20 ms by default here and in the sim; at least 2 periods)
        max_cycle_gap_ms=s.num("max_cycle_gap_ms", 20.0, lo=2e3 / loop.rate_hz, hi=10_000.0),
        brakes=s.flags("brakes", [False] * n, n=n),
        joint_speed_max_rad_s=s.vec("joint_speed_max_rad_s", [3.0] * n, n=n, lo=0, lo_open=True),
        endpoint_speed_max_m_s=s.num("endpoint_speed_max_m_s", 1.0, lo=0, hi=100.0, lo_open=True),
        contact_force_max_n=s.num("contact_force_max_n", 100.0, lo=0, hi=1e5, lo_open=True),
        oscillation_reversals=s.whole("oscillation_reversals", 10, lo=0, hi=10_000),
        oscillation_window_s=s.num("oscillation_window_s", 0.5, lo=0, hi=60.0, lo_open=True),
        oscillation_min_speed_rad_s=s.num("oscillation_min_speed_rad_s", 0.05, lo=0, hi=100.0),
        recovery_margin_deg=s.num("recovery_margin_deg", 1.0, lo=0, hi=90.0),
        gain_margin=s.num("gain_margin", 2.0, lo=1.0, hi=100.0),
        force_loop_margin=s.num("force_loop_margin", 1.25, lo=1.0, hi=100.0),
        force_oscillation_reversals=s.whole("force_oscillation_reversals", 40, lo=0, hi=100_000),
        force_oscillation_window_s=s.num("force_oscillation_window_s", 0.5, lo=0, hi=60.0, lo_open=True),
        force_oscillation_min_step_n=s.num("force_oscillation_min_step_n", 0.5, lo=0, hi=1000.0, lo_open=True),
        # (a re-check is spread over FORCE_LOOP_STEPS cycles, one part a cycle: at most every other
        # cycle carries one)
        force_loop_recheck_hz=s.num("force_loop_recheck_hz", min(4.0, loop.rate_hz / (2 * FORCE_LOOP_STEPS)), lo=0,
                                    hi=loop.rate_hz / (2 * FORCE_LOOP_STEPS)),
    )
    window = int(round(safety.force_oscillation_window_s * loop.rate_hz))
    if safety.force_oscillation_reversals > max(1, window):
        raise ConfigError(f"[safety] force_oscillation_reversals = {safety.force_oscillation_reversals}: more "
                          f"reversals than the {max(1, window)} cycles of force_oscillation_window_s = "
                          f"{safety.force_oscillation_window_s:g} s at [loop] rate_hz = {loop.rate_hz:g} (at most one "
                          "a cycle): it could never latch; allowed are 0 (off) to the window's cycles")
    if any(lo >= hi for lo, hi in zip(safety.joint_min_rad, safety.joint_max_rad)):
        raise ConfigError("[safety] joint_min_deg must be below joint_max_deg for every joint")
    if any(not lo <= q <= hi for lo, q, hi in zip(safety.joint_min_rad, robot.q_init_rad, safety.joint_max_rad)):
        raise ConfigError("[robot] q_init_deg must lie inside [safety] joint_min_deg .. joint_max_deg")
    return safety


# --- back to TOML ------------------------------------------------------------------------------
def safety_table(sf: SafetyConfig) -> dict:
    """``[safety]`` but its reactions, as the table that reads back to ``sf`` (joint limits in
    degrees)."""
    safety = {f.name: getattr(sf, f.name) for f in dataclasses.fields(sf)
              if f.name not in ("joint_min_rad", "joint_max_rad", "reactions")}
    return safety | {"joint_min_deg": tuple(map(degrees_back, sf.joint_min_rad)),
                     "joint_max_deg": tuple(map(degrees_back, sf.joint_max_rad))}


def reactions_table(sf: SafetyConfig) -> dict:
    """``[safety.reactions]``: each fault's stop category, as its number."""
    return {fault: int(category) for fault, category in sf.reactions}
