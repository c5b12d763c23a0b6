"""``hil sim --protocol mit|odrive``'s serve loop (sim_target/drive_server.py), in-process.

The controller's side is the real codec (drivers.mit.MitProtocol, drivers.odrive.OdriveProtocol,
their bring-up played by SequenceRunner) on the project's in-process bus; the server's turns are
called by hand on the lockstep clock, stepped a period at a time, so every count and every
reaction is exact: replies and streams, each drive's timeout reaction, and each scripted fault
seen by the controller as the drive would cause it.
"""
import threading
import time

import pytest
from drive_rig import Host, drive_config

from drivers import mit, odrive as od
from drivers.drive_protocol import DriveFault, DriveState, FrameVerdict, SequenceRunner, Until
from drivers.drive_set import make_protocol
from hil.errors import ConfigError
from sim_target.cli import drive_server
from sim_target.drive_server import open_device_buses, receive_ids
from sim_target.drive_faults import DriveFaultInjector, DriveFaultSpec, parse_drive_faults, parse_fault_option

OK, MISSING, STALE = FrameVerdict.OK, FrameVerdict.MISSING, FrameVerdict.STALE
# An ODrive's bring-up feeds its watchdog with zero-torque commands until the heartbeat says closed
# loop (up to 100 ms: here 100 polls a period apart): they count among its cycles.
ODRIVE_UP = 150


class Rig:
    """A [[joint]] config's drives behind DriveServer, the controller's protocol on the other end."""

    def __init__(self, protocol, variant, faults=(), clock="lockstep", **kw):
        self.cfg = drive_config(protocol, variant, **kw)
        self.channel = self.cfg.joints[0].channel
        self.said = []
        self.dev = open_device_buses(self.cfg.joints, "inproc")
        self.server = drive_server(self.cfg, self.dev, faults, say=self.said.append, clock=clock)
        self.proto = make_protocol(self.cfg.joints)
        self.host = Host(self.proto, self.channel)
        self.verdicts = []

    @property
    def t(self):
        return self.server.twins.t

    def step(self, frames=(), periods=1):
        """The frames sent, the server's turn, its answers fed back; then the clock moves on."""
        self.host.send(frames)
        self.server.turn()
        self.verdicts = self.host.read(self.t)
        self.server.twins.advance(periods)
        return self.verdicts

    def bringup(self, limit=3000):
        run = SequenceRunner(self.proto.bringup(), self.proto.waiting_for, self.proto.keepalive_frames)
        for _ in range(limit):
            if run.done:
                break
            self.step(run.due(self.t))
            run.poll(self.t)
        assert run.done and run.failed is None, run.failed
        if hasattr(self.proto, "adopt_registers"):
            self.proto.adopt_registers()

    def cycle(self, tau=(0.0, 0.0), on=True):
        """One loop cycle: the feedback judged, then this cycle's torques sent."""
        rep = self.proto.finish(self.t)
        self.step(self.proto.command_frames(list(tau), on))
        return rep

    def close(self):
        self.host.close()
        for b in self.dev.values():
            b.shutdown()


@pytest.fixture
def rigs():
    made = []

    def make(*a, **kw):
        r = Rig(*a, **kw)
        made.append(r)
        return r

    yield make
    for r in made:
        r.close()


@pytest.mark.parametrize("variant", ["ak", "katz", "damiao"])
def test_mit_motors_answer_every_command_once_and_enable(rigs, variant):
    r = rigs("mit", variant)
    r.bringup()
    for _ in range(20):
        rep = r.cycle((30.0, 0.5))
    assert rep.all_fresh and rep.missing == 0 and rep.rejected == 0
    assert rep.drive_state == (DriveState.ENABLED, DriveState.ENABLED)
    assert rep.dq[0] > 0.0  # 30 N m lifts the shoulder against gravity's ~12
    # one answer per frame, nothing unsolicited
    n_sent = r.server.frames_in
    n_dam = 8 if variant == "damiao" else 0  # the register reads, answered too
    assert r.server.frames_out == n_sent and n_sent >= 2 * 21 + n_dam
    assert r.server.reactions == [] and r.said == []


