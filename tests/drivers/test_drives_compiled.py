"""drivers/_drives.c against its Python references, byte for byte and float for float (bit patterns):
MitProtocol's commands (MitEncoder vs _command_frames_reference) and reply feeds (MitFeed vs
_fast_feed_reference), OdriveProtocol's commands (OdriveEncoder vs _command_frames_reference) and
estimate feeds (OdriveFeed vs _estimates_feed_reference), and DriveLoop._take's batch (take vs
_take_reference), on random and edge inputs: NaN, +-inf, out of range, every step of the torque
staircase and every raw value of the decode tables."""
import math
import random
import struct

import numpy as np
import pytest

from drivers import _drives, mit, odrive as od
from drivers.drive_protocol import FrameVerdict
from drivers.joints import joint_from_dict
from hil.drive_loop import DriveLoop
from hil.errors import EncodeRangeError

INF, NAN = math.inf, math.nan


def test_the_extension_is_built_and_used():
    assert mit._drives is _drives and od._drives is _drives
    p = mit.MitProtocol(mit_joints("damiao"))
    assert isinstance(p._encoder, _drives.MitEncoder)
    assert all(type(f) is _drives.MitFeed for f in p.feeds().values())
    o = od.OdriveProtocol(odrive_axes())
    assert isinstance(o._encoder, _drives.OdriveEncoder)
    assert sum(type(f) is _drives.OdriveFeed for f in o.feeds().values()) == o.n_joints


def bits(a) -> bytes:
    """The bit patterns of a sequence of floats (NaN's too): equal only when every float is."""
    return np.asarray(a, dtype=np.float64).tobytes()


def mit_joints(variant, n=3, model=None, **kw):
    out = []
    for k in range(n):
        d = {"name": f"J{k + 1}", "channel": "can0", "protocol": "mit", "variant": variant, "command_id": k + 1,
             "model": model or ("DM4310" if variant == "damiao" else "AK80-9"),
             "direction": (1, -1)[k % 2], "gear_ratio": (1.0, 6.0, 9.5)[k % 3],
             "reports": "motor" if k % 3 else "output", "zero_offset_rad": (0.0, 0.3, -1.7)[k % 3], **kw}
        if variant == "damiao":
            d["reply_id"] = 0x11 + k
        out.append(joint_from_dict(d))
    return out


MIT_SETS = [("damiao", "DM4310"), ("damiao", "DM8009"), ("ak", "AK80-9"), ("ak", "AK70-10"), ("katz", None)]


# --- MIT commands ---------------------------------------------------------------------------------
def edge_torques(p: mit.MitProtocol) -> list[float]:
    """Every step of each joint's torque staircase (at the joint), its float32 neighbours, the range's
    ends and past them, zeros and tiny values."""
    out = [0.0, -0.0, 5e-324, -5e-324, 1e-30, -1e-30, 1e300, -1e300, 3.4e38, -3.4e38]
    for (t_max, steps), (sign, g) in zip(p._t_enc, p._to_device):
        for s in [-t_max, t_max, *steps]:
            s32 = np.float32(s)
            for x in (np.nextafter(s32, np.float32(-INF)), s32, np.nextafter(s32, np.float32(INF))):
                dev = float(x)
                out += [dev * g / sign, dev * g * sign, math.nextafter(dev, INF) * g * sign,
                        math.nextafter(dev, -INF) * g * sign]
        out += [t_max * g * 1.5, -t_max * g * 1.5, t_max * g * (1 + 1e-16), -t_max * g * (1 + 1e-16)]
    return out


@pytest.mark.parametrize("variant,model", MIT_SETS)
def test_mit_commands_are_the_references_on_every_step_and_edge(variant, model):
    p = mit.MitProtocol(mit_joints(variant, model=model))
    n = p.n_joints
    xs = edge_torques(p)
    rng = random.Random(7)
    xs += [rng.uniform(-200.0, 200.0) for _ in range(3000)] + [rng.gauss(0.0, 3.0) for _ in range(3000)]
    rng.shuffle(xs)
    for k in range(0, len(xs) - n, n):
        tau = xs[k:k + n]
        for on in (True, False):
            got = p._encoder.frames(tau, on)
            assert got == p._command_frames_reference(tau, on), (tau, on)
            assert all(type(f) is int and type(d) is bytes and len(d) == 8 for f, d in got)


