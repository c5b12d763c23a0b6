"""A Python client for a running controller: setpoints, commands, status, state, events, schema.

    from hil.client import HilClient
    with HilClient("demo-arm", ("tcp/127.0.0.1:7447",)) as arm:
        print(arm.command("status"))
        arm.command("setpoint", setpoint={"x0": [0.55, 0.4], "K": 500})
        arm.stream({"x0": [0.56, 0.4]})        # streamed, no reply (refusals go to .../events)
        with arm.subscribe_state() as states:  # hil/<robot>/state, [zenoh] state_rate_hz a second
            print(states.recv(timeout_s=1.0))   # the oldest waiting message (a dict), or None

Through a Zenoh router: ``HilClient("left-arm", ("tcp/router:7447",), mode="client")``.

State and event subscriptions are polled, not callbacks: messages wait in a ring on Zenoh's side
(the oldest overwritten when the caller falls behind) and the caller's own thread takes them with
``recv``/``try_recv`` or by iterating (:class:`Subscription`); no Python code runs on Zenoh's
threads. :func:`reachable_arms` lists the robots whose liveliness token (hil/<robot>/alive) is up.

Its Zenoh session, like every session of this project, has multicast scouting and gossip off and
connects only to the endpoints given.
"""
from __future__ import annotations

import json
import time

import zenoh

from hil.errors import HilError
from hil.zenoh_io import SESSION_MODES, key, session_config, wait_for_subscriber

# What a subscription's ring holds between two reads: at [zenoh] state_rate_hz = 50, 1.3 s of
# state; events are rarer and each one matters, so theirs is deeper.
STATE_RING = 64
EVENT_RING = 1024
POLL_S = 0.002  # how often recv(timeout_s) looks at the ring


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


def check_mode(mode: str) -> str:
    """A Zenoh session mode for a client: "peer" (to a controller's own endpoint, or a router)
    or "client" (through a router)."""
    if mode not in SESSION_MODES:
        raise HilError(f"--mode {mode!r}: allowed are {', '.join(map(repr, SESSION_MODES))}")
    return mode


def check_robot(robot: str) -> str:
    if not robot or not all(c.isalnum() or c in "-_" for c in robot):
        # the rule of a config's [robot] name (hil.config): one Zenoh key chunk
        raise HilError(f"--robot {robot!r}: use letters, digits, '-' and '_' only, e.g. demo-arm")
    return robot


def open_session(connect: tuple[str, ...], config_file: str | None = None, mode: str = "peer"):
    """A Zenoh session of a client of the controllers: to ``connect`` only, scouting off."""
    if not connect:
        raise HilError("give at least one endpoint to connect to, e.g. tcp/127.0.0.1:7447")
    for endpoint in connect:
        check_connect(endpoint)
    check_mode(mode)
    try:
        return zenoh.open(session_config(connect=connect, config_file=config_file, mode=mode))
    except zenoh.ZError as exc:
        raise HilError(f"cannot open a Zenoh {mode} session to {', '.join(connect)}: {zenoh_message(exc)}") from None


class Subscription:
    """Messages on one key, decoded from JSON, waiting in a ring (the oldest dropped when full).

    ``try_recv()``: the oldest waiting message or None; ``recv(timeout_s)``: waits for one up to
    ``timeout_s`` (None: forever); iterating yields messages until :meth:`close`. A payload that
    is not JSON is yielded as ``{"undecodable": "<its bytes, repr>"}`` rather than lost."""

    def __init__(self, session, key_expr: str, ring: int):
        self.key_expr = key_expr
        self._sub = session.declare_subscriber(key_expr, zenoh.handlers.RingChannel(ring))
        self.closed = False

    def try_recv(self) -> dict | None:
        if self.closed:
            return None
        sample = self._sub.try_recv()
        if sample is None:
            return None
        raw = sample.payload.to_bytes()
        try:
            return json.loads(raw)
        except ValueError:
            return {"undecodable": repr(raw[:200])}

    def recv(self, timeout_s: float | None = None) -> dict | None:
        deadline = None if timeout_s is None else time.monotonic() + timeout_s
        while not self.closed:
            msg = self.try_recv()
            if msg is not None:
                return msg
            if deadline is not None and time.monotonic() >= deadline:
                return None
            time.sleep(POLL_S)
        return None

    def drain(self) -> list[dict]:
        """Every message waiting now, oldest first."""
        out = []
        while (msg := self.try_recv()) is not None:
            out.append(msg)
        return out

    def __iter__(self):
        while not self.closed:
            msg = self.recv(0.1)
            if msg is not None:
                yield msg

    def __enter__(self) -> "Subscription":
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def close(self) -> None:
        if not self.closed:
            self.closed = True
            try:
                self._sub.undeclare()
            except zenoh.ZError:
                pass  # the session is already closed


