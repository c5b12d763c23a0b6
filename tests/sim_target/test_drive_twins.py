"""The simulated MIT and ODrive drives, driven through the codecs on a simulated clock.

Each test runs the controller's side (drivers.mit.MitProtocol, drivers.odrive.OdriveProtocol,
SequenceRunner) against the twin in-process: bring-up to closed loop, torque frames, replies,
timeouts and fault codes, as the device behaves.
"""
import math

import numpy as np
import pytest

from control.model import planar_chain
from drivers import mit, odrive as od
from drivers.drive_protocol import DriveFault, DriveState, FrameVerdict, SequenceRunner
from drivers.joints import joint_from_dict
from sim_target.mit_drive import MitMotors
from sim_target.odrive_drive import OdriveAxes
from sim_target.plant import Plant, WallSpec
from sim_target.twin_arm import TwinArm


class Clock:
    def __init__(self):
        self.t = 0.0

    def __call__(self):
        return self.t


def arm():
    model = planar_chain([0.5, 0.4], [2.0, 1.5], gravity=(0, 0, -9.81))  # horizontal: no sag
    return TwinArm(Plant(model, [0.3, 1.2], WallSpec()), dt_s=0.0005)


def mit_joints(variant, timeout_s=0.0, direction=1):
    out = []
    for k in range(2):
        d = {"name": f"J{k + 1}", "channel": "can0", "protocol": "mit", "variant": variant, "command_id": k + 1,
             "model": "DM4310" if variant == "damiao" else "AK80-9", "timeout_s": timeout_s, "direction": direction}
        if variant == "damiao":
            d["reply_id"] = 0x11 + k
        out.append(joint_from_dict(d))
    return out


def mit_rig(variant, **kw):
    clock, a = Clock(), arm()
    joints = mit_joints(variant, **kw)
    twin = MitMotors(joints, a, [0, 1], clock)
    return clock, a, twin, mit.MitProtocol(joints)


def send(proto, twin, frames, clock):
    for fid, data in frames:
        for rid, rdata in twin.handle(fid, data):
            proto.feed(rid, rdata, clock.t)


def play(proto, twin, steps, clock, dt=0.001, limit_s=3.0):
    run = SequenceRunner(steps, proto.waiting_for, proto.keepalive_frames)
    t_end = clock.t + limit_s
    while not run.done and clock.t < t_end:
        send(proto, twin, run.due(clock.t), clock)
        run.poll(clock.t)
        clock.t += dt
        twin.tick()
    return run


def mit_cycle(proto, twin, clock, tau, dt=0.001):
    """One loop cycle: the replies to the last commands, then this cycle's commands."""
    proto.begin_cycle(clock.t)
    out = proto.finish(clock.t)
    send(proto, twin, proto.command_frames(tau, True), clock)
    clock.t += dt
    twin.tick()
    return out


@pytest.mark.parametrize("variant", ["katz", "ak", "damiao"])
def test_mit_bringup_then_torque_moves_the_joint(variant):
    clock, a, twin, p = mit_rig(variant)
    run = play(p, twin, p.bringup(), clock)
    assert run.failed is None and run.done
    if variant == "damiao":
        assert p.adopt_registers() == [] and p.ranges[0].t_max == 10.0
    assert all(s is DriveState.ENABLED for s in p.state)
    q0 = a.q.copy()
    for _ in range(50):
        out = mit_cycle(p, twin, clock, [0.5, 0.0])
    assert out.all_fresh and out.missing == 0 and a.q[0] > q0[0] + 1e-3
    assert out.q[0] == pytest.approx(a.q[0], abs=0.05)


