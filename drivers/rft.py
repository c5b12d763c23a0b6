"""Robotous RFT force/torque sensors on CAN (RFT40, RFT60, RFT80 ...). Pure codec, no I/O.

Facts (PROTOCOLS.md §5.1) from ``ROBOTOUS/Sample-Source_RFT-Series_v1.0``
``RFT_IF_PACKET_Rev1.2.{h,cpp}``, the RFT manual (§3.3) and CORC's ``RobotousRFT.cpp``:

- classic CAN, 11-bit IDs, 1 Mbit/s, 8-byte frames; the sensor receives on 0x64 and answers on
  two IDs, 0x01 (data bytes 0..7) and 0x02 (8..15); all three settable (CMD_SET_ID);
- a command is ``[command id, parameters..., 0...]``; a response is 16 bytes over the two frames:
  byte 0 the command it answers; for F/T (0x0A once, 0x0B streamed) bytes 1..12 Fx, Fy, Fz, Tx,
  Ty, Tz int16 big-endian, force = raw / 50 N, torque = raw / 2000 N m (the default dividers:
  some models differ, so they are configurable), byte 13 the overload bits (Fx 0x20, Fy 0x10,
  Fz 0x08, Tx 0x04, Ty 0x02, Tz 0x01), 14..15 reserved; for a set command byte 1 the result
  and byte 2 the error (0 none, 1 unsupported, 2 range, 3 EEPROM);
- settings only while streaming is stopped (the bias excepted); stop (0x0C) is not answered;
- defaults: filter off, 200 Hz output.

The frames carry no counter or CRC beyond CAN's own: a sample is its frame 1 then its frame 2,
each checked by length and the answered command; the latest sample is used, judged by age.
"""
from __future__ import annotations

import enum
import math
import struct

import numpy as np

from drivers.bus_load import FrameSlot
from drivers.drive_protocol import FrameVerdict, Step, Until
from drivers.ft_device import FtReading, FtStatus
from hil.errors import ConfigError, ProtocolError

DEFAULT_RX_ID, DEFAULT_TX_ID1, DEFAULT_TX_ID2 = 0x64, 0x01, 0x02
FORCE_DIVIDER, TORQUE_DIVIDER = 50.0, 2000.0
_SIX = struct.Struct(">6h")


class Command(enum.IntEnum):
    GET_PRODUCT_NAME = 1
    GET_SERIAL = 2
    GET_FW_VER = 3
    SET_ID = 4
    GET_ID = 5
    GET_BAUD = 7
    SET_FILTER = 8
    GET_FILTER = 9
    FT_ONCE = 10
    FT_CONT = 11
    FT_CONT_STOP = 12
    SET_OUTPUT_RATE = 15
    GET_OUTPUT_RATE = 16
    SET_BIAS = 17
    GET_OVERLOAD_COUNT = 18


# output rate [Hz] -> SET_OUTPUT_RATE code (code 6 is 300 Hz in the header, 333 in the Python
# sample: refused here until checked on a sensor)
OUTPUT_RATES = {10: 1, 20: 2, 50: 3, 100: 4, 200: 5, 500: 7, 1000: 8}
# first-order low-pass cutoff [Hz] -> SET_FILTER code (type 1)
FILTER_CUTOFFS = {1: 1, 2: 2, 3: 3, 5: 4, 10: 5, 20: 6, 30: 7, 40: 8, 50: 9, 100: 10, 150: 11, 200: 12,
                  300: 13, 500: 14}
OVERLOAD_BITS = (0x20, 0x10, 0x08, 0x04, 0x02, 0x01)  # Fx, Fy, Fz, Tx, Ty, Tz
SET_ERRORS = {0: "none", 1: "unsupported", 2: "out of range", 3: "EEPROM"}


def command(cmd: int, *params: int) -> bytes:
    """An 8-byte command: the id, its parameters, zero padding."""
    if len(params) > 7 or not all(0 <= p <= 0xFF for p in params):
        raise ProtocolError(f"RFT command {cmd}: parameters {params} must be at most 7 bytes")
    return bytes((int(cmd), *params)) + bytes(7 - len(params))


def set_filter(cutoff_hz: float | None) -> bytes:
    """First-order low-pass at ``cutoff_hz`` (one of FILTER_CUTOFFS), or off (None)."""
    if cutoff_hz is None:
        return command(Command.SET_FILTER, 0, 0)
    code = FILTER_CUTOFFS.get(cutoff_hz)
    if code is None:
        raise ConfigError(f"RFT filter cutoff {cutoff_hz!r} Hz: allowed are {sorted(FILTER_CUTOFFS)} (or none)")
    return command(Command.SET_FILTER, 1, code)


