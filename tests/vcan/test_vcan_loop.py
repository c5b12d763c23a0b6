"""The whole loop as separate processes on a real SocketCAN vcan0 (issues 5 and 17).

``hil sim`` (the drives and F/T sensor), ``hil run --config`` (the controller daemon, from
hil/configs/vcan-sim.toml at 100 Hz) and this test process (publishing setpoints and commands
over Zenoh on an explicit loopback endpoint; sniffing or probing the bus where a test needs to)
talk over vcan0. Start-up is awaited on ``hil sim: ready`` and on the daemon's READY=1 (a fake
systemd notify socket), never on a fixed sleep. Phases are measured in controller cycles read
from its status, so a slow machine (User-Mode Linux: one slow CPU) only makes them take longer.

What is asserted is what the product does: frames, rejections, latches, stops, forces, every
cycle recorded. How fast the guest schedules it (deadline misses, the bus round trip) is printed
and is ``hil bench``'s to judge; the guest's CPU share while the loop ran is reported at the end
of the session (conftest.py), and the rate is chosen to leave at least half of it idle.
"""
from __future__ import annotations

import json
import os
import re
import signal
import sys
import time
from collections import Counter
from pathlib import Path

import numpy as np
import pytest

from drivers.bus import BusSpec, open_bus
from drivers.protocol import (
    ID_FT_FD,
    ID_HEARTBEAT,
    ID_JOINT_STATE,
    ID_NMT,
    ID_STATE_FD,
    ID_SYNC,
    ID_TORQUE,
    ID_TORQUE_FD,
    DriveState,
    FaultCode,
    NmtCommand,
    Protocol,
    TorqueMode,
)
from hil.client import HilClient
from hil.zenoh_io import free_tcp_port
from logs.reader import iter_cycles, iter_frames, iter_messages
from logs.schema import HEALTH_STATE_FRESH, TOPIC_SETPOINT
from vcanlib import (
    REPO,
    VCAN,
    CpuShare,
    NotifySocket,
    Procs,
    hil,
    measuring_priority,
    report,
    report_cpu,
    system_under_test,
    vcan_mtu,
)

pytestmark = pytest.mark.vcan

CONFIG = REPO / "hil" / "configs" / "vcan-sim.toml"
ROBOT = "demo-arm"
# The loop rate of hil/configs/vcan-sim.toml. HIL_VCAN_RATE_HZ overrides it (and scales the reply
# timeout) to tell a timing failure from a logic one; the layer's acceptance rate is 100 Hz.
CONFIG_RATE_HZ = 100.0
RATE_HZ = float(os.environ.get("HIL_VCAN_RATE_HZ", CONFIG_RATE_HZ))
PERIOD_S = 1.0 / RATE_HZ
WATCHDOG_MS = 100.0  # ten periods (moteus's default timeout); [sim] watchdog_ms of the config too
WALL_X, WALL_K = 0.6, 5000.0
READY_S = 90.0  # bounds a failed start-up only: imports take ~6 s a process in UML
N = 2


# hil sim and hil run's loop thread run under SCHED_FIFO at the same priority (root only; the
# config's [loop] sched_fifo_priority for hil run): on User-Mode Linux's single CPU the harness,
# Zenoh's threads and the MCAP writer then run only while both wait, and, at equal priority,
# neither preempts the other mid-cycle (each SYNC and each torque batch is one wake-up).
FIFO_PRIORITY = 40


def sim_argv(mode: str, *extra: str) -> list[str]:
    if os.geteuid() == 0:
        extra = ("--sched-fifo", str(FIFO_PRIORITY), *extra)
    return hil("sim", "--channel", VCAN, "--model", "planar2", "--mode", mode, "--rate", f"{RATE_HZ:g}",
               "--interface", "socketcan", "--wall", str(WALL_X), "--wall-stiffness", str(WALL_K),
               "--wall-damping", "20", "--watchdog-ms", f"{WATCHDOG_MS:g}", "--json", *extra)


