"""The bus layer on a real SocketCAN vcan0: python-can's socketcan interface through
``drivers.bus.open_bus``, the project's DBC frames through ``drivers.protocol.Protocol``, kernel
filters, CAN FD on mtu 72, a candump log that cantools decodes, and a bad CRC from another
process rejected whole."""
from __future__ import annotations

import json
import subprocess
import sys

import can
import cantools
import cantools.logreader
import pytest

from drivers.bus import BusSpec, open_bus
from drivers.e2e import E2EChecker, E2EStatus
from drivers.protocol import (
    DEFAULT_DBC,
    ID_FT_FD,
    ID_FT_FORCE,
    ID_FT_TORQUE,
    ID_HEARTBEAT,
    ID_JOINT_STATE,
    ID_NMT,
    ID_STATE_FD,
    ID_SYNC,
    ID_TORQUE,
    ID_TORQUE_FD,
    DriveState,
    NmtCommand,
    Protocol,
    TorqueMode,
)
from hil.errors import CrcError
from vcanlib import REPO, VCAN, vcan_mtu

pytestmark = pytest.mark.vcan

N = 2
RECV_S = 2.0  # the longest a frame already sent may take to arrive; only bounds a failure


def frame(fid: int, data: bytes) -> can.Message:
    fd = len(data) > 8
    return can.Message(arbitration_id=fid, data=data, is_extended_id=False, is_fd=fd, bitrate_switch=fd)


def recv(bus, what: str) -> can.Message:
    msg = bus.recv(timeout=RECV_S)
    assert msg is not None, f"no frame within {RECV_S} s: expected {what}"
    return msg


@pytest.fixture
def protocol():
    return Protocol(N)


@pytest.fixture
def buses():
    opened = []

    def open_(**kw):
        b = open_bus(BusSpec("socketcan", VCAN, **kw))
        opened.append(b)
        return b

    yield open_
    for b in opened:
        b.shutdown()


def test_controller_and_drive_exchange_dbc_frames_through_kernel_filters(protocol, buses):
    p = protocol
    ctrl = buses(receive_ids=(*p.joint_state_ids(), ID_FT_FORCE, ID_FT_TORQUE))
    drive = buses(receive_ids=(ID_NMT, ID_SYNC, *p.torque_ids()))
    # The controller's cycle: NMT enable, SYNC, two torque commands.
    ctrl.send(frame(ID_NMT, p.encode_nmt(0, NmtCommand.ENABLE)))
    ctrl.send(frame(ID_SYNC, p.encode_sync(5)))
    for j, tau in enumerate((1.25, -0.5)):
        ctrl.send(frame(ID_TORQUE + j + 1, p.encode_torque(j, 5, tau, TorqueMode.TORQUE)))
    got = [recv(drive, "the controller's frames") for _ in range(4)]
    assert [m.arbitration_id for m in got] == [ID_NMT, ID_SYNC, ID_TORQUE + 1, ID_TORQUE + 2]
    assert p.decode(ID_NMT, got[0].data).signals["Command"] == NmtCommand.ENABLE
    assert p.decode(ID_SYNC, got[1].data).counter == 5
    assert [p.decode(m.arbitration_id, m.data).signals["Torque"] for m in got[2:]] == [1.25, -0.5]
    # The drive answers. Its heartbeat goes first: the controller's filter must drop it, so the
    # first frame the controller reads is joint 1's state.
    drive.send(frame(ID_HEARTBEAT + 1, p.encode_heartbeat(0, 0, DriveState.ENABLED, 0)))
    sent = {}
    for j, (q, dq) in enumerate(((0.174533, -0.25), (1.396263, 0.5))):
        data = p.encode_joint_state(j, 5, q, dq, DriveState.ENABLED)
        sent[ID_JOINT_STATE + j + 1] = (q, dq)
        drive.send(frame(ID_JOINT_STATE + j + 1, data))
    f, t = p.encode_ft(5, (-14.2, 0.5, 0.0), (0.0, 0.0, 0.01))
    drive.send(frame(ID_FT_FORCE, f))
    drive.send(frame(ID_FT_TORQUE, t))
    got = [recv(ctrl, "the drive's replies") for _ in range(4)]
    assert [m.arbitration_id for m in got] == [*p.joint_state_ids(), ID_FT_FORCE, ID_FT_TORQUE]
    for m in got[:2]:
        d = p.decode(m.arbitration_id, m.data)
        q, dq = sent[m.arbitration_id]
        assert d.counter == 5 and d.signals["State"] == DriveState.ENABLED
        assert d.signals["Position"] == pytest.approx(q, abs=1e-6)
        assert d.signals["Velocity"] == pytest.approx(dq, abs=1e-5)
    assert p.decode(ID_FT_FORCE, got[2].data).signals["Fx"] == pytest.approx(-14.2, abs=0.01)
    # Nothing else is queued for the controller: the heartbeat never reached its socket.
    assert ctrl.recv(timeout=0.0) is None
    # And the controller's own frames were not looped back to the drive a second time.
    assert drive.recv(timeout=0.0) is None


