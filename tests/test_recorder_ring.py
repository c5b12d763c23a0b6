"""The loop → writer hand-off ring: wrap-around, backlog, ordering, no system call on the loop's
side, the writer's one-poll lag and its checks, and a loop process killed outright."""
import json
import mmap
import os
import select
import signal
import subprocess
import sys
import textwrap
import time

import numpy as np
import pytest

from logs.reader import LogFile
from logs.recorder import Recorder, _ring_fd
from logs.schema import (
    CYCLE_FRAMES_HEADER,
    KIND_CYCLE_FRAMES,
    KIND_EVENT,
    KIND_WRAP,
    RECORD_HEADER,
    RING_CONTROL_BYTES,
    RING_MAGIC,
    RING_W_CAPACITY,
    RING_W_MAGIC,
    RING_W_READ,
    RING_W_WRITE,
)
from logs.synthetic import FRAME_PLAN, SyntheticSpec, feed, read_back, run_meta, synthetic_cycles
from logs.writer import RingReader

MAGIC = b"\x89MCAP0\r\n"


def test_a_small_ring_wraps_and_overflows_into_the_backlog_in_order(tmp_path):
    """3000 cycles handed over as fast as Python goes, through a 32 KiB ring (~50 cycles): it
    wraps ~40 times, fills, the backlog takes the rest, and the file has every record in order."""
    spec = SyntheticSpec(duration_s=3.0)
    rec = Recorder(tmp_path / "small.mcap", run_meta(spec), ring_bytes=32 << 10)
    peak = [0]

    def watch(_k, _t):
        peak[0] = max(peak[0], rec.backlog_bytes)

    n = feed(rec, spec, before_cycle=watch)
    counts = rec.close()
    assert peak[0] > 0  # the backlog was used
    assert counts["dropped"] == 0 and counts["cycles"] == n == 3000
    lf, cycles, frames, perts = read_back(tmp_path / "small.mcap")
    assert not lf.truncated and cycles == list(range(n))
    assert frames == [k for k in range(n) for _ in FRAME_PLAN]  # each cycle's frames, after it
    assert perts == counts["perturbations"] > 0


