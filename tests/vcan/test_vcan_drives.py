"""The loop on drives of the market as separate processes on a real SocketCAN vcan0 (issue 19).

``hil sim --protocol mit|odrive --config FILE`` (the simulated AK, DaMiao or ODrive drives,
realtime: these protocols have no SYNC to step on) and ``hil run --config FILE`` (the controller,
from tests/vcan/configs/*-vcan.toml at 100 Hz) on vcan0. Start-up is awaited on ``hil sim:
ready`` and the daemon's READY=1; phases are counted in the controller's cycles.

Asserted is what the product does: the arm holds its pose; when the controller stops (SIGSTOP)
each drive's own timeout reacts as the vendor's firmware does (Katz/AK limp, DaMiao CommLoss
latched, ODrive IDLE with WATCHDOG_TIMER_EXPIRED: hil sim's account, and what crossed the bus),
and the controller, let go again, stops the arm; a joint that goes silent (a scripted fault) is
detected and the safe stop taken, in the MCAP as an event and a stop category. How fast the
guest schedules it is reported, never asserted.
"""
from __future__ import annotations

import json
import os
import re
import signal
import time
from pathlib import Path

import numpy as np
import pytest

from drivers import odrive as od
from hil.client import HilClient
from hil.zenoh_io import free_tcp_port
from logs.reader import iter_cycles, iter_frames, iter_messages
from logs.schema import TOPIC_LOG, event_kind
from vcanlib import REPO, CpuShare, NotifySocket, Procs, hil, report, report_cpu, system_under_test

pytestmark = pytest.mark.vcan

CONFIGS = REPO / "tests" / "vcan" / "configs"
RATE_HZ = 100.0  # the configs' [loop] rate_hz
TIMEOUT_S = 0.3  # the configs' [[joint]] timeout_s: the drives' own
READY_S = 90.0  # bounds a failed start-up only: imports take ~6 s a process in UML
FIFO_PRIORITY = 40  # hil sim's, as the configs' [loop] sched_fifo_priority (see test_vcan_loop.py)
ROBOTS = {"mit-ak": "mit-arm", "mit-damiao": "damiao-arm", "odrive": "odrive-arm", "cia402": "cia402-arm",
          "moteus": "moteus-arm"}
PROTOCOLS = {"mit-ak": "mit", "mit-damiao": "mit", "odrive": "odrive", "cia402": "cia402", "moteus": "moteus"}
REACTION = {"mit-ak": "limp", "mit-damiao": "commloss", "odrive": "idle"}


def config(tmp: Path, key: str, port: int) -> Path:
    """tests/vcan/configs/KEY-vcan.toml with this test's Zenoh port and record folder."""
    src = CONFIGS / f"{key}-vcan.toml"
    text = src.read_text()
    for old, new in (('listen = ["tcp/127.0.0.1:7447"]', f'listen = ["tcp/127.0.0.1:{port}"]'),
                     ('dir = "runs"', f'dir = "{tmp / "runs"}"')):
        if old not in text:
            raise AssertionError(f"{src} no longer contains {old!r}; update this test")
        text = text.replace(old, new)
    path = tmp / src.name
    path.write_text(text)
    return path


