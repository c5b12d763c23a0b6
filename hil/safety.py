"""The safety stage: after the law, before the encoder. Nothing reaches the drives around it.

Each cycle it takes the law's torque and the cycle's health (missing or rejected frames, drive
faults, joint positions) and returns the torque to send and whether the drives stay enabled.

Faults latch. Each kind of fault has a stop category, chosen in config ([safety.reactions]):

- category 2, hold with damping: drives stay enabled, torque = gravity compensation − D ω, so
  the arm stops and holds where it is;
- category 1, ramp down then disable: the torque at the fault ramps linearly to zero over
  ``ramp_time_s``, then the drives are disabled;
- category 0, torque off: zero torque and drives disabled at once.

The most severe latched category (the lowest number) wins. Latched faults clear only through
:meth:`SafetyStage.reset` (the ``reset_fault`` command), and only once their cause is gone;
then the drives need an explicit ``enable``. In every state torques are clamped to the per-joint
limit and their change per cycle to the torque-rate limit.

The stage is deterministic given its inputs, so log replay re-runs it over the recorded health.
"""
from __future__ import annotations

import enum
import math
from dataclasses import dataclass
from typing import NamedTuple

import numpy as np

# Fault (the bits of the cycle record's fault_flags) and LATCHING are defined with the record.
from logs.schema import COMMAND_DISABLE, COMMAND_ENABLE, COMMAND_RESET, LATCHING, Fault

TORQUE_LIMITED, RATE_LIMITED = int(Fault.TORQUE_LIMITED), int(Fault.RATE_LIMITED)
FAULT_NAMES = {f: f.name.lower() for f in LATCHING}
_NO_CAUSE: frozenset = frozenset()  # SafetyStage._cause_present on the good path
_new_tuple = tuple.__new__
_FLAGS: dict[int, Fault] = {}  # Fault(bits), built once per combination (an IntFlag call is ~0.4 us)


def _fault(bits: int) -> Fault:
    f = _FLAGS.get(bits)
    if f is None:
        f = _FLAGS[bits] = Fault(bits)
    return f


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


class SafetyResult(NamedTuple):
    tau: np.ndarray  # torque to send [N m]
    torque_on: bool  # drives in torque mode (False: mode off)
    disable: bool  # the drives must be disabled now (sent once by the loop)
    flags: Fault  # what was seen or done this cycle
    new_faults: list  # [(Fault, reason)] latched this cycle
    category: int  # active stop category, -1 when none


def _range_and_limits(q: list, tau: list, tau_prev: list, bounds: tuple) -> tuple:
    """(joint, (limited, rated, clamped, stepped)): the first joint whose q is outside its range
    (-1 for none; NaN is never outside, as with q < qmin); ``tau`` clamped to the limit, and the
    clamped torque with its change from ``tau_prev`` held to the rate limit. bounds: per joint
    (j, qmin, qmax, limit, -limit, rate, -rate). Per joint, on floats, what
    np.minimum(np.maximum(x, -lim), lim) does to each element (limits are > 0; NaN passes through
    and counts as limited, as NaN != NaN there), the same bits as the dozen ufunc calls on (n,)
    arrays it replaces, in half the time."""
    joint = -1
    limited = rated = False
    clamped, stepped = [], []
    # (The clamp and the rate limit are the same test written twice on purpose: a helper for
    # them would be two calls a joint, 14 a cycle for 7 joints, in the cycle's hottest loop.)
    for v, t, p, (j, lo, hi, lim, neg_lim, r, neg_r) in zip(q, tau, tau_prev, bounds):
        if (v < lo or v > hi) and joint < 0:
            joint = j
        if t > lim:
            c, limited = lim, True
        elif t < neg_lim:
            c, limited = neg_lim, True
        else:
            c = t
            if t != t:
                limited = True
        d = c - p
        if d > r:
            s, rated = r, True
        elif d < neg_r:
            s, rated = neg_r, True
        else:
            s = d
            if d != d:
                rated = True
        clamped.append(c)
        stepped.append(p + s)
    return joint, (limited, rated, clamped, stepped)


