"""The DBC codecs: golden bytes, round trips, E2E rejection, and nothing but typed errors."""
import math
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from drivers.e2e import E2EChecker, E2EStatus, crc8_sae_j1850, frame_crc
from drivers.protocol import (
    DEFAULT_DBC,
    ID_FT_FORCE,
    ID_JOINT_STATE,
    ID_SYNC,
    ID_TORQUE,
    DriveState,
    FrameKind,
    NmtCommand,
    Protocol,
    TorqueMode,
)
from hil.errors import CrcError, EncodeRangeError, FrameLengthError, ProtocolError, UnknownFrameError


@pytest.fixture(scope="module")
def proto():
    return Protocol(2)


def test_crc8_sae_j1850_check_value():
    # The catalogued check value of CRC-8/SAE-J1850 (poly 0x1D, init 0xFF, xorout 0xFF).
    assert crc8_sae_j1850(b"123456789") == 0x4B


GOLDEN = [
    ("sync counter 5", lambda p: p.encode_sync(5), "5805"),
    ("J1 state", lambda p: p.encode_joint_state(0, 3, 1.2345, -0.5, DriveState.ENABLED), "c02344d612b03cff"),
    ("J2 state", lambda p: p.encode_joint_state(1, 15, -3.0, 12.5, DriveState.FAULT), "2c3f4039d2d01213"),
    ("J1 torque", lambda p: p.encode_torque(0, 7, -12.34, TorqueMode.TORQUE), "e5172efb"),
    ("J2 heartbeat", lambda p: p.encode_heartbeat(1, 2, DriveState.DISABLED, 1), "7a120101"),
    ("NMT enable all", lambda p: p.encode_nmt(0, NmtCommand.ENABLE, 0), "5c000100"),
    ("FT force", lambda p: p.encode_ft(9, (1.5, -2.25, 100.0), (0.1, -0.2, 0.003))[0], "5c0996001fff1027"),
    ("FT torque", lambda p: p.encode_ft(9, (1.5, -2.25, 100.0), (0.1, -0.2, 0.003))[1], "7309640038ff0300"),
]


@pytest.mark.parametrize("name,make,hexbytes", GOLDEN, ids=[g[0] for g in GOLDEN])
def test_golden_bytes(proto, name, make, hexbytes):
    assert make(proto).hex() == hexbytes


def test_golden_torque_bytes_by_hand(proto):
    # -12.34 N m at 0.01 N m/bit = -1234 = 0xFB2E little-endian; mode 1 in the high nibble of byte 1.
    data = proto.encode_torque(0, 7, -12.34, TorqueMode.TORQUE)
    assert data[1] == 0x17 and data[2:4] == bytes([0x2E, 0xFB])
    assert data[0] == frame_crc(ID_TORQUE + 1, data)


@settings(max_examples=200, deadline=None)
@given(
    joint=st.integers(0, 1),
    counter=st.integers(0, 15),
    pos=st.floats(-8.3, 8.3),
    vel=st.floats(-83.0, 83.0),
    state=st.sampled_from(list(DriveState)),
)
def test_joint_state_round_trip(proto, joint, counter, pos, vel, state):
    data = proto.encode_joint_state(joint, counter, pos, vel, state)
    dec = proto.decode(ID_JOINT_STATE + joint + 1, data)
    assert dec.kind is FrameKind.JOINT_STATE and dec.joint == joint and dec.counter == counter
    assert abs(dec.signals["Position"] - pos) <= 0.5e-6 + 1e-12
    assert abs(dec.signals["Velocity"] - vel) <= 0.5e-5 + 1e-12
    assert dec.signals["State"] == state


@settings(max_examples=200, deadline=None)
@given(counter=st.integers(0, 15), torque=st.floats(-327.0, 327.0), mode=st.sampled_from(list(TorqueMode)))
def test_torque_round_trip(proto, counter, torque, mode):
    dec = proto.decode(ID_TORQUE + 1, proto.encode_torque(0, counter, torque, mode))
    assert abs(dec.signals["Torque"] - torque) <= 0.005 + 1e-9 and dec.signals["Mode"] == mode


