"""The safety stage's monitors of motion and contact, each with its own counts across cycles.

- :class:`JointMotion`: a joint faster than its speed limit (JOINT_SPEED), and a joint whose
  velocity reverses at least ``oscillation_reversals`` times within ``oscillation_window_s``
  (counting only reversals between speeds above ``oscillation_min_speed_rad_s``): OSCILLATION, the
  sampled loop is vibrating, which gain validation cannot rule out against an environment stiffer
  than modelled or a wrong model.
- :class:`ForceChatter`: the contact can chatter while the joints barely move (against a
  near-rigid wall, an inertia law whose F/T loop is past its bound: docs/safety.md), so the
  measured force is watched too: an axis of the F/T sample's force whose cycle-to-cycle change
  reverses its sign at least ``force_oscillation_reversals`` times within
  ``force_oscillation_window_s`` (counting only changes larger than
  ``force_oscillation_min_step_n``, above the sensor's noise) is FORCE_OSCILLATION.
- :class:`ForceLoopRecheck`: under the inertia law, at ``force_loop_recheck_hz``, the law's F/T
  loop gain with the commanded M at the measured pose (control.rendering.ForceLoopCheck, spread
  one part a cycle over FORCE_LOOP_STEPS cycles); M outside the margin there is FORCE_LOOP_GAIN.

:class:`Monitors` holds them, with the end-point speed (ENDPOINT_SPEED) and contact force
(CONTACT_FORCE) limits. :class:`hil.safety.SafetyStage` makes it from its
:class:`~hil.safety_spec.SafetySpec` (again at a reload: the counts start over), calls
:meth:`Monitors.watch` each cycle and, when it reports something, latches
:meth:`Monitors.faults`. They run every cycle, so they work on plain floats and lists and leave
at once when there is nothing to count (an arm at rest, a force that does not change).
"""
from __future__ import annotations

import math

import numpy as np

from control.laws import Law
from control.rendering import FORCE_LOOP_STEPS
from hil.safety_spec import SafetySpec
from logs.schema import Fault

_hypot = math.hypot
_INERTIA = Law.INERTIA


class JointMotion:
    """Joint speeds against their limits, and joint velocity reversals (module doc)."""

    __slots__ = ("speed_max", "_floor", "reversals", "window_s", "_cycles", "_wmin", "_sign", "_rev", "_left")

    def __init__(self, spec: SafetySpec, dt_s: float):
        n = len(spec.torque_limit_nm)
        speed = spec.joint_speed_max_rad_s or (math.inf,) * n
        self.speed_max = tuple(float(v) for v in speed)
        self._floor = min(self.speed_max) if self.speed_max else math.inf
        self.reversals = int(spec.oscillation_reversals)  # 0: no oscillation monitor
        self.window_s = spec.oscillation_window_s
        self._cycles = max(1, int(round(spec.oscillation_window_s / dt_s)))
        self._wmin = float(spec.oscillation_min_speed_rad_s)
        self._sign = [0] * n  # the sign of each joint's last velocity above the minimum
        self._rev = [0] * n  # reversals in the current window
        self._left = self._cycles

    def watch(self, dq_list: list) -> tuple[int, int]:
        """(the first joint over its speed limit, the first joint oscillating), -1 for none.

        A reversal is a change of sign between two velocities above the minimum speed; the counts
        start again every window (so a vibration is caught within two windows)."""
        speeding = oscillating = -1
        wmin, n_max, sign, rev = self._wmin, self.reversals, self._sign, self._rev
        fastest = max(max(dq_list), -min(dq_list))
        # (every joint slower than the reversal minimum and every speed limit, as at rest: no sign
        # to keep, nobody too fast; the C calls above instead of the loop)
        if not (fastest < wmin and fastest <= self._floor):
            for j, (w, top) in enumerate(zip(dq_list, self.speed_max)):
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
        self._left -= 1
        if self._left <= 0:
            self._left = self._cycles
            rev[:] = [0] * len(rev)
        return speeding, oscillating

    def too_fast(self, joint: int, speed: float) -> str:
        return f"joint {joint + 1} at {speed:.3g} rad/s is faster than its limit {self.speed_max[joint]:g} rad/s"

    def vibrating(self, joint: int) -> str:
        return (f"joint {joint + 1} reversed its velocity {self.reversals} times "
                f"within {self.window_s:g} s: the loop is vibrating")


