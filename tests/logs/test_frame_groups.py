"""CAN frames in the hand-off record as frame groups (logs.schema FRAME_GROUP): packed by the
general packing and by the loop's generated loggers (the same bytes, and nothing written for a
batch of another shape), read back by the writer as the same /hil/can frames, flags and all; in
a running loop, every frame received and sent is logged as it came and went (a refused reply,
an error frame, foreign frames of every length, frames stamped apart or not at all)."""
import json
import random
import struct

import can
import pytest

from drivers.e2e import E2EStatus
from drivers.frame import Frame
from hil.service import Service
from logs import stage as stage_module
from logs.reader import iter_frames, iter_messages
from logs.schema import (
    FRAME_FD,
    FRAME_REJECTED,
    FRAME_TX,
    KIND_FRAMES,
    KIND_META,
    RECORD_HEADER,
    TOPIC_CAN,
    frame_table,
    pack_frames,
    unpack_frames,
)
from logs.stage import frame_logger
from logs.synthetic import SyntheticSpec, run_meta
from logs.ring import parse_records
from logs.writer import McapSink


def random_groups(rng, n_groups):
    """[(t_ns, ids, flags, payloads)]: frames of every length 0..64, every flag, 29-bit ids."""
    out = []
    for _ in range(n_groups):
        n = rng.randint(1, 12)
        ids = [rng.randrange(1 << 29) for _ in range(n)]
        flags = [rng.choice((0, FRAME_FD, FRAME_TX, FRAME_TX | FRAME_FD, FRAME_REJECTED, FRAME_FD | FRAME_REJECTED))
                 for _ in range(n)]
        payloads = [bytes(rng.randrange(256) for _ in range(rng.randint(0, 64))) for _ in range(n)]
        out.append((rng.randrange(1 << 62), ids, flags, payloads))
    return out


def test_frame_groups_round_trip():
    rng = random.Random(3)
    groups = random_groups(rng, 40)
    buf = b"".join(pack_frames(*g) for g in groups)
    assert unpack_frames(buf) == [(t, fid, fl, p) for t, ids, flags, payloads in groups
                                  for fid, fl, p in zip(ids, flags, payloads)]
    assert unpack_frames(memoryview(bytearray(buf))) == unpack_frames(buf)
    assert unpack_frames(b"") == []
    last = len(pack_frames(*groups[-1]))
    for cut in (1, 11, 12, 15, last - 1):  # the last group torn: an error, never frames made up
        with pytest.raises((ValueError, struct.error)):
            unpack_frames(buf[:len(buf) - last + cut])


def test_the_writer_makes_the_same_can_frames_of_groups(tmp_path):
    """Frame groups through the writer: one /hil/can message with every frame as it was packed
    (time, id, direction, FD, refused, length, payload); a torn one is a bad record."""
    rng = random.Random(5)
    groups = random_groups(rng, 10)
    meta = json.dumps(run_meta(SyntheticSpec(duration_s=0.01)), default=str).encode()
    fb = b"".join(pack_frames(*g) for g in groups)
    records = (RECORD_HEADER.pack(KIND_META, len(meta)) + meta + RECORD_HEADER.pack(KIND_FRAMES, len(fb)) + fb
               + RECORD_HEADER.pack(KIND_FRAMES, len(fb) - 1) + fb[:-1])
    sink = McapSink(tmp_path / "f.mcap")
    assert parse_records(bytearray(records), sink) == len(records)
    sink.finish()
    assert sink.counts["bad_records"] == 1 and sink.counts["frames"] == sum(len(g[1]) for g in groups)
    (msg,) = [m for _t, m in iter_messages(tmp_path / "f.mcap", TOPIC_CAN)]
    assert msg["frames"] == [
        {"t_ns": t, "id": fid, "dir": "tx" if fl & FRAME_TX else "rx", "fd": bool(fl & FRAME_FD),
         "rejected": bool(fl & FRAME_REJECTED), "dlc": len(p), "data": list(p)}
        for t, ids, flags, payloads in groups for fid, fl, p in zip(ids, flags, payloads)]


