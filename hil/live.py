"""The live view: an optional Foxglove WebSocket server in the daemon (``[live] foxglove``).

Foxglove (Open connection → Foxglove WebSocket → ``ws://127.0.0.1:8765``) then shows the run as
it happens, with the MCAP's topics and JSON schemas, so a layout made for a recorded file works
live: ``/hil/cycle`` (the recorder's cycle message, at ``cycle_rate_hz``), ``/hil/log`` (every
event, foxglove.Log) and ``/hil/state`` (the loop's status, as ``hil send cmd status`` answers).
The server is the ``foxglove-sdk`` package's (its WebSocket server runs on threads of its own).

The loop never waits for it. The loop-side calls only store a reference or append to a bounded
deque and return at once, under no lock:

- :meth:`LiveServer.offer_cycle` takes a cycle only when one is due by the cycle's own time
  (``cycle_rate_hz``: by time, not every N-th cycle, so the rate holds whatever the loop's
  rate), copies its bytes (one ``bytes()``) into a slot where the newest wins; a sample the
  server thread had not sent yet is counted as dropped. Most cycles cost one comparison.
- :meth:`LiveServer.event` appends to a deque of at most ``events_max``; the oldest are
  dropped (and counted) when the server thread falls behind.
- :meth:`LiveServer.offer_state` / :meth:`LiveServer.state`: the newest status wins, at
  ``state_rate_hz``.

A server thread (``pump``) does the JSON encoding (the same message as the MCAP writer's, made
by :func:`logs.schema.cycle_message`) and hands the bytes to the SDK, which keeps a bounded
backlog per client and drops a slow client's oldest messages: nothing here waits for a client.
With no client subscribed to a topic nothing is encoded for it. The thread holds the GIL while it
encodes (tens of us, ``cycle_rate_hz`` times a second): the cost the loop can see, quoted by
``hil bench`` with the live view on and off.

Network rule: the server binds to a loopback address only (127.0.0.1, ::1) unless
``allow_remote`` is passed; nothing a client sends is acted on (no client publish, services or
parameters are advertised): the view only shows.
"""
from __future__ import annotations

import collections
import ipaddress
import socket
import statistics
import struct
import threading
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
    """No live view (``[live] foxglove`` empty): the loop-side calls of :class:`LiveServer`,
    doing nothing, so the loop calls them with no test of whether a server is there."""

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