class DriveRig:
    """hil sim --protocol P + hil run on vcan0, and a Zenoh client; everything killed at the end."""

    def __init__(self, tmp: Path, key: str):
        self.tmp, self.key = tmp, key
        self.protocol = PROTOCOLS[key]
        self.procs = Procs()
        self.port = free_tcp_port()
        self.notify = NotifySocket(tmp / "notify.sock")
        self.client: HilClient | None = None
        self.sim = self.ctl = None
        self.ctl_stats: dict = {}

    def start(self, *sim_extra: str) -> None:
        self.client = HilClient(ROBOTS[self.key], (f"tcp/127.0.0.1:{self.port}",))  # (before anything runs)
        self.config = config(self.tmp, self.key, self.port)
        extra = ("--sched-fifo", str(FIFO_PRIORITY)) if os.geteuid() == 0 else ()
        argv = hil("sim", "--protocol", self.protocol, "--config", str(self.config), "--json", *extra, *sim_extra)
        self.sim = self.procs.start("hil sim", system_under_test(argv))
        self.sim.wait_line("hil sim: ready", READY_S)
        env = dict(os.environ, NOTIFY_SOCKET=str(self.notify.path))
        self.ctl = self.procs.start("hil run", system_under_test(hil("run", "--config", str(self.config))), env=env)
        self.notify.wait_for("READY=1", READY_S, self.ctl)
        assert self.client.wait_for_robot(30.0), "the controller's Zenoh subscriber is not reachable"

    def status(self) -> dict:
        st = self.client.command("status", timeout_s=10.0)
        assert st["ok"], st
        return st

    def wait_status(self, what: str, pred, timeout_s: float, poll_s: float = 0.1) -> dict:
        deadline = time.monotonic() + timeout_s
        st = None
        while time.monotonic() < deadline:
            st = self.status()
            if pred(st):
                return st
            time.sleep(poll_s)
        raise AssertionError(f"{what}: not within {timeout_s} s; last status {st}\n{self.procs.report()}")

    def expect_running(self, n: int) -> dict:
        """``n`` more controller cycles with the arm under control (enabled, nothing latched)."""
        c0 = self.status()["cycles"]
        cpu = CpuShare()
        cpu.start()
        st = self.wait_status(f"{n} more cycles after {c0}", lambda s: s["cycles"] >= c0 + n,
                              timeout_s=max(30.0, 20 * n / RATE_HZ), poll_s=0.2)
        report_cpu(f"{RATE_HZ:g} Hz, {self.key} drives", cpu.stop(st["cycles"] - c0))
        assert st["enabled"] and not st["latched_faults"], (
            f"the arm is not under control after {n} cycles: {st}\n{self.procs.report()}")
        return st

    def sim_lines(self, needle: str, n: int, timeout_s: float) -> list[str]:
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            lines = [x for x in self.sim.stderr().splitlines() if needle in x]
            if len(lines) >= n:
                return lines
            time.sleep(0.05)
        raise AssertionError(f"hil sim printed fewer than {n} {needle!r} lines in {timeout_s} s:\n{self.sim.stderr()}")

    def stop_controller(self) -> None:
        if self.client is not None:
            self.client.close()
            self.client = None
        rc = self.ctl.stop()
        err = self.ctl.stderr()
        assert rc == 0, f"hil run exited {rc}:\n{err}"
        line = next((x for x in err.splitlines() if "stopped: " in x), None)
        assert line is not None, f"no 'stopped:' line from hil run:\n{err}"
        for key, rx in (("cycles", r"(\d+) cycles"), ("dropped_records", r"(\d+) records dropped")):
            m = re.search(rx, line)
            assert m is not None, f"hil run's stop line has no {key}: {line}"
            self.ctl_stats[key] = int(m[1])

    def stop_sim(self) -> dict:
        rc = self.sim.stop()
        assert rc == 0, f"hil sim exited {rc}:\n{self.sim.stderr()}"
        return json.loads(self.sim.stdout_text.strip().splitlines()[-1])

    def records(self) -> tuple[Path, list[dict]]:
        logs = sorted((self.tmp / "runs").glob("*.mcap"))
        assert len(logs) == 1, f"expected one MCAP file, found {logs}"
        recs = list(iter_cycles(logs[0]))
        assert [r["cycle"] for r in recs] == list(range(self.ctl_stats["cycles"])), "cycles missing from the MCAP"
        assert self.ctl_stats["dropped_records"] == 0
        return logs[0], recs

    def close(self) -> None:
        if self.client is not None:
            self.client.close()
        self.procs.close()
        self.notify.close()


@pytest.fixture
def drive_rig(tmp_path):
    made = []

    def make(key):
        r = DriveRig(tmp_path, key)
        made.append(r)
        return r

    yield make
    for r in made:
        r.close()


def first_stop(recs: list[dict]) -> int:
    k = next((i for i, r in enumerate(recs) if r["stop_category"] != -1), None)
    assert k is not None, "the arm was never stopped"
    assert all(r["stop_category"] == -1 for r in recs[:k])
    return k


def check_held(recs: list[dict], upto: int) -> None:
    """The arm held its virtual position X0 over the last second before ``upto``."""
    tail = recs[max(0, upto - int(RATE_HZ)):upto]
    err = max(float(np.linalg.norm(np.subtract(r["x"], r["x0"]))) for r in tail)
    assert err < 5e-3, f"the end-point strayed {err * 1e3:.1f} mm from X0 while the arm should hold"
    report(f"held X0 within {err * 1e3:.2f} mm over the last {len(tail)} cycles before the stop")