def test_generated_loggers_pack_their_shape_and_nothing_else():
    """A logger writes the general packing's bytes for a batch of its shape, and for any other
    batch (an id, a length, the FD flag, a timestamp, the count), or without room, nothing."""
    ids, lengths = (0x181, 0x182, 0x7A0), (8, 8, 0)
    stage = bytearray(200)

    def fresh(**change):
        msgs = [Frame(fid, bytes(range(n)), timestamp=1.5) for fid, n in zip(ids, lengths)]
        for m in msgs[1:]:
            m.timestamp = msgs[0].timestamp  # one object, as the in-process bus stamps a batch
        for attr, (j, value) in change.items():
            setattr(msgs[j], attr, value)
        return msgs

    rx = frame_logger(True, ids, (0, 0, 0), lengths)
    expected = pack_frames(1_500_000_000, ids, (0, 0, 0), [bytes(range(n)) for n in lengths])
    assert rx(stage, 10, len(stage), fresh()) == 10 + len(expected)
    assert bytes(stage[10:10 + len(expected)]) == expected
    stage[:] = bytes(len(stage))
    for msgs in (fresh(arbitration_id=(1, 0x183)), fresh(data=(2, b"\x01")), fresh(is_fd=(0, True)),
                 fresh(timestamp=(2, 2.5)), fresh()[:2], fresh() + fresh()[:1]):
        assert rx(stage, 10, len(stage), msgs) == 0
    assert rx(stage, 10, 10 + len(expected) - 1, fresh()) == 0  # no room
    assert stage == bytes(len(stage))
    fd = frame_logger(True, (0x191,), (FRAME_FD,), (64,))
    m = Frame(0x191, bytes(64), is_fd=True, timestamp=2.0)
    assert fd(stage, 0, len(stage), [m]) == len(pack_frames(0, (0x191,), (FRAME_FD,), (bytes(64),)))
    m.is_fd = False
    assert fd(stage, 0, len(stage), [m]) == 0

    flags = (FRAME_TX, FRAME_TX | FRAME_FD)
    tx = frame_logger(False, (0x80, 0x200), flags, (2, 12))
    frames = [(0x80, b"\x01\x02"), (0x200, bytes(12))]
    expected = pack_frames(77, (0x80, 0x200), flags, [b"\x01\x02", bytes(12)])
    assert tx(stage, 0, len(stage), 77, frames) == len(expected) and bytes(stage[:len(expected)]) == expected
    for other in ([(0x81, b"\x01\x02"), (0x200, bytes(12))], [(0x80, b"\x01"), (0x200, bytes(12))],
                  frames[:1], frames + frames[:1]):
        assert tx(stage, 0, len(stage), 77, other) == 0
    assert len(frame_table((1, 2), (0, 0), (8, 8))) == 4 + 2 * 6


def spy_frames(loop):
    """[(message, refused)] of every data frame the loop takes from now on, in order: refused
    where the collector's verdict refused it (its feeds wrapped)."""
    col = loop.collector
    verdicts = []

    def verdict(status):
        verdicts.append(status is not None and status is not E2EStatus.OK)
        return status

    def wrap_fast(f):
        return lambda data: verdict(f(data))

    def wrap_feed(feed, fast_ids):
        # (feed hands the ids with a feed of their own to it, which records them)
        return lambda fid, data: feed(fid, data) if fid in fast_ids else verdict(feed(fid, data))

    fast = col.feeds
    fast.update({fid: wrap_fast(f) for fid, f in fast.items()})
    col.feed = wrap_feed(col.feed, frozenset(fast))
    taken = []
    real_take = loop._take_all

    def take(msgs):
        verdicts.clear()
        real_take(msgs)
        data = [m for m in msgs if not m.is_error_frame]
        assert len(data) == len(verdicts)
        taken.extend(zip(data, verdicts))

    loop._take_all = take
    return taken


def test_the_loop_logs_every_frame_as_it_came_and_went(embedded_cfg, tmp_path):
    """Replies refused (a bad CRC, a repeat), error frames, foreign frames (classic, empty, FD of
    12 and 64 bytes), frames stamped apart or not at all: in the file, every data frame received
    in bus order with its own time, FD and refused flags, no error frame; every frame sent."""
    service = Service(embedded_cfg, tmp_path / "run.mcap")
    loop = service.loop
    target, tbus = loop.embedded
    real_serve = target.serve
    k = [0]

    def serve(bus):
        n = real_serve(bus)
        q = loop.bus._queue  # what the target sent this turn, waiting for the loop
        if k[0] % 7 == 1 and q:  # a corrupted reply
            d = bytearray(q[0].data)
            d[-1] ^= 0xFF
            bus.send(Frame(q[0].arbitration_id, bytes(d)))
        if k[0] % 7 == 2 and q:  # a reply repeated (the same counter)
            bus.send(Frame(q[-1].arbitration_id, q[-1].data))
        if k[0] % 7 == 3:
            bus.send(can.Message(arbitration_id=0x20, is_error_frame=True, data=bytes(8)))  # (no ACK)
        if k[0] % 5 == 4:
            bus.send(Frame(0x7A0, bytes(range(5))))
            bus.send_many([Frame(0x7A1, b""), Frame(0x7A2, bytes(range(64)), is_fd=True),
                           Frame(0x7A3, bytes(12), is_fd=True)])
        if k[0] % 6 == 5:
            q.append(Frame(0x7A4, b"\x01\x02"))  # no timestamp (0.0)
        k[0] += 1
        return n

    target.serve = serve
    try:
        loop.startup()
        taken = spy_frames(loop)
        first = len(loop.stage.compiled)
        for c in range(60):
            loop.cycle(c, loop.period_ns * c + 10**12)
        in_cycles = len(taken)  # (the shut-down's frames are in no cycle's record)
        loop.shutdown()
    finally:
        service.close()
    assert first and len(loop.stage.compiled) <= stage_module.LOGGERS_COMPILED
    frames = [f for _t, f in iter_frames(tmp_path / "run.mcap")]
    rx = [f for f in frames if f["dir"] == "rx"]
    assert [(f["id"], f["fd"], f["rejected"], f["data"]) for f in rx] == [
        (m.arbitration_id, bool(m.is_fd), r, list(m.data)) for m, r in taken[:in_cycles]]
    assert sum(f["rejected"] for f in rx) >= 10 and {f["dlc"] for f in rx} >= {0, 2, 5, 8, 12, 64}
    for f, (m, _r) in zip(rx, taken):
        if m.timestamp:
            assert f["t_ns"] == int(m.timestamp * 1e9)
        else:  # stamped when logged
            assert f["t_ns"] > 1.6e18
    tx = [f for f in frames if f["dir"] == "tx"]
    assert len(tx) == 60 * 3 and not any(f["rejected"] or f["fd"] for f in tx)  # SYNC + 2 torques a cycle
    per_cycle = [m["frames"] for _t, m in iter_messages(tmp_path / "run.mcap", TOPIC_CAN)]
    assert len(per_cycle) == 60 and all(c[0]["dir"] == "tx" and c[-1]["dir"] == "tx" for c in per_cycle)


