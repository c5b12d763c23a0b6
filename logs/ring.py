"""The hand-off ring's two ends (its layout: :mod:`logs.schema`): the loop's write cursor
(``RingCursor``: the compiled ``logs._handoff`` one, or :class:`PyRingCursor`, its reference),
the shared file (:func:`ring_fd`), and the writer's reader (:class:`RingReader`), with
:func:`parse_records` for records read from a pipe or a file instead.
"""
from __future__ import annotations

import mmap
import os
import struct
import tempfile
import time

from hil.errors import LogError
from logs.schema import (
    KIND_WRAP,
    RECORD_HEADER,
    RING_CONTROL_BYTES,
    RING_MAGIC,
    RING_W_CAPACITY,
    RING_W_MAGIC,
    RING_W_READ,
    RING_W_WRITE,
    STAGE_HEAD,
)


class PyRingCursor:
    """The ring's write position and the loop's staged put, in Python: the reference for the
    compiled ``logs._handoff.RingCursor`` (the same attributes and results, byte for byte:
    tests/logs/test_recorder_ring.py), and what runs where that module was not built (reported:
    HANDOFF_COMPILED). See logs/_handoff.c for what each part is."""

    __slots__ = ("off", "base", "room_end", "handed", "_ring", "_ctl", "_write_word", "_stage",
                 "_record_at", "_head_at")

    def __init__(self, ring: memoryview, ctl: memoryview, write_word: int):
        self._ring, self._ctl, self._write_word = ring, ctl, write_word
        self.off = self.base = self.handed = 0
        self.room_end = len(ring)
        self._stage = None

    def bind_stage(self, stage, record_at: int, head_at: int) -> None:
        if not (0 <= head_at and head_at + STAGE_HEAD.size <= len(stage) and 0 <= record_at <= len(stage)):
            raise ValueError(f"RingCursor.bind_stage: record_at {record_at} / head_at {head_at} outside "
                             f"the {len(stage)}-byte stage")
        self._stage, self._record_at, self._head_at = memoryview(stage), record_at, head_at

    def put(self, n: int, nf: int, cycle: int, t_mono_ns: int, t_wall_ns: int, flags: int, rejected: int,
            missing: int, overrun: int, health: int, commands: int, category: int, wake_late_us: float,
            compute_us: float) -> bool:
        if self._stage is None:
            if self.room_end < 0:
                return False  # released (the recorder closed): its Python paths say so
            raise ValueError("RingCursor.put: no stage bound (bind_stage)")
        a = self._record_at
        if n < 0 or a + n > len(self._stage):
            raise ValueError(f"RingCursor.put: a {n}-byte record does not fit the {len(self._stage)}-byte "
                             f"stage from {a}")
        try:
            STAGE_HEAD.pack_into(self._stage, self._head_at, cycle, t_mono_ns, t_wall_ns, flags, rejected, missing,
                                 overrun, health, commands, category, wake_late_us, compute_us)
        except struct.error as exc:  # (as the compiled cursor: a wrong type, or out of range)
            raise (TypeError if "not an" in str(exc) else OverflowError)(f"RingCursor.put: {exc}") from None
        off = self.off
        end = off + n
        if end > self.room_end or end > len(self._ring):
            return False
        self._ring[off:end] = self._stage[a:a + n]
        self._ctl[self._write_word] = self.base + end  # after the bytes
        self.off = end
        self.handed += 2 if nf else 1
        return True

    def release(self) -> None:
        self._ring = self._ctl = self._stage = None
        self.room_end = -1


try:
    from logs._handoff import HEAD_SIZE as _C_HEAD_SIZE, RingCursor
except ImportError:  # not built (a source tree on sys.path without the extension): reported
    RingCursor, HANDOFF_COMPILED = PyRingCursor, False
else:
    HANDOFF_COMPILED = True
    if STAGE_HEAD.format != "<qqqIHHBBBbdd" or _C_HEAD_SIZE != STAGE_HEAD.size:  # (what the C packs)
        raise LogError(f"logs._handoff packs the stage header as <qqqIHHBBBbdd ({_C_HEAD_SIZE} bytes); "
                       f"logs.schema.STAGE_HEAD is now {STAGE_HEAD.format}: change and rebuild the extension")


