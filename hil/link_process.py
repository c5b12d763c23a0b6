"""The operator link: Zenoh in a process of its own, and the loop's side of it.

Under a flood of commands, the loop's own calls into Zenoh (taking a query off its ring, a
reply, the final response a query's drop sends) waited on locks Zenoh's receiving threads held,
and those threads, on the other CPU with the flooding peer, were descheduled while they held
them: a cycle spent up to 958 ms in the operator's steps, 1,288 periods skipped in 10 s. So the
loop's process no longer speaks Zenoh. :class:`LinkProcess` starts ``hil.link_server.serve`` in a
child Python, which holds the session (:class:`hil.zenoh_io.ZenohLink`, as before: the same
endpoints, keys, access control, scouting off), takes what the network sends, makes the
setpoints' verdicts (size, bounded parse, validation: the costly part, now off the loop's CPU)
and forwards them, newest first, on local SOCK_SEQPACKET sockets. The loop's side
(:class:`LinkProcess`, the loop's :class:`hil.operator.OperatorIO`) only reads and writes those
sockets, non-blocking, a bounded number of messages a call: it never waits for the network.

The wire, one message a send:

- setpoints (child → loop): SETPOINT_HEAD (the child's running count of setpoints it skipped
  for newer ones, the payload's size: what the loop's budget a cycle needs, read without
  unpickling), then the :class:`hil.intake.SetpointMessage` (``hil.intake.encode_verdict``);
- commands and status reads (child → loop), one socket each (their budgets a cycle differ): a
  :class:`ForwardedQuery` (``encode_query``: the command parsed in the child, a setpoint
  command's verdict made there) (the queries the child refused because the loop had too many
  waiting are counted in the shared page, ``busy``); the child holds the Zenoh query until the
  loop's reply comes back, or QUERY_HOLD_S;
- out (loop → child): TAG_REPLY + query id + the reply's bytes, TAG_STATE + the pickled state
  telemetry, TAG_EVENT + the pickled event (the child encodes and puts them);
- control, both ways, never used in a cycle: the config at the start and at a live reload (the
  child validates with it from then on; each carries a generation, and a verdict the loop takes
  with an older one is made again here), the child's READY or FAILED, stats, stop.

Pickle and marshal are safe here: both ends are this program, and what the network sent is only
ever in them as the child's parsed, bounded verdict of it.

The child runs at LINK_NICE on the CPUs the loop does not use (hil.rt moves it there with the
MCAP writer) and exits when the loop's end of the sockets closes. If it dies, every later call
here fails as cheaply, ``failure`` says why, and the operator reacts (hil.operator: hold, an
ERROR event).
"""
from __future__ import annotations

import marshal
import mmap
import os
import pickle
import socket
import struct
import subprocess
import sys
from typing import NamedTuple

from hil import child_control
from hil.commands import Command
from hil.errors import ConfigError
from hil.intake import SetpointMessage, decode_verdict, newest_within, verdict, verdict_of

TAG_REPLY, TAG_STATE, TAG_EVENT = b"R", b"S", b"E"  # out (loop → child)
TAG_CONFIG, TAG_STATS, TAG_STOP = b"C", b"?", child_control.TAG_STOP  # control (loop → child)
TAG_READY, TAG_FAILED, TAG_ANSWER = b"+", b"!", child_control.TAG_ANSWER  # control (child → loop)
WHO = "[zenoh] the operator link's process"  # (how its errors name it)
QUERY_ID = struct.Struct("<Q")
# The child's running count of the messages it has sent on each of its sockets, in a shared
# page: a poll reads it (a memory read) and calls the kernel only when there is something new,
# so the loop's polls cost no system call while the network is quiet (the wait's spin polls
# the setpoints every few microseconds).
SENT = struct.Struct("Q")  # (native: a memoryview cast takes no byte order)
SENT_INDEX = {"sp": 0, "cmd": 1, "st": 2, "busy": 3}  # (busy: the queries it answered "busy", a count too)
LIVENESS_EVERY = 1000  # status polls between two looks at the status socket regardless: a closed one is the child gone
SETPOINT_HEAD = struct.Struct("<QI")  # a setpoint message's: the child's superseded count, the payload's size
MESSAGE_MAX = child_control.MESSAGE_MAX  # the largest control message either side takes (a config is ~9 kB)
SETPOINT_MESSAGE_MAX = 32 << 10  # a verdict's message at most: the child drops its parsed value, then its text, to fit
QUERY_MESSAGE_MAX = 64 << 10  # a forwarded query's message at most: its parsed command, or the refusal's reason
# Reads a poll makes at most: the loop's setpoint socket holds fewer messages than this
# (SETPOINT_BUFFER), so one poll sees the newest (and the loop's cost a poll stays bounded).
SETPOINT_READS = 64
SETPOINT_BUFFER = 32 << 10  # a small buffer: what waits there is fresh (the child keeps the newest)
QUERY_BUFFER = 1 << 20  # commands and status reads waiting for the loop
OUT_BUFFER = 1 << 20  # replies, telemetry and events waiting for the child
START_TIMEOUT_S = 30.0  # the child's start (Python, zenoh) and its session's open
ANSWER_TIMEOUT_S = 10.0  # a control question's answer (stats, stop: never in a cycle)
LINK_NICE = 3  # the child yields to the MCAP writer on the CPUs they share, under a flood too


