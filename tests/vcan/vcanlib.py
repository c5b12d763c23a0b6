"""Helpers of the vcan layer: is vcan0 there, separate processes and their readiness, sd_notify.

Each process is started in its own process group and its stderr is collected by a thread, so a
test can wait for a line (``hil sim: ready``) or for READY=1 on a notify socket rather than
sleep, and show what a process said when it fails. :class:`Procs` kills every group it started.
"""
from __future__ import annotations

import contextlib
import os
import signal
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path

from hil.bench.vcan import busy_share, cpu_seconds, socketcan_problem

VCAN = "vcan0"
REPO = Path(__file__).resolve().parents[2]


def vcan0_problem(channel: str = VCAN) -> str | None:
    """None when a raw CAN socket can bind ``channel``; else what is wrong."""
    return socketcan_problem(channel)


def vcan_mtu(channel: str = VCAN) -> int:
    return int(Path(f"/sys/class/net/{channel}/mtu").read_text())


class Proc:
    """A child process in its own process group; stderr lines collected as they come."""

    def __init__(self, name: str, argv: list[str], env: dict | None = None, stdout=subprocess.PIPE):
        self.name = name
        self.argv = argv
        self.lines: list[str] = []
        self._cond = threading.Condition()
        self.t_start = time.monotonic()
        self.popen = subprocess.Popen(argv, cwd=REPO, env=env, stdin=subprocess.DEVNULL, stdout=stdout,
                                      stderr=subprocess.PIPE, text=True, start_new_session=True)
        self._reader = threading.Thread(target=self._read, name=f"stderr-{name}", daemon=True)
        self._reader.start()
        self._out: list[str] = []
        self._out_reader = None
        if self.popen.stdout is not None:
            self._out_reader = threading.Thread(target=lambda: self._out.append(self.popen.stdout.read()),
                                                name=f"stdout-{name}", daemon=True)
            self._out_reader.start()
        self.stdout_text: str | None = None

    @property
    def pid(self) -> int:
        return self.popen.pid

    def _read(self) -> None:
        for line in self.popen.stderr:
            with self._cond:
                self.lines.append(line.rstrip("\n"))
                self._cond.notify_all()
        with self._cond:
            self._cond.notify_all()

    def stderr(self) -> str:
        with self._cond:
            return "\n".join(self.lines)

    def wait_line(self, needle: str, timeout_s: float) -> str:
        """The first stderr line containing ``needle``; AssertionError on timeout or exit."""
        deadline = time.monotonic() + timeout_s
        seen = 0
        with self._cond:
            while True:
                for line in self.lines[seen:]:
                    if needle in line:
                        return line
                seen = len(self.lines)
                if self.popen.poll() is not None and not self._reader.is_alive():
                    raise AssertionError(f"{self.name} exited with {self.popen.returncode} before "
                                         f"printing {needle!r}:\n{self.stderr_unlocked()}")
                left = deadline - time.monotonic()
                if left <= 0:
                    raise AssertionError(f"{self.name} printed no {needle!r} within {timeout_s} s:\n"
                                         f"{self.stderr_unlocked()}")
                self._cond.wait(min(left, 0.2))

    def stderr_unlocked(self) -> str:
        return "\n".join(self.lines[-60:])

    def signal(self, sig: int) -> None:
        os.kill(self.pid, sig)

    def stop(self, timeout_s: float = 20.0) -> int:
        """SIGTERM, wait; returns the exit status (``stdout_text`` holds what it printed)."""
        if self.popen.poll() is None:
            self.popen.send_signal(signal.SIGTERM)
        return self.wait(timeout_s, "of SIGTERM")

    def wait(self, timeout_s: float, what: str = "") -> int:
        """Wait for the exit; returns the exit status (``stdout_text`` holds what it printed)."""
        try:
            self.popen.wait(timeout=timeout_s)
        except subprocess.TimeoutExpired:
            raise AssertionError(f"{self.name} did not exit within {timeout_s} s {what}:\n"
                                 f"{self.stderr()}") from None
        self._reader.join(10.0)
        if self._out_reader is not None:
            self._out_reader.join(10.0)
            self.stdout_text = "".join(self._out)
        return self.popen.returncode

    def kill_group(self) -> None:
        try:
            os.killpg(self.pid, signal.SIGKILL)
        except (ProcessLookupError, PermissionError):
            pass
        try:
            self.popen.wait(timeout=5.0)
        except subprocess.TimeoutExpired:
            pass


class Procs:
    """Every process a test starts; ``close()`` kills their groups (children included)."""

    def __init__(self) -> None:
        self.procs: list[Proc] = []

    def start(self, name: str, argv: list[str], env: dict | None = None) -> Proc:
        p = Proc(name, argv, env)
        self.procs.append(p)
        return p

    def report(self) -> str:
        return "\n".join(f"--- {p.name} (exit {p.popen.poll()}):\n{p.stderr()}" for p in self.procs)

    def close(self) -> None:
        for p in self.procs:
            p.kill_group()


