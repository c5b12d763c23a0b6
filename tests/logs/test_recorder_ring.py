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

from hil.errors import LogError
from logs.reader import LogFile
from logs.recorder import Recorder
from logs.ring import HANDOFF_COMPILED, PyRingCursor, RingCursor, ring_fd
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
    STAGE_HEAD,
    STAGE_HEAD_AT,
    STAGE_HEADER_AT,
    STAGE_SIZES,
    STAGE_SIZES_AT,
    STAGE_VALUES_AT,
)
from logs.synthetic import FRAME_PLAN, SyntheticSpec, feed, read_back, run_meta, synthetic_cycles
from logs.ring import RingReader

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
        laps.add(rec._pos.base // cap)
        at_end += rec._pos.off == cap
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
                       timeout=120, cwd=os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__)))))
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
        self.fd = ring_fd(RING_CONTROL_BYTES + cap)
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
    fd = ring_fd(8192)
    try:
        with pytest.raises(ValueError, match="bad magic"):
            RingReader(fd)
    finally:
        os.close(fd)
    p = subprocess.run([sys.executable, "-m", "logs.writer", str(tmp_path / "x.mcap"), "--ring-fd", "99"],
                       capture_output=True, text=True, timeout=240)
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
        off = a._pos.off
        a.cycle(c.header, c.values, c.frames)
        assert bytes(a._mm[RING_CONTROL_BYTES + off:RING_CONTROL_BYTES + a._pos.off]) == rec
        b.cycle(None, memoryview(stage)[:len(rec)], len(fb))
        stage[:len(rec)] = bytes(len(rec))  # refilled at once: what was handed over must not change
    assert b._backlog or b.handed == a.handed  # (the small ring filled, or the writer kept up)
    ca, cb = a.close(), b.close()
    assert ca["dropped"] == cb["dropped"] == 0 and ca["cycles"] == cb["cycles"] == len(cycles)
    pa, pb = read_back(tmp_path / "parts.mcap"), read_back(tmp_path / "staged.mcap")
    assert pa[1] == pb[1] == list(range(len(cycles))) and pa[2] == pb[2]
    assert ([m.data for _c, m in LogFile(tmp_path / "parts.mcap").messages()]
            == [m.data for _c, m in LogFile(tmp_path / "staged.mcap").messages()])


# --- the staged put: compiled (logs/_handoff.c) and its Python twin ------------------------------
def test_the_hand_off_is_compiled():
    """The loop's staged put is the compiled one here (pyproject builds logs/_handoff.c at
    install); a tree where it was not built runs the Python twin, slower: said loudly here."""
    assert HANDOFF_COMPILED, ("logs._handoff is not built: the record hand-off runs in Python "
                              "(`make install`, or `pip install -e .`, compiles it)")


def _cursor_pair(ring_bytes: int, stage: bytearray):
    """A compiled and a Python cursor on rings of their own, bound to the same stage."""
    out = []
    for cls in (RingCursor, PyRingCursor):
        ring, ctl = bytearray(ring_bytes), memoryview(bytearray(RING_CONTROL_BYTES)).cast("Q")
        cur = cls(memoryview(ring), ctl, RING_W_WRITE)
        cur.bind_stage(stage, STAGE_HEADER_AT, STAGE_HEAD_AT)
        out.append((cur, ring, ctl))
    return out


def test_compiled_and_python_cursors_write_the_same_bytes():
    """put packs the stage's header and copies the record into the ring, publishing its end;
    below room_end only (else it packs the header alone and returns False, the ring untouched):
    both cursors give the same stage, ring, control words, offsets and counts, byte for byte."""
    rng = np.random.default_rng(7)
    stage = bytearray(4096)
    (c, ring_c, ctl_c), (p, ring_p, ctl_p) = _cursor_pair(1 << 14, stage)
    for cur in (c, p):
        cur.base = 3 << 14  # a later lap
    for k in range(400):
        n = int(rng.integers(64, 600))
        body_at = STAGE_HEAD_AT + STAGE_HEAD.size  # (the record: kind, sizes, the header, the body)
        stage[body_at:STAGE_HEADER_AT + n] = rng.bytes(STAGE_HEADER_AT + n - body_at)
        if k % 50 == 49:
            for cur in (c, p):
                cur.room_end = cur.off + n - 1  # one byte short: not written
        if c.off + n > len(ring_c):
            for cur in (c, p):  # (the recorder's wrap, done in Python)
                cur.off, cur.base, cur.room_end = 0, cur.base + len(ring_c), len(ring_c)
        args = (n, k % 3, k, int(rng.integers(-2**63, 2**63)), 10**18 + k, int(rng.integers(0, 2**32)),
                int(rng.integers(0, 65536)), int(rng.integers(0, 65536)), bool(k % 2), int(rng.integers(0, 256)),
                int(rng.integers(0, 256)), int(rng.integers(-128, 128)), float(rng.normal()), k * 0.5)
        before = bytes(ring_c)
        got_c = c.put(*args)
        head_c = bytes(stage)
        got_p = p.put(*args)
        assert got_c == got_p == (k % 50 != 49), k
        assert bytes(stage) == head_c  # the same header
        assert head_c[STAGE_HEAD_AT:STAGE_HEAD_AT + STAGE_HEAD.size] == STAGE_HEAD.pack(*args[2:])
        if not got_c:
            assert bytes(ring_c) == before
            for cur in (c, p):
                cur.room_end = len(ring_c)
        assert bytes(ring_c) == bytes(ring_p) and list(ctl_c) == list(ctl_p), k
        assert (c.off, c.base, c.handed) == (p.off, p.base, p.handed), k
    assert c.handed > 0 and ctl_c[RING_W_WRITE] == c.base + c.off
    for cur in (c, p):
        cur.release()  # (the recorder's close: the ring's buffers let go of)
        assert cur.room_end == -1
        assert cur.put(64, 0, *([0] * 10), 0.0, 0.0) is False  # (the recorder's paths then refuse)