@settings(max_examples=300, deadline=None)
@given(frame_id=st.sampled_from([0x000, 0x080, 0x181, 0x182, 0x201, 0x701, 0x190, 0x191, 0x7FF, 0x123]),
       data=st.binary(min_size=0, max_size=8))
def test_random_bytes_raise_only_protocol_errors(proto, frame_id, data):
    try:
        dec = proto.decode(frame_id, data)
    except ProtocolError:
        return
    # A frame that passes must have a matching CRC: random data does so 1 time in 256.
    assert data[0] == frame_crc(frame_id, data)
    assert dec.counter == data[1] & 0x0F


def test_one_flipped_bit_is_rejected_whole(proto):
    data = bytearray(proto.encode_joint_state(0, 1, 0.5, 0.1, DriveState.ENABLED))
    for byte in range(8):
        for bit in range(8):
            bad = bytearray(data)
            bad[byte] ^= 1 << bit
            with pytest.raises(CrcError):
                proto.decode(ID_JOINT_STATE + 1, bytes(bad))


def test_frame_copied_to_another_id_fails_crc(proto):
    data = proto.encode_joint_state(0, 1, 0.5, 0.1, DriveState.ENABLED)
    with pytest.raises(CrcError):
        proto.decode(ID_JOINT_STATE + 2, data)


def test_wrong_length_and_unknown_id_are_named(proto):
    with pytest.raises(FrameLengthError, match="J1_STATE.*5 data bytes.*says 8"):
        proto.decode(ID_JOINT_STATE + 1, b"\x00" * 5)
    with pytest.raises(UnknownFrameError, match="0x7FF"):
        proto.decode(0x7FF, b"\x00" * 8)


def test_out_of_range_values_are_refused_not_wrapped(proto):
    with pytest.raises(EncodeRangeError, match=r"Torque = 400.0 is outside the DBC range"):
        proto.encode_torque(0, 0, 400.0, TorqueMode.TORQUE)
    with pytest.raises(EncodeRangeError, match="outside"):
        proto.encode_torque(0, 0, math.nan, TorqueMode.TORQUE)
    with pytest.raises(EncodeRangeError, match="has no signal 'Speed'"):
        proto.encode(ID_SYNC, 0, {"Speed": 1.0})


def test_protocol_refuses_joint_counts_the_dbc_lacks():
    with pytest.raises(ValueError, match="1..7"):
        Protocol(8)


def test_e2e_checker_classifies_every_case():
    e = E2EChecker(max_delta=2)
    fid = ID_FT_FORCE
    assert e.check(fid, 3) is E2EStatus.OK  # first frame sets the reference
    assert e.check(fid, 4) is E2EStatus.OK
    assert e.check(fid, 4) is E2EStatus.REPEATED
    assert e.check(fid, 6) is E2EStatus.OK  # one frame lost: allowed with max_delta 2
    assert e.check(fid, 10) is E2EStatus.WRONG_SEQUENCE
    assert e.check(fid, 7) is E2EStatus.OK  # the rejected frame did not move the reference
    assert e.check(fid, 8) is E2EStatus.OK
    assert e.check(fid, 9) is E2EStatus.OK
    for c in range(10, 16):
        assert e.check(fid, c) is E2EStatus.OK
    assert e.check(fid, 0) is E2EStatus.OK  # wrap-around 15 -> 0
    assert e.counts[(fid, E2EStatus.REPEATED)] == 1
    assert e.counts[(fid, E2EStatus.WRONG_SEQUENCE)] == 1
    assert e.rejected() == 2
    with pytest.raises(ValueError, match=r"max_delta must be in 1\.\.15, got 0"):
        E2EChecker(max_delta=0)


