"""The live view: an optional Foxglove WebSocket server for the daemon (``[live] foxglove``).

Foxglove (Open connection → Foxglove WebSocket → ``ws://127.0.0.1:8765``) then shows the run as
it happens, with the MCAP's topics and JSON schemas, so a layout made for a recorded file works
live: ``/hil/cycle`` (the recorder's cycle message, at ``cycle_rate_hz``), ``/hil/log`` (every
event, foxglove.Log) and ``/hil/state`` (the loop's status, as ``hil send cmd status`` answers).
The server is the ``foxglove-sdk`` package's.

The server runs in a process of its own (:class:`LiveProcess`, ``serve`` in a child Python):
the JSON encoding of a cycle (tens of microseconds) and the SDK's calls need the interpreter,
and on a thread of the loop's process they held the GIL the loop waits for (``hil bench
--only live`` quotes the loop with the view on and off). The loop's side (:class:`LiveFeed`)
sends bytes on a local SOCK_SEQPACKET socket, non-blocking, one message a send, and never waits:

- :meth:`LiveFeed.offer_cycle` takes a cycle only when one is due by the cycle's own time
  (``cycle_rate_hz``: by time, not every N-th cycle, so the rate holds whatever the loop's
  rate) and sends its bytes as they are (the staged record, no copy). Most cycles cost one
  comparison.
- :meth:`LiveFeed.event` sends the event's JSON; :meth:`LiveFeed.offer_state` builds the
  status and sends its JSON when one is due (``state_rate_hz``).
- A full socket (the view process behind) or a gone one (it died) loses that message, counted
  (``*_lost``); the loop goes on.

The view process keeps the newest cycle and state (newest wins, the others counted as dropped)
and at most ``events_max`` events, encodes what a client subscribed to, and hands it to the SDK,
which keeps a bounded backlog per client and drops a slow client's oldest: nothing waits for a
client. It runs at a lower priority (nice) on the CPUs the loop does not use (hil.rt moves it
there with the MCAP writer), and exits when the loop's end of the socket closes.

:class:`LocalLive` is the same pair in one process, with no thread: whoever drives it calls
:meth:`LocalLive.pump` (tests do, to send on a simulated clock).

Network rule: the server binds to a loopback address only (127.0.0.1, ::1) unless
``allow_remote`` is passed; nothing a client sends is acted on (no client publish, services or
parameters are advertised): the view only shows.
"""
from __future__ import annotations

import collections
import ipaddress
import os
import select
import socket
import statistics
import struct
import subprocess
import sys
import time
from typing import Callable

import numpy as np
import orjson

from hil.errors import ConfigError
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

DEFAULT_ADDRESS = "127.0.0.1:8765"  # Foxglove's own default connection string
DEFAULT_CYCLE_RATE_HZ = 50.0
DEFAULT_STATE_RATE_HZ = 5.0
EVENTS_MAX = 1024
# Messages the SDK keeps per client before it drops that client's oldest (uncounted here): its
# own default, about 15 s of every topic at the default rates, or a burst of 1024 events.
CLIENT_BACKLOG = 1024
# The server thread looks for new data this often at most [s] (and at least twice a cycle period).
POLL_S = 0.010
# The SDK's stop() returns before its listener is closed (a few ms later, on its own threads):
# close() waits at most this long for the port to be free [s].
CLOSE_WAIT_S = 2.0
_NF = struct.Struct("<I")
_NEVER = -(1 << 63)  # a due time every time stamp is past


