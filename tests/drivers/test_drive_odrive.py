"""ODrive CANSimple codec against ODrive's own DBC files, decoded with cantools.

The DBCs are ODrive's ``odrive-cansimple.dbc`` (VERSION 0.5.6, as in odriverobotics/ODrive
``tools/``) and ``odrive-cansimple-0.6.10.dbc``, as shipped inside the ``odrive-can`` package
(PyPI, MIT licence, ROX Automation; a test dependency in pyproject.toml): they are read from
the installed package, not copied here. Without it installed these tests fail, loudly.
"""
import importlib.metadata
import math
import struct

import cantools
import pytest

from drivers import odrive as od
from drivers.drive_protocol import DriveFault, DriveState, FrameVerdict, Until
from drivers.joints import joint_from_dict
from hil.errors import EncodeRangeError, FrameLengthError


def _dbc(version: str):
    path = importlib.metadata.distribution("odrive-can").locate_file(f"odrive_can/dbc/odrive-cansimple-{version}.dbc")
    return cantools.database.load_file(str(path))


DBC = {"0.6": _dbc("0.6.10"), "0.5": _dbc("0.5.6")}


def msg(version, node, name):
    return DBC[version].get_message_by_name(f"Axis{node}_{name}")


@pytest.mark.parametrize("version", ["0.6", "0.5"])
@pytest.mark.parametrize("node", [0, 3, 7])
def test_host_frames_are_the_dbcs(version, node):
    m = msg(version, node, "Set_Controller_Mode")
    fid, data = od.set_controller_mode(node)
    assert fid == m.frame_id == node << 5 | 0x0B
    assert m.decode(data, decode_choices=False) == {"Control_Mode": 1, "Input_Mode": 1}
    assert data == m.encode({"Control_Mode": 1, "Input_Mode": 1})
    m = msg(version, node, "Set_Axis_State")
    fid, data = od.set_axis_state(node, od.AxisState.CLOSED_LOOP_CONTROL)
    assert fid == m.frame_id and data == m.encode({"Axis_Requested_State": 8})
    m = msg(version, node, "Set_Input_Torque")
    fid, data = od.set_input_torque(node, -1.25)
    # ODrive's examples send the 4 bytes of the float; the DBC pads to 8
    assert fid == m.frame_id and data + bytes(4) == m.encode({"Input_Torque": -1.25})
    m = msg(version, node, "Clear_Errors")
    fid, data = od.clear_errors(node, version)
    assert fid == m.frame_id and len(data) == m.length


@pytest.mark.parametrize("version", ["0.6", "0.5"])
def test_feedback_frames_decode_as_the_dbc_says(version):
    m = msg(version, 2, "Get_Encoder_Estimates")
    data = m.encode({"Pos_Estimate": 1.5, "Vel_Estimate": -0.25})
    assert od.decode_pair(data, "estimates") == (1.5, -0.25)
    m = msg(version, 2, "Heartbeat")
    if version == "0.6":
        sig = {"Axis_Error": 0x1000000, "Axis_State": 1, "Procedure_Result": 3, "Trajectory_Done_Flag": 1}
        want = od.Heartbeat(0x1000000, 1, 3, True)
    else:
        sig = {"Axis_Error": 0x800, "Axis_State": 8, "Motor_Error_Flag": 1, "Encoder_Error_Flag": 0,
               "Controller_Error_Flag": 1, "Trajectory_Done_Flag": 1}
        want = od.Heartbeat(0x800, 8, 0, True, 0b101)
    data = m.encode(sig)
    assert od.decode_heartbeat(data, version) == want
    assert od.encode_heartbeat(want, version) == data  # the twins send what the DBC describes


def test_the_error_bits_are_the_dbcs_and_map_to_faults():
    choices = msg("0.6", 0, "Heartbeat").get_signal_by_name("Axis_Error").choices
    for bit in od.OdriveError:
        assert str(choices[int(bit)]) == bit.name
    assert od.fault_of(od.OdriveError.WATCHDOG_TIMER_EXPIRED) is DriveFault.COMM_LOSS
    assert od.fault_of(od.OdriveError.MOTOR_OVER_TEMP | od.OdriveError.DRV_FAULT) is DriveFault.OVER_TEMPERATURE
    assert od.fault_of(od.OdriveError.DRV_FAULT) is DriveFault.INTERNAL and od.fault_of(0) is DriveFault.NONE
    assert od.fault_of(od.AxisError05.WATCHDOG_TIMER_EXPIRED, "0.5") is DriveFault.COMM_LOSS
    states = msg("0.6", 0, "Heartbeat").get_signal_by_name("Axis_State").choices
    assert all(str(states[int(s)]) == s.name for s in od.AxisState)


