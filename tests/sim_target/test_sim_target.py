"""The simulated drives: state machine, watchdog, lockstep replies, the wall."""
import can
import numpy as np
import pytest

from control.model import planar_chain
from drivers.protocol import (
    ID_FT_FORCE,
    ID_HEARTBEAT,
    ID_JOINT_STATE,
    ID_NMT,
    ID_SYNC,
    ID_TORQUE,
    DriveState,
    NmtCommand,
    Protocol,
    TorqueMode,
)
from sim_target.plant import Plant, WallSpec
from sim_target.target import FAULT_WATCHDOG, SimSpec, SimTarget

PERIOD = 1e-3


def frame(fid, data):
    return can.Message(arbitration_id=fid, data=data, is_extended_id=False)


class Master:
    """The controller's side, reduced to frames."""

    def __init__(self, target, proto):
        self.t, self.p = target, proto
        self.counters = {}

    def c(self, fid):
        self.counters[fid] = (self.counters.get(fid, -1) + 1) % 16
        return self.counters[fid]

    def sync(self):
        return self.t.handle(frame(ID_SYNC, self.p.encode_sync(self.c(ID_SYNC))))

    def nmt(self, cmd):
        return self.t.handle(frame(ID_NMT, self.p.encode_nmt(self.c(ID_NMT), cmd, 0)))

    def torque(self, j, tau):
        fid = ID_TORQUE + j + 1
        return self.t.handle(frame(fid, self.p.encode_torque(j, self.c(fid), tau, TorqueMode.TORQUE)))


@pytest.fixture
def rig():
    proto = Protocol(2)
    model = planar_chain([0.5, 0.4], [2.0, 1.5], gravity=(0, 0, -9.81))  # horizontal: no sag
    target = SimTarget(model, proto, PERIOD, [0.3, 1.2], SimSpec(watchdog_s=0.020))
    return Master(target, proto), target, proto


def test_sync_replies_with_every_joint_and_one_ft_sample(rig):
    m, target, proto = rig
    replies = m.sync()
    ids = [r.arbitration_id for r in replies]
    assert ids[:4] == [ID_JOINT_STATE + 1, ID_JOINT_STATE + 2, ID_FT_FORCE, ID_FT_FORCE + 1]
    f = proto.decode(ID_FT_FORCE, replies[2].data)
    t = proto.decode(ID_FT_FORCE + 1, replies[3].data)
    assert f.counter == t.counter  # the two halves of one sample share the sample counter
    q = proto.decode(ID_JOINT_STATE + 1, replies[0].data).signals["Position"]
    assert q == pytest.approx(0.3, abs=1e-6)
    assert target.syncs == 1 and target.plant.t == pytest.approx(PERIOD)


def test_drives_apply_torque_only_when_enabled(rig):
    m, target, _ = rig
    m.torque(0, 5.0)
    m.sync()
    assert np.all(target.plant.dq == 0.0)  # disabled: the command is ignored
    hb = m.nmt(NmtCommand.ENABLE)
    assert [h.arbitration_id for h in hb] == [ID_HEARTBEAT + 1, ID_HEARTBEAT + 2]
    assert all(d.state is DriveState.ENABLED for d in target.drives)
    m.torque(0, 5.0)
    m.sync()
    assert target.plant.dq[0] > 0.0


def test_watchdog_removes_torque_and_latches_until_reset(rig):
    m, target, proto = rig
    m.nmt(NmtCommand.ENABLE)
    for j in range(2):
        m.torque(j, 2.0)
    n_sync = 0
    while target.drives[0].state is DriveState.ENABLED:
        m.sync()
        n_sync += 1
        assert n_sync < 100
    # Faulted within the watchdog time plus one cycle of the last command.
    assert n_sync * PERIOD <= 0.020 + 2 * PERIOD
    assert target.drives[0].fault_code == FAULT_WATCHDOG
    assert target.drives[0].applied_torque(100.0) == 0.0
    m.torque(0, 2.0)  # a late command does not revive the drive
    m.sync()
    assert target.drives[0].state is DriveState.FAULT
    m.nmt(NmtCommand.ENABLE)  # enabling a faulted drive does nothing
    assert target.drives[0].state is DriveState.FAULT
    m.nmt(NmtCommand.RESET_FAULT)
    assert target.drives[0].state is DriveState.DISABLED
    m.nmt(NmtCommand.ENABLE)
    assert target.drives[0].state is DriveState.ENABLED


