"""The CiA 402 CST codec against canopen's own encoding and state tables, and its verdicts.

Golden data comes from the ``canopen`` package (2.4.1, a dependency): its PDO maps on the
shipped EDS (``drivers/eds/cia402_cst_minimal.eds``) pack and unpack the PDO bytes, its
``State402`` holds the statusword masks and the controlword of each transition, its EMCY
struct the EMCY layout; and the EPOS trace of machinekit #589 (PROTOCOLS.md §4.3).
"""
import math

import canopen
import pytest
from canopen.emcy import EMCY_STRUCT
from canopen.profiles.p402 import State402
from hypothesis import given, settings, strategies as st

from drivers import cia402 as c4
from drivers.bus_load import check_bus_load, classic_frame_bits, slots_load
from drivers.drive_protocol import DriveFault, DriveProtocol, DriveState, FrameVerdict, Until, split_at_enable
from drivers.joints import joint_from_dict
from hil.errors import BusLoadError, ConfigError, EncodeRangeError, FrameLengthError
from sim_target.cia402_drive import DEFAULT_EDS

NAMES = {"NOT READY TO SWITCH ON": c4.State.NOT_READY_TO_SWITCH_ON, "SWITCH ON DISABLED": c4.State.SWITCH_ON_DISABLED,
         "READY TO SWITCH ON": c4.State.READY_TO_SWITCH_ON, "SWITCHED ON": c4.State.SWITCHED_ON,
         "OPERATION ENABLED": c4.State.OPERATION_ENABLED, "QUICK STOP ACTIVE": c4.State.QUICK_STOP_ACTIVE,
         "FAULT REACTION ACTIVE": c4.State.FAULT_REACTION_ACTIVE, "FAULT": c4.State.FAULT}


@pytest.fixture(scope="module")
def od_node():
    net = canopen.Network()
    node = net.add_node(5, str(DEFAULT_EDS))
    node.rpdo.read(from_od=True)
    node.tpdo.read(from_od=True)
    return node


def joints(n=2, **kw):
    return [joint_from_dict({"name": f"J{k + 1}", "channel": "can0", "protocol": "cia402", "command_id": k + 1,
                             "encoder_increments_per_rev": 4096, "rated_torque_nm": 0.5, "gear_ratio": 10, **kw})
            for k in range(n)]


# --- golden frames ------------------------------------------------------------------------------
@given(cw=st.integers(0, 0xFFFF), torque=st.integers(-0x8000, 0x7FFF))
@settings(max_examples=60, deadline=None)
def test_rpdo1_is_canopens_pdo_map(od_node, cw, torque):
    pdo = od_node.rpdo[1]
    assert pdo.cob_id == 0x205 and [v.name for v in pdo.map] == ["Controlword", "Target torque"]
    pdo["Controlword"].raw = cw
    pdo["Target torque"].raw = torque
    assert c4.pack_rpdo1(cw, torque) == bytes(pdo.data)
    assert c4.unpack_rpdo1(bytes(pdo.data)) == (cw, torque)


@given(sw=st.integers(0, 0xFFFF), pos=st.integers(-2**31, 2**31 - 1), vel=st.integers(-2**31, 2**31 - 1),
       tq=st.integers(-0x8000, 0x7FFF))
@settings(max_examples=60, deadline=None)
def test_tpdos_decode_as_canopens_pdo_maps(od_node, sw, pos, vel, tq):
    t1, t2 = od_node.tpdo[1], od_node.tpdo[2]
    assert (t1.cob_id, t2.cob_id) == (0x185, 0x285)
    t1["Statusword"].raw, t1["Position actual value"].raw = sw, pos
    t2["Velocity actual value"].raw, t2["Torque actual value"].raw = vel, tq
    assert c4.pack_tpdo1(sw, pos) == bytes(t1.data) and c4.unpack_tpdo1(bytes(t1.data)) == (sw, pos)
    assert c4.pack_tpdo2(vel, tq) == bytes(t2.data) and c4.unpack_tpdo2(bytes(t2.data)) == (vel, tq)


