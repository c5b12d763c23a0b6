"""Zenoh on this host only: session config, the setpoint subscriber, a setpoint publisher.

Every session has multicast scouting and gossip off and explicit ``tcp/127.0.0.1:PORT``
endpoints, so nothing leaves the machine unless the config names a router elsewhere.
No Python callback runs on Zenoh's threads: samples wait in Zenoh's own FIFO (Rust side) and the
loop thread polls it with ``try_recv`` (~0.1 us when empty). A Python callback would have to take
the GIL from the spinning loop thread, and each such hand-off was measured to stall the loop for
1-3 ms on this machine.
"""
from __future__ import annotations

import json
import time

import zenoh

from hil.commands import read_command
from hil.config import Config
from hil.errors import ConfigError
from hil.intake import SetpointMessage, newest_within, verdict, verdict_of
from hil.setpoint import SETPOINT_JSON_SCHEMA


SESSION_MODES = ("peer", "client")  # hil.config.ZenohMode's values; a router is zenohd's job


def session_config(listen=(), connect=(), config_file: str | None = None, mode: str = "peer") -> zenoh.Config:
    """A ``mode`` session ("peer" or "client") on exactly these endpoints, scouting and gossip off.

    A client reaches everything through the routers in ``connect`` (and listens only on
    ``listen``, usually empty); a peer listens on ``listen`` and connects to ``connect``.
    ``config_file``: a Zenoh JSON5 config whose security settings (TLS, user/password
    authentication, access control) are used as they are; endpoints, mode and scouting are then
    set here, so a file can never turn multicast scouting back on.
    """
    mode = str(mode)
    if mode not in SESSION_MODES:
        raise ConfigError(f"Zenoh mode {mode!r}: allowed are {', '.join(map(repr, SESSION_MODES))}")
    if mode == "client" and not connect:
        raise ConfigError("a Zenoh client needs a router to connect to, e.g. tcp/127.0.0.1:7447")
    if config_file:
        try:
            conf = zenoh.Config.from_file(str(config_file))
        except Exception as exc:  # zenoh raises its own ZError
            raise ConfigError(f"[zenoh] config_file = {str(config_file)!r}: not a usable Zenoh "
                              f"config ({exc})") from exc
    else:
        conf = zenoh.Config()
    conf.insert_json5("mode", json.dumps(mode))
    conf.insert_json5("scouting/multicast/enabled", "false")
    conf.insert_json5("scouting/gossip/enabled", "false")
    conf.insert_json5("listen/endpoints", json.dumps(list(listen)))
    conf.insert_json5("connect/endpoints", json.dumps(list(connect)))
    return conf


def key(robot: str, leaf: str) -> str:
    return f"hil/{robot}/{leaf}"


# Samples and queries Zenoh holds for the loop between two polls, in rings: when a peer sends
# faster than the loop takes them, the oldest are overwritten (a stream's newest wins) on Zenoh's
# side, without Python. (A FIFO, full, made Zenoh's receiving task wait: a flood of setpoints then
# held back every other message, status queries too.) A poll takes at most the ring's content.
SETPOINT_RING = 64
# Commands are taken in order, [zenoh] commands_per_cycle a cycle (none superseded: each needs
# its reply), so their ring is deeper: a burst of junk queries must not overwrite a status or a
# disable before the loop gets to it (64 did, under hil.flood's ~3000 queries a second).
COMMAND_RING = 1024
# Status has its own queryable (hil/<robot>/status, a read: access control lets every user ask),
# answered one a cycle apart from the commands: a flood of commands cannot keep it waiting.
STATUS_RING = 64
SETPOINT_FIFO = SETPOINT_RING  # (the name hil.bench uses)


# A reply goes with its query's QoS (zenoh 1.x ignores the replier's): the peer's get() chooses,
# and its default is congestion control BLOCK. The loop thread answers, so a reply to a peer
# whose link is full (a flooding peer that does not read its replies) waited there for as long
# as the link stayed full, hundreds of ms under hil.flood. Every query that arrives is therefore
# taken as DROP: its reply waits at most DROP_WAIT_US for room on that link, then is dropped
# (that peer's reply is lost, not the loop's cycle). DROP_WAIT_US is also the most the loop's
# state and event puts wait (Zenoh's default, 1000 us, is a whole period).
DROP_WAIT_US = 50
_REPLIES_NEVER_BLOCK = [{"messages": ["query"], "flows": ["ingress"], "overwrite": {"congestion_control": "drop"}}]


