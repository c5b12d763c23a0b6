"""ODrive CANSimple (fw 0.6; 0.5 where it differs) frames: the one definition of their IDs,
layouts, enums and error bits. Pure codec, no I/O.

Facts (PROTOCOLS.md §2) from ``odriverobotics/ODrive`` ``docs/can-protocol.rst`` and
``tools/odrive-cansimple.dbc`` (0.5.6), ``odriverobotics/ros_odrive`` ``odrive_enums.h`` and
the 0.6.10 DBC; the tests hold every frame here to ODrive's DBCs decoded with cantools.

- ``arbitration_id = node_id << 5 | cmd``, 11-bit; every value little-endian, floats float32.
- Bring-up: Clear_Errors, Set_Controller_Mode(TORQUE_CONTROL=1, PASSTHROUGH=1) while IDLE,
  Set_Input_Torque(0), Set_Axis_State(CLOSED_LOOP_CONTROL=8), then wait for a Heartbeat
  whose Axis_State is 8. Each cycle: Set_Input_Torque [N m at the motor], which also feeds the
  drive's watchdog (``axis.config.enable_watchdog``; on expiry the axis goes IDLE with
  WATCHDOG_TIMER_EXPIRED until Clear_Errors).
- Feedback is streamed on the drive's own schedule, not answered: Get_Encoder_Estimates (pos
  [rev], vel [rev/s]) every ``encoder_msg_rate_ms`` (set 1 for 1 kHz), Heartbeat every
  ``heartbeat_msg_rate_ms`` (default 100), optionally Get_Torques (0.6), Get_Iq,
  Get_Temperature (0.6). The loop uses each joint's latest sample, judged by its age.
- Heartbeat: 0.6 ``Axis_Error u32 | Axis_State u8 | Procedure_Result u8 | Trajectory_Done
  bit 48``; 0.5 ``Axis_Error u32 | Axis_State u8 | motor, encoder, controller error flags at
  bits 40, 48, 56 | Trajectory_Done bit 63``. The error bits differ too (ODriveError in 0.6,
  AxisError in 0.5).
- Positions are turns and torque is motor-side (the ODrive has no gear ratio): the joint's
  :class:`~drivers.joints.JointSpec` (``reports = "motor"``) converts once, in
  :mod:`drivers.odrive` (the protocol that sends and judges these frames).
- The default bit rate is 250 kbit/s: set ``<odrv>.can.config.baud_rate = 1000000``.

No counter or CRC beyond CAN's own: frames are checked by ID, length, finite values and age.
"""
from __future__ import annotations

import enum
import math
import struct
from typing import NamedTuple

from drivers.drive_protocol import DriveFault
from hil.errors import EncodeRangeError, FrameLengthError, ProtocolError

__all__ = ["TWO_PI", "Cmd", "AxisState", "ControlMode", "InputMode", "ProcedureResult", "OdriveError",
           "AxisError05", "fault_of", "arbitration_id", "split_id", "set_controller_mode", "set_axis_state",
           "set_input_torque", "clear_errors", "estop", "Heartbeat", "decode_heartbeat", "encode_heartbeat",
           "decode_pair", "encode_pair"]

TWO_PI = 2.0 * math.pi
_F, _FF, _II, _I = struct.Struct("<f"), struct.Struct("<ff"), struct.Struct("<II"), struct.Struct("<I")


class Cmd(enum.IntEnum):
    GET_VERSION = 0x00
    HEARTBEAT = 0x01
    ESTOP = 0x02
    GET_ERROR = 0x03  # 0.6 (0.5: Get_Motor_Error)
    SET_AXIS_STATE = 0x07
    GET_ENCODER_ESTIMATES = 0x09
    SET_CONTROLLER_MODE = 0x0B
    SET_INPUT_POS = 0x0C
    SET_INPUT_VEL = 0x0D
    SET_INPUT_TORQUE = 0x0E
    SET_LIMITS = 0x0F
    GET_IQ = 0x14
    GET_TEMPERATURE = 0x15  # 0.6 (0.5: Get_Sensorless_Estimates)
    REBOOT = 0x16
    GET_BUS_VOLTAGE_CURRENT = 0x17
    CLEAR_ERRORS = 0x18
    GET_TORQUES = 0x1C  # 0.6 (0.5: Get_ADC_Voltage)


class AxisState(enum.IntEnum):
    UNDEFINED = 0
    IDLE = 1
    STARTUP_SEQUENCE = 2
    FULL_CALIBRATION_SEQUENCE = 3
    MOTOR_CALIBRATION = 4
    ENCODER_INDEX_SEARCH = 6
    ENCODER_OFFSET_CALIBRATION = 7
    CLOSED_LOOP_CONTROL = 8


