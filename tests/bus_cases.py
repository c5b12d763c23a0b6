"""One back-to-back case set of the bus layer, run on every interface ``drivers.bus.open_bus``
supports (python-can's ``test/back2back_test.py`` pattern: one base class of cases, one
subclass per interface).

- ``inproc`` and ``virtual``: ``TestInprocBus`` and ``TestVirtualBus`` in
  tests/drivers/test_drivers_bus.py (the normal suite);
- ``socketcan`` on a real vcan0: ``TestSocketcanBus`` in tests/vcan/test_vcan_bus.py (the vcan
  layer, ``make test-vcan``), which adds the one case that needs a third OS process.

Each case opens its buses through ``open_bus(BusSpec(interface, channel, ...))`` and exchanges
the project's DBC frames (``drivers.protocol.Protocol``) as the controller and the drives do.
Where the interfaces really differ (a classic SocketCAN socket never sees a CAN FD frame; the
in-process bus hands the sender's own object to the receiver; ...) the difference is declared in
:class:`Interface`, and the case asserts the declared behaviour on each interface, both ways: no
case is skipped or quietly narrowed on any interface.

This module is not a test file (pytest collects ``test_*.py``, and ``BusCases`` does not start
with ``Test``): its cases run only through the subclasses. Both test trees import it as
``bus_cases``: pytest puts tests/ on ``sys.path`` for tests/conftest.py (rootdir-less folders,
the default ``prepend`` import mode), for the normal suite and the vcan layer alike.
"""
from __future__ import annotations

import subprocess
import sys
import time
import uuid
from dataclasses import dataclass
from pathlib import Path
from typing import NamedTuple

import can
import cantools
import cantools.logreader
import pytest
from can.interfaces.virtual import VirtualBus

from drivers.bus import BusSpec, open_bus
from drivers.cycle_frames import CycleCodec, TxCounters
from drivers.e2e import E2EChecker, E2EStatus
from drivers.fast_bus import FastBus
from drivers.frame import Frame, frames_of
from drivers.inproc import InProcessBus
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
from drivers.replies import ReplyCollector
from drivers.sender import SafeSender
from drivers.socketcan import LeanSocketcanBus
from hil.errors import CrcError

REPO = Path(__file__).resolve().parents[1]
N = 2  # joints of the cases' arm (the order case uses a 7-DOF arm's cycle)
# The longest a frame already sent may take to arrive. It only bounds a failure (a frame that
# never comes); no case passes or fails on how fast it arrives.
RECV_S = 30.0
# Receive timestamps (the kernel's SO_TIMESTAMPNS, or time.time() at send in process) are
# CLOCK_REALTIME, as time.time() is; the slack covers only rounding between the two readings.
CLOCK_SLACK_S = 0.01


@dataclass(frozen=True)
class Interface:
    """What one interface does where the interfaces differ. Every case runs on every interface
    and asserts the declared behaviour, so a declaration that stops being true fails a case.

    name: ``BusSpec.interface``. bus_class: what ``open_bus`` gives for it (always a
    :class:`~drivers.fast_bus.FastBus`, with ``recv_nowait``, ``drain`` and ``send_many``).
    classic_bus_gets_fd: a bus opened without ``fd`` still receives CAN FD frames (in process
    every bus gets every frame; a CAN_RAW socket without CAN_RAW_FD_FRAMES never sees one).
    needs_fd_mtu: CAN FD needs the interface's MTU at 72 (vcan0: ``ip link set vcan0 mtu 72``).
    shares_frames: a receiver gets the sender's very ``can.Message`` object, not a copy.
    names_rx_channel: received frames carry the bus's channel name (else, being the sender's
    object, the channel the sender gave, ``None`` for the loop's frames).
    timestamps_optional: ``receive_timestamps=False`` gives frames stamped 0.0 (else every
    frame is stamped at send, whatever the option says).
    closed_send: how :class:`SafeSender` counts a send on a shut-down bus (a ``TxStats`` field).
    """

    name: str
    bus_class: type
    classic_bus_gets_fd: bool
    needs_fd_mtu: bool
    shares_frames: bool
    names_rx_channel: bool
    timestamps_optional: bool
    closed_send: str


INPROC = Interface("inproc", InProcessBus, classic_bus_gets_fd=True, needs_fd_mtu=False,
                   shares_frames=True, names_rx_channel=False, timestamps_optional=False, closed_send="other")
