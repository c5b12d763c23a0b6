"""The simulated CiA 402 drives, configured by canopen's SDO client and driven by the codec.

The host side is ``drivers.cia402_setup`` (canopen RemoteNodes on the EDS) then
``drivers.cia402.Cia402Protocol`` with ``SequenceRunner``; the drives are
``sim_target.cia402_drive.Cia402Drives`` (canopen LocalNodes), wired in-process and
synchronously on a simulated clock: start-up, bring-up through the state machine, torque,
EMCY faults, timeouts, quick stop, refusals.
"""
import pytest

from control.model import planar_chain
from drivers import cia402 as c4
from drivers.cia402_setup import configure_all
from drivers.drive_protocol import DriveFault, DriveState, FrameVerdict, SequenceRunner
from drivers.joints import joint_from_dict
from hil.errors import StartupError
from sim_target.cia402_drive import DEFAULT_EDS, Cia402Drives, host_network
from sim_target.plant import Plant, WallSpec
from sim_target.twin_arm import TwinArm


class Clock:
    def __init__(self):
        self.t = 0.0

    def __call__(self):
        return self.t


def rig(timeout_s=0.0, rated=0.5, **kw):
    clock = Clock()
    model = planar_chain([0.5, 0.4], [2.0, 1.5], gravity=(0, 0, -9.81))  # horizontal: no sag
    arm = TwinArm(Plant(model, [0.3, 1.2], WallSpec()), dt_s=0.0005)
    joints = [joint_from_dict({"name": f"J{k + 1}", "channel": "can0", "protocol": "cia402", "command_id": k + 1,
                               "encoder_increments_per_rev": 4096, "rated_torque_nm": rated, "gear_ratio": 10,
                               "timeout_s": timeout_s}) for k in range(2)]
    twin = Cia402Drives(joints, arm, [0, 1], clock, **kw)
    return clock, arm, joints, twin


def setup(joints, twin, **kw):
    return configure_all(host_network(twin), joints, str(DEFAULT_EDS), 1000.0, **kw)


def send(p, twin, frames):
    for fid, data in frames:
        for rid, rdata, t in twin.handle(fid, data):
            p.feed(rid, rdata, t)


def tick(p, twin, clock, dt=0.001):
    clock.t += dt
    for rid, rdata, t in twin.tick():
        p.feed(rid, rdata, t)


def play(p, twin, steps, clock, limit_s=3.0):
    run = SequenceRunner(steps, p.waiting_for, p.keepalive_frames)
    end = clock.t + limit_s
    while not run.done and clock.t < end:
        send(p, twin, run.due(clock.t))
        run.poll(clock.t)
        tick(p, twin, clock)
    return run


def cycle(p, twin, clock, tau):
    send(p, twin, p.begin_cycle(clock.t))
    out = p.finish(clock.t)
    send(p, twin, p.command_frames(tau, True))
    tick(p, twin, clock)
    return out


def up(**kw):
    clock, arm, joints, twin = rig(**kw)
    setup(joints, twin)
    p = c4.Cia402Protocol(joints)
    run = play(p, twin, p.bringup(), clock)
    assert run.failed is None and run.done
    return clock, arm, twin, p


def test_setup_maps_the_pdos_and_reads_them_back():
    clock, arm, joints, twin = rig()
    got = setup(joints, twin, host_node_id=0x7F, host_heartbeat_timeout_s=0.25)
    assert [s.mapping for s in got] == [c4.PDO_PLAN] * 2
    assert got[1].cob_ids == {"RPDO1": 0x202, "TPDO1": 0x182, "TPDO2": 0x282}
    assert (got[0].mode_display, got[0].rated_torque_nm, got[0].sync_period_us, got[0].heartbeat_ms) == (
        10, 0.5, 1000, 100)
    sdo = twin.drives[0].node.sdo
    assert sdo[0x1016][1].raw == 0x7F << 16 | 250 and sdo[0x60C2][1].raw == 1 and sdo[0x60C2][2].raw == -3
    assert sdo[0x1006].raw == 1000 and sdo[0x6060].raw == 10


def test_a_mapping_the_drive_refuses_is_a_clear_error_at_start():
    clock, arm, joints, twin = rig(refused_objects=[0x6077])
    with pytest.raises(StartupError, match=r"joint J1 \(node 1\): 0x1A01:2 = 0x60770010 \(TPDO2 entry 2: object "
                                           r"0x6077:0 \(16 bits\)\) was refused: SDO abort 0x06040041"):
        setup(joints, twin)