def test_new_shapes_past_the_compiled_bound_take_the_general_packing(embedded_cfg, tmp_path, monkeypatch):
    """A node sending frames of ever new lengths: loggers compiled (where a cycle's torques are
    out) up to LOGGERS_COMPILED, then the general packing; every frame logged either way."""
    monkeypatch.setattr(stage_module, "LOGGERS_COMPILED", 5)
    service = Service(embedded_cfg, tmp_path / "run.mcap")
    loop = service.loop
    stage = loop.stage
    try:
        stage.discard()
        sent = []
        for n in range(12):
            m = Frame(0x7B0, bytes(range(n)), timestamp=1.0 + n)
            sent.append(m)
            general = stage.packed_generally
            loop._take_all([m])
            assert stage.packed_generally == general + 1  # a new shape: the general packing
            assert len(stage.compiled) == min(n, 5)  # nothing compiled while frames are taken
            stage.compile_loggers()  # (as the cycle does at its end)
            loop._take_all([Frame(0x7B0, bytes(range(n)), timestamp=1.0 + n)])  # its logger, when compiled
            assert stage.packed_generally == general + 1 + (n >= 5)
        logged = unpack_frames(stage.frames())
        assert len(stage.compiled) == 5  # lengths 0..4; the last of them still the one in use
        assert stage.rx_loggers[0x7B0, 1] is stage.compiled[(True, (0x7B0,), (0,), (4,))]
        assert logged == [(int(m.timestamp * 1e9), 0x7B0, FRAME_FD if m.is_fd else 0, m.data)
                          for m in sent for _twice in (0, 1)]
        stage.discard()
    finally:
        service.close()


def test_batches_of_one_first_id_and_other_lengths_keep_their_own_loggers(embedded_cfg, tmp_path):
    """The replies with the drives' heartbeats (every 100 ms) start with the same id as the
    replies without: each shape keeps its compiled logger (by first id and number of frames),
    so after both were seen once neither is packed the general way again."""
    service = Service(embedded_cfg, tmp_path / "run.mcap")
    loop = service.loop
    stage = loop.stage
    general = []
    try:
        stage.discard()
        sent = []
        for k in range(8):
            n = 5 if k % 3 == 2 else 3  # a longer batch now and then, the same first id
            ts = 2.0 + k  # one timestamp object for the batch, as the in-process bus stamps it
            batch = [Frame(0x7C0 + i, bytes([k, i]), timestamp=ts) for i in range(n)]
            before = stage.packed_generally
            loop._take_all(batch)
            if stage.packed_generally > before:
                general.append(n)
            stage.compile_loggers()  # (as the cycle does at its end)
            sent += batch
        assert general == [3, 5]  # each shape the general way once, when first seen
        assert stage.rx_loggers[0x7C0, 3] is stage.compiled[(True, (0x7C0, 0x7C1, 0x7C2), (0,) * 3, (2,) * 3)]
        assert stage.rx_loggers[0x7C0, 5] is stage.compiled[(True, tuple(range(0x7C0, 0x7C5)), (0,) * 5, (2,) * 5)]
        logged = unpack_frames(stage.frames())
        assert logged == [(int(m.timestamp * 1e9), m.arbitration_id, 0, m.data) for m in sent]
        stage.discard()
    finally:
        service.close()
