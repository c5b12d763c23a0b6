"""The per-cycle codec and reply collector, the same cases on classic CAN and CAN FD."""
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from drivers.cycle_frames import CycleCodec, TxCounters
from drivers.e2e import E2EStatus
from drivers.protocol import (
    ID_FT_FD,
    ID_FT_FORCE,
    ID_FT_TORQUE,
    ID_HEARTBEAT,
    ID_JOINT_STATE,
    ID_STATE_FD,
    ID_SYNC,
    ID_TORQUE,
    ID_TORQUE_FD,
    DriveState,
    FtStatus,
    NmtCommand,
    Protocol,
    TorqueMode,
)
from drivers.replies import Heartbeat, check_protocol_versions
from hil.errors import EncodeRangeError, StartupError

OK, REPEATED, WRONG, BAD, MISSING = (E2EStatus.OK, E2EStatus.REPEATED, E2EStatus.WRONG_SEQUENCE,
                                     E2EStatus.BAD_CRC, E2EStatus.MISSING)
N = 3


class Drives:
    """The far side, reduced to encoding replies for a SYNC counter."""

    def __init__(self, proto: Protocol, fd: bool):
        self.p, self.fd = proto, fd

    def replies(self, k, q=(0.1, 0.2, 0.3), dq=(1.0, 2.0, 3.0), f=(1.0, 2.0, 3.0), t=(0.1, 0.2, 0.3),
                states=(DriveState.ENABLED,) * N, ft_counter=None, ft_status=FtStatus.OK):
        p = self.p
        c_ft = k if ft_counter is None else ft_counter
        if self.fd:
            return [(ID_STATE_FD, p.encode_state_fd(k, q, dq, states)),
                    (ID_FT_FD, p.encode_ft_fd(c_ft, f, t, ft_status))]
        out = [(ID_JOINT_STATE + j + 1, p.encode_joint_state(j, k, q[j], dq[j], states[j])) for j in range(N)]
        ff, tt = p.encode_ft(c_ft, f, t, ft_status)
        return out + [(ID_FT_FORCE, ff), (ID_FT_TORQUE, tt)]


@pytest.fixture(params=[False, True], ids=["classic", "fd"])
def rig(request):
    proto = Protocol(N)
    codec = CycleCodec(proto, fd=request.param)
    return codec, codec.collector(), Drives(proto, request.param), proto


def run_cycle(col, k, frames):
    col.start_cycle(k)
    verdicts = [col.feed(fid, data) for fid, data in frames]
    return col.finish(), verdicts


def test_same_interface_and_ids(rig):
    codec, col, drives, proto = rig
    if codec.fd:
        assert codec.expected_reply_ids() == {ID_STATE_FD, ID_FT_FD}
    else:
        assert codec.expected_reply_ids() == {0x181, 0x182, 0x183, ID_FT_FORCE, ID_FT_TORQUE}
    assert set(codec.read_ids()) == set(codec.expected_reply_ids()) | {0x701, 0x702, 0x703}
    tx = TxCounters()
    fid, data = codec.sync_frame(tx)
    assert fid == ID_SYNC and tx[ID_SYNC] == 0 and proto.decode(fid, data).counter == 0


def test_a_good_cycle_applies_everything(rig):
    codec, col, drives, _ = rig
    r, verdicts = run_cycle(col, 4, drives.replies(4))
    assert all(v is OK for v in verdicts) and col.complete
    np.testing.assert_allclose(r.q, [0.1, 0.2, 0.3], atol=1e-6)
    np.testing.assert_allclose(r.dq, [1.0, 2.0, 3.0], atol=1e-5)
    np.testing.assert_allclose(r.f_int, [1, 2, 3, 0.1, 0.2, 0.3], atol=1e-3)
    assert r.all_fresh and r.joint_status == (OK,) * N and r.ft_status is OK
    assert r.drive_state == (DriveState.ENABLED,) * N and r.rejected == r.missing == r.foreign == 0


def test_finish_with_views_gives_the_collectors_arrays_and_the_same_replies(rig):
    codec, col, drives, _ = rig
    col.start_cycle(4)
    for fid, data in drives.replies(4):
        col.feed(fid, data)
    v = col.finish(views=True)
    assert v.q is col.q and v.dq is col.dq and v.f_int is col.f_int
    c = col.finish()
    assert c.q is not col.q and c.dq is not col.dq and c.f_int is not col.f_int
    for a, b in zip(v, c):
        assert (a.tobytes() == b.tobytes()) if isinstance(a, np.ndarray) else a == b