class ControlMode(enum.IntEnum):
    VOLTAGE_CONTROL = 0
    TORQUE_CONTROL = 1
    VELOCITY_CONTROL = 2
    POSITION_CONTROL = 3


class InputMode(enum.IntEnum):
    INACTIVE = 0
    PASSTHROUGH = 1


class ProcedureResult(enum.IntEnum):
    SUCCESS = 0
    BUSY = 1
    CANCELLED = 2
    DISARMED = 3
    NO_RESPONSE = 4
    INVALID_STATE = 13
    NOT_CALIBRATED = 14
    NOT_CONVERGING = 15


class OdriveError(enum.IntFlag):
    """fw 0.6 ODriveError (the heartbeat's Axis_Error, Get_Error's Active_Errors)."""

    INITIALIZING = 0x1
    SYSTEM_LEVEL = 0x2
    TIMING_ERROR = 0x4
    MISSING_ESTIMATE = 0x8
    BAD_CONFIG = 0x10
    DRV_FAULT = 0x20
    MISSING_INPUT = 0x40
    DC_BUS_OVER_VOLTAGE = 0x100
    DC_BUS_UNDER_VOLTAGE = 0x200
    DC_BUS_OVER_CURRENT = 0x400
    DC_BUS_OVER_REGEN_CURRENT = 0x800
    CURRENT_LIMIT_VIOLATION = 0x1000
    MOTOR_OVER_TEMP = 0x2000
    INVERTER_OVER_TEMP = 0x4000
    VELOCITY_LIMIT_VIOLATION = 0x8000
    POSITION_LIMIT_VIOLATION = 0x10000
    WATCHDOG_TIMER_EXPIRED = 0x1000000
    ESTOP_REQUESTED = 0x2000000
    SPINOUT_DETECTED = 0x4000000
    BRAKE_RESISTOR_DISARMED = 0x8000000
    THERMISTOR_DISCONNECTED = 0x10000000
    CALIBRATION_ERROR = 0x40000000


class AxisError05(enum.IntFlag):
    """fw 0.5 AxisError (the 0.5 heartbeat's Axis_Error)."""

    INVALID_STATE = 0x1
    MOTOR_FAILED = 0x40
    SENSORLESS_ESTIMATOR_FAILED = 0x80
    ENCODER_FAILED = 0x100
    CONTROLLER_FAILED = 0x200
    WATCHDOG_TIMER_EXPIRED = 0x800
    MIN_ENDSTOP_PRESSED = 0x1000
    MAX_ENDSTOP_PRESSED = 0x2000
    ESTOP_REQUESTED = 0x4000
    HOMING_WITHOUT_ENDSTOP = 0x20000
    OVER_TEMP = 0x40000
    UNKNOWN_POSITION = 0x80000


# Error bits -> drive fault, the first that matches (the most specific first)
_FAULTS_06 = ((OdriveError.WATCHDOG_TIMER_EXPIRED, DriveFault.COMM_LOSS),
              (OdriveError.ESTOP_REQUESTED, DriveFault.ESTOP),
              (OdriveError.MOTOR_OVER_TEMP | OdriveError.INVERTER_OVER_TEMP, DriveFault.OVER_TEMPERATURE),
              (OdriveError.DC_BUS_OVER_VOLTAGE, DriveFault.OVER_VOLTAGE),
              (OdriveError.DC_BUS_UNDER_VOLTAGE, DriveFault.UNDER_VOLTAGE),
              (OdriveError.DC_BUS_OVER_CURRENT | OdriveError.DC_BUS_OVER_REGEN_CURRENT
               | OdriveError.CURRENT_LIMIT_VIOLATION, DriveFault.OVER_CURRENT),
              (OdriveError.VELOCITY_LIMIT_VIOLATION, DriveFault.VELOCITY_LIMIT),
              (OdriveError.POSITION_LIMIT_VIOLATION, DriveFault.POSITION_LIMIT),
              (OdriveError.MISSING_ESTIMATE, DriveFault.ENCODER))
_FAULTS_05 = ((AxisError05.WATCHDOG_TIMER_EXPIRED, DriveFault.COMM_LOSS),
              (AxisError05.ESTOP_REQUESTED, DriveFault.ESTOP),
              (AxisError05.OVER_TEMP, DriveFault.OVER_TEMPERATURE),
              (AxisError05.ENCODER_FAILED | AxisError05.UNKNOWN_POSITION, DriveFault.ENCODER))


