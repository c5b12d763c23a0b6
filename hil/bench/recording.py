"""Logging figures, measured against a reference in the same run (``hil bench``'s recording
section; ``python -m hil.bench.recording`` runs the writer and the hand-off alone).

- writer: the writer process's work (hand-off records taken from a ring laid out as the
  recorder writes it → JSON → MCAP, ZSTD chunks, 0.5 s chunk closes) in messages/s, against the
  raw mcap ``Writer`` adding the very same JSON bytes (already encoded) with the same chunk size
  and compression: the ratio is the cost of our decoding and JSON encoding;
- JSON: the cost of encoding one cycle record (what protobuf could save), per record [us];
- hand-off: ``Recorder.cycle`` on the loop's side, with a live writer process, at 1 kHz [us];
- per model (``recording_row``): the loop's cost per cycle with the recorder and without, from
  the loop's cases.
"""
from __future__ import annotations

import json
import mmap
import os
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
from mcap.writer import CompressionType, Writer

from logs.recorder import Recorder
from logs.ring import RingReader, ring_fd
from logs.schema import (
    CYCLE_FRAMES_HEADER,
    KIND_CYCLE_FRAMES,
    KIND_META,
    RECORD_HEADER,
    RING_CONTROL_BYTES,
    RING_MAGIC,
    RING_W_CAPACITY,
    RING_W_MAGIC,
    RING_W_WRITE,
)
from logs.synthetic import SyntheticSpec, run_meta, synthetic_cycles
from logs.writer import CHUNK_SIZE, McapSink, Policy, json_bytes


def _handoff_bytes(spec: SyntheticSpec) -> tuple[bytes, int]:
    """The records of a synthetic run as the recorder puts them in the ring (one record a cycle
    with its frames), back to back; and the number of messages they make."""
    parts = []
    meta = json.dumps(run_meta(spec), default=str).encode()
    parts.append(RECORD_HEADER.pack(KIND_META, len(meta)) + meta)
    n_msgs = 0
    for c in synthetic_cycles(spec, t0_wall_ns=1_700_000_000_000_000_000):
        values = c.values.astype("<f8").tobytes()
        fb = b"".join(c.frames)
        length = CYCLE_FRAMES_HEADER.size - RECORD_HEADER.size + len(values) + len(fb)
        parts += [CYCLE_FRAMES_HEADER.pack(KIND_CYCLE_FRAMES, length, len(fb), *c.header), values, fb]
        n_msgs += 1 + bool(c.frames)  # the cycle, its frames (one /hil/can message)
    return b"".join(parts), n_msgs


def _ring_holding(data: bytes) -> int:
    """A hand-off ring (file descriptor) that holds ``data`` (whole records), published."""
    size = RING_CONTROL_BYTES + len(data)
    fd = ring_fd(size)
    with mmap.mmap(fd, size) as mm:
        ctl = memoryview(mm)[:RING_CONTROL_BYTES].cast("Q")
        ctl[RING_W_CAPACITY], ctl[RING_W_MAGIC] = len(data), RING_MAGIC
        mm[RING_CONTROL_BYTES:] = data
        ctl[RING_W_WRITE] = len(data)
        ctl.release()
    return fd