def controller_config(tmp: Path, port: int, horizontal: bool = False, fd: bool = False) -> Path:
    """hil/configs/vcan-sim.toml with this test's Zenoh port and record folder (and, with
    ``horizontal``, gravity along -z: a SCARA-like arm, for the realtime target; with ``fd``, CAN
    FD: the packed frames)."""
    text = CONFIG.read_text()
    edits = [('listen = ["tcp/127.0.0.1:7447"]', f'listen = ["tcp/127.0.0.1:{port}"]'),
             ('dir = "runs"', f'dir = "{tmp / "runs"}"')]
    if fd:
        edits.append(("fd = false", "fd = true"))
    if horizontal:
        edits.append(("gravity_m_s2 = [0.0, -9.81, 0.0]", "gravity_m_s2 = [0.0, 0.0, -9.81]"))
    if RATE_HZ != CONFIG_RATE_HZ:
        edits += [(f"rate_hz = {CONFIG_RATE_HZ:g}\n", f"rate_hz = {RATE_HZ:g}\n"),
                  ("reply_timeout_us = 6000", f"reply_timeout_us = {int(6000 * CONFIG_RATE_HZ / RATE_HZ)}")]
    for old, new in edits:
        if old not in text:
            raise AssertionError(f"{CONFIG} no longer contains {old!r}; update this test")
        text = text.replace(old, new)
    path = tmp / "vcan-sim.toml"
    path.write_text(text)
    return path


class Rig:
    """hil sim + hil run on vcan0, and a Zenoh client; everything killed at the end."""

    def __init__(self, tmp: Path):
        self.tmp = tmp
        self.procs = Procs()
        self.port = free_tcp_port()
        self.notify = NotifySocket(tmp / "notify.sock")
        self.sim = self.ctl = None
        self.sim_mode = ""
        self.client: HilClient | None = None
        self.ctl_stats: dict = {}

    def start(self, sim_mode: str, fd: bool = False) -> None:
        """hil sim, then hil run once the sim is ready; returns at the daemon's READY=1.

        The realtime target's plant runs by the wall clock from the moment hil sim starts. Its
        brakes hold a joint until its drive is enabled; from ENABLE to the controller's first
        torque command (the rest of its start-up) nothing holds it, and a vertical
        arm falls (joint 2 once wound past the encoder range, a POSITION_LIMIT fault). So
        realtime runs use a horizontal (SCARA-like) arm.
        """
        self.sim_mode = sim_mode
        # The test's Zenoh session first (peer mode: it connects as soon as hil run listens). Its
        # start-up (a runtime's threads, their memory) is kernel work that User-Mode Linux cannot
        # preempt: opened at READY, it stalled the controller's first cycles for tens of ms; now
        # it happens before anything runs.
        self.client = HilClient(ROBOT, (f"tcp/127.0.0.1:{self.port}",))
        horizontal = sim_mode == "realtime"
        self.config = controller_config(self.tmp, self.port, horizontal, fd)
        extra = (("--gravity", "horizontal") if horizontal else ()) + (("--fd",) if fd else ())
        self.sim = self.procs.start("hil sim", system_under_test(sim_argv(sim_mode, *extra)))
        self.sim.wait_line("hil sim: ready", READY_S)
        env = dict(os.environ, NOTIFY_SOCKET=str(self.notify.path))
        self.ctl = self.procs.start("hil run", system_under_test(hil("run", "--config", str(self.config))), env=env)
        self.notify.wait_for("READY=1", READY_S, self.ctl)
        assert self.client.wait_for_robot(30.0), "the controller's Zenoh subscriber is not reachable"

    def expect_running(self, n_cycles: int) -> dict:
        """Run ``n_cycles`` and check the arm is under control: enabled, no fault latched. The
        CPU the guest used meanwhile goes to the session's report (vcanlib.REPORT)."""
        c0 = self.status()["cycles"]
        cpu = CpuShare()
        cpu.start()
        st = self.run_cycles(n_cycles)
        report_cpu(f"{RATE_HZ:g} Hz, {self.sim_mode} target", cpu.stop(st["cycles"] - c0))
        if st["latched_faults"] or not st["enabled"]:
            why = ""
            if "drive_fault" in st["latched_faults"] and self.sim_mode == "realtime":
                why = (f"\n(drive_fault with a realtime target: {WATCHDOG_MS:g} ms passed between two "
                       "torque commands as the drives saw them, hil run or hil sim off the CPU that long)")
            if "stale_state" in st["latched_faults"]:
                why += ("\n(stale_state: the target's replies missed reply_timeout_us for [safety] "
                        "stale_cycles cycles in a row; on User-Mode Linux's single CPU, that is hil sim "
                        "or hil run not getting the CPU in time)")
            raise AssertionError(
                f"the arm is not under control after {n_cycles} cycles: faults {st['latched_faults']}, "
                f"enabled {st['enabled']}, drives {st['drives']}; {st['cycles']} cycles, "
                f"{st['deadline_misses']} deadline misses, {st['missing_frames']} missing and "
                f"{st['rejected_frames']} rejected frames{why}")
        return st

    def status(self) -> dict:
        st = self.client.command("status", timeout_s=10.0)
        assert st["ok"], st
        return st

    def wait_status(self, what: str, pred, timeout_s: float, poll_s: float = 0.05) -> dict:
        deadline = time.monotonic() + timeout_s
        st = None
        while time.monotonic() < deadline:
            st = self.status()
            if pred(st):
                return st
            time.sleep(poll_s)
        raise AssertionError(f"{what}: not within {timeout_s} s; last status {st}\n{self.procs.report()}")

    def run_cycles(self, n: int) -> dict:
        """Wait until the controller has run ``n`` more cycles (its own clock, not ours)."""
        c0 = self.status()["cycles"]
        return self.wait_status(f"{n} more cycles after {c0}", lambda s: s["cycles"] >= c0 + n,
                                timeout_s=max(30.0, 20 * n * PERIOD_S), poll_s=0.2)

    def stop_controller(self) -> None:
        if self.client is not None:
            self.client.close()
            self.client = None
        rc = self.ctl.stop()
        err = self.ctl.stderr()
        assert rc == 0, f"hil run exited {rc}:\n{err}"
        line = next((x for x in err.splitlines() if "stopped: " in x), None)
        assert line is not None, f"no 'stopped:' line from hil run:\n{err}"
        fields = {"cycles": r"(\d+) cycles", "rate_hz": r"([\d.]+) Hz", "deadline_misses": r"(\d+) deadline misses",
                  "skipped_periods": r"(\d+) periods skipped", "dropped_records": r"(\d+) records dropped"}
        found = {k: re.search(rx, line) for k, rx in fields.items()}
        missing = [k for k, m in found.items() if m is None]
        assert not missing, f"hil run's stop line has no {missing}: {line}"
        self.ctl_stats = {k: (float if k == "rate_hz" else int)(m[1]) for k, m in found.items()}

    def stop_sim(self) -> dict:
        rc = self.sim.stop()
        assert rc == 0, f"hil sim exited {rc}:\n{self.sim.stderr()}"
        return json.loads(self.sim.stdout_text.strip().splitlines()[-1])

    def mcap(self) -> Path:
        logs = sorted((self.tmp / "runs").glob("*.mcap"))
        assert len(logs) == 1, f"expected one MCAP file, found {logs}"
        return logs[0]

    def close(self) -> None:
        if self.client is not None:
            self.client.close()
        self.procs.close()
        self.notify.close()