def test_command_frames_round_trip(rig):
    codec, _, _, proto = rig
    tx = TxCounters()
    frames = codec.command_frames(np.array([1.5, -2.25, 300.0]), TorqueMode.TORQUE, tx)
    frames2 = codec.command_frames([0.0, 0.0, 0.0], [TorqueMode.OFF, TorqueMode.TORQUE, TorqueMode.OFF], tx)
    if codec.fd:
        assert [f for f, _ in frames] == [ID_TORQUE_FD] and len(frames[0][1]) == 32
        s = proto.decode(ID_TORQUE_FD, frames[0][1]).signals
        assert (s["J1_Torque"], s["J2_Torque"], s["J3_Torque"]) == pytest.approx((1.5, -2.25, 300.0))
        assert s["J1_Mode"] == s["J3_Mode"] == 1 and s["J4_Mode"] == 0 and s["J4_Torque"] == 0
        s2 = proto.decode(ID_TORQUE_FD, frames2[0][1]).signals
        assert (s2["J1_Mode"], s2["J2_Mode"], s2["J3_Mode"]) == (0, 1, 0) and s2["Counter"] == 1
    else:
        assert [f for f, _ in frames] == [ID_TORQUE + 1, ID_TORQUE + 2, ID_TORQUE + 3]
        dec = [proto.decode(f, d) for f, d in frames]
        assert [d.signals["Torque"] for d in dec] == pytest.approx([1.5, -2.25, 300.0])
        assert all(d.signals["Mode"] == 1 and d.counter == 0 for d in dec)
        assert [proto.decode(f, d).signals["Mode"] for f, d in frames2] == [0, 1, 0]
    assert all(codec.to_message(f, d).is_fd == codec.fd for f, d in frames)
    with pytest.raises(EncodeRangeError):
        codec.command_frames([float("nan"), 0.0, 0.0], TorqueMode.TORQUE, tx)


def test_classic_torque_frames_match_protocol_golden_encoder():
    proto = Protocol(2)
    frames = CycleCodec(proto, fd=False).command_frames([-12.34, 0.0], TorqueMode.TORQUE, {ID_TORQUE + 1: 6})
    assert frames[0][1].hex() == "e5172efb"  # the golden J1 torque of test_drivers_protocol


def test_bad_crc_rejects_the_frame_whole_nothing_partially_applied(rig):
    codec, col, drives, _ = rig
    run_cycle(col, 0, drives.replies(0))
    before = (col.q.copy(), col.dq.copy(), col.f_int.copy(), list(col.drive_state))
    frames = drives.replies(1, q=(5.0, 5.0, 5.0), dq=(9.0, 9.0, 9.0), f=(50.0, 50.0, 50.0),
                            states=(DriveState.FAULT,) * N)
    corrupt = []
    for fid, data in frames:
        bad = bytearray(data)
        bad[-1] ^= 0x40  # a flipped bit in the last payload byte: the CRC no longer matches
        corrupt.append((fid, bytes(bad)))
    r, verdicts = run_cycle(col, 1, corrupt)
    assert all(v is BAD for v in verdicts)
    np.testing.assert_array_equal(col.q, before[0])
    np.testing.assert_array_equal(col.dq, before[1])
    np.testing.assert_array_equal(col.f_int, before[2])
    assert list(col.drive_state) == before[3]
    assert r.joint_status == (BAD,) * N and r.ft_status is BAD and not any(r.joint_fresh)
    assert r.missing == len(codec.expected_reply_ids()) and r.rejected == len(frames)


def test_wrong_length_counts_as_bad_crc(rig):
    codec, col, drives, _ = rig
    fid, data = drives.replies(0)[0]
    r, verdicts = run_cycle(col, 0, [(fid, data[:-1])])
    assert verdicts == [BAD] and r.joint_status[0] is BAD


