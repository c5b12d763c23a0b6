"""Real-time settings are applied where permitted and reported either way, never assumed."""
import os

from hil import rt


def test_every_setting_is_reported_as_applied_or_refused():
    report = rt.apply(cpu=None, fifo_priority=0, lock_memory=False, helpers=None, cpu_latency_us=0)
    try:
        text = " | ".join(report.applied + report.refused)
        assert "gc.freeze" in report.applied
        assert "cpu_dma_latency 0 us" in text  # applied as root, refused with a reason otherwise
        assert "CPU affinity" in text or "pinned" in text
    finally:
        rt.restore()


def test_pinning_moves_other_threads_and_the_helper_processes_off_the_loop_cpu():
    import subprocess
    import threading

    cpus = sorted(os.sched_getaffinity(0))
    stop = threading.Event()
    other = threading.Thread(target=stop.wait)
    other.start()
    helper = subprocess.Popen(["sleep", "60"])  # (as the MCAP writer and the live view are)
    before = os.sched_getaffinity(0)
    try:
        if len(cpus) < 2:
            report = rt.apply(rt.loop_cpu(None), 0, False, None)
            assert any("CPU affinity" in r for r in report.refused)
            return
        report = rt.apply(rt.loop_cpu(None), 0, False, {"MCAP writer": None, "live view": helper.pid})
        assert os.sched_getaffinity(0) == {cpus[-1]}
        assert os.sched_getaffinity(other.native_id) == set(cpus[:-1])
        assert os.sched_getaffinity(helper.pid) == set(cpus[:-1])
        assert any("other thread(s) moved" in a for a in report.applied)
        assert f"live view process moved to CPUs {cpus[:-1]}" in report.applied
        assert not any("MCAP writer" in a for a in report.applied)  # (none here: nothing to move)
        rt.restore()
        assert os.sched_getaffinity(0) == before  # a second run can pin again
        assert os.sched_getaffinity(other.native_id) == before
    finally:
        rt.restore()
        os.sched_setaffinity(0, before)
        stop.set()
        other.join()
        helper.kill()
        helper.wait()


def test_restore_gives_the_thread_back_its_scheduling_policy():
    before = os.sched_getscheduler(0), os.sched_getparam(0).sched_priority
    report = rt.apply(cpu=None, fifo_priority=10, lock_memory=False, helpers=None)
    try:
        if "SCHED_FIFO priority 10" in report.applied:
            assert os.sched_getscheduler(0) == os.SCHED_FIFO
        else:  # not root: refused, and said so
            assert any("SCHED_FIFO priority 10" in r for r in report.refused)
    finally:
        rt.restore()
    assert (os.sched_getscheduler(0), os.sched_getparam(0).sched_priority) == before
