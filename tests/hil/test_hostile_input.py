"""Hostile input from the network (issue 23): no payload and no message rate may stop the loop.

The loop runs with the embedded lockstep sim; peers are second Zenoh sessions on loopback."""
import dataclasses
import json
import threading
import time

import numpy as np
import pytest
import zenoh
from conftest import WAIT_S, run_cycles

from hil.client import HilClient
from hil.config import ConfigError, embedded_default_text, parse_config
from hil.replay import verify
from hil.service import Service
from hil.intake import verdict
from hil.operator import NullOperatorIO
from hil.setpoint import parse_setpoint
from hil.zenoh_io import SetpointMessage, ZenohLink, key, session_config, wait_for_subscriber
from logs.reader import iter_cycles, iter_messages
from logs.schema import HEALTH_SCHEDULE_SLIP, TOPIC_LOG, TOPIC_SETPOINT, Fault, event_kind

NESTED = b'{"x0":' + b"[" * 5000 + b"]" * 5000 + b"}"  # the payload of the issue


class Peer:
    """A second Zenoh session that puts raw bytes on the robot's setpoint key."""

    def __init__(self, cfg):
        self.session = zenoh.open(session_config(connect=cfg.zenoh.listen))
        self.pub = self.session.declare_publisher(key(cfg.robot.name, "setpoint"))
        assert wait_for_subscriber(self.pub, WAIT_S), "the peer never matched the loop's subscriber"

    def close(self):
        self.pub.undeclare()
        self.session.close()


def _events(path, kind):
    return [m for _t, m in iter_messages(path, TOPIC_LOG) if event_kind(m) == kind]


def test_the_nested_payload_of_the_issue_is_refused_and_the_loop_runs_on(embedded_cfg, tmp_path):
    """json.loads of it raised RecursionError in the operator's record step, which left the loop
    (and again in shutdown): the daemon exited with a traceback."""
    path = tmp_path / "nested.mcap"
    service = Service(embedded_cfg, path)
    peer = Peer(embedded_cfg)
    try:
        service.loop.startup()
        peer.pub.put(NESTED)
        peer.pub.put(b'{"x0": [0.5, 0.35]}')

        def both(loop):
            """both setpoints' verdicts"""
            return loop.setpoints_accepted + loop.setpoints_rejected >= 2

        summary = run_cycles(service.loop, 500, until=both)
        service.loop.shutdown()
    finally:
        peer.close()
        service.close()
    assert summary.loop_error is None
    assert (summary.setpoints_accepted, summary.setpoints_rejected) == (1, 1)
    recorded = [m for _t, m in iter_messages(path, TOPIC_SETPOINT)]
    assert [r["accepted"] for r in recorded] == [False, True]
    assert recorded[0]["error"] == "setpoint is nested 5001 levels deep; at most 32 are allowed"
    assert recorded[0]["setpoint"] == {"raw": NESTED[:1024].decode(), "bytes": len(NESTED)}  # its start
    refused = _events(path, "setpoint_refused")
    assert len(refused) == 1 and "nested 5001 levels deep" in refused[0]["message"]
    np.testing.assert_array_equal(service.loop.smoother.target.x0, [0.5, 0.35])
    from logs.info import format_info, info

    r = info(path)
    assert r["input_counts"] == {"setpoints_accepted": 1, "setpoints_rejected": 1, "setpoints_superseded": 0,
                                 "commands_run": 0, "commands_refused": 0}
    assert "  input     setpoints 1 accepted, 1 rejected, 0 superseded; commands 0 run, 0 refused" in format_info(r)


def test_a_payload_over_the_size_limit_is_refused_before_it_is_decoded(embedded_cfg):
    cfg = dataclasses.replace(embedded_cfg, zenoh=dataclasses.replace(embedded_cfg.zenoh, max_payload_bytes=1000))
    server = ZenohLink(cfg, 2)
    big = b'{"x0": [0.5, 0.35], "pad": "' + b"\xff" * 2000 + b'"}'  # not UTF-8 either: never decoded
    m = server.verdict("test", big)
    assert m.request is None
    assert m.error == f"setpoint is {len(big)} bytes; at most 1000 are allowed ([zenoh] max_payload_bytes)"
    assert len(m.raw) <= 300 and m.size == len(big)
    ok = server.verdict("test", b'{"x0": [0.5, 0.35]}')
    assert ok.request is not None and ok.msg == {"x0": [0.5, 0.35]}