def test_the_sequence_rule_in_every_case():
    """drivers.e2e.classify (E2EChecker's and the reply collector's rule) over every last
    counter (or none), counter, SYNC counter (or none) and max_delta, against its statement."""
    from drivers.e2e import classify

    for max_delta in range(1, 16):
        for last in (None, *range(16)):
            for counter in range(16):
                for expect in (None, *range(16)):
                    if last == counter:
                        want = E2EStatus.REPEATED
                    elif expect is not None:
                        want = E2EStatus.OK if counter == expect else E2EStatus.WRONG_SEQUENCE
                    elif last is None or 1 <= (counter - last) % 16 <= max_delta:
                        want = E2EStatus.OK
                    else:
                        want = E2EStatus.WRONG_SEQUENCE
                    assert classify(last, counter, expect, max_delta) is want, (last, counter, expect, max_delta)
    assert classify(1, 17, None, 2) is E2EStatus.REPEATED  # a counter past 15 is taken mod 16


@settings(max_examples=300, deadline=None)
@given(st.integers(1, 64), st.integers(0, 0x7FF), st.binary(min_size=64, max_size=64))
def test_every_frame_crc_is_the_one_crc_over_the_data_id_and_payload(length, frame_id, payload):
    """FrameCodec.crc, frame_crc / frame_crc16 and the codecs' cached data-ID registers are the
    CRC-8 (frames of <= 8 bytes) or CRC-16 (longer) of the data ID (2 bytes LE) and the payload
    after the CRC field, computed in one go."""
    from drivers.codec import FrameCodec
    from drivers.e2e import crc8_init_for, crc16_init_for

    data = payload[:length]
    data_id = bytes((frame_id & 0xFF, frame_id >> 8))
    codec = FrameCodec.__new__(FrameCodec)  # only what crc reads
    if length <= 8:
        codec.crc_bytes, codec._crc_init = 1, crc8_init_for(frame_id)
        want = crc8_sae_j1850(data_id + data[1:])
        assert codec.crc(data) == frame_crc(frame_id, data) == want
    else:
        codec.crc_bytes, codec._crc_init = 2, crc16_init_for(frame_id)
        want = _crc16_bitwise(data_id + data[2:])
        assert codec.crc(data) == frame_crc16(frame_id, data) == want


# --- CAN FD frames, the fast codec against cantools, every decoder ---------------------------------
from drivers.e2e import crc16_ccitt_false, frame_crc16  # noqa: E402
from drivers.protocol import (  # noqa: E402
    ID_FT_FD,
    ID_HEARTBEAT,
    ID_NMT,
    ID_STATE_FD,
    ID_TORQUE_FD,
    FaultCode,
    FtStatus,
)


def _crc16_bitwise(data: bytes) -> int:
    """CRC-16/CCITT-FALSE bit by bit, independent of binascii."""
    crc = 0xFFFF
    for b in data:
        crc ^= b << 8
        for _ in range(8):
            crc = ((crc << 1) ^ 0x1021) & 0xFFFF if crc & 0x8000 else (crc << 1) & 0xFFFF
    return crc


def test_crc16_check_value_and_bitwise_agreement():
    assert crc16_ccitt_false(b"123456789") == 0x29B1 == _crc16_bitwise(b"123456789")


GOLDEN_FD = [
    ("STATE_FD 2 joints", lambda p: p.encode_state_fd(5, [1.2345, -3.0], [-0.5, 12.5],
                                                      [DriveState.ENABLED, DriveState.FAULT]),
     "173d0500000000000244d612b03cff00034039d2d01213" + "00" * 41),
    ("TORQUE_FD 2 joints", lambda p: p.encode_torque_fd(7, [-12.34, 5.0], [TorqueMode.TORQUE, TorqueMode.OFF]),
     "5f460700012efb0000f40100" + "00" * 20),
    ("FT_FD", lambda p: p.encode_ft_fd(9, (1.5, -2.25, 100.0), (0.1, -0.2, 0.003)),
     "f9210996001fff1027640038ff030000"),
    ("J1 heartbeat watchdog fault", lambda p: p.encode_heartbeat(0, 3, DriveState.FAULT, FaultCode.WATCHDOG),
     "7b330101"),
]


