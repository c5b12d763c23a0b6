"""One DBC message compiled to shifts and masks: the fast codec behind :class:`~drivers.protocol.Protocol`.

cantools stays the reference (``cantools dump``/``decode``, and the tests compare every frame
with it), but its per-call work — building dicts, choices, strict checks — costs 3-6 us a frame
here, too much for a 1 kHz loop in Python. At load, each message's signals are turned into
``(start bit, mask, sign bit, scale, offset)`` tuples; the reference decoder takes a frame as one
``int.from_bytes`` and a shift and a mask per signal. Only what the project's DBC uses is supported — little-endian
integer signals, no multiplexing, a ``CRC`` signal of 8 or 16 bits at bit 0 and a 4-bit
``Counter`` — and anything else is refused when the DBC is loaded, not mis-decoded later.

Encoding rounds like cantools (``round((value - offset) / scale)``) and checks every value
against the signal's [minimum, maximum] from the DBC; NaN is refused. Decoding checks length and
CRC before anything else, so a bad frame is rejected whole.

Hot path. ``decode_values`` and ``encode_seq`` are, per message, small functions generated at
load from the same tuples (the CRC-8 table look-ups unrolled over the frame's bytes, one
expression per signal, no loop): measured here 1.2 -> 0.6 us to decode a joint-state frame and
1.5 -> 0.6 us to encode a torque frame. The decoder reads signals from the frame's bytes, by
table (``FrameCodec.decoder_source``): a third fewer instructions again than shifting and
masking the payload as one integer. Anything off the good path (wrong length or CRC, a
value out of range or not a number, the wrong number of values) goes to the loop-based methods
``_decode_checked`` / ``_encode_checked``, which raise the typed error; the tests hold both
against cantools.

Compiled: when drivers/_frames.c is built (the install does it; ``FRAMES_COMPILED``), each
message's ``decode_values`` and ``encode_seq`` are its C decoder and encoder, made from the same
tuples and CRC tables (no second definition of any frame), with the same fallbacks; the
generated Python stays as ``py_decode_values`` / ``py_encode_seq`` and the tests hold all three
(C, generated, loop-based) to each other. Measured here: a joint-state frame decoded in 0.12 us
(generated Python 0.37), the seven torque frames of a 7-DOF cycle encoded in 0.6 us (4.7); per
7-DOF cycle (callgrind, recorder on) the controller's instructions went from 430k to 368k.
"""
from __future__ import annotations

import binascii
from typing import Mapping, Sequence

import numpy as np

from drivers.e2e import _TABLE, crc8_init_for, crc16_init_for
from hil.errors import CrcError, EncodeRangeError, FrameLengthError, ProtocolError

try:  # drivers/_frames.c, built by the install; without it, the generated Python (the same results)
    from drivers import _frames
except ImportError:  # pragma: no cover - the tests require it built (test_the_frame_codecs_are_compiled)
    _frames = None
FRAMES_COMPILED = _frames is not None
# The CRC tables the compiled codecs take (drivers.e2e's, and crc_hqx's as little-endian u16).
_CRC8_TABLE = bytes(_TABLE)
_CRC16_TABLE = b"".join(binascii.crc_hqx(bytes((b,)), 0).to_bytes(2, "little") for b in range(256))


def generate(name: str, args: str, body: list[str], ns: dict, filename: str):
    """The function ``def name(args):`` with the source lines ``body``, compiled in the namespace
    ``ns`` (under ``filename`` in tracebacks); its source is kept as ``__source__`` for
    inspection and the tests. Every generated codec and feed function is made here."""
    src = f"def {name}({args}):\n" + "\n".join(body) + "\n"
    exec(compile(src, filename, "exec"), ns)
    fn = ns[name]
    fn.__source__ = src
    return fn


def _none(_data) -> None:
    """A compiled decoder's ``fail`` for the feeds: None for a frame of the wrong length or CRC."""
    return None


def _physical(dec: tuple, raw: int):
    """The value of the signal ``dec`` (a ``FrameCodec._dec`` tuple) in the payload ``raw`` (one
    little-endian integer), in physical units: the reference decoding of one signal."""
    start, mask, sign, scale, offset, identity = dec
    v = (raw >> start) & mask
    if sign and v & sign:
        v -= sign << 1
    return v if identity else v * scale + offset


