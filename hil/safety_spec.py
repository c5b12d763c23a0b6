"""What the safety stage (:mod:`hil.safety`) is given and gives back: its limits (``SafetySpec``),
the loop's observations of a cycle (``Health``), its verdict (``SafetyResult``) and the stop
categories of its faults (``StopCategory``). Every name here is importable from :mod:`hil.safety`
too, where the loop, replay and config import them from.

The fault bits themselves (``Fault``, ``LATCHING``) are defined with the cycle record in
:mod:`logs.schema`, which the log readers use without importing the service.
"""
from __future__ import annotations

import enum
import math
from dataclasses import dataclass
from typing import NamedTuple

import numpy as np

from logs.schema import LATCHING, Fault

FAULT_NAMES = {f: f.name.lower() for f in LATCHING}  # a latching fault's name in events and commands


class StopCategory(enum.IntEnum):
    TORQUE_OFF = 0
    RAMP_DOWN = 1
    HOLD = 2


class Health(NamedTuple):
    """What the loop observed this cycle (inputs of the stage), recorded for replay."""

    state_fresh: bool  # every joint state arrived and passed E2E
    ft_fresh: bool  # a complete, matched F/T sample arrived
    drive_fault: bool  # some drive reports FAULT
    bus_error: bool  # bus state degraded or a send failed
    schedule_slip: bool = False  # this cycle came after a gap longer than [safety] max_cycle_gap_ms
    ft_saturated: bool = False  # this cycle's F/T sample is at the end of its range (an overload)


@dataclass(frozen=True)
class SafetySpec:
    torque_limit_nm: tuple[float, ...]
    torque_rate_nm_s: tuple[float, ...]
    joint_min_rad: tuple[float, ...]
    joint_max_rad: tuple[float, ...]
    stale_cycles: int  # consecutive bad cycles before a stale-data fault
    ramp_time_s: float
    hold_damping_nm_s: tuple[float, ...]  # D in category 2 [N m s/rad]
    reactions: dict  # Fault -> StopCategory
    brakes: tuple[bool, ...] = ()  # per joint: has a holding brake (missing joints: no brake)
    joint_speed_max_rad_s: tuple[float, ...] = ()  # per joint; () for no speed limit
    oscillation_reversals: int = 0  # velocity reversals in the window that latch OSCILLATION; 0: off
    oscillation_window_s: float = 0.5
    oscillation_min_speed_rad_s: float = 0.05
    recovery_margin_rad: float = 0.0175  # ~1 deg: how much further out a recovering joint may go
    endpoint_speed_max_m_s: float = math.inf  # |V| of the task's linear part
    contact_force_max_n: float = math.inf  # |F_int| of its force part (the F/T sensor's)
    linear_dims: int = 3  # how many of V's leading components are linear (2 for a planar arm)
    force_oscillation_reversals: int = 0  # F/T force change reversals in the window that latch; 0: off
    force_oscillation_window_s: float = 0.5
    force_oscillation_min_step_n: float = 0.5  # a smaller change of the force from the last cycle is noise
    force_loop_recheck_hz: float = 0.0  # the inertia law's F/T loop at the measured pose; 0: off


class SafetyResult(NamedTuple):
    tau: np.ndarray  # torque to send [N m]
    torque_on: bool  # drives in torque mode (False: mode off)
    disable: bool  # the drives must be disabled now (sent once by the loop)
    flags: Fault  # what was seen or done this cycle
    new_faults: list  # [(Fault, reason)] latched this cycle
    category: int  # active stop category, -1 when none
