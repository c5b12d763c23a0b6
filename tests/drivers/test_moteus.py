"""The moteus CAN FD codec bit for bit against the ``moteus`` package (1.1.1, a test dependency),
its bus budget, and the simulated servos (mode-11 timeout latch, stop to clear, faults).

The package is used as the reference: ``Controller.make_position`` / ``make_stop`` /
``make_query`` with the resolutions the codec chose build the same bytes, its
``Transport._command_to_frame`` the same arbitration ID, and ``parse_registers`` /
``parse_message`` read the replies (the twin's and the worked example of moteus'
``docs/protocol/can.md``) to the same values.
"""
import math

import moteus
import moteus.multiplex as mp
import pytest
from hypothesis import given, settings, strategies as st
from moteus.transport import Transport

from control.model import planar_chain
from drivers import moteus_fd as mf
from drivers.bus_load import check_bus_load, slots_load
from drivers.drive_protocol import DriveFault, DriveProtocol, DriveState, FrameVerdict, SequenceRunner, Until
from drivers.joints import joint_from_dict
from hil.errors import BusLoadError, EncodeRangeError
from sim_target.moteus_drive import MoteusServos
from sim_target.plant import Plant, WallSpec
from sim_target.twin_arm import TwinArm


def controller(servo=1, source=0):
    qr = moteus.QueryResolution()
    qr.mode = qr.position = qr.velocity = qr.torque = mp.INT16
    qr.voltage = qr.temperature = mp.IGNORE
    qr.fault = mp.INT8
    pr = moteus.PositionResolution()
    pr.feedforward_torque = mp.INT16
    pr.kp_scale = pr.kd_scale = mp.INT8
    return moteus.Controller(id=servo, query_resolution=qr, position_resolution=pr, source_can_id=source)


def arbitration_id(cmd) -> int:
    return Transport._command_to_frame(Transport.__new__(Transport), cmd).arbitration_id


@given(tau=st.floats(min_value=-1000.0, max_value=1000.0, allow_nan=False))
@settings(max_examples=200, deadline=None)
def test_the_torque_command_is_moteus_make_position(tau):
    cmd = controller().make_position(feedforward_torque=tau, kp_scale=0, kd_scale=0, query=True)
    data = mf.torque_command(tau)
    assert data == cmd.data and len(data) == mf.COMMAND_BYTES and cmd.expected_reply_size == mf.REPLY_BYTES
    writes, _, _, _ = mf.parse_subframes(data)
    ff = writes[mf.Register.COMMAND_FEEDFORWARD_TORQUE][1]
    assert -32767 <= ff <= 32767  # clamped, never the "not set" -32768, never past int16


def test_ids_stop_query_and_padding_are_moteus():
    for servo, source in ((1, 0), (7, 0), (3, 0x10)):
        c = controller(servo, source)
        cmd = c.make_position(feedforward_torque=0.0, kp_scale=0, kd_scale=0, query=True)
        assert mf.command_id(servo, source) == arbitration_id(cmd) and arbitration_id(cmd) > 0x7FF
        assert mf.reply_id(servo, source) == servo << 8 | source
    c = controller()
    assert mf.STOP == c.make_stop(query=True).data and mf.QUERY == c.make_query().data
    assert mf.pad(mf.STOP) == mf.STOP + b"\x50" * 0 and mf.pad(b"\x01" * 9) == b"\x01" * 9 + b"\x50" * 3
    assert mf.torque_command(1.234).hex() == "01000a05227b0002230000140400110f"
    with pytest.raises(EncodeRangeError, match="not finite"):
        mf.torque_command(math.inf)


def test_the_worked_reply_of_moteus_docs_parses_as_moteus_does():
    # docs/protocol/can.md: rcv 100 2404000a005000000170ff230d181400
    data = bytes.fromhex("2404000a005000000170ff230d181400")
    ref = moteus.protocol.parse_registers(data).response
    mode, p, v, t, fault = mf.unpack_reply(data)
    assert (mode, fault) == (ref[mf.Register.MODE], ref[mf.Register.FAULT]) == (10, 0)
    assert p == pytest.approx(ref[mf.Register.POSITION]) == pytest.approx(0.008)
    assert v == pytest.approx(ref[mf.Register.VELOCITY]) == pytest.approx(0.064)
    assert t == pytest.approx(ref[mf.Register.TORQUE]) == pytest.approx(-1.44)


