"""The loop's one rule for where the next cycle starts: absolute deadlines on a fixed grid.

Cycle k starts at t0 + k·T (no drift: a late cycle does not move the grid). A cycle whose
torques left more than half a period into the next slot makes the next cycle start at the
period boundary after them instead of running cycles back to back; the slots passed over are
counted (never absorbed), those past the end of a timed run not. Plain integers, no clock: the
loop (hil.loop.ControlLoop.run) and the bench's machine floor apply the same rule.
"""
from __future__ import annotations


def next_slot(t_next: int, t_done: int, period: int, t_end: int | None = None) -> tuple[int, int]:
    """The start of the cycle after the one that started at ``t_next`` and whose torques left
    at ``t_done``, and the number of slots skipped to get there. ``period`` [ns] > 0; ``t_end``:
    the end of a timed run (slots from it on are not counted as skipped), None for no end.
    All times in ns on one clock. Returns ``(t_next, skipped)``."""
    t_next += period
    late = t_done - t_next
    if late <= period // 2:
        return t_next, 0
    n = late // period + 1
    skipped = n if t_end is None else min(n, max(0, -(-(t_end - t_next) // period)))
    return t_next + n * period, skipped