@pytest.fixture
def rig(tmp_path):
    r = Rig(tmp_path)
    try:
        yield r
    finally:
        r.close()


def frames(path: Path) -> list[dict]:
    return [m for _t, m in iter_frames(path)]


def check_every_cycle_recorded(rig: Rig, recs: list[dict]) -> None:
    n = rig.ctl_stats["cycles"]
    assert [r["cycle"] for r in recs] == list(range(n)), "cycles missing from (or extra in) the MCAP"
    assert rig.ctl_stats["dropped_records"] == 0


def drive_phases(rig: Rig, phases: list[tuple[str, list[float], float]]) -> None:
    """Each phase's setpoint (X0, K; B = 12) over Zenoh, then two seconds of cycles under it."""
    for _name, x0, k in phases:
        reply = rig.client.command("setpoint", setpoint={"x0": x0, "K": k, "B": 12.0})
        assert reply == {"ok": True, "accepted": True}, reply
        rig.expect_running(int(2.0 * RATE_HZ))


def stop_and_read_cycles(rig: Rig) -> tuple[Path, list[dict]]:
    """Stop both processes; the MCAP and its cycles, each of them recorded and none stopped."""
    rig.stop_controller()
    summary = rig.stop_sim()
    assert summary["rejected_frames"] == 0, summary
    path = rig.mcap()
    recs = list(iter_cycles(path))
    check_every_cycle_recorded(rig, recs)
    assert all(r["stop_category"] == -1 for r in recs), "a fault stopped the arm"
    return path, recs


