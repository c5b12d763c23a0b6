"""The live view's server side (hil.live has the loop's): the Foxglove WebSocket server of the
``foxglove-sdk`` package, fed the loop's messages, and ``serve``, the view process's main.

:class:`LiveServer` takes the loop's messages (:meth:`LiveServer.receive`: the newest cycle and
state win, at most ``events_max`` events wait) and at each :meth:`LiveServer.pump` encodes what
a client subscribed to (the MCAP writer's messages: :func:`logs.schema.cycle_message`, the
foxglove.Log of each event) and hands it to the SDK, which keeps a bounded backlog per client
and drops a slow client's oldest: nothing here waits for a client.

:func:`serve` runs it in the view process :class:`hil.live.LiveProcess` starts; :class:`LocalLive`
is the loop's side and the server in one process with no thread, whoever drives it calling
:meth:`LocalLive.pump` (tests, on a simulated clock).
"""
from __future__ import annotations

import collections
import os
import select
import socket
import struct

import numpy as np
import orjson

from hil.errors import ConfigError
from hil.live import (
    CLIENT_BACKLOG,
    CLOSE_WAIT_S,
    DEFAULT_CYCLE_RATE_HZ,
    DEFAULT_STATE_RATE_HZ,
    EVENTS_MAX,
    MESSAGE_MAX,
    POLL_S,
    TAG_ANSWER,
    TAG_CYCLE,
    TAG_EVENT,
    TAG_FAILED,
    TAG_QUERY,
    TAG_READY,
    TAG_RECORD,
    TAG_STATE,
    TAG_STOP,
    VIEW_NICE,
    LiveFeed,
    parse_address,
    wait_port_free,
)
from logs.schema import (
    CYCLE_HEADER,
    FOXGLOVE_LOG_SCHEMA,
    KIND_CYCLE,
    KIND_CYCLE_FRAMES,
    RECORD_HEADER,
    STATE_SCHEMA,
    TOPIC_CYCLE,
    TOPIC_LOG,
    TOPIC_STATE,
    CycleLayout,
    cycle_json_schema,
    cycle_message,
)

_NF = struct.Struct("<I")
_T = struct.Struct("<Q")


def split_record(data: bytes) -> tuple[tuple, memoryview]:
    """(CYCLE_HEADER's fields, the float64 values' bytes) of a ring record of kind KIND_CYCLE
    or KIND_CYCLE_FRAMES (u8 kind, u32 length, payload: see logs.schema), e.g. the loop's
    staged record. ValueError for anything else."""
    if len(data) < RECORD_HEADER.size:
        raise ValueError(f"cycle record of {len(data)} bytes: shorter than its {RECORD_HEADER.size}-byte header")
    kind, length = RECORD_HEADER.unpack_from(data)
    mv = memoryview(data)[RECORD_HEADER.size:]
    if length != len(mv):
        raise ValueError(f"cycle record says {length} payload bytes and carries {len(mv)}")
    if kind == KIND_CYCLE_FRAMES:
        (nf,) = _NF.unpack_from(mv)
        if not _NF.size + CYCLE_HEADER.size + nf <= len(mv):
            raise ValueError(f"cycle record of {len(mv)} bytes cannot hold {nf} frame bytes")
        mv = mv[_NF.size:len(mv) - nf]
    elif kind != KIND_CYCLE:
        raise ValueError(f"record of kind {kind}: a cycle record is of kind {KIND_CYCLE} or {KIND_CYCLE_FRAMES}")
    return CYCLE_HEADER.unpack_from(mv), mv[CYCLE_HEADER.size:]


