"""``hil sim --protocol mit|odrive --config FILE``: the command line, in a thread and as a process."""
import argparse
import json
import signal
import subprocess
import sys
import threading
import time
import uuid

import pytest
from drive_rig import ROOT, Host, drive_config_text

from drivers.drive_protocol import DriveState, SequenceRunner
from drivers.drive_set import make_protocol
from hil.config import load_config
from sim_target.cli import register, run_sim


def parse(argv):
    p = argparse.ArgumentParser()
    register(p.add_subparsers(dest="command"))
    return p.parse_args(["sim", *argv])


def write_config(tmp_path, protocol, variant, interface="virtual", **kw):
    channel = f"c-{uuid.uuid4().hex[:8]}"
    path = tmp_path / f"{protocol}.toml"
    path.write_text(drive_config_text(protocol, variant, channel, interface, **kw))
    return path, channel


def test_sim_serves_a_mit_config_to_a_controller_on_the_virtual_bus(tmp_path):
    path, channel = write_config(tmp_path, "mit", "damiao")
    args = parse(["--protocol", "mit", "--config", str(path)])
    assert args.interface is None  # the config's [bus] interface: virtual here
    stop, ready = threading.Event(), threading.Event()
    th = threading.Thread(target=run_sim, args=(args, stop, ready), daemon=True)
    th.start()
    assert ready.wait(30)
    proto = make_protocol(load_config(path).joints)
    host = Host(proto, channel, "virtual")
    try:
        run = SequenceRunner(proto.bringup(), proto.waiting_for, proto.keepalive_frames)
        t_end = time.monotonic() + 30.0  # (bounds a failure only)
        while not run.done and time.monotonic() < t_end:
            host.send(run.due(time.time()))
            time.sleep(0.002)
            host.read(time.time())
            run.poll(time.time())
    finally:
        stop.set()
        th.join(10)
        host.close()
    assert not th.is_alive()
    assert run.failed is None and proto.state == [DriveState.ENABLED] * 2
    assert proto.registers[0][21] == 12.5  # PMAX read from the simulated DM8009


def test_sim_process_streams_odrive_until_sigterm_with_a_silent_joint(tmp_path):
    path, _channel = write_config(tmp_path, "odrive", "0.6")
    proc = subprocess.Popen([sys.executable, "-m", "sim_target.cli", "--protocol", "odrive", "--config", str(path),
                             "--json", "--fault", "kind=silent,joints=elbow,start_s=0"],
                            cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        t_end = time.monotonic() + 60
        line = ""
        while time.monotonic() < t_end and "hil sim: ready" not in line:
            line = proc.stderr.readline()
            if not line and proc.poll() is not None:
                break
        assert "hil sim: ready: odrive (2 joints: shoulder 0.6 id 0x0" in line, line
        assert "1 faults scripted" in line
        time.sleep(0.3)
        proc.send_signal(signal.SIGTERM)
        out, err = proc.communicate(timeout=30)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode == 0, err
    summary = json.loads(out)
    assert [j["state"] for j in summary["joints"]] == ["idle", "idle"]
    assert summary["frames_out"] > 0 and summary["faults_injected"]["silent"] > 0
    assert summary["frames_in"] == 0 and summary["reactions"] == []
    assert "stopped after" in err


@pytest.mark.parametrize("extra,message", [
    ([], "--config FILE is required"),
    (["--config", "{mit}", "--model", "planar2"], "--model apply to --protocol hil only"),
    (["--config", "{mit}", "--mode", "lockstep"], "--mode lockstep needs a SYNC"),
    (["--config", "{mit}", "--fault", "kind=silent,joints=wrist,start_cycle=1"], "joint 'wrist' is not a"),
    (["--config", "{mit}", "--fault", "kind=explode,start_cycle=1"], "allowed kinds for [[joint]] drives"),
])
def test_bad_drive_sim_arguments_exit_2_naming_what_is_allowed(tmp_path, extra, message):
    path, _ = write_config(tmp_path, "mit", "ak")
    argv = [a.replace("{mit}", str(path)) for a in extra]
    out = subprocess.run([sys.executable, "-m", "sim_target.cli", "--protocol", "mit", *argv],
                         cwd=ROOT, capture_output=True, text=True, timeout=240)
    assert out.returncode == 2 and message in out.stderr, out.stderr


def test_protocol_must_match_the_config_and_hil_needs_its_channel_and_model(tmp_path):
    path, _ = write_config(tmp_path, "mit", "ak")
    with pytest.raises(ValueError, match=r"the joints \['elbow \(mit\)', 'shoulder \(mit\)'\] .* speak another"):
        run_sim(parse(["--protocol", "odrive", "--config", str(path)]), threading.Event())
    with pytest.raises(ValueError, match="--channel and --model required"):
        run_sim(parse([]), threading.Event())
    with pytest.raises(ValueError, match="--config and --fault are for --protocol mit"):
        run_sim(parse(["--channel", "x", "--model", "planar2", "--config", str(path)]), threading.Event())
    hil_cfg = ROOT / "hil" / "configs" / "vcan-sim.toml"
    with pytest.raises(ValueError, match="no \\[\\[joint\\]\\] tables"):
        run_sim(parse(["--protocol", "mit", "--config", str(hil_cfg)]), threading.Event())