def check_phase(recs: list[dict], name: str, x0: list[float], k: float) -> tuple:
    """The settled end of a phase (its last 0.4 s): X tracks X0 in free space; against the wall
    the contact force is K (X0 - X) and the two-springs-in-series prediction."""
    sel = [r for r in recs if np.allclose(r["x0"], x0, atol=1e-9) and np.isclose(r["K"][0][0], k)]
    assert len(sel) >= 1.2 * RATE_HZ, f"{name}: only {len(sel)} cycles at the target setpoint"
    tail = sel[-int(0.4 * RATE_HZ):]
    x = np.mean([r["x"] for r in tail], axis=0)
    f_contact = -np.mean([r["f_int"][0] for r in tail])  # the wall pushes along -x
    spring = k * (x0[0] - x[0])
    seen = (name, x.tolist(), f_contact, spring)
    if x0[0] <= WALL_X:
        assert np.linalg.norm(x - np.array(x0)) < 2e-3, f"{name}: X = {x} does not track X0 = {x0}"
        assert abs(f_contact) < 0.05, seen
    else:
        predicted = k * WALL_K * (x0[0] - WALL_X) / (k + WALL_K)
        assert f_contact == pytest.approx(spring, rel=0.02), seen
        assert f_contact == pytest.approx(predicted, rel=0.03), (seen, predicted)
        assert abs(x[1] - x0[1]) < 2e-3, f"{name}: y = {x[1]} does not track {x0[1]}"
    return seen


def report_phases(recs: list[dict], seen: list[tuple]) -> None:
    report("phases (name, X, F contact, K (X0 - X)): " + "; ".join(
        f"{name} X = ({x[0]:.4f}, {x[1]:.4f}) F = {f:.2f} N, spring {sp:.2f} N" for name, x, f, sp in seen))
    # Timing is hil bench's to measure, against references taken in the same run: reported here.
    overruns = sum(r["overrun"] for r in recs)
    report(f"deadline misses {overruns} of {len(recs)} cycles ({100 * overruns / len(recs):.1f} %)")


def test_setpoints_over_zenoh_drive_the_loop_on_vcan(rig):
    """X tracks X0 in free space; against the wall the contact force is the commanded spring."""
    rig.start("lockstep")
    # (At 100 Hz this light arm renders at most ~450 N/m with the gain margin: docs/safety.md.)
    phases = [("free", [0.50, 0.40], 300.0), ("wall K=300", [0.65, 0.40], 300.0),
              ("wall K=400", [0.65, 0.40], 400.0)]
    drive_phases(rig, phases)
    refused = rig.client.command("setpoint", setpoint={"K": [[300.0, 5.0], [0.0, 300.0]]})
    assert refused["ok"] is False and "symmetric" in refused["error"]
    path, recs = stop_and_read_cycles(rig)
    seen = [check_phase(recs, *phase) for phase in phases]
    setpoints = [m for _t, m in iter_messages(path, TOPIC_SETPOINT)]
    assert [m["accepted"] for m in setpoints] == [True, True, True, False]
    report_phases(recs, seen)


def test_can_fd_loop_runs_on_packed_frames_on_vcan(rig):
    """CAN FD (vcan0 at mtu 72): hil sim --fd and hil run with [bus] fd = true exchange the packed
    frames (every joint's state in one frame, one F/T sample in one, every torque in one), the
    law renders the commanded spring against the wall, every cycle is recorded."""
    assert vcan_mtu() == 72, f"{VCAN} has mtu {vcan_mtu()}: CAN FD needs 72"
    rig.start("lockstep", fd=True)
    phases = [("wall K=300, CAN FD", [0.65, 0.40], 300.0)]
    drive_phases(rig, phases)
    path, recs = stop_and_read_cycles(rig)
    seen = [check_phase(recs, *phase) for phase in phases]
    fr = frames(path)
    rx = Counter(f["id"] for f in fr if f["dir"] == "rx" and not f["rejected"])
    tx = Counter(f["id"] for f in fr if f["dir"] == "tx")
    p = Protocol(N)
    assert set(rx) - set(p.heartbeat_ids()) == {ID_STATE_FD, ID_FT_FD}, rx
    assert ID_TORQUE_FD in tx and not set(tx) & set(p.torque_ids()), tx
    for f in fr:
        if f["id"] in (ID_STATE_FD, ID_FT_FD, ID_TORQUE_FD):
            assert f["fd"] and len(f["data"]) > 8, f
    # One packed torque frame a cycle (how many replies came in time is the bus's, not asserted).
    assert tx[ID_TORQUE_FD] >= len(recs)
    report_phases(recs, seen)