def test_mit_reply_holds_the_state_from_before_the_command():
    clock, a, twin, p = mit_rig("ak")
    play(p, twin, p.bringup(), clock)
    r = p.ranges[0]
    # at rest; a torque command's reply reports no velocity and no torque yet (before it applies)
    (reply,) = twin.handle(1, mit.pack_command(r, 0, 0, 0, 0, 5.0))
    rep = mit.unpack_reply("ak", r, reply[1])
    assert abs(rep.v) < 0.02 and abs(rep.t) < 0.01
    clock.t += 0.02
    (reply,) = twin.handle(1, mit.pack_command(r, 0, 0, 0, 0, 0.0))
    rep = mit.unpack_reply("ak", r, reply[1])
    assert rep.v > 0.1 and rep.t == pytest.approx(5.0, abs=0.01)  # the torque of the command before
    # special frames are answered too, with the state before: FD's reply still shows the torque,
    # FE's the old position (disabled, the joint is braked and stays where it is)
    (reply,) = twin.handle(1, mit.DISABLE)
    assert mit.unpack_reply("ak", r, reply[1]).t == pytest.approx(0.0, abs=0.01)  # (the last command's: 0)
    p_before = mit.unpack_reply("ak", r, reply[1]).p
    (reply,) = twin.handle(1, mit.SET_ZERO)
    assert mit.unpack_reply("ak", r, reply[1]).p == pytest.approx(p_before, abs=0.01)
    # AK motors stay silent for about a second after FE
    assert twin.handle(1, mit.pack_command(r, 0, 0, 0, 0, 0.0)) == []
    clock.t += 1.3
    (reply,) = twin.handle(1, mit.pack_command(r, 0, 0, 0, 0, 0.0))
    assert abs(mit.unpack_reply("ak", r, reply[1]).p) < 0.05


def test_mit_motors_send_nothing_on_their_own_and_ignore_commands_until_enabled():
    clock, a, twin, p = mit_rig("katz")
    r = p.ranges[0]
    for _ in range(100):
        clock.t += 0.01
        assert twin.tick() == []
    assert twin.frames_out == 0
    q0 = a.q.copy()
    for _ in range(20):
        twin.handle(1, mit.pack_command(r, 0, 0, 0, 0, 5.0))
        clock.t += 0.005
    twin.tick()
    assert np.allclose(a.q, q0)  # not enabled: no torque (and braked)


def test_katz_timeout_goes_limp_damiao_latches_commloss_until_cleared():
    clock, a, twin, p = mit_rig("katz", timeout_s=0.02)
    play(p, twin, p.bringup(), clock)
    mit_cycle(p, twin, clock, [1.0, 0.0])
    assert twin._device_torque(twin.motors[0], a.q, a.dq) == pytest.approx(1.0, abs=0.01)
    clock.t += 0.05
    twin.tick()
    assert twin.motors[0].limp and twin._device_torque(twin.motors[0], a.q, a.dq) == 0.0
    mit_cycle(p, twin, clock, [1.0, 0.0])  # the next command restores it
    assert twin._device_torque(twin.motors[0], a.q, a.dq) == pytest.approx(1.0, abs=0.01)

    clock, a, twin, p = mit_rig("damiao", timeout_s=0.02)
    play(p, twin, p.bringup(), clock)
    p.adopt_registers()
    mit_cycle(p, twin, clock, [1.0, 0.0])
    clock.t += 0.05
    twin.tick()
    mit_cycle(p, twin, clock, [1.0, 0.0])
    out = mit_cycle(p, twin, clock, [1.0, 0.0])
    assert out.drive_state == (DriveState.FAULT,) * 2 and out.fault == (DriveFault.COMM_LOSS,) * 2
    assert out.vendor_fault == (0xD, 0xD) and twin._device_torque(twin.motors[0], a.q, a.dq) == 0.0
    # latched: commands do not clear it; FB does (disabled), then FC enables again
    out = mit_cycle(p, twin, clock, [1.0, 0.0])
    assert out.fault[0] is DriveFault.COMM_LOSS
    send(p, twin, p.clear_fault_frames(), clock)
    assert p.state == [DriveState.DISABLED] * 2
    send(p, twin, p.enable_frames(), clock)
    assert p.state == [DriveState.ENABLED] * 2


