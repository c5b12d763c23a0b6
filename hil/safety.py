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

An arm without brakes falls when its torque goes off. Unless every joint has a brake
(``SafetySpec.brakes``), a category 0 or 1 stop holds gravity with damping (category 2's torque)
while the joint state is valid, and drops torque only when the state itself is lost (stale for
``stale_cycles``, or not finite); the fault's reason says which happened, and that the arm may
fall.

Beyond torque, the stage watches motion and contact: the end-point faster than its speed limit
latches ENDPOINT_SPEED, a contact force above its limit CONTACT_FORCE, a joint faster than its
speed limit JOINT_SPEED, and a joint whose velocity reverses at least ``oscillation_reversals`` times within
``oscillation_window_s`` (counting only reversals between speeds above
``oscillation_min_speed_rad_s``) latches OSCILLATION: the sampled loop is vibrating, which gain
validation cannot rule out against an environment stiffer than modelled or a wrong model.

The contact can chatter while the joints barely move (against a near-rigid wall, an inertia law
whose F/T loop is past its bound: docs/safety.md), so the measured force is watched too: an axis
of the F/T sample's force whose cycle-to-cycle change reverses its sign at least
``force_oscillation_reversals`` times within ``force_oscillation_window_s`` (counting only changes
larger than ``force_oscillation_min_step_n``, above the sensor's noise) latches FORCE_OSCILLATION.
Under the inertia law the stage also re-checks, at ``force_loop_recheck_hz``, the law's F/T loop
gain with the commanded M at the measured pose (control.rendering.ForceLoopCheck, spread one part
a cycle over FORCE_LOOP_STEPS cycles); M outside the margin there latches FORCE_LOOP_GAIN.

A joint-limit fault can be reset while the joint is still outside its range: the stage then
recovers that joint, passing only torque that pushes it back toward its range, until it is back
inside; if it goes further out than ``recovery_margin_rad`` beyond where the reset found it, the
fault latches again.

The stage is deterministic given its inputs, so log replay re-runs it over the recorded health.
"""
from __future__ import annotations

import enum
import math
from dataclasses import dataclass
from typing import NamedTuple

import numpy as np

from control.laws import Law
from control.rendering import FORCE_LOOP_STEPS

# Fault (the bits of the cycle record's fault_flags) and LATCHING are defined with the record.
from logs.schema import COMMAND_DISABLE, COMMAND_ENABLE, COMMAND_RESET, LATCHING, Fault

TORQUE_LIMITED, RATE_LIMITED = int(Fault.TORQUE_LIMITED), int(Fault.RATE_LIMITED)
FAULT_NAMES = {f: f.name.lower() for f in LATCHING}
_NO_CAUSE: frozenset = frozenset()  # SafetyStage._cause_present on the good path
_new_tuple = tuple.__new__
_hypot = math.hypot
_INERTIA = Law.INERTIA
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
        self._q_last: list = [math.nan] * len(self.limit)
        self.recovering: dict[int, float] = {}  # joint -> how far outside its range the reset found it [rad]
        self._fell_noted = False  # the event that the arm may fall was given for this loss of state
        self._category = -1  # the stop category the last cycle applied
        self.force_loop = None  # control.rendering.ForceLoopCheck: the re-check's (set_force_loop)
        self._fl_steps = None  # the re-check in progress: force_loop_steps, one part a cycle
        self._fl_at: tuple = ()  # (M, q) it is made with
        self._fl_bad: str | None = None  # the last re-check's reason when M was outside its margin

    def set_limits(self, spec: SafetySpec) -> None:
        """(Re)load the limits (at start, and on SIGHUP)."""
        self.spec = spec
        n = len(spec.torque_limit_nm)
        self.braked = all(spec.brakes[j] if j < len(spec.brakes) else False for j in range(n))
        self._unbraked = [j + 1 for j in range(n) if not (spec.brakes[j] if j < len(spec.brakes) else False)]
        speed = spec.joint_speed_max_rad_s or (math.inf,) * n
        self._speed_max = tuple(float(v) for v in speed)
        self._speed_floor = min(self._speed_max) if self._speed_max else math.inf
        # squared, so the cycle compares sums of squares (no square root on the good path)
        self._v2_max = spec.endpoint_speed_max_m_s ** 2
        self._f2_max = spec.contact_force_max_n ** 2
        self._lin = int(spec.linear_dims)
        self._osc_n = int(spec.oscillation_reversals)
        self._osc_cycles = max(1, int(round(spec.oscillation_window_s / self.dt)))
        self._osc_wmin = float(spec.oscillation_min_speed_rad_s)
        self._sign = [0] * n  # the sign of each joint's last velocity above the minimum
        self._reversals = [0] * n  # reversals in the current window
        self._window_left = self._osc_cycles
        self._fosc_n = int(spec.force_oscillation_reversals)
        self._fosc_cycles = max(1, int(round(spec.force_oscillation_window_s / self.dt)))
        self._fosc_floor = float(spec.force_oscillation_min_step_n)
        self._f_prev = [math.nan] * 3  # the last cycle's force (NaN: no change counted from it)
        self._f_sign = [0] * 3  # the sign of each axis's last change above the floor
        self._f_reversals = [0] * 3
        self._f_window_left = self._fosc_cycles
        hz = float(spec.force_loop_recheck_hz)
        # cycles from one re-check's start to the next (at least twice its parts: no cycle carries two)
        self._fl_every = max(2 * FORCE_LOOP_STEPS, int(round(1.0 / (hz * self.dt)))) if hz > 0 else 0
        self._fl_left = self._fl_every
        self._fl_steps = None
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

    def set_force_loop(self, check) -> None:
        """The inertia law's F/T loop check the re-check uses (a control.rendering.ForceLoopCheck,
        or None: none), at start and at a reload; a re-check in progress is dropped."""
        self.force_loop = check
        self._fl_steps = None
        self._fl_left = self._fl_every

    # --- commands ------------------------------------------------------------------------------
    @property
    def category(self) -> int:
        """The stop category in force: the latched faults' most severe, as the last cycle applied
        it (a category 0 or 1 held as 2 on an arm without brakes); -1 for none."""
        return self._category if self.latched else -1

    def _configured_category(self) -> int:
        return min(int(self.spec.reactions[f]) for f in self.latched)

    def reset(self) -> tuple[bool, str]:
        """Clear latched faults whose cause is gone. Returns (ok, reason)."""
        if not self.latched:
            return True, "no latched fault"
        still = [FAULT_NAMES[f] for f in self.latched if f in self._cause_present and f is not Fault.JOINT_LIMIT]
        if still:
            return False, "cause still present: " + ", ".join(still)
        recovery = ""
        if Fault.JOINT_LIMIT in self.latched and Fault.JOINT_LIMIT in self._cause_present:
            self.recovering = {j: d for j, d in enumerate(self._outside_by(self._q_last)) if d > 0.0}
            recovery = ("; joint(s) " + ", ".join(str(j + 1) for j in sorted(self.recovering)) +
                        " outside their range: recovering, only torque toward the range passes")
        cleared = ", ".join(FAULT_NAMES[f] for f in self.latched)
        self.latched.clear()
        self._ramp_from = None
        self.enabled = False  # after a fault the drives need an explicit enable
        return True, f"cleared {cleared}{recovery}; send 'enable' to resume"

    def _outside_by(self, q: list) -> list:
        """Per joint, how far outside its range it is [rad] (0 inside; NaN is never outside)."""
        return [max(lo - v, v - hi, 0.0) if v == v else 0.0
                for v, lo, hi in zip(q, self.qmin.tolist(), self.qmax.tolist())]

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

    def _causes(self, health: Health, q: np.ndarray, joint: int, finite: bool, dq: np.ndarray = None,
                speeding: int = -1, oscillating: int = -1, v2: float = 0.0, f2: float = 0.0,
                chattering: int = -1) -> tuple[set, list, int]:
        """The fault causes present this cycle, those newly latched and their flag bits: off the
        good path (stale data, a drive or bus fault, joint ``joint`` (>= 0) out of range, a
        non-finite torque, joint ``speeding`` too fast, joint ``oscillating`` vibrating), so
        ``step`` calls it only when one of them is there; force axis ``chattering`` reversing, the
        F/T loop's gain at the pose outside its margin)."""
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
        if health.ft_saturated:
            present.add(Fault.FT_OVERLOAD)
            self._latch(Fault.FT_OVERLOAD, "the F/T sensor reads at the end of its range: the contact force is "
                        "larger than it can measure", new)
        if speeding >= 0:
            present.add(Fault.JOINT_SPEED)
            self._latch(Fault.JOINT_SPEED, f"joint {speeding + 1} at {dq[speeding]:.3g} rad/s is faster than its "
                        f"limit {self._speed_max[speeding]:g} rad/s", new)
        if v2 > self._v2_max:
            present.add(Fault.ENDPOINT_SPEED)
            self._latch(Fault.ENDPOINT_SPEED, f"the end-point at {math.sqrt(v2):.3g} m/s is faster than its limit "
                        f"{self.spec.endpoint_speed_max_m_s:g} m/s", new)
        if f2 > self._f2_max:
            present.add(Fault.CONTACT_FORCE)
            self._latch(Fault.CONTACT_FORCE, f"contact force {math.sqrt(f2):.3g} N is above its limit "
                        f"{self.spec.contact_force_max_n:g} N", new)
        if oscillating >= 0:
            present.add(Fault.OSCILLATION)
            self._latch(Fault.OSCILLATION, f"joint {oscillating + 1} reversed its velocity {self._osc_n} times "
                        f"within {self.spec.oscillation_window_s:g} s: the loop is vibrating", new)
        if chattering >= 0:
            present.add(Fault.FORCE_OSCILLATION)
            self._latch(Fault.FORCE_OSCILLATION, f"the contact force along {'xyz'[chattering]} changed direction "
                        f"{self._fosc_n} times within {self.spec.force_oscillation_window_s:g} s by more than "
                        f"{self._fosc_floor:g} N a cycle: the contact is chattering", new)
        if self._fl_bad is not None:
            present.add(Fault.FORCE_LOOP_GAIN)
            self._latch(Fault.FORCE_LOOP_GAIN, self._fl_bad, new)
        flags = 0
        for f in present:
            flags |= int(f)
        return present, new, flags

    def _watch_motion(self, dq_list: list) -> tuple[int, int]:
        """(the first joint over its speed limit, the first joint oscillating), -1 for none.

        A reversal is a change of sign between two velocities above the minimum speed; the counts
        start again every window (so a vibration is caught within two windows)."""
        speeding = oscillating = -1
        wmin, n_max, sign, rev = self._osc_wmin, self._osc_n, self._sign, self._reversals
        fastest = max(max(dq_list), -min(dq_list))
        # (every joint slower than the reversal minimum and every speed limit, as at rest: no sign
        # to keep, nobody too fast; the C calls above instead of the loop)
        if not (fastest < wmin and fastest <= self._speed_floor):
            for j, (w, top) in enumerate(zip(dq_list, self._speed_max)):
                if (w > top or w < -top) and speeding < 0:
                    speeding = j
                if w > wmin:
                    s = 1
                elif w < -wmin:
                    s = -1
                else:
                    continue
                if s != sign[j]:
                    if sign[j]:
                        rev[j] += 1
                        if n_max and rev[j] >= n_max and oscillating < 0:
                            oscillating = j
                    sign[j] = s
        self._window_left -= 1
        if self._window_left <= 0:
            self._window_left = self._osc_cycles
            rev[:] = [0] * len(rev)
        return speeding, oscillating

    def _watch_force(self, f: list, prev: list) -> int:
        """The first force axis whose change from the last cycle's force ``prev`` reversed its sign
        ``force_oscillation_reversals`` times in the window, -1 for none. Only changes larger than
        the floor count (the sensor's noise and quantisation are below it); a NaN compares false and
        counts nothing. ``step`` restarts the counts every window, as the joint-velocity monitor's."""
        chattering = -1
        floor, n_max, sign, rev = self._fosc_floor, self._fosc_n, self._f_sign, self._f_reversals
        for j, (x, p) in enumerate(zip(f, prev)):
            d = x - p
            if d > floor:
                s = 1
            elif d < -floor:
                s = -1
            else:
                continue
            if s != sign[j]:
                if sign[j]:
                    rev[j] += 1
                    if rev[j] >= n_max and chattering < 0:
                        chattering = j
                sign[j] = s
        return chattering

    def _recheck_force_loop(self, q: np.ndarray, M: np.ndarray) -> None:
        """One cycle of the inertia law's F/T loop re-check at the measured pose: every
        ``_fl_every`` cycles a check starts at this cycle's q and M, and advances one part a cycle
        (control.rendering.force_loop_steps); its verdict is kept in ``_fl_bad`` (a cause while
        it stands, until a later check passes)."""
        self._fl_left -= 1
        if self._fl_left <= 0:
            self._fl_left = self._fl_every
            if self._fl_steps is None:
                self._fl_at = (np.array(M, dtype=float), np.array(q, dtype=float))  # (q: the collector's array)
                self._fl_steps = self.force_loop.steps(*self._fl_at)
        steps = self._fl_steps
        if steps is None:
            return
        try:
            next(steps)
        except StopIteration as done:
            self._fl_steps = None
            M, q = self._fl_at
            pose = "the measured pose q = [" + ", ".join(f"{math.degrees(v):.1f}" for v in q.tolist()) + "] deg"
            self._fl_bad = self.force_loop.verdict(done.value, M, "re-checked as the arm moved:", pose)

    def _recover(self, q_list: list, tau: np.ndarray) -> tuple[np.ndarray, int]:
        """Recovery after a joint-limit reset (module doc): the torque with each recovering joint's
        component toward the outside removed, and the first joint out of range that is not
        recovering (or went further out than the reset found it plus the margin), -1 for none."""
        out_by = self._outside_by(q_list)
        tau = np.array(tau, dtype=float)
        joint = -1
        for j, d in enumerate(out_by):
            if j in self.recovering:
                if d <= 0.0:
                    del self.recovering[j]  # back inside: an ordinary joint again
                    continue
                if d > self.recovering[j] + self.spec.recovery_margin_rad:
                    del self.recovering[j]
                    joint = j if joint < 0 else joint
                    continue
                below = q_list[j] < self.qmin[j]
                if (below and tau[j] < 0.0) or (not below and tau[j] > 0.0):
                    tau[j] = 0.0  # only torque back toward the range passes
            elif d > 0.0 and joint < 0:
                joint = j
        return tau, joint

    def _state_valid(self, q: np.ndarray, dq: np.ndarray) -> bool:
        return self._bad_state < self.spec.stale_cycles and bool(np.isfinite(q).all() and np.isfinite(dq).all())

    def _without_brakes(self, category: int, q: np.ndarray, dq: np.ndarray, new: list) -> int:
        """A category 0 or 1 stop on an arm with a joint without a brake: hold (category 2) while
        the joint state is valid; the configured stop only once it is lost. The reason of the faults that
        latched this cycle says which, and the event that the state was lost says the arm may fall."""
        joints = ", ".join(map(str, self._unbraked))
        if self._state_valid(q, dq):
            for i, (f, why) in enumerate(new):
                if self.spec.reactions[f] < StopCategory.HOLD:
                    why = self.latched[f] = why + f"; holding gravity: joint(s) {joints} have no brake"
                    new[i] = (f, why)
            self._fell_noted = False
            return int(StopCategory.HOLD)
        if not self._fell_noted:
            self._fell_noted = True
            stop = "torque off" if category == StopCategory.TORQUE_OFF else "torque ramps down"
            note = (f"joint state lost: {stop}, "
                    f"joint(s) {joints} have no brake and the arm may fall")
            if new:
                f, why = new[0]
                new[0] = (f, why + "; " + note)
            else:
                f = next(iter(self.latched))
                new.append((f, self.latched[f] + "; " + note))
        return category

    def step(self, tau_law: np.ndarray, q: np.ndarray, dq: np.ndarray, tau_gravity: np.ndarray,
             health: Health, out: np.ndarray | None = None, v_task: np.ndarray | None = None,
             f_int: np.ndarray | None = None, law: int = 0, inertia: np.ndarray | None = None) -> SafetyResult:
        """The torque to send and the stage's verdict for this cycle (module doc).

        v_task: the end-point velocity V (its first ``linear_dims`` components are checked against
        the end-point speed limit); f_int: the F/T sample (its first three, the force, against the
        contact-force limit, and to the force-oscillation monitor). None: not checked this cycle.
        NaN never exceeds a limit. law, inertia: the cycle's law and the M it commands; under the
        inertia law, the F/T loop's re-check at the pose (``set_force_loop``) takes them.

        out: an (n,) float64 array for the limited torque (the loop's cycle record): written, and
        returned as ``tau``, whenever torque is on (with it off, ``tau`` is an array of zeros of
        its own). The stage keeps the torque it returned for the next cycle's rate limit, so
        ``out`` must not be changed by anyone else until the next call."""
        # Plain ints and whole-array tests on the good path: this runs every cycle (~a dozen
        # small numpy calls; IntFlag arithmetic alone costs ~1 us an operation). The fault causes
        # are tested here cheaply; only when one is there does _causes name and latch them.
        spec = self.spec
        state_fresh, ft_fresh, drive_fault, bus_error, slip, ft_saturated = health
        bad_state = self._bad_state = 0 if state_fresh else self._bad_state + 1
        bad_ft = self._bad_ft = 0 if ft_fresh else self._bad_ft + 1
        # One pass over the joints: the first one outside its range, and the law's torque through
        # the limits, used below when it is the torque sent (nearly every cycle; a stop category's
        # torque takes a pass of its own). ~2k instructions less than a loop for each.
        q_list = q.tolist()
        if self.recovering:  # after a joint-limit reset outside the range (rare: a slow path)
            tau_law, joint = self._recover(q_list, tau_law)
        tau_list = tau_law.tolist()
        joint_seen, law_limits = _range_and_limits(q_list, tau_list, self._tau_prev_list, self._joint_bounds)
        if not self.recovering:
            joint = joint_seen
        self._q_last = q_list
        speeding, oscillating = self._watch_motion(dq.tolist())
        v2 = f2 = 0.0  # (math.hypot of the list: a third of a generator's sum of squares)
        chattering = -1
        if v_task is not None and self._v2_max < math.inf:
            v2 = _hypot(*v_task.tolist()[:self._lin]) ** 2
        if f_int is not None:
            f3 = f_int.tolist()[:3]
            if self._f2_max < math.inf:
                f2 = _hypot(*f3) ** 2
            if self._fosc_n:
                prev, self._f_prev = self._f_prev, f3
                # (no change beyond the floor, as in free space or a settled contact: nothing to count,
                # one C call; NaN fails the test and takes the per-axis pass, which counts nothing for it)
                if not _hypot(f3[0] - prev[0], f3[1] - prev[1], f3[2] - prev[2]) <= self._fosc_floor:
                    chattering = self._watch_force(f3, prev)
                self._f_window_left -= 1
                if self._f_window_left <= 0:
                    self._f_window_left = self._fosc_cycles
                    self._f_reversals[:] = (0, 0, 0)
        if law == _INERTIA and self._fl_every and self.force_loop is not None and inertia is not None:
            self._recheck_force_loop(q, inertia)
        elif self._fl_bad is not None or self._fl_steps is not None:  # (another law: no F/T loop to check)
            self._fl_bad = self._fl_steps = None
        # A finite sum means every τ is finite; only NaN, inf or an overflow of the sum takes the
        # element-wise test (~3k instructions less for 7 joints than math.isfinite(tau_law.dot(tau_law))).
        finite = math.isfinite(sum(tau_list)) or bool(np.isfinite(tau_law).all())
        stale = spec.stale_cycles
        if (bad_state >= stale or bad_ft >= stale or drive_fault or bus_error or slip or joint >= 0 or not finite
                or ft_saturated or speeding >= 0 or oscillating >= 0 or v2 > self._v2_max or f2 > self._f2_max
                or chattering >= 0 or self._fl_bad is not None):
            present, new, flags = self._causes(health, q, joint, finite, dq, speeding, oscillating, v2, f2,
                                               chattering)
        else:
            present, new, flags = _NO_CAUSE, [], 0
        self._cause_present = present

        category = self._configured_category() if self.latched else -1
        if 0 <= category < StopCategory.HOLD and not self.braked:
            category = self._without_brakes(category, q, dq, new)
        self._category = category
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