def test_mit_receive_filters_are_the_command_ids_and_damiao_registers():
    cfg = drive_config("mit", "damiao")
    assert receive_ids(cfg.joints, cfg.joints[0].channel) == (1, 2, mit.DAMIAO_REGISTER_ID)
    cfg = drive_config("odrive", "0.6")
    ids = receive_ids(cfg.joints, cfg.joints[0].channel)
    assert od.arbitration_id(1, od.Cmd.SET_INPUT_TORQUE) in ids and len(ids) == 2 * len(od.Cmd)


def test_odrive_streams_on_its_own_schedule_and_closes_the_loop(rigs):
    r = rigs("odrive", "0.6")
    r.bringup()
    before = len(r.host.received)
    for _ in range(200):  # 200 ms
        rep = r.cycle((1.0, 0.2))
    got = r.host.received[before:]
    est = [m for m in got if m.arbitration_id & 0x1F == od.Cmd.GET_ENCODER_ESTIMATES]
    hb = [m for m in got if m.arbitration_id & 0x1F == od.Cmd.HEARTBEAT]
    assert len(est) == 2 * 200 and len(hb) == 2 * 2  # 1 ms estimates, 100 ms heartbeats, per axis
    assert rep.all_fresh and rep.drive_state == (DriveState.ENABLED, DriveState.ENABLED)
    assert od.decode_heartbeat(bytes(hb[-1].data)).axis_state == od.AxisState.CLOSED_LOOP_CONTROL


@pytest.mark.parametrize("variant,state,code", [("ak", "limp", 0), ("katz", "limp", 0), ("damiao", "commloss", 0xD)])
def test_mit_timeout_reaction_when_commands_stop(rigs, variant, state, code):
    r = rigs("mit", variant, timeout_s=0.02)
    r.bringup()
    for _ in range(10):
        r.cycle((1.0, 0.0))
    t_last = r.t - 0.001
    r.server.twins.advance(25)  # the controller stops for 25 ms
    r.server.turn()
    assert [x["state"] for x in r.server.summary()["joints"]] == [state, state]
    reacted = r.server.reactions
    assert [x["joint"] for x in reacted] == ["shoulder", "elbow"] and {x["reaction"] for x in reacted} == {state}
    assert all(x["detected_s"] - x["last_command_s"] > 0.02 for x in reacted)
    assert reacted[0]["last_command_s"] == pytest.approx(t_last)
    assert len(r.said) == 2 and "no command for" in r.said[0]
    r.cycle((1.0, 0.0))
    rep = r.cycle((1.0, 0.0))
    if variant == "damiao":  # latched: the controller sees CommLoss until FB or enable
        assert rep.drive_state == (DriveState.FAULT, DriveState.FAULT)
        assert rep.fault == (DriveFault.COMM_LOSS,) * 2 and rep.vendor_fault == (0xD, 0xD)
    else:  # Katz/AK: limp until the next command, which restores the gains
        assert [x["state"] for x in r.server.summary()["joints"]] == ["enabled", "enabled"]
    assert len(r.server.reactions) == 2  # told once


@pytest.mark.parametrize("variant", ["0.6", "0.5"])
def test_odrive_watchdog_goes_idle_with_watchdog_timer_expired(rigs, variant):
    r = rigs("odrive", variant, timeout_s=0.05)
    r.bringup()
    for _ in range(20):
        r.cycle((0.5, 0.0))
    r.server.twins.advance(60)
    r.server.turn()
    bit = int(od.OdriveError.WATCHDOG_TIMER_EXPIRED if variant == "0.6" else od.AxisError05.WATCHDOG_TIMER_EXPIRED)
    joints = r.server.summary()["joints"]
    assert [j["state"] for j in joints] == ["idle", "idle"] and all(j["code"] & bit for j in joints)
    assert [x["reaction"] for x in r.server.reactions] == ["idle", "idle"]
    for _ in range(150):  # the next heartbeat says so
        rep = r.cycle((0.5, 0.0))
    assert rep.drive_state == (DriveState.FAULT, DriveState.FAULT) and rep.fault == (DriveFault.COMM_LOSS,) * 2
    assert all(v & bit for v in rep.vendor_fault)


