"""The Robotous RFT codec, its simulated sensor, and the wrench in the task frame.

Golden frames are built by hand from the layout of Robotous' ``RFT_IF_PACKET_Rev1.2``
(PROTOCOLS.md §5.1: byte 0 the answered command, six int16 big-endian, force / 50 N,
torque / 2000 N m, byte 13 the overload bits) and decoded with its conversion
(``convertPacket_To_Force``: ``(short)(hi << 8 | lo) / divider``), written out below; the
gravity removal and the frame change are checked against closed forms.
"""
import math

import numpy as np
import pytest
from hypothesis import given, settings, strategies as st

from drivers import rft
from drivers.bus_load import slots_load
from drivers.drive_protocol import FrameVerdict, SequenceRunner
from drivers.ft_device import FtDevice, FtStatus, mounting, task_wrench, tool_gravity, tool_load
from hil.errors import ConfigError
from sim_target.rft_sensor import RftTwin


def robotous_convert(data16: bytes, divider_f=50.0, divider_t=2000.0):
    """convertPacket_To_Force of the Robotous sample, on data[1..12]."""
    out = []
    for i in range(6):
        hi, lo = data16[1 + 2 * i], data16[2 + 2 * i]
        v = (hi << 8) | lo
        v = v - 0x10000 if v & 0x8000 else v
        out.append(v / (divider_f if i < 3 else divider_t))
    return out


def test_golden_frames_by_hand():
    # Fx = 1 N (50 = 00 32), Fy = -2 N (-100 = FF 9C), Fz = 10 N (500 = 01 F4), Tx = 0.5 N m
    # (1000 = 03 E8), Ty = -0.25 N m (-500 = FE 0C), Tz = 0; Fz and Tx overloaded (0x08 | 0x04)
    f1 = bytes.fromhex("0b0032ff9c01f403")
    f2 = bytes.fromhex("e8fe0c00000c0000")
    w, over, raw = rft.decode_ft(f1, f2)
    assert w.tolist() == robotous_convert(f1 + f2) == [1.0, -2.0, 10.0, 0.5, -0.25, 0.0]
    assert over == 0x0C and raw == (50, -100, 500, 1000, -500, 0)
    assert rft.encode_ft(raw, 0x0C) == (f1, f2)


def test_commands():
    assert rft.command(rft.Command.FT_CONT) == bytes.fromhex("0b00000000000000")
    assert rft.command(rft.Command.FT_CONT_STOP) == bytes.fromhex("0c00000000000000")
    assert rft.set_bias(True) == bytes.fromhex("1101000000000000")
    assert rft.set_output_rate(1000) == bytes.fromhex("0f08000000000000")
    assert rft.set_filter(10) == bytes.fromhex("0801050000000000") and rft.set_filter(None)[:3] == b"\x08\x00\x00"
    with pytest.raises(ConfigError, match=r"output rate 300 Hz: allowed are \[10, 20, 50, 100, 200, 500, 1000\]"):
        rft.set_output_rate(300)
    with pytest.raises(ConfigError, match=r"filter cutoff 7 Hz: allowed are \[1, 2, 3, 5, 10"):
        rft.set_filter(7)
    with pytest.raises(ConfigError, match="three different 11-bit ids"):
        rft.RftSensor(tx_id1=0x64)


def sample(s, raw, t, overload=0):
    f1, f2 = rft.encode_ft(raw, overload)
    assert s.feed(0x01, f1, t) is FrameVerdict.OK
    return s.feed(0x02, f2, t)


