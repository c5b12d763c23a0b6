"""ODrive CANSimple (fw 0.6; 0.5 where it differs), pure torque. Pure codec, no I/O.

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
  :class:`~drivers.joints.JointSpec` (``reports = "motor"``) converts once, here.
- The default bit rate is 250 kbit/s: set ``<odrv>.can.config.baud_rate = 1000000``.

No counter or CRC beyond CAN's own: frames are checked by ID, length, finite values and age.
"""
from __future__ import annotations

import enum
import math
import struct
from typing import NamedTuple, Sequence

import numpy as np

from drivers.bus_load import FrameSlot
from drivers.drive_protocol import (
    DriveFault,
    DriveReplies,
    DriveState,
    ExchangePattern,
    FrameVerdict,
    Step,
    Until,
)
from drivers.joints import JointSpec
from hil.errors import ConfigError, EncodeRangeError, FrameLengthError, ProtocolError

try:  # the commands and estimates of a cycle compiled (drivers/_drives.c); the Python here is its reference
    from drivers import _drives
except ImportError:  # pragma: no cover - the tests require it built
    _drives = None

TWO_PI = 2.0 * math.pi
_new_tuple = tuple.__new__


def _same(a):
    return a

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


# --- the protocol -------------------------------------------------------------------------------
class _Axis:
    __slots__ = ("hb", "hb_t", "est_t")

    def __init__(self):
        self.hb: Heartbeat | None = None
        self.hb_t = -math.inf
        self.est_t = -math.inf