def f32_reply(mode: float) -> bytes:
    import struct
    return bytes((0x2C, 0x04, 0x00)) + struct.pack("<4f", mode, 0.0, 0.0, 0.0) + bytes((0x21, 0x0F, 0x00))


@given(data=st.one_of(st.binary(max_size=20), st.sampled_from([f32_reply(math.nan), f32_reply(math.inf),
                                                               f32_reply(10.0)])))
@settings(max_examples=200, deadline=None)
def test_feed_never_raises(data):
    p = mf.MoteusProtocol([joint(1)])
    p.command_frames([0.0], True)
    v = p.feed(0x100, data, 0.0)
    assert isinstance(v, FrameVerdict)
    assert p.feed(0x200, data, 0.0) is None


def joint(k, **kw):
    return joint_from_dict({"name": f"J{k}", "channel": "canfd0", "protocol": "moteus", "command_id": k, **kw})


def test_bus_budget_seven_servos_at_1khz_need_two_fd_buses():
    load7 = slots_load(mf.moteus_slots(7), 7, 1000.0, 1_000_000, "moteus", data_bitrate=5_000_000)
    assert load7.fd and load7.load_percent == pytest.approx(117.9, abs=0.1)
    with pytest.raises(BusLoadError, match=r"moteus bus load 118 % of CAN FD 1/5 Mbit/s"):
        check_bus_load(load7)
    for n, pct in ((4, 67.4), (3, 50.5)):  # 4 + 3 on two buses, each under 70 %
        load = slots_load(mf.moteus_slots(n), n, 1000.0, 1_000_000, "moteus", data_bitrate=5_000_000)
        assert load.fits and load.load_percent == pytest.approx(pct, abs=0.1)
    # the package's default resolutions (f32 command and query): 32 + 22 bytes, 7 servos need 3 buses
    default = moteus.Controller(id=1).make_position(position=math.nan, velocity=0.0, feedforward_torque=0.0,
                                                   kp_scale=0.0, kd_scale=0.0, query=True)
    assert (len(default.data), default.expected_reply_size) == (32, 22)


# --- the twin -----------------------------------------------------------------------------------
class Clock:
    def __init__(self):
        self.t = 0.0

    def __call__(self):
        return self.t


def rig(timeout_s=0.1):
    clock = Clock()
    model = planar_chain([0.5, 0.4], [2.0, 1.5], gravity=(0, 0, -9.81))
    arm = TwinArm(Plant(model, [0.3, 1.2], WallSpec()), dt_s=0.0005)
    joints = [joint(k + 1, timeout_s=timeout_s) for k in range(2)]
    twin = MoteusServos(joints, arm, [0, 1], clock)
    return clock, arm, twin, mf.MoteusProtocol(joints)


def send(p, twin, frames, clock):
    for fid, data in frames:
        for rid, rdata in twin.handle(fid, data):
            p.feed(rid, rdata, clock.t)


def cycle(p, twin, clock, tau):
    p.begin_cycle(clock.t)
    out = p.finish(clock.t)
    send(p, twin, p.command_frames(tau, True), clock)
    clock.t += 0.001
    twin.tick()
    return out


def up(**kw):
    clock, arm, twin, p = rig(**kw)
    run = SequenceRunner(p.bringup(), p.waiting_for, p.keepalive_frames)
    while not run.done and clock.t < 2.0:
        send(p, twin, run.due(clock.t), clock)
        run.poll(clock.t)
        clock.t += 0.001
        twin.tick()
    assert run.failed is None and [s.until for s in p.bringup()] == [Until.ANSWERED, Until.ENABLED]
    return clock, arm, twin, p