def test_silent_joint_from_a_cycle_of_its_commands(rigs):
    faults = parse_drive_faults([{"kind": "silent", "joints": ["elbow"], "start_cycle": 20}])
    r = rigs("mit", "ak", faults)
    r.bringup()  # the zero-torque command is the elbow's first; the enable is a special frame
    reps = [r.cycle() for _ in range(30)]
    # cycle i sends the elbow's command 2 + i; command 20 (i = 18) gets no answer, judged in i = 19
    assert [x.joint_status[1] for x in reps] == [OK] * 19 + [MISSING] * 11
    assert all(x.joint_status[0] is OK for x in reps)
    assert r.server.summary()["faults_injected"] == {"silent": 12}  # (the last one not judged yet)


def test_drop_odrive_heartbeats_goes_stale_delay_mit_reply_is_one_cycle_late(rigs):
    faults = parse_drive_faults([{"kind": "drop", "joints": ["shoulder"], "frames": ["heartbeat"], "start_cycle": ODRIVE_UP + 5}])
    r = rigs("odrive", "0.6", faults)
    r.bringup()
    assert r.server.faults.cycles[0] < ODRIVE_UP
    reps = [r.cycle() for _ in range(400)]
    assert reps[-1].joint_status == (STALE, OK)  # no heartbeat for longer than 0.35 s

    faults = parse_drive_faults([{"kind": "delay", "joints": ["shoulder"], "start_cycle": 10, "cycles": 1}])
    r = rigs("mit", "katz", faults)
    r.bringup()
    reps = [r.cycle() for _ in range(15)]
    k = next(i for i, x in enumerate(reps) if x.joint_status[0] is not OK)
    assert reps[k].joint_status == (MISSING, OK)
    # the held reply comes before the next command's own, which is then one too many
    assert reps[k + 1].joint_status == (OK, OK) and reps[k + 1].rejected == 1
    assert all(x.joint_status == (OK, OK) and x.rejected == 0 for x in reps[k + 2:])


def test_corrupt_values_mit_position_and_motor_id_odrive_nan(rigs):
    faults = parse_drive_faults([
        {"kind": "corrupt", "joints": ["shoulder"], "field": "position", "value": 1.0, "start_cycle": 5, "cycles": 2},
        {"kind": "corrupt", "joints": ["elbow"], "field": "motor_id", "start_cycle": 5, "cycles": 2}])
    r = rigs("mit", "ak", faults)
    r.bringup()
    reps = [r.cycle() for _ in range(10)]
    bad = [i for i, x in enumerate(reps) if x.joint_status[1] is not OK]
    assert len(bad) == 2 and all(reps[i].joint_status[1] is MISSING and reps[i].rejected == 1 for i in bad)
    assert [round(reps[i].q[0], 3) for i in bad] == [1.0, 1.0]  # a wrong value: taken as it came
    assert abs(reps[-1].q[0] - r.cfg.robot.q_init_rad[0]) < 0.01

    faults = parse_drive_faults([{"kind": "corrupt", "joints": ["elbow"], "field": "position",
                                  "start_cycle": ODRIVE_UP + 5}])
    r = rigs("odrive", "0.6", faults)
    r.bringup()
    for _ in range(ODRIVE_UP):
        rep = r.cycle()
        if rep.joint_status[1] is not OK:
            break
    assert FrameVerdict.BAD_VALUE in r.verdicts and rep.joint_status == (OK, STALE) and rep.rejected >= 1