def fault_of(axis_error: int, version: str = "0.6") -> DriveFault:
    """The drive fault an Axis_Error stands for (NONE for 0; INTERNAL for bits not mapped)."""
    if not axis_error:
        return DriveFault.NONE
    for bits, fault in (_FAULTS_06 if version == "0.6" else _FAULTS_05):
        if axis_error & bits:
            return fault
    return DriveFault.INTERNAL


def arbitration_id(node_id: int, cmd: int) -> int:
    if not 0 <= node_id <= 0x3F or not 0 <= cmd <= 0x1F:
        raise ProtocolError(f"ODrive node id {node_id} (0..63) or command 0x{cmd:X} (0..0x1F) out of range")
    return (node_id << 5) | cmd


def split_id(frame_id: int) -> tuple[int, int]:
    """(node_id, cmd) of an 11-bit CANSimple ID."""
    return frame_id >> 5, frame_id & 0x1F


# --- host -> ODrive -----------------------------------------------------------------------------
def set_controller_mode(node: int, control: int = ControlMode.TORQUE_CONTROL,
                        input_mode: int = InputMode.PASSTHROUGH) -> tuple[int, bytes]:
    return arbitration_id(node, Cmd.SET_CONTROLLER_MODE), _II.pack(int(control), int(input_mode))


def set_axis_state(node: int, state: int) -> tuple[int, bytes]:
    """8 bytes as the DBC declares it (ODrive's examples send 4; the firmware reads the first 4)."""
    return arbitration_id(node, Cmd.SET_AXIS_STATE), _I.pack(int(state)) + bytes(4)


def set_input_torque(node: int, torque_nm: float) -> tuple[int, bytes]:
    """4 bytes, float32 N m at the motor (ODrive's examples; the DBC's other 4 are unused)."""
    if not math.isfinite(torque_nm):
        raise EncodeRangeError(f"ODrive node {node}: torque {torque_nm!r} is not finite")
    return arbitration_id(node, Cmd.SET_INPUT_TORQUE), _F.pack(torque_nm)


def clear_errors(node: int, version: str = "0.6", identify: int = 0) -> tuple[int, bytes]:
    """0.6: one byte Identify (0: do not blink); 0.5: no payload."""
    return arbitration_id(node, Cmd.CLEAR_ERRORS), bytes((identify,)) if version == "0.6" else b""


def estop(node: int) -> tuple[int, bytes]:
    return arbitration_id(node, Cmd.ESTOP), b""


# --- ODrive -> host -----------------------------------------------------------------------------
class Heartbeat(NamedTuple):
    """axis_error: 0.6 ODriveError / 0.5 AxisError bits. procedure_result: 0.6 only (0 in 0.5).
    error_flags: 0.5's (motor, encoder, controller) flags as bits 0, 1, 2 (0 in 0.6)."""

    axis_error: int
    axis_state: int
    procedure_result: int
    trajectory_done: bool
    error_flags: int = 0


def decode_heartbeat(data: bytes, version: str = "0.6") -> Heartbeat:
    if len(data) != 8:
        raise FrameLengthError(f"ODrive heartbeat has {len(data)} data bytes, must be 8")
    err = _I.unpack_from(data, 0)[0]
    if version == "0.6":
        return Heartbeat(err, data[4], data[5], bool(data[6] & 1))
    flags = (data[5] & 1) | ((data[6] & 1) << 1) | ((data[7] & 1) << 2)
    return Heartbeat(err, data[4], 0, bool(data[7] & 0x80), flags)


def encode_heartbeat(hb: Heartbeat, version: str = "0.6") -> bytes:
    """The twins' side of :func:`decode_heartbeat`."""
    if version == "0.6":
        return _I.pack(hb.axis_error) + bytes((hb.axis_state, hb.procedure_result, int(hb.trajectory_done), 0))
    f = hb.error_flags
    return _I.pack(hb.axis_error) + bytes((hb.axis_state, f & 1, (f >> 1) & 1,
                                           ((f >> 2) & 1) | (0x80 if hb.trajectory_done else 0)))


def decode_pair(data: bytes, what: str) -> tuple[float, float]:
    """Two float32 (Get_Encoder_Estimates, Get_Torques, Get_Iq, Get_Temperature)."""
    if len(data) != 8:
        raise FrameLengthError(f"ODrive {what} has {len(data)} data bytes, must be 8")
    return _FF.unpack(data)


def encode_pair(a: float, b: float) -> bytes:
    return _FF.pack(a, b)
