"""The MCAP writer process: ``python -m logs.writer OUT.mcap``, fed records on stdin.

It runs apart from the control loop, so JSON encoding, compression and chunk flushes (which stall
for milliseconds) never touch the loop's thread or its GIL. When its stdin closes — the loop
finished, or the loop's process was killed — it writes the remaining records and the summary and
exits, so even a SIGKILLed run leaves a complete, indexed file. It ignores SIGINT: a Ctrl-C in
the terminal stops the loop, which then closes the pipe.

It prints ``ready`` once the file is open (the loop waits for it, so the writer's start-up does
not compete with the first cycles) and, on exit, one JSON line of counts.
"""
from __future__ import annotations

import json
import os
import signal
import struct
import sys
import time

import numpy as np
from mcap.writer import CompressionType, Writer

from logs.schema import (
    CAN_FRAME_SCHEMA,
    CYCLE_HEADER,
    FOXGLOVE_LOG_SCHEMA,
    FRAME_FD,
    FRAME_HEADER,
    FRAME_REJECTED,
    FRAME_TX,
    KIND_CYCLE,
    KIND_EVENT,
    KIND_FRAMES,
    KIND_META,
    KIND_SETPOINT,
    RECORD_HEADER,
    SETPOINT_SCHEMA,
    TOPIC_CAN,
    TOPIC_CYCLE,
    TOPIC_LOG,
    TOPIC_SETPOINT,
    CycleLayout,
    cycle_json_schema,
)

CHUNK_SIZE = 256 * 1024
# Read in batches: sleeping between reads means the loop's pipe writes find no reader blocked in
# read() and wake nobody. Woken per write, this process took the loop's core often enough to
# cost ~200 deadline misses in 3 s (measured, 2-link at 1 kHz).
BATCH_SLEEP_S = 0.010


class McapSink:
    """Turns hand-off records into MCAP messages."""

    def __init__(self, stream):
        self.w = Writer(stream, chunk_size=CHUNK_SIZE, compression=CompressionType.ZSTD)
        self.w.start(profile="", library="hil-impedance")
        self.layout: CycleLayout | None = None
        self.counts = {"cycles": 0, "frames": 0, "setpoints": 0, "events": 0}
        self.first_cycle: int | None = None
        self.last_cycle: int | None = None

    def _channel(self, topic: str, schema: dict) -> int:
        sid = self.w.register_schema(name=schema["title"], encoding="jsonschema",
                                     data=json.dumps(schema).encode())
        return self.w.register_channel(topic=topic, message_encoding="json", schema_id=sid)

    def meta(self, payload: bytes) -> None:
        meta = json.loads(payload)
        self.layout = CycleLayout(meta["n_joints"], meta["task_dim"])
        self.ch_cycle = self._channel(TOPIC_CYCLE, cycle_json_schema(self.layout))
        self.ch_can = self._channel(TOPIC_CAN, CAN_FRAME_SCHEMA)
        self.ch_sp = self._channel(TOPIC_SETPOINT, SETPOINT_SCHEMA)
        self.ch_log = self._channel(TOPIC_LOG, FOXGLOVE_LOG_SCHEMA)
        self.w.add_metadata("config", {"toml": meta["config_toml"]})
        self.w.add_metadata("run", {k: str(v) for k, v in meta["run"].items()})

    def cycle(self, payload: bytes) -> None:
        (cycle, t_mono, t_wall, faults, rejected, missing, overrun, health, commands,
         category) = CYCLE_HEADER.unpack_from(payload)
        values = np.frombuffer(payload, dtype="<f8", offset=CYCLE_HEADER.size)
        rec = {"cycle": cycle, "t_mono_ns": t_mono, "fault_flags": faults,
               "rejected_frames": rejected, "missing_frames": missing, "overrun": bool(overrun),
               "health": health, "commands": commands, "stop_category": category}
        rec.update(self.layout.unpack(values))
        self.w.add_message(self.ch_cycle, log_time=t_wall, publish_time=t_wall, sequence=cycle,
                           data=json.dumps(rec).encode())
        self.counts["cycles"] += 1
        if self.first_cycle is None:
            self.first_cycle = cycle
        self.last_cycle = cycle

    def frames(self, payload: bytes) -> None:
        off, n = 0, len(payload)
        while off < n:
            t, fid, flags, dlc = FRAME_HEADER.unpack_from(payload, off)
            off += FRAME_HEADER.size
            data = list(payload[off:off + dlc])
            off += dlc
            rec = {"t_ns": t, "id": fid, "dir": "tx" if flags & FRAME_TX else "rx",
                   "fd": bool(flags & FRAME_FD), "rejected": bool(flags & FRAME_REJECTED),
                   "dlc": dlc, "data": data}
            self.w.add_message(self.ch_can, log_time=t, publish_time=t, data=json.dumps(rec).encode())
            self.counts["frames"] += 1

    def json_record(self, kind: int, payload: bytes) -> None:
        rec = json.loads(payload)
        t = int(rec.pop("t_ns"))
        if kind == KIND_SETPOINT:
            self.w.add_message(self.ch_sp, log_time=t, publish_time=t, data=json.dumps(rec).encode())
            self.counts["setpoints"] += 1
        else:
            rec["timestamp"] = {"sec": t // 1_000_000_000, "nsec": t % 1_000_000_000}
            self.w.add_message(self.ch_log, log_time=t, publish_time=t, data=json.dumps(rec).encode())
            self.counts["events"] += 1

    def finish(self) -> None:
        self.w.finish()


def run(path: str, inp: int = 0) -> dict:
    buf = bytearray()
    with open(path, "wb") as f:
        sink = McapSink(f)
        sys.stdout.write("ready\n")
        sys.stdout.flush()
        handlers = {KIND_CYCLE: sink.cycle, KIND_FRAMES: sink.frames,
                    KIND_META: sink.meta}
        while True:
            chunk = os.read(inp, 1 << 20)
            if not chunk:
                break
            buf += chunk
            if len(chunk) < (1 << 20):
                time.sleep(BATCH_SLEEP_S)
            off = 0
            while len(buf) - off >= RECORD_HEADER.size:
                kind, length = RECORD_HEADER.unpack_from(buf, off)
                end = off + RECORD_HEADER.size + length
                if end > len(buf):
                    break
                payload = bytes(buf[off + RECORD_HEADER.size:end])
                handler = handlers.get(kind)
                if handler is not None:
                    handler(payload)
                elif kind in (KIND_SETPOINT, KIND_EVENT):
                    sink.json_record(kind, payload)
                off = end
            del buf[:off]
        sink.finish()
    counts = dict(sink.counts, first_cycle=sink.first_cycle, last_cycle=sink.last_cycle,
                  truncated_bytes=len(buf), path=path)
    return counts


def main() -> int:
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    if len(sys.argv) != 2:
        print("usage: python -m logs.writer OUT.mcap  (records on stdin)", file=sys.stderr)
        return 2
    counts = run(sys.argv[1])
    sys.stdout.write(json.dumps(counts) + "\n")
    sys.stdout.flush()
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
