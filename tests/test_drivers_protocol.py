"""The DBC codecs: golden bytes, round trips, E2E rejection, and nothing but typed errors."""
import math

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from drivers.e2e import E2EChecker, E2EStatus, crc8_sae_j1850, frame_crc
from drivers.protocol import (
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
    with pytest.raises(ValueError, match="max_delta"):
        E2EChecker(max_delta=0)