def test_can_fd_frames_on_mtu_72(protocol, buses):
    mtu = vcan_mtu()
    assert mtu == 72, (f"{VCAN} has mtu {mtu}; CAN FD needs 72 (`ip link set {VCAN} mtu 72`; "
                       "the runner creates it so)")
    p = protocol
    ctrl = buses(fd=True, receive_ids=(ID_STATE_FD, ID_FT_FD))
    drive = buses(fd=True, receive_ids=(ID_SYNC, ID_TORQUE_FD))
    classic = buses(fd=False, receive_ids=(ID_SYNC, ID_TORQUE_FD))
    ctrl.send(frame(ID_TORQUE_FD, p.encode_torque_fd(3, (2.5, -1.5), (TorqueMode.TORQUE, TorqueMode.TORQUE))))
    ctrl.send(frame(ID_SYNC, p.encode_sync(4)))
    m = recv(drive, "TORQUE_FD")
    assert m.is_fd and m.bitrate_switch and m.arbitration_id == ID_TORQUE_FD and len(m.data) == 32
    d = p.decode(ID_TORQUE_FD, m.data)
    assert (d.counter, d.signals["J1_Torque"], d.signals["J2_Torque"]) == (3, 2.5, -1.5)
    assert recv(drive, "SYNC").arbitration_id == ID_SYNC
    # A socket without CAN FD never sees the FD frame: its first frame is the SYNC after it.
    m = recv(classic, "SYNC on the classic socket")
    assert m.arbitration_id == ID_SYNC and not m.is_fd
    drive.send(frame(ID_STATE_FD, p.encode_state_fd(4, (0.1, 1.2), (0.0, -0.3),
                                                    (DriveState.ENABLED, DriveState.ENABLED))))
    drive.send(frame(ID_FT_FD, p.encode_ft_fd(4, (-3.0, 1.0, 0.0), (0.0, 0.0, 0.02))))
    m = recv(ctrl, "STATE_FD")
    assert m.is_fd and len(m.data) == 64
    d = p.decode(ID_STATE_FD, m.data)
    assert d.signals["J2_Position"] == pytest.approx(1.2, abs=1e-6)
    assert d.signals["J2_Velocity"] == pytest.approx(-0.3, abs=1e-5)
    m = recv(ctrl, "FT_FD")
    assert m.is_fd and p.decode(ID_FT_FD, m.data).signals["Fx"] == pytest.approx(-3.0, abs=0.01)


def test_candump_log_of_the_bus_decodes_with_cantools(protocol, buses, tmp_path):
    p = protocol
    log_path = tmp_path / "bus.log"
    listener = buses(fd=True)  # no filter: everything on the bus
    logger = can.Logger(str(log_path))  # .log: candump -l format (python-can CanutilsLogWriter)
    notifier = can.Notifier(listener, [logger], timeout=0.05)
    ctrl = buses(fd=True)
    drive = buses(fd=True)
    sent = []

    def send(bus, fid, data):
        bus.send(frame(fid, data))
        sent.append((fid, data))

    try:
        send(ctrl, ID_NMT, p.encode_nmt(0, NmtCommand.ENABLE))
        for j in range(N):
            send(drive, ID_HEARTBEAT + j + 1, p.encode_heartbeat(j, 0, DriveState.ENABLED, 0))
        for k in range(5):  # five classic cycles
            send(ctrl, ID_SYNC, p.encode_sync(k))
            for j in range(N):
                send(drive, ID_JOINT_STATE + j + 1, p.encode_joint_state(j, k, 0.1 * k + j, 0.01 * k, DriveState.ENABLED))
            f, t = p.encode_ft(k, (-1.0 * k, 0.0, 0.0), (0.0, 0.0, 0.0))
            send(drive, ID_FT_FORCE, f)
            send(drive, ID_FT_TORQUE, t)
            for j in range(N):
                send(ctrl, ID_TORQUE + j + 1, p.encode_torque(j, k, 0.5 * k - j, TorqueMode.TORQUE))
        send(ctrl, ID_TORQUE_FD, p.encode_torque_fd(5, (1.0, -2.0), (TorqueMode.TORQUE, TorqueMode.OFF)))
        send(drive, ID_STATE_FD, p.encode_state_fd(5, (0.5, 1.0), (0.0, 0.0), (DriveState.ENABLED,) * N))
        # Wait until the listener has logged every frame (its thread writes as frames come).
        reader = can.BufferedReader()
        notifier.add_listener(reader)
        send(ctrl, ID_NMT, p.encode_nmt(1, NmtCommand.DISABLE))
        # The last frame itself (the first one is an NMT too, and the listener's thread may not
        # have dispatched any frame yet when the reader joined).
        final = sent[-1]
        last = reader.get_message(RECV_S)
        while last is not None and (last.arbitration_id, bytes(last.data)) != final:
            last = reader.get_message(RECV_S)
        assert last is not None, "the listener did not see the last frame"
    finally:
        notifier.stop()
        logger.stop()

    db = cantools.database.load_file(str(DEFAULT_DBC))
    lines = log_path.read_text().splitlines()
    parser = cantools.logreader.Parser()
    logged = []
    for line in lines:
        f = parser.parse(line)
        assert f is not None, f"cantools cannot parse the candump line {line!r}"
        logged.append((f.frame_id, bytes(f.data)))
    assert logged == sent, "the log does not hold exactly the frames sent, in order"
    for fid, data in logged:
        by_cantools = db.decode_message(fid, data, decode_choices=False)
        ours = p.decode(fid, data).signals  # E2E CRC checked too
        assert set(by_cantools) == set(ours)
        for name, v in ours.items():
            assert by_cantools[name] == pytest.approx(v, abs=1e-9), (hex(fid), name)
    # And the command line a user would type: `cantools decode DBC < candump.log`.
    r = subprocess.run([sys.executable, "-m", "cantools", "decode", str(DEFAULT_DBC)], input=log_path.read_text(),
                       capture_output=True, text=True, timeout=120, cwd=REPO)
    assert r.returncode == 0, r.stderr
    for name in ("NMT(", "SYNC(", "J1_STATE(", "J2_TORQUE(", "FT_FORCE(", "STATE_FD(", "TORQUE_FD(", "J1_HEARTBEAT("):
        assert name in r.stdout, f"{name} missing from `cantools decode` output:\n{r.stdout[:2000]}"
    assert "Unknown" not in r.stdout