class SafetyStage:
    def __init__(self, spec: SafetySpec, dt_s: float):
        self.spec, self.dt = spec, dt_s
        self.set_limits(spec)
        self.latched: dict[Fault, str] = {}
        self.enabled = True  # the operator's wish: enable / disable commands
        self._bad_state = 0
        self._bad_ft = 0
        self._tau_prev = np.zeros_like(self.limit)
        self._tau_prev_list = self._tau_prev.tolist()  # its values as floats, for the rate limit
        self._ramp_from: np.ndarray | None = None
        self._ramp_t = 0.0
        self._disabled_sent = False
        self._cause_present: set[Fault] = set()

    def set_limits(self, spec: SafetySpec) -> None:
        """(Re)load the limits (at start, and on SIGHUP)."""
        self.spec = spec
        self.limit = np.array(spec.torque_limit_nm, dtype=float)
        self._neg_limit = -self.limit
        self.rate = np.array(spec.torque_rate_nm_s, dtype=float) * self.dt
        self._neg_rate = -self.rate
        self.qmin = np.array(spec.joint_min_rad)
        self.qmax = np.array(spec.joint_max_rad)
        self.D = np.array(spec.hold_damping_nm_s)
        self._zeros = np.zeros_like(self.limit)
        # per joint: (j, qmin, qmax, limit, -limit, rate, -rate), for _range_and_limits
        self._joint_bounds = tuple((j, lo, hi, lim, -lim, r, -r) for j, (lo, hi, lim, r) in enumerate(
            zip(self.qmin.tolist(), self.qmax.tolist(), self.limit.tolist(), self.rate.tolist())))

    # --- commands ------------------------------------------------------------------------------
    @property
    def category(self) -> int:
        if not self.latched:
            return -1
        return min(int(self.spec.reactions[f]) for f in self.latched)

    def reset(self) -> tuple[bool, str]:
        """Clear latched faults whose cause is gone. Returns (ok, reason)."""
        if not self.latched:
            return True, "no latched fault"
        still = [FAULT_NAMES[f] for f in self.latched if f in self._cause_present]
        if still:
            return False, "cause still present: " + ", ".join(still)
        cleared = ", ".join(FAULT_NAMES[f] for f in self.latched)
        self.latched.clear()
        self._ramp_from = None
        self.enabled = False  # after a fault the drives need an explicit enable
        return True, f"cleared {cleared}; send 'enable' to resume"

    def enable(self) -> tuple[bool, str]:
        if self.latched:
            return False, "latched fault(s) " + ", ".join(FAULT_NAMES[f] for f in self.latched) + \
                "; send 'reset_fault' first"
        self.enabled = True
        self._disabled_sent = False
        return True, "enabled"

    def disable(self) -> tuple[bool, str]:
        self.enabled = False
        return True, "disabled"

    def apply_commands(self, bits: int) -> dict[str, tuple[bool, str]]:
        """Apply operator commands in one fixed order (disable, enable, reset_fault).

        The loop and log replay both go through here with the recorded bits, so the stage's
        state is reproduced exactly.
        """
        results = {}
        if bits & COMMAND_DISABLE:
            results["disable"] = self.disable()
        if bits & COMMAND_ENABLE:
            results["enable"] = self.enable()
        if bits & COMMAND_RESET:
            results["reset_fault"] = self.reset()
        return results

    # --- the cycle -----------------------------------------------------------------------------
    def _latch(self, fault: Fault, reason: str, new: list) -> None:
        if fault not in self.latched:
            self.latched[fault] = reason
            new.append((fault, reason))

    def _causes(self, health: Health, q: np.ndarray, joint: int, finite: bool) -> tuple[set, list, int]:
        """The fault causes present this cycle, those newly latched and their flag bits: off the
        good path (stale data, a drive or bus fault, joint ``joint`` (>= 0) out of range, a
        non-finite torque), so ``step`` calls it only when one of them is there."""
        spec, new, present = self.spec, [], set()
        if self._bad_state >= spec.stale_cycles:
            present.add(Fault.STALE_STATE)
            self._latch(Fault.STALE_STATE, f"no valid joint state for {self._bad_state} cycles", new)
        if self._bad_ft >= spec.stale_cycles:
            present.add(Fault.STALE_FT)
            self._latch(Fault.STALE_FT, f"no valid F/T sample for {self._bad_ft} cycles", new)
        if health.drive_fault:
            present.add(Fault.DRIVE_FAULT)
            self._latch(Fault.DRIVE_FAULT, "a drive reports FAULT", new)
        if health.bus_error:
            present.add(Fault.BUS_ERROR)
            self._latch(Fault.BUS_ERROR, "bus error state or failed transmit", new)
        if joint >= 0:
            present.add(Fault.JOINT_LIMIT)
            self._latch(Fault.JOINT_LIMIT, f"joint {joint + 1} at {np.degrees(q[joint]):.1f} deg is outside "
                        f"[{np.degrees(self.qmin[joint]):.1f}, {np.degrees(self.qmax[joint]):.1f}] deg", new)
        if health.schedule_slip:
            present.add(Fault.SCHEDULE_SLIP)
            self._latch(Fault.SCHEDULE_SLIP, "no torque command for longer than [safety] max_cycle_gap_ms", new)
        if not finite:
            present.add(Fault.NON_FINITE)
            self._latch(Fault.NON_FINITE, "the law produced a non-finite torque", new)
        flags = 0
        for f in present:
            flags |= int(f)
        return present, new, flags

    def step(self, tau_law: np.ndarray, q: np.ndarray, dq: np.ndarray, tau_gravity: np.ndarray,
             health: Health, out: np.ndarray | None = None) -> SafetyResult:
        """The torque to send and the stage's verdict for this cycle (module doc).

        out: an (n,) float64 array for the limited torque (the loop's cycle record): written, and
        returned as ``tau``, whenever torque is on (with it off, ``tau`` is an array of zeros of
        its own). The stage keeps the torque it returned for the next cycle's rate limit, so
        ``out`` must not be changed by anyone else until the next call."""
        # Plain ints and whole-array tests on the good path: this runs every cycle (~a dozen
        # small numpy calls; IntFlag arithmetic alone costs ~1 us an operation). The fault causes
        # are tested here cheaply; only when one is there does _causes name and latch them.
        spec = self.spec
        state_fresh, ft_fresh, drive_fault, bus_error, slip = health
        bad_state = self._bad_state = 0 if state_fresh else self._bad_state + 1
        bad_ft = self._bad_ft = 0 if ft_fresh else self._bad_ft + 1
        # One pass over the joints: the first one outside its range, and the law's torque through
        # the limits, used below when it is the torque sent (nearly every cycle; a stop category's
        # torque takes a pass of its own). ~2k instructions less than a loop for each.
        tau_list = tau_law.tolist()
        q_list = q.tolist()
        joint, law_limits = _range_and_limits(q_list, tau_list, self._tau_prev_list, self._joint_bounds)
        # A finite sum means every τ is finite; only NaN, inf or an overflow of the sum takes the
        # element-wise test (~3k instructions less for 7 joints than math.isfinite(tau_law.dot(tau_law))).
        finite = math.isfinite(sum(tau_list)) or bool(np.isfinite(tau_law).all())
        stale = spec.stale_cycles
        if bad_state >= stale or bad_ft >= stale or drive_fault or bus_error or slip or joint >= 0 or not finite:
            present, new, flags = self._causes(health, q, joint, finite)
        else:
            present, new, flags = _NO_CAUSE, [], 0
        self._cause_present = present

        category = self.category if self.latched else -1
        disable = False
        torque_on = self.enabled
        if category < 0:  # no latched fault (nearly every cycle)
            tau = tau_law if torque_on else self._zeros
            limits = law_limits
        elif category == StopCategory.TORQUE_OFF:
            tau, torque_on = self._zeros, False
        elif category == StopCategory.RAMP_DOWN:
            if self._ramp_from is None:
                self._ramp_from, self._ramp_t = self._tau_prev.copy(), 0.0
            self._ramp_t += self.dt
            frac = max(0.0, 1.0 - self._ramp_t / spec.ramp_time_s)
            tau, limits = self._ramp_from * frac, None
            torque_on = frac > 0.0
        else:  # StopCategory.HOLD
            g = tau_gravity if np.isfinite(tau_gravity).all() else self._zeros
            v = dq if np.isfinite(dq).all() else self._zeros
            tau, limits = g - self.D * v, None
        if not torque_on:
            tau = self._zeros.copy()
            prev_list = [0.0] * len(tau)
            if not self._disabled_sent:
                disable, self._disabled_sent = True, True
        else:
            self._disabled_sent = False
            if limits is None:  # (a stop category's torque, not the law's)
                limits = _range_and_limits(q_list, tau.tolist(), self._tau_prev_list, self._joint_bounds)[1]
            limited, rated, clamped, stepped = limits
            if limited:
                flags |= TORQUE_LIMITED
            if rated and category != StopCategory.RAMP_DOWN:
                flags |= RATE_LIMITED
                clamped = stepped
            if out is None:
                tau = np.array(clamped)
            else:
                out[:] = clamped  # (the same bits as np.array of the list)
                tau = out
            prev_list = clamped
        self._tau_prev, self._tau_prev_list = tau, prev_list
        # (made as a tuple is: SafetyResult(...) runs the named tuple's Python __new__)
        return _new_tuple(SafetyResult, (tau, torque_on, disable, _fault(flags), new, category))