def heartbeats_after(path: Path, t0_ns: int, protocol: Protocol) -> list[tuple[int, dict]]:
    """(receive time [ns], signals) of every heartbeat recorded from ``t0_ns`` on."""
    out = []
    for f in frames(path):
        if f["dir"] == "rx" and f["t_ns"] >= t0_ns and ID_HEARTBEAT < f["id"] <= ID_HEARTBEAT + N:
            out.append((f["t_ns"], protocol.decode(f["id"], bytes(f["data"])).signals))
    return out


def check_watchdog_trips(summary: dict) -> None:
    """The drives' own account (``hil sim --json``, plant time): each joint tripped once, its
    torque cut within the watchdog time of its last command, at its once-a-period check."""
    trips = summary["watchdog_trips"]
    assert sorted(t["joint"] for t in trips) == list(range(1, N + 1)), trips
    for t in trips:
        late_ms = (t["tripped_s"] - t["last_command_s"]) * 1e3
        assert WATCHDOG_MS < late_ms <= WATCHDOG_MS + PERIOD_S * 1e3 + 1e-6, (
            f"joint {t['joint']}: torque off {late_ms:.1f} ms after its last command (watchdog {WATCHDOG_MS} ms)")


FREEZE_S = 4 * WATCHDOG_MS / 1e3  # far past the watchdog time, however late SIGSTOP lands


def test_frozen_controller_trips_the_drive_watchdog_and_stays_off(rig):
    rig.start("realtime")
    rig.expect_running(100)
    t_stop_ns = time.time_ns()
    t0 = time.monotonic()
    rig.ctl.signal(signal.SIGSTOP)
    time.sleep(FREEZE_S)
    rig.ctl.signal(signal.SIGCONT)
    frozen_s = time.monotonic() - t0
    st = rig.wait_status("the controller sees the drive fault", lambda s: "drive_fault" in s["latched_faults"], 10.0)
    assert st["enabled"] is False
    # It does not re-enable by itself: a second later the drives are still in FAULT, torque off.
    st = rig.run_cycles(int(1.0 * RATE_HZ))
    assert st["enabled"] is False and "drive_fault" in st["latched_faults"], st
    assert st["drives"] == ["fault", "fault"], st
    rig.stop_controller()
    summary = rig.stop_sim()
    assert summary["drive_states"] == ["fault", "fault"], summary
    check_watchdog_trips(summary)

    p = Protocol(N)
    path = rig.mcap()
    hb = heartbeats_after(path, t_stop_ns, p)
    # Heartbeats sent while the watchdog still ran say ENABLED; from the first FAULT on, every one
    # says FAULT / WATCHDOG (when the trip came is the drives' own account, checked above).
    k = next((i for i, (_t, s) in enumerate(hb) if s["State"] == DriveState.FAULT), None)
    assert k is not None, f"no FAULT heartbeat after the freeze: {hb}"
    assert all(s["State"] == DriveState.ENABLED for _t, s in hb[:k]), hb[:k]
    assert all(s["State"] == DriveState.FAULT and s["FaultCode"] == FaultCode.WATCHDOG for _t, s in hb[k:]), hb[k:]
    tx_after = [f for f in frames(path) if f["dir"] == "tx" and f["t_ns"] >= t_stop_ns]
    nmt = [p.decode(ID_NMT, bytes(f["data"])).signals["Command"] for f in tx_after if f["id"] == ID_NMT]
    assert NmtCommand.ENABLE not in nmt and NmtCommand.RESET_FAULT not in nmt, nmt
    recs = list(iter_cycles(path))
    check_every_cycle_recorded(rig, recs)
    k_fault = next(i for i, r in enumerate(recs) if r["stop_category"] != -1)
    # drive_fault and schedule_slip are category 0, but the simulated arm has no brakes and its
    # joint state stays valid: the stage holds gravity (category 2) rather than let it fall, for
    # good (docs/safety.md); the drives, in FAULT, apply nothing until reset and enable.
    assert all(r["stop_category"] == 2 for r in recs[k_fault:]), "expected a hold without brakes"
    report(f"frozen {frozen_s * 1e3:.1f} ms; fault taken at cycle {k_fault}; {len(hb) - k} FAULT heartbeats")


