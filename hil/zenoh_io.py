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
from typing import NamedTuple

import zenoh

from hil.config import Config
from hil.errors import ConfigError, SetpointError
from hil.setpoint import SETPOINT_JSON_SCHEMA, SetpointRequest, parse_setpoint


def session_config(listen=(), connect=(), config_file: str | None = None) -> zenoh.Config:
    """A peer session on exactly these endpoints, scouting and gossip off.

    ``config_file``: a Zenoh JSON5 config whose security settings (TLS, user/password
    authentication, access control) are used as they are; endpoints, mode and scouting are then
    set here, so a file can never turn multicast scouting back on.
    """
    if config_file:
        try:
            conf = zenoh.Config.from_file(str(config_file))
        except Exception as exc:  # zenoh raises its own ZError
            raise ConfigError(f"[zenoh] config_file = {str(config_file)!r}: not a usable Zenoh "
                              f"config ({exc})") from exc
    else:
        conf = zenoh.Config()
    conf.insert_json5("mode", '"peer"')
    conf.insert_json5("scouting/multicast/enabled", "false")
    conf.insert_json5("scouting/gossip/enabled", "false")
    conf.insert_json5("listen/endpoints", json.dumps(list(listen)))
    conf.insert_json5("connect/endpoints", json.dumps(list(connect)))
    return conf


def key(robot: str, leaf: str) -> str:
    return f"hil/{robot}/{leaf}"


class SetpointMessage(NamedTuple):
    """One received setpoint and its verdict, queued for the loop."""

    t_ns: int  # wall-clock receive time
    source: str
    request: SetpointRequest | None  # None when refused
    error: str | None
    raw: str


SETPOINT_FIFO = 1024  # samples Zenoh holds for the loop between two polls
COMMAND_FIFO = 64


class SetpointServer:
    """The robot's Zenoh face.

    - subscriber ``hil/<robot>/setpoint`` (streamed setpoints), polled by ``poll()``;
    - queryable ``hil/<robot>/cmd`` (commands), polled by ``poll_commands()``;
    - queryable ``hil/<robot>/schema``: the setpoint JSON Schema;
    - publishers ``hil/<robot>/state`` (decimated telemetry) and ``hil/<robot>/events``
      (refused setpoints, faults, command results);
    - liveliness token ``hil/<robot>/alive``.

    Everything is polled or put from the loop thread; no Python callback runs on Zenoh's threads.
    """

    def __init__(self, cfg: Config, task_dim: int):
        self.cfg, self.task_dim = cfg, task_dim
        self.session = None

    def open(self) -> None:
        z = self.cfg.zenoh
        self.session = zenoh.open(session_config(z.listen, z.connect, z.config_file))
        robot = self.cfg.robot.name
        self._sub = self.session.declare_subscriber(key(robot, "setpoint"),
                                                    zenoh.handlers.FifoChannel(SETPOINT_FIFO))
        self._cmd = self.session.declare_queryable(key(robot, "cmd"),
                                                   zenoh.handlers.FifoChannel(COMMAND_FIFO))
        self._schema = self.session.declare_queryable(key(robot, "schema"),
                                                      zenoh.handlers.FifoChannel(COMMAND_FIFO))
        self._state = self.session.declare_publisher(key(robot, "state"),
                                                     congestion_control=zenoh.CongestionControl.DROP)
        self._events = self.session.declare_publisher(key(robot, "events"))
        self._token = self.session.liveliness().declare_token(key(robot, "alive"))

    def poll_commands(self) -> list:
        """Queries waiting on hil/<robot>/cmd; each must get ``reply()``. Schema queries are
        answered here."""
        while True:
            q = self._schema.try_recv()
            if q is None:
                break
            q.reply(q.key_expr, json.dumps(SETPOINT_JSON_SCHEMA).encode())
            q.drop()
        out = []
        while True:
            q = self._cmd.try_recv()
            if q is None:
                return out
            out.append(q)

    @staticmethod
    def reply(query, payload: bytes) -> None:
        query.reply(query.key_expr, payload)
        query.drop()

    def publish_state(self, state: dict) -> None:
        self._state.put(json.dumps(state).encode())

    def publish_event(self, event: dict) -> None:
        self._events.put(json.dumps(event).encode())

    def poll(self) -> list[SetpointMessage]:
        """Every setpoint waiting, validated. On the loop thread, between the replies and the
        law: its cost is setpoint latency (the verdict of an {"x0": ...} message took 80 us at p50
        in the loop, cold, before hil.setpoint's fast path, 45 us with it; measured)."""
        sample = self._sub.try_recv()
        if sample is None:  # nearly every cycle
            return []
        out = []
        verdict, try_recv = self.verdict, self._sub.try_recv
        while sample is not None:
            # the sample's own key: a put on a wildcard key (hil/<robot>/*) arrives here too
            out.append(verdict(str(sample.key_expr), sample.payload.to_bytes()))
            sample = try_recv()
        return out

    def verdict(self, source: str, raw: bytes) -> SetpointMessage:
        t = time.time_ns()
        payload = raw
        try:
            text = raw.decode("utf-8")
            # JSON from bytes would detect the encoding and decode again (~5 us cold); plain
            # UTF-8 text (no NUL: UTF-16/32; no BOM) parses the same from the text.
            if b"\x00" not in raw and not text.startswith("\ufeff"):
                payload = text
        except UnicodeDecodeError:
            text = raw.decode("utf-8", errors="replace")
        try:
            req = parse_setpoint(payload, self.cfg.limits, self.task_dim, self.cfg.robot.n_joints)
        except SetpointError as exc:
            return SetpointMessage(t, source, None, str(exc), text)
        return SetpointMessage(t, source, req, None, text)

    def close(self) -> None:
        if self.session is not None:
            for entity in (self._token, self._sub, self._cmd, self._schema, self._state, self._events):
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
