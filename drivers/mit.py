"""MIT mode (the Mini-Cheetah protocol): Katz, CubeMars/T-Motor AK and DaMiao motors, pure torque.

Pure codec, no I/O (PROTOCOLS.md §1). Facts and their sources:

- Conversions: ``float_to_uint`` / ``uint_to_float`` of ``bgkatz/motorcontrol``
  ``Core/Src/math_ops.c``, reproduced in IEEE single precision as the firmware computes them
  (every ``float`` operation rounded to float32; the cast truncates toward zero). They truncate
  and do not clamp, so the host clamps every value to its range before packing: a value past
  its range would overflow into the neighbouring bit-field.
- Command (8 bytes, CAN ID = motor id), big-endian bit-fields ``p16 v12 kp12 kd12 t12``
  (``can.c`` ``unpack_cmd``). Pure torque: kp = kd = 0, p = v = 0 and the torque in t_ff, so
  the impedance is Hogan's law in the controller, not the drive's PD.
- Replies, one per received frame, sent *before* the frame is applied
  (``stm32f4xx_it.c``): Katz 6 bytes ``id p16 v12 t12`` on master id 0 (``can.c``
  ``pack_reply``); AK the same, 8 bytes on newer firmware with byte 6 the temperature [deg C]
  and byte 7 an error code (TMotorCANControl ``mit_can.py``); DaMiao 8 bytes on the motor's
  own master id, byte 0 = ERR << 4 | (id & 0xF), bytes 6-7 MOS and rotor temperatures
  (openarm_can ``dm_motor_control.cpp``, ``dm_motor_constants.hpp``).
- Special frames ``FF x7`` then FC enable, FD disable, FE set zero, FB clear error (DaMiao).
- DaMiao registers on ID 0x7FF: ``[id_lo, id_hi, op, rid, value u32/f32 LE]``, the answer on
  the master id with the same layout; PMAX, VMAX, TMAX are registers 21-23 (float32),
  CTRL_MODE register 10 (uint32, 1 = MIT).

The frames carry no counter or CRC beyond CAN's own: replies are checked by ID, length, the
motor id inside, and presence (one reply per command); a reply delayed past its cycle cannot be
told from a fresh one. Position wraps at ±P_MAX (not unwrapped here).
"""
from __future__ import annotations

import functools
import math
from bisect import bisect_right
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
from drivers.motor_models import MitRanges
from hil.errors import ConfigError, EncodeRangeError, FrameLengthError, ProtocolError

_F32 = struct.Struct("<f")
_F32_PACK, _F32_UNPACK = _F32.pack, _F32.unpack

SPECIAL_PREFIX = b"\xff" * 7
ENABLE = SPECIAL_PREFIX + b"\xfc"
DISABLE = SPECIAL_PREFIX + b"\xfd"
SET_ZERO = SPECIAL_PREFIX + b"\xfe"
CLEAR_ERROR = SPECIAL_PREFIX + b"\xfb"  # DaMiao: clears a latched fault (CommLoss)
SPECIAL_FRAMES = {ENABLE: "enable", DISABLE: "disable", SET_ZERO: "set_zero", CLEAR_ERROR: "clear_error"}

DAMIAO_REGISTER_ID = 0x7FF
REG_READ, REG_WRITE, REG_SAVE, REG_REFRESH = 0x33, 0x55, 0xAA, 0xCC
RID_TIMEOUT, RID_CTRL_MODE, RID_PMAX, RID_VMAX, RID_TMAX = 9, 10, 21, 22, 23
_UINT_RIDS = frozenset({7, 8, 9, 10, 13, 14, 15, 16, 35, 36})
CTRL_MODE_MIT = 1

# AK reply byte 7 (TMotorCANControl MIT_Params ERROR_CODES)
AK_ERRORS = {0: DriveFault.NONE, 1: DriveFault.OVER_TEMPERATURE, 2: DriveFault.OVER_CURRENT,
             3: DriveFault.OVER_VOLTAGE, 4: DriveFault.UNDER_VOLTAGE, 5: DriveFault.ENCODER,
             6: DriveFault.INTERNAL}  # 6: phase-current unbalance
# DaMiao ERR nibble (dm_motor_constants.hpp): 0 disabled, 1 enabled, >= 8 faults
DAMIAO_DISABLED, DAMIAO_ENABLED = 0x0, 0x1
DAMIAO_ERRORS = {0x8: DriveFault.OVER_VOLTAGE, 0x9: DriveFault.UNDER_VOLTAGE, 0xA: DriveFault.OVER_CURRENT,
                 0xB: DriveFault.OVER_TEMPERATURE, 0xC: DriveFault.OVER_TEMPERATURE,
                 0xD: DriveFault.COMM_LOSS, 0xE: DriveFault.OVERLOAD}
REPLY_LENGTHS = {"katz": (6,), "ak": (6, 8), "damiao": (8,)}


def f32(x: float) -> float:
    """``x`` rounded to IEEE single precision (a C ``float``)."""
    return _F32_UNPACK(_F32_PACK(x))[0]


