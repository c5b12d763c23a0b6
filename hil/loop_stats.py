"""The control loop's timing statistics: per-cycle wake-up lateness and compute time, phases,
deadline misses, periods skipped, schedule slips and the longest gap between two cycles'
torques; and the run's summary (:class:`LoopSummary`) built from them.

:class:`LoopStats` is fed twice a cycle by the loop (:meth:`LoopStats.wake` at the wake-up,
:meth:`LoopStats.cycle` once the torques are out) with clock readings it is given: it reads no
clock itself, so it runs on synthetic timings as on the loop's.
"""
from __future__ import annotations

import array
from dataclasses import dataclass

import numpy as np

STATS_WINDOW_S = 60.0  # timing percentiles cover the last minute: a daemon's memory stays flat
STATS_TRIM_EVERY = 1024  # the arrays are trimmed on every cycle k that is a multiple of this


@dataclass(frozen=True)
class LoopSummary:
    cycles: int
    duration_s: float
    rate_hz: float
    deadline_misses: int
    overrun_max_us: float
    skipped_periods: int
    wake_late_p50_us: float
    wake_late_p99_us: float
    wake_late_max_us: float
    compute_p50_us: float
    compute_p99_us: float
    records: int
    dropped_records: int
    rejected_frames: int
    missing_frames: int
    setpoints_accepted: int
    setpoints_rejected: int
    setpoints_superseded: int = 0
    schedule_slips: int = 0  # gaps longer than [safety] max_cycle_gap_ms (each latched schedule_slip)
    schedule_gap_max_ms: float = 0.0
    loop_error: str | None = None  # the exception that stopped the loop (a fault), or None


def percentile(a: array.array, p: float) -> float:
    """The ``p``-th percentile of a float64 array, 0.0 for an empty one."""
    return float(np.percentile(np.frombuffer(a, dtype=float), p)) if len(a) else 0.0


