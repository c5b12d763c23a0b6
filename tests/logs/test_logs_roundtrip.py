"""Write through the real recorder and writer process, read back: every value, frame and record."""
import json
import os
import signal
import struct
import time

import pytest

from logs.info import info
from logs.reader import LogFile, iter_cycles, iter_frames, iter_messages, read_metadata
from logs.recorder import Recorder
from logs.schema import TOPIC_LOG, TOPIC_PERTURBATION, TOPIC_SETPOINT, CycleLayout
from logs.synthetic import FRAME_PLAN, SyntheticSpec, feed, frame_data, run_meta, synthetic_cycles

SPEC = SyntheticSpec(duration_s=1.0, overrun_every=100)
T0 = 1_700_000_000_000_000_000


@pytest.fixture(scope="module")
def log(tmp_path_factory):
    path = tmp_path_factory.mktemp("rt") / "run.mcap"
    rec = Recorder(path, run_meta(SPEC))
    rec.setpoint(T0 + 5, {"accepted": True, "error": None, "source": "hil/arm/setpoint", "setpoint": {"K": 300.0}})
    rec.event(T0 + 6, 4, "safety", "stale_state latched")
    n = feed(rec, SPEC, t0_wall_ns=T0)
    counts = rec.close()
    return path, n, counts


def test_every_cycle_value_round_trips_bit_exactly(log):
    path, n, counts = log
    layout = CycleLayout(SPEC.n_joints, len(SPEC.x0))
    expected = list(synthetic_cycles(SPEC, t0_wall_ns=T0))
    got = list(iter_cycles(path))
    assert [r["cycle"] for r in got] == list(range(n)) and n == 1000
    for c, r in zip(expected, got):
        want = layout.unpack(c.values)
        for name, value in want.items():
            assert r[name] == value, (r["cycle"], name)  # exact float equality through JSON
        assert r["t_mono_ns"] == c.header[1] and r["overrun"] == bool(c.header[6])
        assert r["health"] == 3 and r["stop_category"] == -1
    assert counts["cycles"] == n and counts["dropped"] == 0 and counts["truncated_bytes"] == 0