@pytest.mark.parametrize("name,make,hexbytes", GOLDEN_FD, ids=[g[0] for g in GOLDEN_FD])
def test_golden_bytes_fd(proto, name, make, hexbytes):
    assert make(proto).hex() == hexbytes


def test_golden_fd_state_by_hand(proto):
    data = proto.encode_state_fd(5, [1.2345, -3.0], [-0.5, 12.5], [DriveState.ENABLED, DriveState.FAULT])
    assert len(data) == 64 and data[2] == 0x05  # counter in the low nibble of byte 2
    # Joint 1's slot is bytes 8..15: state, position (24 bit LE, 1e-6 rad), velocity (1e-5 rad/s).
    assert data[8] == 2 and int.from_bytes(data[9:12], "little", signed=True) == 1234500
    assert int.from_bytes(data[12:15], "little", signed=True) == -50000
    crc = _crc16_bitwise(bytes([ID_STATE_FD & 0xFF, ID_STATE_FD >> 8]) + data[2:])
    assert int.from_bytes(data[:2], "little") == crc == frame_crc16(ID_STATE_FD, data)


def test_fd_frames_are_fd_in_the_dbc_and_classic_ones_are_not(proto):
    for fid in (ID_STATE_FD, ID_TORQUE_FD, ID_FT_FD):
        assert proto.is_fd(fid) and proto.codec(fid).crc_bytes == 2
    for fid in proto.cyclic_ids() + proto.heartbeat_ids() + [ID_NMT]:
        assert not proto.is_fd(fid) and proto.codec(fid).crc_bytes == 1


def _ranges_strategy(codec):
    """Values inside every payload signal's DBC range, on its scale grid."""
    strategies = []
    for name in codec.payload_names:
        lo, hi, scale = codec.ranges[name]
        raw_lo, raw_hi = sorted((round(lo / scale), round(hi / scale)))  # (a negative scale swaps them)
        strategies.append(st.integers(raw_lo, raw_hi).map(lambda r, s=scale: r * s))
    return st.tuples(*strategies)


ALL7 = Protocol(7)


@pytest.mark.parametrize("fid", sorted(ALL7.codecs), ids=[ALL7.codecs[f].name for f in sorted(ALL7.codecs)])
@settings(max_examples=60, deadline=None)
@given(data=st.data(), counter=st.integers(0, 15))
def test_fast_codec_matches_cantools_for_every_frame(fid, data, counter):
    codec = ALL7.codecs[fid]
    values = data.draw(_ranges_strategy(codec))
    encoded = codec.encode_seq(counter, values)
    msg = ALL7.message(fid)
    reference = bytearray(msg.encode({**dict(zip(codec.payload_names, values)), "CRC": 0, "Counter": counter},
                                     scaling=True, padding=False, strict=False))
    crc = codec.crc(reference)
    reference[0] = crc & 0xFF
    if codec.crc_bytes == 2:
        reference[1] = crc >> 8
    assert encoded == bytes(reference)
    ours = ALL7.decode(fid, encoded).signals
    theirs = msg.decode(encoded, decode_choices=False, scaling=True)
    assert ours.keys() == theirs.keys()
    for k in ours:
        assert ours[k] == pytest.approx(theirs[k], abs=1e-12)
        if k in codec.payload_names:  # round trip within half a step of the scale
            assert ours[k] == pytest.approx(dict(zip(codec.payload_names, values))[k],
                                            abs=codec.ranges[k][2] / 2 + 1e-12)


@settings(max_examples=150, deadline=None)
@given(counter=st.integers(0, 15),
       pos=st.lists(st.floats(-8.3, 8.3), min_size=7, max_size=7),
       vel=st.lists(st.floats(-83.0, 83.0), min_size=7, max_size=7),
       states=st.lists(st.sampled_from(list(DriveState)), min_size=7, max_size=7))