def test_bad_crc_and_repeated_counter_are_rejected_by_the_drive(rig):
    m, target, proto = rig
    m.nmt(NmtCommand.ENABLE)
    data = bytearray(proto.encode_torque(0, 0, 3.0, TorqueMode.TORQUE))
    data[2] ^= 0xFF
    target.handle(frame(ID_TORQUE + 1, bytes(data)))
    assert target.rejected_frames == 1 and target.drives[0].torque_cmd == 0.0
    good = proto.encode_torque(0, 1, 3.0, TorqueMode.TORQUE)
    target.handle(frame(ID_TORQUE + 1, good))
    target.handle(frame(ID_TORQUE + 1, good))  # the same counter again
    assert target.rejected_frames == 2 and target.drives[0].torque_cmd == 3.0


def test_wall_pushes_back_as_a_spring_damper_and_never_pulls():
    model = planar_chain([0.5, 0.4], [2.0, 1.5], gravity=(0, 0, 0))
    plant = Plant(model, [0.0, 0.0], WallSpec(x_m=0.85, stiffness_n_m=5000, damping_n_s_m=20), 4)
    f = plant.contact_force(np.array([0.9, 0.0]), np.array([0.0, 0.0]))
    np.testing.assert_allclose(f, [-250.0, 0.0, 0.0])
    f = plant.contact_force(np.array([0.9, 0.0]), np.array([0.5, 0.0]))
    np.testing.assert_allclose(f, [-260.0, 0.0, 0.0])
    assert np.all(plant.contact_force(np.array([0.9, 0.0]), np.array([-100.0, 0.0])) == 0.0)
    assert np.all(plant.contact_force(np.array([0.8, 0.0]), np.array([1.0, 0.0])) == 0.0)


def test_free_arm_falls_as_aba_predicts():
    model = planar_chain([0.5, 0.4], [2.0, 1.5], gravity=(0, -9.81, 0))
    plant = Plant(model, [0.0, 0.0], WallSpec(), substeps=10)
    ddq0 = model.forward_dynamics(np.zeros(2), np.zeros(2), np.zeros(2))
    plant.step(np.zeros(2), 1e-3)
    # After one short step from rest, dq ≈ ddq0 · t (semi-implicit Euler, error O(t²)).
    np.testing.assert_allclose(plant.dq, ddq0 * 1e-3, rtol=2e-3)
    assert ddq0[0] < 0  # it falls


# --- through the controller's codec: watchdog, FD, realtime, version, a full TX queue -------------
import errno  # noqa: E402

from sim_rig import CodecMaster  # noqa: E402

from drivers.e2e import E2EStatus  # noqa: E402
from drivers.replies import check_protocol_versions  # noqa: E402
from hil.errors import StartupError  # noqa: E402


def horizontal_target(fd=False, **kw):
    model = planar_chain([0.5, 0.4], [2.0, 1.5], gravity=(0, 0, -9.81))
    return SimTarget(model, Protocol(2), PERIOD, [0.3, 1.2], SimSpec(fd=fd, **kw))


@pytest.mark.parametrize("fd", [False, True], ids=["classic", "fd"])
def test_watchdog_zero_torque_within_watchdog_plus_one_cycle_and_until_reset(fd):
    target = horizontal_target(fd, watchdog_s=0.020)
    m = CodecMaster(target, fd)
    m.nmt(NmtCommand.ENABLE)
    for _ in range(10):
        m.cycle([2.0, 1.0])
    t_last = target.plant.t  # the last command came just now
    torque_on_at = []
    for _ in range(60):
        t_step = target.plant.t  # the plant steps from here under the torque the drives apply
        r = m.cycle()  # SYNC only: no more torque commands
        on = any(d.applied_torque(100.0) != 0.0 for d in target.drives)
        torque_on_at.append((t_step, on, r.drive_state))
    off_t = next(t for t, on, _ in torque_on_at if not on)
    assert off_t - t_last <= 0.020 + PERIOD + 1e-9
    # The drives' own account of it (what `hil sim --json` reports as watchdog_trips).
    assert sorted(j for j, _c, _t in target.watchdog_trips) == [0, 1]
    for _j, t_cmd, t_trip in target.watchdog_trips:
        assert t_cmd == pytest.approx(t_last) and 0.020 < t_trip - t_cmd <= 0.020 + PERIOD + 1e-9
    assert all(not on for t, on, _ in torque_on_at if t >= off_t)  # and it stays off
    # The controller sees the fault in the drive state of the very replies.
    assert torque_on_at[-1][2] == (DriveState.FAULT, DriveState.FAULT)
    m.cycle([2.0, 1.0])  # commands do not revive it
    assert all(d.applied_torque(100.0) == 0.0 for d in target.drives)
    r = m.nmt(NmtCommand.RESET_FAULT)
    assert [h.state for h in r.heartbeats] == [DriveState.DISABLED] * 2 and r.heartbeats[0].fault_code == 0
    m.nmt(NmtCommand.ENABLE)
    m.cycle([2.0, 1.0])
    assert target.drives[0].applied_torque(100.0) == 2.0


