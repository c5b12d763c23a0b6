"""The writer closes a chunk at least every flush_s, so a killed writer loses at most that."""
import json
import time

import pytest

from hil.bench.recording import bench_writer
from logs.reader import LogFile
from logs.recorder import Recorder
from logs.schema import CYCLE_HEADER, KIND_CYCLE, KIND_META, RECORD_HEADER
from logs.synthetic import SyntheticSpec, run_meta, synthetic_cycles
from logs.ring import parse_records
from logs.writer import McapSink, Policy, close_chunk

WAIT_S = 60.0  # the most the test waits for the writer process (a bound, never a pass criterion)


def cycles_on_disk(path):
    lf = LogFile(path)
    return lf, [json.loads(m.data)["cycle"] for _ch, m in lf.messages(topics=["/hil/cycle"])]


def handoff(spec):
    meta = json.dumps(run_meta(spec), default=str).encode()
    out = bytearray(RECORD_HEADER.pack(KIND_META, len(meta)) + meta)
    for c in synthetic_cycles(spec):
        body = CYCLE_HEADER.pack(*c.header) + c.values.astype("<f8").tobytes()
        out += RECORD_HEADER.pack(KIND_CYCLE, len(body)) + body
    return out


def test_close_chunk_puts_every_message_on_disk(tmp_path):
    """The one wrapper around mcap's Writer.flush: after it, a streaming reader sees it all."""
    spec = SyntheticSpec(duration_s=0.2, pulses=())
    sink = McapSink(tmp_path / "w.mcap", Policy(flush_s=None))
    buf = handoff(spec)
    assert parse_records(buf, sink) == len(buf)
    before = cycles_on_disk(tmp_path / "w.mcap")[1]
    # Full chunks are on disk already; the last ones are still in the chunk being built.
    assert len(before) < 200 and before == list(range(len(before)))
    close_chunk(sink.seg.w)
    lf, cycles = cycles_on_disk(tmp_path / "w.mcap")
    assert lf.truncated and cycles == list(range(200))
    sink.finish()
    lf, cycles = cycles_on_disk(tmp_path / "w.mcap")
    assert not lf.truncated and cycles == list(range(200))


def test_policy_flushes_once_the_oldest_message_is_flush_s_old(tmp_path):
    spec = SyntheticSpec(duration_s=0.05, pulses=())
    sink = McapSink(tmp_path / "p.mcap", Policy(flush_s=0.5))
    parse_records(handoff(spec), sink)
    t_first = sink._last_flush
    sink.maybe_flush(now=t_first + 0.49)
    assert sink.counts["chunk_flushes"] == 0 and 0 < sink.flush_timeout() <= 0.5
    sink.maybe_flush(now=t_first + 0.5)
    assert sink.counts["chunk_flushes"] == 1 and sink.flush_timeout() is None
    sink.finish()


def test_running_writer_has_everything_on_disk_within_flush_s(tmp_path):
    spec = SyntheticSpec(duration_s=0.3, pulses=())
    rec = Recorder(tmp_path / "live.mcap", run_meta(spec), flush_s=0.5)
    try:
        for c in synthetic_cycles(spec):
            rec.cycle(c.header, c.values, c.frames)
        # Every record is in the ring as soon as it is handed over; the writer polls it.
        assert rec.backlog_bytes == 0
        # Nothing more is handed over: only the flush policy (flush_s after the oldest unflushed
        # message; test_policy_flushes_once_the_oldest_message_is_flush_s_old, on its own clock)
        # can close the last chunk. When the writer process gets to it is this machine's: waited
        # for, up to WAIT_S (a bound on a failure only).
        deadline = time.monotonic() + WAIT_S
        while (cycles := cycles_on_disk(tmp_path / "live.mcap")[1]) != list(range(300)):
            assert time.monotonic() < deadline, f"{len(cycles)} of 300 cycles on disk after {WAIT_S} s"
            time.sleep(0.05)
        lf, _ = cycles_on_disk(tmp_path / "live.mcap")
        assert rec.proc.poll() is None and lf.truncated  # the writer is still running
    finally:
        rec.close()


def test_bench_measures_against_the_raw_writer(tmp_path):
    r = bench_writer(300, tmp=tmp_path)
    assert r["cycles"] == 300 and r["messages"] == 300 * 2  # /hil/cycle and /hil/can a cycle
    assert r["writer_msgs_per_s"] > 0 and r["raw_mcap_msgs_per_s"] > 0
    assert r["ratio_writer_vs_raw"] == pytest.approx(r["writer_msgs_per_s"] / r["raw_mcap_msgs_per_s"])


def _strict(text: str):
    """json.loads that refuses NaN / Infinity, as standard parsers (and Foxglove's) do."""
    def refuse(token):
        raise ValueError(f"non-standard JSON constant {token}")
    return json.loads(text, parse_constant=refuse)


def test_a_failed_laws_nan_is_recorded_as_null_in_standard_json(tmp_path):
    import numpy as np

    from logs.reader import iter_cycles
    from logs.schema import CycleLayout, cycle_json_schema

    spec = SyntheticSpec(duration_s=0.03, pulses=())
    layout = CycleLayout(spec.n_joints, len(spec.x0))
    sl = layout.slices["tau_cmd"][0]
    path = tmp_path / "nan.mcap"
    rec = Recorder(path, run_meta(spec))
    try:
        for c in synthetic_cycles(spec):
            v = c.values.copy()
            if c.header[0] == 10:  # what Controller.law hands on when the law failed: NaN terms
                v[sl] = [np.nan, np.inf][:v[sl].size]
            rec.cycle(c.header, v, c.frames)
    finally:
        rec.close()
    log = LogFile(path)
    texts = [m.data.decode() for _, m in log.messages(topics=["/hil/cycle"])]
    records = [_strict(t) for t in texts]  # every message is standard JSON
    assert records[10]["tau_cmd"] == [None, None] and None not in records[9]["tau_cmd"]
    assert cycle_json_schema(layout)["properties"]["tau_cmd"]["items"]["type"] == ["number", "null"]
    assert [r["cycle"] for r in iter_cycles(path)] == list(range(len(records)))


def test_the_recorded_fault_flag_bits_are_the_safety_stages():
    import re

    import hil.safety
    import logs.schema
    from hil.safety import LATCHING, Fault
    from logs.schema import FAULT_FLAGS_DESCRIPTION

    # One definition: the stage sets the very bits the record defines (logs never imports hil).
    assert (hil.safety.Fault, hil.safety.LATCHING) == (logs.schema.Fault, logs.schema.LATCHING)
    described = {int(v): name for v, name in re.findall(r"(\d+) ([a-zA-Z/ -]+?)(?:,|\s\()", FAULT_FLAGS_DESCRIPTION)}
    assert set(described) == {int(f) for f in Fault if f}
    limiting = {int(f) for f in Fault if f and f not in LATCHING}
    assert "(" + " and ".join(str(b) for b in sorted(limiting)) + " are limiting" in FAULT_FLAGS_DESCRIPTION
