"""The Foxglove live view (hil.live): a WebSocket client speaking the Foxglove protocol against
the server on 127.0.0.1 (an ephemeral port): advertise, subscribe, messageData frames decoded and
validated against the advertised JSON schemas; the cycle message is the MCAP writer's; rates by
simulated time; the loop-side calls never wait for a client.

The client offers the subprotocols the Foxglove app offers (``foxglove.sdk.v1``, then the older
``foxglove.websocket.v1``): foxglove-sdk 0.30 accepts only the first (same messages, the v1 spec).
"""
import contextlib
import json
import socket
import struct
from pathlib import Path

import jsonschema
import numpy as np
import pytest
from websockets.sync.client import connect

from hil.config import load_config
from hil.errors import ConfigError
from hil.live import LiveProcess, offer_cost, parse_address
from hil.live_server import LocalLive, log_record
from logs.reader import iter_messages
from logs.schema import (
    CYCLE_HEADER,
    FOXGLOVE_LOG_SCHEMA,
    FRAME_TX,
    KIND_CYCLE,
    KIND_CYCLE_FRAMES,
    RECORD_HEADER,
    STATE_SCHEMA,
    TOPIC_CYCLE,
    TOPIC_LOG,
    TOPIC_STATE,
    CycleLayout,
    cycle_json_schema,
    pack_frames,
)
from logs.writer import McapSink

PANDA_CONFIG = load_config(Path(__file__).parents[2] / "hil" / "configs" / "panda-embedded.toml").as_record()

SUBPROTOCOLS = ["foxglove.sdk.v1", "foxglove.websocket.v1"]
OP_MESSAGE_DATA = 0x01
MESSAGE_DATA = struct.Struct("<BIQ")  # opcode, subscription id, log time [ns]; the payload follows
RECV_S = 30.0  # a message that does not come within this fails the test (never a pass)
LAYOUT = CycleLayout(7, 6)


class FoxgloveClient:
    """The client side of the protocol, as the Foxglove app speaks it: serverInfo, advertise,
    subscribe, binary messageData."""

    def __init__(self, url: str):
        self._stack = contextlib.ExitStack()
        # (close_timeout: a client that stopped reading cannot finish the closing handshake)
        self.ws = self._stack.enter_context(connect(url, subprotocols=SUBPROTOCOLS, open_timeout=RECV_S,
                                                    close_timeout=0.5, max_size=None))
        self.server_info = self._json()
        assert self.server_info["op"] == "serverInfo"
        self.channels = {}
        while len(self.channels) < 3:  # the three topics, in one advertise or several
            msg = self._json()
            if msg["op"] == "advertise":
                self.channels.update({c["topic"]: c for c in msg["channels"]})
        self.subs: dict[int, str] = {}

    def _json(self) -> dict:
        msg = self.ws.recv(timeout=RECV_S)
        assert isinstance(msg, str), f"expected a JSON text message, got {msg[:16]!r}"
        return json.loads(msg)

    def subscribe(self, *topics: str) -> None:
        subs = []
        for topic in topics:
            sid = len(self.subs) + 1
            self.subs[sid] = topic
            subs.append({"id": sid, "channelId": self.channels[topic]["id"]})
        self.ws.send(json.dumps({"op": "subscribe", "subscriptions": subs}))

    def messages(self, n: int) -> list[tuple[str, int, dict]]:
        """The next ``n`` messageData frames: (topic, log time, decoded JSON payload)."""
        out = []
        while len(out) < n:
            msg = self.ws.recv(timeout=RECV_S)
            if isinstance(msg, str):
                continue  # (status and the like)
            op, sid, t = MESSAGE_DATA.unpack_from(msg)
            assert op == OP_MESSAGE_DATA, f"binary opcode {op}"
            out.append((self.subs[sid], t, json.loads(msg[MESSAGE_DATA.size:])))
        return out

    def schema(self, topic: str) -> dict:
        return json.loads(self.channels[topic]["schema"])

    def close(self) -> None:
        self._stack.close()


def wait_subscribed(live, *topics: str) -> None:
    """Until the server has taken the subscriptions (the SDK handles them on its own threads)."""
    import time

    end = time.monotonic() + RECV_S
    while not all(live.watched()[t] for t in topics):
        if time.monotonic() > end:
            raise AssertionError(f"the server never saw the subscriptions to {topics}")
        time.sleep(0.005)


