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
latches ENDPOINT_SPEED, a contact force above its limit CONTACT_FORCE; a joint faster than its
speed limit JOINT_SPEED, a vibrating joint OSCILLATION, a chattering contact force
FORCE_OSCILLATION and, under the inertia law, the F/T loop's gain outside its margin at the
measured pose FORCE_LOOP_GAIN (the monitors of :mod:`hil.safety_monitors`, which say how).

A joint-limit fault can be reset while the joint is still outside its range: the stage then
recovers that joint, passing only torque that pushes it back toward its range, until it is back
inside; if it goes further out than ``recovery_margin_rad`` beyond where the reset found it, the
fault latches again.

The stage is deterministic given its inputs, so log replay re-runs it over the recorded health.
"""
from __future__ import annotations

import math

import numpy as np

# Fault (the bits of the cycle record's fault_flags) and LATCHING are defined with the record; the
# stage's vocabulary in hil.safety_spec, and imported from here by the loop, replay and config.
from hil.safety_monitors import ForceLoopRecheck, Monitors
from hil.safety_spec import FAULT_NAMES, Health, SafetyResult, SafetySpec, StopCategory
from logs.schema import COMMAND_DISABLE, COMMAND_ENABLE, COMMAND_RESET, LATCHING, Fault

__all__ = ["FAULT_NAMES", "LATCHING", "Fault", "Health", "SafetyResult", "SafetySpec", "SafetyStage",
           "StopCategory"]

TORQUE_LIMITED, RATE_LIMITED = int(Fault.TORQUE_LIMITED), int(Fault.RATE_LIMITED)
_NO_CAUSE: frozenset = frozenset()  # SafetyStage._cause_present on the good path
_new_tuple = tuple.__new__
_HOLD, _RAMP_DOWN, _TORQUE_OFF = StopCategory.HOLD, StopCategory.RAMP_DOWN, StopCategory.TORQUE_OFF


class _Flags(dict):
    """Fault(bits), built once per combination (an IntFlag call is ~0.4 us): ``_FLAGS[bits]``."""

    def __missing__(self, bits: int) -> Fault:
        f = self[bits] = Fault(bits)
        return f


_FLAGS = _Flags()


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
    # (The monitors' counts live in their own objects: CPython 3.11 keeps up to 30 of an instance's
    # attributes inline, where the cycle's many reads of them are cheaper than in a dict.)
    def __init__(self, spec: SafetySpec, dt_s: float):
        self.spec, self.dt = spec, dt_s
        self._recheck = ForceLoopRecheck()  # the inertia law's F/T loop at the pose (set_force_loop)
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

    def set_limits(self, spec: SafetySpec) -> None:
        """(Re)load the limits (at start, and on SIGHUP); the monitors' counts start over."""
        self.spec = spec
        n = len(spec.torque_limit_nm)
        self.braked = all(spec.brakes[j] if j < len(spec.brakes) else False for j in range(n))
        self._unbraked = [j + 1 for j in range(n) if not (spec.brakes[j] if j < len(spec.brakes) else False)]
        self._recheck.set_rate(spec.force_loop_recheck_hz, self.dt)
        self._monitors = Monitors(spec, self.dt, self._recheck)
        self.limit = np.array(spec.torque_limit_nm, dtype=float)
        self.rate = np.array(spec.torque_rate_nm_s, dtype=float) * self.dt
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
        self._recheck.set_check(check)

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
                watched: tuple | None = None) -> tuple[set, list, int]:
        """The fault causes present this cycle, those newly latched and their flag bits: off the
        good path (stale data, a drive or bus fault, joint ``joint`` (>= 0) out of range, a
        non-finite torque, what the monitors ``watched``: Monitors.watch), so ``step`` calls it
        only when one of them is there."""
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
        if watched is not None:
            for fault, why in self._monitors.faults(watched, dq):
                present.add(fault)
                self._latch(fault, why, new)
        flags = 0
        for f in present:
            flags |= int(f)
        return present, new, flags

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

    def _stop_torque(self, category: int, q_list: list, tau_gravity: np.ndarray, dq: np.ndarray,
                     torque_on: bool) -> tuple:
        """(torque, torque on, the torque through the limits: _range_and_limits, None when off) of
        a latched stop category (module doc)."""
        if category == _TORQUE_OFF:
            return self._zeros, False, None
        if category == _RAMP_DOWN:
            if self._ramp_from is None:
                self._ramp_from, self._ramp_t = self._tau_prev.copy(), 0.0
            self._ramp_t += self.dt
            frac = max(0.0, 1.0 - self._ramp_t / self.spec.ramp_time_s)
            tau, torque_on = self._ramp_from * frac, frac > 0.0
        else:  # HOLD
            g = tau_gravity if np.isfinite(tau_gravity).all() else self._zeros
            v = dq if np.isfinite(dq).all() else self._zeros
            tau = g - self.D * v
        if not torque_on:
            return tau, False, None
        return tau, True, _range_and_limits(q_list, tau.tolist(), self._tau_prev_list, self._joint_bounds)[1]

    def step(self, tau_law: np.ndarray, q: np.ndarray, dq: np.ndarray, tau_gravity: np.ndarray,
             health: Health, out: np.ndarray | None = None, v_task: np.ndarray | None = None,
             f_int: np.ndarray | None = None, law: int = 0, inertia: np.ndarray | None = None) -> SafetyResult:
        """The torque to send and the stage's verdict for this cycle (module doc).

        v_task (the end-point velocity V: its first ``linear_dims`` components against the speed
        limit), f_int (the F/T sample: its force against the contact-force limit and to the
        force-oscillation monitor), law and inertia (the M it commands: the F/T loop's re-check
        under the inertia law) go to the monitors (Monitors.watch); None: not checked this cycle.
        NaN never exceeds a limit. out: an (n,) float64 array for the limited torque (the loop's
        cycle record), written and returned as ``tau`` whenever torque is on (off, ``tau`` is an
        array of zeros of its own); the stage keeps it for the next cycle's rate limit, so nobody
        else may change it until the next call."""
        # Plain ints and whole-array tests on the good path, which runs every cycle (IntFlag
        # arithmetic costs ~1 us an operation); only when a cause is there does _causes name it.
        state_fresh, ft_fresh, drive_fault, bus_error, slip, ft_saturated = health
        bad_state = self._bad_state = 0 if state_fresh else self._bad_state + 1
        bad_ft = self._bad_ft = 0 if ft_fresh else self._bad_ft + 1
        # One pass over the joints: the first one outside its range, and the law's torque through
        # the limits (used when it is the torque sent: nearly every cycle).
        q_list = q.tolist()
        if self.recovering:  # after a joint-limit reset outside the range (rare: a slow path)
            tau_law, joint = self._recover(q_list, tau_law)
        tau_list = tau_law.tolist()
        joint_seen, law_limits = _range_and_limits(q_list, tau_list, self._tau_prev_list, self._joint_bounds)
        if not self.recovering:
            joint = joint_seen
        self._q_last = q_list
        watched = self._monitors.watch(q, dq, v_task, f_int, law, inertia)  # None: nothing wrong
        # (a finite sum means every τ is finite; only NaN, inf or an overflow takes the element-wise test)
        finite = math.isfinite(sum(tau_list)) or bool(np.isfinite(tau_law).all())
        stale = self.spec.stale_cycles
        if (bad_state >= stale or bad_ft >= stale or drive_fault or bus_error or slip or joint >= 0 or not finite
                or ft_saturated or watched is not None):
            present, new, flags = self._causes(health, q, joint, finite, dq, watched)
        else:
            present, new, flags = _NO_CAUSE, [], 0
        self._cause_present = present
        category = self._configured_category() if self.latched else -1
        if 0 <= category < _HOLD and not self.braked:
            category = self._without_brakes(category, q, dq, new)
        self._category = category
        torque_on = self.enabled
        if category < 0:  # no latched fault (nearly every cycle)
            tau = tau_law if torque_on else self._zeros
            limits = law_limits
        else:  # a latched stop category's
            tau, torque_on, limits = self._stop_torque(category, q_list, tau_gravity, dq, torque_on)
        if not torque_on:
            tau = self._zeros.copy()
            prev_list = [0.0] * len(tau)
            disable, self._disabled_sent = not self._disabled_sent, True  # (the disable is sent once)
        else:
            disable = self._disabled_sent = False
            limited, rated, clamped, stepped = limits
            if limited:
                flags |= TORQUE_LIMITED
            if rated and category != _RAMP_DOWN:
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
        return _new_tuple(SafetyResult, (tau, torque_on, disable, _FLAGS[flags], new, category))
