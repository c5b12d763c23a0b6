"""A third process on vcan0 that puts bad frames on the bus (for the vcan tests).

    python tests/vcan/inject.py send --id 0x181 --counters 1,2,3 --bad-crc 2
        Send J1_STATE frames with those E2E counters; the ones listed in --bad-crc get a
        corrupted payload under an unchanged CRC byte.
    python tests/vcan/inject.py follow --id 0x181 --bad-crc 20 --repeat 20 --every 5
        Watch the bus for frames of --id (another node's, e.g. ``hil sim``'s joint state) and,
        after every --every-th one, send a copy: first with one payload bit flipped under the
        original CRC (a CRC error), then an exact copy (the same counter again: a repeated
        counter), alternating until both counts are sent.

Prints ``inject: ready`` on stderr once the bus is open, and on stdout one JSON object with the
frames it sent, as hex: ``{"bad_crc": [...], "repeated": [...]}``. Every corrupted frame is
checked to fail :meth:`drivers.protocol.Protocol.decode` with a CrcError before it is sent.
"""
from __future__ import annotations

import argparse
import json
import sys
import time

import can

from drivers.bus import BusSpec, open_bus
from drivers.protocol import Protocol
from hil.errors import CrcError


def corrupt(protocol: Protocol, frame_id: int, data: bytes) -> bytes:
    """``data`` with the lowest bit of its last byte flipped and the CRC byte(s) unchanged."""
    bad = bytearray(data)
    bad[-1] ^= 0x01
    try:
        protocol.decode(frame_id, bytes(bad))
    except CrcError:
        return bytes(bad)
    raise AssertionError(f"corrupted frame 0x{frame_id:03X} {bad.hex()} still passes its CRC")


def message(frame_id: int, data: bytes) -> can.Message:
    fd = len(data) > 8
    return can.Message(arbitration_id=frame_id, data=data, is_extended_id=False, is_fd=fd, bitrate_switch=fd)


def cmd_send(args, bus, protocol: Protocol) -> dict:
    out = {"good": [], "bad_crc": [], "repeated": []}
    codec = protocol.codec(args.id)
    for c in args.counters:
        values = {n: 0 for n in codec.payload_names}
        if "Position" in values:
            values["Position"] = 0.1 * c
        data = codec.encode(c, values)
        if c in args.bad_crc:
            data = corrupt(protocol, args.id, data)
            out["bad_crc"].append(data.hex())
        else:
            out["good"].append(data.hex())
        bus.send(message(args.id, data))
    return out


def cmd_follow(args, bus, protocol: Protocol) -> dict:
    out = {"bad_crc": [], "repeated": [], "seen": 0}
    deadline = time.monotonic() + args.timeout
    kind = "bad_crc"
    while len(out["bad_crc"]) < args.bad_crc or len(out["repeated"]) < args.repeat:
        left = deadline - time.monotonic()
        if left <= 0:
            raise SystemExit(f"inject: only {out} sent within {args.timeout} s (saw {out['seen']} frames)")
        msg = bus.recv(timeout=min(left, 0.5))
        if msg is None or msg.arbitration_id != args.id:
            continue
        out["seen"] += 1
        if out["seen"] % args.every:
            continue
        if kind == "bad_crc" and len(out["bad_crc"]) >= args.bad_crc:
            kind = "repeated"
        elif kind == "repeated" and len(out["repeated"]) >= args.repeat:
            kind = "bad_crc"
        data = bytes(msg.data)
        if kind == "bad_crc":
            data = corrupt(protocol, args.id, data)
        bus.send(message(args.id, data))
        out[kind].append(data.hex())
        kind = "repeated" if kind == "bad_crc" else "bad_crc"
    return out


def _int(text: str) -> int:
    return int(text, 0)


def _ints(text: str) -> list[int]:
    return [int(v, 0) for v in text.split(",") if v]


def main(argv=None) -> int:
    p = argparse.ArgumentParser(prog="inject.py", description=__doc__.split("\n\n")[0])
    p.add_argument("--channel", default="vcan0")
    p.add_argument("--joints", type=int, default=2)
    sub = p.add_subparsers(dest="what", required=True)
    s = sub.add_parser("send")
    s.add_argument("--id", type=_int, required=True)
    s.add_argument("--counters", type=_ints, required=True)
    s.add_argument("--bad-crc", type=_ints, default=[])
    f = sub.add_parser("follow")
    f.add_argument("--id", type=_int, required=True)
    f.add_argument("--bad-crc", type=int, default=0)
    f.add_argument("--repeat", type=int, default=0)
    f.add_argument("--every", type=int, default=5)
    f.add_argument("--timeout", type=float, default=30.0)
    args = p.parse_args(argv)
    protocol = Protocol(args.joints)
    ids = (args.id,) if args.what == "follow" else ()
    bus = open_bus(BusSpec("socketcan", args.channel, fd=True, receive_ids=ids))
    try:
        print("inject: ready", file=sys.stderr, flush=True)
        out = cmd_send(args, bus, protocol) if args.what == "send" else cmd_follow(args, bus, protocol)
    finally:
        bus.shutdown()
    print(json.dumps(out), flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