def header(cycle: int, t_mono: int, t_wall: int) -> tuple:
    return (cycle, t_mono, t_wall, 1 | 64, 2, 3, 1, 3, 4, -1)


FRAMES = pack_frames(5, [0x181, 0x182], [0, FRAME_TX], [b"\x01\x02", b"\x03" * 8])


def staged_record(head: tuple, values: np.ndarray, frames: bytes = FRAMES) -> bytes:
    payload = struct.pack("<I", len(frames)) + CYCLE_HEADER.pack(*head) + values.astype("<f8").tobytes() + frames
    return RECORD_HEADER.pack(KIND_CYCLE_FRAMES, len(payload)) + payload


@pytest.fixture
def live():
    server = LocalLive("127.0.0.1:0", LAYOUT, client_backlog=2048)
    yield server
    server.close()


@pytest.fixture
def client(live):
    c = FoxgloveClient(live.url)
    yield c
    c.close()


# --- the address ---------------------------------------------------------------------------------
def test_addresses_are_loopback_unless_remote_is_allowed():
    assert parse_address("127.0.0.1:8765") == ("127.0.0.1", 8765)
    assert parse_address("[::1]:0") == ("::1", 0)
    assert parse_address("127.0.0.2:1") == ("127.0.0.2", 1)
    with pytest.raises(ConfigError, match=r"0\.0\.0\.0 is not a loopback address; allowed are 127\.0\.0\.1.*::1"):
        parse_address("0.0.0.0:8765")
    with pytest.raises(ConfigError, match="allow_remote"):
        parse_address("192.168.1.5:8765")
    assert parse_address("0.0.0.0:8765", allow_remote=True) == ("0.0.0.0", 8765)  # parsed only, never bound here
    for bad, why in (("localhost:8765", "not an IP address"), ("127.0.0.1", "HOST:PORT"),
                     ("127.0.0.1:65536", "outside 0-65535"), ("127.0.0.1:x", "not a number"), (8765, "string")):
        with pytest.raises(ConfigError, match=why):
            parse_address(bad)


def test_rates_and_sizes_are_checked_before_anything_starts():
    for kw, name in (({"cycle_rate_hz": 0}, "cycle_rate_hz"), ({"state_rate_hz": float("inf")}, "state_rate_hz"),
                     ({"events_max": 0}, "events_max")):
        with pytest.raises(ConfigError, match=name):
            LocalLive("127.0.0.1:0", LAYOUT, **kw)
        with pytest.raises(ConfigError, match=name):
            LiveProcess("127.0.0.1:0", LAYOUT, **kw)
    with pytest.raises(ConfigError, match="not a loopback"):
        LiveProcess("10.0.0.1:0", LAYOUT)


def test_a_port_in_use_is_a_clear_error(live):
    with pytest.raises(ConfigError, match=f"127.0.0.1:{live.port}.*did not start"):
        LocalLive(f"127.0.0.1:{live.port}", LAYOUT)
    # from the view process too: its reason, in the loop's process
    with pytest.raises(ConfigError, match=f"127.0.0.1:{live.port}.*did not start"):
        LiveProcess(f"127.0.0.1:{live.port}", LAYOUT)


# --- the protocol ----------------------------------------------------------------------------
def test_the_server_advertises_the_mcap_topics_with_their_json_schemas(live, client):
    assert client.ws.subprotocol == "foxglove.sdk.v1"
    # Nothing a client could send is advertised as accepted (publish, services, parameters):
    assert client.server_info["capabilities"] == []
    expected = {TOPIC_CYCLE: cycle_json_schema(LAYOUT), TOPIC_LOG: FOXGLOVE_LOG_SCHEMA, TOPIC_STATE: STATE_SCHEMA}
    assert set(client.channels) == set(expected)
    for topic, schema in expected.items():
        ch = client.channels[topic]
        assert ch["encoding"] == "json" and ch["schemaEncoding"] == "jsonschema"
        assert ch["schemaName"] == schema["title"]
        assert client.schema(topic) == schema
        jsonschema.Draft202012Validator.check_schema(client.schema(topic))