@pytest.mark.parametrize("bad", [NAN, INF, -INF, -NAN])
def test_mit_non_finite_torques_go_to_the_reference_which_raises(bad):
    p = mit.MitProtocol(mit_joints("damiao"))
    for on in (True, False):
        assert p._encoder.frames([0.0, bad, 1.0], on) is None
        with pytest.raises(EncodeRangeError, match="not finite"):
            p.command_frames([0.0, bad, 1.0], True)
    # torque off: the reference encodes zeros whatever was asked (no error), as before
    assert p.command_frames([0.0, bad, 1.0], False) == p._command_frames_reference([0.0, 0.0, 0.0], True)


def test_mit_torques_the_encoder_does_not_take_are_the_references():
    p = mit.MitProtocol(mit_joints("ak"))
    for tau in ([0, 1, -2], [np.float32(0.5), 1.0, 2.0], [True, 0.0, 3], [2**60, -(2**70), 7]):
        assert p._encoder.frames(tau, True) is None
        assert p.command_frames(tau, True) == p._command_frames_reference(list(tau), True)
    assert p.command_frames(np.array([0.25, -1e9, 1e9]), True) == p._command_frames_reference([0.25, -1e9, 1e9],
                                                                                             True)


def test_mit_encoder_refuses_bad_input_clearly():
    p = mit.MitProtocol(mit_joints("damiao"))
    with pytest.raises(ValueError, match="2 torques for 3 joints"):
        p._encoder.frames([0.0, 0.0], True)
    with pytest.raises(TypeError):
        p._encoder.frames((0.0, 0.0, 0.0), True)
    with pytest.raises(ValueError, match="ascending"):
        _drives.MitEncoder(((1, bytes(6), 0, 1.0, 1.0, 1.0, [0.5, 0.25]),))
    with pytest.raises(ValueError, match="6 bytes"):
        _drives.MitEncoder(((1, bytes(5), 0, 1.0, 1.0, 1.0, [0.5]),))


def test_mit_encoder_follows_adopted_ranges():
    p = mit.MitProtocol(mit_joints("damiao", 2))
    for i in range(2):
        p.registers[i] = {mit.RID_CTRL_MODE: 1, mit.RID_PMAX: 3.0, mit.RID_VMAX: 20.0, mit.RID_TMAX: 7.0}
    assert p.adopt_registers()
    for t in (-100.0, -6.9, 0.1, 3.3, 6.99, 100.0):
        assert p._encoder.frames([t, -t], True) == p._command_frames_reference([t, -t], True)


# --- MIT replies ----------------------------------------------------------------------------------
def mit_state(p: mit.MitProtocol) -> tuple:
    return (bits(p.q), bits(p.dq), bits(p.tau), bits(p.t_motor), bits(p.t_driver), list(p._awaiting),
            list(p._fresh), list(p._status), bits(p.last_rx_s), list(p._last_error), list(p._pending_special),
            list(p.state), list(p._steady), list(p.fault), list(p.vendor_fault), p._rejected, p._foreign,
            [dict(r) for r in p.registers])


def mit_pair(variant, model=None):
    """Two protocols alike: one fed by the compiled feeds, one by the Python references."""
    c, r = mit.MitProtocol(mit_joints(variant, model=model)), mit.MitProtocol(mit_joints(variant, model=model))
    ref = {}
    for fid, route in r._route.items():
        if isinstance(route, dict):
            ref[fid] = r._shared_feed(fid, {m: r._fast_feed_reference(i) for m, i in route.items()})
        else:
            ref[fid] = r._fast_feed_reference(route, fid)
    return c, c.feeds(), r, ref