def log_record(ev) -> dict:
    """The /hil/log message of an event (the loop's :class:`hil.operator.Event`, or a dict
    with its t_ns, level, name and message), as the MCAP writer writes it (foxglove.Log)."""
    if not isinstance(ev, dict):
        ev = ev._asdict()  # (an Event: converted here, on the server thread, not in the loop)
    t = int(ev["t_ns"])
    return {"level": int(ev["level"]), "name": ev["name"], "message": ev["message"], "file": "", "line": 0,
            "timestamp": {"sec": t // 1_000_000_000, "nsec": t % 1_000_000_000}}


class LiveServer:
    """The server side: a Foxglove WebSocket server on ``address`` "HOST:PORT" (loopback unless
    ``allow_remote``) for cycle records of ``layout``, fed messages by :meth:`receive` and
    sending what is new at each :meth:`pump`. One thread calls both (the view process's). Started
    on construction; :meth:`close` stops the server and frees the port."""

    def __init__(self, address: str, layout: CycleLayout, *, events_max: int = EVENTS_MAX,
                 allow_remote: bool = False, name: str = "hil", client_backlog: int = CLIENT_BACKLOG):
        self.host, port = parse_address(address, allow_remote)
        if not (isinstance(events_max, int) and events_max >= 1):
            raise ConfigError(f"[live] events_max = {events_max!r}: must be an integer >= 1")
        self.layout = layout
        self._cycle: tuple | None = None  # (tag, message) of the newest cycle not yet sent
        self._state: bytes | None = None  # the newest state message not yet sent
        self._events: collections.deque = collections.deque()
        self.events_max = events_max
        self.cycles_received = self.events_received = self.states_received = 0
        self.cycles_sent = self.cycles_dropped = self.cycles_unwatched = self.cycles_failed = 0
        self.events_sent = self.events_dropped = self.events_unwatched = self.events_failed = 0
        self.states_sent = self.states_dropped = self.states_unwatched = 0
        self.bad_records = self.bad_messages = 0
        self.last_error: str | None = None

        import foxglove  # here: the SDK (and its runtime) loads only when the live view is on

        self._context = foxglove.Context()
        self._ch_cycle = foxglove.Channel(TOPIC_CYCLE, schema=cycle_json_schema(layout), context=self._context)
        self._ch_log = foxglove.Channel(TOPIC_LOG, schema=FOXGLOVE_LOG_SCHEMA, context=self._context)
        self._ch_state = foxglove.Channel(TOPIC_STATE, schema=STATE_SCHEMA, context=self._context)
        try:
            self._server = foxglove.start_server(name=name, host=self.host, port=port, context=self._context,
                                                 message_backlog_size=client_backlog)
        except RuntimeError as exc:  # the SDK's FoxgloveError, e.g. the port in use
            raise ConfigError(f"[live] foxglove = {address!r}: the live view's server did not start: {exc}") from exc
        self.port: int = self._server.port

    @property
    def url(self) -> str:
        host = f"[{self.host}]" if ":" in self.host else self.host
        return f"ws://{host}:{self.port}"

    def watched(self) -> dict[str, bool]:
        """{topic: whether a client is subscribed to it} (the SDK takes subscriptions on its own
        threads: a caller that needs a subscriber waits on this)."""
        return {TOPIC_CYCLE: self._ch_cycle.has_sinks(), TOPIC_LOG: self._ch_log.has_sinks(),
                TOPIC_STATE: self._ch_state.has_sinks()}

    def receive(self, msg: bytes) -> None:
        """Take one message of the loop's (TAG_RECORD, TAG_CYCLE, TAG_EVENT, TAG_STATE): the
        newest cycle and state win; at most ``events_max`` events wait, the oldest pushed out."""
        tag = msg[:1]
        if tag == TAG_RECORD or tag == TAG_CYCLE:
            self.cycles_received += 1
            if self._cycle is not None:
                self.cycles_dropped += 1  # superseded before it was sent
            self._cycle = msg
        elif tag == TAG_EVENT:
            self.events_received += 1
            if len(self._events) >= self.events_max:
                self._events.popleft()
                self.events_dropped += 1
            self._events.append(msg)
        elif tag == TAG_STATE:
            self.states_received += 1
            if self._state is not None:
                self.states_dropped += 1
            self._state = msg
        else:
            self.bad_messages += 1
            self.last_error = f"message of tag {tag!r}: not one of the loop's"

    def _cycle_json(self, msg: bytes) -> tuple[int, bytes]:
        if msg[:1] == TAG_RECORD:
            header, raw = split_record(memoryview(msg)[1:])
        else:
            if len(msg) < 1 + CYCLE_HEADER.size:
                raise ValueError(f"cycle message of {len(msg)} bytes: shorter than its header")
            header = CYCLE_HEADER.unpack_from(msg, 1)
            raw = memoryview(msg)[1 + CYCLE_HEADER.size:]
        if len(raw) != 8 * self.layout.size:
            raise ValueError(f"cycle {header[0]} carries {len(raw)} value bytes; the layout for "
                             f"{self.layout.n_joints} joints, task dim {self.layout.task_dim} has "
                             f"{self.layout.size} values ({8 * self.layout.size} bytes)")
        values = np.frombuffer(raw, dtype="<f8")
        # orjson: NaN and infinity (a failed law's terms) as null, as the MCAP writer has them
        return header[2], orjson.dumps(cycle_message(header, values, self.layout))

    def _failed(self, what: str, exc: Exception) -> None:
        self.bad_records += 1
        self.last_error = f"{what}: {type(exc).__name__}: {exc}"

    def pump(self) -> int:
        """Send what is new: the newest cycle, every queued event, the newest state. Returns the
        messages handed to the server. Never waits for a client."""
        n = 0
        msg, self._cycle = self._cycle, None
        if msg is not None:
            if self._ch_cycle.has_sinks():
                try:
                    t, data = self._cycle_json(msg)
                    self._ch_cycle.log(data, log_time=t)
                    self.cycles_sent += 1
                    n += 1
                except (ValueError, TypeError, IndexError, struct.error) as exc:
                    self.cycles_failed += 1
                    self._failed("cycle record", exc)
            else:
                self.cycles_unwatched += 1
        q = self._events
        watched = self._ch_log.has_sinks()
        while q:
            msg = q.popleft()
            if not watched:
                self.events_unwatched += 1
                continue
            try:
                rec = log_record(orjson.loads(memoryview(msg)[1:]))
                ts = rec["timestamp"]
                self._ch_log.log(orjson.dumps(rec), log_time=ts["sec"] * 1_000_000_000 + ts["nsec"])
                self.events_sent += 1
                n += 1
            except (ValueError, TypeError, KeyError, AttributeError, orjson.JSONEncodeError) as exc:
                self.events_failed += 1
                self._failed("event", exc)
        msg, self._state = self._state, None
        if msg is not None:
            if self._ch_state.has_sinks():
                (t,) = _T.unpack_from(msg, 1)
                self._ch_state.log(bytes(memoryview(msg)[1 + _T.size:]), log_time=t)
                self.states_sent += 1
                n += 1
            else:
                self.states_unwatched += 1
        return n

    def stats(self) -> dict:
        """What was received and what became of it: *_dropped superseded (cycles, states) or
        pushed out (events) before they were sent; *_unwatched taken while no client subscribed
        to the topic (not encoded); bad_records: the records that could not be encoded
        (last_error says why the last one was not)."""
        return {"url": self.url,
                "cycles_received": self.cycles_received, "cycles_sent": self.cycles_sent,
                "cycles_dropped": self.cycles_dropped, "cycles_unwatched": self.cycles_unwatched,
                "cycles_pending": int(self._cycle is not None), "cycles_failed": self.cycles_failed,
                "events_received": self.events_received, "events_sent": self.events_sent,
                "events_dropped": self.events_dropped, "events_unwatched": self.events_unwatched,
                "events_pending": len(self._events), "events_failed": self.events_failed,
                "states_received": self.states_received, "states_sent": self.states_sent,
                "states_dropped": self.states_dropped, "states_unwatched": self.states_unwatched,
                "states_pending": int(self._state is not None),
                "bad_records": self.bad_records, "bad_messages": self.bad_messages, "last_error": self.last_error}

    def close(self) -> None:
        """Stop the server; returns once the port is free (or after CLOSE_WAIT_S, with
        last_error saying it was not). Idempotent."""
        if self._server is not None:
            self._server.stop()
            self._server = None
            for ch in (self._ch_cycle, self._ch_log, self._ch_state):
                ch.close()
            if not wait_port_free(self.host, self.port, CLOSE_WAIT_S):
                self.last_error = f"close: {self.url} still listening {CLOSE_WAIT_S} s after the server stopped"


class LocalLive(LiveFeed):
    """The feed and the server in one process, with no thread: each message goes straight to
    the server, and the caller sends with :meth:`pump` (tests, on a simulated clock)."""

    def __init__(self, address: str, layout: CycleLayout, *, cycle_rate_hz: float = DEFAULT_CYCLE_RATE_HZ,
                 state_rate_hz: float = DEFAULT_STATE_RATE_HZ, events_max: int = EVENTS_MAX,
                 allow_remote: bool = False, name: str = "hil", client_backlog: int = CLIENT_BACKLOG):
        super().__init__(self._deliver, layout, cycle_rate_hz=cycle_rate_hz, state_rate_hz=state_rate_hz)
        self.server = LiveServer(address, layout, events_max=events_max, allow_remote=allow_remote, name=name,
                                 client_backlog=client_backlog)
        self.port, self.url = self.server.port, self.server.url

    def _deliver(self, parts: list) -> None:
        self.server.receive(b"".join(parts))

    def pump(self) -> int:
        return self.server.pump()

    def watched(self) -> dict[str, bool]:
        return self.server.watched()

    def stats(self) -> dict:
        return self._merge(self.server.stats())

    def close(self) -> None:
        self.server.close()

    def __enter__(self) -> "LocalLive":
        return self

    def __exit__(self, *exc) -> None:
        self.close()


def _drain(data: socket.socket, server: LiveServer) -> bool:
    """Every message waiting on the data socket into the server; False once the loop's end closed."""
    while True:
        try:
            msg = data.recv(MESSAGE_MAX, socket.MSG_DONTWAIT)
        except BlockingIOError:
            return True
        if not msg:
            return False
        server.receive(msg)


def serve(spec_json: str) -> int:
    """The view process (LiveProcess's child): the server, fed from the data socket, until the
    loop asks it to stop or its end closes (the loop's process is gone)."""
    spec = orjson.loads(spec_json)
    data = socket.socket(fileno=spec["data_fd"])
    ctl = socket.socket(fileno=spec["control_fd"])
    try:
        os.nice(VIEW_NICE)
    except OSError:
        pass
    try:
        server = LiveServer(spec["address"], CycleLayout(spec["n_joints"], spec["task_dim"]),
                            events_max=spec["events_max"], allow_remote=spec["allow_remote"], name=spec["name"],
                            client_backlog=spec["client_backlog"])
    except ConfigError as exc:
        ctl.sendall(TAG_FAILED + str(exc).encode())
        return 1
    ctl.sendall(TAG_READY + orjson.dumps({"port": server.port}))
    errors = 0
    open_ = True
    try:
        while open_:
            ready, _, _ = select.select([data, ctl], [], [], POLL_S)
            if data in ready:
                open_ = _drain(data, server)
            if ctl in ready:
                msg = ctl.recv(MESSAGE_MAX)
                if not msg:
                    return 0
                open_ = _drain(data, server) and open_  # (what was sent before the question first)
                if msg[:1] == TAG_STOP:
                    server.pump()
                    server.close()
                    ctl.sendall(TAG_ANSWER + orjson.dumps({**server.stats(), "thread_errors": errors}))
                    return 0
                answer = server.watched() if msg == TAG_QUERY + b"watched" else {**server.stats(),
                                                                                "thread_errors": errors}
                ctl.sendall(TAG_ANSWER + orjson.dumps(answer))
            try:
                server.pump()
            except Exception as exc:  # noqa: BLE001 - the view must outlive a bug in one message
                errors += 1
                server.last_error = f"pump: {type(exc).__name__}: {exc}"
        return 0
    finally:
        server.close()