def test_a_rated_torque_that_differs_from_the_drives_is_refused():
    clock, arm, joints, twin = rig()
    twin.drives[0].node.sdo[0x6076].raw = 800  # the drive says 0.8 N m, the config 0.5
    with pytest.raises(StartupError, match=r"rated torque 0x6076 is 0.8 N m, the config's rated_torque_nm 0.5"):
        setup(joints, twin)


def test_bringup_walks_the_state_machine_then_torque_moves_the_joint():
    clock, arm, twin, p = up()
    assert [d.state for d in twin.drives] == [c4.State.OPERATION_ENABLED] * 2
    q0 = arm.q.copy()
    for _ in range(100):
        out = cycle(p, twin, clock, [1.0, 0.0])
    assert out.all_fresh and out.drive_state == (DriveState.ENABLED,) * 2
    assert arm.q[0] > q0[0] + 5e-3
    assert out.q[0] == pytest.approx(arm.q[0], abs=2e-3)  # 4096 increments at the motor, gear 10
    assert out.tau[0] == pytest.approx(1.0, abs=0.01)  # the drive's 0x6077, one cycle after the command


def test_a_drive_that_faults_mid_run_sends_emcy_and_stops_torque():
    clock, arm, twin, p = up()
    for _ in range(10):
        cycle(p, twin, clock, [1.0, 0.5])
    twin.inject_fault(1, 0x2310)  # J2: continuous over current
    tick(p, twin, clock)
    out = cycle(p, twin, clock, [1.0, 0.5])
    assert out.drive_state == (DriveState.ENABLED, DriveState.FAULT)
    assert out.fault[1] is DriveFault.OVER_CURRENT and out.vendor_fault[1] == 0x2310
    assert twin.drives[1].node.sdo[0x1001].raw == 0x03  # generic + current
    assert twin.held(1)
    # fault reset: EMCY 0x0000 from the drive, switch on disabled, then the bring-up again
    send(p, twin, p.clear_fault_frames())
    tick(p, twin, clock)
    assert twin.drives[1].state is c4.State.SWITCH_ON_DISABLED
    run = play(p, twin, p.bringup(), clock)
    assert run.failed is None
    out = cycle(p, twin, clock, [0.0, 0.0])
    assert out.drive_state == (DriveState.ENABLED,) * 2 and out.vendor_fault == (0, 0)


def test_the_rpdo_timeout_faults_the_drive():
    clock, arm, twin, p = up(timeout_s=0.02)
    cycle(p, twin, clock, [0.0, 0.0])
    for _ in range(30):  # SYNC goes on, no RPDO: the drive's RPDO supervision
        send(p, twin, p.begin_cycle(clock.t))
        out = p.finish(clock.t)
        tick(p, twin, clock)
    assert out.drive_state == (DriveState.FAULT,) * 2 and out.fault == (DriveFault.COMM_LOSS,) * 2
    assert out.vendor_fault == (0x8250, 0x8250)


def test_quick_stop_brakes_the_joint_then_disables():
    clock, arm, twin, p = up()
    for _ in range(150):
        cycle(p, twin, clock, [2.0, 0.0])
    assert abs(arm.dq[0]) > 0.05
    send(p, twin, p.quick_stop_frames())
    assert twin.drives[0].state is c4.State.QUICK_STOP_ACTIVE
    for _ in range(3000):
        send(p, twin, p.begin_cycle(clock.t))
        out = p.finish(clock.t)
        send(p, twin, p.keepalive_frames(clock.t))
        tick(p, twin, clock)
        if twin.drives[0].state is c4.State.SWITCH_ON_DISABLED:
            break
    assert twin.drives[0].state is c4.State.SWITCH_ON_DISABLED and abs(arm.dq[0]) < 1e-3
    # the host asked for it: disabled, not a fault
    assert out.drive_state[0] is not DriveState.FAULT


def test_a_silent_drive_is_missing_and_its_heartbeat_goes_stale():
    clock, arm, twin, p = up()
    twin.silent.add(0)
    out = cycle(p, twin, clock, [0.0, 0.0])
    assert out.joint_status == (FrameVerdict.MISSING, FrameVerdict.OK)
    for _ in range(400):
        out = cycle(p, twin, clock, [0.0, 0.0])
    assert out.joint_status[0] is FrameVerdict.MISSING and out.joint_status[1] is FrameVerdict.OK


def test_shutdown_disables_and_stops_the_pdos():
    clock, arm, twin, p = up()
    run = play(p, twin, p.shutdown(), clock)
    assert run.failed is None and run.notes == []
    assert [d.state for d in twin.drives] == [c4.State.READY_TO_SWITCH_ON] * 2
    assert [d.nmt for d in twin.drives] == [c4.NmtState.PRE_OPERATIONAL] * 2
    assert twin.handle(c4.SYNC_ID, b"") == []
