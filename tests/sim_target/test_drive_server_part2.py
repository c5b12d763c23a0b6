"""``hil sim --protocol cia402|moteus --config FILE``: CiA 402 drives, moteus servos and the [ft] RFT
served (sim_target/drive_server.py ServedTwins, TwinFaults), the command line's parsing and
refusals, and the controller brought up against it in-process on python-can's virtual bus."""
import argparse
import threading
import uuid

import pytest

from drivers import cia402 as c4
from drivers import rft
from hil.config import load_config
from hil.errors import ConfigError
from hil.zenoh_io import free_tcp_port
from sim_target.cli import register, run_sim
from sim_target.drive_server import TwinFaults, receive_ids
from sim_target.drive_faults import parse_drive_faults, parse_fault_option

from drive_rig import ROOT

VCAN_CONFIGS = ROOT / "tests" / "vcan" / "configs"


def parse(argv):
    p = argparse.ArgumentParser()
    register(p.add_subparsers(dest="command"))
    return p.parse_args(["sim", *argv])


def config(tmp_path, key: str, ft: bool = True, relaxed: bool = False):
    """tests/vcan/configs/KEY-vcan.toml on a virtual bus of the test's own, at normal priority;
    ``relaxed``: stale joint state or F/T only after 20 cycles or 0.3 s (the sim's thread and the
    loop share this process and a loaded machine: these tests are not about their scheduling)."""
    channel = f"p2-{uuid.uuid4().hex[:8]}"
    text = (VCAN_CONFIGS / f"{key}-vcan.toml").read_text()
    for old, new in (('interface = "socketcan"', 'interface = "virtual"'), ('"vcan0"', f'"{channel}"'),
                     ('listen = ["tcp/127.0.0.1:7447"]', f'listen = ["tcp/127.0.0.1:{free_tcp_port()}"]'),
                     ("sched_fifo_priority = 40", "sched_fifo_priority = 0"),
                     ('cpu_affinity = "auto"', 'cpu_affinity = "off"'), ('dir = "runs"', f'dir = "{tmp_path}"')):
        assert old in text, old
        text = text.replace(old, new)
    if relaxed:
        for old, new in (("stale_cycles = 3 ", "stale_cycles = 20 "), ("max_age_s = 0.05", "max_age_s = 0.3")):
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


class Served:
    """``hil sim``'s DriveServer of a vcan config on virtual buses of the test's own, on the
    lockstep clock (the devices' time moves only when the test says: deterministic), and the
    host's end of the bus, played by hand."""

    def __init__(self, tmp_path, key: str, *fault_options: str):
        from drivers.bus import BusSpec, open_bus
        from sim_target.cli import drive_server
        from sim_target.drive_server import open_device_buses

        self.cfg = cfg = load_config(config(tmp_path, key))
        self.channel = cfg.joints[0].channel
        self.host = open_bus(BusSpec("virtual", self.channel, cfg.bus.fd))
        self.buses = open_device_buses(cfg.joints, "virtual", cfg.bus.bitrate, fd=cfg.bus.fd, ft=cfg.ft)
        self.said: list[str] = []
        self.server = drive_server(cfg, self.buses, faults(*fault_options), clock="lockstep", ft=cfg.ft,
                                   gravity=cfg.robot.gravity_m_s2, say=self.said.append)

    def exchange(self, frames=(), periods: int = 1) -> list[tuple[int, bytes]]:
        """The host's frames sent, the devices' time moved on ``periods`` periods, one turn:
        what the devices sent, as (id, data)."""
        import can

        for fid, data in frames:
            self.host.send(can.Message(arbitration_id=fid, data=data, is_extended_id=fid > 0x7FF,
                                       is_fd=len(data) > 8, bitrate_switch=len(data) > 8))
        self.server.twins.advance(periods)
        self.server.turn()
        out = []
        msg = self.host.recv(timeout=0)
        while msg is not None:
            out.append((msg.arbitration_id, bytes(msg.data)))
            msg = self.host.recv(timeout=0)
        return out

    def close(self):
        self.host.shutdown()
        for b in self.buses.values():
            b.shutdown()


@pytest.fixture
def served(tmp_path):
    made = []

    def make(key, *fault_options):
        s = Served(tmp_path, key, *fault_options)
        made.append(s)
        return s

    yield make
    for s in made:
        s.close()


def enable_cia402(sim) -> list[tuple[int, bytes]]:
    """NMT start, then the state machine stepped to operation enabled by RPDO1 and SYNC (the
    RPDO applies at the SYNC after it), and one more SYNC: its TPDOs."""
    sim.exchange([c4.nmt_frame(c4.NmtCommand.START, 0)])
    for cw in (0x80, 0x06, 0x07, 0x0F):
        sim.exchange([(0x201, c4.pack_rpdo1(cw, 0)), (0x202, c4.pack_rpdo1(cw, 0)), c4.sync_frame()])
    return sim.exchange([c4.sync_frame()])  # (a SYNC's TPDOs say the state before the RPDO it applies)


