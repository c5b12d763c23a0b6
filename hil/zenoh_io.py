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
from hil.errors import SetpointError
from hil.setpoint import SetpointRequest, parse_setpoint


def session_config(listen=(), connect=()) -> zenoh.Config:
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


class SetpointServer:
    """Subscribes to ``hil/<robot>/setpoint``; declares the liveliness token ``hil/<robot>/alive``.

    ``poll()`` is called by the loop once per cycle and returns every setpoint that arrived,
    validated, with its verdict.
    """

    def __init__(self, cfg: Config, task_dim: int):
        self.cfg, self.task_dim = cfg, task_dim
        self.session = None

    def open(self) -> None:
        z = self.cfg.zenoh
        self.session = zenoh.open(session_config(z.listen, z.connect))
        robot = self.cfg.robot.name
        self._sub = self.session.declare_subscriber(key(robot, "setpoint"),
                                                    zenoh.handlers.FifoChannel(SETPOINT_FIFO))
        self._token = self.session.liveliness().declare_token(key(robot, "alive"))

    def poll(self) -> list[SetpointMessage]:
        out = []
        while True:
            sample = self._sub.try_recv()
            if sample is None:
                return out
            out.append(self.verdict(str(sample.key_expr), sample.payload.to_bytes()))

    def verdict(self, source: str, raw: bytes) -> SetpointMessage:
        t = time.time_ns()
        text = raw.decode("utf-8", errors="replace")
        try:
            req = parse_setpoint(raw, self.cfg.limits, self.task_dim)
        except SetpointError as exc:
            return SetpointMessage(t, source, None, str(exc), text)
        return SetpointMessage(t, source, req, None, text)

    def close(self) -> None:
        if self.session is not None:
            self._token.undeclare()
            self._sub.undeclare()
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
