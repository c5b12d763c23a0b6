"""mjbots moteus on CAN FD (1 Mbit/s arbitration, 5 Mbit/s data), pure torque. Pure codec, no I/O.

Facts (PROTOCOLS.md §3) from ``mjbots/moteus`` ``docs/protocol/can.md``, ``registers.md`` and
the ``moteus`` Python package (``moteus.py`` ``make_position``, ``multiplex.py``,
``protocol.py``); the tests hold every frame here to the package's own ``make_position``,
``make_stop``, ``make_query`` and ``parse_registers``, bit for bit.

- ID: ``0x8000 (reply requested) | source << 8 | destination`` from the host, a 29-bit
  (extended) FD frame with bit-rate switch; replies ``servo << 8 | source``, 11-bit.
- Payload: sub-frames, little-endian; write ``0x00/04/08/0C | n`` (int8/16/32/f32, n 1..3, else
  n as a varuint), read ``0x10 | ...``, reply ``0x20 | ...``, each followed by the start register
  as a varuint; errors 0x30/0x31; padding to the FD length with 0x50 (NOP).
- Pure torque (maintainer, mjbots/moteus #29): position mode (mode register 0 = 10) with
  kp_scale = kd_scale = 0 and the torque as feed-forward (register 0x022); position and
  velocity are not sent (their terms are multiplied by zero).
- Resolutions chosen for the bus budget (two FD buses for 7 joints at 1 kHz, each under 70 %):
  the command is 16 bytes, the reply 14 (padded to 16):

  command  ``01 00 0a`` mode = 10 (int8); ``05 22 tt tt`` feed-forward torque int16 [0.01 N m];
           ``02 23 00 00`` kp_scale, kd_scale int8 = 0; ``14 04 00`` read mode, position,
           velocity, torque as int16; ``11 0f`` read fault as int8
  reply    ``24 04 00 mm mm pp pp vv vv tt tt`` mode; position [0.0001 rev]; velocity
           [0.00025 rev/s]; torque [0.01 N m]; ``21 0f ff`` fault code; ``50 50``

  int16 position spans ±3.2767 rev at the output (it wraps beyond), velocity ±8.19 rev/s,
  torque ±327.67 N m with 0.01 N m steps. The most negative integer means "not set" (NaN).
- The watchdog (``servo.default_timeout_s``, 0.1 s by default): without a command the servo
  latches mode 11 (timeout) and leaves it only on a stop (mode 0), which also clears faults.

Values are at the output shaft (moteus divides by its ``rotor_to_output_ratio``): rev, rev/s,
N m; the joint's :class:`~drivers.joints.JointSpec` converts them once, here.
"""
from __future__ import annotations

import enum
import math
import struct
from typing import Sequence

import numpy as np

from drivers.bus_load import FD_LENGTHS, FrameSlot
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

TWO_PI = 2.0 * math.pi
REPLY_REQUESTED = 0x8000
NOP = 0x50
INT8, INT16, INT32, F32 = 0, 1, 2, 3
_TYPES = (struct.Struct("<b"), struct.Struct("<h"), struct.Struct("<i"), struct.Struct("<f"))
_UNSET = (-0x80, -0x8000, -0x80000000)


class Register(enum.IntEnum):
    MODE = 0x000
    POSITION = 0x001
    VELOCITY = 0x002
    TORQUE = 0x003
    VOLTAGE = 0x00D
    TEMPERATURE = 0x00E
    FAULT = 0x00F
    COMMAND_POSITION = 0x020
    COMMAND_VELOCITY = 0x021
    COMMAND_FEEDFORWARD_TORQUE = 0x022
    COMMAND_KP_SCALE = 0x023
    COMMAND_KD_SCALE = 0x024
    COMMAND_MAXIMUM_TORQUE = 0x025
    COMMAND_WATCHDOG_TIMEOUT = 0x027


class Mode(enum.IntEnum):
    STOPPED = 0
    FAULT = 1
    PRECHARGE = 2
    CALIBRATING = 3
    CALIBRATION_COMPLETE = 4
    CURRENT = 9
    POSITION = 10
    TIMEOUT = 11
    ZERO_VELOCITY = 12
    BRAKE = 15


