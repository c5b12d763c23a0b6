"""``hil sim --protocol cia402|moteus --config FILE``: CiA 402 drives, moteus servos and the [ft] RFT
served (sim_target/drive_server.py ServedTwins, TwinFaults), the command line's parsing and
refusals, and the controller brought up against it in-process on python-can's virtual bus."""
import argparse
import dataclasses
import threading
import uuid

import pytest

from drivers import cia402 as c4
from hil.config import load_config
from hil.errors import ConfigError
from hil.zenoh_io import free_tcp_port
from sim_target.cli import register, run_sim
from sim_target.drive_server import TwinFaults, receive_ids
from sim_target.faults import parse_drive_faults, parse_fault_option

from drive_rig import ROOT

VCAN_CONFIGS = ROOT / "tests" / "vcan" / "configs"


def parse(argv):
    p = argparse.ArgumentParser()
    register(p.add_subparsers(dest="command"))
    return p.parse_args(["sim", *argv])


def config(tmp_path, key: str, ft: bool = True):
    """tests/vcan/configs/KEY-vcan.toml on a virtual bus of the test's own, at normal priority."""
    channel = f"p2-{uuid.uuid4().hex[:8]}"
    text = (VCAN_CONFIGS / f"{key}-vcan.toml").read_text()
    for old, new in (('interface = "socketcan"', 'interface = "virtual"'), ('"vcan0"', f'"{channel}"'),
                     ('listen = ["tcp/127.0.0.1:7447"]', f'listen = ["tcp/127.0.0.1:{free_tcp_port()}"]'),
                     ("sched_fifo_priority = 40", "sched_fifo_priority = 0"),
                     ('cpu_affinity = "auto"', 'cpu_affinity = "off"'), ('dir = "runs"', f'dir = "{tmp_path}"')):
        assert old in text, old
        text = text.replace(old, new)
    if not ft:
        text = text[:text.index("\n[ft]")] + "\n"
    path = tmp_path / f"{key}.toml"
    path.write_text(text)
    return path


def faults(*options):
    return parse_drive_faults([parse_fault_option(t) for t in options], "--fault")


@pytest.mark.parametrize("protocol", ["cia402", "moteus"])
def test_cia402_and_moteus_are_protocols_of_hil_sim(protocol):
    args = parse(["--protocol", protocol, "--config", "x.toml", "--fault", "kind=fault_code,joints=ft,start_cycle=1,"
                  "code=0x20"])
    assert (args.protocol, args.config, args.fault) == (protocol, "x.toml", ["kind=fault_code,joints=ft,start_cycle=1,"
                                                                             "code=0x20"])


def test_lockstep_is_refused_for_the_served_drives(tmp_path):
    args = parse(["--protocol", "cia402", "--config", str(config(tmp_path, "cia402")), "--mode", "lockstep"])
    with pytest.raises(ValueError, match="--mode lockstep is not served: the drives' time is the wall clock"):
        run_sim(args, threading.Event())


def test_the_config_must_be_of_the_protocol(tmp_path):
    args = parse(["--protocol", "moteus", "--config", str(config(tmp_path, "cia402"))])
    with pytest.raises(ValueError, match=r"the joints \['elbow \(cia402\)', 'shoulder \(cia402\)'\] .* another"):
        run_sim(args, threading.Event())


@pytest.mark.parametrize("key, option, message", [
    ("cia402", "kind=silent,joints=elbow,start_cycle=5", "injects kind 'fault_code' only"),
    ("cia402", "kind=fault_code,joints=elbow,start_cycle=5,code=0x12", "must be an EMCY error code, 0x1000..0xFFFF"),
    ("moteus", "kind=fault_code,joints=elbow,start_cycle=5,code=300", "must be a moteus fault code, 1..255"),
    ("cia402", "kind=fault_code,joints=ft,start_cycle=5,code=0x40", "must be its overload bits, 0x01..0x3F"),
    ("cia402", "kind=fault_code,joints=wrist,start_cycle=5,code=0x2310", "'wrist' is not a"),
])
def test_bad_faults_of_the_served_drives_are_refused_naming_what_is_allowed(tmp_path, key, option, message):
    args = parse(["--protocol", key, "--config", str(config(tmp_path, key)), "--fault", option])
    with pytest.raises(ConfigError, match=message):
        run_sim(args, threading.Event())


def test_the_sensor_is_no_fault_target_without_an_ft_section(tmp_path):
    cfg = load_config(config(tmp_path, "cia402", ft=False))
    with pytest.raises(ConfigError, match=r"'ft' is not a \[\[joint\]\] of the config; allowed are \['elbow', "
                                          r"'shoulder'\]"):
        TwinFaults(faults("kind=fault_code,joints=ft,start_cycle=5,code=0x20"), cfg.joints, has_ft=False)


