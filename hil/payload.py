"""JSON from the network, bounded: its size before anything is decoded, its nesting before
anything is parsed.

Every payload a peer sends (a setpoint, a command) comes here first. json.loads recurses once
per level of nesting, so ``{"x0":`` + 5000 x ``[`` raised RecursionError, an exception no caller
expected; orjson stops at 1024 levels but the fallback to json (for NaN, 1e400) did not. Here the
depth is measured without recursion (the brackets outside strings, a running sum in numpy) and a
payload nested deeper than JSON_DEPTH_MAX is refused before either parser sees it. A setpoint
needs 3 levels (object, matrix, row).
"""
from __future__ import annotations

import json
import re

import numpy as np
import orjson

JSON_DEPTH_MAX = 32
# Parsing builds an object a value: 15,000 nested lists in 33 kB took orjson 2.7 ms here. So the
# number of arrays and objects (brackets) and of values (commas, an upper bound) are refused
# above these before parsing; a setpoint with three 7x7 gains has ~25 and ~170.
JSON_CONTAINERS_MAX = 256
JSON_VALUES_MAX = 1024
# The depth scan works on the brackets and quotes alone: escaped backslashes and escaped quotes
# taken out first (in valid JSON a backslash is only ever inside a string), then every other
# byte, then the strings (their brackets are text, not nesting): C calls all, ~0.1 ms on 64 kB
# where a regex over the whole text took 2 ms.
_KEEP = b'"[]{}'
_DROP = bytes(c for c in range(256) if c not in _KEEP)
_STRING = re.compile(rb'"[^"]*"')
_STEP = np.zeros(256, dtype=np.int8)
_STEP[[ord("["), ord("{")]] = 1
_STEP[[ord("]"), ord("}")]] = -1
ERROR_TEXT_MAX = 300  # a refusal's reason quotes at most this much of what was sent
RECORD_TEXT_MAX = 1024  # a setpoint's text kept for its record, at most


def json_depth(raw: bytes, opened: int | None = None) -> int:
    """An upper bound of the deepest nesting of arrays and objects in ``raw``: exact above
    JSON_DEPTH_MAX, else the number of brackets (which is all a refusal needs; an upper bound
    too when ``raw`` is not valid JSON, which the parser then refuses anyway)."""
    if opened is None:  # (the number of brackets, when the caller has counted them)
        opened = raw.count(b"[") + raw.count(b"{")
    if opened <= JSON_DEPTH_MAX:  # no deeper than the brackets it has: nearly every payload
        return opened
    s = raw.replace(b"\\\\", b"").replace(b'\\"', b"").translate(None, _DROP)
    s = _STRING.sub(b"", s)
    a = _STEP[np.frombuffer(s, dtype=np.uint8)]
    return int(np.cumsum(a, dtype=np.int32).max(initial=0))


def clip(text: str, limit: int = ERROR_TEXT_MAX) -> str:
    """``text`` cut to ``limit`` characters, saying how long it was."""
    return text if len(text) <= limit else f"{text[:limit]}... ({len(text)} characters)"


def loads(raw: bytes | str, what: str, error: type[Exception], max_bytes: int | None = None):
    """The JSON value in ``raw``, or ``error`` naming what was wrong and what is allowed.

    ``what``: the name used in the reason ("setpoint", "command"); ``max_bytes``: refused above
    this many bytes (of its UTF-8 form) before anything else."""
    b = bytes(raw) if isinstance(raw, (bytes, bytearray, memoryview)) else raw.encode("utf-8", "surrogatepass")
    if max_bytes is not None and len(b) > max_bytes:
        raise error(f"{what} is {len(b)} bytes; at most {max_bytes} are allowed ([zenoh] max_payload_bytes)")
    containers = b.count(b"[") + b.count(b"{")
    depth = json_depth(b, containers)
    if depth > JSON_DEPTH_MAX:
        raise error(f"{what} is nested {depth} levels deep; at most {JSON_DEPTH_MAX} are allowed")
    if containers > JSON_CONTAINERS_MAX:
        raise error(f"{what} has {containers} arrays and objects (counting brackets); at most "
                    f"{JSON_CONTAINERS_MAX} are allowed")
    values = b.count(b",") + 1
    if values > JSON_VALUES_MAX:
        raise error(f"{what} has {values} values (counting commas); at most {JSON_VALUES_MAX} are allowed")
    try:
        # orjson: one C call, a fifth of json.loads's instructions (on the loop thread, cold:
        # setpoint latency). What it refuses and json reads (NaN, 1e400, a lone surrogate) or
        # refuses goes to json.loads: the same verdicts as before.
        return orjson.loads(raw)
    except orjson.JSONDecodeError:
        pass
    try:
        return json.loads(raw)
    except (ValueError, UnicodeDecodeError, RecursionError) as exc:
        # ValueError: JSONDecodeError, and an integer of more than 4300 digits (int's limit)
        raise error(f"{what} is not valid JSON: {clip(str(exc))}") from None