_f32 = f32
_INF = math.inf
_OK = FrameVerdict.OK


def _same(a):
    return a


def float_to_uint(x: float, x_min: float, x_max: float, bits: int) -> int:
    """The Katz firmware's conversion (module doc), in float32: truncating, not clamping, so a
    value outside [x_min, x_max] gives a result outside 0..2^bits-1."""
    span = f32(f32(x_max) - f32(x_min))
    return int(f32(f32(f32(f32(x) - f32(x_min)) * float((1 << bits) - 1)) / span))


def uint_to_float(x_int: int, x_min: float, x_max: float, bits: int) -> float:
    """The Katz firmware's inverse conversion, in float32."""
    span = f32(f32(x_max) - f32(x_min))
    return f32(f32(f32(f32(float(x_int)) * span) / float((1 << bits) - 1)) + f32(x_min))


@functools.lru_cache(maxsize=64)
def decode_table(x_min: float, x_max: float, bits: int) -> tuple[float, ...]:
    """uint_to_float of every raw value 0..2^bits-1 (numpy float32, as the firmware): the decoder's
    look-up, exact and a tuple index per field."""
    n = 1 << bits
    lo, span = np.float32(x_min), np.float32(x_max) - np.float32(x_min)
    with np.errstate(over="ignore"):
        table = np.arange(n, dtype=np.float32) * span / np.float32(n - 1) + lo
    return tuple(table.astype(np.float64).tolist())


@functools.lru_cache(maxsize=64)
def reply_table(x_min: float, x_max: float, bits: int) -> tuple[float, ...]:
    """The value a reply's raw field stands for, every raw value 0..2^bits-1: the middle of the
    values the motor's float_to_uint sends as it. The firmware truncates, so uint_to_float's
    value (decode_table) is the lower end of that step: a motor at rest would report a velocity
    of minus half a step (-12 mrad/s at ±50 rad/s, 12 bits), which the damping turns into a
    standing force (B J times it: ~0.3 N with B = 30 N s/m on the 2-link arm). The top raw value
    is x_max's own (only a value clamped to x_max sends it)."""
    low = decode_table(x_min, x_max, bits)
    return tuple((a + b) / 2.0 for a, b in zip(low, low[1:])) + (low[-1],)


def clamped_uint(x: float, x_min: float, x_max: float, bits: int) -> int:
    """``x`` clamped to [x_min, x_max] and converted: always within 0..2^bits-1. NaN refused."""
    if not x == x:
        raise EncodeRangeError(f"MIT value {x!r}: not a number")
    return _clamped_encoder(x_min, x_max, bits)(x)


@functools.lru_cache(maxsize=64)
def _clamped_encoder(x_min: float, x_max: float, bits: int):
    """clamped_uint for one range, its constants rounded once (the same integers: the firmware's
    float_to_uint of a value clamped to the range, whose f32(x_min) and span do not change)."""
    lo, span, top = f32(x_min), f32(f32(x_max) - f32(x_min)), (1 << bits) - 1
    scale = float(top)

    def encode(x: float) -> int:
        x = x_min if x < x_min else x_max if x > x_max else x
        u = int(_f32(_f32(_f32(_f32(x) - lo) * scale) / span))
        return 0 if u < 0 else top if u > top else u
    return encode


@functools.lru_cache(maxsize=64)
def torque_steps(t_max: float, bits: int = 12) -> list[float]:
    """The steps of float_to_uint(x, -t_max, t_max, bits) over [-t_max, t_max]: for each k in
    1..2^bits-1 the smallest C float at which the firmware's result reaches k. Its result for a
    value x in the range is then the count of steps at or below f32(x) (``bisect_right``): each
    float32 operation of the conversion is monotonic, so the result is a staircase in f32(x).
    Found by bisection on the floats' order, every k at once, with numpy's float32 arithmetic
    (IEEE single precision, as the firmware's)."""
    lo32, hi32 = np.float32(-t_max), np.float32(t_max)
    span, scale = np.float32(hi32 - lo32), np.float32((1 << bits) - 1)

    def to_key(x32):  # the float32s in order, as integers
        b = np.asarray(x32, dtype=np.float32).view(np.int32).astype(np.int64)
        return np.where(b >= 0, b, -(b & 0x7FFFFFFF))

    def to_float(key):
        b = np.where(key >= 0, key, (-key) | 0x80000000).astype(np.uint32)
        return b.view(np.float32)

    def result(key):
        with np.errstate(over="ignore"):
            return (((to_float(key) - lo32) * scale) / span).astype(np.int64)

    k = np.arange(1, 1 << bits, dtype=np.int64)
    lo = np.full(k.shape, int(to_key(lo32)), dtype=np.int64)  # result(lo) = 0 < k
    hi = np.full(k.shape, int(to_key(hi32)), dtype=np.int64)  # result(hi) = 2^bits - 1 >= k
    if int(result(hi[:1])[0]) != (1 << bits) - 1:
        raise ValueError(f"torque_steps: the conversion of t_max = {t_max} is not the top value")
    while True:
        open_ = hi - lo > 1
        if not open_.any():
            break
        mid = (lo + hi) // 2
        up = result(mid) >= k
        hi = np.where(open_ & up, mid, hi)
        lo = np.where(open_ & ~up, mid, lo)
    return to_float(hi).astype(np.float64).tolist()


