"""``hil replay --to-can`` and ``--to-zenoh``: play a log back onto a bus, at its own pace.

Both keep the recorded order (file order, which is the order the loop saw things) and the
recorded spacing, divided by ``speed``: each item waits for its recorded offset from the first
one (absolute targets, so waits do not add up), sleeping until ~1 ms before and then spinning.
Like python-can's ``can.player``, a frame that is late goes out at once; lateness is reported.

CAN: every /hil/can frame (``direction`` rx, tx or both), on a bus opened by the project's one
bus factory (socketcan, virtual or inproc; never a network interface).
Zenoh: /hil/cycle state to ``hil/<robot>/state`` (the loop's telemetry fields, every
``state_every``-th cycle, marked ``"replayed": true``) and the received setpoints, as they were
received, to ``hil/<robot>/setpoint``. The session has multicast scouting and gossip off and
connects only to the endpoints given.
"""
from __future__ import annotations

import json
import time
import tomllib
from pathlib import Path

import numpy as np

from hil_errors import BusError, LogError
from logs.progress import Progress
from logs.reader import LogFile
from logs.schema import TOPIC_CAN, TOPIC_CYCLE, TOPIC_SETPOINT

SPIN_S = 0.001


def _paths(paths) -> list[Path]:
    return [Path(paths)] if isinstance(paths, (str, Path)) else [Path(p) for p in paths]


class Clock:
    """Absolute replay schedule: ``wait(t_ns)`` returns when the scaled offset of t_ns is due."""

    def __init__(self, speed: float):
        if not speed > 0 or not np.isfinite(speed):
            raise LogError(f"--speed {speed}: must be a positive number (1 = recorded pace)")
        self.speed = speed
        self.t0_rec: int | None = None
        self.t0 = 0.0
        self.late: list[float] = []

    def wait(self, t_ns: int) -> None:
        now = time.perf_counter()
        if self.t0_rec is None:
            self.t0_rec, self.t0 = t_ns, now
        target = self.t0 + (t_ns - self.t0_rec) / 1e9 / self.speed
        rem = target - now
        if rem > SPIN_S:
            time.sleep(rem - SPIN_S)
        while time.perf_counter() < target:
            pass
        self.late.append(time.perf_counter() - target)

    def stats(self) -> dict:
        late = np.array(self.late) * 1e6 if self.late else np.zeros(1)
        return {"late_p50_us": float(np.percentile(late, 50)), "late_p99_us": float(np.percentile(late, 99)),
                "late_max_us": float(late.max())}


def _messages(paths, topics, progress, label):
    for p in _paths(paths):
        log = LogFile(p)
        bar = Progress(log.size, f"{label} {log.path.name}", progress)
        try:
            yield from ((ch, msg, log) for ch, msg in log.messages(topics=topics, progress=bar.update))
        finally:
            bar.close()


def to_can(paths, channel: str, interface: str = "socketcan", speed: float = 1.0,
           direction: str = "both", fd: bool = False, skip_rejected: bool = False,
           progress: bool | None = None, bus=None) -> dict:
    """Re-send recorded CAN frames. ``bus``: an open python-can bus to use instead of opening one."""
    import can

    from drivers.bus import BusSpec, open_bus

    if direction not in ("rx", "tx", "both"):
        raise LogError(f"--direction {direction!r}: use rx, tx or both")
    clock = Clock(speed)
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
        for _ch, msg, _log in _messages(paths, [TOPIC_CAN], progress, "to-can"):
            rec = json.loads(msg.data)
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
        raise LogError(f"{', '.join(map(str, _paths(paths)))}: no {TOPIC_CAN} frames to re-send")
    return {"to_can": f"{interface}:{channel}", "frames_sent": sent, "frames_skipped": skipped,
            "recorded_s": 0.0 if t_first is None else (t_last - t_first) / 1e9,
            "elapsed_s": time.perf_counter() - wall0, "speed": speed, **clock.stats()}


def check_endpoint(endpoint: str) -> str:
    """``--connect``'s endpoint, checked as the config's are (hil.config.endpoint_problem)."""
    from hil.config import endpoint_problem

    problem = endpoint_problem(endpoint)
    if problem:
        raise LogError(f"--connect: {problem}")
    return endpoint


def robot_name(path) -> str:
    from logs.reader import config_text

    try:
        return tomllib.loads(config_text(path))["robot"]["name"]
    except (KeyError, tomllib.TOMLDecodeError) as exc:
        raise LogError(f"{path}: the recorded config names no [robot] name; give --robot") from exc


def state_of(rec: dict) -> dict:
    """The loop's hil/<robot>/state telemetry fields, from a cycle record."""
    return {"cycle": rec["cycle"], "t_ns": rec.get("t_ns"), "q": rec["q"], "dq": rec["dq"], "x": rec["x"],
            "x0": rec["x0"], "f_int": rec["f_int"], "tau": rec["tau_limited"],
            "stop_category": rec.get("stop_category", -1), "fault_flags": rec.get("fault_flags", 0),
            "replayed": True}


def to_zenoh(paths, connect: str, robot: str | None = None, speed: float = 1.0, state_every: int = 1,
             setpoints: bool = True, accepted_only: bool = False, wait_s: float = 5.0,
             progress: bool | None = None) -> dict:
    import zenoh

    from hil.zenoh_io import key, session_config, wait_for_subscriber

    check_endpoint(connect)
    if state_every < 1:
        raise LogError(f"--state-every {state_every}: must be 1 or more")
    first = _paths(paths)[0]
    robot = robot or robot_name(first)
    clock = Clock(speed)
    session = zenoh.open(session_config(connect=(connect,)))
    counts = {"state": 0, "setpoints": 0, "setpoints_skipped": 0}
    wall0 = None
    seen_cycle = False
    try:
        pub_state = session.declare_publisher(key(robot, "state"))
        pub_sp = session.declare_publisher(key(robot, "setpoint"))
        matched = wait_for_subscriber(pub_state, wait_s / 2) or wait_for_subscriber(pub_sp, wait_s / 2)
        wall0 = time.perf_counter()
        topics = [TOPIC_CYCLE] + ([TOPIC_SETPOINT] if setpoints else [])
        for ch, msg, log in _messages(paths, topics, progress, "to-zenoh"):
            rec = json.loads(msg.data)
            if ch.topic == TOPIC_CYCLE:
                seen_cycle = True
                if rec["cycle"] % state_every:
                    continue
                clock.wait(msg.log_time)
                pub_state.put(json.dumps(state_of(rec | {"t_ns": msg.log_time})).encode())
                counts["state"] += 1
            else:
                sp, source = rec.get("setpoint"), rec.get("source") or "/setpoint"
                if sp is None or not source.endswith("setpoint") or (accepted_only and not rec.get("accepted")):
                    counts["setpoints_skipped"] += 1
                    continue
                payload = sp["raw"] if set(sp) == {"raw"} else json.dumps(sp)
                clock.wait(msg.log_time)
                pub_sp.put(payload.encode() if isinstance(payload, str) else payload)
                counts["setpoints"] += 1
        pub_state.undeclare()
        pub_sp.undeclare()
    finally:
        session.close()
    if not seen_cycle:
        raise LogError(f"{first}: no {TOPIC_CYCLE} messages to re-publish")
    return {"to_zenoh": connect, "robot": robot, "state_key": key(robot, "state"),
            "setpoint_key": key(robot, "setpoint"), "matched_subscriber": matched, **counts,
            "elapsed_s": time.perf_counter() - wall0, "speed": speed, "state_every": state_every,
            **clock.stats()}