def test_fault_codes_ak_while_the_window_lasts_odrive_latched_until_clear_errors(rigs):
    faults = parse_drive_faults([{"kind": "fault_code", "joints": ["elbow"], "code": 2, "start_cycle": 10,
                                  "cycles": 5}])
    r = rigs("mit", "ak", faults)
    r.bringup()
    reps = [r.cycle((0.0, 1.0)) for _ in range(20)]
    faulted = [i for i, x in enumerate(reps) if x.drive_state[1] is DriveState.FAULT]
    assert faulted and all(reps[i].fault[1] is DriveFault.OVER_CURRENT and reps[i].vendor_fault[1] == 2
                           for i in faulted)
    assert reps[-1].vendor_fault == (0, 0)
    assert [s for s in r.said if "fault injected" in s] == [
        "fault injected: joint elbow (mit ak) reports code 0x2", "fault injected: joint elbow (mit ak) fault code cleared"]

    faults = parse_drive_faults([{"kind": "fault_code", "joints": ["shoulder"], "code": 0x1000,
                                  "start_cycle": ODRIVE_UP + 10, "cycles": 1}])
    r = rigs("odrive", "0.6", faults)
    r.bringup()
    reps = [r.cycle() for _ in range(250)]
    assert reps[-1].drive_state == (DriveState.FAULT, DriveState.ENABLED)
    assert reps[-1].fault[0] is DriveFault.OVER_CURRENT and reps[-1].vendor_fault[0] == 0x1000
    r.step(r.proto.clear_fault_frames())
    for _ in range(120):
        rep = r.cycle()
    assert rep.drive_state == (DriveState.DISABLED, DriveState.ENABLED) and rep.vendor_fault == (0, 0)


def test_realtime_serve_loop_answers_a_controller_in_another_thread():
    cfg = drive_config("mit", "damiao")
    dev = open_device_buses(cfg.joints, "inproc")
    server = drive_server(cfg, dev, say=lambda _t: None)
    proto = make_protocol(cfg.joints)
    host = Host(proto, cfg.joints[0].channel)
    stop = threading.Event()
    th = threading.Thread(target=server.serve, args=(stop,), daemon=True)
    th.start()
    try:
        run = SequenceRunner(proto.bringup(), proto.waiting_for, proto.keepalive_frames)
        t_end = time.monotonic() + 30.0  # (a bound on a failure only)
        while not run.done and time.monotonic() < t_end:
            host.send(run.due(time.time()))
            time.sleep(0.002)
            host.read(time.time())
            run.poll(time.time())
        assert run.done and run.failed is None, run.failed
    finally:
        stop.set()
        th.join(10)
        host.close()
        for b in dev.values():
            b.shutdown()
    assert not th.is_alive()
    assert proto.state == [DriveState.ENABLED] * 2 and server.summary()["frames_out"] >= 12


# --- the script -----------------------------------------------------------------------------------
def test_drive_fault_scripts_refuse_bad_input_naming_what_is_allowed():
    cfg = drive_config("mit", "katz")
    with pytest.raises(ConfigError, match="allowed kinds for"):
        DriveFaultSpec("babble", start_cycle=1)
    with pytest.raises(ConfigError, match="exactly one of start_cycle"):
        DriveFaultSpec("drop")
    with pytest.raises(ConfigError, match="give code"):
        DriveFaultSpec("fault_code", start_cycle=1)
    with pytest.raises(ConfigError, match="frames applies to 'drop' and 'delay'"):
        DriveFaultSpec("silent", frames=("reply",), start_cycle=1)
    with pytest.raises(ConfigError, match="Katz motor's reply has no error code"):
        DriveFaultInjector([DriveFaultSpec("fault_code", code=2, start_cycle=1)], cfg.joints)
    with pytest.raises(ConfigError, match="joint 'wrist' is not a"):
        DriveFaultInjector([DriveFaultSpec("drop", joints=("wrist",), start_cycle=1)], cfg.joints)
    with pytest.raises(ConfigError, match=r"a mit drive sends \['reply'\]"):
        DriveFaultInjector([DriveFaultSpec("drop", frames=("heartbeat",), start_cycle=1)], cfg.joints)
    ak = drive_config("mit", "ak").joints
    with pytest.raises(ConfigError, match="allowed are 0x1..0x6"):
        DriveFaultInjector([DriveFaultSpec("fault_code", code=0xD, start_cycle=1)], ak)
    odr = drive_config("odrive", "0.6").joints
    with pytest.raises(ConfigError, match="field 'motor_id'; allowed are"):
        DriveFaultInjector([DriveFaultSpec("corrupt", field="motor_id", start_cycle=1)], odr)
    with pytest.raises(ConfigError, match="unknown key"):
        parse_drive_faults([{"kind": "drop", "start_cycle": 1, "babble_id": 3}])