def test_state_fd_round_trip(counter, pos, vel, states):
    dec = ALL7.decode(ID_STATE_FD, ALL7.encode_state_fd(counter, pos, vel, states))
    assert dec.kind is FrameKind.STATE_FD and dec.counter == counter
    for j in range(7):
        assert abs(dec.signals[f"J{j + 1}_Position"] - pos[j]) <= 0.5e-6 + 1e-12
        assert abs(dec.signals[f"J{j + 1}_Velocity"] - vel[j]) <= 0.5e-5 + 1e-12
        assert dec.signals[f"J{j + 1}_State"] == states[j]


@settings(max_examples=150, deadline=None)
@given(counter=st.integers(0, 15), f=st.lists(st.floats(-327.0, 327.0), min_size=3, max_size=3),
       t=st.lists(st.floats(-32.0, 32.0), min_size=3, max_size=3), status=st.sampled_from(list(FtStatus)))
def test_ft_round_trips_classic_and_fd(counter, f, t, status):
    fd = ALL7.decode(ID_FT_FD, ALL7.encode_ft_fd(counter, f, t, status)).signals
    ff, tt = (ALL7.decode(fid, d).signals for fid, d in zip((ID_FT_FORCE, ID_FT_FORCE + 1),
                                                             ALL7.encode_ft(counter, f, t, status)))
    for i, (a, b) in enumerate(zip("xyz", "xyz")):
        assert abs(fd[f"F{a}"] - f[i]) <= 0.005 + 1e-9 and abs(ff[f"F{a}"] - f[i]) <= 0.005 + 1e-9
        assert abs(fd[f"T{b}"] - t[i]) <= 0.0005 + 1e-9 and abs(tt[f"T{b}"] - t[i]) <= 0.0005 + 1e-9
    assert fd["Status"] == ff["Status"] == tt["Status"] == status


EVERY_ID = sorted(ALL7.codecs) + [0x7FF, 0x123, 0x001]


@settings(max_examples=400, deadline=None)
@given(frame_id=st.sampled_from(EVERY_ID), data=st.binary(min_size=0, max_size=64))
def test_random_bytes_into_every_decoder_raise_only_protocol_errors(frame_id, data):
    try:
        dec = ALL7.decode(frame_id, data)
    except ProtocolError:
        return
    codec = ALL7.codecs[frame_id]
    assert len(data) == codec.length
    assert int.from_bytes(data[:codec.crc_bytes], "little") == codec.crc(data)
    assert dec.counter == dec.signals["Counter"]


@settings(max_examples=200, deadline=None)
@given(frame_id=st.sampled_from(sorted(ALL7.codecs)), data=st.data())
def test_right_length_random_payloads_are_rejected_by_crc(frame_id, data):
    codec = ALL7.codecs[frame_id]
    payload = data.draw(st.binary(min_size=codec.length, max_size=codec.length))
    good_crc = codec.crc(payload)
    if int.from_bytes(payload[:codec.crc_bytes], "little") == good_crc:
        return  # the 1 in 256 (or 65536) that is valid by chance
    with pytest.raises(CrcError):
        ALL7.decode(frame_id, payload)


def test_fd_one_flipped_bit_anywhere_is_rejected(proto):
    data = proto.encode_state_fd(3, [0.5, -0.5], [0.1, 0.2], [DriveState.ENABLED] * 2)
    for byte in range(64):
        for bit in range(8):
            bad = bytearray(data)
            bad[byte] ^= 1 << bit
            with pytest.raises(CrcError):
                proto.decode(ID_STATE_FD, bytes(bad))


def test_fd_encoders_refuse_wrong_joint_counts_and_bad_values(proto):
    with pytest.raises(EncodeRangeError, match="3 values for 2 joints"):
        proto.encode_torque_fd(0, [1.0, 2.0, 3.0], [TorqueMode.TORQUE] * 3)
    with pytest.raises(EncodeRangeError, match="J2_Torque = nan"):
        proto.encode_torque_fd(0, [1.0, math.nan], [TorqueMode.TORQUE] * 2)
    with pytest.raises(EncodeRangeError, match="must be numbers"):
        proto.codec(ID_TORQUE + 1).encode_seq(0, ("x", 1.0))