def test_the_cycle_message_is_the_recorders(live, client, tmp_path):
    """Both forms of a cycle (the loop's staged ring record; header and values) arrive as the
    message the MCAP writer writes for the same record, NaN as null, valid against the schema."""
    rng = np.random.default_rng(7)
    v1, v2 = rng.normal(size=LAYOUT.size), rng.normal(size=LAYOUT.size)
    v2[LAYOUT.slices["tau_cmd"][0]] = np.nan  # a failed law's terms
    h1, h2 = header(10, 1_000, 1_700_000_000_123_456_789), header(11, 2_000_000_000, 1_700_000_001_000_000_000)
    client.subscribe(TOPIC_CYCLE)
    wait_subscribed(live, TOPIC_CYCLE)
    assert live.offer_cycle(staged_record(h1, v1), h1[1])
    live.pump()
    assert live.offer_cycle(v2, h2[1], header=h2)
    live.pump()
    got = client.messages(2)
    # The writer's messages for the same records
    sink = McapSink(tmp_path / "w.mcap")
    sink.on_meta(json.dumps({"n_joints": 7, "task_dim": 6, "config": PANDA_CONFIG, "run": {}}).encode())
    sink.on_cycle_frames(staged_record(h1, v1)[RECORD_HEADER.size:])
    sink.handle(KIND_CYCLE, CYCLE_HEADER.pack(*h2) + v2.tobytes())
    sink.finish()
    written = list(iter_messages(tmp_path / "w.mcap", TOPIC_CYCLE))
    validator = jsonschema.Draft202012Validator(client.schema(TOPIC_CYCLE))
    assert [(topic, t) for topic, t, _ in got] == [(TOPIC_CYCLE, h1[2]), (TOPIC_CYCLE, h2[2])]
    assert [t for t, _ in written] == [h1[2], h2[2]]
    for (_, _, msg), (_, rec) in zip(got, written):
        validator.validate(msg)
        assert msg == rec
    assert got[1][2]["tau_cmd"] == [None] * 7 and got[0][2]["overrun"] is True
    assert live.stats()["cycles_sent"] == 2 and live.server.bad_records == 0


def test_a_malformed_record_is_counted_not_sent_and_the_server_goes_on(live, client):
    client.subscribe(TOPIC_CYCLE)
    wait_subscribed(live, TOPIC_CYCLE)
    live.offer_cycle(b"\x02\x05\x00\x00\x00abcde", 0)  # a KIND_CYCLE record too short for its header
    live.pump()
    live.offer_cycle(np.zeros(LAYOUT.size - 1), 10**9, header=header(1, 10**9, 5))  # one value short
    live.pump()
    assert live.server.bad_records == 2 and "the layout for 7 joints" in live.server.last_error
    live.offer_cycle(np.zeros(LAYOUT.size), 2 * 10**9, header=header(2, 2 * 10**9, 6))
    live.pump()
    [(_, _, msg)] = client.messages(1)
    assert msg["cycle"] == 2
    s = live.stats()
    assert (s["cycles_offered"], s["cycles_sent"], s["cycles_failed"]) == (3, 1, 2)
    # Something that is no buffer (a list of floats): refused and counted, never raised into the loop
    assert live.offer_cycle([0.5] * LAYOUT.size, 3 * 10**9, header=header(3, 3 * 10**9, 7)) is False
    assert live.stats()["offer_errors"] == 1 and "offer_cycle" in live.last_offer_error