class LiveServer:
    """A Foxglove WebSocket server for one loop: ``address`` "HOST:PORT" (loopback unless
    ``allow_remote``), the cycle record's ``layout``. Started on construction; :meth:`close`
    (or ``with``) stops its thread and the server and frees the port.

    ``threaded=False``: no server thread; whoever drives it calls :meth:`pump` (tests do, to
    send on a simulated clock). The loop-side calls (``offer_cycle``, ``event``,
    ``offer_state``, ``state``) are for one thread, the loop's."""

    def __init__(self, address: str, layout: CycleLayout, *, cycle_rate_hz: float = DEFAULT_CYCLE_RATE_HZ,
                 state_rate_hz: float = DEFAULT_STATE_RATE_HZ, events_max: int = EVENTS_MAX,
                 allow_remote: bool = False, name: str = "hil", client_backlog: int = CLIENT_BACKLOG,
                 threaded: bool = True):
        self.host, port = parse_address(address, allow_remote)
        self.cycle_rate_hz = _positive("cycle_rate_hz", cycle_rate_hz)
        self.state_rate_hz = _positive("state_rate_hz", state_rate_hz)
        if not (isinstance(events_max, int) and events_max >= 1):
            raise ConfigError(f"[live] events_max = {events_max!r}: must be an integer >= 1")
        self.layout = layout
        # Loop side: the due times (by the callers' clock) and the newest-wins slots.
        self._cycle_period_ns = round(1e9 / self.cycle_rate_hz)
        self._state_period_ns = round(1e9 / self.state_rate_hz)
        self._cycle_due = self._state_due = _NEVER
        self._cycle_seq = self._state_seq = 0
        self._cycle: tuple | None = None  # (seq, header or None, bytes)
        self._state: tuple | None = None  # (seq, wall ns, status dict)
        self._events: collections.deque = collections.deque(maxlen=events_max)
        self.events_offered = 0
        self.offer_errors = 0
        self.last_offer_error: str | None = None
        # Server side (counts written only by pump's thread)
        self._cycle_sent_seq = self._state_sent_seq = 0
        self.cycles_sent = self.cycles_dropped = self.cycles_unwatched = self.cycles_failed = 0
        self.events_sent = self.events_unwatched = self.events_failed = 0
        self.states_sent = self.states_dropped = self.states_unwatched = self.states_failed = 0
        self.bad_records = self.thread_errors = 0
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
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        if threaded:
            poll = min(POLL_S, 0.5 / self.cycle_rate_hz, 0.5 / self.state_rate_hz)
            self._thread = threading.Thread(target=self._run, args=(poll,), name="hil-live", daemon=True)
            self._thread.start()

    @property
    def url(self) -> str:
        host = f"[{self.host}]" if ":" in self.host else self.host
        return f"ws://{host}:{self.port}"

    def watched(self) -> dict[str, bool]:
        """{topic: whether a client is subscribed to it} (the SDK takes subscriptions on its own
        threads: a caller that needs a subscriber waits on this)."""
        return {TOPIC_CYCLE: self._ch_cycle.has_sinks(), TOPIC_LOG: self._ch_log.has_sinks(),
                TOPIC_STATE: self._ch_state.has_sinks()}

    # --- the loop's side: store and return ----------------------------------------------------
    def cycle_due(self, t_ns: int) -> bool:
        """Whether offer_cycle would take a cycle at ``t_ns``: for a caller that must build the
        record first (a loop without a recorder, whose record is not staged), so it builds one
        only when it is due."""
        return t_ns >= self._cycle_due

    def offer_cycle(self, record, t_ns: int, header: tuple | None = None) -> bool:
        """Offer this cycle's record; it is taken (copied) only when a sample is due by ``t_ns``
        (the cycle's start, any clock that only grows: the loop's monotonic time), at
        ``cycle_rate_hz``. ``record``: with ``header`` None, a whole ring record of kind
        KIND_CYCLE_FRAMES or KIND_CYCLE (the loop's staged record, once its header is packed);
        else the float64 values (an array, or bytes) and ``header`` CYCLE_HEADER's
        fields. Returns whether it was taken (a record that is no buffer is counted in
        ``offer_errors``, never raised: the loop goes on)."""
        if t_ns < self._cycle_due:
            return False
        due = self._cycle_due + self._cycle_period_ns
        # (the mean rate holds while cycles come; after a gap, the next sample a period on)
        self._cycle_due = due if due > t_ns else t_ns + self._cycle_period_ns
        try:
            data = bytes(record)
        except (TypeError, BufferError, ValueError) as exc:  # not a buffer: never the loop's error
            self.offer_errors += 1
            self.last_offer_error = f"offer_cycle: {type(exc).__name__}: {exc}"
            return False
        seq = self._cycle_seq + 1
        self._cycle_seq = seq
        self._cycle = (seq, header, data)
        return True

    def event(self, ev) -> None:
        """Offer an event: the loop's :class:`hil.operator.Event` (or a dict) with t_ns (wall)
        [ns], level (foxglove.Log's), name (the component) and message ("<kind>: <text>"), as
        the loop keeps and publishes it."""
        self.events_offered += 1
        self._events.append(ev)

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
        seq = self._state_seq + 1
        self._state_seq = seq
        self._state = (seq, time.time_ns() if t_wall_ns is None else t_wall_ns, status)

    # --- the server's side ----------------------------------------------------------------------
    def _cycle_json(self, header: tuple | None, data: bytes) -> tuple[int, bytes]:
        if header is None:
            header, raw = split_record(data)
        else:
            raw = data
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
        slot = self._cycle
        if slot is not None and slot[0] != self._cycle_sent_seq:
            seq, header, data = slot
            self.cycles_dropped += seq - self._cycle_sent_seq - 1  # superseded before they were sent
            self._cycle_sent_seq = seq
            if self._ch_cycle.has_sinks():
                try:
                    t, msg = self._cycle_json(header, data)
                    self._ch_cycle.log(msg, log_time=t)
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
            try:
                ev = q.popleft()
            except IndexError:  # (cannot happen with one consumer; kept for safety of the thread)
                break
            if not watched:
                self.events_unwatched += 1
                continue
            try:
                rec = log_record(ev)
                ts = rec["timestamp"]
                self._ch_log.log(orjson.dumps(rec), log_time=ts["sec"] * 1_000_000_000 + ts["nsec"])
                self.events_sent += 1
                n += 1
            except (ValueError, TypeError, KeyError, AttributeError, orjson.JSONEncodeError) as exc:
                self.events_failed += 1
                self._failed("event", exc)
        slot = self._state
        if slot is not None and slot[0] != self._state_sent_seq:
            seq, t, status = slot
            self.states_dropped += seq - self._state_sent_seq - 1
            self._state_sent_seq = seq
            if self._ch_state.has_sinks():
                try:
                    self._ch_state.log(orjson.dumps(status), log_time=t)
                    self.states_sent += 1
                    n += 1
                except (TypeError, orjson.JSONEncodeError) as exc:
                    self.states_failed += 1
                    self._failed("state", exc)
            else:
                self.states_unwatched += 1
        return n

    def _run(self, poll_s: float) -> None:
        while True:
            stopping = self._stop.wait(poll_s)
            try:
                self.pump()  # (after close was asked: what came before it)
            except Exception as exc:  # noqa: BLE001 - the view must outlive a bug in one message
                self.thread_errors += 1
                self.last_error = f"server thread: {type(exc).__name__}: {exc}"
            if stopping:
                return

    def stats(self) -> dict:
        """What was offered and what became of it. cycles_offered: samples taken (at the rate);
        *_dropped: superseded or pushed out before the server thread took them; *_unwatched:
        taken while no client subscribed to the topic (not encoded). Once the thread has caught
        up, offered = sent + dropped + unwatched + pending + failed (bad_records: all the
        records that could not be encoded; last_error says why the last one was not)."""
        pending_events = len(self._events)
        cycle_pending = 1 if self._cycle is not None and self._cycle[0] != self._cycle_sent_seq else 0
        return {"url": self.url, "cycles_offered": self._cycle_seq, "cycles_sent": self.cycles_sent,
                "cycles_dropped": self.cycles_dropped, "cycles_unwatched": self.cycles_unwatched,
                "cycles_pending": cycle_pending, "cycles_failed": self.cycles_failed,
                "events_offered": self.events_offered, "events_sent": self.events_sent,
                "events_dropped": max(0, self.events_offered - self.events_sent - self.events_unwatched
                                      - self.events_failed - pending_events),
                "events_unwatched": self.events_unwatched, "events_pending": pending_events,
                "events_failed": self.events_failed,
                "states_offered": self._state_seq, "states_sent": self.states_sent,
                "states_dropped": self.states_dropped, "states_unwatched": self.states_unwatched,
                "states_failed": self.states_failed,
                "bad_records": self.bad_records, "thread_errors": self.thread_errors,
                "last_error": self.last_error, "offer_errors": self.offer_errors,
                "last_offer_error": self.last_offer_error}

    def close(self) -> None:
        """Stop the server thread and the server; returns once the port is free (or after
        CLOSE_WAIT_S, with last_error saying it was not). Idempotent."""
        if self._thread is not None:
            self._stop.set()
            self._thread.join()
            self._thread = None
        if self._server is not None:
            self._server.stop()
            self._server = None
            for ch in (self._ch_cycle, self._ch_log, self._ch_state):
                ch.close()
            if not _wait_port_free(self.host, self.port, CLOSE_WAIT_S):
                self.last_error = f"close: {self.url} still listening {CLOSE_WAIT_S} s after the server stopped"

    def __enter__(self) -> "LiveServer":
        return self

    def __exit__(self, *exc) -> None:
        self.close()


