"""A Python client for a running controller: setpoints, commands, state, schema.

    from hil.client import HilClient
    with HilClient("demo-arm", ("tcp/127.0.0.1:7447",)) as arm:
        print(arm.command("status"))
        arm.command("setpoint", setpoint={"x0": [0.55, 0.4], "K": 500})
        arm.stream({"x0": [0.56, 0.4]})        # streamed, no reply (refusals go to .../events)

Its Zenoh session, like every session of this project, has multicast scouting and gossip off and
connects only to the endpoints given.
"""
from __future__ import annotations

import json

import zenoh

from hil.errors import HilError
from hil.zenoh_io import key, session_config, wait_for_subscriber


def zenoh_message(exc: Exception) -> str:
    """A zenoh error's text without the Rust source location (`` at /root/.cargo/...rs:891.``)."""
    text = str(exc)
    cut = text.find(" at /")
    return (text[:cut] if cut > 0 else text).rstrip(". ")


def check_connect(endpoint: str) -> str:
    """An endpoint to connect to, checked as the config's are (:func:`hil.config_fields.endpoint_problem`:
    PROTO/HOST:PORT, never a multicast address)."""
    from hil.config_fields import endpoint_problem

    problem = endpoint_problem(endpoint)
    if problem:
        raise HilError(f"--connect: {problem}")
    return endpoint


class HilClient:
    def __init__(self, robot: str, connect: tuple[str, ...], config_file: str | None = None):
        """config_file: a Zenoh JSON5 config for TLS / user-password (see docs/zenoh-security.md)."""
        if not connect:
            raise HilError("give at least one endpoint to connect to, e.g. tcp/127.0.0.1:7447")
        if not robot or not all(c.isalnum() or c in "-_" for c in robot):
            # the rule of a config's [robot] name (hil.config): one Zenoh key chunk
            raise HilError(f"--robot {robot!r}: use letters, digits, '-' and '_' only, e.g. demo-arm")
        for endpoint in connect:
            check_connect(endpoint)
        self.robot = robot
        self.session = None
        try:
            self.session = zenoh.open(session_config(connect=connect, config_file=config_file))
            self._pub = self.session.declare_publisher(key(robot, "setpoint"))
        except zenoh.ZError as exc:
            if self.session is not None:
                self.session.close()
                self.session = None
            raise HilError(f"cannot open a Zenoh session to {', '.join(connect)}: {zenoh_message(exc)}") from None

    def __enter__(self) -> "HilClient":
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def wait_for_robot(self, timeout_s: float = 5.0) -> bool:
        """True once the robot's setpoint subscriber is reachable."""
        return wait_for_subscriber(self._pub, timeout_s)

    def stream(self, setpoint: dict) -> None:
        self._pub.put(json.dumps(setpoint).encode())

    def _query(self, leaf: str, payload: bytes | None, timeout_s: float) -> dict:
        if not (isinstance(timeout_s, (int, float)) and 0 < timeout_s <= 3600):
            raise HilError(f"timeout {timeout_s!r} s: must be a number of seconds in (0, 3600]")
        try:
            replies = self.session.get(key(self.robot, leaf), payload=payload, timeout=timeout_s)
            for reply in replies:
                if reply.ok is not None:
                    try:
                        return json.loads(reply.ok.payload.to_bytes())
                    except ValueError as exc:
                        raise HilError(f"hil/{self.robot}/{leaf}: the reply is not JSON ({exc})") from None
                raise HilError(f"hil/{self.robot}/{leaf}: error reply {reply.err.payload.to_bytes()!r}")
        except zenoh.ZError as exc:
            raise HilError(f"hil/{self.robot}/{leaf}: {zenoh_message(exc)}") from None
        raise HilError(f"no reply on hil/{self.robot}/{leaf} within {timeout_s} s "
                       "(is the controller running, and are the endpoints right?)")

    def command(self, name: str, timeout_s: float = 3.0, **args) -> dict:
        """Send a command; returns the reply ``{"ok": ..., ...}``."""
        return self._query("cmd", json.dumps({"cmd": name, **args}).encode(), timeout_s)

    def status(self, timeout_s: float = 3.0) -> dict:
        """The status command's reply from hil/<robot>/status: a read, answered apart from the
        commands (a flood of commands does not delay it; access control may allow it to all)."""
        return self._query("status", None, timeout_s)

    def schema(self, timeout_s: float = 3.0) -> dict:
        return self._query("schema", None, timeout_s)

    def close(self) -> None:
        if self.session is not None:
            self._pub.undeclare()
            self.session.close()
            self.session = None