_BYTE_TABLES: dict[tuple[int, bool], tuple[int, ...]] = {}
_CRC8_TERMS: dict[tuple[int, int], tuple[int, ...]] = {}


def _crc8_terms(after: int, width: int) -> tuple[int, ...]:
    """The share of ``width`` (1 or 2) consecutive payload bytes in a frame's CRC-8, for every
    value of them (little-endian), when ``after`` bytes follow the last of them. The CRC of
    drivers.e2e is linear in its input (its table has T[a ^ b] = T[a] ^ T[b]), so a frame's CRC
    is the XOR of such shares and its data ID's (``FrameCodec._crc8_of_raw``). Shared by every
    generated codec of frames of one length."""
    key = (after, width)
    table = _CRC8_TERMS.get(key)
    if table is None:
        powers = [tuple(range(256))]  # T applied k times, k = 0, 1, ...
        for _ in range(after + width):
            powers.append(tuple(_TABLE[v] for v in powers[-1]))
        last, first = powers[after + 1], powers[after + width]  # the last byte's, the first's
        if width == 1:
            table = last
        else:  # x = lo | hi << 8: first[lo] ^ last[hi], built with numpy (a Python loop: ~30 ms)
            table = tuple((np.array(last)[:, None] ^ np.array(first)[None, :]).ravel().tolist())
        _CRC8_TERMS[key] = table
    return table


