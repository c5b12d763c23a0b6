"""The safety stage: after the law, before the encoder. Nothing reaches the drives around it."""
from __future__ import annotations

import enum
from typing import NamedTuple

import numpy as np


class Fault(enum.IntFlag):
    """Bits of the per-cycle ``fault_flags`` field."""

    NONE = 0
    TORQUE_LIMITED = 1  # the law asked for more than the per-joint limit; clamped
    STALE_STATE = 2  # a joint-state reply was missing or rejected; last good value held
    STALE_FT = 4  # an F/T sample was missing, rejected or mismatched
    NON_FINITE = 8  # the law produced NaN or inf; torque zeroed
    DRIVE_FAULT = 16  # a drive reports FAULT (latched in the drive)


class SafetyResult(NamedTuple):
    tau: np.ndarray  # torque to send [N m]
    flags: Fault


class SafetyStage:
    """Per-joint torque limits and a zero-torque reaction to non-finite law output."""

    def __init__(self, torque_limit_nm):
        self.limit = np.array(torque_limit_nm, dtype=float)

    def apply(self, tau: np.ndarray) -> SafetyResult:
        if not np.all(np.isfinite(tau)):
            return SafetyResult(np.zeros_like(self.limit), Fault.NON_FINITE)
        limited = np.clip(tau, -self.limit, self.limit)
        flags = Fault.TORQUE_LIMITED if np.any(limited != tau) else Fault.NONE
        return SafetyResult(limited, flags)