def test_error_codes_and_temperatures_reach_the_controller():
    clock, a, twin, p = mit_rig("ak")
    play(p, twin, p.bringup(), clock)
    twin.temperature_motor[1] = 71.0
    twin.inject_fault(0, 2)
    mit_cycle(p, twin, clock, [0.0, 0.0])
    out = mit_cycle(p, twin, clock, [0.0, 0.0])
    assert out.drive_state[0] is DriveState.FAULT and out.fault[0] is DriveFault.OVER_CURRENT
    assert out.temperature_motor[1] == 71.0 and out.drive_state[1] is DriveState.ENABLED
    clock, a, twin, p = mit_rig("damiao")
    play(p, twin, p.bringup(), clock)
    twin.inject_fault(1, 0xB)
    mit_cycle(p, twin, clock, [0.0, 0.0])
    out = mit_cycle(p, twin, clock, [0.0, 0.0])
    assert out.fault[1] is DriveFault.OVER_TEMPERATURE and out.temperature_driver[0] == 35.0


def test_a_silent_mit_motor_is_missing_and_a_damiao_in_another_mode_is_refused():
    clock, a, twin, p = mit_rig("damiao")
    play(p, twin, p.bringup(), clock)
    twin.silent.add(1)
    mit_cycle(p, twin, clock, [0.0, 0.0])
    out = mit_cycle(p, twin, clock, [0.0, 0.0])
    assert out.joint_fresh == (True, False) and out.joint_status[1] is FrameVerdict.MISSING
    clock, a, twin, p = mit_rig("damiao")
    twin.motors[0].ctrl_mode = 3
    run = play(p, twin, p.bringup()[:1], clock)
    assert run.failed is None
    with pytest.raises(Exception, match=r"J1: DaMiao CTRL_MODE is 3, not 1 \(MIT\)"):
        p.adopt_registers()


def test_mit_direction_and_shutdown():
    clock, a, twin, p = mit_rig("ak", direction=-1)
    play(p, twin, p.bringup(), clock)
    q0 = a.q[0]
    for _ in range(30):
        out = mit_cycle(p, twin, clock, [0.5, 0.0])
    assert a.q[0] > q0 and out.q[0] == pytest.approx(a.q[0], abs=0.05)  # joint torque, joint sense
    run = play(p, twin, p.shutdown(), clock)
    assert run.failed is None and p.state == [DriveState.DISABLED] * 2 and not twin.motors[0].enabled


# --- ODrive -------------------------------------------------------------------------------------
def odrive_rig(version="0.6", timeout_s=0.05):
    clock, a = Clock(), arm()
    joints = [joint_from_dict({"name": f"J{k + 1}", "channel": "can1", "protocol": "odrive", "variant": version,
                               "command_id": k, "gear_ratio": 4.0, "timeout_s": timeout_s}) for k in range(2)]
    twin = OdriveAxes(joints, a, [0, 1], clock, phases_s=[0.0, 0.0004])
    return clock, a, twin, od.OdriveProtocol(joints)


def od_step(proto, twin, clock, frames=(), dt=0.001):
    """Frames to the drives, then time passes and what they streamed is fed with its time."""
    got = []
    for fid, data in frames:
        got += twin.handle(fid, data)
    clock.t += dt
    got += twin.tick()
    for fid, data, t in got:
        proto.feed(fid, data, t)
    return got


def od_play(proto, twin, steps, clock, limit_s=3.0):
    run = SequenceRunner(steps, proto.waiting_for, proto.keepalive_frames)
    t_end = clock.t + limit_s
    while not run.done and clock.t < t_end:
        od_step(proto, twin, clock, run.due(clock.t))
        run.poll(clock.t)
    return run


