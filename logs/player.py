"""``hil replay --to-can``: play a log's CAN frames back onto a bus, at their own pace.

It keeps the recorded order (file order, which is the order the loop saw things) and the
recorded spacing, divided by ``speed``: each item waits for its recorded offset from the first
one (absolute targets, so waits do not add up), sleeping until ~1 ms before and then spinning.
Like python-can's ``can.player``, a frame that is late goes out at once; lateness is reported.

Every /hil/can frame (``direction`` rx, tx or both) goes to a bus opened by the project's one
bus factory (socketcan, virtual or inproc; never a network interface). :class:`Clock` and
:func:`recorded_messages` also pace ``--to-zenoh`` (:mod:`hil.replay`), which publishes on the
service's Zenoh keys.
"""
from __future__ import annotations

import json
import time

import numpy as np

from hil.errors import BusError, LogError
from logs.progress import Progress
from logs.reader import LogFile
from logs.replay import as_paths
from logs.schema import TOPIC_CAN, frames_of

SPIN_S = 0.001


class Clock:
    """Absolute replay schedule: ``wait(t_ns)`` returns when the scaled offset of t_ns is due,
    never before; a wait that starts late returns at once. ``now`` [s] and ``sleep`` are the
    clock it runs on (the tests give it a simulated one)."""

    def __init__(self, speed: float, now=time.perf_counter, sleep=time.sleep):
        if not speed > 0 or not np.isfinite(speed):
            raise LogError(f"--speed {speed}: must be a positive number (1 = recorded pace)")
        self.speed = speed
        self.now, self.sleep = now, sleep
        self.t0_rec: int | None = None
        self.t0 = 0.0
        self.late: list[float] = []

    def wait(self, t_ns: int) -> None:
        clock = self.now
        now = clock()
        if self.t0_rec is None:
            self.t0_rec, self.t0 = t_ns, now
        target = self.t0 + (t_ns - self.t0_rec) / 1e9 / self.speed
        rem = target - now
        if rem > SPIN_S:
            self.sleep(rem - SPIN_S)
        while clock() < target:
            pass
        self.late.append(clock() - target)

    def stats(self) -> dict:
        late = np.array(self.late) * 1e6 if self.late else np.zeros(1)
        return {"late_p50_us": float(np.percentile(late, 50)), "late_p99_us": float(np.percentile(late, 99)),
                "late_max_us": float(late.max())}


def recorded_messages(paths, topics, progress, label):
    """(channel, message, file) of ``topics`` in file order, file after file, with a progress bar."""
    for p in as_paths(paths):
        log = LogFile(p)
        bar = Progress(log.size, f"{label} {log.path.name}", progress)
        try:
            yield from ((ch, msg, log) for ch, msg in log.messages(topics=topics, progress=bar.update))
        finally:
            bar.close()


def to_can(paths, channel: str, interface: str = "socketcan", speed: float = 1.0,
           direction: str = "both", fd: bool = False, skip_rejected: bool = False,
           progress: bool | None = None, bus=None, clock: Clock | None = None) -> dict:
    """Re-send recorded CAN frames. ``bus``: an open python-can bus to use instead of opening one;
    ``clock``: the schedule to pace them by (default ``Clock(speed)`` on this machine's clock)."""
    import can

    from drivers.bus import BusSpec, open_bus

    if direction not in ("rx", "tx", "both"):
        raise LogError(f"--direction {direction!r}: use rx, tx or both")
    if clock is None:
        clock = Clock(speed)
    elif clock.speed != speed:
        raise LogError(f"to_can: the clock's speed {clock.speed} is not --speed {speed}")
    own = bus is None
    if own:
        try:
            bus = open_bus(BusSpec(interface=interface, channel=channel, fd=fd))
        except BusError as exc:  # e.g. [Errno 97] on a kernel without CAN, [Errno 19] no such device
            raise LogError(f"--to-can {channel}: {exc}; on a "
                           "kernel without CAN (or without that interface) re-send in-process with "
                           "--interface virtual, or create it (see docs/testing.md for vcan)") from None
    sent = skipped = 0
    t_first = t_last = None
    wall0 = time.perf_counter()
    try:
        for _ch, msg, _log in recorded_messages(paths, [TOPIC_CAN], progress, "to-can"):
            for rec in frames_of(json.loads(msg.data)):
                if (direction != "both" and rec["dir"] != direction) or (skip_rejected and rec.get("rejected")):
                    skipped += 1
                    continue
                frame = can.Message(arbitration_id=int(rec["id"]), data=bytes(rec["data"]),
                                    is_extended_id=int(rec["id"]) > 0x7FF, is_fd=bool(rec.get("fd")))
                clock.wait(int(rec["t_ns"]))
                try:
                    bus.send(frame)
                except can.CanError as exc:
                    raise BusError(f"{interface} {channel}: sending frame 0x{rec['id']:X} failed: {exc}") from exc
                sent += 1
                t_first = rec["t_ns"] if t_first is None else t_first
                t_last = rec["t_ns"]
    finally:
        if own:
            bus.shutdown()
    if sent == 0 and skipped == 0:
        raise LogError(f"{', '.join(map(str, as_paths(paths)))}: no {TOPIC_CAN} frames to re-send")
    return {"to_can": f"{interface}:{channel}", "frames_sent": sent, "frames_skipped": skipped,
            "recorded_s": 0.0 if t_first is None else (t_last - t_first) / 1e9,
            "elapsed_s": time.perf_counter() - wall0, "speed": speed, **clock.stats()}