def ring_fd(size: int) -> int:
    """A file of ``size`` bytes to share with the writer: a memfd where there is one (Linux),
    else an unlinked temporary file (in /dev/shm when it exists, so it stays in memory)."""
    fd = None
    if hasattr(os, "memfd_create"):
        try:
            fd = os.memfd_create("hil-handoff-ring", os.MFD_CLOEXEC)
        except OSError:
            fd = None
    if fd is None:
        d = "/dev/shm" if os.path.isdir("/dev/shm") else None
        with tempfile.TemporaryFile(dir=d) as f:
            fd = os.dup(f.fileno())
    try:
        os.ftruncate(fd, size)
    except OSError:
        os.close(fd)
        raise
    return fd


def parse_records(buf: bytearray, sink) -> int:
    """Hand every complete record in ``buf`` to ``sink``; returns the bytes consumed."""
    off = 0
    hsize = RECORD_HEADER.size
    while len(buf) - off >= hsize:
        kind, length = RECORD_HEADER.unpack_from(buf, off)
        end = off + hsize + length
        if end > len(buf):
            break
        sink.handle(kind, bytes(buf[off + hsize:end]))
        off = end
    return off


class RingReader:
    """The writer's side of the hand-off ring (layout in :mod:`logs.schema`).

    ``drain`` takes the records the loop has published, hands them to the sink in order, and
    publishes how far it got (the loop reuses that space). It takes records only up to the write
    position it saw at its *previous* poll (at least one writer poll earlier: logs.writer
    SLICE_REST_S): the loop stores its bytes before the position, and this one-poll lag means no
    record is read whose bytes might not yet be visible on a weakly ordered CPU. The final drain
    (the loop closed its end, or died) takes all.
    """

    def __init__(self, fd: int):
        size = os.fstat(fd).st_size
        if size <= RING_CONTROL_BYTES:
            raise ValueError(f"ring file descriptor {fd}: {size} bytes, too small for a ring")
        self.mm = mmap.mmap(fd, size)
        self.ctl = memoryview(self.mm)[:RING_CONTROL_BYTES].cast("Q")
        if self.ctl[RING_W_MAGIC] != RING_MAGIC:
            raise ValueError(f"ring file descriptor {fd}: not a hand-off ring (bad magic)")
        self.cap = int(self.ctl[RING_W_CAPACITY])
        if RING_CONTROL_BYTES + self.cap > size:
            raise ValueError(f"ring file descriptor {fd}: capacity {self.cap} past the end of the file")
        self.r = int(self.ctl[RING_W_READ])
        self._w_prev = self.r
        self.behind = False  # the last drain stopped at its budget with records left
        self.records = 0
        self.bad = 0

    def drain(self, sink, final: bool = False, budget_s: float | None = None) -> int:
        """Hand the published records to ``sink`` (a logs.writer.McapSink); returns how many. With ``budget_s``, stop
        after the first record that ends past that much time (at least one record is taken;
        ``behind`` then says records are left); the next call goes on from there."""
        w_now = int(self.ctl[RING_W_WRITE])
        target = w_now if final else self._w_prev
        self._w_prev = w_now
        self.behind = False
        r, cap, mm, base = self.r, self.cap, self.mm, RING_CONTROL_BYTES
        if not r <= target <= r + cap:  # a torn or foreign value: try again at the next poll
            return 0
        hsize = RECORD_HEADER.size
        n = 0
        clock = time.perf_counter
        deadline = None if budget_s is None else clock() + budget_s
        while r < target:
            off = r % cap
            if mm[base + off] == KIND_WRAP:
                r += cap - off
                continue
            kind, length = RECORD_HEADER.unpack_from(mm, base + off)
            end = off + hsize + length
            if end > cap or r + hsize + length > target:
                # Cannot happen with a well-behaved loop: report it, resynchronise at the target.
                self.bad += 1
                sink.ring_error(f"hand-off ring: record of kind {kind}, {length} bytes at "
                                f"position {r} runs past the published data; skipped to {target}")
                r = target
                break
            payload = mm[base + off + hsize:base + end]
            r += hsize + length
            sink.handle(kind, payload)
            n += 1
            if n % 256 == 0:
                self.ctl[RING_W_READ] = r  # give the loop its space back during a long drain
            if deadline is not None and r < target and clock() >= deadline:
                self.behind = True  # at least one record a call: always progress
                break
        self.r = r
        self.ctl[RING_W_READ] = r
        self.records += n
        return n

    def close(self) -> None:
        self.ctl.release()
        self.mm.close()
