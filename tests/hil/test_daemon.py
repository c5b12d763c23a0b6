"""`hil run` under a fake systemd: READY, WATCHDOG, SIGHUP valid and invalid, SIGTERM exit 0."""
import json
import os
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import pytest

from hil.client import HilClient
from hil.config import embedded_default_text
from hil.replay import verify
from hil.zenoh_io import free_tcp_port
from logs.reader import config_changes, iter_cycles


class FakeSystemd:
    def __init__(self, path: Path):
        self.sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
        self.sock.bind(str(path))
        self.sock.settimeout(0.2)
        self.messages: list[str] = []

    def wait_for(self, field: str, timeout_s: float) -> str:
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            try:
                msg = self.sock.recv(4096).decode()
            except socket.timeout:
                continue
            self.messages.append(msg)
            if field in msg.splitlines():
                return msg
        raise AssertionError(f"no {field} within {timeout_s} s; got {self.messages}")


STOP_S = 3.0  # how long the slip test stops the daemon (SIGSTOP)
WAIT_S = 60.0  # the most a step waits for the daemon (a bound on a failure, never a pass criterion)


@pytest.fixture
def daemon(tmp_path, request):
    """``hil run`` of the embedded default under a fake systemd; an indirect parameter is its
    [safety] max_cycle_gap_ms."""
    port = free_tcp_port()
    text = embedded_default_text().replace("7447", str(port)).replace(
        'dir = "runs"', f'dir = "{tmp_path / "runs"}"').replace(
        'channel = "hil-demo"', f'channel = "daemon-{port}"')
    gap_ms = getattr(request, "param", None)
    if gap_ms is not None:
        assert "max_cycle_gap_ms = 80.0" in text
        text = text.replace("max_cycle_gap_ms = 80.0", f"max_cycle_gap_ms = {gap_ms}")
    cfg = tmp_path / "arm.toml"
    cfg.write_text(text)
    systemd = FakeSystemd(tmp_path / "notify.sock")
    env = dict(os.environ, NOTIFY_SOCKET=str(tmp_path / "notify.sock"), WATCHDOG_USEC="400000")
    proc = subprocess.Popen([sys.executable, "-m", "hil.cli", "run", "--config", str(cfg)],
                            env=env, stderr=subprocess.PIPE, text=True)
    try:
        yield proc, systemd, cfg, port, tmp_path
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()


def test_ready_watchdog_reload_and_controlled_stop(daemon):
    proc, systemd, cfg, port, tmp_path = daemon
    systemd.wait_for("READY=1", 30.0)
    systemd.wait_for("WATCHDOG=1", WAIT_S)
    systemd.wait_for("WATCHDOG=1", WAIT_S)  # pinged repeatedly from the loop
    with HilClient("demo-arm", (f"tcp/127.0.0.1:{port}",)) as client:
        assert client.command("status", timeout_s=WAIT_S)["ok"]
        # A valid reload: new stiffness and torque limits.
        cfg.write_text(cfg.read_text().replace("stiffness_n_m = [[300.0, 0.0], [0.0, 300.0]]",
                                               "stiffness_n_m = [[500.0, 0.0], [0.0, 500.0]]").replace(
                                               "torque_nm = [60.0, 30.0]", "torque_nm = [40.0, 20.0]"))
        proc.send_signal(signal.SIGHUP)
        systemd.wait_for("RELOADING=1", WAIT_S)
        systemd.wait_for("READY=1", WAIT_S)
        # The smoother takes K to 500 at its rate limit; waited for in the loop's own status.
        deadline = time.monotonic() + WAIT_S
        while (k := client.command("status", timeout_s=WAIT_S)["setpoint"]["K"]) != [[500.0, 0.0], [0.0, 500.0]]:
            assert time.monotonic() < deadline, f"K after the reload: {k}"
            time.sleep(0.05)
        # An invalid file: refused, the old config stays and the loop runs on.
        good = cfg.read_text()
        cfg.write_text(good.replace("rate_hz = 1000", "rate_hz = -3"))
        proc.send_signal(signal.SIGHUP)
        systemd.wait_for("READY=1", WAIT_S)
        status = client.command("status", timeout_s=WAIT_S)
        assert status["ok"] and status["setpoint"]["K"] == [[500.0, 0.0], [0.0, 500.0]]
        cycles_before = status["cycles"]
    time.sleep(0.2)
    proc.send_signal(signal.SIGTERM)
    systemd.wait_for("STOPPING=1", WAIT_S)
    rc = proc.wait(timeout=WAIT_S)  # (bounds a hang only: how fast it stops is the machine's)
    stderr = proc.stderr.read()
    assert rc == 0, stderr
    assert "reload refused, old config stays: [loop] rate_hz = -3" in stderr
    logs = list((tmp_path / "runs").glob("*.mcap"))
    assert len(logs) == 1
    cycles = [r["cycle"] for r in iter_cycles(logs[0])]  # a finished, indexed file
    assert cycles == list(range(len(cycles))) and len(cycles) > cycles_before
    # The reload is recorded with its cycle (the refused one is not), and replay follows it.
    (change,) = config_changes(logs[0])
    assert 0 < change.from_cycle < cycles_before and "torque_nm = [40.0, 20.0]" in change.toml
    assert verify(logs[0])["bit_exact"]


