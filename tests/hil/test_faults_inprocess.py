"""Fault reactions end to end in-process: the sim goes silent, the loop stops the arm, and
the operator recovers it over Zenoh with reset_fault and enable."""
import threading

import numpy as np
from conftest import WAIT_S, run_cycles, steady

from hil.client import HilClient
from hil.replay import verify
from hil.service import Service
from logs.reader import iter_cycles, iter_messages
from logs.schema import TOPIC_LOG, event_kind


def test_silent_target_ramps_down_disables_and_recovers_on_command(embedded_cfg, tmp_path):
    """Cycles 500-899 the drives do not answer SYNC; then the operator's commands, answered by
    the running loop, and 1000 cycles more. (Counted in cycles, the lockstep target's time; the
    commands take what Zenoh takes on this machine.)"""
    cfg = steady(embedded_cfg)
    path = tmp_path / "fault.mcap"
    service = Service(cfg, path)
    target, _bus = service.embedded
    real_handle = target.handle
    silent = {"on": False}

    def handle(msg):
        replies = real_handle(msg)
        return [] if silent["on"] else replies

    target.handle = handle
    replies = {}
    client = HilClient(cfg.robot.name, cfg.zenoh.listen)
    answering = threading.Event()  # the drives answer again: the operator's turn
    commanded = []  # the cycle the operator's last reply came back at

    def script(loop):
        silent["on"] = 500 <= loop.cycles < 900  # the drives stop answering SYNC for 400 cycles
        if loop.cycles == 1000:
            answering.set()

    def recovered(loop):
        """the operator's commands, then 1000 cycles"""
        if replies.get("status") is not None and not commanded:
            commanded.append(loop.cycles)
        return bool(commanded) and loop.cycles >= commanded[0] + 1000

    def operator():
        if not answering.wait(WAIT_S):
            return
        replies["enable_while_latched"] = client.command("enable", timeout_s=WAIT_S)
        replies["reset"] = client.command("reset_fault", timeout_s=WAIT_S)
        replies["enable"] = client.command("enable", timeout_s=WAIT_S)
        replies["status"] = client.command("status", timeout_s=WAIT_S)

    try:
        assert client.wait_for_robot(WAIT_S)
        service.loop.startup()
        th = threading.Thread(target=operator)
        th.start()
        run_cycles(service.loop, 1000, until=recovered, hook=script)
        th.join(WAIT_S)
        service.loop.shutdown()
    finally:
        client.close()
        service.close()

    assert replies["enable_while_latched"]["ok"] is False
    assert "reset_fault" in replies["enable_while_latched"]["error"]
    assert replies["reset"]["ok"] is True, replies["reset"]
    assert replies["enable"]["ok"] is True, replies["enable"]
    assert replies["status"]["latched_faults"] == {} and replies["status"]["enabled"] is True

    recs = list(iter_cycles(path))
    cats = np.array([r["stop_category"] for r in recs])
    first = int(np.argmax(cats == 1))
    assert cats[first] == 1 and first > 100 and np.all(cats[:first] == -1)  # stale -> category 1
    ramp = np.array([r["tau_limited"] for r in recs[first:first + 250]])
    assert np.all(ramp[-1] == 0.0)
    assert cats[-1] == -1 and np.any(np.array(recs[-1]["tau_limited"]) != 0.0)  # running again
    logged = [m for _t, m in iter_messages(path, TOPIC_LOG)]
    faults = [m for m in logged if event_kind(m) == "stale_state"]
    assert faults and faults[0]["name"] == "hil.safety" and faults[0]["level"] == 4
    assert faults[0]["message"].startswith("stale_state: no valid joint state")
    resets = [m for m in logged if event_kind(m) == "reset_fault"]
    assert resets and resets[0]["name"] == "hil.operator"
    assert resets[0]["message"].startswith("reset_fault: cleared stale_state")  # not doubled
    # The stateful safety stage replays bit-exactly over the recorded health and commands.
    result = verify(path)
    assert result["bit_exact"], result