def test_fd_target_replies_with_packed_frames_and_takes_packed_torques():
    target = horizontal_target(fd=True, torque_limit_nm=(1.5, 100.0))
    m = CodecMaster(target, True)
    r = m.cycle()
    ids = [ID_JOINT_STATE + 8, ID_FT_FORCE + 2]
    assert r.all_fresh and r.q == pytest.approx([0.3, 1.2], abs=1e-6)
    assert m.codec.expected_reply_ids() == set(ids)
    m.nmt(NmtCommand.ENABLE)
    m.cycle([5.0, -1.0])
    assert [d.torque_cmd for d in target.drives] == pytest.approx([5.0, -1.0])
    assert target.drives[0].applied_torque(target.torque_limits[0]) == 1.5  # the drive's limit


def test_reply_counters_are_the_sync_counter():
    target = horizontal_target()
    for k in range(20):
        replies = target.handle(frame(ID_SYNC, target.protocol.encode_sync(k % 16)))
        assert {target.protocol.decode(r.arbitration_id, r.data).counter
                for r in replies if r.arbitration_id < ID_HEARTBEAT} == {k % 16}


def test_realtime_mode_follows_the_clock_and_the_watchdog_trips_without_syncs():
    clock = {"t": 100.0}
    model = planar_chain([0.5, 0.4], [2.0, 1.5], gravity=(0, -9.81, 0))
    target = SimTarget(model, Protocol(2), PERIOD, [0.0, 0.0], SimSpec(mode="realtime"), clock=lambda: clock["t"])
    m = Master(target, target.protocol)
    m.sync()
    assert target.plant.t == 0.0
    clock["t"] += 0.0105
    m.sync()
    assert target.plant.t == pytest.approx(0.010)  # whole periods up to the wall clock
    assert np.all(target.plant.dq == 0.0) and np.all(target.plant.q == 0.0)  # held by its brakes
    m.nmt(NmtCommand.ENABLE)
    m.torque(0, 1.0)
    clock["t"] += 0.1
    beats = target.tick()  # no SYNC: the plant still advances and the watchdog trips
    assert target.plant.t == pytest.approx(0.110) and target.drives[0].state is DriveState.FAULT
    assert [b.arbitration_id for b in beats] == [ID_HEARTBEAT + 1, ID_HEARTBEAT + 2]
    with pytest.raises(ValueError, match="mode"):
        SimSpec(mode="fast")


def test_drives_of_another_protocol_version_are_refused_at_startup():
    target = horizontal_target(protocol_version=2)
    m = CodecMaster(target, False)
    r = m.nmt(NmtCommand.DISABLE)
    with pytest.raises(StartupError, match="joint 1: protocol version 2; joint 2: protocol version 2"):
        check_protocol_versions(r.heartbeats, 2)


class FullQueueBus(can.BusABC):
    def __init__(self, inbox):
        super().__init__(channel="full")
        self.inbox = list(inbox)

    def send(self, msg, timeout=None):
        raise OSError(errno.ENOBUFS, "No buffer space available")

    def _recv_internal(self, timeout):
        return (self.inbox.pop(0) if self.inbox else None), False


def test_target_counts_a_full_tx_queue_and_keeps_serving():
    target = horizontal_target()
    p = target.protocol
    bus = FullQueueBus([frame(ID_SYNC, p.encode_sync(k)) for k in range(3)])
    assert target.serve(bus) == 3 and target.syncs == 3
    assert target.sender.queue_full == 3 * 4 + 2  # 2 states + 2 F/T halves a SYNC, 2 heartbeats
    assert target.sender.sent == 0