@pytest.mark.parametrize("key", ["mit-ak", "mit-damiao", "odrive"])
def test_arm_holds_then_each_drive_reacts_to_its_timeout_when_the_controller_stops(drive_rig, key):
    rig = drive_rig(key)
    rig.start()
    rig.expect_running(int(3 * RATE_HZ))
    t_freeze_ns = time.time_ns()
    rig.ctl.signal(signal.SIGSTOP)
    try:
        lines = rig.sim_lines("no command for", 2, 30.0)  # each drive's own account, as it reacts
        time.sleep(2 * TIMEOUT_S)  # well past [safety] max_cycle_gap_ms (= the drives' timeout) when it resumes
    finally:
        rig.ctl.signal(signal.SIGCONT)
    st = rig.wait_status("the controller stops the arm", lambda s: bool(s["latched_faults"]), 20.0)
    if key != "mit-ak":  # DaMiao's latched CommLoss and ODrive's watchdog error reach the controller
        st = rig.wait_status("the drive fault reaches the controller", lambda s: "drive_fault" in s["latched_faults"],
                             20.0)
    rig.stop_controller()
    summary = rig.stop_sim()

    # the freeze's: each joint's first (a controller that stops the arm may let a drive time out again)
    reactions = [next(r for r in summary["reactions"] if r["joint"] == name) for name in ("shoulder", "elbow")
                 if any(r["joint"] == name for r in summary["reactions"])]
    assert [r["joint"] for r in reactions] == ["shoulder", "elbow"], summary["reactions"]
    assert {r["reaction"] for r in reactions} == {REACTION[key]}, reactions
    for r in reactions:  # never before the drive's own timeout (the devices' clock is the wall clock)
        assert r["detected_s"] - r["last_command_s"] > TIMEOUT_S, r
    if key == "odrive":
        assert all(r["code"] & int(od.OdriveError.WATCHDOG_TIMER_EXPIRED) for r in reactions), reactions
    if key == "mit-damiao":
        assert all(r["code"] == 0xD for r in reactions), reactions

    path, recs = rig.records()
    k = first_stop(recs)
    check_held(recs, k)
    frames = [m for _t, m in iter_frames(path) if m["dir"] == "rx" and m["t_ns"] >= t_freeze_ns]
    if key == "odrive":  # the heartbeats after the freeze say IDLE with the watchdog error
        hbs = [od.decode_heartbeat(bytes(f["data"])) for f in frames if f["id"] & 0x1F == od.Cmd.HEARTBEAT]
        assert any(h.axis_state == od.AxisState.IDLE and h.axis_error & int(od.OdriveError.WATCHDOG_TIMER_EXPIRED)
                   for h in hbs), hbs
    if key == "mit-damiao":  # the replies after the freeze carry ERR 0xD
        assert any(len(f["data"]) == 8 and f["data"][0] >> 4 == 0xD for f in frames if f["id"] in (0x11, 0x12))
    faults = sorted(st["latched_faults"])
    report(f"{key}: {'; '.join(x.split('hil sim: ')[-1] for x in lines)}; the controller latched {faults}, "
           f"stopped from cycle {k}")


@pytest.mark.parametrize("key", ["mit-ak", "odrive"])
def test_silent_joint_is_detected_and_the_arm_safely_stopped(drive_rig, key):
    start = 700  # the elbow's commands (ODrive: its bring-up's keep-alives count too): ~7 s at 100 Hz
    rig = drive_rig(key)
    rig.start("--fault", f"kind=silent,joints=elbow,start_cycle={start}")
    rig.expect_running(int(2 * RATE_HZ))
    rig.wait_status("stale_state latched", lambda s: "stale_state" in s["latched_faults"], 60.0)
    rig.wait_status("the ramp done, the drives disabled", lambda s: not s["enabled"], 20.0)
    rig.stop_controller()
    summary = rig.stop_sim()
    assert summary["faults_injected"].get("silent", 0) > 0, summary

    path, recs = rig.records()
    k = first_stop(recs)
    check_held(recs, k)
    assert recs[k]["stop_category"] == 1, "stale state: stop category 1 (ramp down, then disable)"
    events = [m for _t, m in iter_messages(path, TOPIC_LOG) if event_kind(m) == "stale_state"]
    assert events and events[0]["message"].startswith("stale_state: no valid joint state"), events[:1]
    off = "disabled" if key == "mit-ak" else "idle"
    assert [j["state"] for j in summary["joints"]] == [off, off], summary["joints"]
    report(f"{key}: elbow silent from its command {start}; stale_state at cycle {k}: {events[0]['message'][:90]}")