def test_a_record_that_ends_exactly_at_the_end_of_the_ring(tmp_path):
    """Capacity = the metadata record + n cycle records (n >= 7, and enough that the metadata,
    which carries the config's text, fits in half the ring as the recorder asks): the n-th ends
    at the ring's last byte and the next lap starts without a wrap marker."""
    spec = SyntheticSpec(duration_s=0.2, pulses=())
    meta = run_meta(spec)
    c0 = next(iter(synthetic_cycles(spec)))
    size = CYCLE_FRAMES_HEADER.size + c0.values.nbytes + len(b"".join(c0.frames))
    meta_size = RECORD_HEADER.size + len(json.dumps(meta).encode())
    n = max(7, -(-meta_size // size) + 1)
    assert 200 // n > 5, "the test needs more than 5 laps in its 200 cycles"
    cap = meta_size + n * size
    rec = Recorder(tmp_path / "exact.mcap", meta, ring_bytes=cap)
    laps, at_end = set(), 0
    for c in synthetic_cycles(spec):
        rec.cycle(c.header, c.values, c.frames)
        laps.add(rec._base // cap)
        at_end += rec._off == cap
        if rec.backlog_bytes:
            time.sleep(0.005)  # let the writer catch up now and then
            rec.flush()
    counts = rec.close()
    assert len(laps) > 5 and at_end >= 1 and counts["dropped"] == 0
    _lf, cycles, frames, _p = read_back(tmp_path / "exact.mcap")
    assert cycles == list(range(200)) and len(frames) == 200 * len(FRAME_PLAN)


def test_the_hand_off_makes_no_system_call(tmp_path, monkeypatch):
    """With room in the ring, cycle() only writes memory: every way out to the kernel that the
    recorder could take is made to fail, and 500 cycles still go through."""
    spec = SyntheticSpec(duration_s=0.5, pulses=())
    rec = Recorder(tmp_path / "nosys.mcap", run_meta(spec))
    cycles = list(synthetic_cycles(spec))

    def no(*_a, **_k):
        raise AssertionError("a system call on the loop's side")

    with monkeypatch.context() as m:
        for mod, name in ((os, "write"), (os, "writev"), (os, "read"), (os, "waitpid"), (select, "select"),
                          (time, "sleep"), (subprocess.Popen, "poll")):
            m.setattr(mod, name, no)
        for c in cycles:
            rec.cycle(c.header, c.values, c.frames)
        # The loop's own form: the values already packed to bytes, and the same array refilled.
        buf = np.zeros_like(cycles[0].values)
        for c in cycles[:50]:
            buf[:] = c.values
            rec.cycle((c.header[0] + 1000,) + c.header[1:], buf, c.frames)
            rec.cycle((c.header[0] + 2000,) + c.header[1:], c.values.tobytes(), [])
    counts = rec.close()
    assert counts["dropped"] == 0 and counts["cycles"] == 600
    _lf, got, _f, _p = read_back(tmp_path / "nosys.mcap")
    assert got[:500] == list(range(500))
    assert sorted(got[500:]) == sorted([k + 1000 for k in range(50)] + [k + 2000 for k in range(50)])


KILL_SELF = textwrap.dedent("""
    import os, signal, sys
    from logs.recorder import Recorder
    from logs.synthetic import SyntheticSpec, feed, run_meta
    spec = SyntheticSpec(duration_s=1.5)
    rec = Recorder(sys.argv[1], run_meta(spec))
    n = feed(rec, spec)
    print(rec.proc.pid, n, rec.backlog_bytes, flush=True)
    os.kill(os.getpid(), signal.SIGKILL)
""")


def test_a_killed_loop_process_leaves_every_record_it_handed_over(tmp_path):
    """SIGKILL of the process that holds the recorder: its writer reads EOF on its stdin, takes
    what is in the ring and finishes the file: complete, indexed, every cycle."""
    path = tmp_path / "killed.mcap"
    p = subprocess.run([sys.executable, "-c", KILL_SELF, str(path)], capture_output=True, text=True,
                       timeout=120, cwd=os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
    assert p.returncode == -signal.SIGKILL, p.stderr
    writer_pid, n, backlog = map(int, p.stdout.split())
    assert n == 1500 and backlog == 0
    deadline = time.monotonic() + 30
    while time.monotonic() < deadline:
        try:
            os.kill(writer_pid, 0)
        except ProcessLookupError:
            break
        time.sleep(0.05)
    data = path.read_bytes()
    assert data.endswith(MAGIC)
    lf, cycles, frames, _p = read_back(path)
    assert not lf.truncated and cycles == list(range(n)) and len(frames) == n * len(FRAME_PLAN)


# --- the writer's side, on a ring written by hand -----------------------------------------------
class Ring:
    """A ring as the recorder lays it out, written record by record by the test."""

    def __init__(self, cap: int):
        self.cap = cap
        self.fd = _ring_fd(RING_CONTROL_BYTES + cap)
        self.mm = mmap.mmap(self.fd, RING_CONTROL_BYTES + cap)
        self.ctl = memoryview(self.mm)[:RING_CONTROL_BYTES].cast("Q")
        self.ctl[RING_W_CAPACITY] = cap
        self.ctl[RING_W_MAGIC] = RING_MAGIC
        self.w = 0

    def put(self, kind: int, payload: bytes, publish: bool = True) -> None:
        rec = RECORD_HEADER.pack(kind, len(payload)) + payload
        off = self.w % self.cap
        if off + len(rec) > self.cap:
            self.mm[RING_CONTROL_BYTES + off] = KIND_WRAP
            self.w += self.cap - off
            off = 0
        self.mm[RING_CONTROL_BYTES + off:RING_CONTROL_BYTES + off + len(rec)] = rec
        self.w += len(rec)
        if publish:
            self.ctl[RING_W_WRITE] = self.w

    def close(self):
        self.ctl.release()
        self.mm.close()
        os.close(self.fd)


class Sink:
    def __init__(self):
        self.got, self.errors = [], []

    def handle(self, kind, payload):
        self.got.append((kind, bytes(payload)))

    def ring_error(self, message):
        self.errors.append(message)


def test_the_writer_takes_records_one_poll_late_and_wraps():
    ring = Ring(200)
    reader = RingReader(ring.fd)
    sink = Sink()
    try:
        for i in range(3):
            ring.put(KIND_EVENT, b"%02d" % i + b"x" * 40)
        assert reader.drain(sink) == 0  # published after the previous poll: not yet
        ring.put(KIND_EVENT, b"03" + b"x" * 40)
        assert reader.drain(sink) == 3 and ring.ctl[RING_W_READ] == reader.r
        for i in range(4, 12):  # wraps (47-byte records in 200 bytes)
            ring.put(KIND_EVENT, b"%02d" % i + b"x" * 40)
            reader.drain(sink)
        assert reader.drain(sink, final=True) > 0  # the last poll takes everything
        assert [p[:2] for _k, p in sink.got] == [b"%02d" % i for i in range(12)] and not sink.errors
    finally:
        reader.close()
        ring.close()


def test_the_writer_works_in_slices_and_goes_on_where_it_stopped():
    """A budget of no time takes one record a call (never none: it always progresses), says it
    is behind while records are left, and the records come out whole and in order."""
    ring = Ring(4000)
    reader = RingReader(ring.fd)
    sink = Sink()
    try:
        for i in range(20):
            ring.put(KIND_EVENT, b"%02d" % i + b"y" * 30)
        assert reader.drain(sink, budget_s=0.0) == 0 and not reader.behind  # one poll late
        taken = [reader.drain(sink, budget_s=0.0)]
        while reader.behind:
            taken.append(reader.drain(sink, budget_s=0.0))
        assert taken == [1] * 20 and ring.ctl[RING_W_READ] == reader.r == ring.w
        assert reader.drain(sink, budget_s=1.0) == 0 and not reader.behind
        for i in range(20, 30):
            ring.put(KIND_EVENT, b"%02d" % i + b"y" * 30)
        reader.drain(sink, budget_s=1.0)
        assert reader.drain(sink, budget_s=1.0) == 10 and not reader.behind  # a large budget: all
        assert [p[:2] for _k, p in sink.got] == [b"%02d" % i for i in range(30)] and not sink.errors
    finally:
        reader.close()
        ring.close()


def test_the_writer_reports_a_record_that_runs_past_the_published_data():
    ring = Ring(1000)
    reader = RingReader(ring.fd)
    sink = Sink()
    try:
        ring.put(KIND_EVENT, b"a" * 10)
        ring.put(KIND_EVENT, b"b" * 10)
        ring.ctl[RING_W_WRITE] = ring.w - 3  # the second one published short: corrupt
        assert reader.drain(sink, final=True) == 1
        assert sink.got == [(KIND_EVENT, b"a" * 10)] and len(sink.errors) == 1
        assert reader.r == ring.w - 3  # resynchronised at the published position
        ring.ctl[RING_W_WRITE] = 10**9  # a value no ring of 1000 bytes can have: ignored
        assert reader.drain(sink) == 0 and reader.drain(sink) == 0 and len(sink.errors) == 1
    finally:
        reader.close()
        ring.close()


def test_the_writer_refuses_a_file_that_is_not_a_ring(tmp_path):
    fd = _ring_fd(8192)
    try:
        with pytest.raises(ValueError, match="bad magic"):
            RingReader(fd)
    finally:
        os.close(fd)
    p = subprocess.run([sys.executable, "-m", "logs.writer", str(tmp_path / "x.mcap"), "--ring-fd", "99"],
                       capture_output=True, text=True, timeout=60)
    assert p.returncode == 2 and "--ring-fd 99" in p.stderr


def test_a_cycle_record_and_its_frames_split_in_the_writer(tmp_path):
    """KIND_CYCLE_FRAMES is handled as the cycle, then its frames (what rotation relies on)."""
    from logs.writer import McapSink, Policy

    spec = SyntheticSpec(duration_s=0.01, pulses=())
    sink = McapSink(tmp_path / "split.mcap", Policy())
    sink.handle(1, json.dumps(run_meta(spec)).encode())
    for c in synthetic_cycles(spec):
        fb = b"".join(c.frames)
        body = CYCLE_FRAMES_HEADER.pack(KIND_CYCLE_FRAMES, 0, len(fb), *c.header)[RECORD_HEADER.size:]
        sink.handle(KIND_CYCLE_FRAMES, body + c.values.tobytes() + fb)
    sink.handle(KIND_CYCLE_FRAMES, b"\xff\xff\x00\x00" + bytes(40))  # claims more frame bytes than it has
    sink.finish()
    assert sink.counts["cycles"] == 10 and sink.counts["frames"] == 10 * len(FRAME_PLAN)
    assert sink.counts["bad_records"] == 1


def test_a_staged_record_is_the_record_of_its_parts(tmp_path):
    """Recorder.cycle(None, record, nf): a KIND_CYCLE_FRAMES record built by the caller goes
    into the ring as is: the same bytes as the record cycle() builds from the header, the
    values and the frames. Through a small ring it wraps and, when full, waits in the backlog as
    a copy (the caller refills its stage at once); the file has every cycle and frame in order."""
    spec = SyntheticSpec(duration_s=1.0)
    cycles = list(synthetic_cycles(spec))
    a = Recorder(tmp_path / "parts.mcap", run_meta(spec))
    b = Recorder(tmp_path / "staged.mcap", run_meta(spec), ring_bytes=32 << 10)
    stage = bytearray(1 << 16)
    for c in cycles:
        fb = b"".join(c.frames)
        rec = CYCLE_FRAMES_HEADER.pack(KIND_CYCLE_FRAMES, CYCLE_FRAMES_HEADER.size - RECORD_HEADER.size
                                       + c.values.nbytes + len(fb), len(fb), *c.header) + c.values.tobytes() + fb
        stage[:len(rec)] = rec
        off = a._off
        a.cycle(c.header, c.values, c.frames)
        assert bytes(a._mm[RING_CONTROL_BYTES + off:RING_CONTROL_BYTES + a._off]) == rec
        b.cycle(None, memoryview(stage)[:len(rec)], len(fb))
        stage[:len(rec)] = bytes(len(rec))  # refilled at once: what was handed over must not change
    assert b._backlog or b.handed == a.handed  # (the small ring filled, or the writer kept up)
    ca, cb = a.close(), b.close()
    assert ca["dropped"] == cb["dropped"] == 0 and ca["cycles"] == cb["cycles"] == len(cycles)
    pa, pb = read_back(tmp_path / "parts.mcap"), read_back(tmp_path / "staged.mcap")
    assert pa[1] == pb[1] == list(range(len(cycles))) and pa[2] == pb[2]
    assert ([m.data for _c, m in LogFile(tmp_path / "parts.mcap").messages()]
            == [m.data for _c, m in LogFile(tmp_path / "staged.mcap").messages()])