def parse_address(text: str, allow_remote: bool = False) -> tuple[str, int]:
    """``"127.0.0.1:8765"`` or ``"[::1]:8765"`` → (host, port). The host is an IP address
    (no name to resolve) and, unless ``allow_remote``, a loopback one; port 0 binds an
    ephemeral port (tests). ConfigError names what is wrong and what is allowed."""
    where = f"[live] foxglove = {text!r}"
    if not isinstance(text, str):
        raise ConfigError(f"{where}: give \"HOST:PORT\" as a string, e.g. \"{DEFAULT_ADDRESS}\"")
    host, sep, port_text = text.strip().rpartition(":")
    if not sep or not host:
        raise ConfigError(f"{where}: give \"HOST:PORT\", e.g. \"{DEFAULT_ADDRESS}\" or \"[::1]:8765\"")
    if host.startswith("[") and host.endswith("]"):
        host = host[1:-1]
    try:
        ip = ipaddress.ip_address(host)
    except ValueError:
        raise ConfigError(f"{where}: host {host!r} is not an IP address; give one, e.g. 127.0.0.1 "
                          "(a name is not resolved)") from None
    try:
        port = int(port_text)
    except ValueError:
        raise ConfigError(f"{where}: port {port_text!r} is not a number; allowed are 0-65535 "
                          "(0: any free port)") from None
    if not 0 <= port <= 65535:
        raise ConfigError(f"{where}: port {port} is outside 0-65535 (0: any free port)")
    if not ip.is_loopback and not allow_remote:
        raise ConfigError(f"{where}: host {host} is not a loopback address; allowed are 127.0.0.1 (or "
                          "another 127.x.y.z) and ::1. Serving the live view to other machines must be "
                          "asked for explicitly (allow_remote)")
    return str(ip), port


def _wait_port_free(host: str, port: int, timeout_s: float) -> bool:
    """Until nothing listens on host:port (a probe binds it, as a new server would, with
    SO_REUSEADDR), at most ``timeout_s``; whether it is free."""
    family = socket.AF_INET6 if ":" in host else socket.AF_INET
    end = time.monotonic() + timeout_s
    while True:
        with socket.socket(family, socket.SOCK_STREAM) as probe:
            probe.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
            try:
                probe.bind((host, port))
                return True
            except OSError:
                if time.monotonic() >= end:
                    return False
        time.sleep(0.001)


def _positive(name: str, value: float) -> float:
    if not (isinstance(value, (int, float)) and value > 0 and value != float("inf")):
        raise ConfigError(f"[live] {name} = {value!r}: must be a positive, finite number [Hz]")
    return float(value)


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


class NullLive:
    """No live view (``[live] foxglove`` empty): the loop-side calls of :class:`LiveFeed`,
    doing nothing, so the loop calls them with no test of whether a server is there."""

    pid = None

    def cycle_due(self, t_ns: int) -> bool:
        return False

    def offer_cycle(self, record, t_ns: int, header: tuple | None = None) -> bool:
        return False

    def event(self, ev) -> None:
        pass

    def offer_state(self, make: Callable[[], dict], t_ns: int) -> bool:
        return False

    def close(self) -> None:
        pass


# --- the wire between the loop and the view process: one message a send (SOCK_SEQPACKET) -------
TAG_RECORD = b"R"  # a ring record of kind KIND_CYCLE or KIND_CYCLE_FRAMES (the loop's staged record)
TAG_CYCLE = b"C"   # CYCLE_HEADER's fields packed, then the float64 values
TAG_EVENT = b"E"   # the event's JSON (t_ns, level, name, message, ...)
TAG_STATE = b"S"   # u64 wall time [ns], then the status's JSON
TAG_QUERY = b"Q"   # + b"stats" or b"watched": answered with TAG_ANSWER + JSON
TAG_STOP = b"X"    # send what came before, stop the server, answer the final stats, exit
TAG_ANSWER = b"A"
TAG_READY = b"+"   # the view process's first message: JSON {"port"}; or TAG_FAILED + the reason
TAG_FAILED = b"!"
MESSAGE_MAX = 1 << 20  # the largest message either side takes [bytes] (a 7-DOF cycle is ~1.5 kB)
SOCKET_BUFFER = 1 << 20  # each direction's buffer: ~10 s of cycles at the default rate
START_TIMEOUT_S = 30.0  # the view process's start (Python, numpy, the SDK) and its server's bind
ANSWER_TIMEOUT_S = 10.0  # a query's answer (stats, watched: never asked in the loop's cycle)
VIEW_NICE = 5  # the view process yields to the MCAP writer on the CPUs they share
_T = struct.Struct("<Q")


