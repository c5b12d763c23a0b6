"""No motion without an operator (issue 20): `hil run` of a config without enable_on_start comes
up with the drives disabled and reports enabled: false until `enable`; the enable is bumpless
(X0 at the measured end-point, the gains ramping from zero), so the arm does not move to the
config's X0."""
import os
import subprocess
import sys
import time

import numpy as np

from hil.client import HilClient
from hil.config import embedded_default_text, parse_config
from hil.zenoh_io import free_tcp_port
from test_daemon import WAIT_S, FakeSystemd


def test_a_daemon_without_enable_on_start_waits_for_the_operator_and_enables_bumpless(tmp_path):
    port = free_tcp_port()
    text = embedded_default_text()
    for old, new in (("enable_on_start = true", "enable_on_start = false"), ("7447", str(port)),
                     ('dir = "runs"', f'dir = "{tmp_path / "runs"}"'),
                     ('channel = "hil-demo"', f'channel = "enable-{port}"'),
                     # gravity along -z of a planar arm: with its drives off it rests where it is
                     ("gravity_m_s2 = [0.0, -9.81, 0.0]", "gravity_m_s2 = [0.0, 0.0, -9.81]")):
        assert old in text, old
        text = text.replace(old, new)
    cfg_path = tmp_path / "arm.toml"
    cfg_path.write_text(text)
    cfg = parse_config(text)
    systemd = FakeSystemd(tmp_path / "notify.sock")
    env = dict(os.environ, NOTIFY_SOCKET=str(tmp_path / "notify.sock"))
    proc = subprocess.Popen([sys.executable, "-m", "hil.cli", "run", "--config", str(cfg_path)],
                            env=env, stderr=subprocess.PIPE, text=True)
    try:
        systemd.wait_for("READY=1", 30.0)
        with HilClient(cfg.robot.name, (f"tcp/127.0.0.1:{port}",)) as client:
            first = client.command("status", timeout_s=WAIT_S)
            assert first["enabled"] is False and first["drives"] == ["disabled", "disabled"], first
            deadline = time.monotonic() + WAIT_S  # (a bound on a failure only)
            later = client.command("status", timeout_s=WAIT_S)
            while later["cycles"] < first["cycles"] + 200 and time.monotonic() < deadline:
                later = client.command("status", timeout_s=WAIT_S)
            assert later["cycles"] >= first["cycles"] + 200, later
            assert later["enabled"] is False and later["drives"] == ["disabled", "disabled"], later
            assert later["x"] == first["x"]  # nothing moved it
            x_before = np.array(later["x"])
            assert np.linalg.norm(x_before - np.array(cfg.controller.x0_m)) > 0.01  # (X0 is elsewhere)

            reply = client.command("enable", timeout_s=WAIT_S)
            assert reply["ok"], reply
            st = client.command("status", timeout_s=WAIT_S)
            while st["drives"] != ["enabled", "enabled"] and time.monotonic() < deadline:
                st = client.command("status", timeout_s=WAIT_S)
            assert st["enabled"] is True and st["drives"] == ["enabled", "enabled"], st
            # Bumpless: the setpoint's X0 is the measured X, not the config's X0
            np.testing.assert_allclose(st["setpoint"]["x0"], x_before, atol=1e-9)
            np.testing.assert_allclose(st["x"], x_before, atol=1e-4)
            assert np.all(np.diag(st["setpoint"]["K"]) <= np.diag(cfg.controller.stiffness_n_m))
    finally:
        proc.terminate()
        rc = proc.wait(timeout=30)
    assert rc == 0, proc.stderr.read()
