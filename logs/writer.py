"""The MCAP writer process: ``python -m logs.writer OUT.mcap [options]``.

It runs apart from the control loop, so JSON encoding, compression and chunk flushes (which stall
for milliseconds) never touch the loop's thread or its GIL. Records come from a shared-memory
ring (``--ring-fd N``, the file descriptor of the ring the loop writes into, see
:mod:`logs.recorder` and the layout in :mod:`logs.schema`), polled every ``POLL_S``, or, without
a ring, on stdin. With a ring, stdin is only the loop's lifeline: nothing is written to it, and
it reads EOF when the loop closes it or when the loop's process dies (killed or not). Then, or
when this process finds it has a new parent, it takes every record left in the ring, writes the
summary and exits, so even a SIGKILLed run leaves a complete, indexed file. It ignores SIGINT: a
Ctrl-C in the terminal stops the loop, which then closes the pipe.

Crash safety of the writer itself: the chunk in progress is closed and handed to the OS at least
every ``--flush-s`` seconds (default 0.5 s), so if this process is SIGKILLed, everything but the
last interval is in the file and ``hil logs recover`` reads it back with a streaming reader.

Rotation (``--rotate-mib``, ``--rotate-s``): a new file ``run-0001.mcap``, ``run-0002.mcap``...
per N MiB or N s of recorded time. A file only ever ends just before a cycle record, so every
cycle, with the CAN frames of that cycle, is in exactly one file; each file has its own header,
schemas, channels, the config and run metadata, and a ``segment`` metadata record.

It prints ``ready`` once the file is open (the loop waits for it, so the writer's start-up does
not compete with the first cycles) and, on exit, one JSON line of counts.
"""
from __future__ import annotations

import argparse
import json
import os
import select
import signal
import struct
import sys
import time
from pathlib import Path

import numpy as np
import orjson
from mcap.writer import CompressionType, Writer

from logs.ring import RingReader, parse_records
from logs.schema import (
    CAN_FRAMES_SCHEMA,
    CONFIG_SCHEMA,
    CYCLE_HEADER,
    EVENT_BAD_RECORD,
    EVENT_RECORDS_DROPPED,
    FOXGLOVE_LOG_SCHEMA,
    FRAME_BUS_SHIFT,
    FRAME_FD,
    FRAME_REJECTED,
    FRAME_TX,
    KIND_CONFIG,
    KIND_CYCLE,
    KIND_CYCLE_FRAMES,
    KIND_EVENT,
    KIND_FRAMES,
    KIND_META,
    KIND_PERTURBATION,
    KIND_SETPOINT,
    KIND_STATS,
    META_RECORDER,
    META_SEGMENT,
    PERTURBATION_SCHEMA,
    SETPOINT_SCHEMA,
    TOPIC_CAN,
    TOPIC_CONFIG,
    TOPIC_CYCLE,
    TOPIC_LOG,
    TOPIC_PERTURBATION,
    TOPIC_SETPOINT,
    CycleLayout,
    cycle_json_schema,
    cycle_message,
    log_message,
    segment_path,
    unpack_frames,
)

# A chunk is compressed in one call when it fills: 64 KiB of these records takes ~80 us of zstd
# here, 256 KiB ~300 us (up to a few ms on a slow moment), which is time the CPU's other tasks wait.
CHUNK_SIZE = 64 * 1024
FLUSH_S = 0.5
# Read in batches: sleeping between reads means the loop's pipe writes find no reader blocked in
# read() and wake nobody. Woken per write, this process took the loop's core often enough to
# cost ~200 deadline misses in 3 s (measured, 2-link at 1 kHz).
BATCH_SLEEP_S = 0.010
READ_BYTES = 1 << 20
# The ring is polled this often (the loop never wakes this process: it only writes memory).
POLL_S = 0.010
# Work comes in slices of at most SLICE_S, SLICE_REST_S apart, until the ring is drained. On this
# VM a burst of work on a CPU delays Zenoh's delivery there by about the burst's length, whatever
# its policy (a SCHED_IDLE burner's too), so a 10 ms poll's batch done in one go (~1 ms of JSON
# and MCAP work at 1 kHz) was ~1 ms added to the setpoint latency's tail. Measured with
# hil.bench.setpoint_latency: see docs/logs.md, "The hand-off ring".
SLICE_S = 0.000100
SLICE_REST_S = 0.000100
LOG_WARNING, LOG_ERROR = 3, 4