def test_put_refuses_a_bad_field_naming_it_and_writes_nothing():
    """A header field out of its range (as struct.pack refuses it), a record larger than the
    stage, or a cursor without a stage: an error that says which, the ring untouched."""
    stage = bytearray(256)
    good = [100, 0, 1, 2, 3, 4, 5, 6, True, 7, 8, -1, 1.5, 2.5]
    for cur, ring, _ctl in _cursor_pair(1 << 12, stage):
        for i, bad, match in ((6, 70000, "rejected"), (11, 200, "category"), (5, -1, "flags"),
                              (2, 2**63, "cycle")):
            args = list(good)
            args[i] = bad
            with pytest.raises(OverflowError, match=match if cur.__class__ is RingCursor else None):
                cur.put(*args)
        with pytest.raises(TypeError):
            cur.put(*good[:2], 1.5, *good[3:])  # a float cycle number
        with pytest.raises(ValueError, match="does not fit"):
            cur.put(300, *good[1:])
        assert bytes(ring) == bytes(len(ring)) and cur.off == 0 and cur.handed == 0
        assert cur.put(*good) is True and cur.off == 100
    cls = RingCursor(memoryview(bytearray(64)), memoryview(bytearray(RING_CONTROL_BYTES)).cast("Q"), RING_W_WRITE)
    with pytest.raises(ValueError, match="no stage bound"):
        cls.put(*good)


def test_staged_put_hands_every_cycle_over_through_a_small_ring(tmp_path):
    """The loop's path (Recorder.staged_put, then cycle(None, ...) when put finds no room: the
    ring's end, a full ring, the backlog) through a ring of ~10 cycles: the file has every cycle,
    in order, with the bytes of the parts."""
    spec = SyntheticSpec(duration_s=1.0)
    cycles = list(synthetic_cycles(spec))
    a = Recorder(tmp_path / "parts.mcap", run_meta(spec))
    b = Recorder(tmp_path / "put.mcap", run_meta(spec), ring_bytes=16 << 10)
    stage = bytearray(1 << 16)
    put = b.staged_put(stage, STAGE_HEADER_AT, STAGE_HEAD_AT)
    fallbacks = 0
    for c in cycles:
        fb = b"".join(c.frames)
        body = c.values.tobytes() + fb
        n = CYCLE_FRAMES_HEADER.size + len(body)
        STAGE_SIZES.pack_into(stage, STAGE_SIZES_AT, n - RECORD_HEADER.size, len(fb))
        stage[STAGE_HEADER_AT] = KIND_CYCLE_FRAMES
        stage[STAGE_VALUES_AT:STAGE_VALUES_AT + len(body)] = body
        h = list(c.header)
        late, comp = c.values[:2]
        if not put(n, len(fb), *h, float(late), float(comp)):
            b.cycle(None, memoryview(stage)[STAGE_HEADER_AT:STAGE_HEADER_AT + n], len(fb))
            fallbacks += 1
        a.cycle(c.header, c.values, c.frames)
        stage[STAGE_VALUES_AT:STAGE_VALUES_AT + len(body)] = bytes(len(body))  # refilled at once
    assert fallbacks > 0  # (the ring's end, at least)
    ca, cb = a.close(), b.close()
    # After close: nothing goes into the ring, and the record's way on says the recorder is closed.
    assert put(64, 0, *([0] * 10), 0.0, 0.0) is False
    with pytest.raises(LogError, match="recorder is closed"):
        b.cycle(None, memoryview(stage)[STAGE_HEADER_AT:STAGE_HEADER_AT + 64], 0)
    assert ca["dropped"] == cb["dropped"] == 0 and ca["cycles"] == cb["cycles"] == len(cycles)
    assert ([m.data for _c, m in LogFile(tmp_path / "parts.mcap").messages()]
            == [m.data for _c, m in LogFile(tmp_path / "put.mcap").messages()])