VIRTUAL = Interface("virtual", VirtualBus, classic_bus_gets_fd=True, needs_fd_mtu=False,
                    shares_frames=False, names_rx_channel=True, timestamps_optional=False, closed_send="other")
# A send on a closed socket fails with EBADF, which SafeSender counts as a bus that went away.
SOCKETCAN = Interface("socketcan", LeanSocketcanBus, classic_bus_gets_fd=False, needs_fd_mtu=True,
                      shares_frames=False, names_rx_channel=True, timestamps_optional=True, closed_send="bus_down")
INTERFACES = (INPROC, VIRTUAL, SOCKETCAN)


def frame(fid: int, data: bytes) -> can.Message:
    """A standard-ID frame as python-can users build it; longer than 8 bytes: CAN FD with BRS."""
    fd = len(data) > 8
    return can.Message(arbitration_id=fid, data=data, is_extended_id=False, is_fd=fd, bitrate_switch=fd)


def recv(bus: can.BusABC, what: str) -> can.Message:
    msg = bus.recv(timeout=RECV_S)
    assert msg is not None, f"no frame within {RECV_S} s: expected {what}"
    return msg


def poll(bus: can.BusABC, what: str) -> can.Message:
    """The next frame as the loop reads a frame it expects: its non-waiting read, again until
    one comes (on vcan0 a frame reaches the socket in the kernel's softirq, after send returns)."""
    nowait = bus.recv_nowait
    deadline = time.monotonic() + RECV_S
    while (msg := nowait()) is None:
        assert time.monotonic() < deadline, f"no frame within {RECV_S} s: expected {what}"
        time.sleep(0.001)  # (gives the CPU to the kernel's delivery on a one-CPU guest)
    return msg


def assert_same_frame(got: can.Message, sent: can.Message) -> None:
    """Every field a receiver sees is the sender's (python-can's _check_received_message)."""
    for name in ("arbitration_id", "is_extended_id", "is_remote_frame", "is_error_frame", "is_fd",
                 "bitrate_switch", "dlc"):
        assert getattr(got, name) == getattr(sent, name), name
    assert bytes(got.data) == bytes(sent.data)


class E2EReceipt(NamedTuple):
    """What :func:`read_with_e2e` judged. verdicts: one per frame; applied: (counter, position)
    of the frames accepted; rejected: E2EChecker's count; bad_crc: the frames that failed their
    CRC, as received; collector: the loop's ReplyCollector, fed the same frames."""

    verdicts: list
    applied: list
    rejected: int
    bad_crc: list
    collector: ReplyCollector


def read_with_e2e(protocol: Protocol, bus: can.BusABC, fid: int, n: int) -> E2EReceipt:
    """Read ``n`` joint-state frames of ``fid`` and judge each end to end: ``Protocol.decode``
    (a CrcError is BAD_CRC, counted, and nothing of the frame is used), then the E2E counter
    check. The loop's own ReplyCollector is fed every frame too and must judge it the same."""
    e2e = E2EChecker()
    collector = CycleCodec(protocol, fd=False, ft=False).collector()
    collector.start_cycle(None)  # no SYNC counter: the sequence rule, as E2EChecker's
    verdicts, applied, bad = [], [], []
    for _ in range(n):
        m = recv(bus, f"frame 0x{fid:03X}")
        assert m.arbitration_id == fid
        data = bytes(m.data)
        try:
            d = protocol.decode(fid, data)
        except CrcError:
            e2e.count(fid, E2EStatus.BAD_CRC)
            status = E2EStatus.BAD_CRC
            bad.append(data)
        else:
            status = e2e.check(fid, d.counter)
            if status is E2EStatus.OK:
                applied.append((d.counter, d.signals["Position"]))
        assert collector.feed(fid, data) is status, f"the loop's collector judges {data.hex()} otherwise"
        verdicts.append(status)
    return E2EReceipt(verdicts, applied, e2e.rejected(), bad, collector)