def test_frames_setpoints_events_perturbations_and_metadata(log):
    path, n, counts = log
    frames = [m for _t, m in iter_frames(path)]
    assert len(frames) == n * len(FRAME_PLAN) == counts["frames"]
    for i, f in enumerate(frames[:50]):
        k, j = divmod(i, len(FRAME_PLAN))
        fid, flags, off = FRAME_PLAN[j]
        assert (f["id"], f["data"], f["t_ns"]) == (fid, list(frame_data(k, j)), T0 + k * 1_000_000 + off)
        assert f["dir"] == ("tx" if flags else "rx")
    (t_sp, sp), = iter_messages(path, TOPIC_SETPOINT)
    assert t_sp == T0 + 5 and sp["setpoint"] == {"K": 300.0} and sp["accepted"] is True
    logs = [m for _t, m in iter_messages(path, TOPIC_LOG)]
    assert logs[0]["message"] == "stale_state latched" and logs[0]["timestamp"] == {"sec": T0 // 10**9, "nsec": 6}
    perts = [m for _t, m in iter_messages(path, TOPIC_PERTURBATION)]
    starts = [p for p in perts if any(p["force"])]
    assert len(starts) == sum(p.start_s < SPEC.duration_s for p in SPEC.pulses) == 2
    assert starts[0]["cycle"] == 200 and starts[0]["force"] == [8.0, 0.0]
    meta = read_metadata(path)
    assert "[robot]" in meta["config"]["toml"]
    assert meta["recorder"] == {"handed": str(counts["cycles"] * 2 + 2 + counts["perturbations"] + 1),
                                "dropped": "0"}


def test_info_counts_channels_overruns_and_no_gaps(log):
    path, n, counts = log
    r = info(path)
    assert r["complete"] and not r["truncated"] and r["cycles"] == n
    assert (r["first_cycle"], r["last_cycle"], r["cycle_gaps"], r["missing_cycles"]) == (0, n - 1, [], 0)
    assert r["overruns"] == n // SPEC.overrun_every
    assert r["dropped_records"] == 0
    by_topic = {c["topic"]: c["messages"] for c in r["channels"]}
    # /hil/can: one message a cycle with frames (every synthetic cycle has some)
    assert by_topic == {"/hil/cycle": n, "/hil/can": n, "/hil/setpoint": 1,
                        "/hil/log": 1, "/hil/perturbation": counts["perturbations"]}
    assert r["duration_s"] == pytest.approx((n - 1) / 1000 + 310e-6, abs=2e-3)


def test_info_reports_gaps_and_out_of_order_cycles(tmp_path):
    spec = SyntheticSpec(duration_s=0.3, pulses=())
    rec = Recorder(tmp_path / "gaps.mcap", run_meta(spec))
    cyc = list(synthetic_cycles(spec))
    order = [c for c in cyc if not (100 <= c.header[0] < 110 or c.header[0] in (150, 151, 200))]
    order.insert(180, cyc[150])  # cycle 150 arrives late
    for c in order:
        rec.cycle(c.header, c.values, [])
    rec.close()
    r = info(tmp_path / "gaps.mcap")
    assert r["cycle_gaps"] == [[100, 109], [151, 151], [200, 200]]
    assert r["missing_cycles"] == 12 and r["out_of_order_cycles"] == 1 and r["duplicate_cycles"] == 0


def test_dropped_records_are_counted_and_recorded(tmp_path):
    """Stop the writer so the ring and the backlog fill: the recorder drops (counts) rather
    than block."""
    spec = SyntheticSpec(duration_s=3.0, pulses=())
    rec = Recorder(tmp_path / "drop.mcap", run_meta(spec), max_backlog_bytes=64 << 10, ring_bytes=256 << 10)
    os.kill(rec.proc.pid, signal.SIGSTOP)
    try:
        for c in synthetic_cycles(spec):
            rec.cycle(c.header, c.values, c.frames)
    finally:
        os.kill(rec.proc.pid, signal.SIGCONT)
    assert rec.dropped > 0 and rec.backlog_bytes > 0
    deadline = time.monotonic() + 60  # (a bound on a failure only)
    while rec.backlog_bytes and time.monotonic() < deadline:  # the writer reads again
        rec.flush()
        time.sleep(0.01)
    assert rec.backlog_bytes == 0
    for c in list(synthetic_cycles(SyntheticSpec(duration_s=0.01, pulses=())))[:1]:
        rec.cycle((3000,) + c.header[1:], c.values, [])  # goes into the ring again
    counts = rec.close()
    r = info(tmp_path / "drop.mcap")
    assert r["dropped_records"] == counts["dropped"] == rec.dropped
    assert r["handed_records"] == rec.handed
    assert r["recorder_warnings"] and "dropped" in r["recorder_warnings"][0]
    assert r["missing_cycles"] > 0  # the dropped cycles show up as gaps


def test_reader_stops_cleanly_at_a_torn_end(log, tmp_path):
    """Cut a complete file in the middle of its last chunk: everything before it reads."""
    path, n, _ = log
    data = path.read_bytes()
    torn = tmp_path / "torn.mcap"
    torn.write_bytes(data[: int(len(data) * 0.6)])
    lf = LogFile(torn)
    cycles = [json.loads(m.data)["cycle"] for ch, m in lf.messages(topics=["/hil/cycle"])]
    assert lf.truncated and lf.lost_bytes > 0
    assert cycles == list(range(len(cycles))) and 0 < len(cycles) < n
    # The cut record is the chunk being written or the message index after it.
    assert struct.unpack("<B", data[lf.complete_bytes:lf.complete_bytes + 1])[0] in (0x06, 0x07)