def test_duplicate_is_repeated_and_stale_is_wrong_sequence(rig):
    codec, col, drives, _ = rig
    run_cycle(col, 0, drives.replies(0))
    frames = drives.replies(1)
    r, verdicts = run_cycle(col, 1, frames + frames[:1])
    assert verdicts[-1] is REPEATED and r.joint_status[0] is OK  # the first copy was applied
    # A frame from cycle 1 arriving in cycle 3 (late), before cycle 3's own frame:
    old = drives.replies(2)[:1]
    r, verdicts = run_cycle(col, 3, old + drives.replies(3))
    assert verdicts[0] is WRONG and r.joint_status[0] is OK and r.joint_fresh[0]
    # Only a stale one: rejected, the joint is not fresh and says why.
    r, verdicts = run_cycle(col, 4, drives.replies(2)[:1])
    assert verdicts == [WRONG] and r.joint_status[0] is WRONG and not r.joint_fresh[0]
    if not codec.fd:
        assert col.joint_counts[0][WRONG] == 2 and col.joint_counts[0][REPEATED] == 1


def test_frozen_counter_is_repeated_every_cycle(rig):
    codec, col, drives, _ = rig
    run_cycle(col, 0, drives.replies(0))
    for k in range(1, 20):
        r, _ = run_cycle(col, k, drives.replies(1))  # the counter stuck at 1
        if k > 1:
            assert r.joint_status == (REPEATED,) * N and not any(r.joint_fresh)
    assert col.joint_counts[1][REPEATED] == 18


def test_missing_frames_are_counted_per_joint(rig):
    codec, col, drives, _ = rig
    frames = drives.replies(0)
    r, _ = run_cycle(col, 0, frames[1:])  # the first frame never came
    if codec.fd:
        assert r.joint_status == (MISSING,) * N and r.ft_status is OK
    else:
        assert r.joint_status == (MISSING, OK, OK) and r.missing == 1
    assert col.joint_counts[0][MISSING] == 1 and not col.complete


def test_ft_halves_matched_by_sample_counter_never_mixed():
    proto = Protocol(N)
    codec = CycleCodec(proto, fd=False)
    col = codec.collector()
    drives = Drives(proto, False)
    run_cycle(col, 0, drives.replies(0, f=(1.0, 1.0, 1.0), t=(0.1, 0.1, 0.1)))
    # Without the SYNC counter (sequence rule only) a force half of sample 1 and a torque half
    # of sample 2 are both in sequence, but they are not one sample: nothing is applied.
    f1, _ = proto.encode_ft(1, (7.0, 7.0, 7.0), (0.7, 0.7, 0.7))
    _, t2 = proto.encode_ft(2, (8.0, 8.0, 8.0), (0.8, 0.8, 0.8))
    col.start_cycle(None)
    assert col.feed(ID_FT_FORCE, f1) is OK and col.feed(ID_FT_TORQUE, t2) is OK
    r = col.finish()
    assert not r.ft_fresh and r.ft_status is MISSING
    np.testing.assert_allclose(r.f_int, [1, 1, 1, 0.1, 0.1, 0.1], atol=1e-3)
    # The halves in the other order, same sample: applied.
    f3, t3 = proto.encode_ft(3, (9.0, 9.0, 9.0), (0.9, 0.9, 0.9))
    col.start_cycle(3)
    assert col.feed(ID_FT_TORQUE, t3) is OK and col.feed(ID_FT_FORCE, f3) is OK
    r = col.finish()
    assert r.ft_fresh
    np.testing.assert_allclose(r.f_int, [9, 9, 9, 0.9, 0.9, 0.9], atol=1e-3)


def test_ft_sensor_fault_is_not_applied_and_saturation_is_flagged(rig):
    codec, col, drives, _ = rig
    run_cycle(col, 0, drives.replies(0, f=(1.0, 2.0, 3.0)))
    r, _ = run_cycle(col, 1, drives.replies(1, f=(0.0, 0.0, 0.0), ft_status=FtStatus.FAULT))
    assert r.ft_sensor is FtStatus.FAULT and not r.ft_fresh and r.ft_status is OK
    np.testing.assert_allclose(r.f_int[:3], [1, 2, 3], atol=1e-3)
    # At the end of the range: saturated, even if the sensor claims OK.
    r, _ = run_cycle(col, 2, drives.replies(2, f=(327.67, 0.0, 0.0)))
    assert r.ft_sensor is FtStatus.SATURATED and r.ft_fresh
    r, _ = run_cycle(col, 3, drives.replies(3, ft_status=FtStatus.SATURATED))
    assert r.ft_sensor is FtStatus.SATURATED
    assert col.ft_sensor_counts[FtStatus.FAULT] == 1 and col.ft_sensor_counts[FtStatus.SATURATED] == 2


