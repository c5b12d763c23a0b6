"""MIT mode's frames (the Mini-Cheetah protocol): Katz, CubeMars/T-Motor AK and DaMiao motors.

The pure codec, no I/O, no state (PROTOCOLS.md §1); :mod:`drivers.mit` is the protocol that
drives the joints of a bus with it. Facts and their sources:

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
import struct
from typing import NamedTuple

import numpy as np

from drivers.drive_protocol import DriveFault, FrameVerdict
from drivers.motor_models import MitRanges
from hil.errors import EncodeRangeError, FrameLengthError, ProtocolError

__all__ = ["f32", "float_to_uint", "uint_to_float", "decode_table", "reply_table", "clamped_uint",
           "torque_steps", "pack_fields", "unpack_fields", "pack_command", "unpack_command", "MitReply",
           "pack_reply", "unpack_reply", "register_read", "register_reply", "parse_register_reply",
           "SPECIAL_PREFIX", "ENABLE", "DISABLE", "SET_ZERO", "CLEAR_ERROR", "SPECIAL_FRAMES",
           "DAMIAO_REGISTER_ID", "REG_READ", "REG_WRITE", "REG_SAVE", "REG_REFRESH", "RID_TIMEOUT",
           "RID_CTRL_MODE", "RID_PMAX", "RID_VMAX", "RID_TMAX", "CTRL_MODE_MIT", "AK_ERRORS",
           "DAMIAO_DISABLED", "DAMIAO_ENABLED", "DAMIAO_ERRORS", "REPLY_LENGTHS"]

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
