"""The operator link (hil.link_process, hil.link_server): Zenoh in a process of its own, the
loop's side reading and writing local sockets only.

Peers are second Zenoh sessions on loopback; waits poll for a condition with a long bound."""
import dataclasses
import json
import os
import signal
import time

import numpy as np
import pytest
import zenoh
from hypothesis import given, settings
from hypothesis import strategies as st

from hil.config import embedded_default
from hil.errors import ConfigError
from hil.intake import decode_verdict, encode_verdict, verdict
from hil.link_process import LinkProcess
from hil.operator import EventKind, Level
from hil.service import Service
from hil.zenoh_io import free_tcp_port, key, session_config, wait_for_subscriber
from logs.reader import iter_messages
from logs.schema import TOPIC_LOG, event_kind

WAIT_S = 30.0  # a bound on waiting for what the other process does, never a timing assertion


def _until(what, fn):
    end = time.monotonic() + WAIT_S
    while time.monotonic() < end:
        got = fn()
        if got:
            return got
        time.sleep(0.002)
    raise AssertionError(f"not within {WAIT_S} s: {what}")


def _cfg(port=None):
    base = embedded_default()
    port = port or free_tcp_port()
    return dataclasses.replace(base, zenoh=dataclasses.replace(base.zenoh, listen=(f"tcp/127.0.0.1:{port}",),
                                                               connect=()))


@pytest.fixture
def link():
    cfg = _cfg()
    lp = LinkProcess(cfg, 2)
    lp.open()
    session = zenoh.open(session_config(connect=cfg.zenoh.listen))
    try:
        yield lp, session, cfg
    finally:
        session.close()
        lp.close()


# --- the verdict's codec ------------------------------------------------------------------------
PAYLOADS = [b'{"x0": [0.5, 0.35], "K": [[300, 0], [0, 300.5]], "B": 20, "law": "inertia", "M": [1.5, 2]}',
            b'{"x0": [0.5, -0.0], "v0": [0.1, 0.0], "wrench": [1e-300, -5]}', b'{"x0": [NaN, Infinity]}',
            b'{"K": 1' + b"0" * 5000 + b"}", b"\xff\xfe", b'{"x0": [0.5, 0.35], "pad": 123456789012345678901234567890}',
            b"[" * 40 + b"]" * 40, b'"just a string"']


def _same(a, b):
    assert a._fields == b._fields
    for name, x, y in zip(a._fields, a, b):
        if name == "request" and x is not None:
            for f, u, v in zip(x._fields, x, y):
                if isinstance(u, np.ndarray):
                    assert v.dtype == u.dtype and v.shape == u.shape and u.tobytes() == v.tobytes(), f
                else:
                    assert type(u) is type(v) and u == v, f
        elif name == "msg":
            assert json.dumps(x) == json.dumps(y)  # (NaN is not == itself)
        else:
            assert x == y, name


@pytest.mark.parametrize("raw", PAYLOADS)
def test_a_verdict_crosses_the_link_bit_for_bit(raw):
    m = verdict(embedded_default(), 2, "hil/demo-arm/setpoint", raw)
    _same(m, decode_verdict(encode_verdict(m)))


@settings(max_examples=60, deadline=None)
@given(st.lists(st.floats(allow_nan=False, allow_infinity=False, width=64), min_size=2, max_size=2),
       st.floats(min_value=0, max_value=1000))
def test_any_accepted_setpoints_arrays_cross_bit_for_bit(x0, k):
    m = verdict(embedded_default(), 2, "s", json.dumps({"x0": [0.4 + x0[0] * 1e-9, 0.3 + x0[1] * 1e-9], "K": k}).encode())
    _same(m, decode_verdict(encode_verdict(m)))