@pytest.mark.parametrize("text, why", [
    ("max_payload_bytes = 10", "[zenoh] max_payload_bytes = 10: must be an integer in [256, 16777216]"),
    ("max_payload_bytes = 65536.5", "[zenoh] max_payload_bytes = 65536.5: must be an integer"),
    ("max_payload_bytes = true", "[zenoh] max_payload_bytes = True: must be an integer"),
    ("setpoints_per_cycle = 0", "[zenoh] setpoints_per_cycle = 0: must be an integer in [1, 64]"),
    ("commands_per_cycle = 100", "[zenoh] commands_per_cycle = 100: must be an integer in [1, 64]"),
])
def test_the_input_limits_are_validated(text, why):
    toml = embedded_default_text().replace("connect = []", f"connect = []\n{text}", 1)
    with pytest.raises(ConfigError) as exc:
        parse_config(toml)
    assert str(exc.value).startswith(why)


def test_max_cycle_gap_is_validated():
    toml = embedded_default_text().replace("max_cycle_gap_ms = 80.0", "max_cycle_gap_ms = 1.0")
    with pytest.raises(ConfigError, match=r"\[safety\] max_cycle_gap_ms = 1.0: allowed range is \[2.0, 10000.0\]"):
        parse_config(toml)


class _Sample:
    def __init__(self, payload: bytes):
        self.key_expr, self._payload = "hil/demo-arm/setpoint", payload

    @property
    def payload(self):
        return zenoh.ZBytes(self._payload)


class _Ring:
    def __init__(self, samples):
        self.samples = list(samples)

    def try_recv(self):
        return self.samples.pop(0) if self.samples else None


def test_a_poll_validates_only_the_newest_and_counts_the_rest_superseded(embedded_cfg):
    server = ZenohLink(embedded_cfg, 2)
    xs = [0.30 + 0.01 * i for i in range(10)]
    server._sub = _Ring(_Sample(json.dumps({"x0": [x, 0.35]}).encode()) for x in xs)
    got = server.poll(3)
    assert [m.msg["x0"][0] for m in got] == xs[-3:]  # in order, the newest three
    assert server.superseded == 7
    assert server.poll(3) == []


def test_a_poll_takes_at_most_the_cycles_bytes_the_newest_always_first(embedded_cfg):
    """Bytes bound a cycle's verdicts too: a cycle's first poll takes the newest whatever its
    size (up to max_payload_bytes, the verdict's own limit); later ones only what fits."""
    server = ZenohLink(embedded_cfg, 2)
    raws = [b'{"x0": [0.5, 0.35]' + b" " * pad + b"}" for pad in (10, 10, 3000, 10)]
    sizes = [len(r) for r in raws]
    server._sub = _Ring(_Sample(r) for r in raws)
    got = server.poll(4, sizes[-1] + sizes[-2] - 1)  # room for the newest, not the 3 kB one before it
    assert [m.size for m in got] == sizes[-1:] and server.superseded == 3
    server._sub = _Ring([_Sample(b'{"x0": [0.5, 0.35]' + b" " * 5000 + b"}")])
    assert server.poll(4, 100, first_may_exceed=False) == [] and server.superseded == 4
    server._sub = _Ring([_Sample(b'{"x0": [0.5, 0.35]' + b" " * 5000 + b"}")])
    assert [m.size for m in server.poll(4, 100)] == [5019]