def bench_writer(cycles: int = 5000, tmp: Path | None = None, n_joints: int = 2) -> dict:
    """Our writer against the raw mcap Writer on the same records (synthetic, ``n_joints``)."""
    spec = SyntheticSpec(duration_s=cycles / 1000.0, pulses=(), n_joints=n_joints)
    data, n_msgs = _handoff_bytes(spec)
    with tempfile.TemporaryDirectory(dir=tmp) as d:
        ours = Path(d) / "ours.mcap"
        fd = _ring_holding(data)
        try:
            ring = RingReader(fd)
        finally:
            os.close(fd)
        t = time.perf_counter()
        sink = McapSink(ours, Policy())
        ring.drain(sink, final=True)
        sink.finish()
        t_ours = time.perf_counter() - t
        ring.close()
        if ring.r != len(data) or sink.counts["cycles"] != cycles:
            raise RuntimeError("bench: the writer did not take every record")
        # The same JSON bytes, through the raw mcap Writer.
        from logs.reader import LogFile

        msgs = [(ch.topic, m.log_time, m.data) for ch, m in LogFile(ours).messages()]
        raw = Path(d) / "raw.mcap"
        t = time.perf_counter()
        with open(raw, "wb") as f:
            w = Writer(f, chunk_size=CHUNK_SIZE, compression=CompressionType.ZSTD)
            w.start()
            ids = {}
            for topic in ("/hil/cycle", "/hil/can"):
                sid = w.register_schema(topic, "jsonschema", b"{}")
                ids[topic] = w.register_channel(topic, "json", sid)
            for topic, t_ns, payload in msgs:
                w.add_message(ids[topic], t_ns, payload, t_ns)
            w.finish()
        t_raw = time.perf_counter() - t
        recs = [json.loads(p) for topic, _t, p in msgs if topic == "/hil/cycle"][:2000]
        t = time.perf_counter()
        for r in recs:
            json_bytes(r)  # the writer's encoder
        json_us = (time.perf_counter() - t) / len(recs) * 1e6
        size = ours.stat().st_size
    return {"cycles": cycles, "messages": len(msgs), "writer_msgs_per_s": len(msgs) / t_ours,
            "writer_cycles_per_s": cycles / t_ours, "raw_mcap_msgs_per_s": len(msgs) / t_raw,
            "ratio_writer_vs_raw": t_raw / t_ours, "json_encode_us_per_cycle": json_us,
            "bytes_per_cycle": size / cycles, "cpu_share_at_1khz": 1000.0 / (cycles / t_ours)}


def bench_handoff(seconds: float = 1.0, tmp: Path | None = None) -> dict:
    spec = SyntheticSpec(duration_s=seconds, pulses=())
    with tempfile.TemporaryDirectory(dir=tmp) as d:
        rec = Recorder(Path(d) / "handoff.mcap", run_meta(spec))
        costs = []
        t_start = time.monotonic()
        try:
            for i, c in enumerate(synthetic_cycles(spec)):
                t = time.perf_counter_ns()
                rec.cycle(c.header, c.values, c.frames)
                costs.append(time.perf_counter_ns() - t)
                delay = t_start + (i + 1) / spec.rate_hz - time.monotonic()
                if delay > 0:
                    time.sleep(delay)
        finally:
            counts = rec.close()
    us = np.array(costs) / 1e3
    return {"handoff_cycles": len(costs), "handoff_p50_us": float(np.percentile(us, 50)),
            "handoff_p99_us": float(np.percentile(us, 99)), "handoff_max_us": float(us.max()),
            "dropped": counts["dropped"], "recorded_cycles": counts["cycles"]}


def recording_row(cases: list, model: str) -> dict:
    """``model``'s loop cost per cycle with the recorder (1 kHz, classic frames) and without."""
    on = next(c for c in cases if c["model"] == model and c["record"] and c["bus"] == "classic")
    off = next(c for c in cases if c["model"] == model and not c["record"])
    return {"model": model, "cost_p50_us_with": on["cost_p50_us"], "cost_p99_us_with": on["cost_p99_us"],
            "cost_p50_us_without": off["cost_p50_us"], "cost_p99_us_without": off["cost_p99_us"],
            "cost_p50_us_added": on["cost_p50_us"] - off["cost_p50_us"],
            "record_handoff_p50_us": on["record_handoff_p50_us"],
            "record_handoff_p99_us": on["record_handoff_p99_us"],
            "deadline_miss_fraction_with": on["deadline_miss_fraction"],
            "deadline_miss_fraction_without": off["deadline_miss_fraction"], "dropped_records": on["dropped_records"]}


def main() -> int:
    r = bench_writer(int(sys.argv[1]) if len(sys.argv) > 1 else 5000)
    r.update(bench_handoff())
    print(json.dumps(r, indent=2))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
