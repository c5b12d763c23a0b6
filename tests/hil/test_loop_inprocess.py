"""The loop with the sim target in-process: lockstep, every cycle recorded, bit-exact replay."""
from pathlib import Path

import numpy as np
import pytest
from conftest import WAIT_S, run_cycles, steady

from drivers.cycle_frames import CycleCodec
from drivers.protocol import Protocol
from hil.replay import verify
from hil.service import Service
from hil.zenoh_io import SetpointPublisher
from logs.reader import iter_cycles, iter_frames, iter_messages
from logs.schema import TOPIC_SETPOINT


def run_with(cfg, path, setpoints, cycles):
    """Start the service, publish ``setpoints`` from a second Zenoh session, run until every one
    has its verdict and ``cycles`` cycles since, stop. Returns the loop's summary and the service
    (closed). (Counted in cycles: the embedded target is lockstep, so the same cycles whatever
    this machine's load; Zenoh delivers the setpoints when it does.)"""
    cfg = steady(cfg)
    service = Service(cfg, path)
    pub = SetpointPublisher(cfg.robot.name, cfg.zenoh.listen)
    taken = []

    def verdicts(loop):
        if not taken and loop.setpoints_accepted + loop.setpoints_rejected == len(setpoints):
            taken.append(loop.cycles)

    def settled(loop):
        """every setpoint's verdict, and the cycles after it"""
        return bool(taken) and loop.cycles >= taken[0] + cycles

    try:
        assert pub.wait_for_subscriber(WAIT_S), "publisher never matched the loop's subscriber"
        service.loop.startup()
        for sp in setpoints:
            pub.put(sp)
        summary = run_cycles(service.loop, cycles, until=settled, hook=verdicts)
        service.loop.shutdown()
    finally:
        pub.close()
        service.close()
    return summary, service


@pytest.fixture(scope="module")
def ran(module_embedded_cfg, tmp_path_factory):
    """1500 cycles at 1 kHz after the setpoints published from a second Zenoh session got their
    verdicts; one run that the tests below only read."""
    cfg = module_embedded_cfg
    path = tmp_path_factory.mktemp("ran") / "run.mcap"
    summary, service = run_with(cfg, path, [
        {"x0": [0.5, 0.35], "K": 400.0, "B": 40.0},
        {"K": [[400.0, 1.0], [0.0, 400.0]]},  # refused: not symmetric
    ], 1500)
    return cfg, path, summary, service.writer_counts, service.loop.sender


def test_the_loops_sender_puts_only_its_own_frames_on_the_bus(ran):
    """The controller's sender is allow-listed to the codec's frames (SYNC, torque, NMT), and a
    whole run (start-up, cycles, shutdown) sent nothing it refused."""
    cfg, *_, sender = ran
    codec = CycleCodec(Protocol(cfg.robot.n_joints), fd=cfg.bus.fd)
    assert sender.allowed_ids == codec.tx_ids()
    assert sender.refused == 0 and sender.sent > 1000


def test_every_cycle_is_recorded_once_in_order(ran):
    cfg, path, summary, counts = ran[:4]
    cycles = [r["cycle"] for r in iter_cycles(path)]
    # (how many 1 ms slots were skipped after a late cycle is this machine's: tests/hil/test_schedule.py
    # counts them on a simulated clock)
    assert summary.cycles > 1500
    assert cycles == list(range(summary.cycles))
    assert counts["cycles"] == summary.cycles and counts["dropped"] == 0
    # Every overrun the loop counted is in the log, and no other.
    overruns = sum(r["overrun"] for r in iter_cycles(path))
    assert overruns == summary.deadline_misses


def test_setpoints_are_recorded_with_their_verdict(ran):
    cfg, path, summary, _ = ran[:4]
    verdicts = [m for _t, m in iter_messages(path, TOPIC_SETPOINT)]
    assert [v["accepted"] for v in verdicts] == [True, False]
    assert "symmetric" in verdicts[1]["error"]
    assert summary.setpoints_accepted == 1 and summary.setpoints_rejected == 1


def test_end_point_tracks_x0_in_free_space(ran):
    cfg, path, _, _ = ran[:4]
    last = list(iter_cycles(path))[-1]
    np.testing.assert_allclose(last["x0"], [0.5, 0.35])
    np.testing.assert_allclose(last["x"], last["x0"], atol=2e-3)  # gravity compensated, at rest
    np.testing.assert_allclose(last["K"], 400.0 * np.eye(2))


