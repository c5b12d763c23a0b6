"""A hostile peer for tests and ``hil bench``: setpoints and commands as fast as one Python
process can send them, for a given time, every other setpoint a large refused one.

``python -m hil.flood --connect tcp/127.0.0.1:PORT --robot demo-arm --seconds 3`` prints one
JSON line with what it sent. Loopback only, as every session of this project (hil.zenoh_io).
"""
from __future__ import annotations

import argparse
import json
import sys
import time

import zenoh

from hil.zenoh_io import key, session_config, wait_for_subscriber

BIG_BYTES = 60_000  # under the default 64 kB limit: parsed, then refused (an unknown key)


def payloads(big_bytes: int = BIG_BYTES) -> tuple[bytes, list[bytes], list[bytes]]:
    """(the large setpoint, the small valid ones in turn, the commands in turn)."""
    big = json.dumps({"x0": [0.5, 0.35], "pad": "a" * max(0, big_bytes - 40)}).encode()
    small = [json.dumps({"x0": [0.45 + 0.001 * (i % 50), 0.35]}).encode() for i in range(50)]
    cmds = [b'{"cmd": "nonsense"}', b'{"cmd": "setpoint", "setpoint": {"K": -1}}',
            b'{"cmd": "status", "pad": 1}', b"[" * 40 + b"]" * 40]
    return big, small, cmds


def flood(connect: tuple[str, ...], robot: str, seconds: float, big_bytes: int = BIG_BYTES,
          commands: bool = True) -> dict:
    """Send for ``seconds``; returns the counts sent. Command queries are sent without waiting
    for their replies (their handlers are dropped; the controller still answers each it runs)."""
    session = zenoh.open(session_config(connect=connect))
    try:
        pub = session.declare_publisher(key(robot, "setpoint"))
        if not wait_for_subscriber(pub, 10.0):
            raise SystemExit(f"hil.flood: no subscriber on {key(robot, 'setpoint')} within 10 s")
        big, small, cmds = payloads(big_bytes)
        cmd_key = key(robot, "cmd")
        sent = {"setpoints": 0, "big_setpoints": 0, "bytes": 0, "commands": 0}
        t_end = time.monotonic() + seconds
        i = 0
        while time.monotonic() < t_end:
            for _ in range(20):  # (the clock read every 20 messages)
                p = big if i % 2 == 0 else small[i % 50]
                pub.put(p)
                sent["setpoints"] += 1
                sent["big_setpoints"] += i % 2 == 0
                sent["bytes"] += len(p)
                if commands and i % 4 == 0:
                    session.get(cmd_key, payload=cmds[(i // 4) % len(cmds)], handler=zenoh.handlers.RingChannel(1))
                    sent["commands"] += 1
                i += 1
        sent["seconds"] = seconds
        return sent
    finally:
        session.close()


def main(argv=None) -> int:
    p = argparse.ArgumentParser(prog="python -m hil.flood", description=__doc__.splitlines()[0])
    p.add_argument("--connect", required=True, help="the controller's endpoint, e.g. tcp/127.0.0.1:7447")
    p.add_argument("--robot", default="demo-arm")
    p.add_argument("--seconds", type=float, default=3.0)
    p.add_argument("--big-bytes", type=int, default=BIG_BYTES)
    p.add_argument("--no-commands", action="store_true")
    args = p.parse_args(argv)
    if not args.connect.startswith("tcp/127.0.0.1:"):
        print("hil.flood: --connect must be tcp/127.0.0.1:PORT (a flood stays on this host)", file=sys.stderr)
        return 2
    print(json.dumps(flood((args.connect,), args.robot, args.seconds, args.big_bytes, not args.no_commands)))
    return 0


if __name__ == "__main__":
    sys.exit(main())
