"""systemd's notify protocol (sd_notify) without libsystemd: one datagram per message.

Sends go to ``$NOTIFY_SOCKET`` (a path, or ``@name`` for the abstract namespace) from a
non-blocking socket, so a slow or absent receiver can never stall the control loop; failures
are counted. Without ``$NOTIFY_SOCKET`` (not under systemd) every call is a no-op.
"""
from __future__ import annotations

import os
import socket
import time


class Notifier:
    def __init__(self, env: dict | None = None):
        env = os.environ if env is None else env
        path = env.get("NOTIFY_SOCKET")
        self.failures = 0
        self.sent = 0
        self._sock = None
        if path:
            self._addr = "\0" + path[1:] if path.startswith("@") else path
            self._sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
            self._sock.setblocking(False)
        usec = env.get("WATCHDOG_USEC")
        pid = env.get("WATCHDOG_PID")
        wd_for_us = usec is not None and (pid is None or pid == str(os.getpid()))
        self.watchdog_interval_s = int(usec) / 2e6 if wd_for_us and usec.isdigit() and int(usec) > 0 else None
        self._next_ping = 0.0

    @property
    def active(self) -> bool:
        return self._sock is not None

    def notify(self, *fields: str) -> None:
        if self._sock is None:
            return
        try:
            self._sock.sendto("\n".join(fields).encode(), self._addr)
            self.sent += 1
        except OSError:
            self.failures += 1

    def ready(self, status: str) -> None:
        self.notify("READY=1", f"STATUS={status}")

    def status(self, status: str) -> None:
        self.notify(f"STATUS={status}")

    def stopping(self) -> None:
        self.notify("STOPPING=1", "STATUS=stopping")

    def reloading(self) -> None:
        self.notify("RELOADING=1", f"MONOTONIC_USEC={time.clock_gettime_ns(time.CLOCK_MONOTONIC) // 1000}")

    def watchdog_due(self, now_s: float) -> bool:
        """Called from the loop: True (and re-armed) when a WATCHDOG=1 ping is due."""
        if self.watchdog_interval_s is None or now_s < self._next_ping:
            return False
        self._next_ping = now_s + self.watchdog_interval_s
        return True

    def close(self) -> None:
        if self._sock is not None:
            self._sock.close()
            self._sock = None