def close_chunk(writer: Writer) -> None:
    """Finish the chunk in progress and hand everything buffered to the OS.

    The one place that relies on ``mcap.writer.Writer.flush`` (public since mcap 1.6: "finishes
    the chunk in progress, if any, writes everything buffered so far to the output stream, and
    flushes the stream"). Bytes handed to the OS survive a SIGKILL of this process.
    """
    writer.flush()


if not hasattr(Writer, "flush"):  # pragma: no cover - depends on the installed mcap
    raise ImportError("logs.writer needs mcap >= 1.6 (Writer.flush closes a chunk on demand)")


# JSON bytes of one message: orjson (compact, the shortest repr that round-trips each float, like
# Python's json; NaN and infinity as null) at about a third of the json module's cost here.
json_bytes = orjson.dumps


class Policy:
    """When to close a chunk and when to start a new file."""

    def __init__(self, rotate_mib: float | None = None, rotate_s: float | None = None,
                 flush_s: float | None = FLUSH_S):
        for name, v in (("rotate_mib", rotate_mib), ("rotate_s", rotate_s), ("flush_s", flush_s)):
            if v is not None and not v > 0:
                raise ValueError(f"{name} = {v!r}: must be a positive number or None (off)")
        self.rotate_bytes = None if rotate_mib is None else int(rotate_mib * (1 << 20))
        self.rotate_ns = None if rotate_s is None else int(rotate_s * 1e9)
        self.flush_s = flush_s

    @property
    def rotating(self) -> bool:
        return self.rotate_bytes is not None or self.rotate_ns is not None


def config_metadata(record: dict) -> dict[str, str]:
    """A config record (logs.schema.CONFIG_SCHEMA) as MCAP metadata, whose values are strings:
    numbers and booleans as JSON writes them (logs.reader.recorded_config reads them back)."""
    return {k: v if isinstance(v, str) else json.dumps(v) for k, v in record.items() if k != "t_ns"}


class Segment:
    """One MCAP file of the run: its writer, channels and counts."""

    def __init__(self, path: Path, index: int):
        self.path, self.index = path, index
        self.file = open(path, "wb")
        self.w = Writer(self.file, chunk_size=CHUNK_SIZE, compression=CompressionType.ZSTD)
        self.w.start(profile="", library="hil-impedance")
        self.file.flush()  # the file is an MCAP from the start, even if this process dies now
        self.counts = {"cycles": 0, "frames": 0, "setpoints": 0, "events": 0, "perturbations": 0}
        self.first_cycle: int | None = None
        self.last_cycle: int | None = None
        self.first_t_ns: int | None = None
        self.ch: dict[str, int] = {}

    def _channel(self, topic: str, schema: dict) -> None:
        sid = self.w.register_schema(name=schema["title"], encoding="jsonschema",
                                     data=json.dumps(schema).encode())
        self.ch[topic] = self.w.register_channel(topic=topic, message_encoding="json", schema_id=sid)

    def open_channels(self, layout: CycleLayout, meta: dict, segment: dict | None) -> None:
        self._channel(TOPIC_CYCLE, cycle_json_schema(layout))
        self._channel(TOPIC_CAN, CAN_FRAMES_SCHEMA)
        self._channel(TOPIC_SETPOINT, SETPOINT_SCHEMA)
        self._channel(TOPIC_LOG, FOXGLOVE_LOG_SCHEMA)
        self._channel(TOPIC_PERTURBATION, PERTURBATION_SCHEMA)
        self.w.add_metadata("config", config_metadata(meta["config"]))
        self.w.add_metadata("run", {k: str(v) for k, v in meta["run"].items()})
        if segment is not None:
            self.w.add_metadata(META_SEGMENT, {k: str(v) for k, v in segment.items()})
        self.file.flush()

    def size(self) -> int:
        return self.file.tell()

    def finish(self, extra_meta: dict[str, dict] | None = None) -> None:
        for name, data in (extra_meta or {}).items():
            self.w.add_metadata(name, {k: str(v) for k, v in data.items()})
        self.w.finish()
        self.file.close()

    def summary(self) -> dict:
        return dict(self.counts, path=str(self.path), first_cycle=self.first_cycle,
                    last_cycle=self.last_cycle)