def offer_cost(n_joints: int = 7, task_dim: int = 6, calls: int = 20_000, rate_hz: float = 1000.0,
               cycle_rate_hz: float = DEFAULT_CYCLE_RATE_HZ, frame_bytes: int = 17 * 12) -> dict:
    """The loop-side cost of :meth:`LiveServer.offer_cycle` on a staged record (the loop's path):
    a server on 127.0.0.1 (an ephemeral port) with its thread running and no client, ``calls``
    offers on simulated cycle times ``1/rate_hz`` apart. Returns the median and 99th percentile
    [ns] over all calls, and the median of the calls that took a sample (a copy). For ``hil
    bench``; the numbers depend on this machine, so no test asserts them."""
    layout = CycleLayout(n_joints, task_dim)
    values = np.arange(layout.size, dtype="<f8")
    header = (0, 0, 0, 0, 0, 0, 0, 3, 0, -1)
    payload = _NF.pack(frame_bytes) + CYCLE_HEADER.pack(*header) + values.tobytes() + bytes(frame_bytes)
    record = memoryview(bytearray(RECORD_HEADER.pack(KIND_CYCLE_FRAMES, len(payload)) + payload))
    step = round(1e9 / rate_hz)
    clock = time.perf_counter_ns
    all_ns, taken_ns = [], []
    with LiveServer("127.0.0.1:0", layout, cycle_rate_hz=cycle_rate_hz) as live:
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