# --- frames -------------------------------------------------------------------------------------
def pack_fields(p: int, v: int, kp: int, kd: int, t: int) -> bytes:
    """The 8-byte command of raw fields (p 16 bits, the others 12), as ``unpack_cmd`` reads it."""
    return bytes((p >> 8, p & 0xFF, v >> 4, ((v & 0xF) << 4) | (kp >> 8), kp & 0xFF, kd >> 4,
                  ((kd & 0xF) << 4) | (t >> 8), t & 0xFF))


def unpack_fields(data: bytes) -> tuple[int, int, int, int, int]:
    """Raw (p, v, kp, kd, t) of an 8-byte command (``can.c`` ``unpack_cmd``)."""
    return ((data[0] << 8) | data[1], (data[2] << 4) | (data[3] >> 4), ((data[3] & 0xF) << 8) | data[4],
            (data[5] << 4) | (data[6] >> 4), ((data[6] & 0xF) << 8) | data[7])


def pack_command(r: MitRanges, p: float, v: float, kp: float, kd: float, t: float) -> bytes:
    """A full MIT command, every value clamped to its range first (device units: rad, rad/s,
    N m/rad, N m s/rad, N m)."""
    return pack_fields(clamped_uint(p, -r.p_max, r.p_max, 16), clamped_uint(v, -r.v_max, r.v_max, 12),
                       clamped_uint(kp, 0.0, r.kp_max, 12), clamped_uint(kd, 0.0, r.kd_max, 12),
                       clamped_uint(t, -r.t_max, r.t_max, 12))


def unpack_command(r: MitRanges, data: bytes) -> tuple[float, float, float, float, float]:
    """(p, v, kp, kd, t) as the firmware reads an 8-byte command (the twins' side)."""
    if len(data) != 8:
        raise FrameLengthError(f"MIT command has {len(data)} data bytes, must be 8")
    p, v, kp, kd, t = unpack_fields(data)
    # (decode_table: uint_to_float of every raw value, looked up)
    return (decode_table(-r.p_max, r.p_max, 16)[p], decode_table(-r.v_max, r.v_max, 12)[v],
            decode_table(0.0, r.kp_max, 12)[kp], decode_table(0.0, r.kd_max, 12)[kd],
            decode_table(-r.t_max, r.t_max, 12)[t])


class MitReply(NamedTuple):
    """A decoded reply, device units. motor_id: byte 0 (Katz, AK) or its low nibble (DaMiao).
    error: AK's byte 7 or DaMiao's ERR nibble (0 if the frame has none). temperature_motor,
    temperature_driver [deg C]: NaN where the frame has none."""

    motor_id: int
    p: float
    v: float
    t: float
    temperature_motor: float
    temperature_driver: float
    error: int


def pack_reply(variant: str, r: MitRanges, motor_id: int, p: float, v: float, t: float,
               temperature_motor: float = 0.0, temperature_driver: float = 0.0, error: int = 0,
               length: int | None = None) -> bytes:
    """A reply as the motor sends it (``pack_reply``; the twins' side), clamped like a command.
    length: 6 or 8 for AK (default 8)."""
    pi, vi, ti = (clamped_uint(p, -r.p_max, r.p_max, 16), clamped_uint(v, -r.v_max, r.v_max, 12),
                  clamped_uint(t, -r.t_max, r.t_max, 12))
    b0 = ((error & 0xF) << 4) | (motor_id & 0xF) if variant == "damiao" else motor_id & 0xFF
    body = bytes((b0, pi >> 8, pi & 0xFF, vi >> 4, ((vi & 0xF) << 4) | (ti >> 8), ti & 0xFF))
    n = length or (6 if variant == "katz" else 8)
    if n not in REPLY_LENGTHS[variant]:
        raise ProtocolError(f"a {variant} reply has {REPLY_LENGTHS[variant]} bytes, not {n}")
    if n == 6:
        return body
    deg = lambda x: int(min(max(round(x), 0), 255))  # noqa: E731 - uint8 deg C
    if variant == "damiao":
        return body + bytes((deg(temperature_driver), deg(temperature_motor)))
    return body + bytes((deg(temperature_motor), error & 0xFF))


