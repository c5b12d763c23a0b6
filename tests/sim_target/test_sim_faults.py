"""Every injected fault is detected by the controller side and classified as expected,
on classic CAN and on CAN FD."""
import json

import can
import numpy as np
import pytest
from sim_rig import CodecMaster

from control.model import planar_chain
from drivers.cycle_frames import CycleCodec, TxCounters
from drivers.e2e import E2EStatus
from drivers.protocol import ID_HEARTBEAT, ID_SYNC, FtStatus, Protocol
from hil.errors import ConfigError
from sim_target.faults import FaultSpec, load_faults, parse_faults
from sim_target.plant import WallSpec
from sim_target.sim_spec import SimSpec, WireSpec
from sim_target.target import SimTarget

OK, REPEATED, WRONG, BAD, MISSING = (E2EStatus.OK, E2EStatus.REPEATED, E2EStatus.WRONG_SEQUENCE,
                                     E2EStatus.BAD_CRC, E2EStatus.MISSING)
PERIOD = 1e-3
START, COUNT = 5, 3  # faults are active in cycles 5, 6, 7


def make(fd, faults=(), **kw):
    model = planar_chain([0.5, 0.4], [2.0, 1.5], gravity=(0, 0, -9.81))
    spec = SimSpec(fd=fd, faults=tuple(faults), wall=WallSpec(0.95), **kw)
    target = SimTarget(model, Protocol(2), PERIOD, [0.3, 1.2], spec)
    ctl = CodecMaster(target, fd)
    ctl.enable()
    return ctl, target


def run(ctl, n=12):
    return [ctl.cycle((0.0, 0.0)) for _ in range(n)]


def state_frame(fd):
    return "STATE_FD" if fd else "J2_STATE"


def joint(fd):
    return 0 if fd else 1  # FD: the one packed frame carries every joint; look at joint 1


# kind -> (the joint's status in cycles 5..8, counts of its verdicts other than OK). A cycle
# without a valid sample also counts MISSING. delay: cycle 5's frame arrives in cycle 6 before
# cycle 6's own (also delayed) one; reorder: after it. freeze: cycle 5 still has the right counter.
EXPECTED = {
    "drop": ([MISSING, MISSING, MISSING, OK], {MISSING: 3}),
    "delay": ([MISSING, WRONG, WRONG, OK], {MISSING: 3, WRONG: 3}),
    "reorder": ([MISSING, WRONG, WRONG, OK], {MISSING: 3, WRONG: 3}),
    "duplicate": ([OK, OK, OK, OK], {REPEATED: 3}),
    "freeze_counter": ([OK, REPEATED, REPEATED, OK], {REPEATED: 2, MISSING: 2}),
    "bad_crc": ([BAD, BAD, BAD, OK], {BAD: 3, MISSING: 3}),
}


@pytest.mark.parametrize("fd", [False, True], ids=["classic", "fd"])
@pytest.mark.parametrize("kind", sorted(EXPECTED))
def test_frame_faults_are_classified(fd, kind):
    fault = FaultSpec(kind, frames=(state_frame(fd),), start_cycle=START, cycles=COUNT)
    ctl, target = make(fd, [fault])
    results = run(ctl)
    j = joint(fd)
    statuses, counts = EXPECTED[kind]
    assert [r.joint_status[j] for r in results[START:START + 4]] == statuses
    assert all(r.joint_status[j] is OK for r in results[:START])
    assert all(r.all_fresh for r in results[START + 4:])  # the fault is over: clean again
    seen = {s: n for s, n in ctl.col.joint_counts[j].items() if s is not OK}
    assert seen == counts
    if not fd:  # the other joint never noticed
        assert all(r.joint_status[0] is OK for r in results)
    assert target.faults.counts[kind] > 0


@pytest.mark.parametrize("fd", [False, True], ids=["classic", "fd"])
def test_silent_node_sends_nothing_not_even_heartbeats(fd):
    node = "ARM" if fd else "J2"
    faults = [FaultSpec("silent", frames=(node,), start_cycle=0)]
    if fd:
        faults.append(FaultSpec("silent", frames=("J2",), start_cycle=0))  # its heartbeat too
    ctl, _ = make(fd, faults)
    results = run(ctl, 5)
    j = joint(fd)
    assert all(r.joint_status[j] is MISSING for r in results)
    heartbeats = [h.joint for r in results for h in r.heartbeats]
    assert heartbeats and 1 not in heartbeats and 0 in heartbeats  # the heartbeat at t = 0
    assert ctl.col.counts[(ID_HEARTBEAT + 2, OK)] == 0


@pytest.mark.parametrize("fd", [False, True], ids=["classic", "fd"])
def test_babble_is_seen_as_foreign_frames(fd):
    ctl, _ = make(fd, [FaultSpec("babble", start_cycle=START, cycles=COUNT, babble_id=0x001, babble_frames=20)])
    results = run(ctl)
    assert [r.foreign for r in results[START:START + COUNT]] == [20] * COUNT
    assert all(r.foreign == 0 for r in results[:START] + results[START + COUNT:])
    assert all(r.all_fresh for r in results)  # without wire time the babble takes no bus time


