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

COMMANDS = ("setpoint", "enable", "disable", "reset_fault", "status")


class Command(NamedTuple):
    name: str
    args: dict


def parse_command(payload: bytes | None) -> Command:
    if not payload:
        raise CommandError(f"empty command; send JSON {{\"cmd\": NAME}} with NAME one of {list(COMMANDS)}")
    text = payload.decode("utf-8", errors="replace").strip()
    if text in COMMANDS:
        return Command(text, {})
    try:
        msg = json.loads(text)
    except json.JSONDecodeError:
        raise CommandError(f"command {text[:60]!r} is neither JSON nor one of {list(COMMANDS)}") from None
    if not isinstance(msg, dict) or "cmd" not in msg:
        raise CommandError(f"a command is a JSON object with key 'cmd', one of {list(COMMANDS)}")
    name = msg.pop("cmd")
    if name not in COMMANDS:
        raise CommandError(f"unknown command {name!r}; allowed are {list(COMMANDS)}")
    if name == "setpoint" and not isinstance(msg.get("setpoint"), dict):
        raise CommandError("command 'setpoint' needs {\"setpoint\": {...}} with keys x0, v0, K, B")
    extra = sorted(set(msg) - ({"setpoint"} if name == "setpoint" else set()))
    if extra:
        raise CommandError(f"command {name!r} takes no key(s) {extra}")
    return Command(name, msg)


def reply_ok(**fields) -> bytes:
    return json.dumps({"ok": True, **fields}).encode()


def reply_error(error: str) -> bytes:
    return json.dumps({"ok": False, "error": error}).encode()