class ForwardedQuery(NamedTuple):
    """A command or status query the child holds, as the loop sees it: a command parsed there
    (hil.commands.read_command), a setpoint command's verdict made there too."""

    id: int
    command: object = None  # hil.commands.Command, or None: refused (``error``), or a status read
    error: str | None = None
    verdict: bytes | None = None  # a setpoint command's (hil.intake.encode_verdict)


def encode_query(q: ForwardedQuery) -> bytes:
    """A forwarded query's message: marshal, as a verdict's (hil.intake), the command as its
    name and arguments (a parsed JSON object)."""
    cmd = q.command
    return marshal.dumps((q.id, None if cmd is None else cmd.name, None if cmd is None else cmd.args,
                          q.error, q.verdict))


def decode_query(data) -> ForwardedQuery:
    qid, name, args, error, verdict = marshal.loads(data)
    return ForwardedQuery(qid, None if name is None else Command(name, args), error, verdict)


class LinkProcess:
    """The loop's :class:`hil.operator.OperatorIO` on the operator link's process (module doc).
    :meth:`open` starts the child and returns once its Zenoh session is open, or raises
    ConfigError with the child's reason; :meth:`close` stops it."""

    def __init__(self, cfg, task_dim: int):
        self.cfg, self.task_dim = cfg, task_dim
        self.generation = 0  # the config's, as sent to the child (apply_config)
        self.superseded = 0  # setpoints skipped for newer ones: the child's and this side's
        self._superseded_here = 0
        self.failure: str | None = None
        self.lost = {"replies": 0, "states": 0, "events": 0}  # not taken by the child: full or gone
        self.truncated = 0  # messages longer than this side's buffers (never sent: the child keeps within them)
        self.pid: int | None = None
        self._sp_buf = memoryview(bytearray(SETPOINT_MESSAGE_MAX))
        self._sent = (0, 0, 0, 0)  # (the shared counts once open: a memoryview of the child's page)
        self._seen = [0, 0, 0]  # the counts as of the last drained read of each socket
        self._status_polls = 0
        self._query_buf = memoryview(bytearray(QUERY_MESSAGE_MAX))
        self._proc = None
        self._final: dict | None = None

    # --- start and stop ---------------------------------------------------------------------------
    def open(self) -> None:
        pairs = [socket.socketpair(socket.AF_UNIX, socket.SOCK_SEQPACKET) for _ in range(5)]
        (self._sp, sp_far), (self._cmd, cmd_far), (self._st, st_far), (self._out, out_far), \
            (self._ctl, ctl_far) = pairs
        for near, far, size in ((self._sp, sp_far, SETPOINT_BUFFER), (self._cmd, cmd_far, QUERY_BUFFER),
                                (self._st, st_far, QUERY_BUFFER)):
            near.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, size)
            far.setsockopt(socket.SOL_SOCKET, socket.SO_SNDBUF, size)
            near.setblocking(False)
        self._out.setsockopt(socket.SOL_SOCKET, socket.SO_SNDBUF, OUT_BUFFER)
        out_far.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, OUT_BUFFER)
        self._out.setblocking(False)
        fars = (sp_far, cmd_far, st_far, out_far, ctl_far)
        counts_fd = os.memfd_create("hil-link-sent")
        os.ftruncate(counts_fd, SENT.size * len(SENT_INDEX))
        self._sent_map = mmap.mmap(counts_fd, 0)
        self._sent = memoryview(self._sent_map).cast(SENT.format)
        fds = [f.fileno() for f in fars] + [counts_fd]
        try:
            self._proc = subprocess.Popen([sys.executable, "-c", "import sys; from hil.link_server import serve; "
                                           "sys.exit(serve(sys.argv[1]))", ",".join(map(str, fds))],
                                          pass_fds=fds, stdin=subprocess.DEVNULL,
                                          start_new_session=True)  # (a terminal's Ctrl-C is the loop's to handle)
        finally:
            for f in fars:
                f.close()
            os.close(counts_fd)
        self.pid = self._proc.pid
        try:
            self._ctl.settimeout(ANSWER_TIMEOUT_S)
            self._ctl.sendall(TAG_CONFIG + pickle.dumps((self.cfg, self.task_dim, self.generation)))
            first = self._answer(START_TIMEOUT_S, "its start")
        except (ConfigError, OSError) as exc:
            self._kill()
            if isinstance(exc, ConfigError):
                raise
            raise ConfigError(f"[zenoh] the operator link's process did not start: {exc}") from exc
        if first[:1] != TAG_READY:
            self._kill()
            raise ConfigError(first[1:].decode(errors="replace") if first[:1] == TAG_FAILED else
                              f"[zenoh] the operator link's process answered its start with {first[:64]!r}")

    def _answer(self, timeout_s: float, what: str) -> bytes:
        return child_control.answer(self._ctl, self._proc, timeout_s, what, WHO, ANSWER_TIMEOUT_S)

    def stats(self) -> dict:
        """The child's counts (asked while it runs; its last ones after close) and this side's."""
        child = self._final
        if child is None:
            self._ctl.sendall(TAG_STATS)
            msg = self._answer(ANSWER_TIMEOUT_S, "stats")
            child = pickle.loads(msg[1:])
        return {**child, "lost": dict(self.lost), "busy": self.busy, "superseded": self.superseded,
                "failure": self.failure}

    def close(self) -> None:
        """The child answers what the loop sent, closes its session and exits; idempotent."""
        if self._proc is None or self._ctl.fileno() < 0:
            return
        try:
            self._final = child_control.stop(self._ctl, self._proc, pickle.loads, pickle.UnpicklingError,
                                             ANSWER_TIMEOUT_S, ANSWER_TIMEOUT_S, WHO)
        finally:
            self._kill()

    def _kill(self) -> None:
        for s in (self._sp, self._cmd, self._st, self._out, self._ctl):
            s.close()
        if isinstance(self._sent, memoryview):
            last = tuple(self._sent)  # (the last counts stay)
            self._sent.release()
            self._sent_map.close()
            self._sent = last
        if self._proc.poll() is None:
            self._proc.kill()
        self._proc.wait()

    def _gone(self, exc_or_what) -> None:
        if self.failure is None:
            code = self._proc.poll() if self._proc is not None else None
            self.failure = (f"the operator link's process (pid {self.pid}) is gone"
                            f"{'' if code is None else f' (exit {code})'}: {exc_or_what}")

    # --- the loop's calls: non-blocking, bounded ----------------------------------------------------
    def _read(self, i: int, sock, limit: int, buf: memoryview, look: bool = False) -> list[bytes]:
        """At most ``limit`` messages waiting on ``sock`` (counter ``i``), each copied out of
        ``buf`` (received into it: a recv(n) allocates n bytes a call, empty or not). None is
        read while the child's count has not moved since the last drained read, unless
        ``look``. One longer than ``buf`` (never sent: the child keeps within it) is counted in
        ``truncated`` and skipped."""
        sent = self._sent[i]
        if sent == self._seen[i] and not look:
            return []
        out = []
        recv_into, size = sock.recv_into, len(buf)
        try:
            while len(out) < limit:
                n = recv_into(buf, 0, socket.MSG_TRUNC)  # (the message's whole length, Linux)
                if not n:  # (the child closed its end)
                    self._gone("its socket closed")
                    self._seen[i] = sent
                    break
                if n > size:
                    self.truncated += 1
                    continue
                out.append(bytes(buf[:n]))
        except BlockingIOError:
            self._seen[i] = sent  # (drained: what the count said is in hand)
        except OSError as exc:
            self._gone(f"{type(exc).__name__}: {exc}")
            self._seen[i] = sent
        return out

    def poll(self, limit: int, max_bytes: int | None = None, first_may_exceed: bool = True) -> list[SetpointMessage]:
        """The newest setpoint verdicts waiting (hil.operator.OperatorIO.poll): at most
        ``limit``, together at most ``max_bytes`` of their payloads; the older ones counted in
        ``superseded``."""
        raw = self._read(0, self._sp, SETPOINT_READS, self._sp_buf)
        if not raw:
            return []
        heads = [SETPOINT_HEAD.unpack_from(m) for m in raw]
        keep = newest_within([size for _s, size in heads], limit, max_bytes, first_may_exceed)
        self._superseded_here += len(raw) - keep
        self.superseded = heads[-1][0] + self._superseded_here
        out = [decode_verdict(memoryview(m)[SETPOINT_HEAD.size:]) for m in raw[len(raw) - keep:]]
        if out and out[-1].generation != self.generation:
            out = [self._again(m) for m in out]
        return out

    def _again(self, m: SetpointMessage) -> SetpointMessage:
        """A verdict made with a config older than the running one: made again here (a setpoint
        the old limits accepted may be over the new ones)."""
        if m.generation == self.generation or m.request is None or m.msg is None:
            return m
        return verdict_of(self.cfg, self.task_dim, m.source, m.msg, m.raw, m.t_ns)._replace(
            size=m.size, generation=self.generation)

    def _queries(self, i: int, sock, limit: int, look: bool = False) -> list[ForwardedQuery]:
        return [decode_query(m) for m in self._read(i, sock, limit, self._query_buf, look)]

    @property
    def busy(self) -> int:
        """Queries the child answered "busy" itself: the loop already had too many waiting."""
        return self._sent[SENT_INDEX["busy"]]

    def poll_commands(self, limit: int) -> list[ForwardedQuery]:
        return self._queries(1, self._cmd, limit)

    def poll_status(self, limit: int) -> list[ForwardedQuery]:
        self._status_polls += 1
        look = self._status_polls % LIVENESS_EVERY == 0  # (a quiet child's death shows only on its socket)
        return self._queries(2, self._st, limit, look)

    def command(self, query: ForwardedQuery, limit: int) -> tuple:
        """The command the child parsed (hil.operator.OperatorIO.command), with its setpoint's
        verdict made there (again here if a reload made it stale)."""
        sp = None if query.verdict is None else self._again(decode_verdict(query.verdict))
        return query.command, query.error, sp

    def _send(self, parts: list, kind: str) -> None:
        try:
            self._out.sendmsg(parts)
        except BlockingIOError:  # the child is behind: this one is lost (counted)
            self.lost[kind] += 1
        except OSError as exc:
            self.lost[kind] += 1
            self._gone(f"{type(exc).__name__}: {exc}")

    def reply(self, query: ForwardedQuery, payload: bytes) -> None:
        self._send([TAG_REPLY, QUERY_ID.pack(query.id), payload], "replies")

    def publish_state(self, state: dict) -> None:
        self._send([TAG_STATE, pickle.dumps(state, pickle.HIGHEST_PROTOCOL)], "states")

    def publish_event(self, event) -> None:
        self._send([TAG_EVENT, pickle.dumps(event, pickle.HIGHEST_PROTOCOL)], "events")

    def apply_config(self, cfg) -> None:
        """A live reload's config: the child validates with it from now on (sent on the control
        socket, which loses nothing), and a verdict still made with the old one is made again."""
        self.cfg = cfg
        self.generation += 1
        try:
            self._ctl.sendall(TAG_CONFIG + pickle.dumps((cfg, self.task_dim, self.generation)))
        except OSError as exc:
            self._gone(f"{type(exc).__name__}: {exc}")

    def verdict(self, source: str, raw: bytes) -> SetpointMessage:
        """``raw``'s verdict with the running config, here (as the child makes it)."""
        return verdict(self.cfg, self.task_dim, source, raw)

    def verdict_of(self, source: str, msg) -> SetpointMessage:
        return verdict_of(self.cfg, self.task_dim, source, msg)
