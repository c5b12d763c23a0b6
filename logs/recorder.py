"""The loop's side of recording: pack records and hand them to the writer process, never block.

Records go into a shared-memory ring (single producer: the loop thread; single consumer: the
``python -m logs.writer`` process, which polls it every POLL_S). Handing a cycle over is a struct
pack and two copies into memory that is mapped and touched at start-up (or, for a record the
caller staged whole, as the loop does, one copy), and a store of the new write position: no
system call, no lock, no wake-up of another process, and no allocation but the joined CAN frames
of a list. The ring's layout is in :mod:`logs.schema`; its records are the pipe's records (a
cycle and its frames as one record, ``KIND_CYCLE_FRAMES``).

If the ring is full (the writer is dead or far behind), records wait in a local backlog (in
order) and go into the ring on later calls. Only if the backlog outgrows ``max_backlog_bytes``
are new records dropped, and each dropped record is counted in ``dropped``: never silently. When
the ring is full (and at most every CHECK_WRITER_S while records wait, at flush() and close())
the writer process is asked whether it is still there (one waitpid); if it has ended, every
record it had not taken (in the ring, in the backlog) and every later one is counted as dropped.
The counts also go to the writer (as soon as the ring takes records again, and at close), which
records a warning on ``/hil/log`` and the final counts as ``recorder`` metadata, so ``hil logs
info`` shows them.

The writer's stdin stays a pipe from this process with nothing written to it: it reads EOF when
:meth:`Recorder.close` closes it or when this process dies, however it dies; then it takes what
is left in the ring and finishes the file (see :mod:`logs.writer`).

Rotation (``rotate_mib``, ``rotate_s``) and the chunk-close interval (``flush_s``) are the writer
process's options (see :mod:`logs.writer`); the defaults are one file and a chunk closed at least
every 0.5 s.

Single-threaded by design: only the loop thread calls it.
"""
from __future__ import annotations

import collections
import json
import mmap
import os
import select
import struct
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

from hil.errors import LogError
from logs.schema import (
    CYCLE_HEADER,
    CYCLE_FRAMES_HEADER,
    KIND_CYCLE,
    KIND_CONFIG,
    KIND_CYCLE_FRAMES,
    KIND_EVENT,
    KIND_FRAMES,
    KIND_META,
    KIND_PERTURBATION,
    KIND_SETPOINT,
    KIND_STATS,
    KIND_WRAP,
    RECORD_HEADER,
    RING_CONTROL_BYTES,
    RING_MAGIC,
    RING_W_CAPACITY,
    RING_W_MAGIC,
    RING_W_READ,
    RING_W_WRITE,
    pack_frames,
)
from logs.ring import RingCursor, ring_fd
from logs.writer import FLUSH_S, Policy

RING_BYTES = 8 << 20  # ~3.5 s of 7-DOF cycles with their frames at 1 kHz
CHECK_WRITER_S = 0.2  # while records wait in the backlog, look at the writer this often
_CYCLE_KINDS, _CYCLE_FRAMES_KINDS = [KIND_CYCLE], [KIND_CYCLE, KIND_FRAMES]
_F8 = np.dtype("<f8")
_NDARRAY = np.ndarray
_join = b"".join


