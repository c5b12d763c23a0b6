"""End-to-end protection in the style of AUTOSAR E2E profiles 11 and 5: a CRC and a rolling counter.

Classic frames (≤ 8 bytes, see the DBC): byte 0 is the CRC, the low nibble of byte 1 the counter.
The CRC is CRC-8 SAE J1850 (poly 0x1D, init 0xFF, xor-out 0xFF) over the data ID — the frame's
arbitration ID, two bytes little-endian — followed by payload bytes 1..n-1.

CAN FD frames (16 to 64 bytes): bytes 0-1 are the CRC (little-endian), the low nibble of byte 2
the counter. A CRC-8 over 64 bytes would let one corrupted frame in 256 through; the FD frames use
CRC-16/CCITT-FALSE (poly 0x1021, init 0xFFFF, no reflection, xor-out 0 — the polynomial of
AUTOSAR E2E profile 5) over the same data ID followed by payload bytes 2..n-1. Its check value is
crc16_ccitt_false(b"123456789") == 0x29B1; it is computed by ``binascii.crc_hqx`` (C speed).

Including the data ID means a frame copied onto another ID fails its CRC. Which CRC a frame uses
follows from the DBC: the width of its ``CRC`` signal (8 or 16 bits, always at bit 0).
"""
from __future__ import annotations

import binascii
import enum
from collections import Counter

_POLY = 0x1D


def _make_table() -> tuple[int, ...]:
    table = []
    for byte in range(256):
        crc = byte
        for _ in range(8):
            crc = ((crc << 1) ^ _POLY) & 0xFF if crc & 0x80 else (crc << 1) & 0xFF
        table.append(crc)
    return tuple(table)


_TABLE = _make_table()


def crc8_sae_j1850(data: bytes | bytearray, init: int = 0xFF) -> int:
    """CRC-8 SAE J1850 of ``data``, from the register ``init``. Check value:
    crc8_sae_j1850(b"123456789") == 0x4B. The one CRC-8 in Python: every other is made from it
    (drivers/_frames.c has its own, from this module's table, and the tests hold it to this)."""
    crc = init
    table = _TABLE
    for b in data:
        crc = table[crc ^ b]
    return crc ^ 0xFF


def crc8_init_for(data_id: int) -> int:
    """The CRC-8 register after the data ID: a constant per frame ID, cached by the codecs."""
    return crc8_sae_j1850((data_id & 0xFF, (data_id >> 8) & 0xFF)) ^ 0xFF


def frame_crc(data_id: int, payload: bytes | bytearray) -> int:
    """The E2E CRC of a frame: over the data ID (2 bytes LE) and payload bytes 1..n-1."""
    return crc8_sae_j1850(payload[1:], crc8_init_for(data_id))


def crc16_ccitt_false(data: bytes | bytearray, init: int = 0xFFFF) -> int:
    """CRC-16/CCITT-FALSE of ``data``. Check value: crc16_ccitt_false(b"123456789") == 0x29B1."""
    return binascii.crc_hqx(data, init)


def frame_crc16(data_id: int, payload: bytes | bytearray) -> int:
    """The E2E CRC of a CAN FD frame: over the data ID (2 bytes LE) and payload bytes 2..n-1."""
    return crc16_ccitt_false(memoryview(payload)[2:], crc16_init_for(data_id))


def crc16_init_for(data_id: int) -> int:
    """The CRC-16 register after the data ID (see :func:`crc8_init_for`)."""
    return crc16_ccitt_false(bytes((data_id & 0xFF, (data_id >> 8) & 0xFF)))


# The tables drivers/_frames.c computes both CRCs with: this module's CRC-8 table, and the
# CRC-16/CCITT-FALSE of every byte value as little-endian u16 (crc_hqx's).
CRC8_TABLE = bytes(_TABLE)
CRC16_TABLE = b"".join(crc16_ccitt_false(bytes((b,)), 0).to_bytes(2, "little") for b in range(256))


class E2EStatus(enum.Enum):
    """Verdict on one received frame (or on one expected frame that never came)."""

    OK = "ok"
    REPEATED = "repeated"  # same counter as the previous frame of this ID
    WRONG_SEQUENCE = "wrong_sequence"  # counter jumped further than allowed
    BAD_CRC = "bad_crc"
    MISSING = "missing"  # expected this cycle, not received before the reply deadline

    # Members are singletons compared by identity: hash them by identity too, in C. Enum's own
    # __hash__ is Python code (hash of the name), ~0.12 us a count update on every frame.
    __hash__ = object.__hash__


COUNTER_MODULO = 16
_OK, _REPEATED, _WRONG_SEQUENCE = E2EStatus.OK, E2EStatus.REPEATED, E2EStatus.WRONG_SEQUENCE


def check_max_delta(max_delta: int) -> int:
    """``max_delta`` if it is a usable counter step limit, else ValueError naming the range."""
    if not 1 <= max_delta < COUNTER_MODULO:
        raise ValueError(f"max_delta must be in 1..{COUNTER_MODULO - 1}, got {max_delta}")
    return max_delta


def classify(last: int | None, counter: int, expect: int | None, max_delta: int) -> E2EStatus:
    """The sequence rule: the verdict on a frame whose CRC is good, from its counter.

    last: the last accepted counter of its ID (None: none yet). expect: the counter this cycle's
    replies must carry (the SYNC's), or None for the step rule alone. The same counter as
    ``last`` (mod 16) is REPEATED (a duplicate, or a counter that froze); with ``expect``, any
    other counter than it is WRONG_SEQUENCE (late, reordered, stale); without, the first frame
    of an ID is OK and a step of 1..max_delta is OK (max_delta - 1 frames may have been lost),
    anything else WRONG_SEQUENCE. The caller moves ``last`` only on OK, so one bad frame does not
    make the next good one look out of sequence.
    """
    if last is None:
        if expect is None:
            return _OK
    elif (counter - last) % COUNTER_MODULO == 0:
        return _REPEATED
    if expect is not None:
        return _OK if counter == expect else _WRONG_SEQUENCE
    return _OK if (counter - last) % COUNTER_MODULO <= max_delta else _WRONG_SEQUENCE


class E2EChecker:
    """Counter supervision per frame ID (:func:`classify` without a SYNC counter), and counts of
    every verdict per ID."""

    def __init__(self, max_delta: int = 2):
        self.max_delta = check_max_delta(max_delta)
        self._last: dict[int, int] = {}
        self.counts: Counter[tuple[int, E2EStatus]] = Counter()

    def check(self, frame_id: int, counter: int) -> E2EStatus:
        # classify(last, counter, None, max_delta), inline: the simulated drives check every
        # torque command with this, seven a cycle on the 7-DOF arm (tests hold the two together)
        last = self._last.get(frame_id)
        if last is None:
            status = _OK
        else:
            step = (counter - last) % COUNTER_MODULO
            status = _REPEATED if step == 0 else _OK if step <= self.max_delta else _WRONG_SEQUENCE
        if status is _OK:
            self._last[frame_id] = counter
        self.counts[(frame_id, status)] += 1
        return status

    def count(self, frame_id: int, status: E2EStatus) -> None:
        """Count a verdict decided elsewhere (BAD_CRC at decode, MISSING at the deadline)."""
        self.counts[(frame_id, status)] += 1

    def reset(self, frame_id: int | None = None) -> None:
        """Forget the counter reference (after a drive reset), for one ID or all."""
        if frame_id is None:
            self._last.clear()
        else:
            self._last.pop(frame_id, None)

    def rejected(self) -> int:
        return sum(n for (_, s), n in self.counts.items() if s is not E2EStatus.OK)