def test_can_frames_are_logged_both_ways_and_decode(ran):
    from drivers.protocol import Protocol

    cfg, path, summary, counts = ran[:4]
    proto = Protocol(2)
    frames = [m for _t, m in iter_frames(path)]
    assert counts["frames"] == len(frames)
    tx = [f for f in frames if f["dir"] == "tx"]
    rx = [f for f in frames if f["dir"] == "rx"]
    # Per cycle: SYNC + 2 torques out, 2 joint states + 2 F/T halves in.
    assert len(tx) >= 3 * summary.cycles and len(rx) >= 4 * summary.cycles
    for f in frames[:200]:
        proto.decode(f["id"], bytes(f["data"]))


def test_replay_reproduces_torques_bit_exactly(ran):
    cfg, path, summary, _ = ran[:4]
    result = verify(path)
    assert result["cycles"] == summary.cycles
    assert result["max_abs_torque_diff"] == 0.0 and result["bit_exact"]


def test_replay_reports_the_first_differing_cycle(ran, tmp_path):
    """Tamper with the recorded config (stiffer arm mass): replay must notice and say where."""
    from mcap.reader import make_reader
    from mcap.writer import Writer

    cfg, path, _, _ = ran[:4]
    out = tmp_path / "tampered.mcap"
    with open(path, "rb") as f_in, open(out, "wb") as f_out:
        reader = make_reader(f_in)
        w = Writer(f_out)
        w.start()
        for meta in reader.iter_metadata():
            data = dict(meta.metadata)
            if meta.name == "config":
                data["toml"] = data["toml"].replace("masses_kg = [2.0, 1.5]", "masses_kg = [2.0, 1.6]")
            w.add_metadata(meta.name, data)
        channels = {}
        for schema, channel, message in reader.iter_messages():
            if channel.id not in channels:
                sid = w.register_schema(schema.name, schema.encoding, schema.data)
                channels[channel.id] = w.register_channel(channel.topic, channel.message_encoding, sid)
            w.add_message(channels[channel.id], message.log_time, message.data, message.publish_time)
        w.finish()
    result = verify(out)
    assert not result["ok"] and result["first_differing_cycle"] == 0
    assert result["max_abs_torque_diff"] > 0.1


def test_inertia_shaping_law_in_the_loop_tracks_and_replays(embedded_cfg, tmp_path):
    cfg = embedded_cfg
    path = tmp_path / "inertia.mcap"
    _summary, service = run_with(cfg, path, [
        {"law": "inertia", "M": 1.5, "x0": [0.5, 0.35], "K": 300.0, "B": 40.0},
    ], 1500)
    recs = list(iter_cycles(path))
    laws = [r["law"] for r in recs]
    assert set(laws) <= {0, 1} and laws[-1] == 1  # the setpoint switched the law to inertia shaping
    last = recs[-1]
    np.testing.assert_allclose(last["M"], 1.5 * np.eye(2))
    np.testing.assert_allclose(last["x"], [0.5, 0.35], atol=3e-3)
    assert any(abs(v) > 0 for r in recs[-50:] for v in r["tau_dynamics"])
    result = verify(path)
    assert result["bit_exact"], result


def test_a_stale_moving_stream_holds_the_last_pose(embedded_cfg, tmp_path):
    cfg = embedded_cfg
    path = tmp_path / "stale.mcap"
    _summary, service = run_with(cfg, path, [
        {"x0": [0.5, 0.4], "v0": [0.05, 0.0]},  # then silence
    ], 1000)
    from logs.schema import TOPIC_LOG, event_kind

    events = [m for _t, m in iter_messages(path, TOPIC_LOG) if event_kind(m) == "setpoint_stale"]
    assert len(events) == 1 and events[0]["name"] == "hil.operator"
    assert events[0]["message"].startswith("setpoint_stale: no setpoint for ")
    assert "holding the last pose" in events[0]["message"]
    recs = list(iter_cycles(path))
    assert recs[-1]["v0"] == [0.0, 0.0]
    np.testing.assert_allclose(recs[-1]["x0"], recs[-100]["x0"])  # X0 no longer moves


@pytest.mark.parametrize("law", ["stiffness", "inertia"])
def test_feed_forward_wrench_shifts_the_equilibrium_by_k_inverse_f(embedded_cfg, tmp_path, law):
    """At rest in free space with gravity compensated, K (X0 - X) + F_ff = 0: X = X0 + F_ff / K."""
    cfg = embedded_cfg
    path = tmp_path / f"wrench-{law}.mcap"
    _summary, service = run_with(cfg, path, [
        {"x0": [0.5, 0.35], "K": 400.0, "B": 40.0, "M": 1.5, "law": law, "wrench": [8.0, -4.0]},
    ], 2000)
    last = list(iter_cycles(path))[-1]
    np.testing.assert_allclose(last["wrench"], [8.0, -4.0])
    np.testing.assert_allclose(last["x"], [0.5 + 8.0 / 400.0, 0.35 - 4.0 / 400.0], atol=1.5e-3)
    assert verify(path)["bit_exact"]