def test_at_most_setpoints_per_cycle_are_taken_a_cycle(embedded_cfg, tmp_path):
    """Whatever a poll returns, a cycle takes at most [zenoh] setpoints_per_cycle, the wait's
    polls included; the newest win."""
    cfg = dataclasses.replace(embedded_cfg, zenoh=dataclasses.replace(embedded_cfg.zenoh, setpoints_per_cycle=2))
    service = Service(cfg, None)
    loop = service.loop
    req = [parse_setpoint(json.dumps({"x0": [0.40 + 0.01 * i, 0.35]}), cfg.limits, 2, 2) for i in range(5)]
    waiting = [SetpointMessage(time.time_ns(), "test", r, None, "{}") for r in req]
    polls = []

    def poll(limit, *_bytes):
        polls.append(limit)
        out = list(waiting)
        waiting.clear()
        return out

    try:
        loop.startup()
        loop.operator.io.poll = poll
        loop.operator.drain_setpoints()  # in the wait: 5 offered, 2 taken
        loop.operator.drain_setpoints()  # the budget is spent: not polled
        assert polls == [2]
        assert (loop.setpoints_accepted, loop.operator.input_counts()["setpoints_superseded"]) == (2, 3)
        np.testing.assert_allclose(loop.smoother.target.x0, [0.44, 0.35])  # the newest
        loop.cycle(0, time.monotonic_ns())  # its own poll finds the budget spent
        assert polls == [2]
        waiting.append(SetpointMessage(time.time_ns(), "test", req[0], None, "{}"))
        loop.operator.drain_setpoints()  # the next cycle's budget
        assert polls == [2, 2] and loop.setpoints_accepted == 3
        loop.shutdown()
    finally:
        service.close()


def test_refusal_events_are_one_a_second_with_the_count(embedded_cfg):
    service = Service(embedded_cfg, None)
    loop = service.loop
    try:
        for _ in range(100):
            loop.operator._refused("setpoint_refused", "x0: bad")
        loop.stats.cycles += loop.operator._refusal_window_cycles
        loop.operator._refused("setpoint_refused", "x0: worse")
        loop.operator._refused("setpoint_refused", "x0: worst")
        loop.operator.finish()
    finally:
        service.close()
    msgs = [e.message for e in loop.operator.events if e.kind in ("setpoint_refused", "input_counts")]
    assert msgs[:3] == ["setpoint_refused: x0: bad",
                        "setpoint_refused: x0: worse (and 99 more refused since the last setpoint_refused event)",
                        "setpoint_refused: 1 more refused since the last setpoint_refused event"]
    assert msgs[3].startswith("input_counts: {")


def test_commands_hostile_payloads_get_clear_refusals_and_status_answers(embedded_cfg, tmp_path):
    """Over Zenoh: the nested payload as a command and as a command's setpoint, a command over
    the size limit, a command of a wrong type; each refused with a reason, and status answers."""
    cfg = dataclasses.replace(embedded_cfg, zenoh=dataclasses.replace(embedded_cfg.zenoh, max_payload_bytes=12000))
    path = tmp_path / "cmd.mcap"
    service = Service(cfg, path)
    replies = []
    try:
        service.loop.startup()
        with HilClient(cfg.robot.name, cfg.zenoh.listen) as client:
            assert client.wait_for_robot(WAIT_S)

            def ask(payload: bytes):
                replies.append(client._query("cmd", payload, WAIT_S))
                return client._query("cmd", b"status", WAIT_S)

            statuses = []

            done = threading.Event()
            payloads = [NESTED, b'{"cmd": "setpoint", "setpoint": {"x0": ' + b"[" * 100 + b"]" * 100 + b"}}",
                        b'{"cmd": "status", "pad": "' + b"a" * 13000 + b'"}', b'{"cmd": [1, 2]}', b"\xff\xfe"]

            def peer():
                try:
                    for p in payloads:
                        statuses.append(ask(p))
                finally:
                    done.set()

            t = threading.Thread(target=peer)
            t.start()
            service.loop.run(None, stop=done)
            t.join()
        service.loop.shutdown()
    finally:
        service.close()
    assert [r["ok"] for r in replies] == [False] * 5
    assert replies[0]["error"] == "command is nested 5001 levels deep; at most 32 are allowed"
    assert replies[1]["error"] == "command is nested 102 levels deep; at most 32 are allowed"
    assert replies[2]["error"] == f"command is {len(payloads[2])} bytes; at most 12000 are allowed ([zenoh] max_payload_bytes)"
    assert replies[3]["error"].startswith("unknown command [1, 2]; allowed are")
    assert "neither JSON nor one of" in replies[4]["error"]
    assert all(s["ok"] and s["robot"] == cfg.robot.name for s in statuses)
    assert statuses[-1]["commands_refused"] == 5 and statuses[-1]["commands_run"] == 5  # (the status queries)
    assert service.loop.loop_error is None