def reply_of(p: mit.MitProtocol, i: int, pr: int, vr: int, tr: int, error: int = 0, length: int | None = None,
             t1: int = 40, t2: int = 50) -> tuple[int, bytes]:
    j = p.joints[i]
    b0 = ((error & 0xF) << 4) | (j.command_id & 0xF) if j.variant == "damiao" else j.command_id & 0xFF
    body = bytes((b0, pr >> 8, pr & 0xFF, vr >> 4, ((vr & 0xF) << 4) | (tr >> 8), tr & 0xFF))
    n = length or (6 if j.variant == "katz" else 8)
    tail = bytes((t1, t2)) if j.variant == "damiao" else bytes((t1, error & 0xFF))
    return j.reply_id, (body + tail)[:n] if n <= 8 else body + tail + bytes(n - 8)


@pytest.mark.parametrize("variant,model", MIT_SETS)
def test_mit_feeds_are_the_references_on_every_raw_value(variant, model):
    c, cf, r, rf = mit_pair(variant, model)
    n = c.n_joints
    for k in range(1 << 16):
        if k % n == 0:
            for p in (c, r):
                p.command_frames([0.0] * n, True)
        i = k % n
        fid, data = reply_of(c, i, k, k & 0xFFF, (k * 7 + 3) & 0xFFF, t1=k & 0xFF, t2=(k >> 8) & 0xFF)
        t = 1000.0 + k * 1e-3
        assert cf[fid](data, t) is rf[fid](data, t) is FrameVerdict.OK
        if k % 997 == 0 or k < 64:
            assert mit_state(c) == mit_state(r), k
    assert mit_state(c) == mit_state(r)


@pytest.mark.parametrize("variant,model", MIT_SETS)
def test_mit_feeds_are_the_references_on_unusual_frames(variant, model):
    """Random cycles of commands, specials, finishes and replies good and bad (wrong length, motor
    id, error codes, unawaited, during a register read, bytearray and memoryview data)."""
    c, cf, r, rf = mit_pair(variant, model)
    n = c.n_joints
    rng = random.Random(11)
    for step in range(6000):
        what = rng.random()
        if what < 0.12:
            tau = [rng.uniform(-50, 50) for _ in range(n)]
            assert c.command_frames(tau, True) == r.command_frames(tau, True)
        elif what < 0.16:
            special = rng.choice(["enable_frames", "disable_frames", "clear_fault_frames"])
            assert getattr(c, special)() == getattr(r, special)()
        elif what < 0.19:
            a, b = c.finish(step * 1e-3), r.finish(step * 1e-3)
            assert bits(a.age_s) == bits(b.age_s) and a[5:10] == b[5:10] and a[11:] == b[11:]
        elif what < 0.20:
            flag = rng.random() < 0.5
            c._reading_registers = r._reading_registers = flag
        else:
            i = rng.randrange(n)
            error = rng.choice([0, 0, 0, 1, 1, 0x8, 0xD, 2, 5])
            length = rng.choice([None, None, None, 6, 8, 7, 0, 9])
            fid, data = reply_of(c, i, rng.randrange(1 << 16), rng.randrange(1 << 12), rng.randrange(1 << 12),
                                 error, length, rng.randrange(256), rng.randrange(256))
            if data and rng.random() < 0.05:  # another motor's id in byte 0
                data = bytes((data[0] ^ rng.choice([0x1, 0x3, 0x10]),)) + data[1:]
            kind = rng.random()
            data = bytearray(data) if kind < 0.1 else memoryview(data) if kind < 0.15 else data
            t = step * 1e-3
            fc, fr = cf.get(fid), rf.get(fid)
            if fc is None:
                assert c.feed(fid, data, t) == r.feed(fid, data, t)
            else:
                assert fc(data, t) is fr(data, t)
        assert mit_state(c) == mit_state(r), step