def test_dbc_version_is_the_protocol_version_and_heartbeats_carry_it(proto, tmp_path):
    assert proto.db.version == "hil-arm protocol 1"
    dec = proto.decode(ID_HEARTBEAT + 1, proto.encode_heartbeat(0, 0, DriveState.ENABLED, 0))
    assert dec.signals["ProtocolVersion"] == 1
    other = tmp_path / "v2.dbc"
    other.write_text(Path(DEFAULT_DBC).read_text().replace('VERSION "hil-arm protocol 1"',
                                                           'VERSION "hil-arm protocol 2"'))
    with pytest.raises(ProtocolError, match="version 2"):
        Protocol(2, other)


def test_cantools_dump_of_the_dbc_works():
    import subprocess
    import sys

    out = subprocess.run([sys.executable, "-m", "cantools", "dump", str(DEFAULT_DBC)],
                         capture_output=True, text=True, timeout=240)
    assert out.returncode == 0, out.stderr
    for name in ("STATE_FD", "TORQUE_FD", "FT_FD", "J7_STATE", "J7_HEARTBEAT"):
        assert f"Name:           {name}" in out.stdout


# --- the compiled hot paths against the loop-based reference ---------------------------------------
def test_the_frame_codecs_are_compiled():
    """drivers/_frames.c is built by the install (make): every message of the DBC decodes and
    encodes through it, and the torque frames of a cycle go as one compiled batch. (Without it
    the reference does the same, slower: this test says so rather than pass quietly.)"""
    from drivers.codec import FRAMES_COMPILED
    from drivers.cycle_frames import CycleCodec

    assert FRAMES_COMPILED, "drivers._frames is not built: run make install (or pip install -e .)"
    for codec in ALL7.codecs.values():
        assert codec.decode_values == codec.c_decoder.decode and codec.encode_seq == codec.c_encoder.encode
    cc = CycleCodec(ALL7, fd=False)
    assert type(cc._batch.__self__).__name__ == "Batch"


def test_the_compiled_codecs_refuse_what_they_cannot_take():
    """A layout past drivers/_frames.c's limits is refused when built (FrameCodec then keeps the
    reference), and an object made without its __init__ refuses to work; neither crashes."""
    from drivers import _frames
    from drivers.e2e import CRC8_TABLE, CRC16_TABLE

    tables = (CRC8_TABLE, CRC16_TABLE)
    ok = (0, 255, 0, 1.0, 0, True)
    for length, crc_bytes, signals, what in ((65, 1, (ok,), "1-64 bytes"), (8, 3, (ok,), "1-64 bytes"),
                                             (8, 1, ((60, 255, 0, 1.0, 0, True),), "inside the frame"),
                                             (8, 1, ((0, 254, 0, 1.0, 0, True),), "mask"),
                                             (8, 1, ((0, 255, 4, 1.0, 0, True),), "sign bit"),
                                             (8, 1, ((0, 255, 0, "x", 0, False),), "scale")):
        with pytest.raises(ValueError, match=what):
            _frames.Decoder(length, crc_bytes, 0, *tables, signals, lambda d: None)
    with pytest.raises(ValueError, match="scale other than 0"):
        _frames.Encoder(8, 1, 0, *tables, 8, (("S", 16, 255, 0.0, 0, False, -1.0, 1.0),), lambda c, v: None)
    with pytest.raises(ValueError, match="two payload signals"):
        _frames.Batch(((0x201, ALL7.codecs[0x080].c_encoder, True),))
    for make, use in ((_frames.Decoder, lambda o: o.decode(b"\x00")), (_frames.Encoder, lambda o: o.encode(0, ())),
                      (_frames.Batch, lambda o: o.encode([], 0, {})), (_frames.FrameMaker, lambda o: o.frames([]))):
        with pytest.raises(ValueError, match="not initialised"):
            use(make.__new__(make))


def _outcome(fn, *args):
    try:
        return ("ok", fn(*args))
    except Exception as exc:  # the same type and message, or the same value
        return (type(exc), str(exc))