def test_an_unexpected_exception_in_the_loop_is_a_fault_with_a_stop(embedded_cfg, tmp_path):
    """A bug (here: the law raising on cycle 100) ends the run as a fault: torque off, drives
    disabled, a loop_error event naming the exception, and loop_error set (hil run exits 3)."""
    path = tmp_path / "bug.mcap"
    service = Service(embedded_cfg, path)
    loop = service.loop
    law = loop.controller.law
    calls = [0]

    def failing_law(*a, **kw):
        calls[0] += 1
        if calls[0] == 100:
            raise ZeroDivisionError("a bug")
        return law(*a, **kw)

    try:
        loop.startup()
        loop.controller.law = failing_law
        summary = loop.run(None, hook=lambda lp: lp.cycles >= 1000, hook_every=100)  # (the bug ends it first)
        loop.shutdown()
    finally:
        service.close()
    assert summary.cycles == 99
    assert summary.loop_error.startswith("cycle 99: ZeroDivisionError: a bug at test_hostile_input.py:")
    errors = _events(path, "loop_error")
    assert len(errors) == 1 and errors[0]["level"] == 4
    assert errors[0]["message"].endswith("stop category 0, the loop stopped")
    target = service.embedded[0]
    assert all(d.state.name == "DISABLED" for d in target.drives), [d.state for d in target.drives]
    assert len(list(iter_cycles(path))) == 99  # every cycle that ran is recorded; the failed one is not


GAP_NS = 6_000_000_000  # the gap the slip tests inject [ns]


def unstalled(cfg):
    """[safety] max_cycle_gap_ms = 5 s: only the injected gap is longer."""
    return dataclasses.replace(cfg, safety=dataclasses.replace(cfg.safety, max_cycle_gap_ms=5000.0))


def test_a_gap_longer_than_the_limit_latches_schedule_slip_and_replays(embedded_cfg, tmp_path):
    """The cycle after a gap knows before its torques: its health bit (recorded, so replay
    reproduces the fault), the fault with its reaction, an event naming the gap. The gap is made
    by moving the last torque time back (an injected clock's effect), not by waiting; the limit is
    5 s and the gap 6 s, so that a stall of this machine (tens of ms under load, now and then)
    latches nothing before it."""
    path = tmp_path / "slip.mcap"
    service = Service(unstalled(embedded_cfg), path)
    loop = service.loop
    try:
        loop.startup()

        def hook(loop):
            if loop.cycles == 100:
                loop.stats.t_torques -= GAP_NS  # the last torques 6 s further back
            return loop.cycles >= 200

        loop.run(None, hook=hook, hook_every=100)
        n = 100
        st = loop.operator.status()
        loop.shutdown()
    finally:
        service.close()
    # schedule_slip is category 0; the embedded arm has no brakes and its state stays valid, so the
    # stage holds gravity (category 2) rather than let it fall (docs/safety.md).
    assert Fault.SCHEDULE_SLIP in loop.safety.latched and loop.safety.category == 2
    assert st["latched_faults"].keys() == {"schedule_slip"} and st["stop_category"] == 2
    assert st["schedule_gap_max_ms"] >= GAP_NS / 1e6
    recs = list(iter_cycles(path))
    slipped = [r["cycle"] for r in recs if r["health"] & HEALTH_SCHEDULE_SLIP]
    assert slipped[0] == n
    assert all(r["stop_category"] == 2 for r in recs[n:])
    assert "holding gravity: joint(s) 1, 2 have no brake" in loop.safety.latched[Fault.SCHEDULE_SLIP]
    ev = _events(path, "schedule_slip")
    assert len(ev) == 1 and "ms without a torque command (cycle %d)" % n in ev[0]["message"]
    assert "[safety] max_cycle_gap_ms = 5000 ms; stop category 0" in ev[0]["message"]
    result = verify(path)
    assert result["bit_exact"], result


def test_a_config_path_the_system_cannot_look_at_is_the_configs_error():
    """(Found by tests/hil/test_fuzz.py: Path.exists raised OSError for a 3000-character name.)"""
    toml = embedded_default_text().replace('dir = "runs"', 'dir = "' + "a" * 3000 + '"')
    with pytest.raises(ConfigError, match=r"\[record\] dir = 'a+'\.\.\.: not a usable path \(File name too long\)"):
        parse_config(toml)