def test_bad_crc_from_a_third_process_is_rejected_whole(protocol, buses):
    p = protocol
    fid = ID_JOINT_STATE + 1
    rx = buses(receive_ids=(fid,))
    r = subprocess.run([sys.executable, str(REPO / "tests" / "vcan" / "inject.py"), "--channel", VCAN,
                        "send", "--id", hex(fid), "--counters", "1,2,3", "--bad-crc", "2"],
                       capture_output=True, text=True, timeout=120, cwd=REPO)
    assert r.returncode == 0, r.stderr
    report = json.loads(r.stdout)
    assert len(report["bad_crc"]) == 1 and len(report["good"]) == 2
    e2e = E2EChecker()
    verdicts, applied = [], []
    for _ in range(3):
        m = recv(rx, "the injector's frames")
        try:
            d = p.decode(m.arbitration_id, m.data)
        except CrcError:
            e2e.count(fid, E2EStatus.BAD_CRC)
            verdicts.append(E2EStatus.BAD_CRC)
            assert m.data.hex() == report["bad_crc"][0]
            continue
        status = e2e.check(fid, d.counter)
        verdicts.append(status)
        if status is E2EStatus.OK:
            applied.append((d.counter, d.signals["Position"]))
    assert verdicts == [E2EStatus.OK, E2EStatus.BAD_CRC, E2EStatus.OK]
    # Frame 2 was rejected whole; frame 3 (a counter step of 2 from frame 1) is accepted.
    assert applied == [(1, pytest.approx(0.1)), (3, pytest.approx(0.3))]
    assert e2e.rejected() == 1


def test_lean_socketcan_bus_reads_without_waiting_and_keeps_kernel_timestamps():
    """drivers.bus.LeanSocketcanBus: recv_nowait never waits, recv waits at most its timeout,
    and frames keep the kernel's receive timestamp and python-can's fields (the error paths are
    unit-tested on a fake socket in tests/test_drivers_bus.py)."""
    import time

    from drivers.bus import LeanSocketcanBus

    a = open_bus(BusSpec("socketcan", VCAN))
    b = open_bus(BusSpec("socketcan", VCAN, receive_ids=(0x123,)))
    try:
        assert isinstance(a, LeanSocketcanBus) and isinstance(b, LeanSocketcanBus)
        assert b.recv_nowait() is None
        t0 = time.monotonic()
        assert b.recv(timeout=0.05) is None
        waited = time.monotonic() - t0
        assert 0.045 <= waited < 1.0, f"recv(timeout=0.05) returned after {waited:.3f} s"
        before = time.time()
        a.send(frame(0x124, b"\x01"))  # filtered out by b's kernel filter
        a.send(frame(0x123, b"\x01\x02\x03"))
        got = recv(b, "0x123")
        assert (got.arbitration_id, bytes(got.data), got.is_fd) == (0x123, b"\x01\x02\x03", False)
        assert got.channel == VCAN
        assert before - 0.01 <= got.timestamp <= time.time() + 0.01, "not the kernel's receive time"
        assert b.recv_nowait() is None, "the filtered frame 0x124 was delivered"
    finally:
        a.shutdown()
        b.shutdown()