class OdriveProtocol:
    """The ODrive axes of one bus (one node id each). Streamed (:mod:`drivers.drive_protocol`).

    heartbeat_timeout_s: a joint without a heartbeat for this long [s] is STALE (the heartbeat
    is the only way to see its state; ODrive's default period is 100 ms). Not thread-safe."""

    name = "odrive"
    pattern = ExchangePattern.STREAMED

    def __init__(self, joints: Sequence[JointSpec], heartbeat_period_s: float = 0.1,
                 heartbeat_timeout_s: float = 0.35):
        joints = tuple(joints)
        if not joints:
            raise ConfigError("OdriveProtocol: no joints")
        for j in joints:
            if j.protocol != "odrive":
                raise ConfigError(f"joint {j.name}: protocol {j.protocol!r} is not 'odrive'")
        if len({j.command_id for j in joints}) != len(joints):
            raise ConfigError("OdriveProtocol: two joints share a node id")
        self.joints = joints
        self.n_joints = n = len(joints)
        self.heartbeat_period_s = heartbeat_period_s
        self.heartbeat_timeout_s = heartbeat_timeout_s
        self._by_id: dict[int, tuple[int, int]] = {}
        for i, j in enumerate(joints):
            for cmd in (Cmd.HEARTBEAT, Cmd.GET_ENCODER_ESTIMATES, Cmd.GET_TORQUES, Cmd.GET_IQ, Cmd.GET_TEMPERATURE):
                self._by_id[arbitration_id(j.command_id, cmd)] = (i, cmd)
        self._torque_ids = [arbitration_id(j.command_id, Cmd.SET_INPUT_TORQUE) for j in joints]
        self.axes = [_Axis() for _ in range(n)]
        self.q, self.dq, self.tau = np.zeros(n), np.zeros(n), np.full(n, math.nan)
        self.t_motor, self.t_driver = np.full(n, math.nan), np.full(n, math.nan)
        self._rejected = self._foreign = 0
        self._bad = [None] * n
        self._max_ages = [j.max_age_s for j in joints]
        self._good = ((True,) * n, (FrameVerdict.OK,) * n)  # the verdicts of a cycle with every axis in time
        self._hb_seen: list | None = None  # the heartbeats finish last judged, and what they said:
        self._hb_said: tuple = ()  # (states, faults, vendor codes)
        self._encoder = None if _drives is None else _drives.OdriveEncoder(tuple(
            (fid, float(j.direction), j.gear_ratio if j.reports == "motor" else 1.0)
            for fid, j in zip(self._torque_ids, joints)))

    def tx_ids(self) -> frozenset[int]:
        return frozenset(arbitration_id(j.command_id, c) for j in self.joints
                         for c in (Cmd.SET_CONTROLLER_MODE, Cmd.SET_AXIS_STATE, Cmd.SET_INPUT_TORQUE,
                                   Cmd.CLEAR_ERRORS, Cmd.ESTOP))

    def rx_ids(self) -> frozenset[int]:
        return frozenset(self._by_id)

    # --- commands -------------------------------------------------------------------------------
    def command_frames(self, torques_nm: Sequence[float], torque_on: bool) -> list[tuple[int, bytes]]:
        tau = torques_nm.tolist() if isinstance(torques_nm, np.ndarray) else list(torques_nm)
        if len(tau) != self.n_joints:
            raise ProtocolError(f"command_frames: {len(tau)} torques for {self.n_joints} joints")
        out = None if self._encoder is None else self._encoder.frames(tau, torque_on)
        # (not built, or a torque the compiled encoder does not take: the reference raises)
        return self._command_frames_reference(tau, torque_on) if out is None else out

    def _command_frames_reference(self, tau: list, torque_on: bool) -> list[tuple[int, bytes]]:
        """command_frames' frames in Python: what the compiled encoder (OdriveEncoder) is held to."""
        out = []
        pack = _F.pack
        for fid, j, t in zip(self._torque_ids, self.joints, tau):
            if not math.isfinite(t):
                raise EncodeRangeError(f"joint {j.name}: torque {t!r} is not finite")
            out.append((fid, pack(j.torque_to_device(t) if torque_on else 0.0)))
        return out

    def keepalive_frames(self, now_s: float) -> list[tuple[int, bytes]]:
        """Set_Input_Torque(0) to every axis: feeds the watchdog, applies nothing."""
        return self.command_frames([0.0] * self.n_joints, False)

    def disable_frames(self) -> list[tuple[int, bytes]]:
        return [set_axis_state(j.command_id, AxisState.IDLE) for j in self.joints]

    def clear_fault_frames(self) -> list[tuple[int, bytes]]:
        return [clear_errors(j.command_id, j.variant) for j in self.joints]

    def bringup(self) -> tuple[Step, ...]:
        nodes = [j.command_id for j in self.joints]
        return (
            Step("heartbeat and encoder estimates from every axis", (), Until.PRESENT,
                 max(0.5, 3 * self.heartbeat_period_s)),
            Step("Clear_Errors", tuple(clear_errors(n, j.variant) for n, j in zip(nodes, self.joints))),
            Step("Set_Controller_Mode(TORQUE_CONTROL, PASSTHROUGH)", tuple(set_controller_mode(n) for n in nodes)),
            Step("Set_Input_Torque(0)", tuple(self.keepalive_frames(0.0))),
            # the watchdog runs from closed loop on: zero torque keeps it fed until the heartbeat says 8
            Step("Set_Axis_State(CLOSED_LOOP_CONTROL)",
                 tuple(set_axis_state(n, AxisState.CLOSED_LOOP_CONTROL) for n in nodes), Until.ENABLED,
                 max(1.0, 3 * self.heartbeat_period_s), keepalive=True),
        )

    def shutdown(self) -> tuple[Step, ...]:
        return (Step("Set_Input_Torque(0)", tuple(self.keepalive_frames(0.0))),
                Step("Set_Axis_State(IDLE)", tuple(self.disable_frames()), Until.DISABLED,
                     max(0.3, 3 * self.heartbeat_period_s), required=False, keepalive=True))

    # --- feedback -------------------------------------------------------------------------------
    def _state(self, i: int) -> DriveState:
        hb = self.axes[i].hb
        if hb is None:
            return DriveState.BOOT
        if hb.axis_error:
            return DriveState.FAULT
        return DriveState.ENABLED if hb.axis_state == AxisState.CLOSED_LOOP_CONTROL else DriveState.DISABLED

    def waiting_for(self, until: Until, since_s: float) -> list[str]:
        out = []
        for i, (j, a) in enumerate(zip(self.joints, self.axes)):
            if until is Until.PRESENT:
                # heard since the step began: frames queued on the socket before the bring-up (a
                # full receive buffer keeps the oldest, drops the newest) are no proof of presence
                ok = a.hb is not None and a.hb_t >= since_s and a.est_t >= since_s
            elif until is Until.ANSWERED:
                ok = a.hb_t >= since_s
            elif until is Until.ENABLED:
                ok = a.hb_t >= since_s and self._state(i) is DriveState.ENABLED
            elif until is Until.DISABLED:
                ok = a.hb_t >= since_s and self._state(i) is not DriveState.ENABLED
            else:
                ok = True
            if not ok:
                out.append(j.name)
        return out

    def begin_cycle(self, now_s: float) -> list[tuple[int, bytes]]:
        """Nothing to send: feedback streams in on the drives' schedule."""
        return []

    @property
    def complete(self) -> bool:
        """Nothing is waited for: the latest samples are used as they are."""
        return True

    def _reject(self, i: int, verdict: FrameVerdict) -> FrameVerdict:
        self._rejected += 1
        self._bad[i] = verdict
        return verdict

    def feed(self, frame_id: int, data: bytes, t_s: float) -> FrameVerdict | None:
        hit = self._by_id.get(frame_id)
        if hit is None:
            self._foreign += 1
            return None
        i, cmd = hit
        j, a = self.joints[i], self.axes[i]
        try:
            if cmd == Cmd.HEARTBEAT:
                a.hb, a.hb_t = decode_heartbeat(data, j.variant), t_s
                return FrameVerdict.OK
            x, y = decode_pair(data, cmd.name)
        except FrameLengthError:
            return self._reject(i, FrameVerdict.BAD_LENGTH)
        if not (math.isfinite(x) and math.isfinite(y)):
            return self._reject(i, FrameVerdict.BAD_VALUE)
        if cmd == Cmd.GET_ENCODER_ESTIMATES:
            self.q[i] = j.position_to_joint(x * TWO_PI)
            self.dq[i] = j.velocity_to_joint(y * TWO_PI)
            a.est_t = t_s
        elif cmd == Cmd.GET_TORQUES:  # (0.6; in 0.5 this ID is Get_ADC_Voltage: not read)
            if j.variant == "0.6":
                self.tau[i] = j.torque_to_joint(y)
        elif cmd == Cmd.GET_IQ:
            if j.variant == "0.5" and j.torque_constant_nm_per_a is not None:
                self.tau[i] = j.torque_to_joint(y * j.torque_constant_nm_per_a)
        elif cmd == Cmd.GET_TEMPERATURE and j.variant == "0.6":
            self.t_driver[i], self.t_motor[i] = x, y
        return FrameVerdict.OK

    def feeds(self) -> dict:
        """{ID: fn(data, t_s) -> FrameVerdict}: :meth:`feed` for each ID it reads, the encoder
        estimates (the frame of every cycle) made for their common case (8 bytes, finite values)
        with every constant bound; any other frame it hands to :meth:`feed`."""
        out = {}
        for fid, (i, cmd) in self._by_id.items():
            if cmd == Cmd.GET_ENCODER_ESTIMATES:
                out[fid] = self._estimates_feed(fid, i)
            else:
                out[fid] = (lambda fid: lambda data, t_s: self.feed(fid, data, t_s))(fid)
        return out

    def _estimates_feed(self, fid: int, i: int):
        """Axis ``i``'s estimates feed (feeds): compiled (drivers/_drives.c OdriveFeed) where built,
        else the Python feed_estimates it is held to (_estimates_feed_reference)."""
        if _drives is None:
            return self._estimates_feed_reference(fid, i)
        j = self.joints[i]
        return _drives.OdriveFeed(self.feed, i, fid, self.q, self.dq, self.axes[i],
                                  (j.direction, j.gear_ratio if j.reports == "motor" else 1.0, j.zero_offset_rad),
                                  TWO_PI, FrameVerdict.OK)

    def _estimates_feed_reference(self, fid: int, i: int):
        j, axis, slow = self.joints[i], self.axes[i], self.feed
        unpack, q, dq, two_pi, ok, inf = _FF.unpack, self.q, self.dq, TWO_PI, FrameVerdict.OK, math.inf
        d, g, z = j.direction, j.gear_ratio if j.reports == "motor" else 1.0, j.zero_offset_rad

        def feed_estimates(data, t_s):
            if len(data) != 8:
                return slow(fid, data, t_s)
            x, y = unpack(data)
            if not (-inf < x < inf and -inf < y < inf):
                return slow(fid, data, t_s)
            q[i] = d * (x * two_pi / g - z)  # (JointSpec's conversions written out: the same floats)
            dq[i] = d * (y * two_pi) / g
            axis.est_t = t_s
            return ok
        return feed_estimates

    def finish(self, now_s: float, views: bool = False) -> DriveReplies:
        """Judge each joint by age: its latest estimate within ``max_age_s`` and its latest
        heartbeat within ``heartbeat_timeout_s`` is fresh; else STALE (MISSING: never).
        ``views``: the arrays are this protocol's own, rewritten by the next frames (for a caller
        that copies them out at once, as the loop does)."""
        axes, timeout = self.axes, self.heartbeat_timeout_s
        ages = tuple([now_s - a.est_t for a in axes])
        # The common cycle: every axis in time, the verdicts of a good cycle (made once); else each
        # judged (_verdicts, the reference)
        fresh_t, status_t = self._good
        missing = 0
        for a, age, max_age in zip(axes, ages, self._max_ages):
            if a.est_t == -math.inf or a.hb is None or age > max_age or now_s - a.hb_t > timeout:
                fresh_t, status_t = self._verdicts(now_s)
                missing = fresh_t.count(False)
                break
        # The states and faults follow the heartbeats (a few a second): worked out when one changed
        hbs = [a.hb for a in axes]
        if hbs != self._hb_seen:
            self._hb_seen = hbs
            self._hb_said = self._heartbeats_say()
        states_t, faults_t, vendor_t = self._hb_said
        c = _same if views else np.copy
        # (tuple.__new__: a NamedTuple's own __new__ is a Python function, ~1 us a call)
        out = _new_tuple(DriveReplies, (c(self.q), c(self.dq), c(self.tau), c(self.t_motor), c(self.t_driver),
                                        states_t, faults_t, vendor_t, fresh_t, status_t, ages, self._rejected,
                                        missing, self._foreign))
        self._rejected = self._foreign = 0  # (counts since the last finish)
        self._bad = [None] * self.n_joints
        return out

    def _heartbeats_say(self) -> tuple[tuple, tuple, tuple]:
        """(states, faults, vendor codes) of the joints, from their latest heartbeats."""
        states, faults, vendor = [], [], []
        for i, (j, a) in enumerate(zip(self.joints, self.axes)):
            states.append(self._state(i))
            err = a.hb.axis_error if a.hb is not None else 0
            vendor.append(err)
            faults.append(fault_of(err, j.variant))
        return tuple(states), tuple(faults), tuple(vendor)

    def _verdicts(self, now_s: float) -> tuple[tuple, tuple]:
        """(fresh, status) of each joint, judged by age (finish)."""
        fresh, status = [], []
        for i, (j, a) in enumerate(zip(self.joints, self.axes)):
            age = now_s - a.est_t
            if a.est_t == -math.inf or a.hb is None:
                v = FrameVerdict.MISSING
            elif age > j.max_age_s or now_s - a.hb_t > self.heartbeat_timeout_s:
                v = FrameVerdict.STALE
            else:
                v = FrameVerdict.OK
            if v is not FrameVerdict.OK and self._bad[i] is not None and a.est_t == -math.inf:
                v = self._bad[i]
            fresh.append(v is FrameVerdict.OK)
            status.append(v)
        return tuple(fresh), tuple(status)

    # --- bus load -------------------------------------------------------------------------------
    def cycle_slots(self, rate_hz: float, torques_period_s: float | None = None) -> tuple[FrameSlot, ...]:
        """Per axis: Set_Input_Torque (4 B) every cycle, encoder estimates (8 B) every
        ``feedback_period_s``, a heartbeat (8 B) every ``heartbeat_period_s``; Get_Torques
        (8 B) every ``torques_period_s`` if given."""
        out = []
        for j in self.joints:
            n = j.command_id
            out.append(FrameSlot(arbitration_id(n, Cmd.SET_INPUT_TORQUE), f"{j.name} Set_Input_Torque", 4, 1.0))
            out.append(FrameSlot(arbitration_id(n, Cmd.GET_ENCODER_ESTIMATES), f"{j.name} Get_Encoder_Estimates",
                                 8, 1.0 / (rate_hz * j.feedback_period_s)))
            if torques_period_s:
                out.append(FrameSlot(arbitration_id(n, Cmd.GET_TORQUES), f"{j.name} Get_Torques", 8,
                                     1.0 / (rate_hz * torques_period_s)))
            out.append(FrameSlot(arbitration_id(n, Cmd.HEARTBEAT), f"{j.name} Heartbeat", 8,
                                 1.0 / (rate_hz * self.heartbeat_period_s), cyclic=False))
        return tuple(out)


def odrive_slots(n_joints: int, rate_hz: float, feedback_period_s: float = 0.001,
                 heartbeat_period_s: float = 0.1, torques_period_s: float | None = None) -> tuple[FrameSlot, ...]:
    """The cycle of ``n_joints`` ODrive axes (node ids 0..n-1) on one bus, without a config."""
    joints = [JointSpec(f"J{k + 1}", "can", "odrive", "0.6", k, reports="motor",
                        feedback_period_s=feedback_period_s) for k in range(n_joints)]
    return OdriveProtocol(joints, heartbeat_period_s).cycle_slots(rate_hz, torques_period_s)