def test_a_stall_inside_a_cycle_latches_schedule_slip_in_the_next(embedded_cfg, tmp_path):
    """Stopped after its wake-up and before its torques (here: the gap injected from the law, as
    a clock would see it), cycle 100 sends its torques 6 s after the last ones (the limit: 5 s, past
    any stall of this machine); the gap is known then, and cycle 101 latches the fault (once: one
    gap, one slip)."""
    path = tmp_path / "slip-inside.mcap"
    service = Service(unstalled(embedded_cfg), path)
    loop = service.loop
    law = loop.controller.law

    def stalling_law(*a, **kw):
        if loop.cycles == 100:  # (the warm-up's calls come before the cycles)
            loop.stats.t_torques -= GAP_NS
        return law(*a, **kw)

    try:
        loop.startup()
        loop.controller.law = stalling_law
        loop.run(None, hook=lambda lp: lp.cycles >= 200, hook_every=100)
        loop.shutdown()
    finally:
        service.close()
    recs = list(iter_cycles(path))
    assert [r["cycle"] for r in recs if r["health"] & HEALTH_SCHEDULE_SLIP] == [101]
    assert loop.stats.schedule_slips == 1 and loop.stats.gap_max_ns >= GAP_NS
    (ev,) = _events(path, "schedule_slip")
    assert "ms without a torque command (cycle 101)" in ev["message"]
    assert verify(path)["bit_exact"]


class _FloodingIO(NullOperatorIO):
    """A network that always has more: every poll returns more setpoints, commands and status
    reads than asked for would fit (polls of commands and status obey their limit, as
    OperatorIO says); every reply is counted."""

    def __init__(self, cfg):
        self.cfg, self.replies, self.superseded = cfg, [], 0
        self.sample = verdict(cfg, 2, "hil/demo-arm/setpoint", b'{"x0": [0.5, 0.35], "pad": 1}')  # refused

    def poll(self, limit, max_bytes=None, first_may_exceed=True):
        return [self.sample] * (limit + 5)

    def poll_commands(self, limit):
        return [_Query(b'{"cmd": "nonsense"}') for _ in range(limit)]

    def poll_status(self, limit):
        return [_Query(None) for _ in range(limit)]

    def reply(self, query, payload):
        self.replies.append(payload)


class _Query:
    def __init__(self, payload):
        self.payload = None if payload is None else zenoh.ZBytes(payload)


def test_the_operators_work_a_cycle_is_bounded_whatever_the_network_sends(embedded_cfg):
    """Counted, not timed: with a network that always has more of everything, each cycle (its wait
    and the cycle, between two end_cycle()s) takes at most setpoints_per_cycle verdicts,
    commands_per_cycle commands and one status read, and answers each query it took; the rest
    is counted (superseded setpoints) and the refusals' events are one a second."""
    service = Service(embedded_cfg, None)
    loop = service.loop
    io = _FloodingIO(embedded_cfg)
    op = loop.operator
    op.io = io
    try:
        loop.startup()
        z = embedded_cfg.zenoh
        cycles = 3 * op._refusal_window_cycles
        for _ in range(cycles):
            for _poll in range(5):  # the wait's polls and the cycle's own
                op.drain_setpoints()
            op.handle_commands()
            op.end_cycle()
            loop.stats.cycles += 1
        loop.shutdown()
    finally:
        service.close()
    assert op.work_bound == z.setpoints_per_cycle + z.commands_per_cycle + 1
    assert op.work_max == op.work_bound
    assert op.setpoints_rejected == cycles * z.setpoints_per_cycle
    assert op.setpoints_superseded == cycles * 5  # each cycle's first poll: 5 more than the budget
    assert op.commands_refused == cycles * z.commands_per_cycle
    assert len(io.replies) == cycles * (z.commands_per_cycle + 1)  # every query taken answered
    refusals = [e for e in op.events if e.kind in ("setpoint_refused", "command_refused")]
    assert len(refusals) <= 2 * (cycles // op._refusal_window_cycles + 1) + 2