def reachable_arms(session, timeout_s: float = 2.0) -> list[str]:
    """The robots whose liveliness token hil/<robot>/alive this session reaches, sorted."""
    names = set()
    for reply in session.liveliness().get(key("*", "alive"), timeout=timeout_s):
        if reply.ok is not None:
            parts = str(reply.ok.key_expr).split("/")
            if len(parts) == 3:
                names.add(parts[1])
    return sorted(names)


def query_json(session, robot: str, leaf: str, payload: bytes | None, timeout_s: float) -> dict:
    """The first reply to a query on hil/<robot>/<leaf>, decoded from JSON; HilError when there
    is none within ``timeout_s``, or it is an error or not JSON."""
    if not (isinstance(timeout_s, (int, float)) and 0 < timeout_s <= 3600):
        raise HilError(f"timeout {timeout_s!r} s: must be a number of seconds in (0, 3600]")
    try:
        replies = session.get(key(robot, leaf), payload=payload, timeout=timeout_s)
        for reply in replies:
            if reply.ok is not None:
                try:
                    return json.loads(reply.ok.payload.to_bytes())
                except ValueError as exc:
                    raise HilError(f"hil/{robot}/{leaf}: the reply is not JSON ({exc})") from None
            raise HilError(f"hil/{robot}/{leaf}: error reply {reply.err.payload.to_bytes()!r}")
    except zenoh.ZError as exc:
        raise HilError(f"hil/{robot}/{leaf}: {zenoh_message(exc)}") from None
    raise HilError(f"no reply on hil/{robot}/{leaf} within {timeout_s} s "
                   "(is the controller running, and are the endpoints right?)")


class HilClient:
    def __init__(self, robot: str, connect: tuple[str, ...], config_file: str | None = None,
                 mode: str = "peer"):
        """config_file: a Zenoh JSON5 config for TLS / user-password (see docs/zenoh-security.md);
        mode: "peer" (the controller's own endpoint, or a router) or "client" (through the
        routers in ``connect``)."""
        check_robot(robot)
        self.robot = robot
        self.session = open_session(tuple(connect), config_file, mode)
        self._subscriptions: list[Subscription] = []
        try:
            self._pub = self.session.declare_publisher(key(robot, "setpoint"))
        except zenoh.ZError as exc:
            self.session.close()
            self.session = None
            raise HilError(f"cannot publish on hil/{robot}/setpoint: {zenoh_message(exc)}") from None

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
        return query_json(self.session, self.robot, leaf, payload, timeout_s)

    def command(self, name: str, timeout_s: float = 3.0, **args) -> dict:
        """Send a command; returns the reply ``{"ok": ..., ...}``."""
        return self._query("cmd", json.dumps({"cmd": name, **args}).encode(), timeout_s)

    def status(self, timeout_s: float = 3.0) -> dict:
        """The status command's reply from hil/<robot>/status: a read, answered apart from the
        commands (a flood of commands does not delay it; access control may allow it to all)."""
        return self._query("status", None, timeout_s)

    def schema(self, timeout_s: float = 3.0) -> dict:
        return self._query("schema", None, timeout_s)

    def subscribe_state(self, ring: int = STATE_RING) -> Subscription:
        """hil/<robot>/state (:func:`hil.operator.state_message`), [zenoh] state_rate_hz a second."""
        return self._subscribe("state", ring)

    def subscribe_events(self, ring: int = EVENT_RING) -> Subscription:
        """hil/<robot>/events: refused setpoints, faults, command results (``hil.operator.Event``
        as a dict: level, kind, text, source...)."""
        return self._subscribe("events", ring)

    def _subscribe(self, leaf: str, ring: int) -> Subscription:
        if isinstance(ring, bool) or not isinstance(ring, int) or not 1 <= ring <= 1 << 16:
            raise HilError(f"ring {ring!r}: give the messages to hold, an integer in [1, 65536]")
        sub = Subscription(self.session, key(self.robot, leaf), ring)
        self._subscriptions.append(sub)
        return sub

    def close(self) -> None:
        if self.session is not None:
            for sub in self._subscriptions:
                sub.close()
            self._pub.undeclare()
            self.session.close()
            self.session = None