_SCHEMA_JSON = json.dumps(SETPOINT_JSON_SCHEMA).encode()  # hil/<robot>/schema's reply, made once


def link_config(cfg: Config) -> zenoh.Config:
    """The controller's session: :func:`session_config` on ``[zenoh]``'s endpoints and file, every
    query it receives taken as congestion control DROP, and DROP_WAIT_US to wait for room."""
    z = cfg.zenoh
    conf = session_config(z.listen, z.connect, z.config_file, z.mode)
    # (after the file's own rules, if it has any)
    conf.insert_json5("qos/network", json.dumps(json.loads(conf.get_json("qos/network")) + _REPLIES_NEVER_BLOCK))
    conf.insert_json5("transport/link/tx/queue/congestion_control/drop/wait_before_drop", str(DROP_WAIT_US))
    return conf


class ZenohLink:
    """The robot's Zenoh face, the loop's :class:`hil.operator.OperatorIO`.

    - subscriber ``hil/<robot>/setpoint`` (streamed setpoints), polled by ``poll()``;
    - queryable ``hil/<robot>/cmd`` (commands), polled by ``poll_commands()``;
    - queryable ``hil/<robot>/status`` (the status command's reply, as a read), ``poll_status()``;
    - queryable ``hil/<robot>/schema``: the setpoint JSON Schema;
    - publishers ``hil/<robot>/state`` (telemetry, ``[zenoh] state_rate_hz`` a second) and ``hil/<robot>/events``
      (refused setpoints, faults, command results);
    - liveliness token ``hil/<robot>/alive``.

    Everything is polled or put from the loop thread; no Python callback runs on Zenoh's threads.
    """

    def __init__(self, cfg: Config, task_dim: int):
        self.cfg, self.task_dim = cfg, task_dim
        self.session = None
        self.superseded = 0  # setpoints skipped by poll() for a newer one of the same poll
        self.failure = self.pid = None  # (in the caller's process, which is there while it runs)
        self.busy = 0  # (none refused for it: the caller takes the queries it polls)

    def open(self) -> None:
        self.session = zenoh.open(link_config(self.cfg))
        robot = self.cfg.robot.name
        self._sub = self.session.declare_subscriber(key(robot, "setpoint"),
                                                    zenoh.handlers.RingChannel(SETPOINT_RING))
        self._cmd = self.session.declare_queryable(key(robot, "cmd"), zenoh.handlers.RingChannel(COMMAND_RING))
        self._status = self.session.declare_queryable(key(robot, "status"), zenoh.handlers.RingChannel(STATUS_RING))
        self._schema = self.session.declare_queryable(key(robot, "schema"),
                                                      zenoh.handlers.RingChannel(COMMAND_RING))
        self._state = self.session.declare_publisher(key(robot, "state"),
                                                     congestion_control=zenoh.CongestionControl.DROP)
        self._events = self.session.declare_publisher(key(robot, "events"))
        self._token = self.session.liveliness().declare_token(key(robot, "alive"))

    def poll_status(self, limit: int = 1) -> list:
        """At most ``limit`` queries waiting on hil/<robot>/status; each must get ``reply()``."""
        return _take(self._status, limit)

    def poll_commands(self, limit: int = COMMAND_RING) -> list:
        """At most ``limit`` queries waiting on hil/<robot>/cmd, oldest first (the others wait
        for the next poll); each must get ``reply()``. Up to ``limit`` schema queries are
        answered here."""
        for q in _take(self._schema, limit):
            q.reply(q.key_expr, _SCHEMA_JSON)
            q.drop()
        return _take(self._cmd, limit)

    def command(self, query, limit: int) -> tuple:
        """The query's command, parsed here (hil.operator.OperatorIO.command); a setpoint
        command's verdict is the caller's to make."""
        cmd, why = read_command(*self.payload(query, limit), limit)
        return cmd, why, None

    @staticmethod
    def payload(query, limit: int) -> tuple[int, bytes | None]:
        """A query's payload size, and its bytes when it has some and is at most ``limit``
        bytes long (a longer one is never copied out of Zenoh)."""
        p = query.payload
        if p is None:
            return 0, None
        n = len(p)
        return n, p.to_bytes() if n <= limit else None

    @staticmethod
    def reply(query, payload: bytes) -> None:
        query.reply(query.key_expr, payload)
        query.drop()

    def publish_state(self, state: dict) -> None:
        self._state.put(json.dumps(state).encode())

    def publish_event(self, event) -> None:
        self._events.put(event.to_json())

    def apply_config(self, cfg) -> None:
        self.cfg = cfg

    def poll(self, limit: int = SETPOINT_RING, max_bytes: int | None = None,
             first_may_exceed: bool = True) -> list[SetpointMessage]:
        """The newest setpoints waiting, validated: at most ``limit`` of them, together at most
        ``max_bytes`` long (the newest always when ``first_may_exceed``: a cycle's first); the
        older ones are counted in ``superseded``, never decoded. On the loop thread, between the
        replies and the law: its cost is setpoint latency (the verdict of an {"x0": ...} message
        took 80 us at p50 in the loop, cold, before hil.setpoint's fast path, 45 us with it;
        measured)."""
        sample = self._sub.try_recv()
        if sample is None:  # nearly every cycle
            return []
        samples = [sample]
        try_recv = self._sub.try_recv
        for _ in range(SETPOINT_RING):  # (at most what the ring held, and what came meanwhile)
            sample = try_recv()
            if sample is None:
                break
            samples.append(sample)
        keep = newest_within([len(s.payload) for s in samples], limit, max_bytes, first_may_exceed)
        self.superseded += len(samples) - keep
        # the sample's own key: a put on a wildcard key (hil/<robot>/*) arrives here too
        return [self.verdict(str(s.key_expr), s.payload.to_bytes()) for s in samples[len(samples) - keep:]]

    def verdict(self, source: str, raw: bytes) -> SetpointMessage:
        """``raw``'s verdict with this link's config (:func:`hil.intake.verdict`)."""
        return verdict(self.cfg, self.task_dim, source, raw)

    def verdict_of(self, source: str, msg) -> SetpointMessage:
        """A parsed setpoint's verdict with this link's config (:func:`hil.intake.verdict_of`)."""
        return verdict_of(self.cfg, self.task_dim, source, msg)

    def close(self) -> None:
        if self.session is not None:
            for entity in (self._token, self._sub, self._cmd, self._status, self._schema, self._state, self._events):
                entity.undeclare()
            self.session.close()
            self.session = None