def set_output_rate(rate_hz: float) -> bytes:
    code = OUTPUT_RATES.get(rate_hz)
    if code is None:
        raise ConfigError(f"RFT output rate {rate_hz!r} Hz: allowed are {sorted(OUTPUT_RATES)}")
    return command(Command.SET_OUTPUT_RATE, code)


def set_bias(on: bool) -> bytes:
    """Software tare: on, the sensor subtracts what it reads now from every later sample."""
    return command(Command.SET_BIAS, 1 if on else 0)


def encode_ft(raw: tuple[int, ...], overload: int = 0, answer: int = Command.FT_CONT) -> tuple[bytes, bytes]:
    """The two frames of an F/T response from raw int16 counts (the twin's side)."""
    data = bytes((int(answer),)) + _SIX.pack(*raw) + bytes((overload & 0x3F, 0, 0))
    return data[:8], data[8:]


def decode_ft(frame1: bytes, frame2: bytes, force_divider: float = FORCE_DIVIDER,
              torque_divider: float = TORQUE_DIVIDER) -> tuple[np.ndarray, int, tuple[int, ...]]:
    """(wrench (6,) [N, N m], overload bits, raw counts) of an F/T response's two frames."""
    data = bytes(frame1) + bytes(frame2)
    if len(frame1) != 8 or len(frame2) != 8:
        raise ProtocolError(f"RFT response frames have {len(frame1)} and {len(frame2)} bytes, must be 8 and 8")
    raw = _SIX.unpack_from(data, 1)
    w = np.array(raw, dtype=float)
    w[:3] /= force_divider
    w[3:] /= torque_divider
    return w, data[13] & 0x3F, raw