def test_foreign_frames_are_counted_not_applied(rig):
    codec, col, drives, _ = rig
    r, verdicts = run_cycle(col, 0, [(0x001, bytes(8))] * 5 + drives.replies(0))
    assert verdicts[:5] == [None] * 5 and r.foreign == 5 and col.foreign_frames == 5 and r.all_fresh


def test_heartbeats_and_the_protocol_version_check(rig):
    codec, col, _, proto = rig
    col.start_cycle(0)
    for j in range(N):
        assert col.feed(ID_HEARTBEAT + j + 1, proto.encode_heartbeat(j, 0, DriveState.DISABLED, 0)) is OK
    assert col.feed(ID_HEARTBEAT + 1, proto.encode_heartbeat(0, 0, DriveState.DISABLED, 0)) is REPEATED
    r = col.finish()
    assert [h.joint for h in r.heartbeats] == [0, 1, 2]
    check_protocol_versions(r.heartbeats, N)
    col.start_cycle(1)
    col.feed(ID_HEARTBEAT + 2, proto.encode_heartbeat(1, 1, DriveState.FAULT, 1, version=2))
    r = col.finish()
    assert col.protocol_version == [1, 2, 1] and col.fault_code[1] == 1
    assert col.drive_state[1] is DriveState.FAULT
    with pytest.raises(StartupError, match=r"joint 2: protocol version 2.*speaks protocol version 1"):
        check_protocol_versions(r.heartbeats, N)
    with pytest.raises(StartupError, match="joint 3: no heartbeat"):
        check_protocol_versions([Heartbeat(0, DriveState.DISABLED, 0, 1), Heartbeat(1, DriveState.DISABLED, 0, 1)], N)


def test_nmt_frame(rig):
    codec, _, _, proto = rig
    fid, data = codec.nmt_frame(NmtCommand.RESET_FAULT, 2, TxCounters())
    s = proto.decode(fid, data).signals
    assert fid == 0 and s["Command"] == 3 and s["Node"] == 2


@settings(max_examples=200, deadline=None)
@given(fd=st.booleans(), frames=st.lists(st.tuples(
    st.sampled_from([0x181, 0x182, 0x183, 0x190, 0x191, 0x188, 0x192, 0x701, 0x702, 0x7FF, 0x001]),
    st.binary(min_size=0, max_size=64)), max_size=12))
def test_random_frames_never_raise_and_never_apply(fd, frames):
    proto = Protocol(N)
    col = CycleCodec(proto, fd=fd).collector()
    col.start_cycle(5)
    for fid, data in frames:
        v = col.feed(fid, data)
        assert v is None or isinstance(v, E2EStatus)
    r = col.finish()
    # Random bytes pass a CRC 1 time in 256 (CRC-8) at most; anything applied passed it.
    applied = sum(n for (fid, s), n in col.counts.items() if s is OK)
    assert applied <= len(frames) and r.rejected + applied + r.foreign == len(frames)


def test_ok_counts_are_folded_into_counts_and_joint_counts():
    """Accepted frames are counted in a plain dict on the hot path; reading ``counts`` or
    ``joint_counts`` folds them in, in any order and any number of times."""
    proto = Protocol(N)
    for fd in (False, True):
        codec = CycleCodec(proto, fd=fd)
        col, drives = codec.collector(), Drives(proto, fd)
        for k in range(5):
            col.start_cycle(k)
            for fid, data in drives.replies(k):
                assert col.feed(fid, data) is OK
            col.finish()
            if k == 2:  # a read in the middle
                assert col.joint_counts[0][OK] == 3
        state_ids = [ID_STATE_FD] if fd else [ID_JOINT_STATE + j + 1 for j in range(N)]
        for _ in range(2):
            assert all(col.counts[(fid, OK)] == 5 for fid in state_ids)
            assert all(col.joint_counts[j][OK] == 5 for j in range(N))
            assert col.ft_counts[OK] == 5 and col.rejected_total() == 0


def test_inproc_drain_is_recv_nowait_until_none():
    import can

    from drivers.inproc import InProcessBus

    a = InProcessBus("test-drain")
    b = InProcessBus("test-drain", can_filters=[{"can_id": 0x181, "can_mask": 0x7F0}])
    c = InProcessBus("test-drain")
    try:
        ids = [0x181, 0x080, 0x18F, 0x701, 0x185]
        for i in ids:
            a.send(can.Message(arbitration_id=i, data=b"\x00", is_extended_id=False))
        assert [m.arbitration_id for m in b.drain()] == [0x181, 0x18F, 0x185]
        assert b.drain() == [] and b.recv_nowait() is None
        got = []
        while (m := c.recv_nowait()) is not None:
            got.append(m.arbitration_id)
        assert got == ids
    finally:
        for bus in (a, b, c):
            bus.shutdown()