class SetpointPublisher:
    """A separate session that publishes setpoints to a robot (used by ``hil demo``, tests)."""

    def __init__(self, robot: str, connect: tuple[str, ...]):
        self.session = zenoh.open(session_config(connect=connect))
        self.pub = self.session.declare_publisher(key(robot, "setpoint"))

    def wait_for_subscriber(self, timeout_s: float = 3.0) -> bool:
        return wait_for_subscriber(self.pub, timeout_s)

    def put(self, setpoint: dict) -> None:
        self.pub.put(json.dumps(setpoint).encode())

    def close(self) -> None:
        self.pub.undeclare()
        self.session.close()


def _take(queryable, limit: int) -> list:
    """At most ``limit`` queries waiting on ``queryable``'s channel, oldest first."""
    out = []
    while len(out) < limit:
        q = queryable.try_recv()
        if q is None:
            break
        out.append(q)
    return out


def wait_for_subscriber(publisher, timeout_s: float = 3.0) -> bool:
    """Wait until a publisher has a matching subscriber, so the first put is not lost."""
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if publisher.matching_status.matching:
            return True
        time.sleep(0.005)
    return False


def free_tcp_port() -> int:
    """A TCP port on 127.0.0.1 that is free now (for tests and the demo)."""
    import socket

    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]