@pytest.mark.parametrize("version", ["0.6", "0.5"])
def test_odrive_bringup_waits_for_closed_loop_in_the_heartbeat(version):
    clock, a, twin, p = odrive_rig(version)
    run = od_play(p, twin, p.bringup(), clock)
    assert run.failed is None
    assert [ax.state for ax in twin.axes] == [od.AxisState.CLOSED_LOOP_CONTROL] * 2
    assert [ax.control_mode for ax in twin.axes] == [od.ControlMode.TORQUE_CONTROL] * 2
    q0 = a.q[0]
    for _ in range(50):
        p.begin_cycle(clock.t)
        out = p.finish(clock.t)
        od_step(p, twin, clock, p.command_frames([2.0, 0.0], True))
    assert out.all_fresh and out.drive_state == (DriveState.ENABLED,) * 2 and a.q[0] > q0 + 1e-3
    assert out.q[0] == pytest.approx(a.q[0], abs=1e-2)


def test_odrive_streams_at_its_own_rates():
    clock, a, twin, p = odrive_rig()
    got = []
    for _ in range(100):
        got += od_step(p, twin, clock, dt=0.01)  # one call per 10 ms: frames keep their own times
    hb = [t for fid, _, t in got if fid == od.arbitration_id(0, od.Cmd.HEARTBEAT)]
    est = [t for fid, _, t in got if fid == od.arbitration_id(1, od.Cmd.GET_ENCODER_ESTIMATES)]
    assert len(hb) == 11 and hb[1] - hb[0] == pytest.approx(0.1)
    assert len(est) == 1000 and est[0] == pytest.approx(0.0004)


def test_odrive_watchdog_idles_with_watchdog_expired_until_clear_errors():
    clock, a, twin, p = odrive_rig(timeout_s=0.05)
    od_play(p, twin, p.bringup(), clock)
    for _ in range(200):  # nothing sent for 200 ms
        od_step(p, twin, clock)
    p.begin_cycle(clock.t)
    out = p.finish(clock.t)
    assert twin.axes[0].state == od.AxisState.IDLE
    assert out.drive_state == (DriveState.FAULT,) * 2 and out.fault == (DriveFault.COMM_LOSS,) * 2
    assert out.vendor_fault[0] == od.OdriveError.WATCHDOG_TIMER_EXPIRED
    # closed loop is refused while the error is active
    od_step(p, twin, clock, [od.set_axis_state(0, od.AxisState.CLOSED_LOOP_CONTROL)])
    assert twin.axes[0].procedure_result == od.ProcedureResult.INVALID_STATE
    od_step(p, twin, clock, p.clear_fault_frames())
    for _ in range(120):
        od_step(p, twin, clock, p.keepalive_frames(clock.t))
    out = p.finish(clock.t)
    assert out.drive_state == (DriveState.DISABLED,) * 2 and out.fault == (DriveFault.NONE,) * 2
    run = od_play(p, twin, p.bringup(), clock)
    assert run.failed is None


def test_a_silent_odrive_goes_stale_and_bringup_names_it():
    clock, a, twin, p = odrive_rig()
    od_play(p, twin, p.bringup(), clock)
    twin.silent.add(1)
    for _ in range(5):
        od_step(p, twin, clock, p.command_frames([0.0, 0.0], True))
    out = p.finish(clock.t)
    assert out.joint_fresh == (True, False) and out.joint_status[1] is FrameVerdict.STALE
    assert out.age_s[1] > 0.0025
    clock, a, twin, p = odrive_rig()
    twin.silent.add(0)
    run = od_play(p, twin, p.bringup(), clock)
    assert run.failed == "heartbeat and encoder estimates from every axis: J1 not present within 0.5 s"


def test_odrive_estop_and_injected_errors_are_faults():
    clock, a, twin, p = odrive_rig()
    od_play(p, twin, p.bringup(), clock)
    twin.inject_error(1, od.OdriveError.MOTOR_OVER_TEMP)
    od_step(p, twin, clock, [od.estop(0)], dt=0.11)
    out = p.finish(clock.t)
    assert out.fault == (DriveFault.ESTOP, DriveFault.OVER_TEMPERATURE)
    assert not math.isnan(out.q[0])
