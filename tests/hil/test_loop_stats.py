"""hil.loop_stats.LoopStats on synthetic timings (ns, no clock): deadline misses and their size,
schedule slips (between cycles and inside one), the longest gap, the window the arrays keep,
percentiles, phases and the frozen summary."""
import dataclasses

import pytest

from hil.loop_stats import STATS_TRIM_EVERY, LoopStats, LoopSummary

T = 1_000_000  # 1 kHz
GAP = 20_000_000  # the drives' watchdog: 20 ms


def run(stats, cycles):
    """(k, t_start, wake after start, torques after start) -> what each cycle() returned."""
    out = []
    for k, t0, wake, done in cycles:
        slipped = stats.wake(t0 + wake) > 0
        out.append((slipped, *stats.cycle(k, t0, t0 + wake, t0 + done, slipped)))
    return out


def counts(**kw):
    return {"records": 0, "dropped_records": 0, "rejected_frames": 0, "missing_frames": 0,
            "setpoints_accepted": 0, "setpoints_rejected": 0, **kw}


def test_misses_lateness_and_compute_time_per_cycle():
    stats = LoopStats(T, 1000.0, GAP)
    got = run(stats, [(0, 10 * T, 5_000, 300_000), (1, 11 * T, 2_000, 1_250_000), (2, 12 * T, 400_000, 1_000_000),
                      (3, 13 * T, 1_000, 1_100_000)])
    assert got == [(False, False, 5.0, 295.0), (False, True, 2.0, 1248.0), (False, False, 400.0, 600.0),
                   (False, True, 1.0, 1099.0)]
    assert (stats.cycles, stats.deadline_misses, stats.overrun_max_us, stats.wake_late_max_us) == (4, 2, 250.0, 400.0)
    assert list(stats.late_us) == [5.0, 2.0, 400.0, 1.0] and list(stats.compute_us) == [295.0, 1248.0, 600.0, 1099.0]
    assert stats.t_torques == 13 * T + 1_100_000
    # the longest gap from a cycle's torques to the next wake-up: 10.3 ms -> 11.002 ms
    assert stats.gap_max_ns == 702_000
    assert stats.schedule_slips == 0


def test_gaps_are_measured_from_the_last_torques_to_the_wake_up():
    stats = LoopStats(T, 1000.0, GAP)
    assert stats.wake(5 * T) == 0 and stats.gap_max_ns == 0  # no torques before the first cycle
    stats.cycle(0, 5 * T, 5 * T, 5 * T + 300_000, False)
    assert stats.wake(6 * T + 100_000) == 0  # 0.8 ms
    assert stats.gap_max_ns == 800_000
    stats.cycle(1, 6 * T, 6 * T + 100_000, 6 * T + 400_000, False)
    assert stats.wake(30 * T) == 30 * T - (6 * T + 400_000)  # 23.6 ms > 20 ms: a slip, its size
    assert (stats.schedule_slips, stats.gap_max_ns) == (1, 23_600_000)
    stats.cycle(24, 30 * T, 30 * T, 30 * T + 200_000, True)
    assert stats.wake(31 * T) == 0 and stats.schedule_slips == 1


def test_a_stall_inside_a_cycle_is_the_next_cycles_slip():
    """A cycle that woke in time but whose torques left 25 ms after the last ones: known only
    once its torques are out, so the next cycle's wake-up reports it."""
    stats = LoopStats(T, 1000.0, GAP)
    stats.cycle(0, 0, 0, 300_000, False)
    assert stats.wake(T) == 0
    stats.cycle(1, T, T, 25_300_000, False)  # 25 ms since the last torques
    assert stats.schedule_slips == 0
    assert stats.wake(26 * T) == 25_000_000  # the carried gap is longer than the 0.7 ms since
    assert (stats.schedule_slips, stats.gap_max_ns) == (1, 25_000_000)
    stats.cycle(26, 26 * T, 26 * T, 26 * T + 300_000, True)
    assert stats.wake(27 * T) == 0 and stats.schedule_slips == 1  # carried once only


def test_a_slipped_cycle_does_not_carry_its_gap_again():
    stats = LoopStats(T, 1000.0, GAP)
    stats.cycle(0, 0, 0, 300_000, False)
    gap = stats.wake(30 * T)
    assert gap > GAP
    stats.cycle(30, 30 * T, 30 * T, 30 * T + 200_000, True)  # (its torques 29.9 ms after the last)
    assert stats.wake(31 * T) == 0 and stats.schedule_slips == 1


def test_the_arrays_keep_the_window_and_the_totals_the_run():
    stats = LoopStats(T, 1000.0, GAP)
    stats.window_cycles = 100
    for k in range(3 * STATS_TRIM_EVERY + 1):
        t0 = k * T
        stats.wake(t0 + k % 50)
        stats.cycle(k, t0, t0 + (k % 50) * 1000, t0 + 500_000, False)
        stats.phases(*(t0 + 10_000 * i for i in range(8)))
        stats.record_ns.append(k)
    assert stats.cycles == 3 * STATS_TRIM_EVERY + 1
    # trimmed in the last cycle(), before that cycle's phases and hand-off time came in
    assert len(stats.late_us) == len(stats.compute_us) == 100
    assert len(stats.phase_ns) == 101 * len(stats.PHASES)
    assert list(stats.record_ns) == list(range(3 * STATS_TRIM_EVERY - 100, 3 * STATS_TRIM_EVERY + 1))
    assert stats.wake_late_max_us == 49.0  # over the run


def test_percentiles_phases_and_the_summary():
    stats = LoopStats(T, 1000.0, GAP)
    for k in range(101):
        t0 = k * T
        stats.wake(t0 + k * 1000)
        stats.cycle(k, t0, t0 + k * 1000, t0 + k * 1000 + 200_000 + k * 1000, False)
        stats.phases(t0, t0 + 1000, t0 + 1000, t0 + 3000 + k, t0 + 4000 + k, t0 + 9000 + k, t0 + 9500 + k,
                     t0 + 20_000 + k)
    ph = stats.phase_percentiles()
    assert list(ph) == list(stats.PHASES)
    assert ph["commands_sync"] == {"p50": 1.0, "p99": 1.0} and ph["sim"] == {"p50": 0.0, "p99": 0.0}
    assert ph["receive_decode"]["p50"] == pytest.approx(2.05) and ph["law"]["p50"] == 5.0
    assert "record" not in ph
    stats.record_ns.extend(range(1000, 3001, 20))
    assert stats.phase_percentiles(pct=(50,))["record"] == {"p50": 2.0}
    s = stats.summary(0.2, **counts(records=101))
    assert isinstance(s, LoopSummary)
    assert (s.cycles, s.rate_hz, s.deadline_misses, s.skipped_periods, s.records) == (101, 505.0, 0, 0, 101)
    assert (s.wake_late_p50_us, s.wake_late_p99_us, s.wake_late_max_us) == (50.0, 99.0, 100.0)
    assert (s.compute_p50_us, s.compute_p99_us) == (250.0, 299.0)
    with pytest.raises(dataclasses.FrozenInstanceError):
        s.cycles = 0
    empty = LoopStats(T, 1000.0, GAP).summary(0.0, **counts())
    assert (empty.rate_hz, empty.wake_late_p99_us, empty.compute_p50_us, empty.schedule_gap_max_ms) == (0.0,) * 4