def test_check_mode_exit_codes(tmp_path):
    good = tmp_path / "good.toml"
    good.write_text(embedded_default_text())
    bad = tmp_path / "bad.toml"
    bad.write_text(embedded_default_text().replace("substeps = 4", "substeps = 0"))
    r = subprocess.run([sys.executable, "-m", "hil.cli", "run", "--config", str(good), "--check"],
                       capture_output=True, text=True, timeout=240)
    assert r.returncode == 0 and "OK" in r.stdout
    r = subprocess.run([sys.executable, "-m", "hil.cli", "run", "--config", str(bad), "--check"],
                       capture_output=True, text=True, timeout=240)
    assert r.returncode == 2 and "[sim] substeps = 0: allowed range is [1, 100]" in r.stderr


def test_send_prints_reply_and_exits_1_when_refused(daemon):
    proc, systemd, cfg, port, _ = daemon
    systemd.wait_for("READY=1", 30.0)
    base = [sys.executable, "-m", "hil.cli", "send"]
    r = subprocess.run(base + ["setpoint", "--config", str(cfg), "--x0", "0.5,0.3", "--k", "400", "--json"],
                       capture_output=True, text=True, timeout=240)
    assert r.returncode == 0 and json.loads(r.stdout) == {"ok": True, "accepted": True}
    r = subprocess.run(base + ["setpoint", "--config", str(cfg), "--m", "1.5", "--law", "inertia", "--json"],
                       capture_output=True, text=True, timeout=240)
    assert r.returncode == 0 and json.loads(r.stdout) == {"ok": True, "accepted": True}, r.stdout + r.stderr
    r = subprocess.run(base + ["setpoint", "--config", str(cfg), "--k", "400,1,0,400"],
                       capture_output=True, text=True, timeout=240)
    assert r.returncode == 1 and "must be symmetric" in r.stdout
    r = subprocess.run(base + ["cmd", "status", "--connect", f"tcp/127.0.0.1:{port}", "--robot", "demo-arm", "--json"],
                       capture_output=True, text=True, timeout=240)
    assert r.returncode == 0 and json.loads(r.stdout)["robot"] == "demo-arm"
    proc.send_signal(signal.SIGTERM)
    assert proc.wait(timeout=WAIT_S) == 0


@pytest.mark.parametrize("daemon", [2000.0], indirect=True)
def test_a_stopped_loop_process_latches_schedule_slip_and_names_the_gap(daemon):
    """SIGSTOP for 3 s, SIGCONT: the cycle after the gap latches schedule_slip (stop category
    0, held as 2: the embedded arm has no brakes), the event names the gap, status and the log's info show it; the daemon runs on and
    answers. (The stop is at least 3 s long, the config's limit 2 s here: past the stalls a loaded
    machine gives the loop, tens of ms, which at the default 80 ms could latch it first.)"""
    proc, systemd, cfg, port, tmp_path = daemon
    systemd.wait_for("READY=1", 30.0)
    with HilClient("demo-arm", (f"tcp/127.0.0.1:{port}",)) as client:
        assert client.command("status", timeout_s=WAIT_S)["latched_faults"] == {}
        t0 = time.monotonic()
        proc.send_signal(signal.SIGSTOP)
        time.sleep(STOP_S)
        proc.send_signal(signal.SIGCONT)
        stopped_ms = (time.monotonic() - t0) * 1e3
        status = client.command("status", timeout_s=WAIT_S)
        while "schedule_slip" not in status["latched_faults"] and time.monotonic() - t0 < WAIT_S:
            status = client.command("status", timeout_s=WAIT_S)
        assert "schedule_slip" in status["latched_faults"], status
        assert status["stop_category"] == 2 and status["enabled"] is False
        assert status["schedule_gap_max_ms"] >= STOP_S * 1e3, (status, stopped_ms)
    proc.send_signal(signal.SIGTERM)
    rc = proc.wait(timeout=WAIT_S)
    stderr = proc.stderr.read()
    assert rc == 0, stderr
    (log,) = (tmp_path / "runs").glob("*.mcap")
    from logs.info import format_info, info
    from logs.reader import iter_messages
    from logs.schema import TOPIC_LOG, event_kind

    slips = [m["message"] for _t, m in iter_messages(log, TOPIC_LOG) if event_kind(m) == "schedule_slip"]
    assert len(slips) == 1 and "ms without a torque command (cycle" in slips[0], slips
    assert float(slips[0].split("schedule_slip: ")[1].split(" ms")[0]) >= STOP_S * 1e3
    r = info(log)
    assert r["flag_cycles"]["schedule_slip"] >= 1 and r["longest_gap_ms"] >= STOP_S * 1e3
    assert "cycles with the schedule_slip fault" in format_info(r)
    assert "schedule slips, longest gap" in stderr