def test_statuses_and_verdicts():
    s = rft.RftSensor(output_rate_hz=1000)
    assert isinstance(s, FtDevice)
    r = s.finish(0.0)
    assert r.status is FtStatus.STALE and not r.fresh and r.age_s == math.inf
    assert sample(s, (50, 0, 0, 0, 0, 0), 0.001) is FrameVerdict.OK
    r = s.finish(0.0015)
    assert r.fresh and r.status is FtStatus.OK and r.wrench[0] == 1.0
    sample(s, (50, 0, 32767, 0, 0, 0), 0.002)
    assert s.finish(0.002).status is FtStatus.SATURATED
    sample(s, (50, 0, 100, 0, 0, 0), 0.003, overload=0x08)
    r = s.finish(0.003)
    assert r.status is FtStatus.OVERLOAD and r.overload == 0x08
    assert s.finish(0.0055).status is FtStatus.STALE  # two periods at 1 kHz
    assert s.feed(0x02, bytes(8), 0.006) is FrameVerdict.WRONG_SEQUENCE
    assert s.feed(0x01, bytes(7), 0.006) is FrameVerdict.BAD_LENGTH
    s.feed(0x01, bytes.fromhex("7700000000000000"), 0.006)
    assert s.feed(0x02, bytes(8), 0.006) is FrameVerdict.BAD_VALUE
    assert s.feed(0x123, b"", 0.006) is None
    r = s.finish(0.006)
    assert (r.rejected, r.foreign) == (3, 1)


@given(frames=st.lists(st.tuples(st.sampled_from([0x01, 0x02, 0x64, 0x7FF]), st.binary(max_size=9)), max_size=40))
@settings(max_examples=150, deadline=None)
def test_feed_never_raises(frames):
    s = rft.RftSensor()
    for k, (fid, data) in enumerate(frames):
        v = s.feed(fid, data, k * 1e-3)
        assert (v is None) == (fid not in (0x01, 0x02))
        assert np.all(np.isfinite(s.finish(k * 1e-3).wrench))


def test_bus_load_is_27_percent_at_1khz():
    s = rft.RftSensor(output_rate_hz=1000)
    assert slots_load(s.cycle_slots(1000.0), 0, 1000.0, 1_000_000, "rft").load_percent == pytest.approx(27.0)
    assert slots_load(s.cycle_slots(2000.0), 0, 2000.0, 1_000_000, "rft").load_percent == pytest.approx(27.0)


# --- the twin -----------------------------------------------------------------------------------
class Clock:
    def __init__(self):
        self.t = 0.0

    def __call__(self):
        return self.t


def bring_up(s, twin, clock):
    run = SequenceRunner(s.bringup(), s.waiting_for)
    while not run.done and clock.t < 1.0:
        for fid, data in run.due(clock.t):
            for rid, rdata, t in twin.handle(fid, data):
                s.feed(rid, rdata, t)
        run.poll(clock.t)
        clock.t += 0.0005
        for rid, rdata, t in twin.tick():
            s.feed(rid, rdata, t)
    return run


def test_the_twin_streams_tared_samples_at_the_set_rate():
    clock = Clock()
    load = np.array([1.0, 2.0, -3.0, 0.1, 0.2, -0.3])
    twin = RftTwin(lambda t: load + (t > 0.1) * np.array([5.0, 0, 0, 0, 0, 0.05]), clock)
    s = rft.RftSensor(output_rate_hz=1000, filter_cutoff_hz=None, tare=True)
    run = bring_up(s, twin, clock)
    assert run.failed is None and twin.rate_hz == 1000.0 and twin.streaming
    assert np.allclose(twin.bias, load)
    clock.t = 0.2
    n = 0
    for rid, rdata, t in twin.tick():
        n += s.feed(rid, rdata, t) is FrameVerdict.OK
    r = s.finish(clock.t)
    assert n > 190 and r.fresh and r.status is FtStatus.OK
    assert r.wrench == pytest.approx([5.0, 0, 0, 0, 0, 0.05], abs=1e-3)  # the load minus the tare


