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
