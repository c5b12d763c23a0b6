"""The demo's setpoint application: a separate process with its own Zenoh session.

``python -m hil.demo_publisher ENDPOINT ROBOT`` reads one JSON line on stdin — the script, a
list of [t_s, setpoint] — connects, prints ``ready`` once the controller's subscriber matches,
then waits for a ``go`` line and publishes each setpoint at its time after ``go``. Running it as
its own process keeps its wake-ups off the control loop's GIL, as a real client would be.
When its stdin closes (the demo finished, or was killed), it stops at once instead of sleeping
out the rest of the script as an orphan.
"""
from __future__ import annotations

import json
import select
import sys
import time

from hil.zenoh_io import SetpointPublisher


def wait_until(deadline: float, stream=None) -> bool:
    """Sleep until ``deadline`` (monotonic); False as soon as ``stream`` (stdin) reaches EOF."""
    stream = sys.stdin if stream is None else stream
    while True:
        delay = deadline - time.monotonic()
        if delay <= 0:
            return True
        ready, _, _ = select.select([stream], [], [], delay)
        if ready and stream.readline() == "":
            return False


def main() -> int:
    if len(sys.argv) != 3:
        print("usage: python -m hil.demo_publisher ENDPOINT ROBOT  (script as JSON on stdin)",
              file=sys.stderr)
        return 2
    endpoint, robot = sys.argv[1], sys.argv[2]
    steps = json.loads(sys.stdin.readline())
    pub = SetpointPublisher(robot, (endpoint,))
    try:
        if not pub.wait_for_subscriber(5.0):
            print(f"no subscriber for hil/{robot}/setpoint on {endpoint}", file=sys.stderr)
            return 1
        print("ready", flush=True)
        if sys.stdin.readline().strip() != "go":
            return 1
        t0 = time.monotonic()
        published = 0
        for t_rel, setpoint in steps:
            if not wait_until(t0 + t_rel):
                break  # the demo is over (or gone): publish nothing more
            pub.put(setpoint)
            published += 1
        print(json.dumps({"published": published}), flush=True)
        return 0
    finally:
        pub.close()


if __name__ == "__main__":
    raise SystemExit(main())