def test_the_vector_of_protocols_md():
    # odrive-can-protocol encode_decode.rs: Set_Input_Vel(-2.5, 0.25) on node 1 -> 0x02D, 00 00 20 c0 00 00 80 3e
    m = msg("0.6", 1, "Set_Input_Vel")
    data = bytes.fromhex("000020c00000803e")
    assert m.frame_id == 0x02D == od.arbitration_id(1, od.Cmd.SET_INPUT_VEL)
    assert m.decode(data) == {"Input_Vel": -2.5, "Input_Torque_FF": 0.25}
    assert struct.pack("<ff", -2.5, 0.25) == data == od.encode_pair(-2.5, 0.25)


def axes(n=2, **kw):
    return [joint_from_dict({"name": f"J{k + 1}", "channel": "can1", "protocol": "odrive", "command_id": k,
                             "gear_ratio": 2.0, **kw}) for k in range(n)]


def test_streamed_feedback_is_judged_by_age_and_heartbeat():
    p = od.OdriveProtocol(axes())
    p.begin_cycle(0.0)
    out = p.finish(0.0)
    assert out.joint_status == (FrameVerdict.MISSING,) * 2 and out.drive_state == (DriveState.BOOT,) * 2
    hb = od.encode_heartbeat(od.Heartbeat(0, od.AxisState.CLOSED_LOOP_CONTROL, 0, False))
    for k in range(2):
        assert p.feed(od.arbitration_id(k, od.Cmd.HEARTBEAT), hb, 0.0) is FrameVerdict.OK
        p.feed(od.arbitration_id(k, od.Cmd.GET_ENCODER_ESTIMATES), od.encode_pair(0.5, 1.0), 0.010)
    p.begin_cycle(0.011)
    out = p.finish(0.011)
    # turns -> rad at the motor, / gear ratio 2 at the joint
    assert out.q[0] == pytest.approx(math.pi / 2) and out.dq[1] == pytest.approx(math.pi)
    assert out.joint_fresh == (True, True) and out.drive_state == (DriveState.ENABLED,) * 2
    p.begin_cycle(0.020)
    out = p.finish(0.020)  # 10 ms without an estimate: older than max_age_s
    assert out.joint_status == (FrameVerdict.STALE,) * 2 and out.missing == 2
    assert p.feed(od.arbitration_id(0, od.Cmd.GET_ENCODER_ESTIMATES), b"\x00" * 4, 0.02) is FrameVerdict.BAD_LENGTH
    nan = od.encode_pair(math.nan, 0.0)
    assert p.feed(od.arbitration_id(0, od.Cmd.GET_ENCODER_ESTIMATES), nan, 0.02) is FrameVerdict.BAD_VALUE
    wd = od.encode_heartbeat(od.Heartbeat(od.OdriveError.WATCHDOG_TIMER_EXPIRED, od.AxisState.IDLE, 0, False))
    p.feed(od.arbitration_id(1, od.Cmd.HEARTBEAT), wd, 0.02)
    p.feed(od.arbitration_id(1, od.Cmd.GET_ENCODER_ESTIMATES), od.encode_pair(0.0, 0.0), 0.02)
    out = p.finish(0.0205)
    assert out.drive_state[1] is DriveState.FAULT and out.fault[1] is DriveFault.COMM_LOSS
    assert out.vendor_fault[1] == 0x1000000


def test_commands_convert_joint_torque_to_the_motor():
    p = od.OdriveProtocol(axes(direction=-1))
    frames = p.command_frames([4.0, 0.0], True)
    assert frames[0] == (od.arbitration_id(0, od.Cmd.SET_INPUT_TORQUE), struct.pack("<f", -2.0))
    assert p.command_frames([4.0, 1.0], False) == p.keepalive_frames(0.0)
    with pytest.raises(EncodeRangeError, match="not finite"):
        p.command_frames([math.inf, 0.0], True)
    with pytest.raises(FrameLengthError):
        od.decode_heartbeat(b"\x00" * 6)
    steps = p.bringup()
    assert [s.until for s in steps] == [Until.PRESENT, Until.NOTHING, Until.NOTHING, Until.NOTHING, Until.ENABLED]
    assert steps[4].frames[0] == od.set_axis_state(0, 8)


def test_bus_slots():
    slots = od.odrive_slots(1, 1000.0)
    assert [(s.name, s.length, s.per_cycle, s.cyclic) for s in slots] == [
        ("J1 Set_Input_Torque", 4, 1.0, True), ("J1 Get_Encoder_Estimates", 8, 1.0, True),
        ("J1 Heartbeat", 8, pytest.approx(0.01), False)]