class Recorder:
    def __init__(self, path: str | Path, meta: dict, max_backlog_bytes: int = 256 << 20, *,
                 rotate_mib: float | None = None, rotate_s: float | None = None,
                 flush_s: float | None = FLUSH_S, ring_bytes: int = RING_BYTES):
        """path: the .mcap file (with rotation, files ``<stem>-0001.mcap``... beside it).
        meta: the run's metadata (``n_joints``, ``task_dim``, ``config`` (hil.config.Config.as_record), ``run``).
        rotate_mib / rotate_s: start a new file every N MiB / N s of recorded time (None: off).
        flush_s: the writer closes a chunk at least this often [s] (None: only when full).
        ring_bytes: capacity of the hand-off ring; max_backlog_bytes: of the local backlog
        behind it (used only while the ring is full)."""
        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        try:
            Policy(rotate_mib, rotate_s, flush_s)
        except ValueError as exc:
            raise LogError(f"recorder for {self.path}: {exc}") from exc
        meta_bytes = json.dumps(meta).encode()
        if not RECORD_HEADER.size + len(meta_bytes) <= int(ring_bytes) // 2:
            raise LogError(f"recorder for {self.path}: ring_bytes = {ring_bytes} is too small "
                           f"(the run's metadata alone is {len(meta_bytes)} bytes)")
        self.rotate_mib, self.rotate_s, self.flush_s = rotate_mib, rotate_s, flush_s
        try:
            fd = self._open_ring(int(ring_bytes))
        except OSError as exc:
            raise LogError(f"cannot create the {ring_bytes}-byte hand-off ring: {exc}") from exc
        args = [sys.executable, "-m", "logs.writer", str(self.path),
                "--flush-s", str(flush_s or 0), "--ring-fd", str(fd)]
        if rotate_mib is not None:
            args += ["--rotate-mib", repr(float(rotate_mib))]
        if rotate_s is not None:
            args += ["--rotate-s", repr(float(rotate_s))]
        try:
            self.proc = subprocess.Popen(
                args,
                stdin=subprocess.PIPE, stdout=subprocess.PIPE, start_new_session=True,
                pass_fds=(fd,),
            )
        except OSError as exc:
            self._close_ring()
            raise LogError(f"cannot start the MCAP writer process: {exc}") from exc
        finally:
            os.close(fd)  # the writer has its own; the mappings stay
        ready = self._wait_ready(10.0)
        if ready != "ready":
            self.proc.kill()
            self.proc.wait()
            self._close_ring()
            raise LogError(f"the MCAP writer for {self.path} did not start (said {ready!r})")
        self._backlog: collections.deque[tuple[bytes, list[int]]] = collections.deque()
        self._backlog_bytes = 0
        self.max_backlog_bytes = max_backlog_bytes
        self.dropped = 0  # records lost: backlog full, writer dead
        self._stats_sent_dropped = 0  # the dropped count the writer was last told
        self.writer_dead = False
        self._checked_at = 0.0
        self.closed = False
        self._values = None  # the values array cycle() saw last (the loop passes the same one)
        self._values_nbytes = 0
        self._put(KIND_META, meta_bytes)

    @property
    def handed(self) -> int:
        """Records accepted (in the ring, or queued behind it)."""
        return self._pos.handed

    def staged_put(self, stage, record_at: int, head_at: int):
        """The loop's hand-off of a record it stages whole in ``stage`` (from ``record_at``; the
        per-cycle header, logs.schema STAGE_HEAD, goes at ``head_at``): returns
        ``put(n, nf, cycle, t_mono_ns, t_wall_ns, flags, rejected, missing, overrun, health,
        commands, category, wake_late_us, compute_us) -> bool``, which packs the header, copies
        the record's ``n`` bytes (``nf`` of them frames) into the ring and publishes it, or
        returns False having written nothing (no room known, the ring's end, a backlog, a dead
        writer, closed): the caller then packs the header and calls ``cycle(None, ...)``, the
        Python paths. The compiled cursor when built (HANDOFF_COMPILED)."""
        self._pos.bind_stage(stage, record_at, head_at)
        return self._pos.put

    def _wait_ready(self, timeout_s: float) -> str:
        r, _, _ = select.select([self.proc.stdout], [], [], timeout_s)
        if not r:
            return "<nothing within %g s>" % timeout_s
        return self.proc.stdout.readline().decode(errors="replace").strip()

    # --- the ring (layout in logs.schema) ----------------------------------------------------------
    def _open_ring(self, capacity: int) -> int:
        """Create, map and touch the ring; returns its file descriptor (for the writer)."""
        self._cap = capacity
        size = RING_CONTROL_BYTES + capacity
        fd = ring_fd(size)
        try:
            self._mm = mmap.mmap(fd, size)
        except OSError:
            os.close(fd)
            raise
        # Touch every page now, so the loop never takes a page fault in the ring.
        zeros = bytes(min(size, 1 << 20))
        for off in range(0, size, len(zeros)):
            n = min(len(zeros), size - off)
            self._mm[off:off + n] = zeros[:n]
        self._ctl = memoryview(self._mm)[:RING_CONTROL_BYTES].cast("Q")
        # The data, as a memoryview: cycle() copies a record into a slice of it (no offset of
        # the control page to add, no new int objects for the slice bounds).
        self._data = memoryview(self._mm)[RING_CONTROL_BYTES:]
        self._ctl[RING_W_CAPACITY] = capacity
        self._ctl[RING_W_MAGIC] = RING_MAGIC
        # The write position (published in ctl[RING_W_WRITE]) is base + off, kept by the cursor
        # (RingCursor: the compiled one, or PyRingCursor): base, where the ring's current lap
        # started; off, the offset in the data; room_end, the offset up to which cycle() and the
        # loop's staged put may write without looking further (-1 while nothing may be written);
        # handed, the records accepted. _limit: the writer's position + capacity, as last read
        # (the position may grow up to it).
        self._pos = RingCursor(self._data, self._ctl, RING_W_WRITE)
        self._limit = capacity
        return fd

    def _close_ring(self) -> None:
        self._pos.release()  # (its hold on the buffers first: they cannot be released under it)
        self._ctl.release()
        self._data.release()
        self._mm.close()

    def _room(self, w_new: int) -> bool:
        """Room for the ring to reach position ``w_new``? (reads the writer's position)"""
        if w_new <= self._limit:
            return True
        self._limit = int(self._ctl[RING_W_READ]) + self._cap
        self._update_room()
        return w_new <= self._limit

    def _update_room(self) -> None:
        """cycle() writes straight into the ring while there is no backlog, the writer is not
        known dead, drops are reported and the recorder is open; up to _room_end."""
        fast = not (self._backlog or self.writer_dead or self.closed or self.dropped != self._stats_sent_dropped)
        self._pos.room_end = min(self._cap, self._limit - self._pos.base) if fast else -1

    def _ring_put(self, data) -> bool:
        """Copy whole records (``data``) in, contiguous, after a wrap marker if they would
        straddle the end; False when there is no room (nothing written)."""
        n, off, cap = len(data), self._pos.off, self._cap
        if n > cap:
            return False
        skip = cap - off if off + n > cap else 0  # to the start of the next lap
        if not self._room(self._pos.base + off + skip + n):
            return False
        if skip:
            self._mm[RING_CONTROL_BYTES + off] = KIND_WRAP
        if off + n > cap:  # (at off == cap exactly the next lap starts without a marker)
            self._pos.base += cap
            off = 0
        p = RING_CONTROL_BYTES + off
        self._mm[p:p + n] = data
        self._pos.off = off = off + n
        self._ctl[RING_W_WRITE] = self._pos.base + off
        self._update_room()
        return True

    def _ring_unread(self) -> list[int]:
        """The kinds of the records handed over but not (yet) taken by the writer, in order (a
        cycle with frames counts as its two records)."""
        r, w, cap, mm = int(self._ctl[RING_W_READ]), self._pos.base + self._pos.off, self._cap, self._mm
        kinds = []
        while r < w:
            off = r % cap
            p = RING_CONTROL_BYTES + off
            if mm[p] == KIND_WRAP:
                r += cap - off
                continue
            kind, length = RECORD_HEADER.unpack_from(mm, p)
            if kind == KIND_CYCLE_FRAMES:
                kinds += [KIND_CYCLE, KIND_FRAMES] if CYCLE_FRAMES_HEADER.unpack_from(mm, p)[2] else [KIND_CYCLE]
            else:
                kinds.append(kind)
            r += RECORD_HEADER.size + length
        return kinds

    # --- packing -------------------------------------------------------------------------------
    @staticmethod
    def pack_frame(t_ns: int, frame_id: int, flags: int, data: bytes) -> bytes:
        """One frame, packed as a frame group of its own (logs.schema.pack_frames)."""
        return pack_frames(t_ns, (frame_id,), (flags,), (data,))

    def cycle(self, header: tuple, values: np.ndarray | bytes, frames: list[bytes] | memoryview) -> None:
        """One cycle record, and the CAN frames it sent and received. ``values``: the float64
        array of the layout (C-contiguous), or its bytes already packed little-endian.
        ``frames``: the packed frames (``pack_frame`` each), as a list, or already back to back
        in one bytes-like object (a memoryview of a staging buffer, as the loop passes). Nothing
        of ``values`` or ``frames`` is kept: the caller may refill them at once.

        The common case (room in the ring, not at its end, nothing waiting) writes the record
        straight into the ring: one struct pack, a copy of the values, one of the frames, one
        store of the write position. No system call, no lock, nothing for the writer to wake.

        Staged: with ``header`` None, ``values`` is the whole ring record, built by the caller
        (a bytes-like object of format ``B``: CYCLE_FRAMES_HEADER packed, the values, then the
        frames; see logs.schema STAGE_*) and ``frames`` the number of frame bytes at its end:
        handing it over is then one copy (the loop's path: its record is staged in place)."""
        if header is None:  # a staged record: see cycle's doc
            off = self._pos.off
            end = off + len(values)
            if end > self._pos.room_end:
                self._room(self._pos.base + end)
                if end > self._pos.room_end:
                    if self.closed:
                        raise LogError("recorder is closed")
                    return self._write(bytes(values), _CYCLE_FRAMES_KINDS if frames else _CYCLE_KINDS)
            self._data[off:end] = values
            self._pos.off = end
            self._ctl[RING_W_WRITE] = self._pos.base + end
            self._pos.handed += 2 if frames else 1
            return
        fb = frames if frames.__class__ is memoryview else (
            _join(frames) if isinstance(frames, (list, tuple)) else frames)
        if values.__class__ is bytes:
            nv = len(values)
        elif values is self._values:
            nv = self._values_nbytes
        elif values.__class__ is _NDARRAY and values.dtype is _F8 and values.flags.c_contiguous:
            self._values, self._values_nbytes = values, nv = values, values.nbytes
        else:
            return self._cycle_slow(header, values, fb)
        nf = fb.nbytes if fb.__class__ is memoryview else len(fb)
        off = self._pos.off
        end = off + CYCLE_FRAMES_HEADER.size + nv + nf
        if end > self._pos.room_end:
            self._room(self._pos.base + end)  # read the writer's position again
            if end > self._pos.room_end:  # ring full or at its end, backlog, writer dead, closed...
                return self._cycle_slow(header, values, fb)
        mm = self._mm
        p = RING_CONTROL_BYTES + off
        h0, h1, h2, h3, h4, h5, h6, h7, h8, h9 = header
        CYCLE_FRAMES_HEADER.pack_into(mm, p, KIND_CYCLE_FRAMES, end - off - RECORD_HEADER.size, nf,
                                      h0, h1, h2, h3, h4, h5, h6, h7, h8, h9)
        p += CYCLE_FRAMES_HEADER.size
        mm[p:p + nv] = values
        p += nv
        mm[p:p + nf] = fb
        self._pos.off = end
        self._ctl[RING_W_WRITE] = self._pos.base + end
        self._pos.handed += 2 if nf else 1

    def _cycle_slow(self, header: tuple, values, fb: bytes) -> None:
        if self.closed:
            raise LogError("recorder is closed")
        raw = bytes(values) if isinstance(values, (bytes, bytearray, memoryview)) else (
            np.ascontiguousarray(values, dtype="<f8").tobytes())
        fb = bytes(fb)  # (a view of the caller's buffer, refilled next cycle: copied)
        body = struct.pack("<I", len(fb)) + CYCLE_HEADER.pack(*header) + raw + fb
        self._write(RECORD_HEADER.pack(KIND_CYCLE_FRAMES, len(body)) + body,
                    _CYCLE_FRAMES_KINDS if fb else _CYCLE_KINDS)

    def setpoint(self, t_ns: int, record: dict) -> None:
        self._put(KIND_SETPOINT, json.dumps({"t_ns": t_ns, **record}).encode())

    def event(self, t_ns: int, level: int, name: str, message: str) -> None:
        rec = {"t_ns": t_ns, "level": level, "name": name, "message": message, "file": "", "line": 0}
        self._put(KIND_EVENT, json.dumps(rec).encode())

    def perturbation(self, t_ns: int, force, cycle: int | None = None, source: str = "sim") -> None:
        """A known external force on the end-point, held from ``cycle`` (or ``t_ns``) until the
        next call (``/hil/perturbation``, see logs.schema.PERTURBATION_SCHEMA)."""
        rec = {"t_ns": int(t_ns), "cycle": cycle, "force": [float(f) for f in force], "source": source}
        self._put(KIND_PERTURBATION, json.dumps(rec).encode())

    def config(self, t_ns: int, record: dict) -> None:
        """The config in force from ``record["from_cycle"]`` on (hil.config.Config.as_record), after
        a reload: /hil/config, and the "config" metadata of the files that follow."""
        self._put(KIND_CONFIG, json.dumps({**record, "t_ns": t_ns}).encode())

    def _stats_payload(self) -> bytes:
        body = json.dumps({"t_ns": time.time_ns(), "handed": self._pos.handed, "dropped": self.dropped}).encode()
        return RECORD_HEADER.pack(KIND_STATS, len(body)) + body

    def _put(self, kind: int, payload: bytes) -> None:
        if self.closed:
            raise LogError("recorder is closed")
        self._write(RECORD_HEADER.pack(kind, len(payload)) + payload, [kind])

    # --- the rare paths: ring full, backlog, dead writer ------------------------------------------
    def _write(self, data: bytes, kinds: list[int]) -> None:
        """Whole records (``kinds``: theirs, in order) into the ring, or behind the backlog."""
        n = len(kinds)
        if self.writer_dead:
            self.dropped += n
            return
        self._drain_backlog()
        if not self._backlog:
            if self._ring_put(data):
                self._pos.handed += n
                self._update_room()
                return
            self._check_writer()  # the ring is full: is the writer still there?
            if self.writer_dead:
                self.dropped += n
                return
        elif time.monotonic() - self._checked_at >= CHECK_WRITER_S:
            self._check_writer()
            if self.writer_dead:
                self.dropped += n
                return
        if self._backlog_bytes + len(data) > self.max_backlog_bytes:
            self.dropped += n
        else:
            self._backlog.append((data, kinds))
            self._backlog_bytes += len(data)
            self._pos.handed += n
        self._update_room()

    def _drain_backlog(self) -> None:
        """Backlog into the ring, as far as there is room; then the drop count, if it changed
        (the writer records a warning on /hil/log)."""
        while self._backlog:
            data, _kinds = self._backlog[0]
            if not self._ring_put(data):
                return
            self._backlog.popleft()
            self._backlog_bytes -= len(data)
        if self.dropped != self._stats_sent_dropped and not self.writer_dead:
            if self._ring_put(self._stats_payload()):
                self._stats_sent_dropped = self.dropped

    def _check_writer(self) -> None:
        """Is the writer process still there (one waitpid)? If it has ended, count what it left
        unread as dropped. Only on the rare paths: ring full, flush(), close()."""
        self._checked_at = time.monotonic()
        if not self.writer_dead and self.proc.poll() is not None:
            self._writer_died()

    def _writer_died(self) -> None:
        """Everything not yet taken by the writer is lost: count it as dropped, stop queueing."""
        self.writer_dead = True
        self._pos.room_end = -1
        self._lose_backlog()
        lost = sum(kind != KIND_STATS for kind in self._ring_unread())
        self._pos.handed -= lost
        self.dropped += lost

    def _lose_backlog(self) -> None:
        lost = sum(len(k) for _d, k in self._backlog)
        self._backlog.clear()
        self._backlog_bytes = 0
        self._pos.handed -= lost
        self.dropped += lost

    # --- public helpers ---------------------------------------------------------------------------
    def flush(self) -> None:
        """Move what waits in the backlog into the ring as far as it has room, and look at the
        writer process (never blocks). Records are in the ring as soon as they are handed over:
        there is nothing else to send."""
        if self.closed:
            return
        self._check_writer()
        if not self.writer_dead:
            self._drain_backlog()
        self._update_room()

    @property
    def backlog_bytes(self) -> int:
        return self._backlog_bytes

    def close(self, timeout_s: float = 30.0) -> dict:
        """Hand over what is left and the final counts, close the writer's stdin (it then takes
        what is left in the ring and finishes the file), wait for it; returns its counts."""
        if self.closed:
            return self._result
        deadline = time.monotonic() + timeout_s
        while not self.writer_dead:
            if self.proc.poll() is not None:
                self._writer_died()
                break
            self._drain_backlog()
            if not self._backlog and self._ring_put(self._stats_payload()):
                break
            if time.monotonic() >= deadline:
                self._lose_backlog()  # the writer took nothing for timeout_s: counted, not kept
                break
            time.sleep(0.001)
        self.closed = True
        self._pos.room_end = -1
        try:
            self.proc.stdin.close()
        except BrokenPipeError:
            pass
        self.proc.stdin = None  # communicate() must not touch it again
        try:
            out, _ = self.proc.communicate(timeout=max(1.0, deadline - time.monotonic()))
        except subprocess.TimeoutExpired as exc:
            self.proc.kill()
            self.proc.wait()
            self._close_ring()
            raise LogError(f"MCAP writer did not finish {self.path} within {timeout_s} s") from exc
        if self.proc.returncode != 0:
            if not self.writer_dead:
                self._writer_died()
            self._close_ring()
            how = (f"was killed by signal {-self.proc.returncode}" if self.proc.returncode < 0
                   else f"exited with status {self.proc.returncode}")
            raise LogError(f"MCAP writer {how} for {self.path}; the records it had not taken were "
                           f"lost ({self.dropped} dropped in all); `hil logs recover` reads what it wrote")
        self._close_ring()
        self._result = json.loads(out.decode().strip().splitlines()[-1])
        self._result["dropped"] = self.dropped
        return self._result