def test_the_plan_is_the_eds_default_mapping(od_node):
    for name, pdo in (("RPDO1", od_node.rpdo[1]), ("TPDO1", od_node.tpdo[1]), ("TPDO2", od_node.tpdo[2])):
        assert tuple(v.index << 16 | v.subindex << 8 | v.length for v in pdo.map) == c4.PDO_PLAN[name]
        assert pdo.trans_type == 1 and pdo.enabled


def test_every_statusword_decodes_as_canopens_state402():
    for sw in range(0x10000):
        want = next((NAMES[s] for s, (mask, val) in State402.SW_MASK.items() if sw & mask == val),
                    c4.State.NOT_READY_TO_SWITCH_ON)
        assert c4.state_of(sw) is want, hex(sw)
    # machinekit #589, an EPOS over PDOs: 0x0740, 0x0721, 0x0723, 0x0737
    assert [c4.state_of(int.from_bytes(bytes.fromhex(h), "little")) for h in ("4007", "2107", "2307", "3707")] == [
        c4.State.SWITCH_ON_DISABLED, c4.State.READY_TO_SWITCH_ON, c4.State.SWITCHED_ON, c4.State.OPERATION_ENABLED]


def test_transitions_are_canopens_and_the_slave_follows_them():
    ours = {(a, b): int(cw) for (a, b), cw in c4.TRANSITIONS.items()}
    automatic = {("NOT READY TO SWITCH ON", "SWITCH ON DISABLED"), ("FAULT REACTION ACTIVE", "FAULT")}  # 1, 14
    theirs = {(NAMES[a], NAMES[b]): cw for (a, b), cw in State402.TRANSITIONTABLE.items()
              if a in NAMES and b in NAMES and (a, b) not in automatic}
    assert ours == theirs
    for (a, b), cw in c4.TRANSITIONS.items():
        assert c4.command_state(a, cw) is b, (a, b, hex(cw))


def test_emcy_layout_and_faults():
    data = c4.pack_emcy(0x2310, 0x03, b"\x01\x02\x03\x04\x05")
    assert data == EMCY_STRUCT.pack(0x2310, 0x03, b"\x01\x02\x03\x04\x05")
    assert c4.unpack_emcy(data) == c4.Emcy(0x2310, 0x03, b"\x01\x02\x03\x04\x05")
    with pytest.raises(FrameLengthError, match="EMCY has 7 data bytes, must be 8"):
        c4.unpack_emcy(data[:7])
    cases = {0x0000: DriveFault.NONE, 0x2310: DriveFault.OVER_CURRENT, 0x3210: DriveFault.OVER_VOLTAGE,
             0x3220: DriveFault.UNDER_VOLTAGE, 0x4210: DriveFault.OVER_TEMPERATURE, 0x7305: DriveFault.ENCODER,
             0x8130: DriveFault.COMM_LOSS, 0x8250: DriveFault.COMM_LOSS, 0x8400: DriveFault.VELOCITY_LIMIT,
             0x8611: DriveFault.POSITION_LIMIT, 0x9000: DriveFault.ESTOP, 0x5530: DriveFault.INTERNAL,
             0xFF01: DriveFault.INTERNAL}
    assert {code: c4.fault_of_emcy(code) for code in cases} == cases


def test_nmt_and_sync_frames():
    assert c4.nmt_frame(c4.NmtCommand.START, 2) == (0x000, b"\x01\x02")
    assert c4.nmt_frame(c4.NmtCommand.RESET_COMMUNICATION) == (0x000, b"\x82\x00")
    assert c4.sync_frame() == (0x080, b"")


# --- the codec: units, clamping -----------------------------------------------------------------
def test_torque_in_per_mille_of_the_rated_torque_clamped_by_0x6072():
    p = c4.Cia402Protocol(joints(max_torque_permille=2000))
    # 2 N m at the joint, gear 10: 0.2 N m at the motor = 400 per mille of 0.5 N m
    assert p.permille(0, 2.0) == 400 and p.permille(0, -2.0) == -400
    assert p.permille(0, 100.0) == 2000 and p.permille(0, -100.0) == -2000
    assert p.command_frames([2.0, 0.0], False) == [(0x201, c4.pack_rpdo1(0, 0)), (0x202, c4.pack_rpdo1(0, 0))]
    with pytest.raises(EncodeRangeError, match="not finite"):
        p.command_frames([math.nan, 0.0], True)


