"""hil-arm through the drive-protocol interface: the adapter over CycleCodec, against SimTarget.

The loop's own path is the wrapped CycleCodec/ReplyCollector, frame for frame; this checks
the adapter plays bring-up, cycles and shut-down with the same frames, and that its bus-load
model is bus_load()'s.
"""
import pytest

from control.model import planar_chain
from drivers.frame import Frame
from drivers.bus_load import bus_load, slots_load
from drivers.drive_protocol import DriveProtocol, DriveState, ExchangePattern, FrameVerdict, SequenceRunner
from drivers.hil_arm_drive import HilArmDrive
from drivers.joints import joint_from_dict
from drivers.mit import MitProtocol
from drivers.odrive import OdriveProtocol
from drivers.protocol import Protocol
from sim_target.target import SimSpec, SimTarget


def rig():
    model = planar_chain([0.5, 0.4], [2.0, 1.5], gravity=(0, 0, -9.81))
    target = SimTarget(model, Protocol(2), 0.001, [0.3, 1.2], SimSpec(watchdog_s=0.020))
    return target, HilArmDrive(Protocol(2))


def exchange(target, drive, frames, t):
    for fid, data in frames:
        for r in target.handle(Frame(fid, data)):
            drive.feed(r.arbitration_id, bytes(r.data), t)


def test_every_protocol_implements_the_interface():
    mit_j = joint_from_dict({"name": "J1", "channel": "can0", "protocol": "mit", "variant": "ak",
                             "command_id": 1, "model": "AK60-6"})
    od_j = joint_from_dict({"name": "J1", "channel": "can1", "protocol": "odrive", "command_id": 1})
    for p, pattern in ((HilArmDrive(Protocol(2)), ExchangePattern.SYNC_DRIVEN),
                       (MitProtocol([mit_j]), ExchangePattern.COMMAND_REPLY),
                       (OdriveProtocol([od_j]), ExchangePattern.STREAMED)):
        assert isinstance(p, DriveProtocol) and p.pattern is pattern
        assert p.tx_ids().isdisjoint(p.rx_ids()) or p.name == "hil-arm"


def test_bringup_cycles_and_shutdown_through_the_adapter():
    target, drive = rig()
    run = SequenceRunner(drive.bringup(), drive.waiting_for, drive.keepalive_frames)
    t = 0.0
    while not run.done:
        exchange(target, drive, run.due(t), t)
        drive.finish(t)  # (heartbeats are gathered per cycle; the waits read what was fed)
        run.poll(t)
        t += 0.001
        assert t < 1.0
    assert run.failed is None and target.drives[0].state is DriveState.ENABLED
    for _ in range(20):
        exchange(target, drive, drive.begin_cycle(t), t)
        assert drive.complete
        out = drive.finish(t)
        exchange(target, drive, drive.command_frames([0.5, -0.2], True), t)
        t += 0.001
    assert out.all_fresh and out.joint_status == (FrameVerdict.OK,) * 2 and out.rejected == 0
    assert out.q[0] == pytest.approx(target.plant.q[0], abs=1e-3)
    assert drive.last.ft_fresh  # the F/T sample rides on the same bus, in the collector's replies
    run = SequenceRunner(drive.shutdown(), drive.waiting_for)
    exchange(target, drive, run.due(t), t)
    drive.finish(t)
    run.poll(t)
    assert run.done and run.failed is None and target.drives[0].state is DriveState.DISABLED


@pytest.mark.parametrize("fd", [False, True])
def test_the_adapters_bus_model_is_bus_loads(fd):
    drive = HilArmDrive(Protocol(7), fd=fd)
    a = slots_load(drive.cycle_slots(1000.0), 7, 1000.0, 1_000_000, "hil-arm", data_bitrate=5_000_000)
    b = bus_load(7, 1000.0, ft=True, bitrate=1_000_000, fd=fd, data_bitrate=5_000_000 if fd else None)
    assert a.load_percent == pytest.approx(b.load_percent) and a.frames_per_cycle == b.frames_per_cycle
    assert a.bits_per_cycle == pytest.approx(b.bits_per_cycle)