def test_fault_option_of_the_command_line():
    assert parse_fault_option("kind=silent,joints=shoulder+elbow,start_cycle=500") == {
        "kind": "silent", "joints": ["shoulder", "elbow"], "start_cycle": 500}
    assert parse_fault_option("kind=fault_code,code=0xB,start_s=1.5") == {"kind": "fault_code", "code": 11,
                                                                         "start_s": 1.5}
    with pytest.raises(ConfigError, match="is not KEY=VALUE"):
        parse_fault_option("kind=silent,elbow")
    with pytest.raises(ConfigError, match="is not a number"):
        parse_fault_option("kind=drop,start_cycle=soon")


class RecordingBus:
    """A device-side bus that records how long each blocking read was asked to wait."""

    def __init__(self, bus):
        self.bus = bus
        self.timeouts = []

    def recv(self, timeout=None):
        self.timeouts.append(timeout)
        return None

    def __getattr__(self, name):
        return getattr(self.bus, name)


@pytest.mark.parametrize("protocol,variant", [("mit", "ak"), ("odrive", "0.6")])
def test_the_serve_loop_blocks_until_the_next_thing_a_drive_does(rigs, protocol, variant):
    """Never a zero wait (no spinning): at most MAX_WAIT_S, or until the next stream frame or
    command timeout falls due (and just past it)."""
    from sim_target.drive_server import EVENT_SLACK_S, MAX_WAIT_S

    r = rigs(protocol, variant, timeout_s=0.02)
    (channel,) = r.server.buses
    rec = RecordingBus(r.server.buses[channel])
    r.server.buses[channel] = rec
    r.server.turn()
    r.server.wait()
    if protocol == "mit":  # disabled: nothing happens until a frame comes
        assert rec.timeouts == [MAX_WAIT_S]
    else:  # streams from t = 0 every 1 ms: the next one is 1 ms after the present (lockstep t = 0)
        assert rec.timeouts == [pytest.approx(0.001 + EVENT_SLACK_S)]
    r.server.buses[channel] = rec.bus
    r.bringup()
    for _ in range(5):
        r.cycle()
    r.server.buses[channel] = rec
    rec.timeouts.clear()
    r.server.turn()
    r.server.wait()
    if protocol == "mit":  # enabled: until its command timeout expires
        last = min(x["last_command_s"] for x in r.server.twins.joint_report())
        assert rec.timeouts == [pytest.approx(last + 0.02 - r.t + EVENT_SLACK_S)]
    else:
        assert 0 < rec.timeouts[0] <= 0.001 + EVENT_SLACK_S + 1e-12


def test_odrive_presence_needs_frames_heard_since_the_bring_up_began():
    """A socket's backlog (frames queued before the bring-up; a full receive buffer drops the
    newest) is no proof that an axis is there now: PRESENT waits for frames from then on, so
    that the start-up's first judgement is not of samples seconds old (stale, as seen on vcan)."""
    cfg = drive_config("odrive", "0.6")
    p = make_protocol(cfg.joints)
    for k in (0, 1):
        p.feed(od.arbitration_id(k, od.Cmd.HEARTBEAT), od.encode_heartbeat(od.Heartbeat(0, 1, 0, False)), 0.0)
        p.feed(od.arbitration_id(k, od.Cmd.GET_ENCODER_ESTIMATES), od.encode_pair(0.1, 0.0), 0.0)
    assert p.waiting_for(Until.PRESENT, 1.0) == ["shoulder", "elbow"]
    for k in (0, 1):
        p.feed(od.arbitration_id(k, od.Cmd.GET_ENCODER_ESTIMATES), od.encode_pair(0.1, 0.0), 1.001)
    assert p.waiting_for(Until.PRESENT, 1.0) == ["shoulder", "elbow"]  # and a heartbeat
    for k in (0, 1):
        p.feed(od.arbitration_id(k, od.Cmd.HEARTBEAT), od.encode_heartbeat(od.Heartbeat(0, 1, 0, False)), 1.05)
    assert p.waiting_for(Until.PRESENT, 1.0) == []
