"""``hil list``'s table and ``hil watch``'s screen from canned status, state and event messages;
the watch's quit paths (q, Ctrl-C), in-process and on a real terminal (a pty)."""
import os
import pty
import select
import signal
import subprocess
import sys
import termios
import time
from datetime import datetime

import pytest

from hil.cli.fleet import format_rows
from hil.watch import ALT_SCREEN_OFF, ALT_SCREEN_ON, WatchState, render, run
from hil.zenoh_io import free_tcp_port

STATUS = {"ok": True, "robot": "left", "cycles": 12500, "rate_hz": 250.0, "deadline_misses": 3, "enabled": True,
          "stop_category": -1, "latched_faults": {}, "drives": ["enabled", "enabled"], "skipped_periods": 7,
          "setpoints_accepted": 4, "setpoints_rejected": 1, "setpoints_superseded": 2, "commands_run": 5,
          "commands_refused": 0, "torque_limit_nm": [60.0, 30.0], "x": [0.45, 0.55]}
STATE = {"cycle": 12500, "t_ns": 1_700_000_000_000_000_000, "q": [0.1, 1.2], "dq": [0.0, 0.0],
         "x": [0.4500, 0.5490], "x0": [0.45, 0.55], "f_int": [1.25, -2.5], "tau": [-15.0, 30.0],
         "stop_category": 0, "fault_flags": 1}
EVENT = {"t_ns": 1_700_000_000_000_000_000, "level": 3, "name": "operator", "kind": "setpoint_refused",
         "message": "setpoint_refused: K is not symmetric", "cycle": 12000}


def view_with(status=STATUS, states=(STATE,), events=(EVENT,)) -> WatchState:
    view = WatchState("left")
    view.take(status=status, states=states, events=events)
    return view


def test_the_screen_shows_rate_x_against_x0_f_int_torques_against_limits_faults_and_events():
    earlier = dict(STATE, cycle=12250, t_ns=STATE["t_ns"] - 1_000_000_000)  # 250 cycles in 1 s
    lines = render(view_with(states=(earlier, STATE)), now=datetime(2026, 12, 24, 4, 0, 0))
    text = "\n".join(lines)
    assert lines[0].startswith("hil watch left    04:00:00") and "q or Ctrl-C quits" in lines[0]
    assert "rate        250.0 Hz (configured 250)   deadline misses 3   skipped periods 7   cycle 12500" in text
    assert "enabled   yes   stop none   drives enabled, enabled" in text
    assert "faults    none" in text
    assert "X         [  0.4500   0.5490] m" in text
    assert "X0        [  0.4500   0.5500] m    |X0 - X| 0.0010 m" in text
    assert "F_int     [    1.25    -2.50] N" in text
    assert "torques   joint 1    -15.00 / 60 N m  [#####...............]  25.0 %" in text
    assert "          joint 2     30.00 / 30 N m  [####################] 100.0 %" in text
    assert "this cycle torque_limited" in text
    assert "setpoints 4 accepted, 1 refused, 2 superseded; commands 5 run, 0 refused" in text
    assert "WARNING setpoint_refused: K is not symmetric" in text


def test_the_screen_names_latched_faults_and_what_is_missing():
    faulted = dict(STATUS, enabled=False, stop_category=1, latched_faults={"stale_state": "joint 2: 3 cycles"})
    text = "\n".join(render(view_with(status=faulted, states=(), events=())))
    assert "enabled   NO   stop category 1   drives" in text
    assert "faults    stale_state: joint 2: 3 cycles" in text
    assert "rate         -- Hz" in text  # no two states to measure it from
    assert "state     no message on hil/left/state yet" in text and "  none" in text
    nothing = WatchState("right")
    nothing.take(status_error="no reply on hil/right/status within 0.25 s")
    text = "\n".join(render(nothing))
    assert "status    no reply from hil/right/status: no reply on hil/right/status within 0.25 s" in text


