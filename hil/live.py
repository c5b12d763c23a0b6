"""The live view: an optional Foxglove WebSocket server for the daemon (``[live] foxglove``).

Foxglove (Open connection → Foxglove WebSocket → ``ws://127.0.0.1:8765``) then shows the run as
it happens, with the MCAP's topics and JSON schemas, so a layout made for a recorded file works
live: ``/hil/cycle`` (the recorder's cycle message, at ``cycle_rate_hz``), ``/hil/log`` (every
event, foxglove.Log) and ``/hil/state`` (the loop's status, as ``hil send cmd status`` answers).
The server is the ``foxglove-sdk`` package's.

The server (``hil.live_server``) runs in a process of its own: :class:`LiveProcess` starts
``hil.live_server.serve`` in a child Python. The JSON encoding of a cycle (tens of
microseconds) and the SDK's calls need the interpreter, and on a thread of the loop's process
they would hold the GIL the loop waits for (``hil bench --only live`` quotes the loop with the
view on and off). The loop's side (:class:`LiveFeed`) sends bytes on a local SOCK_SEQPACKET
socket, non-blocking, one message a send, and never waits:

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

``hil.live_server.LocalLive`` is the same pair in one process, with no thread: whoever drives it
calls its ``pump`` (tests do, to send on a simulated clock).

Network rule: the server binds to a loopback address only (127.0.0.1, ::1) unless
``allow_remote`` is passed; nothing a client sends is acted on (no client publish, services or
parameters are advertised): the view only shows.
"""
from __future__ import annotations

import ipaddress
import socket
import statistics
import struct
import subprocess
import sys
import time
from typing import Callable

import numpy as np
import orjson

from hil import child_control
from hil.errors import ConfigError
from logs.schema import (
    CYCLE_HEADER,
    KIND_CYCLE_FRAMES,
    RECORD_HEADER,
    CycleLayout,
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


def wait_port_free(host: str, port: int, timeout_s: float) -> bool:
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
TAG_STOP, TAG_ANSWER = child_control.TAG_STOP, child_control.TAG_ANSWER  # (stop, and a query's answer)
TAG_READY = b"+"   # the view process's first message: JSON {"port"}; or TAG_FAILED + the reason
TAG_FAILED = b"!"
MESSAGE_MAX = child_control.MESSAGE_MAX  # the largest message either side takes (a 7-DOF cycle is ~1.5 kB)
WHO = "[live] the view process"  # (how its errors name it)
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
            self._proc = subprocess.Popen([sys.executable, "-c", "import sys; from hil.live_server import serve; "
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
        return child_control.answer(self._ctl, self._proc, timeout_s, what, WHO, CLOSE_WAIT_S)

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
            self._final = child_control.stop(self._ctl, self._proc, orjson.loads, orjson.JSONDecodeError,
                                             ANSWER_TIMEOUT_S + CLOSE_WAIT_S, ANSWER_TIMEOUT_S, WHO)
        finally:
            self._kill()

    def __enter__(self) -> "LiveProcess":
        return self

    def __exit__(self, *exc) -> None:
        self.close()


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