@given(tau=st.floats(allow_nan=False, allow_infinity=False, min_value=-1e12, max_value=1e12),
       lim=st.integers(1, 0x7FFF))
@settings(max_examples=100, deadline=None)
def test_command_never_overflows_its_field(tau, lim):
    p = c4.Cia402Protocol(joints(1, max_torque_permille=lim))
    ((fid, data),) = p.command_frames([tau], True)
    cw, t = c4.unpack_rpdo1(data)
    assert fid == 0x201 and cw == p.nodes[0].cw and -lim <= t <= lim


def test_feedback_is_converted_to_the_joint():
    p = c4.Cia402Protocol(joints(1, direction=-1, velocity_units_per_rev_s=60))  # a drive reporting rpm
    p.begin_cycle(0.0)
    p.feed(0x701, b"\x05", 0.0)
    assert p.feed(0x181, c4.pack_tpdo1(0x0637, 4096 * 5), 0.0) is FrameVerdict.OK  # 5 motor revs
    assert p.feed(0x281, c4.pack_tpdo2(600, -250), 0.0) is FrameVerdict.OK  # 600 rpm, -25 % of rated
    out = p.finish(0.0)
    assert out.q[0] == pytest.approx(-5 * 2 * math.pi / 10) and out.dq[0] == pytest.approx(-10 * 2 * math.pi / 10)
    assert out.tau[0] == pytest.approx(0.125 * 10) and out.joint_status == (FrameVerdict.OK,)


# --- verdicts -----------------------------------------------------------------------------------
def enabled(p, t=0.0):
    """Drive every joint of ``p`` to operation enabled as its bring-up would."""
    p.begin_cycle(t)
    for k, j in enumerate(p.joints):
        p.feed(0x700 + j.command_id, b"\x05", t)
    p._command(c4.Controlword.ENABLE_OPERATION, None, False)
    for j in p.joints:
        p.feed(0x180 + j.command_id, c4.pack_tpdo1(0x1237, 0), t)
        p.feed(0x280 + j.command_id, c4.pack_tpdo2(0, 0), t)
    return p.finish(t)


def test_a_drive_leaving_operation_enabled_is_a_latched_fault():
    p = c4.Cia402Protocol(joints())
    out = enabled(p)
    assert out.drive_state == (DriveState.ENABLED,) * 2 and out.all_fresh
    p.begin_cycle(0.001)
    p.feed(0x181, c4.pack_tpdo1(0x0221, 0), 0.001)  # J1 dropped to ready to switch on, no fault bit
    p.feed(0x281, c4.pack_tpdo2(0, 0), 0.001)
    p.feed(0x182, c4.pack_tpdo1(0x0207, 0), 0.001)  # J2: quick stop active
    p.feed(0x282, c4.pack_tpdo2(0, 0), 0.001)
    out = p.finish(0.001)
    assert out.drive_state == (DriveState.FAULT, DriveState.FAULT)
    assert out.fault == (DriveFault.INTERNAL, DriveFault.ESTOP)
    p.begin_cycle(0.002)
    p.feed(0x181, c4.pack_tpdo1(0x1237, 0), 0.002)  # back in operation enabled: still latched
    assert p.finish(0.002).drive_state[0] is DriveState.FAULT
    p.clear_fault_frames()
    p.begin_cycle(0.003)
    p.feed(0x181, c4.pack_tpdo1(0x0240, 0), 0.003)
    assert p.finish(0.003).drive_state[0] is DriveState.DISABLED


def test_an_emcy_names_the_fault_and_its_code_and_a_reset_clears_it():
    p = c4.Cia402Protocol(joints())
    enabled(p)
    p.begin_cycle(0.001)
    assert p.feed(0x82, c4.pack_emcy(0x2310, 0x03), 0.001) is FrameVerdict.OK
    p.feed(0x182, c4.pack_tpdo1(0x0208, 0), 0.001)  # fault
    p.feed(0x282, c4.pack_tpdo2(0, 0), 0.001)
    out = p.finish(0.001)
    assert out.drive_state[1] is DriveState.FAULT and out.fault[1] is DriveFault.OVER_CURRENT
    assert out.vendor_fault[1] == 0x2310 and out.any_fault
    p.feed(0x82, c4.pack_emcy(0x0000), 0.002)
    assert p.finish(0.002).vendor_fault[1] == 0