class LiveFeed:
    """The loop's side of the live view: the due times, and each message handed to ``send``
    (a callable taking a list of buffers, sent as one message; it raises BlockingIOError when
    the view cannot take it now, OSError when the view is gone). Every call returns at once;
    nothing raises into the loop."""

    pid: int | None = None  # the view process's (LiveProcess), for hil.rt to move off the loop's CPU

    def __init__(self, send: Callable[[list], object], layout: CycleLayout, *,
                 cycle_rate_hz: float = DEFAULT_CYCLE_RATE_HZ, state_rate_hz: float = DEFAULT_STATE_RATE_HZ):
        self.cycle_rate_hz = _positive("cycle_rate_hz", cycle_rate_hz)
        self.state_rate_hz = _positive("state_rate_hz", state_rate_hz)
        self.layout = layout
        self._send = send
        self._cycle_period_ns = round(1e9 / self.cycle_rate_hz)
        self._state_period_ns = round(1e9 / self.state_rate_hz)
        self._cycle_due = self._state_due = _NEVER
        self.cycles_offered = self.events_offered = self.states_offered = 0
        self.cycles_lost = self.events_lost = self.states_lost = 0  # not taken by the view: full or gone
        self.events_failed = self.states_failed = 0  # could not be encoded here
        self.offer_errors = 0
        self.last_offer_error: str | None = None

    def _put(self, parts: list, kind: str) -> bool:
        try:
            self._send(parts)
            return True
        except BlockingIOError:  # the view process is behind: this one is lost, the next may go
            pass
        except OSError as exc:  # (gone: each later message fails here too, as cheaply)
            self.last_offer_error = f"{kind}: the view process did not take it: {type(exc).__name__}: {exc}"
        setattr(self, f"{kind}s_lost", getattr(self, f"{kind}s_lost") + 1)
        return False

    def cycle_due(self, t_ns: int) -> bool:
        """Whether offer_cycle would take a cycle at ``t_ns``: for a caller that must build the
        record first (a loop without a recorder, whose record is not staged), so it builds one
        only when it is due."""
        return t_ns >= self._cycle_due

    def offer_cycle(self, record, t_ns: int, header: tuple | None = None) -> bool:
        """Offer this cycle's record; it is sent only when a sample is due by ``t_ns`` (the
        cycle's start, any clock that only grows: the loop's monotonic time), at
        ``cycle_rate_hz``. ``record``: with ``header`` None, a whole ring record of kind
        KIND_CYCLE_FRAMES or KIND_CYCLE (the loop's staged record, once its header is packed);
        else the float64 values (an array, or bytes) and ``header`` CYCLE_HEADER's fields.
        Returns whether it was taken (a record that is no buffer is counted in
        ``offer_errors``, never raised: the loop goes on)."""
        if t_ns < self._cycle_due:
            return False
        due = self._cycle_due + self._cycle_period_ns
        # (the mean rate holds while cycles come; after a gap, the next sample a period on)
        self._cycle_due = due if due > t_ns else t_ns + self._cycle_period_ns
        try:
            if header is None:
                parts = [TAG_RECORD, memoryview(record)]
            else:
                parts = [TAG_CYCLE, CYCLE_HEADER.pack(*header), memoryview(record)]
        except (TypeError, BufferError, ValueError, struct.error) as exc:  # not a buffer: never the loop's error
            self.offer_errors += 1
            self.last_offer_error = f"offer_cycle: {type(exc).__name__}: {exc}"
            return False
        self.cycles_offered += 1
        self._put(parts, "cycle")
        return True

    def event(self, ev) -> None:
        """Offer an event: the loop's :class:`hil.operator.Event` (or a dict) with t_ns (wall)
        [ns], level (foxglove.Log's), name (the component) and message ("<kind>: <text>"), as
        the loop keeps and publishes it."""
        self.events_offered += 1
        try:
            data = orjson.dumps(ev if isinstance(ev, dict) else ev._asdict())
        except (TypeError, AttributeError, orjson.JSONEncodeError) as exc:
            self.events_failed += 1
            self.last_offer_error = f"event: {type(exc).__name__}: {exc}"
            return
        self._put([TAG_EVENT, data], "event")

    def offer_state(self, make: Callable[[], dict], t_ns: int) -> bool:
        """Call ``make`` (the loop's ``status``) and offer its dict when a state is due by
        ``t_ns`` (as offer_cycle's), at ``state_rate_hz``; returns whether it did."""
        if t_ns < self._state_due:
            return False
        due = self._state_due + self._state_period_ns
        self._state_due = due if due > t_ns else t_ns + self._state_period_ns
        self.state(make())
        return True

    def state(self, status: dict, t_wall_ns: int | None = None) -> None:
        """Offer a status dict now (newest wins); ``t_wall_ns`` its time, else now."""
        self.states_offered += 1
        try:
            data = orjson.dumps(status)
        except (TypeError, orjson.JSONEncodeError) as exc:
            self.states_failed += 1
            self.last_offer_error = f"state: {type(exc).__name__}: {exc}"
            return
        self._put([TAG_STATE, _T.pack(time.time_ns() if t_wall_ns is None else t_wall_ns), data], "state")

    def _merge(self, view: dict) -> dict:
        """The view's counts with this side's: offered = sent + dropped + unwatched + pending +
        failed for each kind, once the view has taken what was sent (dropped: lost here, or
        superseded or pushed out there)."""
        out = dict(view)
        for kind in ("cycle", "event", "state"):
            offered, lost = getattr(self, f"{kind}s_offered"), getattr(self, f"{kind}s_lost")
            out[f"{kind}s_offered"] = offered
            out[f"{kind}s_lost"] = lost
            out[f"{kind}s_dropped"] = lost + view.get(f"{kind}s_dropped", 0)
        out["events_failed"] = self.events_failed + view.get("events_failed", 0)
        out["states_failed"] = self.states_failed + view.get("states_failed", 0)
        out["offer_errors"] = self.offer_errors
        out["last_offer_error"] = self.last_offer_error
        return out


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
            if not _wait_port_free(self.host, self.port, CLOSE_WAIT_S):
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