@settings(max_examples=300, deadline=None)
@given(frame_id=st.sampled_from(sorted(ALL7.codecs)), data=st.data())
def test_compiled_decoder_is_the_reference_decoder(frame_id, data):
    """Random payloads (right length, a valid CRC half the time, or any length): the compiled
    ``decode_values`` gives the reference's values bit for bit, or raises its error."""
    codec = ALL7.codecs[frame_id]
    kind = data.draw(st.sampled_from(["valid", "random", "any_length"]))
    if kind == "any_length":
        payload = data.draw(st.binary(min_size=0, max_size=66))
    else:
        payload = bytearray(data.draw(st.binary(min_size=codec.length, max_size=codec.length)))
        if kind == "valid":
            c = codec.crc(payload)
            payload[0] = c & 0xFF
            if codec.crc_bytes == 2:
                payload[1] = c >> 8
        payload = bytes(payload)
    given = (payload, bytearray(payload), memoryview(payload), list(payload))  # (a list: the reference's way)
    for p in given:
        got, want = _outcome(codec.decode_values, p), _outcome(codec._decode_checked, p)
        assert got[0] == want[0]
        if got[0] == "ok":
            assert [repr(v) for v in got[1]] == [repr(v) for v in want[1]]  # bits, -0.0 included
        else:
            assert got[1] == want[1]


# Signals the project's DBC does not have: not byte-aligned (the decoders take those from the
# payload as one integer), signed within a byte, scaled by a negative factor (0 * -0.25 is -0.0).
_ODD_DBC = """VERSION ""
BS_:
BU_: A B
BO_ 100 ODD8: 8 A
 SG_ CRC : 0|8@1+ (1,0) [0|255] "" B
 SG_ Counter : 8|4@1+ (1,0) [0|15] "" B
 SG_ Nib : 12|3@1- (-0.25,0) [-1|1] "" B
 SG_ Twelve : 15|12@1- (0.5,-3) [-1030|1030] "" B
 SG_ Word : 32|16@1- (-0.25,0) [-8192|8192] "" B
 SG_ Rest : 48|13@1+ (1,0) [0|8191] "" B
BO_ 101 ODD16: 16 A
 SG_ CRC : 0|16@1+ (1,0) [0|65535] "" B
 SG_ Counter : 16|4@1+ (1,0) [0|15] "" B
 SG_ Wide : 20|40@1- (1e-9,0) [-600|600] "" B
 SG_ Byte : 64|8@1- (2,1) [-255|255] "" B
 SG_ Long : 72|32@1+ (1,0) [0|4294967295] "" B
"""


@settings(max_examples=200, deadline=None)
@given(which=st.sampled_from([100, 101]), data=st.data())
def test_compiled_decoder_of_unaligned_and_odd_signals_is_the_reference(which, data):
    """The compiled decoder on layouts the DBC does not have (bits across bytes, signed nibbles,
    negative scales) against the reference decoder and cantools, on frames with a valid CRC."""
    import cantools

    from drivers.codec import FrameCodec

    msg = cantools.database.load_string(_ODD_DBC, database_format="dbc").get_message_by_frame_id(which)
    codec = FrameCodec(msg)
    payload = bytearray(data.draw(st.binary(min_size=codec.length, max_size=codec.length)))
    c = codec.crc(payload)
    payload[0] = c & 0xFF
    if codec.crc_bytes == 2:
        payload[1] = c >> 8
    assert codec.c_decoder is not None  # (the compiled codec takes these layouts too)
    want = codec._decode_checked(bytes(payload))
    got = codec.decode_values(bytes(payload))
    assert [repr(v) for v in got] == [repr(v) for v in want]  # bits, -0.0 included
    ref = msg.decode(bytes(payload), decode_choices=False, scaling=True)
    assert [ref[n] for n in codec.names] == want


_ODD_VALUES = st.one_of(st.floats(allow_nan=True, allow_infinity=True), st.integers(-10**6, 10**6),
                        st.just("x"), st.none())


