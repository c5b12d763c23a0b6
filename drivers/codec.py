"""One DBC message as shifts and masks: the codec behind :class:`~drivers.protocol.Protocol`.

cantools stays the reference (``cantools dump``/``decode``, and the tests compare every frame
with it), but its per-call work (dicts, choices, strict checks) is too slow for a 1 kHz loop in
Python. At load, each message's signals are turned into ``(start bit, mask, sign bit, scale,
offset, identity)`` tuples. Only what the project's DBC uses is supported (little-endian integer
signals, no multiplexing, a ``CRC`` signal of 8 or 16 bits at bit 0 and a 4-bit ``Counter``),
and anything else is refused when the DBC is loaded, not mis-decoded later.

Encoding rounds like cantools (``round((value - offset) / scale)``) and checks every value
against the signal's [minimum, maximum] from the DBC; NaN is refused. Decoding checks length and
CRC before anything else, so a bad frame is rejected whole.

Two implementations, one definition of every frame (the tuples above):

- the reference, ``_decode_checked`` / ``_encode_checked``: one readable loop over the signals.
  It is the spec, the path that raises the typed errors, and the codec where drivers/_frames.c
  is not built (correct, slower);
- drivers/_frames.c's ``Decoder`` / ``Encoder`` (``FRAMES_COMPILED``; the install builds it),
  made from the same tuples and CRC tables, which hand anything off the good path (a wrong
  length or CRC, a value out of range or not a number, the wrong count) to the reference.

``decode_values`` / ``encode_seq`` are the compiled ones when built, else the reference; the tests
hold compiled, reference and cantools to each other on the DBC's frames and on odd layouts.
"""
from __future__ import annotations

from typing import Mapping, Sequence

from drivers.e2e import CRC8_TABLE, CRC16_TABLE, crc8_init_for, crc8_sae_j1850, crc16_ccitt_false, crc16_init_for
from hil.errors import CrcError, EncodeRangeError, FrameLengthError, ProtocolError

try:  # drivers/_frames.c, built by the install; without it, the reference (the same results, slower)
    from drivers import _frames
except ImportError:  # pragma: no cover - the tests require it built (test_the_frame_codecs_are_compiled)
    _frames = None
FRAMES_COMPILED = _frames is not None


def generate(name: str, args: str, body: list[str], ns: dict, filename: str):
    """The function ``def name(args):`` with the source lines ``body``, compiled in the namespace
    ``ns`` (under ``filename`` in tracebacks); its source is kept as ``__source__`` for
    inspection and the tests. The collector's feeds and the loop's frame loggers are made here."""
    src = f"def {name}({args}):\n" + "\n".join(body) + "\n"
    exec(compile(src, filename, "exec"), ns)
    fn = ns[name]
    fn.__source__ = src
    return fn


def _none(_data) -> None:
    """A compiled decoder's ``fail`` for the feeds (decoder_or_none)."""
    return None


def _physical(dec: tuple, raw: int):
    """The value of the signal ``dec`` (a ``FrameCodec._dec`` tuple) in the payload ``raw`` (one
    little-endian integer), in physical units: the reference decoding of one signal."""
    start, mask, sign, scale, offset, identity = dec
    v = (raw >> start) & mask
    if sign and v & sign:
        v -= sign << 1
    return v if identity else v * scale + offset


class FrameCodec:
    """Encode and decode one message of the DBC (see the module doc).

    ``decode_values(data)``: all signals in DBC order (``names``), physical units; raises a
    ProtocolError subclass. ``encode_seq(counter, values)``: ``values`` in ``payload_names``
    order, counter and CRC filled in; raises EncodeRangeError. Each is the compiled one when
    drivers/_frames.c is built, else the reference (``_decode_checked`` / ``_encode_checked``).
    """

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
        # The hot paths (class doc): drivers/_frames.c's decoder and encoder of the same tuples
        # when it is built, else the reference.
        self.decode_values, self.encode_seq = self._decode_checked, self._encode_checked
        self.c_decoder = self.c_encoder = None
        if FRAMES_COMPILED:
            try:
                self.c_decoder = self._compiled_decoder(self._decode_checked)
                self.c_encoder = _frames.Encoder(self.length, self.crc_bytes, self._crc_init, CRC8_TABLE,
                                                 CRC16_TABLE, self._counter_shift, self._enc, self._encode_checked)
            except ValueError:  # a layout past the compiled codec's limits (drivers/_frames.c): the reference
                self.c_decoder = self.c_encoder = None
            else:
                self.decode_values, self.encode_seq = self.c_decoder.decode, self.c_encoder.encode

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
        """The E2E CRC this frame's CRC field must hold (module :mod:`drivers.e2e`; the data ID's
        share is the cached register ``_crc_init``)."""
        if self.crc_bytes == 1:
            return crc8_sae_j1850(data[1:], self._crc_init)
        return crc16_ccitt_false(data[2:], self._crc_init)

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

    def _decode_checked(self, data: bytes | bytearray) -> list:
        """The reference decoder: check, then one loop over the signals."""
        raw = self.check(data)
        return [_physical(dec, raw) for dec in self._dec]

    def decode(self, data: bytes | bytearray) -> dict:
        """All signals by name, as ``cantools``' ``decode(scaling=True, decode_choices=False)``."""
        return dict(zip(self.names, self.decode_values(data)))

    # --- encode ----------------------------------------------------------------------------------
    def _finish(self, raw: int, counter: int) -> bytes:
        raw |= (counter & 0xF) << self._counter_shift
        data = bytearray(raw.to_bytes(self.length, "little"))
        c = self.crc(data)
        data[0] = c & 0xFF
        if self.crc_bytes == 2:
            data[1] = c >> 8
        return bytes(data)

    def _encode_checked(self, counter: int, values: Sequence[float]) -> bytes:
        """The reference encoder: one loop over the signals, every error typed."""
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

    def _compiled_decoder(self, fail):
        """drivers/_frames.c's decoder of this message (its _dec tuples and the E2E CRC tables);
        ``fail(data)`` answers a frame of the wrong length or CRC. ValueError: a layout past its limits."""
        return _frames.Decoder(self.length, self.crc_bytes, self._crc_init, CRC8_TABLE, CRC16_TABLE, self._dec,
                               fail)

    def decoder_or_none(self):
        """A decoder for the collector's feeds: ``decode_values`` but None, not an error, for a
        frame of the wrong length or CRC (the compiled one when built, else the reference)."""
        if self.c_decoder is not None:
            return self._compiled_decoder(_none).decode
        checked = self._decode_checked

        def decode(data):
            try:
                return checked(data)
            except (FrameLengthError, CrcError):
                return None
        return decode