def test_the_list_has_a_line_an_arm():
    rows = [{"robot": "left", "status": STATUS},
            {"robot": "right", "status": dict(STATUS, robot="right", enabled=False,
                                              latched_faults={"schedule_slip": "x", "stale_ft": "y"})},
            {"robot": "third", "status": None, "error": "no reply on hil/third/status within 2 s"}]
    lines = format_rows(rows)
    assert lines[0].split() == ["robot", "enabled", "rate", "[Hz]", "cycles", "misses", "faults"]
    assert lines[1].split() == ["left", "yes", "250", "12500", "3", "none"]
    assert lines[2].split() == ["right", "no", "250", "12500", "3", "schedule_slip,", "stale_ft"]
    assert lines[3].startswith("third") and "no status reply: no reply on hil/third/status" in lines[3]


def test_run_redraws_until_q_and_leaves_the_screen_as_it_was():
    out, updates, keys = [], [], iter(["", "", "xq"])
    code = run(WatchState("left"), lambda v: updates.append(v.take(status=STATUS)), out.append,
               lambda timeout_s: next(keys), period_s=0.01)
    assert code == 0 and len(updates) == 3  # stopped at the third key read, the one with q
    assert out[0] == ALT_SCREEN_ON and out[-1] == ALT_SCREEN_OFF
    assert sum("hil watch left" in chunk for chunk in out) == 3


def test_run_quits_cleanly_on_ctrl_c():
    out = []

    def interrupted(_timeout_s):
        raise KeyboardInterrupt

    assert run(WatchState("left"), lambda v: None, out.append, interrupted, period_s=0.01) == 0
    assert out[-1] == ALT_SCREEN_OFF
    out.clear()
    assert run(WatchState("left"), lambda v: None, out.append, lambda t: "", period_s=0.0, updates=2) == 0
    assert sum("hil watch left" in chunk for chunk in out) == 2 and out[-1] == ALT_SCREEN_OFF


def _controlling_terminal():
    """In the child: a session of its own whose controlling terminal is the pty (stdin), so the
    terminal's Ctrl-C is a SIGINT to it, as in a shell."""
    import fcntl
    import termios

    os.setsid()
    fcntl.ioctl(0, termios.TIOCSCTTY, 0)


def _pty_watch():
    """``hil watch nobody`` on a pty (a peer session towards a free port: no arm answers)."""
    master, slave = pty.openpty()
    _pty_watch.modes = termios.tcgetattr(slave)
    proc = subprocess.Popen([sys.executable, "-m", "hil.cli", "watch", "nobody", "--connect",
                             f"tcp/127.0.0.1:{free_tcp_port()}", "--hz", "10"],
                            stdin=slave, stdout=slave, stderr=slave, preexec_fn=_controlling_terminal)
    os.close(slave)
    return proc, master


def _read_until(master: int, proc, needle: bytes, timeout_s: float = 60.0) -> bytes:
    seen = b""
    deadline = time.monotonic() + timeout_s
    while needle not in seen:
        assert time.monotonic() < deadline, f"no {needle!r} within {timeout_s} s: {seen[-2000:]!r}"
        ready, _, _ = select.select([master], [], [], 0.1)
        if ready:
            try:
                seen += os.read(master, 65536)
            except OSError:  # the child closed the terminal
                break
    return seen


@pytest.mark.parametrize("quit_with", [b"q", b"\x03"])
def test_hil_watch_on_a_terminal_quits_on_q_and_on_ctrl_c(quit_with):
    proc, master = _pty_watch()
    try:
        seen = _read_until(master, proc, b"no reply from hil/nobody/status")
        assert ALT_SCREEN_ON.encode() in seen
        assert not termios.tcgetattr(master)[3] & termios.ICANON  # cbreak: a key without Enter
        os.write(master, quit_with)  # Ctrl-C: the terminal's SIGINT to the watch's process group
        rc = proc.wait(timeout=30)
        rest = _read_until(master, proc, ALT_SCREEN_OFF.encode())
        assert rc == 0 and b"Traceback" not in seen + rest, (seen + rest)[-2000:]
        assert termios.tcgetattr(master) == _pty_watch.modes  # the terminal as it was
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
            proc.wait()
        os.close(master)