@pytest.mark.parametrize("step_ms", [1, 3, 4])
def test_cycles_go_at_the_configured_rate_by_their_time(step_ms, live, client):
    """10 s of simulated cycles, 1/step_ms kHz, sent at 50 Hz: 500 messages, each the first cycle
    at or after its due time (every 20 ms), whatever the loop's rate (not every N-th cycle)."""
    client.subscribe(TOPIC_CYCLE)
    wait_subscribed(live, TOPIC_CYCLE)
    step = step_ms * 1_000_000
    values = np.zeros(LAYOUT.size)
    for k in range(10_000 // step_ms):
        t = k * step
        due = live.cycle_due(t)
        assert live.offer_cycle(values, t, header=header(k, t, t)) is due
        live.pump()
    got = client.messages(500)
    times = [msg["t_mono_ns"] for _, _, msg in got]
    due = [i * 20_000_000 for i in range(500)]
    assert all(d <= t < d + step for t, d in zip(times, due)), list(zip(times, due))[:10]
    s = live.stats()
    assert s["cycles_offered"] == s["cycles_sent"] == 500 and s["cycles_dropped"] == 0


def test_events_all_arrive_as_the_recorder_writes_them(tmp_path):
    """Through the view process: every event, in order, valid against foxglove.Log's schema,
    and the message the MCAP writer writes for it."""
    with LiveProcess("127.0.0.1:0", LAYOUT, events_max=1024) as live:
        c = FoxgloveClient(live.url)
        try:
            c.subscribe(TOPIC_LOG)
            wait_subscribed(live, TOPIC_LOG)
            events = [{"t_ns": 1_700_000_000_000_000_000 + k, "level": 2 + k % 3, "name": "hil.safety",
                       "kind": "stale_state", "message": f"stale_state: event {k}", "cycle": k} for k in range(300)]
            for ev in events:
                live.event(ev)
            got = c.messages(300)
        finally:
            c.close()
    validator = jsonschema.Draft202012Validator(c.schema(TOPIC_LOG))
    assert [msg["message"] for _, _, msg in got] == [ev["message"] for ev in events]
    assert [t for _, t, _ in got] == [ev["t_ns"] for ev in events]
    for _, _, msg in got:
        validator.validate(msg)
    sink = McapSink(tmp_path / "w.mcap")
    sink.on_meta(json.dumps({"n_joints": 7, "task_dim": 6, "config": PANDA_CONFIG, "run": {}}).encode())
    for ev in events[:3]:
        sink.on_event(json.dumps({"t_ns": ev["t_ns"], "level": ev["level"], "name": ev["name"],
                                  "message": ev["message"], "file": "", "line": 0}).encode())
    sink.finish()
    assert [m for _, m in iter_messages(tmp_path / "w.mcap", TOPIC_LOG)] == [msg for _, _, msg in got[:3]]
    assert log_record(events[0]) == got[0][2]
    s = live.stats()
    assert s["events_offered"] == s["events_sent"] == 300 and s["events_dropped"] == 0


def test_the_newest_wins_and_every_drop_is_counted():
    with LocalLive("127.0.0.1:0", LAYOUT, events_max=16) as live:
        client = FoxgloveClient(live.url)
        try:
            client.subscribe(TOPIC_CYCLE, TOPIC_LOG, TOPIC_STATE)
            wait_subscribed(live, TOPIC_CYCLE, TOPIC_LOG, TOPIC_STATE)
            _offer_many_then_pump_once(live)
            got = client.messages(1 + 16 + 1)
        finally:
            client.close()
    by_topic = {}
    for topic, _, msg in got:
        by_topic.setdefault(topic, []).append(msg)
    assert [m["cycle"] for m in by_topic[TOPIC_CYCLE]] == [99]
    assert [m["message"] for m in by_topic[TOPIC_LOG]] == [f"enable: {k}" for k in range(84, 100)]
    assert by_topic[TOPIC_STATE] == [{"cycles": 9}]
    s = live.stats()
    assert (s["cycles_offered"], s["cycles_sent"], s["cycles_dropped"]) == (100, 1, 99)
    assert (s["events_offered"], s["events_sent"], s["events_dropped"]) == (100, 16, 84)
    assert (s["states_offered"], s["states_sent"], s["states_dropped"]) == (10, 1, 9)


def _offer_many_then_pump_once(live: LocalLive) -> None:
    values = np.zeros(LAYOUT.size)
    for k in range(100):  # a second apart: every one due, none sent in between
        live.offer_cycle(values, k * 10**9, header=header(k, k * 10**9, k))
        live.event({"t_ns": k, "level": 2, "name": "hil.operator", "message": f"enable: {k}"})
    for k in range(10):
        live.state({"cycles": k}, t_wall_ns=k)
    live.pump()


def test_states_are_offered_at_their_rate_and_validate(live, client):
    client.subscribe(TOPIC_STATE)
    wait_subscribed(live, TOPIC_STATE)
    calls = []

    def status():
        calls.append(1)
        return {"robot": "arm", "cycles": len(calls), "rate_hz": 1000.0, "deadline_misses": 0, "enabled": True,
                "stop_category": -1, "latched_faults": {}, "drives": ["enabled"] * 2, "skipped_periods": 0,
                "schedule_gap_max_ms": 1.2, "rejected_frames": 0, "missing_frames": 0, "setpoints_accepted": 1,
                "setpoints_rejected": 0, "setpoints_superseded": 0, "commands_run": 0, "commands_refused": 0,
                "x": [0.5, 0.3], "setpoint": None}

    for k in range(2000):  # 2 s at 1 kHz, states at 5 Hz
        live.offer_state(status, k * 1_000_000)
        live.pump()
    assert len(calls) == 10  # status() is built only when a state is due
    got = client.messages(10)
    validator = jsonschema.Draft202012Validator(client.schema(TOPIC_STATE))
    for _, _, msg in got:
        validator.validate(msg)
    assert [msg["cycles"] for _, _, msg in got] == list(range(1, 11))


def test_nothing_is_encoded_for_a_topic_nobody_watches(live):
    for k in range(50):
        live.offer_cycle(np.zeros(LAYOUT.size), k * 10**9, header=header(k, k * 10**9, k))
        live.event({"t_ns": k, "level": 2, "name": "hil.operator", "message": "enable: ok"})
        live.pump()
    s = live.stats()
    assert (s["cycles_sent"], s["cycles_unwatched"], s["events_sent"], s["events_unwatched"]) == (0, 50, 0, 50)


# --- never blocking ----------------------------------------------------------------------------
def _stalled_client(live) -> FoxgloveClient:
    """A client that subscribes to everything and then never reads (its socket buffers fill)."""
    c = FoxgloveClient(live.url)
    c.subscribe(TOPIC_CYCLE, TOPIC_LOG, TOPIC_STATE)
    wait_subscribed(live, TOPIC_CYCLE, TOPIC_LOG, TOPIC_STATE)
    return c


def test_a_client_that_never_reads_never_blocks_the_send(live):
    """5000 cycle messages of ~5 kB (far more than the socket buffers hold) into a client that
    reads nothing: every pump returns; each message was handed to the SDK (which drops a slow
    client's oldest) or the client was gone (unwatched)."""
    c = _stalled_client(live)
    try:
        values = np.random.default_rng(1).normal(size=LAYOUT.size)
        for k in range(100_000):
            t = k * 1_000_000
            if live.offer_cycle(values, t, header=header(k, t, t)):
                live.pump()
        s = live.stats()
        assert s["cycles_offered"] == 5000
        assert s["cycles_sent"] + s["cycles_unwatched"] == 5000 and s["cycles_sent"] > 0
    finally:
        c.close()


def test_offers_never_wait_for_the_view_process_or_a_stalled_client():
    """100,000 cycles and events offered as fast as the loop can, to the view process with a
    client that never reads: every call returns, close() stops the process, and the counts
    balance: what was not sent was dropped (lost on a full socket, superseded or pushed out:
    counted) or found nobody watching."""
    live = LiveProcess("127.0.0.1:0", LAYOUT, events_max=256)
    c = _stalled_client(live)
    try:
        values = np.zeros(LAYOUT.size)
        record = staged_record(header(0, 0, 0), values)
        for k in range(100_000):
            live.offer_cycle(record, k * 1_000_000)
            live.event({"t_ns": k, "level": 2, "name": "hil.operator", "message": f"enable: {k}"})
    finally:
        live.close()
        c.close()
    assert live._proc.poll() == 0
    s = live.stats()
    assert s["cycles_offered"] == 5000 and s["events_offered"] == 100_000
    assert s["cycles_sent"] + s["cycles_dropped"] + s["cycles_unwatched"] + s["cycles_failed"] == 5000
    assert s["events_sent"] + s["events_dropped"] + s["events_unwatched"] + s["events_failed"] == 100_000
    assert s["cycles_pending"] == s["events_pending"] == 0 and s["bad_records"] == 0
    assert s["cycles_offered"] == s["cycles_lost"] + s["cycles_received"]
    assert s["events_offered"] == s["events_lost"] + s["events_received"]


def test_close_stops_the_view_process_and_frees_the_port():
    live = LiveProcess("127.0.0.1:0", LAYOUT)
    port, proc = live.port, live._proc
    assert port > 0 and proc.poll() is None and live.url == f"ws://127.0.0.1:{port}"
    live.close()
    live.close()  # idempotent
    assert proc.poll() == 0
    with socket.socket() as s:  # free again: nothing listens there (bound as a server binds)
        s.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        s.bind(("127.0.0.1", port))
    assert live.stats()["last_error"] is None
    with LocalLive(f"127.0.0.1:{port}", LAYOUT) as again:
        assert again.port == port


def test_a_view_process_that_dies_costs_the_loop_nothing_but_counts():
    """The view process killed under a running feed: each later offer returns (lost, counted,
    the reason kept), nothing raises into the loop, and close() still returns."""
    live = LiveProcess("127.0.0.1:0", LAYOUT)
    try:
        live._proc.kill()
        live._proc.wait()
        values = np.zeros(LAYOUT.size)
        for k in range(100):
            assert live.offer_cycle(values, k * 10**9, header=header(k, k * 10**9, k))
            live.event({"t_ns": k, "level": 2, "name": "hil.operator", "message": "enable: ok"})
            live.state({"cycles": k})
        assert (live.cycles_lost, live.events_lost, live.states_lost) == (100, 100, 100)
        assert "view process did not take it" in live.last_offer_error
    finally:
        live.close()
    assert "close" in live.stats()["last_error"]


def test_the_loop_process_gone_ends_the_view_process():
    """The loop's ends of the sockets closed (its process died): the view process exits by
    itself, its server stopped (no orphan keeps the port)."""
    live = LiveProcess("127.0.0.1:0", LAYOUT)
    proc = live._proc
    live._data.close()
    live._ctl.close()
    assert proc.wait(timeout=RECV_S) == 0


def test_the_loop_side_cost_function_runs():
    """hil bench quotes it; here only that it measures what it says (no time is asserted)."""
    r = offer_cost(calls=2000, rate_hz=1000.0, cycle_rate_hz=50.0)
    assert r["calls"] == 2000 and r["taken"] == 100
    assert r["median_ns"] > 0 and r["taken_median_ns"] > 0


# --- with the real loop ------------------------------------------------------------------------
def test_a_running_loops_record_and_status_go_live_as_recorded(embedded_cfg, tmp_path):
    """The in-process loop: its staged record (after the recorder's hand-off) arrives as the
    cycle the MCAP holds, and its status() validates against /hil/state's schema."""
    from hil.service import Service
    from logs.reader import iter_cycles

    path = tmp_path / "run.mcap"
    service = Service(embedded_cfg, path)
    try:
        service.loop.startup()
        service.loop.run(0.2)
        record = bytes(service.loop.stage.record)
        status = service.loop.operator.status()
        service.loop.shutdown()
    finally:
        service.close()
    layout = service.loop.layout
    by_cycle = {r["cycle"]: r for r in iter_cycles(path)}
    with LocalLive("127.0.0.1:0", layout) as live:
        c = FoxgloveClient(live.url)
        try:
            c.subscribe(TOPIC_CYCLE, TOPIC_STATE)
            wait_subscribed(live, TOPIC_CYCLE, TOPIC_STATE)
            assert live.offer_cycle(record, 0)
            live.state(status)
            live.pump()
            got = {topic: msg for topic, _, msg in c.messages(2)}
        finally:
            c.close()
    jsonschema.validate(got[TOPIC_CYCLE], c.schema(TOPIC_CYCLE))
    jsonschema.validate(got[TOPIC_STATE], c.schema(TOPIC_STATE))
    jsonschema.validate(status, STATE_SCHEMA)
    cycle = got[TOPIC_CYCLE]["cycle"]
    assert got[TOPIC_CYCLE] == json.loads(json.dumps(by_cycle[cycle]))  # (tuples as lists)
    assert got[TOPIC_STATE]["robot"] == embedded_cfg.robot.name and got[TOPIC_STATE]["cycles"] > 0