def test_mit_feed_refuses_bad_construction_clearly():
    p = mit.MitProtocol(mit_joints("damiao"))
    lists = (p._awaiting, p._fresh, p._status, p.last_rx_s, p._last_error, p._pending_special, p.state, p._steady)
    arrays = (p.q, p.dq, p.tau, p.t_motor, p.t_driver)
    with pytest.raises(ValueError, match="table"):
        _drives.MitFeed(p, 0, 0x11, True, (8,), 1, ((0.0,), p._dec[0][1], p._dec[0][2]), (1, 1.0, 0.0), lists,
                        arrays, FrameVerdict.OK)
    with pytest.raises(ValueError, match="float64"):
        _drives.MitFeed(p, 0, 0x11, True, (8,), 1, p._dec[0], (1, 1.0, 0.0), lists,
                        (np.zeros(3, np.float32),) * 5, FrameVerdict.OK)
    with pytest.raises(ValueError, match="6 or 8"):
        _drives.MitFeed(p, 0, 0x11, True, (7,), 1, p._dec[0], (1, 1.0, 0.0), lists, arrays, FrameVerdict.OK)
    f = p.feeds()[0x11]
    with pytest.raises(TypeError, match="two positional"):
        f(b"\x00" * 8)


# --- ODrive ---------------------------------------------------------------------------------------
def odrive_axes(n=3, **kw):
    return [joint_from_dict({"name": f"J{k + 1}", "channel": "can1", "protocol": "odrive", "command_id": k,
                             "gear_ratio": (20.0, 10.0, 1.0, 7.3)[k % 4], "direction": (1, -1)[k % 2],
                             "zero_offset_rad": (0.0, 0.4, -2.1)[k % 3], **kw}) for k in range(n)]


def test_odrive_commands_are_the_references():
    p = od.OdriveProtocol(odrive_axes())
    rng = random.Random(5)
    xs = [0.0, -0.0, 5e-324, -5e-324, 1e-40, 3.4028234663852886e38, -3.4028235e38 * 10.0, 3.4e39, 1e300]
    xs += [rng.uniform(-300.0, 300.0) for _ in range(3000)] + [rng.gauss(0, 1e-3) for _ in range(1000)]
    xs += [struct.unpack("<f", struct.pack("<I", rng.getrandbits(32)))[0] for _ in range(3000)]
    for k in range(0, len(xs) - 3, 3):
        tau = xs[k:k + 3]
        for on in (True, False):
            try:
                want = p._command_frames_reference(tau, on)
            except Exception as exc:  # (a torque float32 cannot hold: struct's OverflowError)
                assert p._encoder.frames(tau, on) is None
                with pytest.raises(type(exc)):
                    p.command_frames(tau, on)
                continue
            assert p.command_frames(tau, on) == want, (tau, on)


@pytest.mark.parametrize("bad", [NAN, INF, -INF])
def test_odrive_non_finite_torques_raise_as_before(bad):
    p = od.OdriveProtocol(odrive_axes())
    for on in (True, False):
        assert p._encoder.frames([0.0, bad, 1.0], on) is None
        with pytest.raises(EncodeRangeError, match="not finite"):
            p.command_frames([0.0, bad, 1.0], on)
    assert p._encoder.frames([0, 1, 2], True) is None
    assert p.command_frames([0, 1, 2], True) == p._command_frames_reference([0, 1, 2], True)


def odrive_state(p: od.OdriveProtocol) -> tuple:
    return (bits(p.q), bits(p.dq), bits(p.tau), bits(p.t_motor), bits(p.t_driver),
            [(a.hb, a.hb_t, a.est_t) for a in p.axes], p._rejected, p._foreign, list(p._bad))


