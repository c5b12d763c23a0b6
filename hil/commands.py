"""Commands over Zenoh (queries on ``hil/<robot>/cmd``): parsing only, no I/O.

A query's payload is JSON ``{"cmd": NAME, ...}`` (or just the NAME as text). Every query gets
one reply, ``{"ok": true, ...}`` or ``{"ok": false, "error": "<what was wrong, what is allowed>"}``.

- ``setpoint``: ``{"cmd": "setpoint", "setpoint": {...}}`` — validated like a streamed one;
- ``enable``: enable the drives (refused while a fault is latched); X0 restarts from the
  measured end-point, so re-enabling never jerks the arm;
- ``disable``: torque off, drives disabled;
- ``reset_fault``: reset the drives' latched faults and clear the controller's latched faults
  whose cause is gone (the drives then need ``enable``);
- ``status``: the loop's figures, faults and the active setpoint.
"""
from __future__ import annotations

import json
from typing import NamedTuple

from hil.errors import CommandError
from hil.payload import clip, loads

COMMANDS = ("setpoint", "enable", "disable", "reset_fault", "status")


class Command(NamedTuple):
    name: str
    args: dict


def parse_command(payload: bytes | None, max_bytes: int | None = None) -> Command:
    """``payload`` as a Command, or CommandError; refused above ``max_bytes`` before it is decoded,
    and nested deeper than hil.payload.JSON_DEPTH_MAX before it is parsed."""
    if not payload:
        raise CommandError(f"empty command; send JSON {{\"cmd\": NAME}} with NAME one of {list(COMMANDS)}")
    if max_bytes is not None and len(payload) > max_bytes:
        raise CommandError(f"command is {len(payload)} bytes; at most {max_bytes} are allowed "
                           "([zenoh] max_payload_bytes)")
    text = payload.decode("utf-8", errors="replace").strip()
    if text in COMMANDS:
        return Command(text, {})
    try:
        msg = loads(text, "command", CommandError)
    except CommandError as exc:
        if "not valid JSON" not in str(exc):
            raise
        raise CommandError(f"command {text[:60]!r} is neither JSON nor one of {list(COMMANDS)}") from None
    if not isinstance(msg, dict) or "cmd" not in msg:
        raise CommandError(f"a command is a JSON object with key 'cmd', one of {list(COMMANDS)}")
    name = msg.pop("cmd")
    if not isinstance(name, str) or name not in COMMANDS:
        raise CommandError(f"unknown command {clip(repr(name), 60)}; allowed are {list(COMMANDS)}")
    if name == "setpoint" and not isinstance(msg.get("setpoint"), dict):
        raise CommandError("command 'setpoint' needs {\"setpoint\": {...}} with keys x0, v0, K, B")
    extra = sorted(set(msg) - ({"setpoint"} if name == "setpoint" else set()))
    if extra:
        raise CommandError(f"command {name!r} takes no key(s) {clip(repr(extra))}")
    return Command(name, msg)


def read_command(size: int, payload: bytes | None, limit: int) -> tuple[Command | None, str | None]:
    """A command query's payload (its ``size``, and its bytes when at most ``limit``) as a
    Command, or None and the refusal's reason (clipped): parse_command's rules, never raising."""
    try:
        if size > limit:
            raise CommandError(f"command is {size} bytes; at most {limit} are allowed ([zenoh] max_payload_bytes)")
        return parse_command(payload if payload is not None else b"", limit), None
    except CommandError as exc:
        return None, clip(str(exc))


def reply_ok(**fields) -> bytes:
    return json.dumps({"ok": True, **fields}).encode()


def reply_error(error: str) -> bytes:
    return json.dumps({"ok": False, "error": error}).encode()