def test_payload_weight_reaches_the_controller_through_the_ft_frames():
    model = planar_chain([0.5, 0.4], [2.0, 1.5], gravity=(0, -9.81, 0))
    target = SimTarget(model, Protocol(2), PERIOD, [0.0, 0.0], SimSpec(payload_kg=2.0))
    m = CodecMaster(target, False)
    r = m.cycle()
    assert r.ft_fresh and r.f_int[1] < 0 and E2EStatus.OK is r.ft_status


def test_disabled_drives_hold_their_joints_with_brakes_unless_brakes_are_off():
    model = planar_chain([0.5, 0.4], [2.0, 1.5], gravity=(0, -9.81, 0))
    held = SimTarget(model, Protocol(2), PERIOD, [0.0, 0.0], SimSpec())
    free = SimTarget(planar_chain([0.5, 0.4], [2.0, 1.5], gravity=(0, -9.81, 0)), Protocol(2), PERIOD,
                     [0.0, 0.0], SimSpec(brakes=False))
    for target in (held, free):
        m = Master(target, target.protocol)
        for _ in range(20):
            m.sync()
    assert np.all(held.plant.q == 0.0) and np.all(held.plant.dq == 0.0)
    assert free.plant.dq[0] < 0  # without brakes the disabled arm falls
    # One enabled drive, one faulted: the faulted joint stays locked, the other moves.
    m = Master(held, held.protocol)
    m.nmt(NmtCommand.ENABLE)
    held.drives[1].trip(1)
    for _ in range(10):
        m.torque(0, 0.0)
        m.sync()
    assert held.plant.dq[1] == 0.0 and held.plant.q[1] == 0.0 and held.plant.dq[0] < 0


def test_warm_up_leaves_the_plant_exactly_as_it_was():
    from drivers.protocol import Protocol
    from sim_target.models import build_sim_model
    from sim_target.target import SimSpec, SimTarget

    model = build_sim_model("planar2", "vertical", None, None)
    t = SimTarget(model, Protocol(2), 0.004, np.radians([10.0, 80.0]), SimSpec())
    t.plant.dq = np.array([0.3, -0.2])
    before = (t.plant.q.copy(), t.plant.dq.copy(), t.plant.t)
    t.warm_up(20)
    np.testing.assert_array_equal(t.plant.q, before[0])
    np.testing.assert_array_equal(t.plant.dq, before[1])
    assert t.plant.t == before[2] and t.syncs == 0


def test_watchdog_arms_on_the_first_torque_command_after_enable(rig):
    """An enabled drive that has applied no torque has none to remove: a controller slow between
    ENABLE and its first cycle does not trip it. The first torque-applying command arms it; from
    then on any valid command feeds it, and DISABLE and RESET_FAULT disarm it."""
    m, target, _ = rig
    m.nmt(NmtCommand.ENABLE)
    for _ in range(50):  # 0.05 s with the drives enabled and no command: no trip
        m.sync()
    assert all(d.state is DriveState.ENABLED and not d.armed for d in target.drives)
    fid = ID_TORQUE + 1
    target.handle(frame(fid, m.p.encode_torque(0, m.c(fid), 0.0, TorqueMode.OFF)))
    for _ in range(30):  # a zero-torque (mode OFF) command applies nothing: still not armed
        m.sync()
    assert target.drives[0].state is DriveState.ENABLED and not target.drives[0].armed
    m.torque(0, 1.0)  # the first torque command: armed, and the watchdog time runs from it
    t_cmd = target.plant.t
    assert target.drives[0].armed and not target.drives[1].armed
    while target.drives[0].state is DriveState.ENABLED:
        m.sync()
        assert target.plant.t - t_cmd <= 0.020 + 2 * PERIOD + 1e-9
    assert target.drives[0].fault_code == FAULT_WATCHDOG and not target.drives[0].armed
    assert target.drives[1].state is DriveState.ENABLED  # never commanded: never armed, never tripped
    m.nmt(NmtCommand.RESET_FAULT)
    m.nmt(NmtCommand.ENABLE)
    for _ in range(50):  # re-enabled: disarmed again until its next torque command
        m.sync()
    assert target.drives[0].state is DriveState.ENABLED and not target.drives[0].armed
    m.torque(1, 1.0)
    m.nmt(NmtCommand.DISABLE)
    m.nmt(NmtCommand.ENABLE)
    for _ in range(50):
        m.sync()
    assert all(d.state is DriveState.ENABLED and not d.armed for d in target.drives)