def _service_with_target_version(embedded_cfg, version_at_start):
    import dataclasses

    service = Service(embedded_cfg, None)
    target, _bus = service.embedded
    target.spec = dataclasses.replace(target.spec, protocol_version=version_at_start)
    return service, target


def test_a_drive_of_another_protocol_version_is_refused_at_startup(embedded_cfg):
    import pytest

    from hil.errors import StartupError

    service, _target = _service_with_target_version(embedded_cfg, 2)
    try:
        with pytest.raises(StartupError, match="joint 1: protocol version 2.*speaks protocol version 1"):
            service.loop.startup()
    finally:
        service.loop.unprepare()
        service.close()


def test_a_drive_swapped_while_running_is_a_latched_drive_fault_not_a_crash(embedded_cfg):
    import dataclasses

    from hil.safety import Fault

    service, target = _service_with_target_version(embedded_cfg, 1)
    try:
        service.loop.startup()
        run_cycles(service.loop, 200)
        target.spec = dataclasses.replace(target.spec, protocol_version=2)  # the next heartbeat says 2
        summary = run_cycles(service.loop, 300)
        service.loop.shutdown()
    finally:
        service.close()
    assert summary.cycles > 0
    assert Fault.DRIVE_FAULT in service.loop.safety.latched
    assert any("now speaks protocol version 2" in e.message for e in service.loop.operator.events)


def test_timing_statistics_stay_bounded_in_a_long_run(embedded_cfg):
    import time

    from hil.loop_stats import STATS_TRIM_EVERY

    service = Service(embedded_cfg, None)
    loop = service.loop
    try:
        loop.startup()
        loop.stats.window_cycles = 100
        for k in range(3 * STATS_TRIM_EVERY + 1):
            loop.cycle(k, time.monotonic_ns())
        loop.shutdown()
    finally:
        loop.unprepare()
        service.close()
    stats = loop.stats
    bound = 2 * stats.window_cycles + STATS_TRIM_EVERY
    assert stats.cycles == 3 * STATS_TRIM_EVERY + 1
    assert len(stats.late_us) <= bound and len(stats.compute_us) <= bound
    assert len(stats.phase_ns) <= bound * len(stats.PHASES)
    assert loop.summary(1.0).wake_late_max_us >= max(stats.late_us)  # the maximum is over the run


def test_a_saturated_ft_sample_is_an_overload_fault_held_and_replayed(embedded_cfg, tmp_path):
    """The sim's F/T saturates for 5 cycles (a force beyond its range): the cycle's health says
    so (recorded), ft_overload latches with its reaction (hold), the law's torque no longer goes
    out, and replay reproduces it bit for bit."""
    from hil.safety import Fault
    from logs.schema import HEALTH_FT_SATURATED
    from sim_target.faults import FaultInjector, FaultSpec

    path = tmp_path / "ft.mcap"
    service = Service(steady(embedded_cfg), path)
    target, _bus = service.embedded
    target.faults = FaultInjector((FaultSpec("ft_saturate", start_cycle=300, cycles=5),), service.protocol)
    try:
        service.loop.startup()
        run_cycles(service.loop, 600)
        service.loop.shutdown()
    finally:
        service.close()
    latched = service.loop.safety.latched
    assert Fault.FT_OVERLOAD in latched and "end of its range" in latched[Fault.FT_OVERLOAD], latched
    recs = list(iter_cycles(path))
    first = next(i for i, r in enumerate(recs) if r["health"] & HEALTH_FT_SATURATED)
    assert all(r["stop_category"] == 2 for r in recs[first:]), "expected the hold from the first saturated sample"
    kinds = [event_kind(m) for _t, m in iter_messages(path, TOPIC_LOG)]
    assert "ft_overload" in kinds, kinds
    assert verify(path)["bit_exact"]