def test_missing_unsolicited_stale_and_bad_frames():
    p = c4.Cia402Protocol(joints(), heartbeat_timeout_s=0.35)
    enabled(p)
    # no SYNC since the last finish: a TPDO answers nothing
    assert p.feed(0x181, c4.pack_tpdo1(0x1237, 0), 0.0005) is FrameVerdict.UNSOLICITED
    p.begin_cycle(0.001)
    assert p.feed(0x181, c4.pack_tpdo1(0x1237, 0)[:5], 0.001) is FrameVerdict.BAD_LENGTH
    assert p.feed(0x702, b"\x06", 0.001) is FrameVerdict.BAD_VALUE
    assert p.feed(0x702, b"", 0.001) is FrameVerdict.BAD_LENGTH
    assert p.feed(0x123, b"", 0.001) is None
    p.feed(0x182, c4.pack_tpdo1(0x1237, 0), 0.001)
    p.feed(0x282, c4.pack_tpdo2(0, 0), 0.001)
    assert not p.complete
    out = p.finish(0.001)
    assert out.joint_status == (FrameVerdict.BAD_LENGTH, FrameVerdict.OK) and out.missing == 1
    assert out.rejected == 4 and out.foreign == 1
    p.begin_cycle(0.5)  # both answer, but no heartbeat for 0.5 s
    for n in (1, 2):
        p.feed(0x180 + n, c4.pack_tpdo1(0x1237, 0), 0.5)
        p.feed(0x280 + n, c4.pack_tpdo2(0, 0), 0.5)
    assert p.complete
    assert p.finish(0.5).joint_status == (FrameVerdict.STALE,) * 2
    p.begin_cycle(0.501)
    assert p.finish(0.501).joint_status == (FrameVerdict.MISSING,) * 2
    p = c4.Cia402Protocol(joints(1), heartbeat_timeout_s=None)  # a drive without a heartbeat
    p.begin_cycle(0.0)
    p.feed(0x181, c4.pack_tpdo1(0x1237, 0), 0.0)
    p.feed(0x281, c4.pack_tpdo2(0, 0), 0.0)
    assert p.finish(0.0).joint_status == (FrameVerdict.OK,)


ids = st.sampled_from([0x181, 0x281, 0x81, 0x701, 0x182, 0x282, 0x82, 0x702, 0x7FF, 0x080])


@given(frames=st.lists(st.tuples(ids, st.binary(max_size=9), st.booleans()), max_size=30))
@settings(max_examples=150, deadline=None)
def test_feed_never_raises_and_judges_every_frame_it_reads(frames):
    p = c4.Cia402Protocol(joints())
    t = 0.0
    for fid, data, cycle in frames:
        t += 0.001
        if cycle:
            p.begin_cycle(t)
        v = p.feed(fid, data, t)
        assert (v is None) == (fid not in p.rx_ids())
        if cycle:
            out = p.finish(t)
            assert len(out.joint_status) == 2 and all(isinstance(s, FrameVerdict) for s in out.joint_status)


# --- bring-up steps, config, bus budget ---------------------------------------------------------
def test_bringup_is_the_state_machine_one_transition_a_step():
    p = c4.Cia402Protocol(joints())
    assert isinstance(p, DriveProtocol) and p.pattern.value == "sync_driven"
    steps = p.bringup()
    assert [s.until for s in steps] == [Until.PRESENT, Until.ANSWERED, Until.ANSWERED, Until.ANSWERED,
                                        Until.ANSWERED, Until.ENABLED]
    torque_off, enable = split_at_enable(steps)
    assert len(torque_off) == 5 and len(enable) == 1
    cws = []
    for s in steps[1:]:
        frames = s.frames()
        assert frames[-1] == (0x080, b"")  # the SYNC that applies them
        cws.append(c4.unpack_rpdo1(dict(frames)[0x201])[0])
    assert cws == [0x00, 0x80, 0x06, 0x07, 0x0F]
    assert (0x000, b"\x01\x01") in steps[1].frames()  # NMT start
    assert c4.unpack_rpdo1(dict(p.disable_frames())[0x201])[0] == 0x07
    assert c4.unpack_rpdo1(dict(p.quick_stop_frames())[0x202])[0] == 0x02
    assert p.tx_ids() == {0x000, 0x080, 0x201, 0x202}
    assert p.rx_ids() == {0x181, 0x182, 0x281, 0x282, 0x81, 0x82, 0x701, 0x702}
    assert p.setup_ids() == {0x601, 0x602, 0x581, 0x582}