@settings(max_examples=300, deadline=None)
@given(frame_id=st.sampled_from(sorted(ALL7.codecs)), counter=st.integers(0, 40), data=st.data())
def test_compiled_encoder_is_the_reference_encoder(frame_id, counter, data):
    """In range, out of range, NaN, inf, not numbers, the wrong count: the compiled
    ``encode_seq`` gives the reference's bytes, or raises its error with its message."""
    codec = ALL7.codecs[frame_id]
    n = len(codec.payload_names)
    kind = data.draw(st.sampled_from(["in_range", "odd", "wrong_count"]))
    if kind == "in_range":
        values = list(data.draw(_ranges_strategy(codec)))
    elif kind == "odd":
        values = data.draw(st.lists(_ODD_VALUES, min_size=n, max_size=n))
    else:
        values = data.draw(st.lists(st.floats(-1, 1), min_size=0, max_size=n + 2).filter(lambda v: len(v) != n))
    for vs in (values, tuple(values)):
        assert _outcome(codec.encode_seq, counter, vs) == _outcome(codec._encode_checked, counter, vs)


@settings(max_examples=200, deadline=None)
@given(which=st.sampled_from([100, 101]), counter=st.integers(-3, 40), data=st.data())
def test_compiled_encoder_of_unaligned_and_odd_signals_is_the_reference(which, counter, data):
    """The compiled encoder on the odd layouts (unaligned, signed nibbles, negative and integer
    scales, a 40-bit signal, CRC-16) against the reference, and the reference against cantools
    where it encodes: in range, odd values (NaN, inf, ints far out, not numbers), numpy scalars
    (the compiled one hands those to the reference)."""
    import cantools

    from drivers.codec import FrameCodec

    codec = FrameCodec(cantools.database.load_string(_ODD_DBC, database_format="dbc").get_message_by_frame_id(which))
    assert codec.c_encoder is not None
    n = len(codec.payload_names)
    kind = data.draw(st.sampled_from(["in_range", "odd", "numpy"]))
    if kind == "odd":
        values = data.draw(st.lists(_ODD_VALUES, min_size=n, max_size=n))
    else:
        values = list(data.draw(_ranges_strategy(codec)))
        if kind == "numpy":
            values = [np.float64(v) if i % 2 else np.int64(round(v)) for i, v in enumerate(values)]
    msg = cantools.database.load_string(_ODD_DBC, database_format="dbc").get_message_by_frame_id(which)
    want = _outcome(codec._encode_checked, counter, values)
    assert _outcome(codec.encode_seq, counter, values) == want
    if want[0] == "ok":
        plain = [v.item() if isinstance(v, np.generic) else v for v in values]  # (cantools takes no numpy)
        try:
            ref = bytearray(msg.encode({**dict(zip(codec.payload_names, plain)), "CRC": 0, "Counter": counter % 16},
                                       scaling=True, padding=False, strict=False))
        except OverflowError:  # Nib's DBC range is wider than its 3 bits: cantools refuses, the codec wraps
            ref = None
        if ref is not None:
            crc = codec.crc(ref)
            ref[0] = crc & 0xFF
            if codec.crc_bytes == 2:
                ref[1] = crc >> 8
            assert want[1] == bytes(ref)


def test_e2e_checker_gives_classify_s_verdict_and_moves_its_reference_only_on_ok():
    """E2EChecker.check (classify's step rule written inline) against classify itself, for every
    reference counter (or none), counter (also past 15) and max_delta."""
    from drivers.e2e import classify

    fid = ID_FT_FORCE
    for max_delta in range(1, 16):
        for last in (None, *range(16)):
            for counter in range(20):
                e = E2EChecker(max_delta=max_delta)
                if last is not None:
                    e._last[fid] = last
                want = classify(last, counter, None, max_delta)
                assert e.check(fid, counter) is want, (last, counter, max_delta)
                assert e._last.get(fid) == (counter if want is E2EStatus.OK else last)
                assert e.counts == {(fid, want): 1}