def three_link_cfg(embedded_cfg):
    """The shipped redundant planar 3-link config on this test's port and channel."""
    import dataclasses

    from hil.config import load_config

    cfg = load_config(Path(__file__).parent.parent.parent / "hil" / "configs" / "planar3-embedded.toml")
    return dataclasses.replace(cfg, zenoh=embedded_cfg.zenoh, loop=embedded_cfg.loop,
                               bus=dataclasses.replace(cfg.bus, channel=embedded_cfg.bus.channel + "-3"))


def test_null_space_posture_moves_joints_without_moving_the_end_point(embedded_cfg, tmp_path):
    cfg = three_link_cfg(embedded_cfg)
    path = tmp_path / "posture.mcap"
    from hil.controller import build_model

    x_start = build_model(cfg).endpoint(np.array(cfg.robot.q_init_rad))
    _summary, service = run_with(cfg, path, [
        {"x0": x_start.tolist(), "K": 800.0, "B": 60.0, "posture": [0.6, 0.6, 0.6],
         "posture_stiffness": 4.0, "posture_damping": 0.8},
    ], 2000)
    recs = list(iter_cycles(path))
    q0, q1 = np.array(recs[0]["q"]), np.array(recs[-1]["q"])
    target = np.array([0.6, 0.6, 0.6])

    def null_error(q):
        """The posture error along the self-motion direction (the null space of J)."""
        J = service.model.kinematics(q, np.zeros(3)).J
        n = np.linalg.svd(J)[2][-1]
        return abs(float(n @ (target - q)))

    # The self-motion removes the part of the posture error it can reach...
    assert null_error(q1) < 0.1 * null_error(q0)
    assert np.linalg.norm(q1 - q0) > 0.05
    # ...while the end-point stays where it is held (within the spring's sag of the motion).
    np.testing.assert_allclose(recs[-1]["x"], x_start, atol=3e-3)
    assert max(abs(v) for v in recs[-1]["tau_posture"]) > 0
    assert verify(path)["bit_exact"]


def test_state_events_schema_and_liveliness_over_zenoh(embedded_cfg, tmp_path):
    import json as _json

    import zenoh

    from hil.client import HilClient
    from hil.zenoh_io import session_config

    cfg = steady(embedded_cfg)
    service = Service(cfg, None)
    watcher = zenoh.open(session_config(connect=cfg.zenoh.listen))
    states, events = [], []
    subs = [watcher.declare_subscriber(f"hil/{cfg.robot.name}/state", lambda s: states.append(s.payload.to_bytes())),
            watcher.declare_subscriber(f"hil/{cfg.robot.name}/events", lambda s: events.append(s.payload.to_bytes()))]
    client = HilClient(cfg.robot.name, cfg.zenoh.listen)

    def heard(_loop):
        """the schema's reply, 10 states and the refusal's event"""
        return "schema" in got and len(states) >= 10 and any(b"setpoint_refused" in e for e in events)

    try:
        assert client.wait_for_robot(WAIT_S)
        alive = list(watcher.liveliness().get(f"hil/{cfg.robot.name}/alive", timeout=WAIT_S))
        assert any(r.ok is not None for r in alive), "no liveliness token hil/<robot>/alive"
        import threading

        service.loop.startup()
        client.stream({"K": [[300.0, 5.0], [0.0, 300.0]]})  # refused: goes to the events topic
        got = {}
        asker = threading.Thread(target=lambda: got.update(schema=client.schema(timeout_s=WAIT_S)))
        asker.start()  # answered by the running loop
        run_cycles(service.loop, 700, until=heard)
        asker.join(WAIT_S)
        service.loop.shutdown()
        schema = got["schema"]
    finally:
        client.close()
        for s in subs:
            s.undeclare()
        watcher.close()
        service.close()
    assert len(states) >= 10  # decimated telemetry, ~50 Hz
    st = _json.loads(states[-1])
    assert {"q", "x", "x0", "f_int", "tau", "stop_category"} <= set(st)
    refused = [ev for ev in map(_json.loads, events) if ev["kind"] == "setpoint_refused"]
    assert refused and "must be symmetric" in refused[0]["message"]
    # The same record as on /hil/log (name: the component, message: "<kind>: <text>").
    assert refused[0]["name"] == "hil.operator" and refused[0]["message"].startswith("setpoint_refused: ")
    assert schema["title"] == "hil setpoint" and "K" in schema["properties"]