def _byte_table(shift: int, signed: bool) -> tuple[int, ...]:
    """``b << shift`` for every byte value b; ``signed``: b read as two's complement (the top
    byte of a signed signal). Shared by every generated decoder."""
    key = (shift, signed)
    if key not in _BYTE_TABLES:
        _BYTE_TABLES[key] = tuple((b - 256 if signed and b & 128 else b) << shift for b in range(256))
    return _BYTE_TABLES[key]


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
        # The hot paths (module doc), as instance attributes over the methods below: the generated
        # Python (kept as py_decode_values / py_encode_seq, which the tests hold the compiled ones
        # to), or drivers/_frames.c's decoder and encoder of the same tuples when it is built.
        self.decode_values = self.py_decode_values = self._compile_decoder()
        self.encode_seq = self.py_encode_seq = self._compile_encoder()
        self.c_decoder = self.c_encoder = None
        if FRAMES_COMPILED:
            try:
                self.c_decoder = self._compiled_decoder(self._decode_checked)
                self.c_encoder = _frames.Encoder(self.length, self.crc_bytes, self._crc_init, _CRC8_TABLE,
                                                 _CRC16_TABLE, self._counter_shift, self._enc, self._encode_checked)
            except ValueError:  # a layout past the compiled codec's limits (drivers/_frames.c): Python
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
        """All signals in DBC order (``names``), physical units. Raises a ProtocolError subclass.

        Each instance replaces this method by its compiled decoder (same results)."""
        return self._decode_checked(data)

    def _decode_checked(self, data: bytes | bytearray) -> list:
        """The reference decoder: check, then one loop over the signals."""
        raw = self.check(data)
        return [_physical(dec, raw) for dec in self._dec]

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
        """Encode ``values`` given in ``payload_names`` order, with counter and CRC filled in.

        Each instance replaces this method by its compiled encoder (same bytes, same errors)."""
        return self._encode_checked(counter, values)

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

    # --- the compiled hot paths ------------------------------------------------------------------
    def _crc8_of_raw(self, raw: str, ns: dict) -> str:
        """Source of this frame's CRC-8 from ``raw``, the source of its payload as one
        little-endian integer with a zero CRC byte: the XOR of the data ID's share (a constant)
        and one table look-up per two payload bytes (_crc8_terms; tables into ``ns``). What
        ``_crc_source`` gives, with half the look-ups and no bytes of the payload made
        (~0.6k instructions less a 4-byte frame: the torque frames of a cycle)."""
        if self.crc_bytes != 1:
            raise AssertionError("CRC-16 frames use crc_hqx")
        L = self.length
        c = self._crc_init
        for _ in range(L - 1):  # the data ID's share: the init through every payload byte
            c = _TABLE[c]
        terms = [str(c ^ 0xFF)]
        for i in range(1, L, 2):
            width = min(2, L - i)
            name = f"_crc8_{L - i - width}_{width}"
            ns[name] = _crc8_terms(L - i - width, width)
            mask = f" & {(1 << 8 * width) - 1}" if i + width < L else ""  # (the top bytes need no mask)
            terms.append(f"{name}[({raw} >> {8 * i}){mask}]")
        return f"({' ^ '.join(terms)})"

    def _crc_source(self, byte: str) -> str:
        """Source of this frame's CRC, with ``byte(i)`` the source of payload byte i."""
        if self.crc_bytes == 2:
            raise AssertionError("CRC-16 frames use crc_hqx")
        expr = str(self._crc_init)
        for i in range(1, self.length):
            expr = f"_t[{expr} ^ {byte(i)}]"
        return f"({expr} ^ 255)"

    def decoder_source(self, fail: str, prefix: str = "_") -> tuple[list[str], dict, list[str]]:
        """The good path of ``decode_values`` as source, for generated code that decodes inline
        (this module's decoder; the per-frame feed of :class:`~drivers.cycle_codec.ReplyCollector`):
        (body lines at one indent, reading ``data``, with ``fail`` as the statement for a wrong
        length or CRC; the names they use; one expression per signal in DBC order). Constants
        are named ``prefix`` + ..., so two codecs' sources can share a namespace.

        Signals are read from the frame's bytes: one within a byte is one look-up in the table
        of its 256 decoded values, one of whole bytes the sum of its bytes' values in shift
        tables (:func:`_byte_table`); only any other takes its bits from the payload as one
        integer (``raw``), whose shifts and masks each make a new int (~3x the cost). A frame of
        up to 8 bytes (CRC-8) is first unpacked into one local a byte (``b0``, ``b1``...), which
        the CRC is computed from; a longer one (CRC-16) is indexed. (The CRC from the payload as
        one integer, as the encoders have it (_crc8_of_raw), costs ~1.8k instructions more a
        joint-state frame here: unpacking it and shifting a 64-bit integer.)"""
        p = prefix
        ns = {"_t": _TABLE, "_fb": int.from_bytes, "_crc16": binascii.crc_hqx}
        L = self.length
        if self.crc_bytes == 1:  # (unpacking checks the length: a try costs nothing until it raises)
            byte = "b{}".format
            body = ["    try:", f"        {', '.join(byte(i) for i in range(L))}{',' if L == 1 else ''} = data",
                    f"    except ValueError:  # not {L} bytes", f"        {fail}",
                    f"    if b0 != {self._crc_source(byte)}:"]
        else:
            byte = "data[{}]".format
            ns["_u8"] = _byte_table(8, False)
            body = [f"    if len(data) != {L}:", f"        {fail}",
                    f"    if data[0] + _u8[data[1]] != _crc16(data[2:], {self._crc_init}):"]
        body.append(f"        {fail}")
        lines, out = [], []
        for k, dec in enumerate(self._dec):
            start, mask, sign, scale, offset, identity = dec
            first, last = start // 8, (start + mask.bit_length() - 1) // 8
            if first == last and start % 8 == 0 and mask == 255 and not sign and identity:
                out.append(byte(first))  # the byte itself
                continue
            if first == last:  # the table holds the value, scaled: nothing else to do
                ns[f"{p}v{k}"] = tuple(_physical(dec, b << 8 * first) for b in range(256))
                out.append(f"{p}v{k}[{byte(first)}]")
                continue
            if start % 8 == 0 and mask.bit_length() % 8 == 0:
                v = byte(first)
                for i in range(first + 1, last + 1):
                    signed = bool(sign) and i == last
                    name = f"_{'i' if signed else 'u'}{8 * (i - first)}"
                    ns[name] = _byte_table(8 * (i - first), signed)
                    v += f" + {name}[{byte(i)}]"
            else:
                if not lines:
                    lines.append("    raw = _fb(data, 'little')")
                v = f"(raw >> {start}) & {mask}" if start else f"raw & {mask}"
                if sign:
                    lines += [f"    {p}v{k} = {v}", f"    if {p}v{k} & {sign}:", f"        {p}v{k} -= {sign << 1}"]
                    v = f"{p}v{k}"
            if not identity:
                ns[f"{p}s{k}"] = scale
                if offset == 0 and isinstance(scale, float) and scale > 0:
                    v = f"({v}) * {p}s{k}"  # + 0 changes no bit: an int times a scale > 0 is never -0.0
                else:
                    ns[f"{p}o{k}"] = offset
                    v = f"({v}) * {p}s{k} + {p}o{k}"
            out.append(v)
        return body + lines, ns, out

    def _compiled_decoder(self, fail):
        """drivers/_frames.c's decoder of this message (its _dec tuples and the E2E CRC tables);
        ``fail(data)`` answers a frame of the wrong length or CRC. ValueError: a layout past its limits."""
        return _frames.Decoder(self.length, self.crc_bytes, self._crc_init, _CRC8_TABLE, _CRC16_TABLE, self._dec,
                               fail)

    def feed_decoder_source(self, fail: str, prefix: str = "_") -> tuple[list[str], dict, list[str]]:
        """What :meth:`decoder_source` gives (body lines, names, one expression per signal), for the
        collector's generated feeds: one call of this message's compiled decoder when it is built
        (``v = decode(data)``, None for a wrong length or CRC, then ``v[k]``), else the generated
        Python decode inline."""
        if self.c_decoder is None:
            return self.decoder_source(fail, prefix)
        decode = self._compiled_decoder(_none).decode
        body = [f"    v = {prefix}decode(data)", "    if v is None:  # not its length, or a bad CRC", f"        {fail}"]
        return body, {f"{prefix}decode": decode}, [f"v[{k}]" for k in range(len(self._dec))]

    def _compile_decoder(self):
        """``decode_values`` as one generated function (module doc); the good path only."""
        body, ns, out = self.decoder_source("return _fail(data)")
        ns["_fail"] = self._decode_checked
        body.append(f"    return [{', '.join(out)}]")
        return self._build("decode_values", "data", body, ns)

    def encoder_terms(self, value_of, tag: str, ns: dict) -> tuple[list[str], list[str]]:
        """Source pieces of a generated encoder, one per signal: its range check (false for NaN)
        and its raw field, ``((round(...) & mask) << start)``. ``value_of(k, name)``: the source
        expression of signal k's value; the limits, scales and offsets go into ``ns`` as
        ``_lo<tag><k>``, ``_hi``, ``_s``, ``_o``."""
        checks, terms = [], []
        for k, (name, start, mask, scale, offset, identity, lo, hi) in enumerate(self._enc):
            v, key = value_of(k, name), f"{tag}{k}"
            ns[f"_lo{key}"], ns[f"_hi{key}"] = lo, hi
            checks.append(f"_lo{key} <= {v} <= _hi{key}")  # also false for NaN
            if identity:
                r = f"round({v})"
            else:
                ns[f"_s{key}"], ns[f"_o{key}"] = scale, offset
                r = f"round(({v} - _o{key}) / _s{key})"
            terms.append(f"(({r} & {mask}) << {start})")
        return checks, terms

    def _compile_encoder(self):
        """``encode_seq`` as one generated function (module doc); anything unusual (a value out
        of range, NaN, not a number, the wrong count) goes to ``_encode_checked``, which raises."""
        n = len(self._enc)
        ns = {"_t": _TABLE, "_crc16": binascii.crc_hqx, "_slow": self._encode_checked}
        names = [f"v{k}" for k in range(n)]
        body = ["    try:"]
        if n == 0:
            body.append("        if len(values): raise ValueError")
        else:
            body.append(f"        {', '.join(names)}, = values")
        checks, terms = self.encoder_terms(lambda k, _name: f"v{k}", "", ns)
        terms.append(f"((counter & 15) << {self._counter_shift})")
        body.append(f"        ok = {' and '.join(checks) if checks else 'True'}")
        body += ["        if ok:", f"            raw = {' | '.join(terms)}",
                 "    except Exception:", "        ok = False",
                 "    if not ok:", "        return _slow(counter, values)"]
        L = self.length
        if self.crc_bytes == 1:
            body.append(f"    return (raw | {self._crc8_of_raw('raw', ns)}).to_bytes({L}, 'little')")
        else:
            body.append(f"    b = raw.to_bytes({L}, 'little')")
            body.append(f"    return (raw | _crc16(b[2:], {self._crc_init})).to_bytes({L}, 'little')")
        return self._build("encode_seq", "counter, values", body, ns)

    def _build(self, name: str, args: str, body: list[str], ns: dict):
        fn = generate(name, args, body, ns, f"<{self.name} {name}>")
        fn.__doc__ = getattr(FrameCodec, name).__doc__
        return fn