def unpack_reply(variant: str, r: MitRanges, data: bytes) -> MitReply:
    """Decode a reply, each value at the middle of its step (reply_table); FrameLengthError for
    a length the variant does not send."""
    if len(data) not in REPLY_LENGTHS[variant]:
        raise FrameLengthError(f"a {variant} MIT reply has {REPLY_LENGTHS[variant]} data bytes, got {len(data)}")
    p = reply_table(-r.p_max, r.p_max, 16)[(data[1] << 8) | data[2]]
    v = reply_table(-r.v_max, r.v_max, 12)[(data[3] << 4) | (data[4] >> 4)]
    t = reply_table(-r.t_max, r.t_max, 12)[((data[4] & 0xF) << 8) | data[5]]
    nan = math.nan
    if variant == "damiao":
        return MitReply(data[0] & 0xF, p, v, t, float(data[7]), float(data[6]), data[0] >> 4)
    if len(data) == 8:
        return MitReply(data[0], p, v, t, float(data[6]), nan, data[7])
    return MitReply(data[0], p, v, t, nan, nan, 0)


def register_read(can_id: int, rid: int) -> tuple[int, bytes]:
    """DaMiao: read register ``rid`` of motor ``can_id`` (answered on its master id)."""
    return DAMIAO_REGISTER_ID, bytes((can_id & 0xFF, (can_id >> 8) & 0xFF, REG_READ, rid, 0, 0, 0, 0))


def register_reply(can_id: int, rid: int, value: float | int, op: int = REG_READ) -> bytes:
    """DaMiao: a register answer as the motor sends it (the twins' side)."""
    raw = struct.pack("<I", int(value)) if rid in _UINT_RIDS else struct.pack("<f", value)
    return bytes((can_id & 0xFF, (can_id >> 8) & 0xFF, op, rid)) + raw


def parse_register_reply(data: bytes, can_id: int) -> tuple[int, float | int] | None:
    """(rid, value) if ``data`` is a register answer of motor ``can_id``, else None. A state frame
    shares the master id; an answer is told by its first bytes (the motor's id, then a register
    op), so the codec only looks for answers while a bring-up read is outstanding."""
    if len(data) != 8 or data[0] != can_id & 0xFF or data[1] != (can_id >> 8) & 0xFF \
            or data[2] not in (REG_READ, REG_WRITE):
        return None
    rid = data[3]
    value = struct.unpack_from("<I" if rid in _UINT_RIDS else "<f", data, 4)[0]
    return rid, value