def test_an_unexpected_exception_in_the_loop_exits_3_with_the_drives_disabled(tmp_path, monkeypatch):
    """hil run's exit code for a loop that stopped on a bug (docs: hil/daemon.py)."""
    from hil import controller as controller_module
    from hil.daemon import EXIT_LOOP_ERROR, Daemon

    port = free_tcp_port()
    cfg = tmp_path / "arm.toml"
    cfg.write_text(embedded_default_text().replace("7447", str(port)).replace(
        'dir = "runs"', f'dir = "{tmp_path / "runs"}"').replace('channel = "hil-demo"', f'channel = "bug-{port}"'))
    law = controller_module.Controller.law
    calls = [0]

    def failing_law(self, *a, **kw):
        calls[0] += 1
        if calls[0] == WARM_UP + 200:
            raise KeyError("a bug")
        return law(self, *a, **kw)

    from hil.loop import WARM_UP_ROUNDS as WARM_UP

    monkeypatch.setattr(controller_module.Controller, "law", failing_law)
    handlers = {s: signal.getsignal(s) for s in (signal.SIGTERM, signal.SIGINT, signal.SIGHUP)}  # Daemon.run sets its own
    daemon = Daemon(cfg)
    try:
        rc = daemon.run()
    finally:
        for s, h in handlers.items():
            signal.signal(s, h)
    assert rc == EXIT_LOOP_ERROR == 3
    loop = daemon.service.loop
    assert loop.loop_error.startswith("cycle 199: KeyError: 'a bug'")
    assert all(d.state.name == "DISABLED" for d in daemon.service.embedded[0].drives)
    (log,) = (tmp_path / "runs").glob("*.mcap")
    assert len(list(iter_cycles(log))) == 199


def test_hostile_payloads_leave_hil_run_running_and_answering(daemon):
    """Issue 23's payload (it used to end hil run with a traceback) and others of its kind, on
    the setpoint key and as commands: hil run answers status after each and stops with 0."""
    import zenoh

    from hil.zenoh_io import key, session_config

    proc, systemd, cfg, port, _ = daemon
    systemd.wait_for("READY=1", 30.0)
    hostile = [b'{"x0":' + b"[" * 5000 + b"]" * 5000 + b"}", b"\xff" * 70_000, b'{"K": 1' + b"0" * 5000 + b"}",
               b'{"x0": ["' + b"a" * 60_000 + b'"]}', b'{"x0": [NaN, Infinity]}', b"[" * 300 + b"]" * 300]
    session = zenoh.open(session_config(connect=(f"tcp/127.0.0.1:{port}",)))
    try:
        with HilClient("demo-arm", (f"tcp/127.0.0.1:{port}",)) as client:
            assert client.wait_for_robot(WAIT_S)
            for i, raw in enumerate(hostile, 1):
                session.put(key("demo-arm", "setpoint"), raw)
                reply = client._query("cmd", raw, WAIT_S)
                assert reply["ok"] is False and reply["error"], reply
                # each setpoint's verdict before the next is sent: two in one cycle may be more
                # bytes than a cycle takes ([zenoh] max_payload_bytes), the second superseded
                deadline = time.monotonic() + WAIT_S
                status = client.status(timeout_s=WAIT_S)
                while status["setpoints_rejected"] + status["setpoints_superseded"] < i and time.monotonic() < deadline:
                    status = client.status(timeout_s=WAIT_S)
    finally:
        session.close()
    assert status["setpoints_rejected"] == len(hostile) and status["setpoints_accepted"] == 0, status
    assert status["commands_refused"] == len(hostile)
    assert set(status["latched_faults"]) <= {"schedule_slip"}  # (a stall of this machine: see test_flood.py)
    assert proc.poll() is None
    proc.send_signal(signal.SIGTERM)
    rc = proc.wait(timeout=WAIT_S)
    assert rc == 0, proc.stderr.read()
