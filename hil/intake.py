"""Setpoint intake: a payload from the network to its verdict, and which of a poll's newest are
taken.

Used where the payloads arrive: :class:`hil.zenoh_io.ZenohLink` (in the operator link's process,
or in the loop's own in tests), and the loop's side of the link (:class:`hil.link_process.LinkProcess`)
for a verdict a live reload made stale. Nothing here raises for what a peer sent.
"""
from __future__ import annotations

import json
import marshal
import time
from typing import NamedTuple

import numpy as np

from hil.config import Config
from hil.errors import SetpointError
from hil.payload import ERROR_TEXT_MAX, RECORD_TEXT_MAX, clip, loads
from control.laws import Law
from hil.setpoint import SetpointRequest, validate_setpoint


def newest_within(sizes: list[int], limit: int, max_bytes: int | None, first_may_exceed: bool) -> int:
    """How many of a poll's messages, oldest first with these ``sizes``, to take from the newest
    end: at most ``limit``, together at most ``max_bytes`` (None: no byte bound) long, the newest
    always when ``first_may_exceed`` (a cycle's first poll). The others are superseded."""
    keep, room = 0, max_bytes
    for n in reversed(sizes):
        if keep == limit:
            break
        if room is not None:
            if n > room and (keep or not first_may_exceed):
                break
            room -= n
        keep += 1
    return keep


class SetpointMessage(NamedTuple):
    """One received setpoint and its verdict, queued for the loop."""

    t_ns: int  # wall-clock receive time
    source: str
    request: SetpointRequest | None  # None when refused
    error: str | None
    raw: str  # the payload as text (its first RECORD_TEXT_MAX bytes only, of a longer one)
    msg: dict | None = None  # the parsed JSON object, when it was one (recorded as it is)
    size: int = 0  # the payload's bytes
    # the config generation it was validated against (hil.link_process: a verdict made in the
    # link process before a live reload reached it is made again with the new limits)
    generation: int = 0


def verdict(cfg: Config, task_dim: int, source: str, raw: bytes) -> SetpointMessage:
    """``raw``'s verdict: refused for its size before it is decoded (hil.payload), then parsed
    with its nesting bounded, then validated. Never raises for what a peer sent."""
    t = time.time_ns()
    limit = cfg.zenoh.max_payload_bytes
    if len(raw) > limit:
        return SetpointMessage(t, source, None, f"setpoint is {len(raw)} bytes; at most {limit} are "
                               "allowed ([zenoh] max_payload_bytes)",
                               raw[:ERROR_TEXT_MAX].decode("utf-8", errors="replace"), None, len(raw))
    # The text is kept for the record, which holds at most RECORD_TEXT_MAX of it: a large
    # payload is not decoded whole (its JSON is parsed from the bytes, UTF-8 checked there).
    text = (raw if len(raw) <= RECORD_TEXT_MAX else raw[:RECORD_TEXT_MAX]).decode("utf-8", errors="replace")
    try:
        msg = loads(raw, "setpoint", SetpointError)
    except SetpointError as exc:
        return SetpointMessage(t, source, None, clip(str(exc)), text, None, len(raw))
    return verdict_of(cfg, task_dim, source, msg, text, t)._replace(size=len(raw))


def verdict_of(cfg: Config, task_dim: int, source: str, msg, text: str | None = None,
               t_ns: int | None = None) -> SetpointMessage:
    """The verdict of a parsed setpoint (any JSON value: a command's, or one from verdict())."""
    t = time.time_ns() if t_ns is None else t_ns
    if text is None:
        try:
            text = json.dumps(msg)
        except (ValueError, TypeError, RecursionError):
            text = clip(repr(msg))
    as_dict = msg if type(msg) is dict else None
    try:
        req = validate_setpoint(msg, cfg.limits, task_dim, cfg.robot.n_joints)
    except SetpointError as exc:
        return SetpointMessage(t, source, None, clip(str(exc)), text, as_dict)
    except Exception as exc:  # noqa: BLE001 - a bug a setpoint found refuses that setpoint, no more
        return SetpointMessage(t, source, None, f"setpoint failed inside the controller "
                               f"({type(exc).__name__}: {clip(str(exc))}); refused", text, as_dict)
    return SetpointMessage(t, source, req, None, text, as_dict)


# A verdict across the operator link (hil.link_process), made in its process and taken in the
# loop's: marshal (what a parsed JSON value holds, NaN and big integers too, ~2.5x faster to load
# than pickle) with the request's arrays as lists (float64 both ways: the loop gets the arrays
# the validation made, bit for bit) and its law as the number.
_LAW_FIELD = SetpointRequest._fields.index("law")
_new_request = tuple.__new__


def encode_verdict(m: SetpointMessage) -> bytes:
    r = m.request
    req = None if r is None else tuple(
        v.tolist() if v.__class__ is np.ndarray else int(v) if i == _LAW_FIELD and v is not None else v
        for i, v in enumerate(r))
    return marshal.dumps((m.t_ns, m.source, m.error, m.raw, m.msg, m.size, m.generation, req))


def decode_verdict(data) -> SetpointMessage:
    t_ns, source, error, raw, msg, size, generation, req = marshal.loads(data)
    if req is not None:
        array = np.array
        values = [array(v) if v.__class__ is list else v for v in req]
        if values[_LAW_FIELD] is not None:
            values[_LAW_FIELD] = Law(values[_LAW_FIELD])
        req = _new_request(SetpointRequest, values)
    return _new_request(SetpointMessage, (t_ns, source, req, error, raw, msg, size, generation))