class McapSink:
    """Turns hand-off records into MCAP messages, across one or more files."""

    def __init__(self, path: str | Path, policy: Policy | None = None):
        self.base = Path(path)
        self.policy = policy or Policy()
        self.layout: CycleLayout | None = None
        self.meta: dict | None = None
        self.segments: list[Segment] = []
        self.seg = self._new_segment()
        self.counts = {"cycles": 0, "frames": 0, "setpoints": 0, "events": 0, "perturbations": 0,
                       "unknown_records": 0, "bad_records": 0, "chunk_flushes": 0}
        self.first_cycle: int | None = None
        self.last_cycle: int | None = None
        self.recorder_stats: dict | None = None
        self._pending = 0  # messages added since the last chunk close
        self._last_flush = time.monotonic()

    # --- files ---------------------------------------------------------------------------------
    def _new_segment(self) -> Segment:
        index = len(self.segments) + 1
        path = segment_path(self.base, index) if self.policy.rotating else self.base
        seg = Segment(path, index)
        self.segments.append(seg)
        return seg

    def _segment_meta(self, first_cycle: int | None) -> dict | None:
        if not self.policy.rotating:
            return None
        prev = self.segments[-2].path.name if len(self.segments) > 1 else ""
        return {"index": self.seg.index, "previous": prev,
                "first_cycle": "" if first_cycle is None else first_cycle,
                "rotate_mib": "" if self.policy.rotate_bytes is None else self.policy.rotate_bytes / (1 << 20),
                "rotate_s": "" if self.policy.rotate_ns is None else self.policy.rotate_ns / 1e9}

    def _rotate(self, first_cycle: int) -> None:
        old = self.seg
        self.seg = self._new_segment()
        old.finish({META_SEGMENT + "_end": {"cycles": old.counts["cycles"],
                                            "first_cycle": old.first_cycle, "last_cycle": old.last_cycle,
                                            "next": self.seg.path.name}})
        self.seg.open_channels(self.layout, self.meta, self._segment_meta(first_cycle))
        self._pending = 0

    def _should_rotate(self, t_ns: int) -> bool:
        seg, p = self.seg, self.policy
        if not p.rotating or seg.counts["cycles"] == 0:
            return False
        if p.rotate_ns is not None and t_ns - seg.first_t_ns >= p.rotate_ns:
            return True
        return p.rotate_bytes is not None and seg.size() >= p.rotate_bytes

    # --- chunks --------------------------------------------------------------------------------
    def maybe_flush(self, now: float | None = None) -> None:
        """Close the chunk in progress if it holds messages older than ``flush_s``."""
        if self.policy.flush_s is None or not self._pending:
            return
        now = time.monotonic() if now is None else now
        if now - self._last_flush >= self.policy.flush_s:
            close_chunk(self.seg.w)
            self.counts["chunk_flushes"] += 1
            self._pending = 0
            self._last_flush = now

    def flush_timeout(self) -> float | None:
        """Seconds until a flush is due (None: nothing pending, wait for input)."""
        if self.policy.flush_s is None or not self._pending:
            return None
        return max(0.0, self._last_flush + self.policy.flush_s - time.monotonic())

    def _add(self, topic: str, t_ns: int, rec: dict, sequence: int = 0) -> None:
        # orjson writes NaN and infinity (a failed law's terms) as null, as standard JSON has it.
        self.seg.w.add_message(self.seg.ch[topic], log_time=t_ns, publish_time=t_ns,
                               sequence=sequence, data=json_bytes(rec))
        if not self._pending:
            self._last_flush = time.monotonic()  # the age of the oldest unflushed message
        self._pending += 1

    # --- records -------------------------------------------------------------------------------
    def on_meta(self, payload: bytes) -> None:
        self.meta = json.loads(payload)
        self.layout = CycleLayout(self.meta["n_joints"], self.meta["task_dim"])
        self.seg.open_channels(self.layout, self.meta, self._segment_meta(None))

    def on_cycle(self, payload: bytes) -> None:
        (cycle, t_mono, t_wall, faults, rejected, missing, overrun, health, commands,
         category) = CYCLE_HEADER.unpack_from(payload)
        if self._should_rotate(t_wall):
            self._rotate(cycle)
        values = np.frombuffer(payload, dtype="<f8", offset=CYCLE_HEADER.size)
        if len(values) != self.layout.size:
            raise ValueError(f"cycle {cycle} carries {len(values)} values; the layout for "
                             f"{self.layout.n_joints} joints, task dim {self.layout.task_dim} has {self.layout.size}")
        rec = cycle_message((cycle, t_mono, t_wall, faults, rejected, missing, overrun, health, commands,
                             category), values, self.layout)
        self._add(TOPIC_CYCLE, t_wall, rec, sequence=cycle)
        seg = self.seg
        seg.counts["cycles"] += 1
        self.counts["cycles"] += 1
        if seg.first_cycle is None:
            seg.first_cycle, seg.first_t_ns = cycle, t_wall
        seg.last_cycle = cycle
        if self.first_cycle is None:
            self.first_cycle = cycle
        self.last_cycle = cycle

    def on_frames(self, payload: bytes) -> None:
        """The frames of the cycle recorded last (they follow its record; frame groups, see
        logs.schema): one /hil/can message, at the first frame's time."""
        rows = unpack_frames(payload)
        frames = [{"t_ns": t, "id": fid, "dir": "tx" if flags & FRAME_TX else "rx",
                   "fd": bool(flags & FRAME_FD), "rejected": bool(flags & FRAME_REJECTED),
                   "dlc": len(data), "data": list(data)}
                  for t, fid, flags, data in rows]
        if any(row[2] >> FRAME_BUS_SHIFT for row in rows):
            # an arm on several buses: each frame says its bus (absent: bus 0, a one-bus arm's)
            for f, row in zip(frames, rows):
                f["bus"] = row[2] >> FRAME_BUS_SHIFT
        if frames:
            self._add(TOPIC_CAN, frames[0]["t_ns"], {"cycle": self.last_cycle, "frames": frames})
            self._count("frames", len(frames))

    def on_cycle_frames(self, payload) -> None:
        """The ring's combined record: the cycle, then its frames (see logs.schema)."""
        mv = memoryview(payload)
        (nf,) = struct.unpack_from("<I", mv)
        if not 4 + CYCLE_HEADER.size + nf <= len(mv):
            raise ValueError(f"cycle record of {len(mv)} bytes cannot hold {nf} frame bytes")
        self.on_cycle(mv[4:len(mv) - nf])
        if nf:
            self.on_frames(mv[len(mv) - nf:])

    def _count(self, key: str, n: int = 1) -> None:
        self.seg.counts[key] += n
        self.counts[key] += n

    def on_setpoint(self, payload: bytes) -> None:
        rec = json.loads(payload)
        self._add(TOPIC_SETPOINT, int(rec.pop("t_ns")), rec)
        self._count("setpoints")

    def on_event(self, payload: bytes) -> None:
        rec = json.loads(payload)
        t = int(rec.pop("t_ns"))
        self._log(t, rec)

    def _log(self, t: int, rec: dict) -> None:
        rec["timestamp"] = {"sec": t // 1_000_000_000, "nsec": t % 1_000_000_000}
        self._add(TOPIC_LOG, t, rec)
        self._count("events")

    def _own_log(self, t: int, level: int, name: str, kind: str, text: str) -> None:
        """A /hil/log record of this process's own: ``name`` logs.recorder (the recorder's
        drops, reported in its counts) or logs.writer; the message ``"<kind>: <text>"``."""
        self._log(t, {"level": level, "name": name, "message": log_message(kind, text), "file": "", "line": 0})

    def on_perturbation(self, payload: bytes) -> None:
        rec = json.loads(payload)
        self._add(TOPIC_PERTURBATION, int(rec["t_ns"]), rec)
        self._count("perturbations")

    def on_config(self, payload: bytes) -> None:
        rec = json.loads(payload)
        for key in CONFIG_SCHEMA["required"]:
            if key not in rec:
                raise ValueError(f"config record without {key!r}")
        if TOPIC_CONFIG not in self.seg.ch:  # (a run without a reload has no /hil/config channel)
            self.seg._channel(TOPIC_CONFIG, CONFIG_SCHEMA)
        self._add(TOPIC_CONFIG, int(rec["t_ns"]), rec, sequence=int(rec["from_cycle"]))
        self.meta["config"] = {k: v for k, v in rec.items() if k != "t_ns"}  # for the files that follow

    def on_stats(self, payload: bytes) -> None:
        stats = json.loads(payload)
        before = 0 if self.recorder_stats is None else int(self.recorder_stats.get("dropped", 0))
        self.recorder_stats = stats
        dropped = int(stats.get("dropped", 0))
        if dropped > before and self.meta is not None:
            self._own_log(int(stats.get("t_ns", time.time_ns())), LOG_WARNING, "logs.recorder",
                          EVENT_RECORDS_DROPPED, f"recorder dropped {dropped - before} record(s) "
                                                 f"({dropped} in all): the writer fell behind")

    def handle(self, kind: int, payload: bytes) -> None:
        handler = self._handlers.get(kind)
        if handler is None:
            self.counts["unknown_records"] += 1
            return
        try:
            handler(self, payload)
        except (ValueError, KeyError, TypeError, struct.error) as exc:
            # A malformed record is counted and reported, never the end of the log.
            self.counts["bad_records"] += 1
            if self.counts["bad_records"] == 1 and self.meta is not None:
                self._own_log(time.time_ns(), LOG_ERROR, "logs.writer", EVENT_BAD_RECORD,
                              f"malformed hand-off record (kind {kind}): {exc}")

    def ring_error(self, message: str) -> None:
        self.counts["bad_records"] += 1
        if self.meta is not None:
            self._own_log(time.time_ns(), LOG_ERROR, "logs.writer", EVENT_BAD_RECORD, message)

    _handlers = {KIND_META: on_meta, KIND_CYCLE: on_cycle, KIND_FRAMES: on_frames, KIND_CYCLE_FRAMES: on_cycle_frames,
                 KIND_SETPOINT: on_setpoint, KIND_EVENT: on_event,
                 KIND_PERTURBATION: on_perturbation, KIND_STATS: on_stats, KIND_CONFIG: on_config}

    def finish(self) -> None:
        extra = {}
        if self.recorder_stats is not None:
            extra[META_RECORDER] = {k: v for k, v in self.recorder_stats.items() if k != "t_ns"}
        if self.policy.rotating:
            s = self.seg
            extra[META_SEGMENT + "_end"] = {"cycles": s.counts["cycles"], "first_cycle": s.first_cycle,
                                            "last_cycle": s.last_cycle, "next": ""}
        self.seg.finish(extra)

    def result(self) -> dict:
        return dict(self.counts, first_cycle=self.first_cycle, last_cycle=self.last_cycle,
                    path=str(self.segments[0].path), files=[str(s.path) for s in self.segments],
                    segments=[s.summary() for s in self.segments])


def run(path: str, inp: int = 0, policy: Policy | None = None, announce=None,
        ring: RingReader | None = None) -> dict:
    """Read records until EOF on ``inp`` (from ``ring`` if given, else from ``inp``); returns
    the counts."""
    buf = bytearray()
    sink = McapSink(path, policy)
    if announce is not None:
        announce()
    parent = os.getppid()
    while True:
        timeout = sink.flush_timeout()
        if ring is not None:
            poll = SLICE_REST_S if ring.behind else POLL_S
            timeout = poll if timeout is None else min(timeout, poll)
        readable, _, _ = select.select([inp], [], [], timeout)
        eof = False
        chunk = b""
        if readable:
            chunk = os.read(inp, READ_BYTES)
            if chunk:
                buf += chunk
                consumed = parse_records(buf, sink)
                del buf[:consumed]
            else:
                eof = True
        if ring is not None:
            # A new parent: the loop's process is gone even if something else holds the pipe.
            eof = eof or os.getppid() != parent
            ring.drain(sink, final=eof, budget_s=None if eof else SLICE_S)
        if eof:
            break
        sink.maybe_flush()
        if ring is None and readable and len(chunk) < READ_BYTES:
            time.sleep(BATCH_SLEEP_S)
    sink.finish()
    out = dict(sink.result(), truncated_bytes=len(buf))
    if ring is not None:
        out["ring_records"] = ring.records
    return out


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="python -m logs.writer",
                                description="MCAP writer process: hand-off records on stdin.")
    p.add_argument("out", help="the .mcap file (with rotation: OUT-0001.mcap, ...)")
    p.add_argument("--rotate-mib", type=float, default=None, help="new file every N MiB")
    p.add_argument("--rotate-s", type=float, default=None, help="new file every N s of recorded time")
    p.add_argument("--flush-s", type=float, default=FLUSH_S,
                   help=f"close a chunk at least this often [s, default {FLUSH_S}]; 0 = never")
    p.add_argument("--ring-fd", type=int, default=None,
                   help="read records from the hand-off ring in this inherited file descriptor "
                        "(stdin then only signals the loop's end by EOF)")
    return p


def main(argv=None) -> int:
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    args = build_parser().parse_args(argv)
    try:
        policy = Policy(args.rotate_mib, args.rotate_s, args.flush_s or None)
    except ValueError as exc:
        print(f"logs.writer: {exc}", file=sys.stderr)
        return 2
    ring = None
    if args.ring_fd is not None:
        try:
            ring = RingReader(args.ring_fd)
            os.close(args.ring_fd)  # the mapping stays
        except (OSError, ValueError) as exc:
            print(f"logs.writer: --ring-fd {args.ring_fd}: {exc}", file=sys.stderr)
            return 2

    def announce() -> None:
        sys.stdout.write("ready\n")
        sys.stdout.flush()

    counts = run(args.out, 0, policy, announce, ring)
    try:
        sys.stdout.write(json.dumps(counts) + "\n")
        sys.stdout.flush()
    except BrokenPipeError:  # the loop's process is gone (e.g. SIGKILLed); the file is finished
        try:
            sys.stdout = open(os.devnull, "w")
        except OSError:
            pass
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