def test_odrive_estimates_feeds_are_the_references():
    c, r = od.OdriveProtocol(odrive_axes()), od.OdriveProtocol(odrive_axes())
    cf = c.feeds()
    rf = {fid: r._estimates_feed_reference(fid, i) if cmd == od.Cmd.GET_ENCODER_ESTIMATES
          else (lambda fid: lambda data, t_s: r.feed(fid, data, t_s))(fid) for fid, (i, cmd) in r._by_id.items()}
    rng = random.Random(3)
    specials = [NAN, INF, -INF, 0.0, -0.0, 1e-45, -1e-45, 3.4028234663852886e38, -3.4028234663852886e38]
    ids = sorted(cf)
    for step in range(20000):
        fid = rng.choice(ids)
        kind = rng.random()
        if kind < 0.3:
            data = struct.pack("<ff", rng.choice(specials), rng.choice(specials))
        elif kind < 0.6:
            data = struct.pack("<ff", rng.uniform(-1e3, 1e3), rng.uniform(-1e3, 1e3))
        elif kind < 0.9:
            data = rng.getrandbits(64).to_bytes(8, "little")
        else:
            data = bytes(rng.randrange(256) for _ in range(rng.choice([0, 4, 7, 9])))
        if rng.random() < 0.1:
            data = bytearray(data) if rng.random() < 0.5 else memoryview(data)
        t = step * 1e-3
        assert cf[fid](data, t) is rf[fid](data, t)
        assert odrive_state(c) == odrive_state(r), step


# --- the loop's batch -----------------------------------------------------------------------------
class _Frame:
    __slots__ = ("timestamp", "arbitration_id", "is_error_frame", "is_fd", "data")

    def __init__(self, fid, data, timestamp, error=False):
        self.timestamp, self.arbitration_id, self.is_error_frame, self.is_fd, self.data = \
            timestamp, fid, error, len(data) > 8, data


class _Loop:
    """The attributes DriveLoop._take reads, every effect kept: the calls of the feeds, the record's
    batches and rows, the buses' health."""

    _take_rest = DriveLoop._take_rest

    def __init__(self, stamped, answers, calls, recorder=True):
        self._stamped, self.foreign_frames, self.calls = stamped, 0, calls
        self._clock_s = lambda: 42.5
        self.recorder = object() if recorder else None
        self.logged, self.observed = [], []
        self.stage = type("Stage", (), {})()
        self.stage.log_rx = lambda msgs, b: self.logged.append(("rx", b, [id(m) for m in msgs]))
        self.stage.log_rows = lambda rows: self.logged.append(("rows", rows))
        self._healths = [type("Health", (), {"observe": lambda _s, m, o=self.observed: o.append(id(m))})()] * 2

        def feed(fid):
            def f(data, t_s):
                self.calls.append((fid, bytes(data), t_s))
                return answers[fid]
            return f
        self._route = [{fid: feed(fid) for fid in answers}, {}]

    def effects(self):
        return self.calls, self.logged, self.observed, self.foreign_frames


def test_the_batch_is_the_references():
    rng = random.Random(2)
    answers = {0x11: FrameVerdict.OK, 0x12: FrameVerdict.OK, 0x13: FrameVerdict.OK, 0x14: FrameVerdict.BAD_VALUE,
               0x15: None}
    for trial in range(3000):
        ts = 100.0 + trial
        msgs = []
        for _ in range(rng.randrange(0, 7)):
            kind = rng.random()
            fid = rng.choice([0x11, 0x12, 0x13] * 6 + [0x14, 0x15, 0x99])
            msgs.append(_Frame(fid, bytes(rng.randrange(256) for _ in range(8)), ts if rng.random() < 0.8
                               else ts + rng.random(), error=kind < 0.05))
        stamped, recorder, b = rng.random() < 0.5, rng.random() < 0.8, rng.randrange(2)
        ca, cb = [], []
        a, r = _Loop(stamped, answers, ca, recorder), _Loop(stamped, answers, cb, recorder)
        DriveLoop._take(a, b, msgs)
        DriveLoop._take_reference(r, b, msgs)
        assert a.effects() == r.effects(), (trial, msgs)
    assert _drives.take({}, [], None, FrameVerdict.OK) is None


def test_the_batch_passes_a_feeds_error_on():
    def boom(data, t_s):
        raise RuntimeError("feed failed")
    with pytest.raises(RuntimeError, match="feed failed"):
        _drives.take({1: boom}, [_Frame(1, b"", 0.0)], None, FrameVerdict.OK)
    with pytest.raises(TypeError, match="route: dict"):
        _drives.take([], [], None, FrameVerdict.OK)


