"""hil.schedule.next_slot: the loop's rule for the next cycle's start and the slots skipped,
on plain numbers (ns on a grid of period 1000)."""
import pytest

from hil.schedule import next_slot

T = 1000


@pytest.mark.parametrize("done", [0, 500, 1000, 1499, 1500])
def test_a_cycle_done_by_half_a_period_into_the_next_slot_keeps_the_grid(done):
    assert next_slot(0, done, T) == (T, 0)


@pytest.mark.parametrize("done, start, skipped", [
    (1501, 2000, 1),  # just past half a period into the next slot: that slot is skipped
    (1999, 2000, 1),
    (2000, 3000, 2),  # at the boundary itself: still too late for it (late > T/2 again next)
    (2499, 3000, 2),
    (7300, 8000, 7),
])
def test_a_late_cycle_skips_to_the_boundary_after_its_torques(done, start, skipped):
    assert next_slot(0, done, T) == (start, skipped)


def test_the_grid_does_not_drift_whatever_the_lateness():
    t, total = 5 * T, 0
    for done in (5 * T + 200, 6 * T + 1700, 9 * T + 10, 10 * T + 3100):
        t, n = next_slot(t, done, T)
        assert t % T == 0
        total += n
    # 5 -> 6 on time; 6 -> 9 (7 and 8 skipped); 9 -> 10; 10 -> 14 (11, 12, 13 skipped)
    assert (t, total) == (14 * T, 5)


def test_slots_past_the_end_of_a_timed_run_are_not_counted():
    assert next_slot(0, 7300, T, t_end=10 * T) == (8000, 7)  # all before the end
    assert next_slot(0, 7300, T, t_end=4 * T) == (8000, 3)  # slots 1, 2, 3; 4..7 at or past the end
    assert next_slot(0, 7300, T, t_end=3500) == (8000, 3)  # a slot starting before the end counts
    assert next_slot(0, 7300, T, t_end=T) == (8000, 0)
    assert next_slot(0, 7300, T, t_end=0) == (8000, 0)  # (never negative)