# --- the link end to end --------------------------------------------------------------------------
def test_setpoints_commands_status_state_and_events_go_through_the_link(link):
    lp, session, cfg = link
    robot = cfg.robot.name
    pub = session.declare_publisher(key(robot, "setpoint"))
    assert wait_for_subscriber(pub, 10.0)
    pub.put(b'{"x0": [0.5, 0.35]}')
    (m,) = _until("the setpoint's verdict", lambda: lp.poll(2, None, True))
    assert m.error is None and m.request.x0.tolist() == [0.5, 0.35] and m.source == key(robot, "setpoint")
    # a command query: held by the child until the loop's reply, which reaches the asker
    replies = session.get(key(robot, "cmd"), payload=b'{"cmd": "status"}')
    (q,) = _until("the command query", lambda: lp.poll_commands(1))
    cmd, why, sp = lp.command(q, cfg.zenoh.max_payload_bytes)  # (parsed in the child)
    assert (cmd.name, why, sp) == ("status", None, None)
    lp.reply(q, b'{"ok": true, "answer": 42}')
    (r,) = list(replies)
    assert json.loads(r.ok.payload.to_bytes()) == {"ok": True, "answer": 42}
    status = session.get(key(robot, "status"))
    (q,) = _until("the status read", lambda: lp.poll_status(1))
    lp.reply(q, b'{"ok": true}')
    assert [json.loads(r.ok.payload.to_bytes()) for r in status] == [{"ok": True}]
    # the schema is answered by the child itself
    (schema,) = list(session.get(key(robot, "schema")))
    assert json.loads(schema.ok.payload.to_bytes())["type"] == "object"
    # telemetry and events: encoded and put by the child
    state_sub = session.declare_subscriber(key(robot, "state"), zenoh.handlers.FifoChannel(16))
    event_sub = session.declare_subscriber(key(robot, "events"), zenoh.handlers.FifoChannel(16))
    from hil.operator import Event

    ev = Event(1, Level.INFO, "hil.operator", EventKind.ENABLE, "enable: enabled", 7)

    def published():
        lp.publish_state({"cycle": 3, "q": [0.1, 0.2]})
        lp.publish_event(ev)
        return state_sub.try_recv() and event_sub.try_recv()
    _until("state and event on the network", published)
    assert lp.stats()["lost"] == {"replies": 0, "states": 0, "events": 0}


def test_commands_are_parsed_in_the_child_a_setpoint_commands_verdict_too(link):
    lp, session, cfg = link
    robot = cfg.robot.name
    asked = [b'{"cmd": "setpoint", "setpoint": {"x0": [0.5, 0.35], "K": 400}}', b'{"cmd": "nonsense"}',
             b"[" * 40 + b"]" * 40, b"x" * (cfg.zenoh.max_payload_bytes + 1)]
    handlers = [session.get(key(robot, "cmd"), payload=p) for p in asked]
    got = []

    def all_came():
        got.extend(lp.poll_commands(8))
        return len(got) == len(asked)
    _until("the commands", all_came)
    by = [lp.command(q, cfg.zenoh.max_payload_bytes) for q in got]
    (cmd, why, sp) = by[0]
    assert cmd.name == "setpoint" and why is None and sp.error is None and sp.source == "cmd"
    np.testing.assert_array_equal(sp.request.K, 400.0 * np.eye(2))
    assert by[1][0] is None and "unknown command" in by[1][1]
    assert by[2][0] is None and "nested" in by[2][1]
    assert by[3][0] is None and by[3][1].startswith(f"command is {cfg.zenoh.max_payload_bytes + 1} bytes")
    for q in got:
        lp.reply(q, b'{"ok": false, "error": "test"}')
    assert all(len(list(h)) == 1 for h in handlers)


def test_the_newest_setpoints_win_and_the_rest_are_counted(link):
    lp, session, cfg = link
    pub = session.declare_publisher(key(cfg.robot.name, "setpoint"))
    assert wait_for_subscriber(pub, 10.0)
    for i in range(40):
        pub.put(json.dumps({"x0": [0.4 + 0.001 * i, 0.35]}).encode())
    pub.put(b'{"x0": [0.5, 0.35]}')  # the last, which must not be lost whatever came before
    seen = []

    def last_came():
        seen.extend(lp.poll(2, None, True))
        return seen and seen[-1].request.x0.tolist() == [0.5, 0.35]
    _until("the newest setpoint", last_came)
    assert len(seen) + lp.superseded == 41, (len(seen), lp.superseded)


def test_a_reload_made_stale_verdict_is_made_again_with_the_new_limits(link):
    lp, session, cfg = link
    pub = session.declare_publisher(key(cfg.robot.name, "setpoint"))
    assert wait_for_subscriber(pub, 10.0)
    pub.put(b'{"x0": [0.5, 0.35], "K": 900}')
    (m,) = _until("the verdict", lambda: lp.poll(2, None, True))
    assert m.error is None  # inside the shipped limits
    # made with generation 0; the loop now runs a config whose stiffness limit refuses it
    stricter = dataclasses.replace(cfg, limits=dataclasses.replace(cfg.limits, stiffness_max_n_m=500.0))
    lp.cfg, lp.generation = stricter, 1  # (as apply_config does, before the child has it)
    again = lp._again(m)
    assert again.request is None and "K" in again.error and again.generation == 1
    lp.apply_config(stricter)  # generation 2 from here on: the child validates with it
    pub.put(b'{"x0": [0.5, 0.35], "K": 900}')
    (m2,) = _until("the verdict under the new limits", lambda: lp.poll(2, None, True))
    assert m2.request is None and "K" in m2.error