class LoopStats:
    """Timing of a loop of period ``period_ns`` at ``rate_hz`` whose drives' watchdog allows
    ``max_gap_ns`` between two torque commands. Counters and maxima are totals over the run;
    the per-cycle arrays keep the last STATS_WINDOW_S (``window_cycles``)."""

    # Phases of a cycle, timed when [loop] phase_timing is on: operator commands + SYNC out, the
    # embedded target's turn, receive + decode the replies, setpoints + smoothing, the law, the
    # safety stage, encode + send the torques. ``record`` (the hand-off) is timed apart.
    PHASES = ("commands_sync", "sim", "receive_decode", "setpoints", "law", "safety", "encode_send")

    def __init__(self, period_ns: int, rate_hz: float, max_gap_ns: int):
        self.period_ns, self.max_gap_ns = period_ns, max_gap_ns
        self.window_cycles = int(STATS_WINDOW_S * rate_hz)
        self.late_us = array.array("d")  # wake-up after the cycle's start [us]
        self.compute_us = array.array("d")  # wake-up to the torques sent [us]
        self.phase_ns = array.array("q")  # PHASES per cycle, in order [ns]
        self.record_ns = array.array("q")  # the recorder hand-off, after the torques are out [ns]
        self.cycles = 0
        self.deadline_misses = 0
        self.overrun_max_us = 0.0  # the largest overrun past a deadline
        self.wake_late_max_us = 0.0
        self.skipped_periods = 0  # schedule slots dropped after a late cycle (hil.schedule)
        self.gap_max_ns = 0  # the longest gap between two cycles' torques
        self.schedule_slips = 0  # gaps longer than max_gap_ns
        self.t_torques = 0  # the clock when the last cycle's torques left [ns]; 0 before the first
        self._gap_carried = 0  # a gap found at the end of the last cycle (see cycle)

    def wake(self, t_wake: int) -> int:
        """The cycle woke at ``t_wake``: the gap since the last cycle's torques (or the last
        cycle's own, when a stall inside it made that longer) if it is longer than
        ``max_gap_ns`` (a schedule slip, counted), else 0."""
        gap = t_wake - self.t_torques if self.t_torques else 0
        if self._gap_carried > gap:  # the last cycle's own torques came that late (a stall inside it)
            gap = self._gap_carried
        self._gap_carried = 0
        if gap > self.gap_max_ns:
            self.gap_max_ns = gap
        if gap > self.max_gap_ns:
            self.schedule_slips += 1
            return gap
        return 0

    def cycle(self, k: int, t_start: int, t_wake: int, t_end: int, slipped: bool) -> tuple:
        """Cycle ``k`` (due at ``t_start``, woken at ``t_wake``, ``slipped`` as :meth:`wake`
        said) sent its torques at ``t_end``. Returns ``(overrun, late_us, compute_us)`` for its
        record: whether the torques left after the period ended, the wake-up's lateness and the
        compute time [us]."""
        last = self.t_torques
        if not slipped and last and t_end - last > self.max_gap_ns:
            # Stopped inside this cycle (after its wake-up, before its torques): the gap is only
            # known now, the torques already out; the next cycle takes it as its own slip.
            self._gap_carried = t_end - last
        self.t_torques = t_end
        overrun = t_end > t_start + self.period_ns
        if overrun:
            self.deadline_misses += 1
            over_us = (t_end - t_start - self.period_ns) / 1e3
            if over_us > self.overrun_max_us:
                self.overrun_max_us = over_us
        late_us = (t_wake - t_start) / 1e3
        compute_us = (t_end - t_wake) / 1e3
        self.late_us.append(late_us)
        if late_us > self.wake_late_max_us:
            self.wake_late_max_us = late_us
        self.compute_us.append(compute_us)
        self.cycles += 1
        if k % STATS_TRIM_EVERY == 0:
            self.trim()
        return overrun, late_us, compute_us

    def phases(self, t_wake, t_sync, t_served, t_decoded, t_setpoints, t_law, t_safety, t_end) -> None:
        """A cycle's phase boundaries (clock readings [ns]) as the durations of PHASES."""
        # One extend of a tuple (~4k instructions less than 7 appends)
        self.phase_ns.extend((t_sync - t_wake, t_served - t_sync, t_decoded - t_served, t_setpoints - t_decoded,
                              t_law - t_setpoints, t_safety - t_law, t_end - t_safety))

    def trim(self) -> None:
        """Keep the per-cycle arrays to the last ``window_cycles`` (they would grow ~80 bytes a
        cycle, ~290 MB an hour at 1 kHz), cut when twice that. Counters and maxima stay totals."""
        cap = self.window_cycles
        for a, width in ((self.late_us, 1), (self.compute_us, 1), (self.record_ns, 1),
                         (self.phase_ns, len(self.PHASES))):
            if len(a) > 2 * cap * width:
                del a[:len(a) - cap * width]

    def phase_percentiles(self, pct=(50, 99)) -> dict:
        """Per phase of the cycle, the given percentiles [us]; ``record`` is the hand-off."""
        out = {}
        if len(self.phase_ns):
            a = np.frombuffer(self.phase_ns, dtype=np.int64).reshape(-1, len(self.PHASES)) / 1e3
            for i, name in enumerate(self.PHASES):
                out[name] = {f"p{p}": float(np.percentile(a[:, i], p)) for p in pct}
        if len(self.record_ns):
            r = np.frombuffer(self.record_ns, dtype=np.int64) / 1e3
            out["record"] = {f"p{p}": float(np.percentile(r, p)) for p in pct}
        return out

    def summary(self, elapsed_s: float, **counts) -> LoopSummary:
        """The run's summary over ``elapsed_s``: these timings and the loop's ``counts`` (the
        LoopSummary fields that are not timing: records, frames, setpoints, loop_error)."""
        return LoopSummary(
            cycles=self.cycles, duration_s=elapsed_s, rate_hz=self.cycles / elapsed_s if elapsed_s > 0 else 0.0,
            deadline_misses=self.deadline_misses, overrun_max_us=self.overrun_max_us,
            skipped_periods=self.skipped_periods,
            wake_late_p50_us=percentile(self.late_us, 50), wake_late_p99_us=percentile(self.late_us, 99),
            wake_late_max_us=self.wake_late_max_us,
            compute_p50_us=percentile(self.compute_us, 50), compute_p99_us=percentile(self.compute_us, 99),
            schedule_slips=self.schedule_slips, schedule_gap_max_ms=self.gap_max_ns / 1e6, **counts)