@pytest.mark.parametrize("fd", [False, True])
def test_the_controllers_tx_ids_are_sync_its_torque_frames_and_nmt(fd):
    """CycleCodec.tx_ids, the controller sender's allow-list: every frame a cycle, a shutdown and
    an NMT command put on the bus, and nothing else (no reply, heartbeat or other node's ID)."""
    from drivers.protocol import ID_NMT

    proto = Protocol(N)
    codec = CycleCodec(proto, fd=fd)
    torque = {ID_TORQUE_FD} if fd else {ID_TORQUE + j + 1 for j in range(N)}
    assert codec.tx_ids() == {ID_SYNC, ID_NMT, *torque}
    tx = TxCounters()
    sent = {codec.sync_frame(tx)[0], codec.nmt_frame(NmtCommand.DISABLE, 0, tx)[0]}
    for mode in (TorqueMode.TORQUE, [TorqueMode.OFF] * N):
        sent |= {fid for fid, _d in codec.command_frames([0.0] * N, mode, tx)}
    assert sent == codec.tx_ids()
    assert not codec.tx_ids() & (set(codec.read_ids()) | set(proto.heartbeat_ids()))


def _reference_protocol(n: int) -> Protocol:
    """A Protocol on the reference codecs only: what a machine without drivers/_frames.c runs."""
    import drivers.codec

    saved = drivers.codec.FRAMES_COMPILED
    drivers.codec.FRAMES_COMPILED = False
    try:
        proto = Protocol(n)
    finally:
        drivers.codec.FRAMES_COMPILED = saved
    for c in proto.codecs.values():
        assert c.c_decoder is None and c.decode_values == c._decode_checked and c.encode_seq == c._encode_checked
    return proto


@settings(max_examples=60, deadline=None)
@given(seed=st.integers(0, 2**32 - 1))
def test_generated_state_feed_is_the_general_feed(seed):
    """The generated per-frame feeds of classic joint-state, F/T and heartbeat frames against
    the general path (the same collector with them switched off), on a random stream: good
    frames, flipped bits, wrong lengths, repeats, stale and foreign counters, F/T halves of
    different samples, sensor faults and saturated readings, heartbeats with their own counters
    (steps and jumps), any drive state, fault code and version, cycles with and without a SYNC
    counter, a counter reset. Every verdict, sample, status, heartbeat and count is the same, and
    the same again with the feeds on the reference decoders (drivers/_frames.c not built)."""
    rng = np.random.default_rng(seed)
    proto = Protocol(N)
    codec = CycleCodec(proto, fd=False)
    fast, general = codec.collector(), codec.collector()
    reference = CycleCodec(_reference_protocol(N), fd=False).collector()
    assert set(fast._fast) == {*proto.joint_state_ids(), ID_FT_FORCE, ID_FT_TORQUE, *proto.heartbeat_ids()}
    assert set(reference._fast) == set(fast._fast)
    general._fast = {}
    drives = Drives(proto, False)
    hb_counters, heartbeats = [0] * N, 0
    for k in range(40):
        sync = None if rng.random() < 0.2 else k % 16
        for col in (fast, general, reference):
            col.start_cycle(sync)
        if rng.random() < 0.05:
            fid = ID_JOINT_STATE + 1 + int(rng.integers(N))
            for col in (fast, general, reference):
                col.reset(fid)
        frames = drives.replies(int(rng.integers(0, 16)) if rng.random() < 0.2 else k,
                                q=tuple(rng.uniform(-8, 8, N)), dq=tuple(rng.uniform(-80, 80, N)),
                                states=tuple(DriveState(int(s)) for s in rng.integers(0, 4, N)),
                                f=tuple(rng.choice([-327.68, 327.67, 0.0]) if rng.random() < 0.1
                                        else rng.uniform(-300, 300) for _ in range(3)),
                                t=tuple(rng.uniform(-30, 30, 3)),
                                ft_status=FtStatus(int(rng.integers(0, 3))) if rng.random() < 0.3 else FtStatus.OK)
        if rng.random() < 0.15:  # one F/T half from another sample
            other = drives.replies(int(rng.integers(0, 16)), f=tuple(rng.uniform(-300, 300, 3)))
            h = int(rng.integers(2))
            frames[N + h] = other[N + h]
        for j in range(N):  # heartbeats among the replies
            if rng.random() < 0.4:
                step = 1 if rng.random() < 0.8 else int(rng.integers(0, 16))
                hb_counters[j] = (hb_counters[j] + step) % 16
                hb = proto.encode_heartbeat(j, hb_counters[j], DriveState(int(rng.integers(0, 4))),
                                            int(rng.integers(0, 16)), int(rng.integers(1, 4)))
                frames.insert(int(rng.integers(len(frames) + 1)), (ID_HEARTBEAT + j + 1, hb))
        out = []
        for fid, data in frames:
            r = rng.random()
            if r < 0.1:
                b = bytearray(data)
                b[int(rng.integers(len(b)))] ^= 1 << int(rng.integers(8))
                data = bytes(b)
            elif r < 0.15:
                data = data[:-1]
            out.append((fid, data))
            if rng.random() < 0.1:
                out.append((fid, data))  # a duplicate
        if rng.random() < 0.2:
            out = [out[i] for i in rng.permutation(len(out))]  # reordered (the torque half first...)
        for fid, data in out:
            assert fast.feed(fid, data) is general.feed(fid, data) is reference.feed(fid, data)
        a, b, c = fast.finish(), general.finish(), reference.finish()
        for x, y, z in zip(a, b, c):
            if isinstance(x, np.ndarray):
                assert x.tobytes() == y.tobytes() == z.tobytes()
            else:
                assert x == y == z
        assert (fast.fault_code, fast.protocol_version) == (general.fault_code, general.protocol_version)
        assert (reference.fault_code, reference.protocol_version) == (general.fault_code, general.protocol_version)
        heartbeats += len(a.heartbeats)  # (compared with the rest of CycleReplies above)
    assert heartbeats > 0
    for col in (fast, reference):
        assert col.counts == general.counts and col.joint_counts == general.joint_counts
        assert col.ft_counts == general.ft_counts and col.ft_sensor_counts == general.ft_sensor_counts


