"""``hil sim``: its own process until SIGTERM/SIGINT (exit 0), serving a bus, scripted faults."""
import argparse
import json
import signal
import subprocess
import sys
import threading
import time
import uuid
from pathlib import Path

import can
import pytest

from drivers.cycle_frames import CycleCodec, TxCounters
from drivers.e2e import E2EStatus
from drivers.protocol import ID_SYNC, DriveState, NmtCommand, Protocol, TorqueMode
from sim_target.cli import add_arguments, register, run_sim

ROOT = Path(__file__).resolve().parent.parent.parent
WAIT_S = 30.0  # the most a step waits for the target (a thread or a process): a bound, never a pass criterion


def wait_ready(proc, timeout=60.0):
    t_end = time.monotonic() + timeout
    while time.monotonic() < t_end:
        line = proc.stderr.readline()
        if "hil sim: ready" in line:
            return line
        if not line and proc.poll() is not None:
            break
    raise AssertionError(f"hil sim did not report ready (exit {proc.poll()})")


@pytest.mark.parametrize("sig", [signal.SIGTERM, signal.SIGINT], ids=["SIGTERM", "SIGINT"])
def test_sim_process_runs_until_signalled_and_exits_0(sig):
    t_popen = time.monotonic()
    proc = subprocess.Popen(
        [sys.executable, "-m", "sim_target.cli", "--channel", f"p-{uuid.uuid4().hex[:6]}",
         "--model", "planar3", "--interface", "virtual", "--mode", "realtime", "--json"],
        cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        line = wait_ready(proc)
        assert "planar3 (3 joints)" in line and "realtime" in line
        time.sleep(0.25)
        assert proc.poll() is None  # still serving
        proc.send_signal(sig)
        out, err = proc.communicate(timeout=30)
        elapsed_s = time.monotonic() - t_popen
    finally:
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode == 0, err
    summary = json.loads(out)
    # Realtime: the plant follows the wall clock, never ahead of it. How far it got before the
    # signal is how much CPU this machine gave the process meanwhile (on a loaded one, maybe none:
    # the handler can run before the first turn); following the clock is tested on an injected
    # one (test_sim_target.py::test_realtime_mode_follows_the_clock_and_the_watchdog_trips_without_syncs).
    assert 0.0 <= summary["plant_time_s"] <= elapsed_s
    assert summary["syncs"] == 0 and summary["drive_states"] == ["disabled"] * 3  # nobody commanded it
    assert "stopped after" in err


def test_bad_arguments_exit_2_with_the_reason(tmp_path):
    bad = tmp_path / "f.json"
    bad.write_text('{"fault": [{"kind": "explode", "start_cycle": 1}]}')
    out = subprocess.run([sys.executable, "-m", "sim_target.cli", "--channel", "x", "--model", "planar2",
                          "--interface", "virtual", "--faults", str(bad)],
                         cwd=ROOT, capture_output=True, text=True, timeout=240)
    assert out.returncode == 2 and "allowed kinds" in out.stderr


def test_sched_fifo_out_of_range_exits_2_naming_the_allowed_range():
    out = subprocess.run([sys.executable, "-m", "sim_target.cli", "--channel", "x", "--model", "planar2",
                          "--interface", "virtual", "--sched-fifo", "150"],
                         cwd=ROOT, capture_output=True, text=True, timeout=240)
    assert out.returncode == 2 and "--sched-fifo 150: must be in 1..99" in out.stderr


def parse(argv):
    p = argparse.ArgumentParser()
    register(p.add_subparsers(dest="command"))
    return p.parse_args(["sim", *argv])


@pytest.mark.parametrize("fd", [False, True], ids=["classic", "fd"])
def test_served_target_answers_a_controller_with_scripted_faults(tmp_path, fd):
    """The process's serving loop, in a thread on python-can's virtual bus, against the
    controller's codec: replies every cycle, drives enable, a scripted drop is seen as MISSING."""
    faults = tmp_path / "faults.toml"
    frames = "STATE_FD" if fd else "J1_STATE"
    faults.write_text(f'[[fault]]\nkind = "drop"\nframes = ["{frames}"]\nstart_cycle = 20\ncycles = 2\n')
    ch = f"s-{uuid.uuid4().hex[:6]}"
    args = parse(["--channel", ch, "--model", "planar2", "--interface", "virtual", "--faults", str(faults),
                  "--gravity", "horizontal"] + (["--fd"] if fd else []))
    assert args.func.__name__ == "_cmd"
    stop, ready = threading.Event(), threading.Event()
    th = threading.Thread(target=run_sim, args=(args, stop, ready), daemon=True)
    th.start()
    assert ready.wait(30)
    bus = can.Bus(interface="virtual", channel=ch, receive_own_messages=False)
    codec = CycleCodec(Protocol(2), fd=fd)
    col, tx = codec.collector(), TxCounters()
    results = []
    replies = None  # the ids every cycle's replies carry (learnt from cycles 0-19, all complete)
    try:
        bus.send(codec.to_message(*codec.nmt_frame(NmtCommand.ENABLE, 0, tx)))
        for k in range(30):
            bus.send(codec.to_message(*codec.sync_frame(tx)))
            col.start_cycle(tx[ID_SYNC])
            seen = set()
            # Cycles 20 and 21 lack the dropped frame: they end once the cycle's other replies are
            # in (the target sends a cycle's replies in order, the joint states first, so the
            # dropped one would have come before them); the others end when complete. How long
            # the target's thread takes is this machine's (WAIT_S bounds a failure only).
            t_end = time.monotonic() + WAIT_S
            while not (col.complete or (k in (20, 21) and len(replies & seen) >= len(replies) - 1)):
                assert time.monotonic() < t_end, f"cycle {k}: replies {sorted(seen)} in {WAIT_S} s"
                m = bus.recv(timeout=0.05)
                if m is not None:
                    col.feed(m.arbitration_id, m.data)
                    seen.add(m.arbitration_id)
            while (m := bus.recv(timeout=0.0)) is not None:
                col.feed(m.arbitration_id, m.data)
                seen.add(m.arbitration_id)
            if k < 20:
                replies = seen if replies is None else replies & seen
            results.append(col.finish())
            for fid, data in codec.command_frames([0.1, 0.1], TorqueMode.TORQUE, tx):
                bus.send(codec.to_message(fid, data))
    finally:
        stop.set()
        th.join(10)
        bus.shutdown()
    assert not th.is_alive()
    assert all(r.all_fresh for i, r in enumerate(results) if i not in (20, 21))
    assert [r.joint_status[0] for r in results[20:22]] == [E2EStatus.MISSING] * 2
    assert results[-1].drive_state == (DriveState.ENABLED, DriveState.ENABLED)


def test_cli_arguments_build_the_scenario(tmp_path):
    from sim_target.cli import build_target

    p = argparse.ArgumentParser()
    add_arguments(p)
    args = p.parse_args(["--channel", "x", "--model", "planar3", "--q0", "0,45,45", "--wall", "0.7",
                         "--payload", "0.5", "--pulse", "0.1,0.05,5,0", "--viscous", "0.2", "--coulomb", "0.1",
                         "--encoder-cpr", "65536", "--ft-noise", "0.1,0.01", "--ft-bias", "1,2,3",
                         "--seed", "3", "--fd", "--wire-time", "--integrator", "rk4", "--rate", "500"])
    target, proto = build_target(args)
    s = target.spec
    assert proto.n_joints == 3 and target.period_s == pytest.approx(0.002) and s.fd and s.wire is not None
    assert s.wall.x_m == 0.7 and s.payload_kg == 0.5 and s.pulses[0].force_n == (5.0, 0.0, 0.0)
    assert s.friction.viscous_nm_s_rad == 0.2 and s.sensors.encoder_counts_per_rev == 65536
    assert s.sensors.ft_bias_force_n == (1.0, 2.0, 3.0) and s.integrator == "rk4"
    args = p.parse_args(["--channel", "x", "--model", "planar2", "--q0", "1,2,3"])
    with pytest.raises(ValueError, match="3 angles for the 2 joints"):
        build_target(args)
