"""One DBC message compiled to shifts and masks: the fast codec behind :class:`~drivers.protocol.Protocol`.

cantools stays the reference (``cantools dump``/``decode``, and the tests compare every frame
with it), but its per-call work — building dicts, choices, strict checks — costs 3-6 us a frame
here, too much for a 1 kHz loop in Python. At load, each message's signals are turned into
``(start bit, mask, sign bit, scale, offset)`` tuples; a frame is one ``int.from_bytes`` and a
shift and a mask per signal. Only what the project's DBC uses is supported — little-endian
integer signals, no multiplexing, a ``CRC`` signal of 8 or 16 bits at bit 0 and a 4-bit
``Counter`` — and anything else is refused when the DBC is loaded, not mis-decoded later.

Encoding rounds like cantools (``round((value - offset) / scale)``) and checks every value
against the signal's [minimum, maximum] from the DBC; NaN is refused. Decoding checks length and
CRC before anything else, so a bad frame is rejected whole.
"""
from __future__ import annotations

import binascii
from typing import Mapping, Sequence

from drivers.e2e import _TABLE, crc8_init_for, crc16_init_for
from hil.errors import CrcError, EncodeRangeError, FrameLengthError, ProtocolError


class FrameCodec:
    """Encode and decode one message of the DBC (see the module doc)."""

    def __init__(self, msg) -> None:
        self.frame_id: int = msg.frame_id
        self.name: str = msg.name
        self.length: int = msg.length
        self.is_fd: bool = bool(msg.is_fd)
        by_name = {s.name: s for s in msg.signals}
        for s in msg.signals:
            if s.byte_order != "little_endian" or s.is_float or s.multiplexer_ids:
                raise ProtocolError(
                    f"{msg.name}.{s.name}: only little-endian integer signals without multiplexing "
                    "are supported by the fast codec")
        crc, counter = by_name.get("CRC"), by_name.get("Counter")
        if crc is None or crc.start != 0 or crc.length not in (8, 16):
            raise ProtocolError(f"{msg.name}: needs a CRC signal of 8 or 16 bits at bit 0 (E2E)")
        if counter is None or counter.length != 4:
            raise ProtocolError(f"{msg.name}: needs a 4-bit Counter signal (E2E)")
        if crc.length == 16 and self.length <= 8 or crc.length == 8 and self.length > 8:
            raise ProtocolError(f"{msg.name}: CRC-8 is for frames of <= 8 bytes, CRC-16 for longer ones")
        self.crc_bytes = crc.length // 8
        self._crc_init = crc8_init_for(self.frame_id) if self.crc_bytes == 1 else crc16_init_for(self.frame_id)
        self.names: tuple[str, ...] = tuple(s.name for s in msg.signals)
        # Signals other than CRC and Counter, in DBC order: the values a caller gives.
        self.payload_names: tuple[str, ...] = tuple(n for n in self.names if n not in ("CRC", "Counter"))
        self.index = {n: i for i, n in enumerate(self.names)}
        self.counter_index: int = self.index["Counter"]
        # (minimum, maximum, scale) of every signal, from the DBC.
        self.ranges = {sg.name: (sg.minimum, sg.maximum, sg.scale) for sg in msg.signals}
        self._counter_shift = counter.start
        self._dec = tuple(self._decoder(s) for s in msg.signals)
        self._enc = tuple(self._encoder(by_name[n]) for n in self.payload_names)
        self._enc_by_name = dict(zip(self.payload_names, self._enc))
        self._crc_mask = (1 << crc.length) - 1

    @staticmethod
    def _decoder(s) -> tuple:
        scale, offset = s.scale, s.offset
        identity = scale == 1 and offset == 0
        return (s.start, (1 << s.length) - 1, (1 << (s.length - 1)) if s.is_signed else 0,
                scale, offset, identity)

    @staticmethod
    def _encoder(s) -> tuple:
        lo = s.minimum if s.minimum is not None else float("-inf")
        hi = s.maximum if s.maximum is not None else float("inf")
        identity = s.scale == 1 and s.offset == 0
        return (s.name, s.start, (1 << s.length) - 1, s.scale, s.offset, identity, lo, hi)

    # --- CRC -------------------------------------------------------------------------------------
    def crc(self, data: bytes | bytearray) -> int:
        """The E2E CRC this frame's CRC field must hold (module :mod:`drivers.e2e`)."""
        if self.crc_bytes == 1:
            c = self._crc_init
            t = _TABLE
            for b in data[1:]:
                c = t[c ^ b]
            return c ^ 0xFF
        return binascii.crc_hqx(data[2:], self._crc_init)

    # --- decode ----------------------------------------------------------------------------------
    def check(self, data: bytes | bytearray) -> int:
        """Length and CRC check; returns the payload as one little-endian integer."""
        if len(data) != self.length:
            raise FrameLengthError(f"{self.name} (0x{self.frame_id:03X}) has {len(data)} data bytes, "
                                   f"the DBC says {self.length}")
        raw = int.from_bytes(data, "little")
        got = raw & self._crc_mask
        want = self.crc(data)
        if got != want:
            w = 2 * self.crc_bytes
            raise CrcError(f"{self.name} (0x{self.frame_id:03X}): CRC 0x{got:0{w}X}, expected 0x{want:0{w}X}")
        return raw

    def decode_values(self, data: bytes | bytearray) -> list:
        """All signals in DBC order (``names``), physical units. Raises a ProtocolError subclass."""
        raw = self.check(data)
        out = []
        append = out.append
        for start, mask, sign, scale, offset, identity in self._dec:
            v = (raw >> start) & mask
            if sign and v & sign:
                v -= sign << 1
            append(v if identity else v * scale + offset)
        return out

    def decode(self, data: bytes | bytearray) -> dict:
        """All signals by name, as ``cantools``' ``decode(scaling=True, decode_choices=False)``."""
        return dict(zip(self.names, self.decode_values(data)))

    def counter_of(self, raw: int) -> int:
        return (raw >> self._counter_shift) & 0xF

    # --- encode ----------------------------------------------------------------------------------
    def _finish(self, raw: int, counter: int) -> bytes:
        raw |= (counter & 0xF) << self._counter_shift
        data = bytearray(raw.to_bytes(self.length, "little"))
        c = self.crc(data)
        data[0] = c & 0xFF
        if self.crc_bytes == 2:
            data[1] = c >> 8
        return bytes(data)

    def encode_seq(self, counter: int, values: Sequence[float]) -> bytes:
        """Encode ``values`` given in ``payload_names`` order, with counter and CRC filled in."""
        if len(values) != len(self._enc):
            raise EncodeRangeError(f"{self.name} takes {len(self._enc)} values {list(self.payload_names)}, "
                                   f"got {len(values)}")
        raw = 0
        try:
            for (name, start, mask, scale, offset, identity, lo, hi), v in zip(self._enc, values):
                if not lo <= v <= hi:  # also false for NaN
                    raise EncodeRangeError(
                        f"{self.name}.{name} = {v!r} is outside the DBC range [{lo}, {hi}]")
                r = round(v) if identity else round((v - offset) / scale)
                raw |= (r & mask) << start
        except TypeError as exc:
            raise EncodeRangeError(f"{self.name}: values must be numbers: {exc}") from exc
        return self._finish(raw, counter)

    def encode(self, counter: int, signals: Mapping[str, float]) -> bytes:
        """Encode by name; signals not given are 0 (they must allow 0)."""
        raw = 0
        enc = self._enc_by_name
        for name, v in signals.items():
            e = enc.get(name)
            if e is None:
                raise EncodeRangeError(f"{self.name} has no signal {name!r}; it has {sorted(self.payload_names)}")
            _, start, mask, scale, offset, identity, lo, hi = e
            try:
                ok = lo <= v <= hi
            except TypeError:
                ok = False
            if not ok:
                raise EncodeRangeError(f"{self.name}.{name} = {v!r} is outside the DBC range [{lo}, {hi}]")
            r = round(v) if identity else round((v - offset) / scale)
            raw |= (r & mask) << start
        return self._finish(raw, counter)
