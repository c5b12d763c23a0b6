"""The loop's side of recording: pack records and hand them to the writer process, never block.

Records go down a pipe to ``python -m logs.writer``. The pipe is non-blocking and enlarged to
1 MiB; if it is full, records wait in a local backlog (in order) and go out on the next call.
Only if the backlog outgrows ``max_backlog_bytes`` (the writer is dead or far behind) are new
records dropped, and each dropped record is counted in ``dropped``: never silently. The counts
also go to the writer (as soon as the pipe takes them, and at close), which records a warning
on ``/hil/log`` and the final counts as ``recorder`` metadata, so ``hil logs info`` shows them.

Rotation (``rotate_mib``, ``rotate_s``) and the chunk-close interval (``flush_s``) are the writer
process's options (see :mod:`logs.writer`); the defaults are one file and a chunk closed at least
every 0.5 s.

Single-threaded by design: only the loop thread calls it.
"""
from __future__ import annotations

import collections
import fcntl
import json
import os
import select
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

from hil.errors import LogError
from logs.schema import (
    CYCLE_HEADER,
    FRAME_HEADER,
    KIND_CYCLE,
    KIND_EVENT,
    KIND_FRAMES,
    KIND_META,
    KIND_PERTURBATION,
    KIND_SETPOINT,
    KIND_STATS,
    RECORD_HEADER,
)
from logs.writer import FLUSH_S, Policy

F_SETPIPE_SZ = 1031
PIPE_BYTES = 1 << 20