# (int8, int16, int32) scale of each register's integer forms (protocol.py scale_register;
# f32 is the value itself)
SCALES = {Register.POSITION: (0.01, 0.0001, 0.00001), Register.VELOCITY: (0.1, 0.00025, 0.00001),
          Register.TORQUE: (0.5, 0.01, 0.001), Register.VOLTAGE: (0.5, 0.1, 0.001),
          Register.TEMPERATURE: (1.0, 0.1, 0.001), Register.COMMAND_POSITION: (0.01, 0.0001, 0.00001),
          Register.COMMAND_VELOCITY: (0.1, 0.00025, 0.00001),
          Register.COMMAND_FEEDFORWARD_TORQUE: (0.5, 0.01, 0.001),
          Register.COMMAND_KP_SCALE: (1 / 127, 1 / 32767, 1 / 2147483647),
          Register.COMMAND_KD_SCALE: (1 / 127, 1 / 32767, 1 / 2147483647),
          Register.COMMAND_MAXIMUM_TORQUE: (0.5, 0.01, 0.001),
          Register.COMMAND_WATCHDOG_TIMEOUT: (0.01, 0.001, 0.000001)}

# fault register (0x00F) -> drive fault (registers.md; 96..103 are "limiting", not faults)
FAULTS = {32: DriveFault.INTERNAL, 33: DriveFault.INTERNAL, 34: DriveFault.OVER_VOLTAGE, 35: DriveFault.ENCODER,
          36: DriveFault.INTERNAL, 37: DriveFault.INTERNAL, 38: DriveFault.OVER_TEMPERATURE,
          39: DriveFault.POSITION_LIMIT, 40: DriveFault.UNDER_VOLTAGE, 41: DriveFault.INTERNAL,
          42: DriveFault.ENCODER, 43: DriveFault.ENCODER, 44: DriveFault.INTERNAL}

QUERY = bytes((0x14, 0x04, 0x00, 0x11, 0x0F))  # mode, position, velocity, torque int16; fault int8
_TORQUE_PREFIX = bytes((0x01, 0x00, Mode.POSITION, 0x05, 0x22))
_TORQUE_SUFFIX = bytes((0x02, 0x23, 0x00, 0x00)) + QUERY
STOP = bytes((0x01, 0x00, Mode.STOPPED)) + QUERY
COMMAND_BYTES, REPLY_BYTES = 16, 14  # the padded FD lengths: 16, 16
_REPLY = struct.Struct("<3Bhhhh3B")  # 24 04 00, mode, p, v, t, 21 0f, fault
_I16 = struct.Struct("<h")


def fd_length(n: int) -> int:
    """The smallest FD data length holding ``n`` bytes."""
    for k in FD_LENGTHS:
        if k >= n:
            return k
    raise ProtocolError(f"a moteus frame of {n} bytes is longer than CAN FD's 64")


def pad(data: bytes) -> bytes:
    """``data`` padded with NOPs (0x50) to its FD length, as moteus' transports send it."""
    return data + bytes((NOP,)) * (fd_length(len(data)) - len(data))


def command_id(servo: int, source: int = 0, reply: bool = True) -> int:
    if not 1 <= servo <= 0x7F or not 0 <= source <= 0x7F:
        raise ProtocolError(f"moteus servo id {servo} (1..127) or source id {source} (0..127) out of range")
    return (REPLY_REQUESTED if reply else 0) | source << 8 | servo


def reply_id(servo: int, source: int = 0) -> int:
    return servo << 8 | source


def saturate(value: float, resolution: int, scale: float) -> int | float:
    """moteus' conversion of a value to an integer field (``multiplex.saturate``): NaN or inf is
    "not set"; else value / scale clamped to ±max and truncated toward zero."""
    if not math.isfinite(value):
        return _UNSET[resolution] if resolution != F32 else value
    top = (127, 32767, 2147483647)[resolution] if resolution != F32 else None
    x = value / scale
    if top is not None:
        x = -top if x < -top else top if x > top else x
        return int(x)
    return x


def torque_command(torque_nm: float) -> bytes:
    """The 16-byte pure-torque position-mode command with its query (module doc) [N m, output]."""
    if not math.isfinite(torque_nm):
        raise EncodeRangeError(f"moteus torque {torque_nm!r} is not finite")
    return _TORQUE_PREFIX + _I16.pack(saturate(torque_nm, INT16, 0.01)) + _TORQUE_SUFFIX


# --- sub-frames ---------------------------------------------------------------------------------
def varuint(value: int) -> bytes:
    """7 bits a byte, least significant first, the top bit set on all but the last."""
    out = bytearray()
    while True:
        b = value & 0x7F
        value >>= 7
        out.append(b | (0x80 if value else 0))
        if not value:
            return bytes(out)