def test_the_host_heartbeat_goes_out_each_period():
    p = c4.Cia402Protocol(joints(), host_node_id=0x7F, host_heartbeat_period_s=0.1)
    assert p.begin_cycle(0.0) == [(0x77F, b"\x05"), (0x080, b"")]
    assert p.begin_cycle(0.05) == [(0x080, b"")]
    assert p.begin_cycle(0.1)[0] == (0x77F, b"\x05") and 0x77F in p.tx_ids()
    with pytest.raises(ConfigError, match="host_node_id 1 must be 1..127 and no drive's"):
        c4.Cia402Protocol(joints(), host_node_id=1)


@pytest.mark.parametrize("change, match", [
    ({"rated_torque_nm": None}, r"rated_torque_nm is required for protocol 'cia402'"),
    ({"encoder_increments_per_rev": 0}, r"encoder_increments_per_rev = 0: must be > 0"),
    ({"max_torque_permille": 40000}, r"max_torque_permille = 40000: must be an integer in 1\.\.32767"),
    ({"command_id": 128}, r"command_id = 128: must be an integer in 1\.\.127"),
    ({"variant": "csp"}, r"variant = 'csp': allowed are \['cst'\]"),
])
def test_cia402_keys_are_checked(change, match):
    d = {"name": "J1", "channel": "can0", "protocol": "cia402", "command_id": 1, "encoder_increments_per_rev": 4096,
         "rated_torque_nm": 0.5, **change}
    d = {k: v for k, v in d.items() if v is not None}
    with pytest.raises(ConfigError, match=match):
        joint_from_dict(d)
    with pytest.raises(ConfigError, match=r"rated_torque_nm: applies to protocol 'cia402' only"):
        joint_from_dict({"name": "A", "channel": "c", "protocol": "odrive", "command_id": 1, "rated_torque_nm": 1})
    j = joint_from_dict({"name": "J1", "channel": "can0", "protocol": "cia402", "command_id": 1,
                         "encoder_increments_per_rev": 4096, "rated_torque_nm": 0.5})
    assert (j.reports, j.velocity_units_per_rev_s, j.max_torque_permille, j.max_age_s) == ("motor", 4096.0, 1000, 0.0)


def test_bus_budget_seven_drives_at_1khz_need_more_than_three_buses():
    # SYNC + 4 B RPDO + two 6 B TPDOs: PROTOCOLS.md section 0's 2330 worst-case bits for 7 drives
    assert classic_frame_bits(0) + 7 * (classic_frame_bits(4) + 2 * classic_frame_bits(6)) == 2330
    load7 = slots_load(c4.cia402_slots(7, 1000.0), 7, 1000.0, 1_000_000, "cia402")
    assert load7.frames_per_cycle == 22 and load7.load_percent == pytest.approx(233.0 + 7 * 0.065)
    with pytest.raises(BusLoadError, match=r"cia402 bus load 233 % .* spread the cia402 joints over more buses"):
        check_bus_load(load7)
    # two drives a bus are 70.6 % at 1 kHz (inside PROTOCOLS.md's 80 %, over the 70 % limit): four
    # buses (2 + 2 + 2 + 1) run 7 drives at 990 Hz; two buses (4 + 3) at 500 Hz
    two = slots_load(c4.cia402_slots(2, 1000.0), 2, 1000.0, 1_000_000, "cia402")
    assert two.load_percent == pytest.approx(70.5 + 2 * 0.065) and not two.fits
    for n in (2, 2, 2, 1):
        check_bus_load(slots_load(c4.cia402_slots(n, 990.0), n, 990.0, 1_000_000, "cia402"))
    for n in (4, 3):
        check_bus_load(slots_load(c4.cia402_slots(n, 500.0), n, 500.0, 1_000_000, "cia402"))