def test_the_twin_sets_overload_bits_and_refuses_settings_while_streaming():
    clock = Clock()
    twin = RftTwin(lambda t: np.array([0.0, 0.0, 250.0, 0.0, 5.0, 0.0]), clock)
    s = rft.RftSensor(output_rate_hz=500, tare=False)
    assert bring_up(s, twin, clock).failed is None
    r = s.finish(clock.t)
    assert r.status is FtStatus.OVERLOAD and r.overload == 0x08 | 0x02
    assert r.wrench[2] == pytest.approx(250.0) and r.wrench[4] == pytest.approx(5.0)
    # streaming: a setting is refused (error 1), the stop is not answered, then it is accepted
    for rid, rdata, t in twin.handle(0x64, rft.set_output_rate(100)):
        s.feed(rid, rdata, t)
    assert s.set_error() == "RFT SET_OUTPUT_RATE: result 0, error 1 (unsupported)"
    assert twin.handle(0x64, rft.command(rft.Command.FT_CONT_STOP)) == [] and not twin.streaming
    assert bring_up(s, twin, clock).failed is None and s.set_error() is None


# --- task frame ---------------------------------------------------------------------------------
def test_gravity_and_frames_against_a_closed_form():
    # flange pointing down (R_bf = diag(1, -1, -1)), sensor as the flange; a 0.5 kg tool with its
    # centre of mass 0.04 m along the sensor's x: the sensor reads its weight along +z (sensor z
    # is base -z) and a moment c x f = (0, -0.04 m g, 0)
    r_bf = np.diag([1.0, -1.0, -1.0])
    m, tool = mounting(), tool_load(0.5, (0.04, 0.0, 0.0))
    mg = 0.5 * 9.81
    assert tool_gravity(r_bf, m, tool) == pytest.approx([0, 0, mg, 0, -0.04 * mg, 0])
    # the tool alone: nothing left
    assert task_wrench(tool_gravity(r_bf, m, tool), r_bf, m, tool) == pytest.approx(np.zeros(6), abs=1e-12)
    # a contact of 10 N along sensor z, sensor 0.1 m below the flange origin along flange z
    m = mounting(offset_m=(0.0, 0.0, 0.1))
    reading = tool_gravity(r_bf, m, tool) + np.array([0, 0, 10.0, 0, 0, 0])
    w = task_wrench(reading, r_bf, m, tool)
    assert w == pytest.approx([0, 0, -10.0, 0, 0, 0], abs=1e-12)  # base -z; on the lever's line
    # the same contact taken about a point 0.05 m along flange x: lever (-0.05, 0, 0.1) in the
    # flange frame -> (-0.05, 0, -0.1) in the base frame; M = lever x F = (0, -0.5, 0)
    w = task_wrench(reading, r_bf, m, tool, about_m=(0.05, 0.0, 0.0))
    assert w == pytest.approx([0, 0, -10.0, 0, -0.5, 0], abs=1e-12)
    with pytest.raises(ConfigError, match="is not a rotation"):
        mounting(rotation=np.diag([1.0, 1.0, -1.0]))


def rotation(v):
    """Rodrigues: the rotation of angle |v| about v."""
    a = np.linalg.norm(v)
    if a < 1e-12:
        return np.eye(3)
    k = np.asarray(v) / a
    kx = np.array([[0, -k[2], k[1]], [k[2], 0, -k[0]], [-k[1], k[0], 0]])
    return np.eye(3) + math.sin(a) * kx + (1 - math.cos(a)) * kx @ kx


vec = st.lists(st.floats(-3, 3), min_size=3, max_size=3)


@given(rb=vec, rm=vec, offset=vec, com=vec, force=vec, torque=vec, mass=st.floats(0, 5))
@settings(max_examples=100, deadline=None)
def test_task_wrench_inverts_the_sensors_view(rb, rm, offset, com, force, torque, mass):
    # a contact wrench in the base frame (about the flange origin) and a tool, seen by the sensor
    r_bf, r_fs = rotation(rb), rotation(rm)
    m, tool = mounting(r_fs, np.array(offset) / 10), tool_load(mass, np.array(com) / 10)
    r_bs = r_bf @ r_fs
    f_b, m_b = np.array(force) * 10, np.array(torque)
    o_b = r_bf @ m.offset_m
    reading = np.concatenate((r_bs.T @ f_b, r_bs.T @ (m_b - np.cross(o_b, f_b))))
    reading += tool_gravity(r_bf, m, tool)
    assert task_wrench(reading, r_bf, m, tool) == pytest.approx(np.concatenate((f_b, m_b)), abs=1e-9)