def _varuint(data: bytes, k: int) -> tuple[int, int]:
    value, shift = 0, 0
    while True:
        if k >= len(data) or shift > 28:
            raise FrameLengthError("moteus frame: a varuint runs past the end")
        b = data[k]
        value |= (b & 0x7F) << shift
        k += 1
        if not b & 0x80:
            return value, k
        shift += 7


def parse_subframes(data: bytes) -> tuple[dict[int, tuple[int, float]], dict[int, tuple[int, float]],
                                          list[tuple[int, int]], list[tuple[int, int]]]:
    """(writes, replies, reads, errors) of a moteus frame: writes and replies as register ->
    (resolution, raw value), reads as (register, resolution), errors as (register, code).
    FrameLengthError for a frame that ends inside a sub-frame, ProtocolError for an unknown
    sub-frame (the multiplex grammar of ``multiplex.py``)."""
    writes, replies, reads, errors = {}, {}, [], []
    k, n = 0, len(data)
    while k < n:
        cmd = data[k]
        k += 1
        upper, typ, num = cmd & 0xF0, (cmd >> 2) & 0x3, cmd & 0x3
        if upper in (0x00, 0x10, 0x20):
            if num:
                count = num
            else:
                count, k = _varuint(data, k)
            if not count:
                continue
            reg, k = _varuint(data, k)
            if upper == 0x10:
                reads += [(reg + i, typ) for i in range(count)]
                continue
            size = _TYPES[typ].size
            if k + count * size > n:
                raise FrameLengthError(f"moteus frame: {count} values of register 0x{reg:03X} run past the end")
            out = writes if upper == 0x00 else replies
            for i in range(count):
                out[reg + i] = (typ, _TYPES[typ].unpack_from(data, k)[0])
                k += size
        elif cmd in (0x30, 0x31):
            reg, k = _varuint(data, k)
            code, k = _varuint(data, k)
            errors.append((reg, code))
        elif cmd == NOP:
            continue
        else:
            raise ProtocolError(f"moteus frame: unknown sub-frame 0x{cmd:02X} at byte {k - 1}")
    return writes, replies, reads, errors


def scaled(register: int, resolution: int, raw: float) -> float:
    """A raw register value in its unit (rev, rev/s, N m, ...; NaN for "not set")."""
    if resolution != F32 and raw == _UNSET[resolution]:
        return math.nan
    if resolution == F32:
        return float(raw)
    s = SCALES.get(register)
    return raw * s[resolution] if s is not None else float(raw)


def encode_value(register: int, resolution: int, value: float) -> bytes:
    """One value of ``register`` in ``resolution`` (the twin's replies)."""
    s = SCALES.get(register)
    if s is None or resolution == F32:
        raw = value if resolution == F32 else (int(value) if math.isfinite(value) else _UNSET[resolution])
    else:
        raw = saturate(value, resolution, s[resolution])
    return _TYPES[resolution].pack(raw)


def unpack_reply(data: bytes) -> tuple[int, float, float, float, int]:
    """(mode, position [rev], velocity [rev/s], torque [N m], fault) of a reply to
    :func:`torque_command`, padded or not; FrameLengthError / ProtocolError for any other."""
    if len(data) == 16 and data[14:] == b"\x50\x50":
        data = data[:14]
    if len(data) == REPLY_BYTES and data[:3] == b"\x24\x04\x00" and data[11:13] == b"\x21\x0f":
        _, _, _, mode, p, v, t, _, _, fault = _REPLY.unpack(data)
        return mode, p * 0.0001 if p != -0x8000 else math.nan, v * 0.00025 if v != -0x8000 else math.nan, \
            t * 0.01 if t != -0x8000 else math.nan, fault
    # another layout (a different query): the general parser
    _, rep, _, _ = parse_subframes(data)
    need = (Register.MODE, Register.POSITION, Register.VELOCITY, Register.TORQUE, Register.FAULT)
    if not all(r in rep for r in need):
        raise FrameLengthError(f"moteus reply lacks registers {[hex(r) for r in need if r not in rep]}")
    mode, fault = rep[Register.MODE][1], rep[Register.FAULT][1]
    if not (math.isfinite(mode) and math.isfinite(fault)):
        raise ProtocolError(f"moteus reply: mode {mode!r} or fault {fault!r} is not a number")
    return (int(mode), *(scaled(r, *rep[r]) for r in need[1:4]), int(fault))