class LiveProcess(LiveFeed):
    """The daemon's live view: the server in a child process (``serve``). The loop's messages go
    on a data socket the loop's end of which never blocks; queries, their answers and the stop
    on a control socket (so a query from another thread cannot change how the loop's sends
    behave). Construction returns once the server listens (``port``, ``url``), or raises
    ConfigError with the child's reason (e.g. the port in use). :meth:`close` (or ``with``) has
    it send what it holds, stop and exit; its final counts stay in :meth:`stats`."""

    def __init__(self, address: str, layout: CycleLayout, *, cycle_rate_hz: float = DEFAULT_CYCLE_RATE_HZ,
                 state_rate_hz: float = DEFAULT_STATE_RATE_HZ, events_max: int = EVENTS_MAX,
                 allow_remote: bool = False, name: str = "hil", client_backlog: int = CLIENT_BACKLOG):
        host, _ = parse_address(address, allow_remote)  # (the config's words, before anything starts)
        if not (isinstance(events_max, int) and events_max >= 1):
            raise ConfigError(f"[live] events_max = {events_max!r}: must be an integer >= 1")
        data, data_far = socket.socketpair(socket.AF_UNIX, socket.SOCK_SEQPACKET)
        ctl, ctl_far = socket.socketpair(socket.AF_UNIX, socket.SOCK_SEQPACKET)
        data.setsockopt(socket.SOL_SOCKET, socket.SO_SNDBUF, SOCKET_BUFFER)
        data_far.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, SOCKET_BUFFER)
        data.setblocking(False)
        ctl.settimeout(ANSWER_TIMEOUT_S)
        self._data, self._ctl = data, ctl
        super().__init__(data.sendmsg, layout, cycle_rate_hz=cycle_rate_hz, state_rate_hz=state_rate_hz)
        spec = {"data_fd": data_far.fileno(), "control_fd": ctl_far.fileno(), "address": address,
                "n_joints": layout.n_joints, "task_dim": layout.task_dim, "events_max": events_max,
                "allow_remote": allow_remote, "name": name, "client_backlog": client_backlog}
        self._final: dict | None = None
        try:
            self._proc = subprocess.Popen([sys.executable, "-c", "import sys; from hil.live import serve; "
                                           "sys.exit(serve(sys.argv[1]))", orjson.dumps(spec).decode()],
                                          pass_fds=(data_far.fileno(), ctl_far.fileno()), stdin=subprocess.DEVNULL)
        finally:
            data_far.close()
            ctl_far.close()
        self.pid = self._proc.pid
        try:
            first = self._answer(START_TIMEOUT_S, "its start")
        except ConfigError:
            self._kill()
            raise
        if first[:1] != TAG_READY:
            self._kill()
            raise ConfigError(first[1:].decode(errors="replace") if first[:1] == TAG_FAILED else
                              f"[live] the view process answered its start with {first[:64]!r}")
        self.port: int = orjson.loads(first[1:])["port"]
        self.url = f"ws://[{host}]:{self.port}" if ":" in host else f"ws://{host}:{self.port}"

    def _answer(self, timeout_s: float, what: str) -> bytes:
        self._ctl.settimeout(timeout_s)
        try:
            msg = self._ctl.recv(MESSAGE_MAX)
        except TimeoutError:
            raise ConfigError(f"[live] the view process gave no answer to {what} within {timeout_s:g} s") from None
        if not msg:
            try:
                code = self._proc.wait(timeout=CLOSE_WAIT_S)
            except subprocess.TimeoutExpired:
                code = "still running"
            raise ConfigError(f"[live] the view process closed its end ({code}) before it answered {what}")
        return msg

    def _ask(self, name: bytes) -> dict:
        self._ctl.sendall(TAG_QUERY + name)
        msg = self._answer(ANSWER_TIMEOUT_S, name.decode())
        if msg[:1] != TAG_ANSWER:
            raise ConfigError(f"[live] the view process answered {name.decode()} with {msg[:64]!r}")
        return orjson.loads(msg[1:])

    def watched(self) -> dict[str, bool]:
        """{topic: whether a client is subscribed to it}, asked of the view process."""
        return self._ask(b"watched")

    def stats(self) -> dict:
        """Both sides' counts (LiveFeed._merge): asked of the view process while it runs (it
        first takes everything sent before the question), its final ones after close."""
        return self._merge(self._final if self._final is not None else self._ask(b"stats"))

    def _kill(self) -> None:
        self._data.close()
        self._ctl.close()
        if self._proc.poll() is None:
            self._proc.kill()
        self._proc.wait()

    def close(self) -> None:
        """The view process sends what it holds, stops its server (the port is free again once
        this returns) and exits; idempotent."""
        if self._ctl.fileno() < 0:
            return
        try:
            self._ctl.sendall(TAG_STOP)
            msg = self._answer(ANSWER_TIMEOUT_S + CLOSE_WAIT_S, "stop")
            self._final = orjson.loads(msg[1:]) if msg[:1] == TAG_ANSWER else {"last_error": repr(msg[:64])}
            self._proc.wait(timeout=ANSWER_TIMEOUT_S)
        except (OSError, ConfigError, subprocess.TimeoutExpired, orjson.JSONDecodeError) as exc:
            self._final = {"last_error": f"close: {type(exc).__name__}: {exc}"}
        finally:
            self._kill()

    def __enter__(self) -> "LiveProcess":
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


