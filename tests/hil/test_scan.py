"""``hil scan`` and ``hil drive`` against the simulated drives (DriveServer, on its lockstep
clock) on the project's in-process bus: what answers is found, nothing moves, and each action
does what the drive does.

The tool's answer windows (``--listen``, 50 ms a probe) are wall-clock waits for hardware that
answers in microseconds. Served in a realtime thread, the drives did not answer within them on a
loaded machine (the twins' physics catching up with the wall clock took the thread longer than
the clock moved: at load ~25 on 2 cores the server made 3 turns in 30 s). So the tests' link
(:class:`LockstepLink`) serves the drives itself, in the tool's own thread: each window is that
many periods of the drives' lockstep clock, a server turn each (every frame sent before the window
is answered in its first turn), and ends early on the tool's own ``done(frames)``; hil drive's
sequences time out on the same clock (``_Link.now``). What the tools decide from what they heard
is the product's; when they heard it is not this machine's."""
import json
import math
import time
import uuid

import pytest
from drive_rig import drive_config_text

from drivers import mit
from hil.cli.drives import _Link, _zero_command, scan
from hil.cli.main import main
from hil.config import parse_config
from sim_target.cli import drive_server
from sim_target.drive_server import open_device_buses


class LockstepLink(_Link):
    """``_Link`` whose windows are the served drives' lockstep time: a window of ``seconds`` is
    ``ceil(seconds / period)`` periods, the server taking a turn each (answering what was sent,
    streaming what falls due) and the clock advancing one period after it; sooner once
    ``done(frames)`` holds, as the tool's own window ends."""

    def __init__(self, interface: str, channel: str, server):
        super().__init__(interface, channel)
        self.server = server
        self._epoch = time.time() - server.twins.t

    def now(self) -> float:
        """The drives' clock (as wall-clock seconds): what hil drive's sequences time out on."""
        return self._epoch + self.server.twins.t

    def collect(self, seconds: float, done=None) -> list:
        server, got = self.server, []
        for _ in range(max(1, math.ceil(seconds / server.twins.period_s - 1e-9))):
            server.turn()
            while (msg := self.bus.recv(timeout=0.0)) is not None:
                if not msg.is_error_frame:
                    msg.timestamp = self.now()  # received in the drives' time, as now() reads it
                    got.append(msg)
            if done is not None and done(got):
                break
            server.twins.advance(1)
        self.heard += got
        return got


class Served:
    """A [[joint]] config's drives, served on their lockstep clock by whoever talks to them (a
    :class:`LockstepLink`); its config file for hil drive."""

    def __init__(self, tmp_path, protocol, variant, **kw):
        self.channel = f"s-{uuid.uuid4().hex[:8]}"
        text = drive_config_text(protocol, variant, self.channel, "inproc", **kw)
        self.path = tmp_path / "arm.toml"
        self.path.write_text(text)
        self.cfg = parse_config(text)
        self.dev = open_device_buses(self.cfg.joints, "inproc")
        self.server = drive_server(self.cfg, self.dev, say=lambda _t: None, clock="lockstep")

    def link(self) -> LockstepLink:
        return LockstepLink("inproc", self.channel, self.server)

    def states(self):
        return [j["state"] for j in self.server.twins.joint_report()]

    def close(self):
        for b in self.dev.values():
            b.shutdown()


@pytest.fixture
def served(tmp_path, monkeypatch):
    """Drives on their lockstep clock; ``hil scan`` and ``hil drive`` (through main) talk to them
    over a :class:`LockstepLink`, which serves them."""
    from hil.cli import drives

    made = []
    by_channel = {}

    def link(interface, channel):
        server = by_channel.get(channel)
        return _Link(interface, channel) if server is None else LockstepLink(interface, channel, server)

    monkeypatch.setattr(drives, "_Link", link)

    def make(*a, **kw):
        s = Served(tmp_path, *a, **kw)
        made.append(s)
        by_channel.update(dict.fromkeys(s.dev, s.server))
        return s

    yield make
    for s in made:
        s.close()


def run_scan(served_drives, protocol=None, before=None, **kw):
    link = served_drives.link()
    try:
        if before is not None:
            before()  # (with the link open: what it sends now is heard in the listen window)
        return scan(link, protocol, list(range(1, 9)), listen_s=0.25, **kw)
    finally:
        link.close()


def test_the_zero_torque_probe_is_the_controllers_zero_command_for_any_ranges():
    for model in ("AK80-9", "AK10-9-V1.1", "DM4310", "DM8009"):
        from drivers.motor_models import motor_model

        r = motor_model(model).ranges
        assert _zero_command() == mit.pack_command(r, 0.0, 0.0, 0.0, 0.0, 0.0) == bytes.fromhex("7fff7ff0000007ff")


def test_scan_finds_ak_motors_with_the_zero_torque_probe_and_moves_nothing(served):
    s = served("mit", "ak")
    q0 = s.server.twins.plant.q.copy()
    out = run_scan(s)
    found = [(d["protocol"], d["variant"], d["id"], d["reply_id"], d["reply_bytes"], d["error"]) for d in out["devices"]]
    assert found == [("mit", "ak", 1, 0, 8, 0), ("mit", "ak", 2, 0, 8, 0)]
    assert out["devices"][0]["temperature_c"] == 30
    assert any("zero-torque MIT command" in x for x in out["sent"])
    assert s.states() == ["disabled", "disabled"]
    assert (s.server.twins.plant.q == q0).all()  # braked, never enabled: not a bit moved