def finish_as_it_was(p: od.OdriveProtocol, now_s: float) -> tuple:
    """OdriveProtocol.finish as it was written before its common cycle was made once (each joint
    judged every cycle), the fields it returns beside the arrays."""
    fresh, status, ages, states, faults, vendor = [], [], [], [], [], []
    for i, (j, a) in enumerate(zip(p.joints, p.axes)):
        age = now_s - a.est_t
        ages.append(age)
        if a.est_t == -math.inf or a.hb is None:
            v = FrameVerdict.MISSING
        elif age > j.max_age_s or now_s - a.hb_t > p.heartbeat_timeout_s:
            v = FrameVerdict.STALE
        else:
            v = FrameVerdict.OK
        if v is not FrameVerdict.OK and p._bad[i] is not None and a.est_t == -math.inf:
            v = p._bad[i]
        fresh.append(v is FrameVerdict.OK)
        status.append(v)
        states.append(p._state(i))
        err = a.hb.axis_error if a.hb is not None else 0
        vendor.append(err)
        faults.append(od.fault_of(err, j.variant))
    return (tuple(states), tuple(faults), tuple(vendor), tuple(fresh), tuple(status), bits(ages), p._rejected,
            fresh.count(False), p._foreign)


@pytest.mark.parametrize("views", [False, True])
def test_odrive_finish_is_as_it_was(views):
    p = od.OdriveProtocol(odrive_axes(3, max_age_s=0.0025))
    feeds = p.feeds()
    rng = random.Random(9)
    t = 0.0
    for step in range(5000):
        t += rng.choice([1e-3, 1e-3, 1e-3, 2e-3, 5e-3, 0.2])
        for fid, (i, cmd) in p._by_id.items():
            if cmd == od.Cmd.GET_ENCODER_ESTIMATES and rng.random() < 0.9:
                feeds[fid](struct.pack("<ff", rng.uniform(-3, 3), rng.choice([0.5, NAN])), t)
            elif cmd == od.Cmd.HEARTBEAT and rng.random() < 0.1:
                hb = od.Heartbeat(rng.choice([0, 0, 0, 0x1000000, 0x2000]), rng.choice([1, 8, 8, 8]), 0, False)
                feeds[fid](od.encode_heartbeat(hb) if rng.random() < 0.95 else b"\x00" * 7, t)
        if rng.random() < 0.02:
            p.feed(p._torque_ids[0] - 0x0E + 0x09, b"\x00", t)  # (a short estimate: rejected)
        want = finish_as_it_was(p, t)
        q = p.q.copy()
        got = p.finish(t, views=views)
        assert (got[5:10] + (bits(got.age_s),) + got[11:]) == want, step
        assert bits(got.q) == bits(q) and (got.q is p.q) is views


def test_mit_round_is_the_reference():
    p = mit.MitProtocol(mit_joints("damiao"))
    rng = random.Random(4)
    for step in range(3000):
        for i in range(p.n_joints):
            p._fresh[i] = rng.random() < 0.8
            p._status[i] = FrameVerdict.OK if p._fresh[i] else rng.choice(list(FrameVerdict))
            p.last_rx_s[i] = rng.choice([-INF, rng.uniform(0, 10), 3, NAN])
        now = rng.choice([rng.uniform(0, 10), 5, INF, np.float64(2.5)])
        got, want = _drives.mit_round(p.state, p.fault, p.vendor_fault, p._fresh, p._status, p.last_rx_s, now,
                                      p._good), p._round_reference(now)
        assert got[:5] + got[6:] == want[:5] + want[6:] and bits(got[5]) == bits(want[5])
        assert [type(a) for a in got[5]] == [type(a) for a in want[5]]
        assert (got[3] is p._good[0]) is all(p._fresh)
    with pytest.raises(TypeError, match="mit_round"):
        _drives.mit_round([], [], [], [], [], [], 0.0)