def test_the_device_side_filters(tmp_path):
    cia = load_config(config(tmp_path, "cia402"))
    ch = cia.joints[0].channel
    assert receive_ids(cia.joints, ch) == (c4.NMT_ID, c4.SYNC_ID, 0x201, 0x202, 0x601, 0x602)
    assert receive_ids(cia.joints, ch, cia.ft) == (c4.NMT_ID, 0x64, c4.SYNC_ID, 0x201, 0x202, 0x601, 0x602)
    mo = load_config(config(tmp_path, "moteus"))
    assert receive_ids(mo.joints, mo.joints[0].channel, mo.ft) == ()  # (29-bit commands: no 11-bit filter)


def test_a_joints_cycles_are_its_commands_in_operation_and_the_sensor_counts_the_first_joints(tmp_path):
    cfg = load_config(config(tmp_path, "cia402"))
    in_operation = {0: False, 1: False}
    f = TwinFaults(faults("kind=fault_code,joints=elbow,start_cycle=3,code=0x2310",
                          "kind=fault_code,joints=ft,start_cycle=2,cycles=2,code=0x20"), cfg.joints, has_ft=True,
                   counting=lambda k: in_operation[k])
    ch = cfg.joints[0].channel
    for _ in range(10):  # the bring-up's keep-alives: not counted
        f.command(ch, 0x201, bytes(4))
        f.command(ch, 0x202, bytes(4))
    assert f.codes(0.0) == [] and f.cycles == [0, 0, 0]
    in_operation.update({0: True, 1: True})
    seen = []
    for _ in range(5):
        f.command(ch, 0x201, bytes(4))
        f.command(ch, 0x202, bytes(4))
        seen.append(f.codes(0.0))
    # the sensor (index 2) in the arm's cycles [2, 4), cleared at 4; the elbow's EMCY at its 3rd
    assert seen == [[], [(2, 0x20)], [(1, 0x2310)], [(2, 0)], []]
    assert f.counts == {"fault_code": 2}


def test_controller_brings_up_cia402_drives_over_sdo_and_takes_the_emcy_and_the_rft_overload(tmp_path):
    from hil.service import Service
    from logs.reader import iter_cycles, iter_frames

    path = config(tmp_path, "cia402")
    args = parse(["--protocol", "cia402", "--config", str(path), "--fault",
                  "kind=fault_code,joints=ft,start_cycle=40,cycles=5,code=0x20", "--fault",
                  "kind=fault_code,joints=elbow,start_cycle=60,code=0x2310"])
    stop, ready = threading.Event(), threading.Event()
    out = {}
    th = threading.Thread(target=lambda: out.setdefault("rc", run_sim(args, stop, ready)), daemon=True)
    th.start()
    assert ready.wait(30)
    cfg = load_config(path)
    cfg = dataclasses.replace(cfg, loop=dataclasses.replace(cfg.loop, enable_on_start=True))
    try:
        with Service(cfg, tmp_path / "run.mcap") as service:
            loop = service.loop
            loop.startup()  # SDO configuration and read-back, NMT start, the state machine: all over the bus

            def hook(lp):
                if lp.cycles == 30:  # (the enable is not waited for in start-up: the cycles hold the arm)
                    out["states"] = [j["state"] for j in lp.joint_details()]
                return lp.cycles >= 100
            try:
                summary = loop.run(None, hook=hook, hook_every=1)
            finally:
                loop.shutdown()
            latched = set(f.name.lower() for f in loop.safety.latched)
            details = loop.joint_details()
    finally:
        stop.set()
        th.join(10)
    assert summary.loop_error is None and out["rc"] == 0
    assert out["states"] == ["enabled", "enabled"]
    assert {"ft_overload", "drive_fault"} <= latched, latched
    assert details[1]["fault"] == "over_current" and details[1]["vendor_fault"] == 0x2310, details
    recs = list(iter_cycles(tmp_path / "run.mcap"))
    k = next(i for i, r in enumerate(recs) if r["stop_category"] != -1)
    # the overload, not before its window opens (cycle 40; the stream's samples come when they
    # come): hold ([safety.reactions] ft_overload = 2)
    assert k >= 40 and recs[k]["stop_category"] == 2, (k, recs[k]["stop_category"])
    emcy = [c4.unpack_emcy(bytes(f["data"])).code for _t, f in iter_frames(tmp_path / "run.mcap")
            if f["dir"] == "rx" and f["id"] == c4.EMCY_BASE + 2]
    assert 0x2310 in emcy, emcy