class ForceChatter:
    """Reversals of the F/T force's cycle-to-cycle change, per axis (module doc)."""

    __slots__ = ("reversals", "window_s", "floor", "_cycles", "_prev", "_sign", "_rev", "_left")

    def __init__(self, spec: SafetySpec, dt_s: float):
        self.reversals = int(spec.force_oscillation_reversals)
        self.window_s = spec.force_oscillation_window_s
        self._cycles = max(1, int(round(spec.force_oscillation_window_s / dt_s)))
        self.floor = float(spec.force_oscillation_min_step_n)
        self._prev = [math.nan] * 3  # the last cycle's force (NaN: no change counted from it)
        self._sign = [0] * 3  # the sign of each axis's last change above the floor
        self._rev = [0] * 3
        self._left = self._cycles

    def watch(self, f3: list) -> int:
        """This cycle's force (x, y, z): the first axis chattering, -1 for none. The counts start
        again every window, as the joint-velocity monitor's."""
        prev, self._prev = self._prev, f3
        chattering = -1
        # (no change beyond the floor, as in free space or a settled contact: nothing to count,
        # one C call; NaN fails the test and takes the per-axis pass, which counts nothing for it)
        if not _hypot(f3[0] - prev[0], f3[1] - prev[1], f3[2] - prev[2]) <= self.floor:
            chattering = self._count(f3, prev)
        self._left -= 1
        if self._left <= 0:
            self._left = self._cycles
            self._rev[:] = (0, 0, 0)
        return chattering

    def _count(self, f: list, prev: list) -> int:
        """The first force axis whose change from the last cycle's force ``prev`` reversed its sign
        ``reversals`` times in the window, -1 for none. Only changes larger than the floor count
        (the sensor's noise and quantisation are below it); a NaN compares false and counts nothing."""
        chattering = -1
        floor, n_max, sign, rev = self.floor, self.reversals, self._sign, self._rev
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

    def why(self, axis: int) -> str:
        return (f"the contact force along {'xyz'[axis]} changed direction {self.reversals} times within "
                f"{self.window_s:g} s by more than {self.floor:g} N a cycle: the contact is chattering")


class ForceLoopRecheck:
    """The inertia law's F/T loop gain re-checked at the measured pose (module doc). ``verdict``:
    the last re-check's reason when M was outside its margin (a cause while it stands, until a
    later check passes), else None."""

    __slots__ = ("check", "every", "_left", "steps", "_at", "verdict")

    def __init__(self):
        self.check = None  # control.rendering.ForceLoopCheck (set_check); None: no re-check
        self.every = 0  # cycles from one re-check's start to the next; 0: off
        self._left = 0
        self.steps = None  # the re-check in progress: force_loop_steps, one part a cycle
        self._at: tuple = ()  # (M, q) it is made with
        self.verdict: str | None = None

    def set_rate(self, hz: float, dt_s: float) -> None:
        """``force_loop_recheck_hz`` (at start, and at a reload); a re-check in progress is dropped."""
        hz = float(hz)
        # cycles from one re-check's start to the next (at least twice its parts: no cycle carries two)
        self.every = max(2 * FORCE_LOOP_STEPS, int(round(1.0 / (hz * dt_s)))) if hz > 0 else 0
        self._left = self.every
        self.steps = None

    def set_check(self, check) -> None:
        """The check the re-check uses (or None: none); a re-check in progress is dropped."""
        self.check = check
        self.steps = None
        self._left = self.every

    def cycle(self, q: np.ndarray, M: np.ndarray) -> None:
        """One cycle of the re-check: every ``every`` cycles a check starts at this cycle's q and M,
        and advances one part a cycle (control.rendering.force_loop_steps); its verdict is kept."""
        self._left -= 1
        if self._left <= 0:
            self._left = self.every
            if self.steps is None:
                self._at = (np.array(M, dtype=float), np.array(q, dtype=float))  # (q: the collector's array)
                self.steps = self.check.steps(*self._at)
        steps = self.steps
        if steps is None:
            return
        try:
            next(steps)
        except StopIteration as done:
            self.steps = None
            M, q = self._at
            pose = "the measured pose q = [" + ", ".join(f"{math.degrees(v):.1f}" for v in q.tolist()) + "] deg"
            self.verdict = self.check.verdict(done.value, M, "re-checked as the arm moved:", pose)