# --- the protocol -------------------------------------------------------------------------------
class MoteusProtocol:
    """The moteus servos of one CAN FD bus. Command-reply (:mod:`drivers.drive_protocol`): each
    command asks one reply (reply bit 0x8000), read in the next cycle. source_id: this host's
    CAN id (the replies' low byte). Not thread-safe."""

    name = "moteus"
    pattern = ExchangePattern.COMMAND_REPLY

    def __init__(self, joints: Sequence[JointSpec], source_id: int = 0):
        joints = tuple(joints)
        if not joints:
            raise ConfigError("MoteusProtocol: no joints")
        for j in joints:
            if j.protocol != "moteus":
                raise ConfigError(f"joint {j.name}: protocol {j.protocol!r} is not 'moteus'")
        if len({j.command_id for j in joints}) != len(joints):
            raise ConfigError("MoteusProtocol: two joints share a servo id")
        self.joints = joints
        self.n_joints = n = len(joints)
        self.source_id = source_id
        self._cmd_ids = [command_id(j.command_id, source_id) for j in joints]
        self._route = {reply_id(j.command_id, source_id): i for i, j in enumerate(joints)}
        self.q, self.dq, self.tau = np.zeros(n), np.zeros(n), np.full(n, math.nan)
        self.mode = [None] * n
        self.fault_code = [0] * n
        self.last_rx_s = [-math.inf] * n
        self._awaiting = [False] * n
        self._fresh = [False] * n
        self._status = [FrameVerdict.MISSING] * n
        self._enabled_by_host = False
        self._rejected = self._foreign = 0

    def tx_ids(self) -> frozenset[int]:
        return frozenset(self._cmd_ids)

    def rx_ids(self) -> frozenset[int]:
        return frozenset(self._route)

    # --- commands -------------------------------------------------------------------------------
    def _round(self) -> None:
        n = self.n_joints
        self._awaiting, self._fresh, self._status = [True] * n, [False] * n, [FrameVerdict.MISSING] * n

    def command_frames(self, torques_nm: Sequence[float], torque_on: bool) -> list[tuple[int, bytes]]:
        """Each servo's pure-torque command (16 bytes; torque 0 with ``torque_on`` False)."""
        tau = torques_nm.tolist() if isinstance(torques_nm, np.ndarray) else list(torques_nm)
        if len(tau) != self.n_joints:
            raise ProtocolError(f"command_frames: {len(tau)} torques for {self.n_joints} joints")
        out = []
        for fid, j, t in zip(self._cmd_ids, self.joints, tau):
            if not math.isfinite(t):
                raise EncodeRangeError(f"joint {j.name}: torque {t!r} is not finite")
            out.append((fid, torque_command(j.torque_to_device(t) if torque_on else 0.0)))
        self._round()
        return out

    def stop_frames(self) -> list[tuple[int, bytes]]:
        """Mode 0 (stopped: no torque; clears a fault and the mode-11 timeout latch), with the query."""
        self._round()
        return [(fid, pad(STOP)) for fid in self._cmd_ids]

    def disable_frames(self) -> list[tuple[int, bytes]]:
        self._enabled_by_host = False
        return self.stop_frames()

    clear_fault_frames = disable_frames

    def query_frames(self) -> list[tuple[int, bytes]]:
        self._round()
        return [(fid, pad(QUERY)) for fid in self._cmd_ids]

    def keepalive_frames(self, now_s: float) -> list[tuple[int, bytes]]:
        """Once enabled, zero torque (a position-mode command feeds the watchdog); before,
        queries (they command nothing)."""
        if self._enabled_by_host:
            return self.command_frames([0.0] * self.n_joints, False)
        return self.query_frames()

    def _enable(self) -> list[tuple[int, bytes]]:
        self._enabled_by_host = True
        return self.command_frames([0.0] * self.n_joints, False)

    def bringup(self) -> tuple[Step, ...]:
        return (Step("stop (mode 0: clears faults and timeouts), query: presence and position", self.stop_frames,
                     Until.ANSWERED, 0.5),
                Step("position mode, kp_scale = kd_scale = 0, zero torque", self._enable, Until.ENABLED, 0.5,
                     keepalive=True))

    def shutdown(self) -> tuple[Step, ...]:
        return (Step("stop (mode 0)", self.disable_frames, Until.DISABLED, 0.2, required=False),)

    def waiting_for(self, until: Until, since_s: float) -> list[str]:
        out = []
        for i, j in enumerate(self.joints):
            m = self.mode[i]
            if until in (Until.ANSWERED, Until.PRESENT):
                ok = self.last_rx_s[i] >= since_s
            elif until is Until.ENABLED:
                ok = self.last_rx_s[i] >= since_s and m == Mode.POSITION
            elif until is Until.DISABLED:
                ok = self.last_rx_s[i] >= since_s and m != Mode.POSITION
            else:
                ok = True
            if not ok:
                out.append(j.name)
        return out

    # --- replies --------------------------------------------------------------------------------
    def begin_cycle(self, now_s: float) -> list[tuple[int, bytes]]:
        """Nothing to send: the replies read in a cycle answer the previous cycle's commands."""
        return []

    @property
    def complete(self) -> bool:
        return not any(self._awaiting)

    def _reject(self, i: int, verdict: FrameVerdict) -> FrameVerdict:
        self._rejected += 1
        if not self._fresh[i]:
            self._status[i] = verdict
        return verdict

    def feed(self, frame_id: int, data: bytes, t_s: float) -> FrameVerdict | None:
        i = self._route.get(frame_id)
        if i is None:
            self._foreign += 1
            return None
        try:
            mode, p, v, t, fault = unpack_reply(bytes(data))
        except FrameLengthError:
            return self._reject(i, FrameVerdict.BAD_LENGTH)
        except ProtocolError:  # an unknown sub-frame, a mode that is not a number
            return self._reject(i, FrameVerdict.BAD_VALUE)
        if not (math.isfinite(p) and math.isfinite(v)):
            return self._reject(i, FrameVerdict.BAD_VALUE)
        if not self._awaiting[i]:
            return self._reject(i, FrameVerdict.UNSOLICITED)
        j = self.joints[i]
        self._awaiting[i] = False
        self.q[i] = j.position_to_joint(p * TWO_PI)
        self.dq[i] = j.velocity_to_joint(v * TWO_PI)
        self.tau[i] = j.torque_to_joint(t) if math.isfinite(t) else math.nan
        self.mode[i], self.fault_code[i] = mode, fault
        self.last_rx_s[i] = t_s
        self._fresh[i], self._status[i] = True, FrameVerdict.OK
        return FrameVerdict.OK

    def _state(self, i: int) -> tuple[DriveState, DriveFault]:
        m = self.mode[i]
        if m is None:
            return DriveState.BOOT, DriveFault.NONE
        if m == Mode.FAULT:
            return DriveState.FAULT, FAULTS.get(self.fault_code[i], DriveFault.INTERNAL)
        if m == Mode.TIMEOUT:
            return DriveState.FAULT, DriveFault.COMM_LOSS
        return (DriveState.ENABLED if m == Mode.POSITION else DriveState.DISABLED), DriveFault.NONE

    def finish(self, now_s: float) -> DriveReplies:
        n = self.n_joints
        states = [self._state(i) for i in range(n)]
        vendor = tuple(self.fault_code[i] if states[i][0] is DriveState.FAULT else 0 for i in range(n))
        out = DriveReplies(self.q.copy(), self.dq.copy(), self.tau.copy(), np.full(n, math.nan), np.full(n, math.nan),
                           tuple(s for s, _ in states), tuple(f for _, f in states), vendor, tuple(self._fresh),
                           tuple(self._status), tuple(now_s - t for t in self.last_rx_s), self._rejected,
                           self._fresh.count(False), self._foreign)
        self._awaiting, self._fresh, self._status = [False] * n, [False] * n, [FrameVerdict.MISSING] * n
        self._rejected = self._foreign = 0
        return out

    # --- bus load -------------------------------------------------------------------------------
    def cycle_slots(self, rate_hz: float) -> tuple[FrameSlot, ...]:
        """Per servo and cycle: the 16-byte command (extended FD) and the 16-byte reply (FD)."""
        out = []
        for j, fid in zip(self.joints, self._cmd_ids):
            out.append(FrameSlot(fid, f"{j.name} command", fd_length(COMMAND_BYTES), 1.0, extended=True, fd=True))
            out.append(FrameSlot(reply_id(j.command_id, self.source_id), f"{j.name} reply", fd_length(REPLY_BYTES),
                                 1.0, fd=True))
        return tuple(out)


def moteus_slots(n_joints: int) -> tuple[FrameSlot, ...]:
    """The cycle of ``n_joints`` moteus servos (ids 1..n) on one FD bus, without a config."""
    joints = [JointSpec(f"J{k + 1}", "can", "moteus", "fd", k + 1) for k in range(n_joints)]
    return MoteusProtocol(joints).cycle_slots(1000.0)
