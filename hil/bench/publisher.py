"""A Zenoh publisher in its own process, for the setpoint latency and its raw Zenoh reference."""
from __future__ import annotations

import json
import os
import subprocess
import sys
import time

from hil.errors import BenchUnavailable


class Publisher:
    """``python -m hil.bench.publisher MODE ENDPOINT NAME`` with a script of [gap_s, payload]:
    MODE ``setpoint`` puts each payload as a setpoint for robot NAME; ``raw`` puts it on key NAME.
    The child prints ``ready`` once matched, publishes after ``go`` and prints the publish times."""

    def __init__(self, mode: str, endpoint: str, name: str, script: list, off_cpus: set[int] | None):
        pre = (lambda: os.sched_setaffinity(0, off_cpus)) if off_cpus else None
        self.proc = subprocess.Popen([sys.executable, "-m", "hil.bench.publisher", mode, endpoint, name],
                                     stdin=subprocess.PIPE, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                                     text=True, preexec_fn=pre)
        self.proc.stdin.write(json.dumps(script) + "\n")
        self.proc.stdin.flush()
        line = self.proc.stdout.readline().strip()
        if line != "ready":
            self.proc.kill()
            _, err = self.proc.communicate()
            raise BenchUnavailable(f"the {mode} publisher did not match a subscriber on {endpoint}: "
                                   f"{err.strip()[-300:]}")

    def go(self) -> None:
        self.proc.stdin.write("go\n")
        self.proc.stdin.flush()

    def times_ns(self, timeout_s: float) -> list[int]:
        try:
            out, err = self.proc.communicate(timeout=timeout_s)
        except subprocess.TimeoutExpired as exc:
            self.proc.kill()
            self.proc.communicate()
            raise BenchUnavailable(f"the publisher did not finish within {timeout_s:.0f} s") from exc
        if self.proc.returncode != 0:
            raise BenchUnavailable(f"the publisher exited {self.proc.returncode}: {err.strip()[-300:]}")
        return json.loads(out.strip().splitlines()[-1])["t_pub_ns"]

    def kill(self) -> None:
        if self.proc.poll() is None:
            self.proc.kill()
            self.proc.communicate()


def _publish_main(mode: str, endpoint: str, name: str) -> int:
    import zenoh

    from hil.zenoh_io import SetpointPublisher, session_config, wait_for_subscriber

    script = json.loads(sys.stdin.readline())
    if mode == "setpoint":
        sp = SetpointPublisher(name, (endpoint,))
        pub, session = sp.pub, sp.session
    else:
        session = zenoh.open(session_config(connect=(endpoint,)))
        pub = session.declare_publisher(name)
    try:
        if not wait_for_subscriber(pub, 5.0):
            print(f"no subscriber for {name} on {endpoint}", file=sys.stderr)
            return 1
        print("ready", flush=True)
        if sys.stdin.readline().strip() != "go":
            return 1
        times = []
        for gap_s, payload in script:
            # Relative gaps: a publisher that was itself held up does not catch up in a burst.
            time.sleep(gap_s)
            data = json.dumps(payload).encode()
            times.append(time.time_ns())
            pub.put(data)
        time.sleep(0.05)  # let the last sample leave before the session closes
        print(json.dumps({"t_pub_ns": times}), flush=True)
        return 0
    finally:
        pub.undeclare()
        session.close()


if __name__ == "__main__":
    if len(sys.argv) != 4 or sys.argv[1] not in ("setpoint", "raw"):
        sys.exit("usage: python -m hil.bench.publisher setpoint|raw ENDPOINT NAME  (script as JSON on stdin)")
    sys.exit(_publish_main(*sys.argv[1:4]))