# --- the protocol -------------------------------------------------------------------------------
class MitProtocol:
    """The MIT-mode joints of one bus (one variant per bus is not required: each joint has its
    own). Command-reply (:mod:`drivers.drive_protocol`): every command frame asks one reply,
    read in the next cycle. Not thread-safe."""

    name = "mit"
    pattern = ExchangePattern.COMMAND_REPLY

    def __init__(self, joints: Sequence[JointSpec]):
        joints = tuple(joints)
        if not joints:
            raise ConfigError("MitProtocol: no joints")
        for j in joints:
            if j.protocol != "mit" or j.ranges is None:
                raise ConfigError(f"joint {j.name}: protocol {j.protocol!r} is not 'mit'")
        self.joints = joints
        self.n_joints = n = len(joints)
        self._ranges = [j.ranges for j in joints]
        self._zero = [self._zero_fields(r) for r in self._ranges]
        self._t_enc = [self._torque_constants(r) for r in self._ranges]
        # Replies: DaMiao by its own master id; Katz and AK share a master id, told by byte 0
        self._route: dict[int, dict[int, int] | int] = {}
        for i, j in enumerate(joints):
            if j.variant == "damiao":
                if j.reply_id in self._route:
                    raise ConfigError(f"joint {j.name}: reply_id 0x{j.reply_id:X} is another joint's")
                self._route[j.reply_id] = i
            else:
                shared = self._route.setdefault(j.reply_id, {})
                if not isinstance(shared, dict):
                    raise ConfigError(f"joint {j.name}: reply_id 0x{j.reply_id:X} is a DaMiao motor's master id")
                if (j.command_id & 0xFF) in shared:
                    raise ConfigError(f"joint {j.name}: two motors answer with id {j.command_id} on "
                                      f"master id 0x{j.reply_id:X}")
                shared[j.command_id & 0xFF] = i
        self.q, self.dq, self.tau = np.zeros(n), np.zeros(n), np.full(n, math.nan)
        self.t_motor, self.t_driver = np.full(n, math.nan), np.full(n, math.nan)
        # (a float stored through a memoryview costs half numpy's item assignment)
        self._qv, self._dqv, self._tauv = memoryview(self.q), memoryview(self.dq), memoryview(self.tau)
        self._tmv, self._tdv = memoryview(self.t_motor), memoryview(self.t_driver)
        self.state = [DriveState.BOOT] * n
        self.fault = [DriveFault.NONE] * n
        self.vendor_fault = [0] * n
        self.last_rx_s = [-math.inf] * n
        self.registers: list[dict[int, float | int]] = [{} for _ in range(n)]
        self._awaiting = [False] * n  # a command went out, its reply has not come
        self._fresh = [False] * n
        self._status = [FrameVerdict.MISSING] * n
        self._pending_special = [None] * n  # the special frame whose reply settles the state
        self._reading_registers = False
        self._rejected = self._foreign = 0
        self._all_true, self._all_false, self._all_missing = [True] * n, [False] * n, [FrameVerdict.MISSING] * n
        self._last_error = [-1] * n  # the error code of each joint's last reply (-1: none yet)
        self._steady: list = [None] * n  # the state _state_from left (None: call it again)
        self._dec = [self._tables(r) for r in self._ranges]
        self._frame_heads = [self._head(i) for i in range(n)]
        self._units = [self._unit_constants(j) for j in joints]

    @staticmethod
    def _torque_constants(r: MitRanges) -> tuple[float, list[float]]:
        """(t_max, the steps of the torque field's conversion: torque_steps)."""
        return r.t_max, torque_steps(r.t_max)

    def _head(self, i: int) -> tuple[int, bytes, int]:
        """(ID, the first six bytes, byte 6's high nibble) of joint i's pure-torque command: p = v =
        kp = kd = 0, only the 12-bit torque changes (pack_fields' layout)."""
        p, v, kp, kd = self._zero[i]
        return (self.joints[i].command_id, bytes((p >> 8, p & 0xFF, v >> 4, ((v & 0xF) << 4) | (kp >> 8),
                                                  kp & 0xFF, kd >> 4)), (kd & 0xF) << 4)

    @staticmethod
    def _tables(r: MitRanges) -> tuple:
        """The decode tables of a reply's p, v and t (unpack_reply's: reply_table)."""
        return (reply_table(-r.p_max, r.p_max, 16), reply_table(-r.v_max, r.v_max, 12),
                reply_table(-r.t_max, r.t_max, 12))

    @staticmethod
    def _unit_constants(j: JointSpec) -> tuple[int, float, float]:
        """(direction, the gear ratio on the device's side (1 at the output), zero offset)."""
        return j.direction, j.gear_ratio if j.reports == "motor" else 1.0, j.zero_offset_rad

    @staticmethod
    def _zero_fields(r: MitRanges) -> tuple[int, int, int, int]:
        """Raw p, v, kp, kd of a pure-torque command: p = v = 0, kp = kd = 0."""
        return (clamped_uint(0.0, -r.p_max, r.p_max, 16), clamped_uint(0.0, -r.v_max, r.v_max, 12),
                clamped_uint(0.0, 0.0, r.kp_max, 12), clamped_uint(0.0, 0.0, r.kd_max, 12))

    # --- ids ------------------------------------------------------------------------------------
    def tx_ids(self) -> frozenset[int]:
        ids = {j.command_id for j in self.joints}
        if any(j.variant == "damiao" for j in self.joints):
            ids.add(DAMIAO_REGISTER_ID)
        return frozenset(ids)

    def rx_ids(self) -> frozenset[int]:
        return frozenset(self._route)

    # --- codec: commands ------------------------------------------------------------------------
    def torque_frame(self, i: int, tau_nm: float) -> tuple[int, bytes]:
        """Joint ``i``'s pure-torque command for ``tau_nm`` [N m] at the joint (clamped to ±T_MAX
        at the device)."""
        if not math.isfinite(tau_nm):
            raise EncodeRangeError(f"joint {self.joints[i].name}: torque {tau_nm!r} is not finite")
        (t_max, steps), (ident, head, last) = self._t_enc[i], self._frame_heads[i]
        t = self.joints[i].torque_to_device(tau_nm)
        t = -t_max if t < -t_max else t_max if t > t_max else t
        u = bisect_right(steps, _f32(t))  # float_to_uint of the clamped value (torque_steps)
        return ident, head + bytes((last | (u >> 8), u & 0xFF))

    def command_frames(self, torques_nm: Sequence[float], torque_on: bool) -> list[tuple[int, bytes]]:
        tau = torques_nm.tolist() if isinstance(torques_nm, np.ndarray) else list(torques_nm)
        if len(tau) != self.n_joints:
            raise ProtocolError(f"command_frames: {len(tau)} torques for {self.n_joints} joints")
        if not torque_on:
            tau = [0.0] * self.n_joints
        out = []
        f32, bisect = _f32, bisect_right
        for t, j, (t_max, steps), (ident, head, last) in zip(tau, self.joints, self._t_enc, self._frame_heads):
            if not (-_INF < t < _INF):  # (not finite; a NaN fails the test too)
                raise EncodeRangeError(f"joint {j.name}: torque {t!r} is not finite")
            d = j.direction * t / (j.gear_ratio if j.reports == "motor" else 1.0)  # JointSpec.torque_to_device
            d = -t_max if d < -t_max else t_max if d > t_max else d
            u = bisect(steps, f32(d))
            out.append((ident, head + bytes((last | (u >> 8), u & 0xFF))))
        self._new_round()
        return out

    def _new_round(self) -> None:
        """Commands went out: each joint now waits for its one reply."""
        # (in place: the fast feeds hold these lists)
        self._awaiting[:] = self._all_true
        self._fresh[:] = self._all_false
        self._status[:] = self._all_missing

    def _special(self, frame: bytes) -> list[tuple[int, bytes]]:
        self._new_round()
        for i in range(self.n_joints):
            self._pending_special[i] = frame
        return [(j.command_id, frame) for j in self.joints]

    def enable_frames(self) -> list[tuple[int, bytes]]:
        return self._special(ENABLE)

    def disable_frames(self) -> list[tuple[int, bytes]]:
        return self._special(DISABLE)

    def clear_fault_frames(self) -> list[tuple[int, bytes]]:
        """DaMiao: FB; Katz and AK have no clear: disable, then enable again."""
        out = []
        for i, j in enumerate(self.joints):
            frames = [CLEAR_ERROR] if j.variant == "damiao" else [DISABLE, ENABLE]
            out += [(j.command_id, f) for f in frames]
            self._pending_special[i] = frames[-1]
            self._awaiting[i] = True
        return out

    def zero_frames(self, i: int) -> list[tuple[int, bytes]]:
        """Set joint ``i``'s present position as the motor's zero (``hil drive ... zero`` only:
        it moves the joint's calibration; AK motors then stay silent for about a second)."""
        self._pending_special[i] = SET_ZERO
        self._awaiting[i] = True
        return [(self.joints[i].command_id, SET_ZERO)]

    def keepalive_frames(self, now_s: float) -> list[tuple[int, bytes]]:
        """A zero-torque command to every joint: it feeds the drives' timeouts and asks a reply."""
        return self.command_frames([0.0] * self.n_joints, False)

    def register_reads(self) -> list[tuple[int, bytes]]:
        """DaMiao: read CTRL_MODE, PMAX, VMAX, TMAX of every DaMiao joint."""
        self._reading_registers = True
        return [register_read(j.command_id, rid) for j in self.joints if j.variant == "damiao"
                for rid in (RID_CTRL_MODE, RID_PMAX, RID_VMAX, RID_TMAX)]

    # --- bring-up and shut-down -----------------------------------------------------------------
    def bringup(self) -> tuple[Step, ...]:
        steps = []
        if any(j.variant == "damiao" for j in self.joints):
            steps.append(Step("read the DaMiao ranges and control mode (registers 10, 21-23)",
                              self.register_reads, Until.RANGES_READ, 0.5))
        # A zero command first: it reads each motor's position with torque off and overwrites any
        # command the motor kept (else it would act at enable: a kick)
        steps.append(Step("zero-torque command (presence, position)", lambda: self.keepalive_frames(0.0),
                          Until.ANSWERED, 0.5))
        steps.append(Step("enable (FF x7 FC)", self.enable_frames, Until.ENABLED, 0.5))
        return tuple(steps)

    def shutdown(self) -> tuple[Step, ...]:
        return (Step("zero-torque command", lambda: self.keepalive_frames(0.0), Until.ANSWERED, 0.1,
                     required=False),
                Step("disable (FF x7 FD)", self.disable_frames, Until.DISABLED, 0.2, required=False))

    def waiting_for(self, until: Until, since_s: float) -> list[str]:
        names = [j.name for j in self.joints]
        if until is Until.ANSWERED or until is Until.PRESENT:
            return [names[i] for i in range(self.n_joints) if self.last_rx_s[i] < since_s]
        if until is Until.ENABLED:
            return [names[i] for i in range(self.n_joints) if self.state[i] is not DriveState.ENABLED]
        if until is Until.DISABLED:
            return [names[i] for i in range(self.n_joints) if self.state[i] is DriveState.ENABLED]
        if until is Until.RANGES_READ:
            need = {RID_CTRL_MODE, RID_PMAX, RID_VMAX, RID_TMAX}
            return [names[i] for i, j in enumerate(self.joints)
                    if j.variant == "damiao" and not need <= set(self.registers[i])]
        return []

    def adopt_registers(self) -> list[str]:
        """After the DaMiao register reads: use each motor's own PMAX, VMAX, TMAX for scaling.
        Returns a note per joint whose ranges differ from its config; raises StartupError-worthy
        ConfigError for a motor not in MIT mode (it would misread every frame)."""
        notes = []
        for i, j in enumerate(self.joints):
            reg = self.registers[i]
            if j.variant != "damiao" or not reg:
                continue
            if reg.get(RID_CTRL_MODE) != CTRL_MODE_MIT:
                raise ConfigError(f"joint {j.name}: DaMiao CTRL_MODE is {reg.get(RID_CTRL_MODE)}, not 1 (MIT); "
                                  "set it (register 10) before running")
            got = (float(reg[RID_PMAX]), float(reg[RID_VMAX]), float(reg[RID_TMAX]))
            if not all(math.isfinite(x) and x > 0 for x in got):
                raise ConfigError(f"joint {j.name}: DaMiao PMAX, VMAX, TMAX read as {got}")
            r = self._ranges[i]
            if got != (r.p_max, r.v_max, r.t_max):
                notes.append(f"joint {j.name}: the motor's PMAX, VMAX, TMAX are {got}; the config said "
                             f"{(r.p_max, r.v_max, r.t_max)}; using the motor's")
                self._ranges[i] = r._replace(p_max=got[0], v_max=got[1], t_max=got[2])
                self._zero[i] = self._zero_fields(self._ranges[i])
                self._t_enc[i] = self._torque_constants(self._ranges[i])
                self._dec[i] = self._tables(self._ranges[i])
                self._frame_heads[i] = self._head(i)
        self._reading_registers = False
        return notes

    @property
    def ranges(self) -> tuple[MitRanges, ...]:
        return tuple(self._ranges)

    # --- codec: replies -------------------------------------------------------------------------
    def begin_cycle(self, now_s: float) -> list[tuple[int, bytes]]:
        """Nothing to send: the replies read this cycle answer the last cycle's commands (a
        round opens at :meth:`command_frames`, so replies fed before this call count too)."""
        return []

    @property
    def complete(self) -> bool:
        return not any(self._awaiting)

    def _reject(self, i: int | None, verdict: FrameVerdict) -> FrameVerdict:
        self._rejected += 1
        if i is not None and not self._fresh[i]:
            self._status[i] = verdict
        return verdict

    def feed(self, frame_id: int, data: bytes, t_s: float) -> FrameVerdict | None:
        route = self._route.get(frame_id)
        if route is None:
            self._foreign += 1
            return None
        if isinstance(route, dict):
            if not data:
                return self._reject(None, FrameVerdict.BAD_LENGTH)
            i = route.get(data[0])
            if i is None:  # a motor id this bus does not drive
                return self._reject(None, FrameVerdict.BAD_VALUE)
        else:
            i = route
        j = self.joints[i]
        if self._reading_registers and j.variant == "damiao":
            reg = parse_register_reply(data, j.command_id)
            if reg is not None:
                self.registers[i][reg[0]] = reg[1]
                self.last_rx_s[i] = t_s
                return FrameVerdict.OK
        if len(data) not in REPLY_LENGTHS[j.variant]:
            return self._reject(i, FrameVerdict.BAD_LENGTH)
        damiao = j.variant == "damiao"
        if damiao and data[0] & 0xF != j.command_id & 0xF:
            return self._reject(i, FrameVerdict.BAD_VALUE)
        if not self._awaiting[i]:
            return self._reject(i, FrameVerdict.UNSOLICITED)
        self._awaiting[i] = False
        # unpack_reply's values, by its tables (self._dec), in the joint's units: JointSpec's
        # conversions written out, in their order of operations (the same floats)
        ptab, vtab, ttab = self._dec[i]
        d, g, z = self._units[i]
        self._qv[i] = d * (ptab[(data[1] << 8) | data[2]] / g - z)
        self._dqv[i] = d * vtab[(data[3] << 4) | (data[4] >> 4)] / g
        self._tauv[i] = d * ttab[((data[4] & 0xF) << 8) | data[5]] * g
        if damiao:
            self._tmv[i], self._tdv[i] = float(data[7]), float(data[6])
            error = data[0] >> 4
        elif len(data) == 8:
            self._tmv[i] = float(data[6])
            error = data[7]
        else:
            error = 0
        self.last_rx_s[i] = t_s
        if error != self._last_error[i] or self._pending_special[i] is not None or self.state[i] is not \
                self._steady[i]:
            self._state_from(i, j, error)
            self._last_error[i] = error
        self._fresh[i] = True
        self._status[i] = _OK
        return _OK

    def feeds(self) -> dict:
        """{reply ID: fn(data, t_s) -> FrameVerdict}: :meth:`feed` for each reply ID, made for the
        common case (a reply awaited, of the right length and motor id, with the same error code
        and no special frame pending: only the values change), which it takes with every
        constant bound; any other frame it hands to :meth:`feed`. Make them again after
        :meth:`adopt_registers` (the ranges, hence the tables, may change)."""
        out = {}
        for fid, route in self._route.items():
            if isinstance(route, dict):
                joints = {mid: self._fast_feed(i) for mid, i in route.items()}
                out[fid] = self._shared_feed(fid, joints)
            else:
                out[fid] = self._fast_feed(route, fid)
        return out

    def _shared_feed(self, fid: int, joints: dict):
        slow, get = self.feed, joints.get

        def feed_shared(data, t_s):  # Katz / AK: the motors of a master id told apart by byte 0
            f = get(data[0]) if data else None
            return f(data, t_s) if f is not None else slow(fid, data, t_s)
        return feed_shared

    def _fast_feed(self, i: int, fid: int | None = None):
        j = self.joints[i]
        fid = j.reply_id if fid is None else fid
        damiao, lengths = j.variant == "damiao", REPLY_LENGTHS[j.variant]
        mid = j.command_id & 0xF
        ptab, vtab, ttab = self._dec[i]
        d, g, z = self._units[i]
        awaiting, fresh, status, last_rx = self._awaiting, self._fresh, self._status, self.last_rx_s
        last_error, pending, state, steady = self._last_error, self._pending_special, self.state, self._steady
        qv, dqv, tauv, tmv, tdv = self._qv, self._dqv, self._tauv, self._tmv, self._tdv
        slow, this = self.feed, self

        def feed_joint(data, t_s):
            n = len(data)
            if n not in lengths or this._reading_registers or not awaiting[i]:
                return slow(fid, data, t_s)
            b0 = data[0]
            if damiao:
                if b0 & 0xF != mid:
                    return slow(fid, data, t_s)
                error = b0 >> 4
            else:
                error = data[7] if n == 8 else 0
            if error != last_error[i] or pending[i] is not None or state[i] is not steady[i]:
                return slow(fid, data, t_s)
            awaiting[i] = False
            qv[i] = d * (ptab[(data[1] << 8) | data[2]] / g - z)  # (feed's conversions, the same floats)
            dqv[i] = d * vtab[(data[3] << 4) | (data[4] >> 4)] / g
            tauv[i] = d * ttab[((data[4] & 0xF) << 8) | data[5]] * g
            if damiao:
                tmv[i], tdv[i] = float(data[7]), float(data[6])
            elif n == 8:
                tmv[i] = float(data[6])
            last_rx[i] = t_s
            fresh[i] = True
            status[i] = _OK
            return _OK
        return feed_joint

    def _state_from(self, i: int, j: JointSpec, error: int) -> None:
        """The drive's state from a reply's error code (AK byte 7, DaMiao's ERR nibble; 0 none):
        DaMiao says it (ERR nibble); Katz and AK do not, so it follows the special frame this
        reply answers (the reply is sent before the frame is applied, so the frame has taken
        effect once it is answered), and AK's error code faults it. ``_steady`` is the state a
        reply with the same error and no special frame leaves (feed skips this call then)."""
        special, self._pending_special[i] = self._pending_special[i], None
        self._steady[i] = None
        if j.variant == "damiao":
            err = error
            self.vendor_fault[i] = err if err >= 0x8 else 0
            if err == DAMIAO_ENABLED:
                self.state[i], self.fault[i] = DriveState.ENABLED, DriveFault.NONE
            elif err == DAMIAO_DISABLED:
                self.state[i], self.fault[i] = DriveState.DISABLED, DriveFault.NONE
            else:
                self.state[i] = DriveState.FAULT
                self.fault[i] = DAMIAO_ERRORS.get(err, DriveFault.INTERNAL)
            self._steady[i] = self.state[i]
            return
        if error:
            self.state[i], self.vendor_fault[i] = DriveState.FAULT, error
            self.fault[i] = AK_ERRORS.get(error, DriveFault.INTERNAL)
            self._steady[i] = self.state[i]
            return
        self.vendor_fault[i], self.fault[i] = 0, DriveFault.NONE
        if special == ENABLE:
            self.state[i] = DriveState.ENABLED
        elif special == DISABLE:
            self.state[i] = DriveState.DISABLED
        elif self.state[i] is DriveState.BOOT or self.state[i] is DriveState.FAULT:
            self.state[i] = DriveState.DISABLED
        self._steady[i] = self.state[i]

    def finish(self, now_s: float, views: bool = False) -> DriveReplies:
        """Close the cycle: a joint whose last command got no reply is MISSING. Counts of
        rejected and foreign frames are those since the last finish. ``views``: the arrays are
        this protocol's own, rewritten by the next replies (for a caller that copies them out
        at once, as the loop does)."""
        c = _same if views else np.copy
        out = DriveReplies(c(self.q), c(self.dq), c(self.tau), c(self.t_motor),
                           c(self.t_driver), tuple(self.state), tuple(self.fault),
                           tuple(self.vendor_fault), tuple(self._fresh), tuple(self._status),
                           tuple([now_s - t for t in self.last_rx_s]), self._rejected,
                           self._fresh.count(False), self._foreign)
        # the round is judged: a reply still to come is late (UNSOLICITED), a second finish
        # without a command in between has nothing fresh
        self._awaiting[:] = self._all_false
        self._fresh[:] = self._all_false
        self._status[:] = self._all_missing
        self._rejected = self._foreign = 0
        return out

    # --- bus load -------------------------------------------------------------------------------
    def cycle_slots(self, rate_hz: float) -> tuple[FrameSlot, ...]:
        """Per joint and cycle: its 8-byte command and its reply (6 or 8 bytes)."""
        out = []
        for j in self.joints:
            n_reply = 6 if j.variant == "katz" else 8
            out.append(FrameSlot(j.command_id, f"{j.name} command", 8, 1.0))
            out.append(FrameSlot(j.reply_id, f"{j.name} reply", n_reply, 1.0))
        return tuple(out)


def mit_slots(n_joints: int, reply_bytes: int = 8) -> tuple[FrameSlot, ...]:
    """The cycle of ``n_joints`` MIT joints on one bus, without a config (``hil analyze
    bus-load``): an 8-byte command and a ``reply_bytes`` (6 Katz, 8 AK/DaMiao) reply each."""
    out = []
    for k in range(n_joints):
        out += [FrameSlot(k + 1, f"J{k + 1} command", 8, 1.0), FrameSlot(0x11 + k, f"J{k + 1} reply", reply_bytes, 1.0)]
    return tuple(out)