@settings(max_examples=40, deadline=None)
@given(seed=st.integers(0, 2**32 - 1))
def test_compiled_command_batch_is_frame_by_frame(seed):
    """The compiled encoder of a cycle's classic torque frames (one mode, drivers/_frames.c's
    Batch) against the frame by frame path on the reference encoder: the same bytes and
    counters, torques at and past the limits, rounding edges, NaN (refused by both:
    EncodeRangeError, counters as frame by frame leaves them)."""
    rng = np.random.default_rng(seed)
    proto = Protocol(7)
    compiled = CycleCodec(proto, fd=False)
    assert compiled._batch is not None
    slow = CycleCodec(proto, fd=False)
    slow._batch = None
    slow._tq = [(fid, proto.codec(fid)._encode_checked, mode_first) for fid, _e, mode_first in slow._tq]
    lo, hi, scale = proto.codec(ID_TORQUE + 1).ranges["Torque"]
    check_batch_against_frame_by_frame(rng, compiled, slow, lo, hi, scale)
    reference = CycleCodec(_reference_protocol(7), fd=False)  # no batch: frame by frame on the reference
    assert reference._batch is None
    check_batch_against_frame_by_frame(np.random.default_rng(seed), reference, slow, lo, hi, scale)


def check_batch_against_frame_by_frame(rng, codec, slow, lo, hi, scale):
    ta, tb = TxCounters(), TxCounters()
    for k in range(60):
        tau = rng.uniform(lo, hi, 7)
        r = rng.random()
        if r < 0.1:
            tau[int(rng.integers(7))] = rng.choice([lo, hi, lo - scale, hi + scale])
        elif r < 0.15:
            tau[int(rng.integers(7))] = np.nan
        elif r < 0.3:
            tau = np.round(tau / scale) * scale + scale / 2  # exactly half a step
        mode = TorqueMode(int(rng.integers(0, 2)))
        try:
            want = slow.command_frames(tau, mode, tb)
        except EncodeRangeError:
            with pytest.raises(EncodeRangeError):
                codec.command_frames(tau, mode, ta)
        else:
            assert codec.command_frames(tau, mode, ta) == want
        assert dict(ta) == dict(tb)