class Monitors:
    """The stage's monitors of motion and contact (module doc), watched in one call a cycle."""

    __slots__ = ("spec", "motion", "chatter", "recheck", "_v2_max", "_f2_max", "_lin")

    def __init__(self, spec: SafetySpec, dt_s: float, recheck: ForceLoopRecheck):
        """``recheck``: the stage's, which outlives a reload (its check and its last verdict)."""
        self.spec = spec
        self.motion = JointMotion(spec, dt_s)
        self.chatter = ForceChatter(spec, dt_s) if spec.force_oscillation_reversals else None
        self.recheck = recheck
        # squared, so the cycle compares sums of squares (no square root on the good path)
        self._v2_max = spec.endpoint_speed_max_m_s ** 2
        self._f2_max = spec.contact_force_max_n ** 2
        self._lin = int(spec.linear_dims)

    def watch(self, q: np.ndarray, dq: np.ndarray, v_task, f_int, law: int, inertia) -> tuple | None:
        """One cycle (SafetyStage.step's arguments): None when nothing is wrong (nearly every
        cycle), else what :meth:`faults` latches: (the joint over its speed limit, the joint
        oscillating, |V|² of the end-point, |F|² of the contact, the force axis chattering)."""
        speeding, oscillating = self.motion.watch(dq.tolist())
        v2 = f2 = 0.0  # (math.hypot of the list: a third of a generator's sum of squares)
        chattering = -1
        if v_task is not None and self._v2_max < math.inf:
            v2 = _hypot(*v_task.tolist()[:self._lin]) ** 2
        if f_int is not None:
            f3 = f_int.tolist()[:3]
            if self._f2_max < math.inf:
                f2 = _hypot(*f3) ** 2
            if self.chatter is not None:
                chattering = self.chatter.watch(f3)
        recheck = self.recheck
        if law == _INERTIA and recheck.every and recheck.check is not None and inertia is not None:
            recheck.cycle(q, inertia)
        elif recheck.verdict is not None or recheck.steps is not None:  # (another law: no F/T loop to check)
            recheck.verdict = recheck.steps = None
        if (speeding >= 0 or oscillating >= 0 or v2 > self._v2_max or f2 > self._f2_max or chattering >= 0
                or recheck.verdict is not None):
            return speeding, oscillating, v2, f2, chattering
        return None

    def faults(self, watched: tuple, dq: np.ndarray) -> list:
        """[(Fault, reason)] of what :meth:`watch` reported, in the stage's order of latching."""
        speeding, oscillating, v2, f2, chattering = watched
        found = []
        if speeding >= 0:
            found.append((Fault.JOINT_SPEED, self.motion.too_fast(speeding, dq[speeding])))
        if v2 > self._v2_max:
            found.append((Fault.ENDPOINT_SPEED, f"the end-point at {math.sqrt(v2):.3g} m/s is faster than its "
                          f"limit {self.spec.endpoint_speed_max_m_s:g} m/s"))
        if f2 > self._f2_max:
            found.append((Fault.CONTACT_FORCE, f"contact force {math.sqrt(f2):.3g} N is above its limit "
                          f"{self.spec.contact_force_max_n:g} N"))
        if oscillating >= 0:
            found.append((Fault.OSCILLATION, self.motion.vibrating(oscillating)))
        if chattering >= 0:
            found.append((Fault.FORCE_OSCILLATION, self.chatter.why(chattering)))
        if self.recheck.verdict is not None:
            found.append((Fault.FORCE_LOOP_GAIN, self.recheck.verdict))
        return found