def test_a_port_in_use_is_the_childs_clear_error():
    cfg = _cfg()
    first = LinkProcess(cfg, 2)
    first.open()
    try:
        second = LinkProcess(cfg, 2)
        with pytest.raises(ConfigError, match=r"\[zenoh\] could not open the session on tcp/127.0.0.1:"):
            second.open()
    finally:
        first.close()


def test_the_child_exits_when_the_loops_process_is_gone(link):
    lp, _session, _cfg_ = link
    pid = lp.pid
    for s in (lp._sp, lp._cmd, lp._st, lp._out, lp._ctl):  # (what the kernel does when the loop's process dies)
        s.close()
    assert lp._proc.wait(timeout=WAIT_S) == 0
    with pytest.raises(ProcessLookupError):
        os.kill(pid, 0)


def test_the_child_dying_is_the_loops_failure_and_the_operator_holds(embedded_cfg, tmp_path):
    """The operator link's process killed mid-run: the loop goes on (no exception leaves it),
    status is the loop's, and the defined reaction is the hold and one ERROR event."""
    path = tmp_path / "lost.mcap"
    service = Service(embedded_cfg, path)
    loop = service.loop
    try:
        loop.startup()
        loop.run(0.1)
        os.kill(service.zenoh.pid, signal.SIGKILL)
        service.zenoh._proc.wait(timeout=WAIT_S)
        summary = loop.run(0.2)
        loop.shutdown()
    finally:
        service.close()
    assert summary.loop_error is None
    assert service.zenoh.failure and "is gone" in service.zenoh.failure
    assert loop.operator.link_lost
    lost = [m for _t, m in iter_messages(path, TOPIC_LOG) if event_kind(m) == EventKind.OPERATOR_LINK_LOST]
    assert len(lost) == 1 and lost[0]["level"] == Level.ERROR
    assert "holding the pose" in lost[0]["message"]
    assert not loop.smoother.target.v0.any()


_THREADS = """
import dataclasses, json, os, sys
from hil.config import embedded_default
from hil.service import Service
base = embedded_default()
port = int(sys.argv[1])
cfg = dataclasses.replace(base, zenoh=dataclasses.replace(base.zenoh, listen=(f"tcp/127.0.0.1:{port}",), connect=()),
                          bus=dataclasses.replace(base.bus, channel=f"threads-{port}"))
service = Service(cfg, None)
names = [open(f"/proc/self/task/{t}/comm").read().strip() for t in os.listdir("/proc/self/task")]
child = [open(f"/proc/{service.zenoh.pid}/task/{t}/comm").read().strip() for t in os.listdir(f"/proc/{service.zenoh.pid}/task")]
service.close()
print(json.dumps({"loop": names, "link": child}))
"""


def test_the_loops_process_holds_no_zenoh_session():
    """The whole point: the loop's process has none of Zenoh's threads (app-, net-, acc-, rx-,
    tx-); the link's process has them. (In a fresh process: pytest's own has peers' sessions.)"""
    import subprocess
    import sys

    p = subprocess.run([sys.executable, "-c", _THREADS, str(free_tcp_port())], capture_output=True, text=True,
                       timeout=120)
    assert p.returncode == 0, p.stderr
    got = json.loads(p.stdout)

    def zenohs(names):
        return {n for n in names if n.split("-")[0] in ("app", "net", "rx", "tx", "acc")}
    assert not zenohs(got["loop"]), got["loop"]
    assert zenohs(got["link"]), got["link"]


def test_queries_beyond_what_the_loop_may_have_waiting_are_answered_busy(link):
    from hil.link_server import QUERIES_WAITING

    lp, session, cfg = link
    n = QUERIES_WAITING + 20
    handlers = [session.get(key(cfg.robot.name, "cmd"), payload=b'{"cmd": "status"}') for _ in range(n)]
    # the loop takes none: the first QUERIES_WAITING wait for it, the others are answered at once
    busy = [json.loads(next(iter(h)).ok.payload.to_bytes()) for h in handlers[QUERIES_WAITING:]]
    assert all(r["ok"] is False and "the controller is busy" in r["error"] for r in busy), busy[:2]
    waiting = []

    def all_waiting():
        waiting.extend(lp.poll_commands(QUERIES_WAITING))
        return len(waiting) == QUERIES_WAITING
    _until("the waiting queries", all_waiting)
    assert lp.busy == 20 and lp.stats()["busy"] == 20
    for q in waiting[:3]:
        lp.reply(q, b'{"ok": true}')
    assert [json.loads(next(iter(h)).ok.payload.to_bytes()) for h in handlers[:3]] == [{"ok": True}] * 3