def test_scan_reads_damiao_registers_and_sends_them_no_command(served):
    s = served("mit", "damiao")
    out = run_scan(s, "mit")
    found = [(d["variant"], d["id"], d["reply_id"], d["registers"]["CTRL_MODE"], d["registers"]["TMAX"])
             for d in out["devices"]]
    assert found == [("damiao", 1, 0x11, 1, 54.0), ("damiao", 2, 0x12, 1, 28.0)]
    # only the register reads reached the motors: the zero-torque probe went to ids 3-8, unanswered
    # (the twin answers CTRL_MODE, PMAX, VMAX, TMAX; not MST_ID, which the reply id shows anyway)
    assert s.server.frames_out == 2 * 4 and s.states() == ["disabled", "disabled"]


def test_scan_finds_odrives_by_heartbeat_and_sends_no_mit_frame_on_their_bus(served):
    s = served("odrive", "0.6")
    out = run_scan(s)
    found = [(d["protocol"], d["id"], d["state"], d["axis_error"]) for d in out["devices"]]
    assert found == [("odrive", 0, "IDLE", 0), ("odrive", 1, "IDLE", 0)]
    assert out["sent"] == ["Get_Version (0x00, RTR) to ODrive nodes [0, 1]"]
    assert any("MIT frames would be ODrive commands" in n for n in out["notes"])
    assert s.server.frames_in == 0 and s.states() == ["idle", "idle"]  # (the RTR is not served by the twin)


def test_scan_never_probes_a_bus_with_another_hosts_traffic(served):
    from drivers.bus import BusSpec, open_bus
    from drivers.frame import Frame

    s = served("mit", "ak")
    other = open_bus(BusSpec("inproc", s.channel))
    try:  # another host on the bus: a frame of its traffic while scan listens
        out = run_scan(s, "mit", before=lambda: other.send(Frame(0x123, b"\x01\x02")))
    finally:
        other.shutdown()
    assert out["devices"] == [] and any("no zero-torque MIT command was sent" in n for n in out["notes"])
    assert s.states() == ["disabled", "disabled"]


def test_scan_cli_json_and_exit_status(served, capsys):
    s = served("mit", "katz")
    rc = main(["scan", "--channel", s.channel, "--interface", "inproc", "--ids", "1-3", "--listen", "0.2", "--json"])
    out = json.loads(capsys.readouterr().out)
    assert rc == 0 and [d["id"] for d in out["devices"]] == [1, 2]
    assert out["devices"][0]["variant"] == "katz or ak" and out["devices"][0]["reply_bytes"] == 6
    rc = main(["scan", "--channel", s.channel, "--interface", "inproc", "--ids", "5", "--listen", "0.2"])
    assert rc == 1 and "0 device(s)" in capsys.readouterr().out
    with pytest.raises(SystemExit):
        main(["scan", "--channel", "x", "--ids", "0-3"])
    assert "MIT motor ids are 1..0x7FE" in capsys.readouterr().err


def test_drive_status_enable_disable_on_mit(served, capsys):
    s = served("mit", "ak", timeout_s=0.0)
    argv = ["--config", str(s.path), "--json"]
    assert main(["drive", "elbow", "status", *argv]) == 0
    st = json.loads(capsys.readouterr().out)
    assert st["answered"] and st["q_deg"] == pytest.approx(80.0, abs=0.05) and st["state"] == "disabled"
    assert st["zero_offset_rad_for_this_pose"] == pytest.approx(st["device_position_rad"])
    assert main(["drive", "elbow", "enable", *argv]) == 0
    assert json.loads(capsys.readouterr().out)["state"] == "enabled" and s.states() == ["disabled", "enabled"]
    assert main(["drive", "elbow", "disable", *argv]) == 0
    assert json.loads(capsys.readouterr().out)["state"] == "disabled" and s.states() == ["disabled", "disabled"]
    assert main(["drive", "elbow", "status", "--config", str(s.path), "--at-deg", "90"]) == 0
    text = capsys.readouterr().out
    assert "zero_offset_rad = " in text and "makes this pose 90 deg" in text


def test_drive_zero_on_damiao_makes_the_pose_zero_and_is_refused_on_odrive(served, capsys):
    s = served("mit", "damiao")
    argv = ["--config", str(s.path), "--json"]
    assert main(["drive", "shoulder", "zero", *argv]) == 0
    assert "zero_offset_rad = 0" in json.loads(capsys.readouterr().out)["text"]
    assert main(["drive", "shoulder", "status", *argv]) == 0
    st = json.loads(capsys.readouterr().out)
    assert st["registers"]["PMAX"] == 12.5 and abs(st["device_position_rad"]) < 1e-3
    assert main(["drive", "wrist", "status", *argv]) == 2
    assert "joint 'wrist' is not in the config; its joints are ['shoulder', 'elbow']" in capsys.readouterr().err

    o = served("odrive", "0.6", timeout_s=0.0)
    assert main(["drive", "elbow", "zero", "--config", str(o.path)]) == 2
    assert "an ODrive keeps its calibration" in capsys.readouterr().err


def test_drive_status_and_enable_on_odrive(served, capsys):
    s = served("odrive", "0.6", timeout_s=0.0)
    argv = ["--config", str(s.path), "--json"]
    assert main(["drive", "shoulder", "status", *argv]) == 0
    st = json.loads(capsys.readouterr().out)
    assert st["answered"] and st["state"] == "disabled" and st["q_deg"] == pytest.approx(10.0, abs=1e-3)
    assert st["device_position_rad"] == pytest.approx(9 * st["q_rad"])  # 9:1, reported at the motor
    assert main(["drive", "shoulder", "enable", *argv]) == 0
    assert json.loads(capsys.readouterr().out)["state"] == "enabled"
    assert s.states() == ["closed_loop_control", "idle"]
    assert main(["drive", "shoulder", "disable", *argv]) == 0
    assert s.states() == ["idle", "idle"]