def test_killed_controller_torque_off_within_the_watchdog_time(rig):
    rig.start("realtime")
    rig.expect_running(100)
    p = Protocol(N)
    joint_ids = tuple(p.joint_state_ids())
    sniff = open_bus(BusSpec("socketcan", VCAN, receive_ids=(*p.torque_ids(), *joint_ids, *p.heartbeat_ids())))
    probe = open_bus(BusSpec("socketcan", VCAN))
    try:
        time.sleep(0.05)  # let the sniffer see the loop's last torque commands
        # Timed from this process: above the dying controller's writer, below hil sim.
        with measuring_priority(FIFO_PRIORITY - 10):
            os.kill(rig.ctl.pid, signal.SIGKILL)
            t_kill = time.time()
            last_torque = None
            first_fault = None
            watchdog_hb = None
            counter = 0
            deadline = time.monotonic() + 2.0
            next_sync = time.monotonic()
            while time.monotonic() < deadline and (first_fault is None or watchdog_hb is None):
                now = time.monotonic()
                if now >= next_sync and last_torque is not None:
                    # Act as a bare master: SYNC every 2 ms so the drives report their state.
                    probe.send(_frame(ID_SYNC, p.encode_sync(counter)))
                    counter = (counter + 1) % 16
                    next_sync = now + 0.002
                msg = sniff.recv(timeout=0.0005)
                if msg is None:
                    continue
                fid = msg.arbitration_id
                if ID_TORQUE < fid <= ID_TORQUE + N:
                    if p.decode(fid, msg.data).signals["Mode"] == TorqueMode.TORQUE:
                        last_torque = msg.timestamp
                elif fid in joint_ids and first_fault is None:
                    if p.decode(fid, msg.data).signals["State"] == DriveState.FAULT:
                        first_fault = msg.timestamp
                elif ID_HEARTBEAT < fid <= ID_HEARTBEAT + N:
                    s = p.decode(fid, msg.data).signals
                    if s["State"] == DriveState.FAULT:
                        watchdog_hb = s
    finally:
        sniff.shutdown()
        probe.shutdown()
    assert last_torque is not None and last_torque <= t_kill, "saw no torque command before the kill"
    assert first_fault is not None, "the drives never reported FAULT after the controller died"
    assert watchdog_hb is not None and watchdog_hb["FaultCode"] == FaultCode.WATCHDOG, watchdog_hb
    dt_ms = (first_fault - last_torque) * 1e3
    summary = rig.stop_sim()
    assert summary["drive_states"] == ["fault", "fault"], summary
    check_watchdog_trips(summary)
    # Seen on the bus: never before the watchdog time (a drive's plant clock never runs ahead of
    # the wall clock, and it reads a command no earlier than it was sent). How much later is the
    # 2 ms probe, the reply's way back and, on User-Mode Linux's one CPU, the guest kernel tearing
    # the killed process down: a figure, not a pass/fail bound.
    assert dt_ms >= WATCHDOG_MS, (
        f"torque off seen on the bus {dt_ms:.1f} ms after the last command, before the {WATCHDOG_MS:g} ms watchdog")
    report(f"last torque command -> drives in FAULT (torque off) seen on the bus: {dt_ms:.1f} ms "
           f"(watchdog {WATCHDOG_MS:g} ms)")


def _frame(fid: int, data: bytes):
    import can

    return can.Message(arbitration_id=fid, data=data, is_extended_id=False)