class BusCases:
    """The cases. A subclass sets IFACE (an :class:`Interface`) and, for a real interface,
    CHANNEL; it may override :meth:`check_fd_ready` (vcan0's MTU)."""

    IFACE: Interface
    CHANNEL: str | None = None  # None: a fresh in-process channel per case

    @pytest.fixture
    def protocol(self):
        return Protocol(N)

    @pytest.fixture
    def channel(self):
        return self.CHANNEL or f"b2b-{uuid.uuid4().hex[:8]}"

    @pytest.fixture
    def buses(self, channel):
        """``buses(**BusSpec fields)`` opens one more bus on the case's channel; all are shut
        down after the case."""
        opened = []

        def open_(**kw) -> can.BusABC:
            bus = open_bus(BusSpec(self.IFACE.name, channel, **kw))
            opened.append(bus)
            return bus

        yield open_
        for bus in opened:
            bus.shutdown()

    def check_fd_ready(self) -> None:
        """Fail (never skip) where the interface cannot carry CAN FD as opened. Subclasses of
        interfaces with ``needs_fd_mtu`` override it."""
        assert not self.IFACE.needs_fd_mtu, f"{type(self).__name__} must check the MTU for CAN FD"

    # --- the cases ----------------------------------------------------------------------------
    def test_an_empty_bus_gives_none_and_the_loops_poll_gets_only_filtered_frames(self, buses):
        tx = buses()
        rx = buses(receive_ids=(0x123,))
        assert isinstance(rx, self.IFACE.bus_class) and isinstance(rx, FastBus)
        assert rx.recv(timeout=0.0) is None
        t0 = time.monotonic()
        assert rx.recv(timeout=0.05) is None
        # It waited its timeout out (the lower bound is behaviour; how much later it returned
        # is this machine's scheduling, not asserted). 0.045: select and Event.wait measure the
        # timeout on their own clock readings, not on these two.
        assert time.monotonic() - t0 >= 0.045
        tx.send(frame(0x124, b"\x01"))  # not in rx's filter
        tx.send(frame(0x123, b"\x01\x02\x03"))
        # Frames keep their order, so had the filter let 0x124 through it would come first.
        got = poll(rx, "0x123")
        assert (got.arbitration_id, bytes(got.data), got.is_fd) == (0x123, b"\x01\x02\x03", False)
        assert rx.recv_nowait() is None and rx.drain() == []

    def test_frames_go_both_ways_unchanged_and_never_back_to_their_sender(self, buses, channel):
        a, b = buses(), buses()
        for data, ext in ((b"", False), (b"\x04\x05\x06", False), (bytes(range(1, 9)), False),
                          (bytes(range(10, 18)), True)):
            base = 0x123456 if ext else 0x100
            for tx, rx, fid in ((a, b, base), (b, a, base + 1)):
                msg = can.Message(arbitration_id=fid, data=data, is_extended_id=ext)
                tx.send(msg)
                # a's first frame after a sent is b's: a's own frame was not given back to it
                # (the order is kept, so it would have come first).
                got = recv(rx, f"0x{fid:X}")
                assert_same_frame(got, msg)
                assert (got is msg) == self.IFACE.shares_frames
                assert got.channel == (channel if self.IFACE.names_rx_channel else msg.channel)

    def test_controller_and_drive_exchange_dbc_frames_through_receive_filters(self, protocol, buses):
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
        # The drive answers. Its heartbeat goes first: the controller's filter must drop it, so
        # the first frame the controller reads is joint 1's state.
        drive.send(frame(ID_HEARTBEAT + 1, p.encode_heartbeat(0, 0, DriveState.ENABLED, 0)))
        sent = {}
        for j, (q, dq) in enumerate(((0.174533, -0.25), (1.396263, 0.5))):
            sent[ID_JOINT_STATE + j + 1] = (q, dq)
            drive.send(frame(ID_JOINT_STATE + j + 1, p.encode_joint_state(j, 5, q, dq, DriveState.ENABLED)))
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
        # Nothing else came in between: each side's next frame is the other's next one (a
        # frame sent after, not a wait for nothing to come).
        drive.send(frame(ID_JOINT_STATE + 1, p.encode_joint_state(0, 6, 0.0, 0.0, DriveState.ENABLED)))
        assert (m := recv(ctrl, "J1_STATE 6")).arbitration_id == ID_JOINT_STATE + 1
        assert p.decode(m.arbitration_id, m.data).counter == 6
        ctrl.send(frame(ID_SYNC, p.encode_sync(6)))
        assert (m := recv(drive, "SYNC 6")).arbitration_id == ID_SYNC and p.decode(ID_SYNC, m.data).counter == 6

    def test_can_fd_frames_carry_up_to_64_bytes_and_a_classic_bus_sees_them_as_declared(self, protocol, buses):
        self.check_fd_ready()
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
        first = recv(classic, "the first frame on the classic bus")
        if self.IFACE.classic_bus_gets_fd:
            assert first.arbitration_id == ID_TORQUE_FD and first.is_fd
            first = recv(classic, "SYNC on the classic bus")
        # (socketcan: the FD frame never reaches a classic socket, its first frame is the SYNC)
        assert first.arbitration_id == ID_SYNC and not first.is_fd
        drive.send(frame(ID_STATE_FD, p.encode_state_fd(4, (0.1, 1.2), (0.0, -0.3),
                                                        (DriveState.ENABLED, DriveState.ENABLED))))
        drive.send(frame(ID_FT_FD, p.encode_ft_fd(4, (-3.0, 1.0, 0.0), (0.0, 0.0, 0.02))))
        SafeSender(drive).send_frame(ID_STATE_FD, bytes(range(64)))  # the loop's path, all 64 bytes
        m = recv(ctrl, "STATE_FD")
        assert m.is_fd and len(m.data) == 64
        d = p.decode(ID_STATE_FD, m.data)
        assert d.signals["J2_Position"] == pytest.approx(1.2, abs=1e-6)
        assert d.signals["J2_Velocity"] == pytest.approx(-0.3, abs=1e-5)
        m = recv(ctrl, "FT_FD")
        assert m.is_fd and p.decode(ID_FT_FD, m.data).signals["Fx"] == pytest.approx(-3.0, abs=0.01)
        m = recv(ctrl, "64 bytes of STATE_FD")
        assert m.is_fd and m.bitrate_switch and bytes(m.data) == bytes(range(64))

    def test_the_loops_frames_arrive_in_order_with_monotonic_timestamps(self, buses):
        p7 = Protocol(7)
        codec = CycleCodec(p7, fd=False, ft=False)
        ctrl = buses(receive_ids=(ID_NMT,))  # (receives nothing here: nothing queues up on it)
        drive = buses(receive_ids=(ID_SYNC, *p7.torque_ids()))
        sync_only = buses(receive_ids=(ID_SYNC,), receive_timestamps=False)
        other = buses(receive_ids=(ID_NMT,))  # another node, whose heartbeats the drive's filter drops
        sender, counters, sent = SafeSender(ctrl), TxCounters(), []
        t0 = time.time()
        for k in range(10):
            # What the loop sends a cycle, built and sent as it does (frames_of, send_many).
            frames = frames_of([codec.sync_frame(counters),
                                *codec.command_frames([0.1 * k - 0.05 * j for j in range(7)], TorqueMode.TORQUE,
                                                      counters)])
            assert sender.send_many(frames) is None, sender.stats()
            other.send(Frame(ID_HEARTBEAT + 1, p7.encode_heartbeat(0, k, DriveState.ENABLED, 0)))
            sent += [(f.arbitration_id, bytes(f.data)) for f in frames]
        got = [recv(drive, f"frame {i} of {len(sent)}") for i in range(len(sent))]
        syncs = [recv(sync_only, f"SYNC {k}") for k in range(10)]
        t1 = time.time()
        assert [(m.arbitration_id, bytes(m.data)) for m in got] == sent
        assert [p7.decode(ID_SYNC, m.data).counter for m in syncs] == list(range(10))
        stamps = [m.timestamp for m in got]
        assert stamps == sorted(stamps), "receive timestamps went backwards"
        assert t0 - CLOCK_SLACK_S <= stamps[0] and stamps[-1] <= t1 + CLOCK_SLACK_S
        if self.IFACE.timestamps_optional:
            assert [m.timestamp for m in syncs] == [0.0] * 10
        else:
            assert all(t0 - CLOCK_SLACK_S <= m.timestamp <= t1 + CLOCK_SLACK_S for m in syncs)

    def test_a_corrupted_frame_is_rejected_whole_and_the_next_good_one_accepted(self, protocol, buses):
        p = protocol
        fid = ID_JOINT_STATE + 1
        drive, ctrl = buses(), buses(receive_ids=(fid,))
        frames = [p.encode_joint_state(0, c, 0.1 * c, 0.0, DriveState.ENABLED) for c in (1, 2, 3, 3)]
        bad = bytearray(frames[1])
        bad[-1] ^= 0x01  # one payload bit, under the unchanged CRC byte
        frames[1] = bytes(bad)
        # Joint 2's valid frame copied onto joint 1's ID: the CRC covers the ID, so it fails too.
        frames.append(p.encode_joint_state(1, 4, 0.4, 0.0, DriveState.ENABLED))
        for data in frames:
            drive.send(frame(fid, data))
        got = read_with_e2e(p, ctrl, fid, len(frames))
        assert got.verdicts == [E2EStatus.OK, E2EStatus.BAD_CRC, E2EStatus.OK, E2EStatus.REPEATED,
                                E2EStatus.BAD_CRC]
        assert got.bad_crc == [frames[1], frames[4]]
        # Frames 2 and 5 were rejected whole, 4 as a repeat; 3 (a step of 2 from 1) is accepted.
        assert got.applied == [(1, pytest.approx(0.1)), (3, pytest.approx(0.3))]
        assert got.rejected == 3 and got.collector.rejected_total() == 3
        assert got.collector.finish().q[0] == pytest.approx(0.3)

    def test_a_candump_log_of_the_exchange_decodes_with_cantools(self, protocol, buses, tmp_path):
        self.check_fd_ready()
        p = protocol
        log_path = tmp_path / "bus.log"
        listener = buses(fd=True)  # no filter: everything on the bus
        logger = can.Logger(str(log_path))  # .log: candump -l format (python-can CanutilsLogWriter)
        # The notifier's thread hands each frame to the logger, then to the reader: once the
        # reader has a frame, the logger has written it.
        reader = can.BufferedReader()
        notifier = can.Notifier(listener, [logger, reader], timeout=0.05)
        ctrl, drive = buses(fd=True), buses(fd=True)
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
                    send(drive, ID_JOINT_STATE + j + 1,
                         p.encode_joint_state(j, k, 0.1 * k + j, 0.01 * k, DriveState.ENABLED))
                f, t = p.encode_ft(k, (-1.0 * k, 0.0, 0.0), (0.0, 0.0, 0.0))
                send(drive, ID_FT_FORCE, f)
                send(drive, ID_FT_TORQUE, t)
                for j in range(N):
                    send(ctrl, ID_TORQUE + j + 1, p.encode_torque(j, k, 0.5 * k - j, TorqueMode.TORQUE))
            send(ctrl, ID_TORQUE_FD, p.encode_torque_fd(5, (1.0, -2.0), (TorqueMode.TORQUE, TorqueMode.OFF)))
            send(drive, ID_STATE_FD, p.encode_state_fd(5, (0.5, 1.0), (0.0, 0.0), (DriveState.ENABLED,) * N))
            send(ctrl, ID_NMT, p.encode_nmt(1, NmtCommand.DISABLE))
            for i in range(len(sent)):
                assert reader.get_message(RECV_S) is not None, f"the listener saw {i} of {len(sent)} frames"
        finally:
            notifier.stop()
            logger.stop()

        db = cantools.database.load_file(str(DEFAULT_DBC))
        parser = cantools.logreader.Parser()
        logged = []
        for line in log_path.read_text().splitlines():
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
        r = subprocess.run([sys.executable, "-m", "cantools", "decode", str(DEFAULT_DBC)],
                           input=log_path.read_text(), capture_output=True, text=True, timeout=120, cwd=REPO)
        assert r.returncode == 0, r.stderr
        for name in ("NMT(", "SYNC(", "J1_STATE(", "J2_TORQUE(", "FT_FORCE(", "STATE_FD(", "TORQUE_FD(",
                     "J1_HEARTBEAT("):
            assert name in r.stdout, f"{name} missing from `cantools decode` output:\n{r.stdout[:2000]}"
        assert "Unknown" not in r.stdout

    def test_a_send_on_a_shut_down_bus_is_counted_never_raised(self, buses):
        a, b = buses(), buses()
        sender = SafeSender(a)
        assert sender.send_frame(0x080, b"\x00\x01") is True
        assert recv(b, "the frame sent before shutdown").arbitration_id == 0x080
        a.shutdown()
        assert sender.send_frame(0x080, b"\x00\x02") is False
        st = sender.stats()
        assert (st.sent, st.failed, st.consecutive_failures) == (1, 1, 1)
        assert getattr(st, self.IFACE.closed_send) == 1, st