def test_the_twin_answers_what_moteus_parses_and_torque_moves_the_joint():
    clock, arm, twin, p = up()
    (reply,) = twin.handle(mf.command_id(1), mf.torque_command(0.0))
    assert reply[0] == 0x100 and len(reply[1]) == 16
    msg = type("Msg", (), {"arbitration_id": reply[0], "data": reply[1]})()
    ref = moteus.protocol.parse_message(msg)
    mode, pos, vel, tq, fault = mf.unpack_reply(reply[1])
    assert ref.id == 1 and ref.values[mf.Register.MODE] == mode == 10
    assert ref.values[mf.Register.POSITION] == pytest.approx(pos) == pytest.approx(0.3 / (2 * math.pi), abs=1e-4)
    # the twin reads the host's command as moteus does
    cmd = moteus.protocol.parse_registers(mf.torque_command(0.75)).command
    writes, _, _, _ = mf.parse_subframes(mf.torque_command(0.75))
    assert {r: mf.scaled(r, *v) for r, v in writes.items()} == pytest.approx(cmd)
    q0 = arm.q.copy()
    for _ in range(100):
        out = cycle(p, twin, clock, [0.5, 0.0])
    assert out.all_fresh and out.drive_state == (DriveState.ENABLED,) * 2
    assert arm.q[0] > q0[0] + 2e-3 and out.q[0] == pytest.approx(arm.q[0], abs=1e-3)
    assert out.tau[0] == pytest.approx(0.5)


def test_the_timeout_latches_mode_11_until_a_stop():
    clock, arm, twin, p = up(timeout_s=0.05)
    cycle(p, twin, clock, [0.5, 0.5])
    clock.t += 0.06
    twin.tick()
    out = cycle(p, twin, clock, [0.5, 0.5])  # the replies still said 10; this command is refused
    out = cycle(p, twin, clock, [0.5, 0.5])
    assert out.drive_state == (DriveState.FAULT,) * 2 and out.fault == (DriveFault.COMM_LOSS,) * 2
    assert [s.mode for s in twin.servos] == [mf.Mode.TIMEOUT] * 2
    send(p, twin, p.stop_frames(), clock)
    assert [s.mode for s in twin.servos] == [mf.Mode.STOPPED] * 2
    out = p.finish(clock.t)
    assert out.drive_state == (DriveState.DISABLED,) * 2


def test_a_fault_code_is_the_drive_fault_and_a_stop_clears_it():
    clock, arm, twin, p = up()
    twin.inject_fault(1, 38)
    cycle(p, twin, clock, [0.0, 0.0])
    out = cycle(p, twin, clock, [0.0, 0.0])
    assert out.drive_state[1] is DriveState.FAULT and out.fault[1] is DriveFault.OVER_TEMPERATURE
    assert out.vendor_fault == (0, 38)
    send(p, twin, p.clear_fault_frames(), clock)
    out = p.finish(clock.t)
    assert out.drive_state == (DriveState.DISABLED,) * 2 and out.vendor_fault == (0, 0)


def test_replies_are_judged_one_per_command():
    clock, arm, twin, p = up()
    assert isinstance(p, DriveProtocol) and p.pattern.value == "command_reply"
    cycle(p, twin, clock, [0.0, 0.0])
    twin.silent.add(0)
    out = cycle(p, twin, clock, [0.0, 0.0])
    out = cycle(p, twin, clock, [0.0, 0.0])
    assert out.joint_status == (FrameVerdict.MISSING, FrameVerdict.OK) and out.missing == 1
    good = twin.handle(mf.command_id(2), mf.torque_command(0.0))[0][1]
    assert p.feed(0x200, good, clock.t) is FrameVerdict.UNSOLICITED  # no command since the last finish
    p.command_frames([0.0, 0.0], True)
    assert p.feed(0x200, good[:9], clock.t) is FrameVerdict.BAD_LENGTH
    assert p.feed(0x200, f32_reply(math.nan), clock.t) is FrameVerdict.BAD_VALUE
    assert p.feed(0x200, b"\x77" + good[1:], clock.t) is FrameVerdict.BAD_VALUE  # an unknown sub-frame
    assert p.feed(0x200, good, clock.t) is FrameVerdict.OK