class NotifySocket:
    """A fake systemd notify socket: the daemon's READY=1, STATUS=..., STOPPING=1."""

    def __init__(self, path: Path):
        self.path = path
        self.sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
        self.sock.bind(str(path))
        self.sock.settimeout(0.2)
        self.messages: list[str] = []

    def wait_for(self, field: str, timeout_s: float, proc: Proc | None = None) -> str:
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            try:
                msg = self.sock.recv(4096).decode()
            except socket.timeout:
                if proc is not None and proc.popen.poll() is not None:
                    raise AssertionError(f"{proc.name} exited with {proc.popen.returncode} before "
                                         f"{field}:\n{proc.stderr()}")
                continue
            self.messages.append(msg)
            if field in msg.splitlines():
                return msg
        raise AssertionError(f"no {field} within {timeout_s} s; got {self.messages}"
                             + (f"\n{proc.stderr()}" if proc is not None else ""))

    def close(self) -> None:
        self.sock.close()


def hil(*args: str) -> list[str]:
    """argv of the ``hil`` command line in this interpreter."""
    return [sys.executable, "-m", "hil.cli", *args]


def system_under_test(argv: list[str]) -> list[str]:
    """``argv`` at the runner's own priority, above the test harness.

    The runner starts pytest ``HIL_VCAN_HARNESS_NICE`` (10) steps nicer than itself, so that on
    User-Mode Linux's single CPU the harness (this process, its Zenoh session, an injector
    starting up) cannot starve ``hil sim`` and ``hil run`` of the CPU for three cycles in a row
    (a stale-data fault). The processes under test get the runner's priority back
    (``nice -n -10``; root only). Without root, or outside the runner, argv is unchanged.
    """
    steps = int(os.environ.get("HIL_VCAN_HARNESS_NICE", "0"))
    if steps > 0 and os.geteuid() == 0:
        return ["nice", "-n", str(-steps), *argv]
    return argv


@contextlib.contextmanager
def measuring_priority(priority: int):
    """``with measuring_priority(p):`` this thread under SCHED_FIFO ``p`` (root only), then
    back to what it was: a test that times the system under test (probing it every 2 ms) must not
    wait behind the harness's other work or a dying process's clean-up (the MCAP writer finishing
    its file) on User-Mode Linux's single CPU. Keep ``p`` below the system under test's."""
    if os.geteuid() != 0:
        yield
        return
    saved = (os.sched_getscheduler(0), os.sched_getparam(0))
    os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(priority))
    try:
        yield
    finally:
        os.sched_setscheduler(0, *saved)


# --- the guest's CPU -----------------------------------------------------------------------------
class CpuShare:
    """How busy the CPUs were while something ran, from :meth:`start` to :meth:`stop`: the
    machine's share (/proc/uptime) and what that is per controller cycle. On User-Mode Linux's one
    CPU that is the guest's: above 95 % its SCHED_FIFO processes hit the RT throttle (``sched: RT
    throttling activated``) and stop for 50 ms, so the vcan layer's rate leaves at least half of
    it idle (docs/testing.md). Busy is the clock's time less the idle time (/proc/uptime), not the
    process or /proc/stat times, which the guest samples at its timer tick, in step with a 100 Hz
    loop's wake-ups (they said 4 % to 68 % for the same work)."""

    def __init__(self):
        self._t0 = self._busy0 = self._total0 = None
        self.result: dict | None = None

    def start(self) -> None:
        self._t0 = time.monotonic()
        self._busy0, self._total0 = cpu_seconds()

    def stop(self, cycles: int) -> dict:
        busy, total = cpu_seconds()
        wall = time.monotonic() - self._t0
        share = busy_share((self._busy0, self._total0), (busy, total))
        cpus = os.cpu_count() or 1
        self.result = {"cycles": cycles, "wall_s": round(wall, 3), "cpus": cpus, "busy_share": round(share, 3),
                       "busy_ms_per_cycle": round(1e3 * share * cpus * wall / max(1, cycles), 3)}
        return self.result


# (test, line) of this session's figures, reported and never asserted: printed by conftest.py at
# the end (the guest's CPU share while a loop ran; deadline misses; times seen on the bus).
REPORT: list[tuple[str, str]] = []


def current_test() -> str:
    return os.environ.get("PYTEST_CURRENT_TEST", "?").split("::")[-1].split(" ")[0]


def report(line: str) -> None:
    REPORT.append((current_test(), line))


def report_cpu(what: str, r: dict) -> None:
    report(f"[{what}] {r['cycles']} cycles in {r['wall_s']:.1f} s: CPU busy {100 * r['busy_share']:.0f} % of "
           f"{r['cpus']} CPU(s), {r['busy_ms_per_cycle']:.2f} ms a cycle")