def test_served_cia402_drives_boot_answer_sdo_and_reach_operation_enabled_by_rpdo_and_sync(served):
    sim = served("cia402")
    boot = sim.exchange()
    assert [f for f in boot if f[1] == b"\x00"] == [(0x701, b"\x00"), (0x702, b"\x00")]  # the boot-up messages
    sdo = sim.exchange([(0x601, bytes((0x40, 0x00, 0x10, 0x00, 0, 0, 0, 0)))])  # upload 0x1000:00
    assert [(fid, data[1:4]) for fid, data in sdo if fid == 0x581] == [(0x581, bytes((0x00, 0x10, 0x00)))]
    tpdos = {fid: data for fid, data in enable_cia402(sim)}
    for fid in (0x181, 0x182):
        assert c4.state_of(c4.unpack_tpdo1(tpdos[fid])[0]) is c4.State.OPERATION_ENABLED
    assert [r["state"] for r in sim.server.twins.joint_report()] == ["operation_enabled"] * 2
    # the RPDOs stop: after timeout_s each drive sends EMCY 0x8250 and faults, told once and kept
    out = sim.exchange(periods=int(0.35 * sim.cfg.loop.rate_hz))
    emcy = {fid: c4.unpack_emcy(data).code for fid, data in out if fid in (0x081, 0x082)}
    assert emcy == {0x081: 0x8250, 0x082: 0x8250}
    assert [(r["joint"], r["reaction"], r["code"]) for r in sim.server.reactions] == [
        ("shoulder", "fault", 0x8250), ("elbow", "fault", 0x8250)]
    assert sum("FAULT, EMCY 0x8250 (RPDO timeout" in line for line in sim.said) == 2


def test_served_cia402_emcy_fault_comes_after_the_joints_commands_in_operation(served):
    sim = served("cia402", "kind=fault_code,joints=elbow,start_cycle=3,code=0x2310")
    sim.exchange()
    enable_cia402(sim)  # (the bring-up's RPDOs, before operation enabled: not counted)
    sent = [sim.exchange([(0x201, c4.pack_rpdo1(0x0F, 0)), (0x202, c4.pack_rpdo1(0x0F, 0)), c4.sync_frame()])
            for _ in range(4)]
    emcy = [[c4.unpack_emcy(d).code for fid, d in out if fid == 0x082] for out in sent]
    assert emcy == [[], [], [0x2310], []]  # at its 3rd RPDO in operation enabled, once
    elbow = sim.server.twins.joint_report()[1]
    assert (elbow["state"], elbow["code"]) == ("fault", 0x2310)
    assert sim.server.summary()["faults_injected"] == {"fault_code": 1}


def test_served_moteus_answers_fd_commands_faults_and_latches_its_timeout(served):
    from drivers import moteus_fd as mf
    from drivers.drive_set import make_protocol

    sim = served("moteus", "kind=fault_code,joints=shoulder,start_cycle=2,code=38")
    proto = make_protocol(sim.cfg.joints)
    replies = []
    for _ in range(4):  # the first finds the servo stopped (not counted); the 3rd is its 2nd in position mode
        out = sim.exchange(proto.command_frames([0.0, 0.0], True))
        replies.append({fid: mf.unpack_reply(data) for fid, data in out})
    assert sorted(replies[0]) == [0x100, 0x200]  # servo << 8 | source 0, 11-bit
    assert [r[0x100][0] for r in replies] == [mf.Mode.POSITION, mf.Mode.POSITION, mf.Mode.FAULT, mf.Mode.FAULT]
    assert replies[-1][0x100][4] == 38 and replies[-1][0x200][0] == mf.Mode.POSITION
    sim.exchange(periods=int(0.35 * sim.cfg.loop.rate_hz))  # no commands: the elbow's mode-11 latch
    assert [(r["joint"], r["reaction"]) for r in sim.server.reactions] == [("elbow", "timeout")]
    assert [(r["state"], r["code"]) for r in sim.server.twins.joint_report()] == [("fault", 38), ("timeout", 0)]


def test_served_rft_streams_beside_the_drives_and_flags_the_scripted_overload(served):
    sim = served("cia402", "kind=fault_code,joints=ft,start_s=0.2,duration_s=0.1,code=0x20")
    sim.exchange([(rft.DEFAULT_RX_ID, bytes((rft.Command.FT_CONT,)) + bytes(7))])
    flagged = []
    for _ in range(50):  # 0.5 s: the sensor's default 200 Hz until the host sets its rate
        out = sim.exchange()
        flagged += [(round(sim.server.twins.t, 3), d[5] & 0x3F) for fid, d in out if fid == rft.DEFAULT_TX_ID2]
    over = [t for t, bits in flagged if bits]
    assert over and all(bits in (0, 0x20) for _t, bits in flagged)
    assert 0.2 <= min(over) and max(over) <= 0.31, over  # the window, in the devices' time
    ft = sim.server.summary()["ft"]
    assert ft["streaming"] and ft["samples"] == len(flagged) and ft["overloaded"] == len(over)
    assert any("the F/T sensor (rft) overloaded (bits 0x20)" in line for line in sim.said)
    assert any("overload cleared" in line for line in sim.said)
