"""MIT-mode codec: the Katz conversions, clamping, no overflow between fields, replies per variant.

The reference here is an independent transcription of ``bgkatz/motorcontrol``
``Core/Src/math_ops.c`` (PROTOCOLS.md §1.1), expression for expression, in numpy float32 (C
``float``), against drivers/mit.py's struct-rounded implementation and its look-up tables.
"""
import math

import numpy as np
import pytest
from hypothesis import given, settings, strategies as st

from drivers import mit
from drivers.drive_protocol import DriveFault, DriveState, FrameVerdict, SequenceRunner, Until, split_at_enable
from drivers.joints import joint_from_dict
from drivers.motor_models import MitRanges, motor_model
from hil.errors import EncodeRangeError, FrameLengthError

F = np.float32


def c_float_to_uint(x, x_min, x_max, bits):
    # float span = x_max - x_min; float offset = x_min;
    # return (int) ((x-offset)*((float)((1<<bits)-1))/span);
    x, x_min, x_max = F(x), F(x_min), F(x_max)
    span = F(x_max - x_min)
    offset = x_min
    with np.errstate(all="ignore"):
        return int(((x - offset) * F((1 << bits) - 1)) / span)


def c_uint_to_float(x_int, x_min, x_max, bits):
    # return ((float)x_int)*span/((float)((1<<bits)-1)) + offset;
    x_min, x_max = F(x_min), F(x_max)
    span = F(x_max - x_min)
    offset = x_min
    return float(F(x_int) * span / F((1 << bits) - 1) + offset)


RANGES = [(-12.5, 12.5, 16), (-65.0, 65.0, 12), (0.0, 500.0, 12), (0.0, 5.0, 12), (-18.0, 18.0, 12),
          (-54.0, 54.0, 12), (-25.64, 25.64, 12)]


@settings(max_examples=400, deadline=None)
@given(st.sampled_from(RANGES), st.floats(-1.0, 1.0, allow_nan=False))
def test_float_to_uint_is_the_firmwares(r, frac):
    lo, hi, bits = r
    x = lo + (hi - lo) * (frac + 1) / 2  # within the range, as the host sends after clamping
    assert mit.float_to_uint(x, lo, hi, bits) == c_float_to_uint(x, lo, hi, bits)


@settings(max_examples=400, deadline=None)
@given(st.sampled_from(RANGES), st.data())
def test_uint_to_float_and_the_tables_are_the_firmwares(r, data):
    lo, hi, bits = r
    k = data.draw(st.integers(0, (1 << bits) - 1))
    want = c_uint_to_float(k, lo, hi, bits)
    assert mit.uint_to_float(k, lo, hi, bits) == want
    assert mit.decode_table(lo, hi, bits)[k] == want


def test_golden_values_of_protocols_md():
    # ±18 N m over 12 bits: zero is not representable; raw 2047 decodes to about -4.4 mN m
    assert mit.float_to_uint(0.0, -18, 18, 12) == 2047
    assert mit.uint_to_float(2047, -18, 18, 12) == pytest.approx(-4.4e-3, abs=1e-4)
    assert mit.uint_to_float(4095, -18, 18, 12) == 18.0 and mit.uint_to_float(0, -18, 18, 12) == -18.0
    # the special frames
    assert mit.ENABLE.hex() == "fffffffffffffffc" and mit.DISABLE.hex() == "fffffffffffffffd"
    assert mit.SET_ZERO.hex() == "fffffffffffffffe" and mit.CLEAR_ERROR.hex() == "fffffffffffffffb"
    # a pure-torque command: p = v = 0 mid-range, kp = kd = 0, t_ff in the last 12 bits
    r = MitRanges(12.5, 65.0, 18.0)
    assert mit.pack_command(r, 0, 0, 0, 0, 0).hex() == "7fff7ff0000007ff"
    assert mit.pack_command(r, 0, 0, 0, 0, 18).hex() == "7fff7ff000000fff"


@settings(max_examples=300, deadline=None)
@given(*(st.floats(-1e6, 1e6, allow_nan=False) for _ in range(5)))
def test_clamped_fields_never_overflow_into_their_neighbours(p, v, kp, kd, t):
    r = MitRanges(12.5, 30.0, 10.0)
    data = mit.pack_command(r, p, v, kp, kd, t)
    fields = mit.unpack_fields(data)
    clamp = lambda x, lo, hi: min(max(x, lo), hi)  # noqa: E731
    want = (mit.float_to_uint(clamp(p, -12.5, 12.5), -12.5, 12.5, 16), mit.float_to_uint(clamp(v, -30, 30), -30, 30, 12),
            mit.float_to_uint(clamp(kp, 0, 500), 0, 500, 12), mit.float_to_uint(clamp(kd, 0, 5), 0, 5, 12),
            mit.float_to_uint(clamp(t, -10, 10), -10, 10, 12))
    assert fields == want
    # each field is itself: changing one value changes only its own bits
    other = mit.pack_command(r, p, v, kp, kd, -t if t else 5.0)
    assert mit.unpack_fields(other)[:4] == fields[:4]