class RftSensor:
    """One Robotous RFT on one bus (an :class:`~drivers.ft_device.FtDevice`), streamed.

    output_rate_hz: its output rate (one of OUTPUT_RATES); filter_cutoff_hz: its low-pass (one
    of FILTER_CUTOFFS, None off); tare: bias at bring-up; max_age_s: a sample older than this is
    STALE (default two output periods). Not thread-safe."""

    name = "rft"

    def __init__(self, rx_id: int = DEFAULT_RX_ID, tx_id1: int = DEFAULT_TX_ID1, tx_id2: int = DEFAULT_TX_ID2,
                 output_rate_hz: int = 1000, filter_cutoff_hz: float | None = None, tare: bool = True,
                 force_divider: float = FORCE_DIVIDER, torque_divider: float = TORQUE_DIVIDER,
                 max_age_s: float | None = None):
        ids = (rx_id, tx_id1, tx_id2)
        if len(set(ids)) != 3 or not all(0 <= i <= 0x7FF for i in ids):
            raise ConfigError(f"RFT ids {ids}: three different 11-bit ids (receive, transmit 1, transmit 2)")
        if not (force_divider > 0 and torque_divider > 0):
            raise ConfigError(f"RFT dividers {force_divider}, {torque_divider}: must be > 0")
        self._rate_frame = set_output_rate(output_rate_hz)
        self._filter_frame = set_filter(filter_cutoff_hz)
        self.rx_id, self.tx_id1, self.tx_id2 = ids
        self.output_rate_hz = output_rate_hz
        self.tare = tare
        self.force_divider, self.torque_divider = force_divider, torque_divider
        self.max_age_s = 2.0 / output_rate_hz if max_age_s is None else max_age_s
        self.wrench = np.zeros(6)
        self.raw: tuple[int, ...] = (0,) * 6
        self.overload = 0
        self.sample_t = -math.inf
        self.answers: dict[int, tuple[int, int, float]] = {}  # set command -> (result, error, time)
        self._first: tuple[bytes, float] | None = None
        self._asked: int | None = None  # the set command a bring-up step waits on
        self._rejected = self._foreign = 0

    def tx_ids(self) -> frozenset[int]:
        return frozenset((self.rx_id,))

    def rx_ids(self) -> frozenset[int]:
        return frozenset((self.tx_id1, self.tx_id2))

    # --- commands -------------------------------------------------------------------------------
    def start_frames(self) -> list[tuple[int, bytes]]:
        return [(self.rx_id, command(Command.FT_CONT))]

    def stop_frames(self) -> list[tuple[int, bytes]]:
        return [(self.rx_id, command(Command.FT_CONT_STOP))]

    def bias_frames(self, on: bool = True) -> list[tuple[int, bytes]]:
        """Tare (works while streaming)."""
        return [(self.rx_id, set_bias(on))]

    def _ask(self, frame: bytes) -> list[tuple[int, bytes]]:
        self._asked = frame[0]
        return [(self.rx_id, frame)]

    def bringup(self) -> tuple[Step, ...]:
        """Stop, filter, output rate (each waits for its answer without error), start (waits for a
        sample), then the tare if asked (the bias works while streaming)."""
        steps = [Step("stop streaming (0x0C, not answered)", tuple(self.stop_frames())),
                 Step("set filter (0x08)", lambda: self._ask(self._filter_frame), Until.ANSWERED, 0.2),
                 Step("set output rate (0x0F)", lambda: self._ask(self._rate_frame), Until.ANSWERED, 0.2),
                 Step("start streaming (0x0B)", tuple(self.start_frames()), Until.PRESENT, 0.2)]
        if self.tare:
            steps.append(Step("bias (0x11, tare)", lambda: self._ask(set_bias(True)), Until.ANSWERED, 0.2))
        return tuple(steps)

    def shutdown(self) -> tuple[Step, ...]:
        return (Step("stop streaming (0x0C)", tuple(self.stop_frames()), required=False),)

    def waiting_for(self, until: Until, since_s: float) -> list[str]:
        if until is Until.ANSWERED:
            got = self.answers.get(self._asked)
            ok = got is not None and got[2] >= since_s and got[1] == 0
        elif until is Until.PRESENT:
            ok = self.sample_t >= since_s
        else:
            ok = True
        return [] if ok else [self.name]

    def set_error(self) -> str | None:
        """The error of a set command the sensor refused, in words (None: none refused)."""
        for cmd, (result, err, _) in self.answers.items():
            if err:
                return (f"RFT {Command(cmd).name if cmd in Command._value2member_map_ else cmd}: result {result}, "
                        f"error {err} ({SET_ERRORS.get(err, 'unknown')})")
        return None

    # --- frames in ------------------------------------------------------------------------------
    def begin_cycle(self, now_s: float) -> list[tuple[int, bytes]]:
        return []

    def _reject(self, verdict: FrameVerdict) -> FrameVerdict:
        self._rejected += 1
        return verdict

    def feed(self, frame_id: int, data: bytes, t_s: float) -> FrameVerdict | None:
        if frame_id == self.tx_id1:
            if len(data) != 8:
                return self._reject(FrameVerdict.BAD_LENGTH)
            if self._first is not None:
                self._rejected += 1  # the previous frame 1 never got its frame 2
            self._first = (bytes(data), t_s)
            return FrameVerdict.OK
        if frame_id != self.tx_id2:
            self._foreign += 1
            return None
        if len(data) != 8:
            self._first = None
            return self._reject(FrameVerdict.BAD_LENGTH)
        if self._first is None:
            return self._reject(FrameVerdict.WRONG_SEQUENCE)
        first, _ = self._first
        self._first = None
        answer = first[0]
        if answer in (Command.FT_CONT, Command.FT_ONCE):
            self.wrench, self.overload, self.raw = decode_ft(first, data, self.force_divider, self.torque_divider)
            self.sample_t = t_s
            return FrameVerdict.OK
        if answer in (Command.SET_FILTER, Command.SET_OUTPUT_RATE, Command.SET_BIAS, Command.SET_ID):
            self.answers[answer] = (first[1], first[2], t_s)
            return FrameVerdict.OK
        if answer in Command._value2member_map_:
            return FrameVerdict.OK  # a get command's answer: not read here
        return self._reject(FrameVerdict.BAD_VALUE)

    def finish(self, now_s: float) -> FtReading:
        age = now_s - self.sample_t
        fresh = age <= self.max_age_s
        if not fresh:
            status = FtStatus.STALE
        elif self.overload:
            status = FtStatus.OVERLOAD
        elif any(r in (32767, -32768) for r in self.raw):
            status = FtStatus.SATURATED
        else:
            status = FtStatus.OK
        out = FtReading(self.wrench.copy(), fresh, status, age, self.overload, self._rejected, self._foreign)
        self._rejected = self._foreign = 0
        return out

    def cycle_slots(self, rate_hz: float) -> tuple[FrameSlot, ...]:
        """Two 8-byte frames a sample, ``output_rate_hz / rate_hz`` samples a cycle."""
        k = self.output_rate_hz / rate_hz
        return (FrameSlot(self.tx_id1, "RFT frame 1", 8, k), FrameSlot(self.tx_id2, "RFT frame 2", 8, k))