class Recorder:
    def __init__(self, path: str | Path, meta: dict, max_backlog_bytes: int = 256 << 20, *,
                 rotate_mib: float | None = None, rotate_s: float | None = None,
                 flush_s: float | None = FLUSH_S, batch_records: int = 16, batch_s: float = 0.02):
        """path: the .mcap file (with rotation, files ``<stem>-0001.mcap``... beside it).
        rotate_mib / rotate_s: start a new file every N MiB / N s of recorded time (None: off).
        flush_s: the writer closes a chunk at least this often [s] (None: only when full).
        batch_records / batch_s: records are written down the pipe in batches of this many, or
        at least this often [s]; a process killed outright loses at most that batch."""
        self.batch_records = max(1, int(batch_records))
        self.batch_s = float(batch_s)
        self._pending: list[bytes] = []
        self._pending_n = 0
        self._pending_t0 = 0.0
        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        try:
            Policy(rotate_mib, rotate_s, flush_s)
        except ValueError as exc:
            raise LogError(f"recorder for {self.path}: {exc}") from exc
        args = [sys.executable, "-m", "logs.writer", str(self.path),
                "--flush-s", str(flush_s or 0)]
        if rotate_mib is not None:
            args += ["--rotate-mib", repr(float(rotate_mib))]
        if rotate_s is not None:
            args += ["--rotate-s", repr(float(rotate_s))]
        self.rotate_mib, self.rotate_s, self.flush_s = rotate_mib, rotate_s, flush_s
        try:
            self.proc = subprocess.Popen(
                args,
                stdin=subprocess.PIPE, stdout=subprocess.PIPE, start_new_session=True,
            )
        except OSError as exc:
            raise LogError(f"cannot start the MCAP writer process: {exc}") from exc
        ready = self._wait_ready(10.0)
        if ready != "ready":
            self.proc.kill()
            raise LogError(f"the MCAP writer for {self.path} did not start (said {ready!r})")
        self._fd = self.proc.stdin.fileno()
        try:
            fcntl.fcntl(self._fd, F_SETPIPE_SZ, PIPE_BYTES)
        except OSError:
            pass  # the default 64 KiB pipe still works; the backlog absorbs bursts
        os.set_blocking(self._fd, False)
        self._backlog: collections.deque[memoryview] = collections.deque()
        self._backlog_bytes = 0
        self.max_backlog_bytes = max_backlog_bytes
        self.handed = 0  # records accepted (written or queued)
        self.dropped = 0  # records lost because the backlog was full
        self._stats_sent_dropped = 0  # the dropped count the writer was last told
        self.closed = False
        self._put(KIND_META, json.dumps(meta).encode())

    def _wait_ready(self, timeout_s: float) -> str:
        r, _, _ = select.select([self.proc.stdout], [], [], timeout_s)
        if not r:
            return "<nothing within %g s>" % timeout_s
        return self.proc.stdout.readline().decode(errors="replace").strip()

    # --- packing -------------------------------------------------------------------------------
    @staticmethod
    def pack_frame(t_ns: int, frame_id: int, flags: int, data: bytes) -> bytes:
        return FRAME_HEADER.pack(t_ns, frame_id, flags, len(data)) + bytes(data)

    def cycle(self, header: tuple, values: np.ndarray | bytes, frames: list[bytes]) -> None:
        """One cycle record, and the CAN frames it sent and received. ``values``: the float64
        array of the layout, or its bytes already packed little-endian."""
        raw = values if isinstance(values, bytes) else values.astype("<f8", copy=False).tobytes()
        body = CYCLE_HEADER.pack(*header) + raw
        parts = [RECORD_HEADER.pack(KIND_CYCLE, len(body)), body]
        if frames:
            fb = b"".join(frames)
            parts += [RECORD_HEADER.pack(KIND_FRAMES, len(fb)), fb]
        self._write(b"".join(parts), 2 if frames else 1)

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

    def _stats_payload(self) -> bytes:
        body = json.dumps({"t_ns": time.time_ns(), "handed": self.handed, "dropped": self.dropped}).encode()
        return RECORD_HEADER.pack(KIND_STATS, len(body)) + body

    def _put(self, kind: int, payload: bytes) -> None:
        self._write(RECORD_HEADER.pack(kind, len(payload)) + payload, 1)

    # --- non-blocking hand-off -----------------------------------------------------------------
    def _flush_backlog(self) -> None:
        while self._backlog:
            head = self._backlog[0]
            try:
                n = os.write(self._fd, head)
            except BlockingIOError:
                return
            except BrokenPipeError:
                return
            self._backlog_bytes -= n
            if n < len(head):
                self._backlog[0] = head[n:]
                return
            self._backlog.popleft()

    def _write(self, data: bytes, n_records: int) -> None:
        """Queue a record; the queue goes down the pipe in one write per ``batch_records``
        records or ``batch_s`` seconds, whichever comes first. One pipe write per cycle cost
        ~3-5 us and woke the writer; batching takes that off most cycles (and off the p99)."""
        if self.closed:
            raise LogError("recorder is closed")
        pending = self._pending
        if not pending:
            self._pending_t0 = time.monotonic()
        pending.append(data)
        self._pending_n += n_records
        if len(pending) >= self.batch_records or time.monotonic() - self._pending_t0 >= self.batch_s:
            self.flush()

    def flush(self) -> None:
        """Send the queued records now (also done by close())."""
        if self._pending:
            data, n = b"".join(self._pending), self._pending_n
            self._pending.clear()
            self._pending_n = 0
            self._emit(data, n)

    def _emit(self, data: bytes, n_records: int) -> None:
        if self._backlog:
            self._flush_backlog()
        if self.dropped != self._stats_sent_dropped and not self._backlog:
            # Tell the writer about drops once the pipe takes records again (rare path).
            self._stats_sent_dropped = self.dropped
            data = self._stats_payload() + data
        if not self._backlog:
            try:
                n = os.write(self._fd, data)
            except BlockingIOError:
                n = 0
            except BrokenPipeError:
                self.dropped += n_records
                return
            if n == len(data):
                self.handed += n_records
                return
            data = data[n:]
        if self._backlog_bytes + len(data) > self.max_backlog_bytes:
            self.dropped += n_records
            return
        self._backlog.append(memoryview(data))
        self._backlog_bytes += len(data)
        self.handed += n_records

    @property
    def backlog_bytes(self) -> int:
        return self._backlog_bytes

    def close(self, timeout_s: float = 30.0) -> dict:
        """Send what is left, close the pipe, wait for the writer; returns its counts."""
        if self.closed:
            return self._result
        deadline = time.monotonic() + timeout_s
        self.flush()
        if self.proc.poll() is None:
            final = self._stats_payload()
            self._backlog.append(memoryview(final))
            self._backlog_bytes += len(final)
        while self._backlog and time.monotonic() < deadline and self.proc.poll() is None:
            self._flush_backlog()
            if self._backlog:
                time.sleep(0.001)
        self.closed = True
        try:
            self.proc.stdin.close()
        except BrokenPipeError:
            pass
        self.proc.stdin = None  # communicate() must not touch it again
        try:
            out, _ = self.proc.communicate(timeout=max(1.0, deadline - time.monotonic()))
        except subprocess.TimeoutExpired as exc:
            self.proc.kill()
            raise LogError(f"MCAP writer did not finish {self.path} within {timeout_s} s") from exc
        if self.proc.returncode != 0:
            how = (f"was killed by signal {-self.proc.returncode}" if self.proc.returncode < 0
                   else f"exited with status {self.proc.returncode}")
            raise LogError(f"MCAP writer {how} for {self.path}; records in flight were lost "
                           f"({self.dropped} dropped here); `hil logs recover` reads what it wrote")
        self._result = json.loads(out.decode().strip().splitlines()[-1])
        self._result["dropped"] = self.dropped
        return self._result