@settings(max_examples=300, deadline=None)
@given(st.floats(-10.0, 10.0, allow_nan=False))
def test_torque_round_trips_within_one_quantum(t):
    r = MitRanges(12.5, 30.0, 10.0)
    back = mit.unpack_command(r, mit.pack_command(r, 0, 0, 0, 0, t))[4]
    assert abs(back - t) <= 20.0 / 4095 * 1.0001


@settings(max_examples=300, deadline=None)
@given(st.floats(-100.0, 100.0, allow_nan=False), st.sampled_from([1, -1]))
def test_the_protocols_torque_frame_is_pack_command(t, direction):
    j = joint_from_dict({"name": "J1", "channel": "c", "protocol": "mit", "variant": "ak", "command_id": 3,
                         "model": "AK70-10", "direction": direction})
    p = mit.MitProtocol([j])
    assert p.torque_frame(0, t) == (3, mit.pack_command(j.ranges, 0, 0, 0, 0, direction * t))


def test_nan_is_refused_not_clamped():
    with pytest.raises(EncodeRangeError, match="not a number"):
        mit.pack_command(MitRanges(12.5, 30, 10), 0, 0, 0, 0, math.nan)


@pytest.mark.parametrize("variant, length", [("katz", 6), ("ak", 6), ("ak", 8), ("damiao", 8)])
def test_replies_round_trip_per_variant(variant, length):
    r = MitRanges(12.5, 30.0, 10.0)
    data = mit.pack_reply(variant, r, 5, 1.25, -3.0, 2.5, temperature_motor=41, temperature_driver=37,
                          error=0x1 if variant == "damiao" else 2, length=length)
    assert len(data) == length
    rep = mit.unpack_reply(variant, r, data)
    assert rep.motor_id == 5 and abs(rep.p - 1.25) <= 25 / 65535 and abs(rep.v + 3.0) <= 60 / 4095
    assert abs(rep.t - 2.5) <= 20 / 4095
    if variant == "damiao":
        assert data[0] == 0x15 and (rep.error, rep.temperature_motor, rep.temperature_driver) == (1, 41.0, 37.0)
    elif length == 8:
        assert (rep.error, rep.temperature_motor) == (2, 41.0) and math.isnan(rep.temperature_driver)
    else:
        assert rep.error == 0 and math.isnan(rep.temperature_motor)
    with pytest.raises(FrameLengthError, match="MIT reply has"):
        mit.unpack_reply(variant, r, data[:5])


def test_damiao_register_frames():
    fid, data = mit.register_read(0x102, mit.RID_TMAX)
    assert fid == 0x7FF and data.hex() == "0201331700000000"
    ans = mit.register_reply(0x102, mit.RID_TMAX, 54.0)
    assert mit.parse_register_reply(ans, 0x102) == (mit.RID_TMAX, 54.0)
    assert mit.parse_register_reply(mit.register_reply(0x102, mit.RID_CTRL_MODE, 1), 0x102) == (10, 1)
    assert mit.parse_register_reply(ans, 0x103) is None


def joints(variant, n=2):
    out = []
    for k in range(n):
        d = {"name": f"J{k + 1}", "channel": "can0", "protocol": "mit", "variant": variant,
             "command_id": k + 1, "model": "DM4310" if variant == "damiao" else "AK80-9"}
        if variant == "damiao":
            d["reply_id"] = 0x11 + k
        out.append(joint_from_dict(d))
    return out


def test_command_reply_judges_presence_per_command():
    p = mit.MitProtocol(joints("ak"))
    r = p.ranges[0]
    p.begin_cycle(0.0)
    frames = p.command_frames([1.0, -2.0], True)
    assert [f for f, _ in frames] == [1, 2] and not p.complete
    assert mit.unpack_command(r, frames[1][1])[4] == pytest.approx(-2.0, abs=36 / 4095)
    # a reply to J1 only, on master id 0 told by byte 0
    assert p.feed(0, mit.pack_reply("ak", r, 1, 0.5, 0.1, 1.0, 30, error=0), 0.0005) is FrameVerdict.OK
    assert p.feed(0, mit.pack_reply("ak", r, 1, 0.5, 0.1, 1.0, 30), 0.0006) is FrameVerdict.UNSOLICITED
    assert p.feed(0, mit.pack_reply("ak", r, 9, 0.5, 0.1, 1.0), 0.0006) is FrameVerdict.BAD_VALUE
    assert p.feed(0x55, b"\x00" * 8, 0.0006) is None
    out = p.finish(0.001)
    assert out.joint_fresh == (True, False) and out.joint_status[1] is FrameVerdict.MISSING and out.missing == 1
    assert out.rejected == 2 and out.foreign == 1 and out.q[0] == pytest.approx(0.5, abs=1e-3)
    assert out.temperature_motor[0] == 30.0