def test_dead_sim_target_is_detected_within_3_cycles_and_the_arm_stops(rig):
    rig.start("lockstep")
    rig.expect_running(100)
    rig.sim.popen.kill()
    rig.sim.popen.wait(10.0)
    st = rig.wait_status("the controller latches stale_state", lambda s: "stale_state" in s["latched_faults"], 10.0)
    st = rig.run_cycles(int(0.5 * RATE_HZ))  # past the 0.2 s ramp
    assert st["enabled"] is False, st
    rig.stop_controller()

    p = Protocol(N)
    path = rig.mcap()
    recs = list(iter_cycles(path))
    check_every_cycle_recorded(rig, recs)
    fresh = [bool(r["health"] & HEALTH_STATE_FRESH) for r in recs]
    k_dead = max(i for i, f in enumerate(fresh) if f) + 1  # the first cycle of the final silence
    k_stop = next(i for i, r in enumerate(recs) if r["stop_category"] != -1)
    assert k_stop >= k_dead, "stopped before the target died"
    assert k_stop - k_dead + 1 <= 3, f"detected {k_stop - k_dead + 1} cycles after the target died"
    cats = [r["stop_category"] for r in recs[k_stop:]]
    assert set(cats) == {1}, "expected stop category 1 (ramp down, then disable) for stale state"
    # The torque ramps from its value at the fault to zero within ramp_time_s = 0.2 s, then stays 0.
    tau = np.array([r["tau_limited"] for r in recs[k_stop:]])
    n_ramp = int(round(0.2 * RATE_HZ))
    assert np.all(np.abs(tau[n_ramp + 1:]) == 0.0), "torque not zero after the ramp"
    mag = np.abs(tau[:n_ramp + 2])
    assert np.all(np.diff(mag, axis=0) <= 1e-9), "torque magnitude rose during the ramp"
    tx = [f for f in frames(path) if f["dir"] == "tx" and f["id"] == ID_NMT]
    assert any(p.decode(ID_NMT, bytes(f["data"])).signals["Command"] == NmtCommand.DISABLE for f in tx)
    report(f"target dead from cycle {k_dead}; stop category 1 from cycle {k_stop}")


def test_injected_bad_crc_and_repeated_counter_frames_are_rejected_and_counted(rig):
    rig.start("lockstep")
    before = rig.expect_running(50)["rejected_frames"]
    inj = rig.procs.start("inject", [sys.executable, str(REPO / "tests" / "vcan" / "inject.py"), "--channel", VCAN,
                                     "follow", "--id", hex(ID_JOINT_STATE + 1), "--bad-crc", "20", "--repeat", "20",
                                     "--every", "5", "--timeout", "60"])
    assert inj.wait(120.0) == 0, inj.stderr()
    sent = json.loads(inj.stdout_text)
    assert len(sent["bad_crc"]) == 20 and len(sent["repeated"]) == 20
    st = rig.expect_running(50)  # the loop keeps running
    assert st["rejected_frames"] - before >= 40, st
    rig.stop_controller()
    summary = rig.stop_sim()
    assert summary["rejected_frames"] == 0

    path = rig.mcap()
    rx = [(bytes(f["data"]).hex(), f["rejected"]) for f in frames(path)
          if f["dir"] == "rx" and f["id"] == ID_JOINT_STATE + 1]
    # A corrupted payload never passes its CRC: recorded, and rejected each time. (With the arm
    # at rest the target's frames repeat every 16 cycles, so two corrupted copies can be equal.)
    bad = Counter(sent["bad_crc"])
    for h, n in bad.items():
        seen = [rej for d, rej in rx if d == h]
        assert len(seen) >= n and all(seen), f"bad-CRC frame {h} (sent {n}x) recorded as {seen}"
    # A repeated frame is an exact copy of the target's frame (valid CRC, the same counter again):
    # each must be recorded as rejected. (A genuine frame with the same bytes, 16 cycles later
    # with the arm at rest, is accepted: it does not count here.)
    rejected = Counter(d for d, rej in rx if rej)
    missing = Counter(sent["repeated"]) - rejected
    assert not missing, f"repeated-counter copies not recorded as rejected: {missing}"
    assert sum(rejected.values()) >= len(sent["bad_crc"]) + len(sent["repeated"])
    recs = list(iter_cycles(path))
    check_every_cycle_recorded(rig, recs)
    assert all(r["stop_category"] == -1 for r in recs)
    assert sum(r["rejected_frames"] for r in recs) >= 40