def offer_cost(n_joints: int = 7, task_dim: int = 6, calls: int = 20_000, rate_hz: float = 1000.0,
               cycle_rate_hz: float = DEFAULT_CYCLE_RATE_HZ, frame_bytes: int = 17 * 12) -> dict:
    """The loop-side cost of :meth:`LiveFeed.offer_cycle` on a staged record (the loop's path):
    a view process serving 127.0.0.1 (an ephemeral port) with no client, ``calls``
    offers on simulated cycle times ``1/rate_hz`` apart. Returns the median and 99th percentile
    [ns] over all calls, and the median of the calls that took a sample (a send). For ``hil
    bench``; the numbers depend on this machine, so no test asserts them."""
    layout = CycleLayout(n_joints, task_dim)
    values = np.arange(layout.size, dtype="<f8")
    header = (0, 0, 0, 0, 0, 0, 0, 3, 0, -1)
    payload = _NF.pack(frame_bytes) + CYCLE_HEADER.pack(*header) + values.tobytes() + bytes(frame_bytes)
    record = memoryview(bytearray(RECORD_HEADER.pack(KIND_CYCLE_FRAMES, len(payload)) + payload))
    step = round(1e9 / rate_hz)
    clock = time.perf_counter_ns
    all_ns, taken_ns = [], []
    with LiveProcess("127.0.0.1:0", layout, cycle_rate_hz=cycle_rate_hz) as live:
        offer = live.offer_cycle
        for k in range(calls):
            t0 = clock()
            took = offer(record, k * step)
            dt = clock() - t0
            all_ns.append(dt)
            if took:
                taken_ns.append(dt)
    all_ns.sort()
    return {"calls": calls, "median_ns": statistics.median(all_ns),
            "p99_ns": all_ns[min(len(all_ns) - 1, int(0.99 * len(all_ns)))],
            "taken": len(taken_ns), "taken_median_ns": statistics.median(taken_ns) if taken_ns else None}