def test_ak_error_code_faults_the_joint_and_damiao_states_come_from_the_nibble():
    p = mit.MitProtocol(joints("ak", 1))
    p.begin_cycle(0)
    p.command_frames([0.0], True)
    p.feed(0, mit.pack_reply("ak", p.ranges[0], 1, 0, 0, 0, 80, error=1), 0.0)
    out = p.finish(0.0)
    assert out.drive_state == (DriveState.FAULT,) and out.fault == (DriveFault.OVER_TEMPERATURE,) and out.vendor_fault == (1,)
    d = mit.MitProtocol(joints("damiao", 1))
    for err, state, fault in ((0x0, DriveState.DISABLED, DriveFault.NONE), (0x1, DriveState.ENABLED, DriveFault.NONE),
                              (0xD, DriveState.FAULT, DriveFault.COMM_LOSS), (0xB, DriveState.FAULT, DriveFault.OVER_TEMPERATURE)):
        d.begin_cycle(0)
        d.command_frames([0.0], True)
        d.feed(0x11, mit.pack_reply("damiao", d.ranges[0], 1, 0, 0, 0, error=err), 0.0)
        out = d.finish(0.0)
        assert (out.drive_state[0], out.fault[0]) == (state, fault)
    d.command_frames([0.0], True)
    # the motor id in the low nibble must be the joint's
    assert d.feed(0x11, mit.pack_reply("damiao", d.ranges[0], 2, 0, 0, 0, error=1), 0.0) is FrameVerdict.BAD_VALUE


def test_bringup_steps_and_the_runner():
    p = mit.MitProtocol(joints("damiao"))
    steps = p.bringup()
    assert [s.until for s in steps] == [Until.RANGES_READ, Until.ANSWERED, Until.ENABLED]
    before, enable = split_at_enable(steps)
    assert [s.until for s in before] == [Until.RANGES_READ, Until.ANSWERED] and enable == steps[2:]
    run = SequenceRunner(steps, p.waiting_for)
    sent = run.due(0.0)
    assert {fid for fid, _ in sent} == {0x7FF} and len(sent) == 8
    run.poll(0.6)
    assert run.done and run.failed.startswith("read the DaMiao ranges") and "J1, J2 not ranges_read" in run.failed


def test_bus_slots_per_joint():
    slots = mit.MitProtocol(joints("damiao", 3)).cycle_slots(1000)
    assert [(s.length, s.per_cycle) for s in slots] == [(8, 1.0)] * 6
    assert [s.length for s in mit.MitProtocol(joints("ak", 1)).cycle_slots(1000)] == [8, 8]
    assert motor_model("dm4340").ranges.t_max == 28.0


@pytest.mark.parametrize("t_max", [1.0, 10.0, 18.0, 28.0, 54.0, 65.0, 144.0, 200.0])
def test_torque_steps_give_the_firmware_conversion_at_every_step_and_between(t_max):
    """The encoder's staircase (mit.torque_steps, a bisect) is the firmware's float_to_uint of the
    clamped torque: at each step's float32 and at the float32 just below it, and at random torques."""
    from bisect import bisect_right

    steps = mit.torque_steps(t_max)
    assert len(steps) == 4095 and steps == sorted(steps)
    below = np.nextafter(np.array(steps, dtype=np.float32), np.float32(-np.inf)).astype(float).tolist()
    rng = np.random.default_rng(int(t_max * 10))
    xs = steps + below + rng.uniform(-t_max, t_max, 5000).tolist() + [-t_max, t_max, 0.0]
    for x in xs:
        assert bisect_right(steps, mit.f32(x)) == mit.clamped_uint(x, -t_max, t_max, 12), x


def test_a_motor_at_rest_reports_zero_velocity_not_minus_half_a_step():
    """The firmware truncates: zero velocity is sent as the raw value whose uint_to_float is
    -12 mrad/s (at ±50 rad/s, 12 bits). Replies are decoded at the middle of the step, so a
    motor at rest reads 0 (to float32 rounding) and a value's error is at most half a step."""
    r = MitRanges(12.5, 50.0, 18.0)
    data = mit.pack_reply("ak", r, 1, 0.0, 0.0, 0.0)
    raw_v = (data[3] << 4) | (data[4] >> 4)
    assert mit.uint_to_float(raw_v, -50.0, 50.0, 12) == pytest.approx(-50.0 / 4095, rel=1e-4)
    rep = mit.unpack_reply("ak", r, data)
    assert abs(rep.v) < 1e-5 and abs(rep.p) < 1e-5 and abs(rep.t) < 1e-5
    rng = np.random.default_rng(7)
    for v in rng.uniform(-49.9, 49.9, 2000):
        got = mit.unpack_reply("ak", r, mit.pack_reply("ak", r, 1, 0.0, float(v), 0.0)).v
        assert abs(got - v) <= 0.5 * 100.0 / 4095 + 1e-5