@pytest.mark.parametrize("fd", [False, True], ids=["classic", "fd"])
def test_babble_on_an_emulated_wire_makes_the_replies_late(fd):
    """A babbling 0x001 at 1 Mbit/s holds the bus: replies miss the reply deadline, and the
    backlog it leaves takes cycles to drain, as on real wires."""
    clock = {"t": 0.0}
    model = planar_chain([0.5, 0.4], [2.0, 1.5], gravity=(0, 0, -9.81))
    spec = SimSpec(fd=fd, wire=WireSpec(1_000_000, 5_000_000),
                   faults=(FaultSpec("babble", start_cycle=START, cycles=COUNT, babble_frames=20),))
    target = SimTarget(model, Protocol(2), PERIOD, [0.3, 1.2], spec, clock=lambda: clock["t"])
    codec = CycleCodec(target.protocol, fd=fd)
    col, tx = codec.collector(), TxCounters()
    ch = f"wire-{fd}"
    ctl_bus = can.Bus(interface="virtual", channel=ch, receive_own_messages=False)
    sim_bus = can.Bus(interface="virtual", channel=ch, receive_own_messages=False)
    deadline = 0.9e-3  # worst case, a classic cycle of 2 joints + F/T takes 0.615 ms of the wire
    results = []
    try:
        for k in range(60):
            clock["t"] = k * PERIOD
            ctl_bus.send(codec.to_message(*codec.sync_frame(tx)))
            col.start_cycle(tx[ID_SYNC])
            target.serve(sim_bus)
            clock["t"] = k * PERIOD + deadline
            target.flush(sim_bus)
            while (m := ctl_bus.recv(timeout=0.01)) is not None:
                col.feed(m.arbitration_id, m.data)
            results.append(col.finish())
            clock["t"] = (k + 1) * PERIOD - 1e-6
            target.flush(sim_bus)  # what the wire carried after the deadline arrives next cycle
    finally:
        ctl_bus.shutdown()
        sim_bus.shutdown()
    assert all(r.all_fresh for r in results[:START])
    late = results[START:START + COUNT]
    assert all(not any(r.joint_fresh) and r.missing == len(codec.expected_reply_ids()) for r in late)
    assert col.joint_counts[0][MISSING] >= COUNT and col.joint_counts[0][WRONG] >= COUNT  # late copies
    assert all(r.all_fresh for r in results[-5:])  # the backlog drained
    assert sum(r.foreign for r in results) == 20 * COUNT


@pytest.mark.parametrize("fd", [False, True], ids=["classic", "fd"])
def test_ft_nan_is_a_sensor_fault_and_saturation_is_flagged(fd):
    ctl, _ = make(fd, [FaultSpec("ft_nan", start_cycle=START, cycles=COUNT),
                       FaultSpec("ft_saturate", start_cycle=START + COUNT, cycles=COUNT)])
    results = run(ctl, 14)
    held = results[START - 1].f_int
    for r in results[START:START + COUNT]:
        assert r.ft_sensor is FtStatus.FAULT and not r.ft_fresh and r.ft_status is OK
        np.testing.assert_array_equal(r.f_int, held)  # the last good sample is held, not NaN
        assert np.all(np.isfinite(r.f_int))
    for r in results[START + COUNT:START + 2 * COUNT]:
        assert r.ft_sensor is FtStatus.SATURATED and r.ft_fresh
        assert np.abs(r.f_int[:3]).max() == pytest.approx(327.67, abs=0.01)
    assert results[-1].ft_sensor is FtStatus.OK


@pytest.mark.parametrize("fd", [False, True], ids=["classic", "fd"])
def test_ft_frame_faults_are_classified(fd):
    frames = ("FT_FD",) if fd else ("FT_TORQUE",)
    ctl, _ = make(fd, [FaultSpec("bad_crc", frames=frames, start_cycle=START, cycles=1),
                       FaultSpec("drop", frames=frames, start_cycle=START + 2, cycles=1)])
    results = run(ctl, 10)
    assert [r.ft_status for r in results[START:START + 4]] == [BAD, OK, MISSING, OK]
    assert not results[START].ft_fresh and not results[START + 2].ft_fresh


def test_time_windows_and_scripts_from_files(tmp_path):
    toml = tmp_path / "f.toml"
    toml.write_text('[[fault]]\nkind = "drop"\nframes = ["J1_STATE"]\nstart_s = 0.004\nduration_s = 0.002\n')
    js = tmp_path / "f.json"
    js.write_text(json.dumps({"fault": [{"kind": "bad_crc", "frames": "J1", "start_cycle": 2, "cycles": 1}]}))
    faults = load_faults(toml) + load_faults(js)
    ctl, _ = make(False, faults)
    results = run(ctl, 8)
    # Cycle k samples at plant time (k + 1) ms: drop at 4 and 5 ms is cycles 3 and 4.
    assert [r.joint_status[0] for r in results] == [OK, OK, BAD, MISSING, MISSING, OK, OK, OK]


def test_bad_fault_scripts_are_refused_with_the_reason(tmp_path):
    with pytest.raises(ConfigError, match="allowed kinds"):
        parse_faults({"fault": [{"kind": "explode", "start_cycle": 0}]})
    with pytest.raises(ConfigError, match="exactly one of start_cycle or start_s"):
        parse_faults({"fault": [{"kind": "drop"}]})
    with pytest.raises(ConfigError, match="unknown key"):
        parse_faults({"fault": [{"kind": "drop", "start_cycle": 0, "when": 3}]})
    with pytest.raises(ConfigError, match="neither a DBC message nor a node"):
        make(False, [FaultSpec("drop", frames=("J9_STATE",), start_cycle=0)])
    bad = tmp_path / "bad.toml"
    bad.write_text("[[fault]\n")
    with pytest.raises(ConfigError, match="not valid TOML"):
        load_faults(bad)