def test_without_phase_timing_every_cycle_is_still_timed_recorded_and_replays(embedded_cfg, tmp_path):
    """[loop] phase_timing = false (the vcan config: in User-Mode Linux each clock read is a
    system call): no per-phase figures, but wake-up, compute, overruns, the record and the frames'
    times are all still there."""
    import dataclasses

    cfg = dataclasses.replace(embedded_cfg, loop=dataclasses.replace(embedded_cfg.loop, phase_timing=False))
    path = tmp_path / "untimed.mcap"
    summary, service = run_with(cfg, path, [{"x0": [0.5, 0.35]}], 500)
    assert len(service.loop.stats.phase_ns) == 0
    assert "law" not in service.loop.stats.phase_percentiles()
    recs = list(iter_cycles(path))
    assert len(recs) == summary.cycles > 500 and summary.compute_p50_us > 0
    assert all(r["compute_us"] > 0 for r in recs)
    tx = [m for _t, m in iter_frames(path) if m["dir"] == "tx"]
    t_mono = {r["cycle"]: r["t_mono_ns"] for r in recs}
    assert len(tx) >= 3 * len(recs) and all(m["t_ns"] > 0 for m in tx)
    assert verify(path)["bit_exact"]
    assert all(t > 0 for t in t_mono.values())  # cycles carry their schedule times


def test_a_setpoint_that_arrives_after_sync_is_in_that_cycles_torques(embedded_cfg, tmp_path):
    """Setpoints are polled after the replies are in, just before the law: one that arrives
    while SYNC is out (here: during the embedded target's turn) is taken in the same cycle."""
    import time

    from hil.setpoint import parse_setpoint
    from hil.zenoh_io import SetpointMessage

    service = Service(embedded_cfg, tmp_path / "late.mcap")
    loop = service.loop
    try:
        loop.startup()
        target = loop.embedded[0]
        serve, poll = target.serve, loop.operator.io.poll
        req = parse_setpoint(b'{"x0": [0.5, 0.35]}', embedded_cfg.limits, 2, embedded_cfg.robot.n_joints)
        waiting = []

        def serve_then_publish(bus):  # the setpoint "arrives" during the target's turn
            n = serve(bus)
            waiting.append(SetpointMessage(time.time_ns(), "test", req, None, "{}"))
            return n

        def poll_arrived(*limits):
            out = poll(*limits) + waiting
            waiting.clear()
            return out

        target.serve, loop.operator.io.poll = serve_then_publish, poll_arrived
        loop.cycle(0, time.monotonic_ns())
        assert loop.setpoints_accepted == 1, "the setpoint was not taken in the cycle it arrived in"
        np.testing.assert_array_equal(loop.smoother.target.x0, [0.5, 0.35])
        target.serve, loop.operator.io.poll = serve, poll
        loop.shutdown()
    finally:
        service.close()



def test_a_setpoint_that_arrives_while_the_loop_waits_is_taken_before_the_cycle(embedded_cfg, tmp_path, monkeypatch):
    """Setpoints are also polled in the wait's spin, every EARLY_POLL_EVERY_NS until
    EARLY_POLL_GUARD_US before the deadline (so a verdict never delays the wake-up): one that
    arrived while the loop slept is validated and taken before the cycle starts. (On a clock
    that advances 7 us a read: the spin's decisions, not this machine's timing.)"""
    import time

    from hil import loop as loop_module
    from hil.setpoint import parse_setpoint
    from hil.zenoh_io import SetpointMessage

    service = Service(embedded_cfg, tmp_path / "early.mcap")
    loop = service.loop
    assert loop.spin_ns > loop_module.EARLY_POLL_GUARD_NS and loop.early_poll_ns == loop_module.EARLY_POLL_GUARD_NS
    try:
        loop.startup()
        req = parse_setpoint(b'{"x0": [0.5, 0.35]}', embedded_cfg.limits, 2, embedded_cfg.robot.n_joints)
        now = [10**12]

        def clock():
            now[0] += 7_000
            return now[0]

        polls = []

        def poll(*_limits):
            polls.append(now[0])
            return [SetpointMessage(time.time_ns(), "test", req, None, "{}")] if len(polls) == 1 else []

        monkeypatch.setattr(loop.operator.io, "poll", poll)
        monkeypatch.setattr(loop_module.time, "monotonic_ns", clock)
        t_next = now[0] + loop.spin_ns
        loop._spin_polling(t_next)
        monkeypatch.undo()
        assert now[0] >= t_next  # the spin ends at the deadline
        stop = t_next - loop_module.EARLY_POLL_GUARD_NS
        assert len(polls) >= 3 and all(t < stop for t in polls)
        assert polls[-1] >= stop - loop_module.EARLY_POLL_EVERY_NS - 14_000  # (two clock reads a poll)
        assert all(b - a >= loop_module.EARLY_POLL_EVERY_NS for a, b in zip(polls, polls[1:]))
        assert loop.setpoints_accepted == 1  # taken in the wait, before the cycle
        np.testing.assert_array_equal(loop.smoother.target.x0, [0.5, 0.35])
        loop.shutdown()
    finally:
        service.close()
