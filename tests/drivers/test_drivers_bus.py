"""The bus factory, bus state from error frames, and sending that never raises into the loop;
and the back-to-back bus cases (tests/bus_cases.py) on the in-process interfaces, ``inproc`` and
``virtual`` (the vcan layer runs the same cases on socketcan: tests/vcan/test_vcan_bus.py)."""
import errno
import uuid

import can
import pytest
from bus_cases import INPROC, INTERFACES, VIRTUAL, BusCases, Interface

from drivers.bus import SUPPORTED_INTERFACES, BusSpec, open_bus
from drivers.bus_health import (
    CAN_ERR_ACK,
    CAN_ERR_BUSOFF,
    CAN_ERR_CNT,
    CAN_ERR_CRTL,
    CAN_ERR_CRTL_ACTIVE,
    CAN_ERR_CRTL_RX_WARNING,
    CAN_ERR_CRTL_TX_PASSIVE,
    CAN_ERR_RESTARTED,
    BusHealth,
    BusState,
)
from drivers.sender import SafeSender
from hil.errors import BusError


class TestInprocBus(BusCases):
    IFACE = INPROC


class TestVirtualBus(BusCases):
    IFACE = VIRTUAL


def test_the_back_to_back_cases_run_on_every_interface_open_bus_supports():
    """Each interface open_bus supports has its declared capabilities and a subclass of the cases:
    here for the in-process ones, in the vcan layer for socketcan (found by reading that file:
    importing it needs the vcan layer's own helpers on the path)."""
    import ast
    from pathlib import Path

    assert sorted(i.name for i in INTERFACES) == sorted(SUPPORTED_INTERFACES)
    assert all(isinstance(i, Interface) for i in INTERFACES)
    here = {c.IFACE.name for c in (TestInprocBus, TestVirtualBus)}
    vcan_file = Path(__file__).resolve().parent.parent / "vcan" / "test_vcan_bus.py"
    vcan = set()
    for node in ast.walk(ast.parse(vcan_file.read_text())):
        if isinstance(node, ast.ClassDef) and any(getattr(b, "id", "") == "BusCases" for b in node.bases):
            vcan |= {a.value.id for a in node.body if isinstance(a, ast.Assign)
                     and [getattr(t, "id", "") for t in a.targets] == ["IFACE"] and isinstance(a.value, ast.Name)}
    assert here == {"inproc", "virtual"} and vcan == {"SOCKETCAN"}


class FakeBus(can.BusABC):
    """A bus whose send raises what it is told to (the kernel's ENOBUFS, python-can's errors)."""

    def __init__(self, raises=None):
        super().__init__(channel="fake")
        self.raises = list(raises or [])
        self.sent = []

    def send(self, msg, timeout=None):
        if self.raises:
            exc = self.raises.pop(0)
            if exc is not None:
                raise exc
        self.sent.append(msg)

    def _recv_internal(self, timeout):
        return None, False


def test_enobufs_is_counted_never_raised():
    bus = FakeBus([OSError(errno.ENOBUFS, "No buffer space available")] * 3)
    s = SafeSender(bus, trip_after=3)
    assert s.send_frame(0x201, b"\x00" * 4) is False
    assert s.send_frame(0x202, b"\x00" * 4) is False
    assert not s.tripped
    assert s.send_frame(0x203, b"\x00" * 4) is False
    assert s.tripped and s.stats().queue_full == 3 and s.stats().consecutive_failures == 3
    assert s.send_frame(0x201, b"\x00" * 4) is True  # the queue drained: the run of failures ends
    st = s.stats()
    assert st.sent == 1 and st.failed == 3 and not s.tripped and "No buffer space" in st.last_error
    assert len(bus.sent) == 1


def test_python_can_errors_are_classified():
    bus = FakeBus([
        can.CanOperationError("Failed to transmit: No buffer space available", errno.ENOBUFS),
        can.CanOperationError("Transmit buffer full"),
        can.CanOperationError("Failed to transmit: Network is down", errno.ENETDOWN),
        can.CanOperationError("something else"),
        ValueError("bad message"),
    ])
    s = SafeSender(bus)
    for _ in range(5):
        assert s.send_frame(0x80, b"\x00\x00") is False
    st = s.stats()
    assert (st.queue_full, st.bus_down, st.other, st.sent) == (2, 1, 2, 0)


def test_send_frames_sends_every_frame_and_marks_fd():
    bus = FakeBus([None, OSError(errno.ENOBUFS, "full"), None])
    s = SafeSender(bus)
    n = s.send_frames([(0x080, b"\x00\x00"), (0x201, b"\x00" * 4), (0x208, b"\x00" * 32)])
    assert n == 2 and s.queue_full == 1
    assert [m.is_fd for m in bus.sent] == [False, True] and bus.sent[1].bitrate_switch


def error_frame(cls, data=b"\x00" * 8):
    return can.Message(arbitration_id=cls, data=data, is_error_frame=True, is_extended_id=False)


def test_bus_state_is_derived_from_error_frames():
    h = BusHealth()
    assert h.observe(can.Message(arbitration_id=0x181, data=b"\x00" * 8)) is False
    assert h.state is BusState.ERROR_ACTIVE
    h.observe(error_frame(CAN_ERR_CRTL, bytes([0, CAN_ERR_CRTL_RX_WARNING, 0, 0, 0, 0, 0, 0])))
    assert h.state is BusState.ERROR_ACTIVE and h.warning
    h.observe(error_frame(CAN_ERR_CRTL | CAN_ERR_ACK, bytes([0, CAN_ERR_CRTL_TX_PASSIVE, 0, 0, 0, 0, 0, 0])))
    assert h.state is BusState.ERROR_PASSIVE and h.by_class["no_ack"] == 1
    h.observe(error_frame(CAN_ERR_BUSOFF))
    assert h.state is BusState.BUS_OFF
    h.observe(error_frame(CAN_ERR_RESTARTED))
    assert h.state is BusState.ERROR_ACTIVE and not h.warning
    h.observe(error_frame(CAN_ERR_CRTL | CAN_ERR_CNT, bytes([0, 0, 0, 0, 0, 0, 130, 5])))
    assert h.state is BusState.ERROR_PASSIVE and h.tx_error_counter == 130
    h.observe(error_frame(CAN_ERR_CRTL | CAN_ERR_CNT, bytes([0, CAN_ERR_CRTL_ACTIVE, 0, 0, 0, 0, 20, 0])))
    assert h.state is BusState.ERROR_ACTIVE and not h.warning
    assert h.error_frames == 6 and h.transitions == 5


def test_short_error_frame_does_not_crash():
    h = BusHealth()
    assert h.observe(error_frame(CAN_ERR_CRTL, b"\x00")) is True
    assert h.state is BusState.ERROR_ACTIVE


def test_unsupported_interfaces_are_refused():
    with pytest.raises(BusError, match="udp_multicast.*not supported"):
        open_bus(BusSpec("udp_multicast", "239.0.0.1"))


def test_socketcan_that_cannot_open_is_a_bus_error():
    # This machine's kernel has no CAN (or no such interface): either way a typed BusError.
    with pytest.raises(BusError, match="cannot open socketcan bus 'hil-no-such-can'"):
        open_bus(BusSpec("socketcan", "hil-no-such-can", fd=True, receive_ids=(0x181,)))


def test_inproc_recv_nowait_without_filters_gives_every_frame_and_refuses_once_shut_down():
    """What the back-to-back cases (tests/bus_cases.py) do not cover of InProcessBus.recv_nowait:
    the unfiltered path (its own branch) and a closed bus."""
    from drivers.inproc import InProcessBus

    a, b = InProcessBus("nowait-test"), InProcessBus("nowait-test")
    try:
        assert b.recv_nowait() is None
        for fid in (0x080, 0x181, 0x182):
            a.send(can.Message(arbitration_id=fid, data=b"\x01", is_extended_id=False))
        assert [b.recv_nowait().arbitration_id for _ in range(3)] == [0x080, 0x181, 0x182]
        assert b.recv_nowait() is None
    finally:
        a.shutdown()
        b.shutdown()
    with pytest.raises(can.CanOperationError):
        b.recv_nowait()


class _FakeCanSocket:
    """What LeanSocketcanBus needs of a CAN_RAW socket: recvmsg / send results or OSErrors."""

    def __init__(self, rx=(), tx_errors=()):
        self.rx, self.tx_errors, self.sent = list(rx), list(tx_errors), []

    def recvmsg(self, bufsize, ancbufsize):
        if not self.rx:
            raise BlockingIOError(errno.EAGAIN, "Resource temporarily unavailable")
        return self.rx.pop(0)

    def recv(self, bufsize):
        frame, _anc, _flags, _addr = self.recvmsg(bufsize, 0)
        return frame

    def send(self, data):
        if self.tx_errors:
            raise self.tx_errors.pop(0)
        self.sent.append(data)
        return len(data)


def _lean_bus(sock, timestamps: bool = True):
    """A LeanSocketcanBus around a fake socket (this kernel has no SocketCAN to open one)."""
    from can.interfaces.socketcan.socketcan import capture_message

    from drivers.socketcan import LeanSocketcanBus

    bus = LeanSocketcanBus.__new__(LeanSocketcanBus)
    bus.socket, bus.channel, bus._get_channel = sock, "vcan0", False
    bus._is_filtered, bus._filters = True, None
    bus._capture = capture_message if timestamps else LeanSocketcanBus._capture_plain
    return bus


def _raw_rx(can_id: int, data: bytes, t_s: int, t_ns: int):
    import socket
    import struct

    frame = struct.pack("=IB3x8s", can_id, len(data), data.ljust(8, b"\0"))
    anc = [(socket.SOL_SOCKET, 35, struct.pack("@ll", t_s, t_ns))]  # SO_TIMESTAMPNS
    return frame, anc, 0, ("vcan0",)


def test_lean_socketcan_bus_reads_one_frame_a_call_and_none_when_empty():
    bus = _lean_bus(_FakeCanSocket(rx=[_raw_rx(0x191, b"\x01\x02", 1_700_000_000, 250_000_000)]))
    msg = bus.recv_nowait()
    assert (msg.arbitration_id, bytes(msg.data), msg.dlc, msg.channel) == (0x191, b"\x01\x02", 2, "vcan0")
    assert msg.timestamp == pytest.approx(1_700_000_000.25)
    assert bus.recv_nowait() is None  # EAGAIN: nothing waiting, no exception
    assert bus.recv(timeout=0.0) is None


def test_lean_socketcan_bus_full_tx_queue_is_counted_by_the_safe_sender():
    sock = _FakeCanSocket(tx_errors=[OSError(errno.ENOBUFS, "No buffer space available"),
                                     BlockingIOError(errno.EAGAIN, "again"),
                                     OSError(errno.ENETDOWN, "Network is down")])
    sender = SafeSender(_lean_bus(sock))
    msg = can.Message(arbitration_id=0x80, data=b"\x00\x01", is_extended_id=False)
    assert [sender.send(msg) for _ in range(4)] == [False, False, False, True]
    st = sender.stats()
    assert (st.queue_full, st.bus_down, st.other, st.sent) == (2, 1, 0, 1)
    assert len(sock.sent) == 1 and sock.sent[0][:4] == (0x80).to_bytes(4, "little")


def test_lean_socketcan_bus_without_timestamps_reads_the_same_frame_with_plain_recv():
    rx = [_raw_rx(0x80000123, b"\x05\x06\x07", 1, 0), _raw_rx(0x191, b"\x01", 1, 0)]
    bus = _lean_bus(_FakeCanSocket(rx=rx), timestamps=False)
    ext, std = bus.recv_nowait(), bus.recv_nowait()
    assert (ext.arbitration_id, ext.is_extended_id, bytes(ext.data), ext.timestamp) == (0x123, True, b"\x05\x06\x07", 0.0)
    assert (std.arbitration_id, std.is_extended_id, std.dlc, std.is_fd) == (0x191, False, 1, False)
    assert bus.recv_nowait() is None


def test_frame_is_a_full_can_message():
    """drivers.frame.Frame: every attribute python-can's Message has, with the values that
    can.Message(...) would give (data kept as given), and copies that are plain Messages."""
    import copy

    from drivers.frame import Frame

    for data, fd in ((b"\x01\x02\x03", False), (bytes(range(64)), True), (b"", False)):
        f = Frame(0x181, data, fd, timestamp=1.5)
        ref = can.Message(timestamp=1.5, arbitration_id=0x181, data=data, is_extended_id=False, is_fd=fd,
                          bitrate_switch=fd)
        for name in can.Message.__slots__:
            if name != "__weakref__":
                assert getattr(f, name) == getattr(ref, name), name
        assert isinstance(f, can.Message) and f.data is data and f.dlc == len(data)
        assert f.equals(ref) and copy.copy(f).equals(ref) and copy.deepcopy(f).equals(ref)
        assert Frame(0x181, data).is_fd == Frame(0x181, data).bitrate_switch == (len(data) > 8)


@pytest.mark.parametrize("which", ["compiled", "reference"])
def test_frames_of_makes_the_frames_that_frame_makes(which):
    """drivers.frame.frames_of (compiled: drivers/_frames.c's FrameMaker; and the reference) sets
    every slot as Frame(frame_id, data) does (classic and FD), from any sequence or iterable of
    pairs; the frames are ordinary, garbage-collected objects that hold their data and nothing
    more (no reference leaked); a pair that is not one is refused."""
    import copy
    import gc
    import sys

    from drivers import frame
    from drivers.frame import Frame

    frames_of = frame.frames_of if which == "compiled" else frame._frames_of_reference
    if which == "compiled":
        assert frame._frames is not None and frames_of is not frame._frames_of_reference, "drivers._frames is not built"
    pairs = [(0x080, b""), (0x201, b"\x01\x02\x03\x04"), (0x300, bytes(range(64))), [0x7FF, bytearray(9)]]
    for given in (pairs, tuple(pairs), iter(pairs)):
        got = frames_of(given)
        assert len(got) == len(pairs)
        for f, (fid, data) in zip(got, pairs):
            ref = Frame(fid, data)
            assert type(f) is Frame and f.data is data and f.arbitration_id is fid and gc.is_tracked(f)
            for name in can.Message.__slots__:
                if name != "__weakref__":
                    assert getattr(f, name) == getattr(ref, name), name
            assert f.equals(ref) and copy.copy(f).equals(ref) and copy.deepcopy(f).equals(ref)
            f.timestamp = 2.5  # (slots stay writable)
            assert f.timestamp == 2.5
    assert frames_of([]) == []
    data = bytes(range(8))
    before = sys.getrefcount(data)
    for _ in range(200):
        frames_of([(0x181, data)] * 8)
    assert sys.getrefcount(data) == before
    with pytest.raises((TypeError, ValueError)):
        frames_of([(0x181,)])


def test_a_plain_python_can_bus_gets_the_fast_bus_methods():
    """fast_bus: a bus open_bus did not make (a test's can.Bus) gets recv_nowait, drain and
    send_many from its recv and send; a FastBus is returned as it is."""
    from drivers.fast_bus import FastBus, fast_bus
    from drivers.frame import Frame
    from drivers.inproc import InProcessBus

    ch = f"plain-{uuid.uuid4().hex[:8]}"
    a = can.Bus(interface="virtual", channel=ch, receive_own_messages=False)
    b = can.Bus(interface="virtual", channel=ch, receive_own_messages=False)
    own = InProcessBus(channel=ch)
    try:
        assert fast_bus(own) is own and not isinstance(a, FastBus)
        fa, fb = fast_bus(a), fast_bus(b)
        assert isinstance(fa, FastBus) and fa.channel_info == a.channel_info  # the rest is the bus's
        assert fb.recv_nowait() is None and fb.drain() == []
        msgs = [Frame(0x100 + i, bytes([i])) for i in range(3)]
        assert fa.send_many(msgs) is None
        assert [(m.arbitration_id, bytes(m.data)) for m in fb.drain()] == [(0x100, b"\x00"), (0x101, b"\x01"),
                                                                            (0x102, b"\x02")]
    finally:
        for bus in (a, b, own):
            bus.shutdown()
    bus = FakeBus([None, OSError(errno.ENOBUFS, "full"), None])
    errors = fast_bus(bus).send_many([Frame(1, b"a"), Frame(2, b"b"), Frame(3, b"c")])
    assert [type(e) for e in errors] == [type(None), OSError, type(None)] and len(bus.sent) == 2


def test_an_allow_listed_sender_refuses_every_other_frame_and_raises_nothing():
    """SafeSender(allowed_ids=...): a frame of another ID never reaches the bus, is counted as
    refused (not a send failure: it does not trip the sender) and is reported as not sent, alone
    or in a batch, whose allowed frames still go, in order."""
    from drivers.frame import Frame
    from drivers.inproc import InProcessBus

    ch = f"allow-{uuid.uuid4().hex[:8]}"
    a, b = InProcessBus(channel=ch), InProcessBus(channel=ch)
    try:
        s = SafeSender(a, trip_after=1, allowed_ids=(0x080, 0x201))
        assert s.send(Frame(0x181, b"\x01")) is False
        assert (s.refused, s.last_refused_id, s.sent, s.failed, s.tripped) == (1, 0x181, 0, 0, False)
        assert b.drain() == []
        batch = [Frame(0x080, b"\x00"), Frame(0x700, b""), Frame(0x201, b"\x02"), Frame(0x202, b"\x03")]
        assert s.send_many(batch) == [True, False, True, False]
        assert [m.arbitration_id for m in b.drain()] == [0x080, 0x201]
        assert s.send_many([batch[1]]) == [False] and b.drain() == []
        assert s.send_many([batch[0]]) is None and s.send(batch[2]) is True
        st = s.stats()
        assert (st.sent, st.failed, st.refused, st.consecutive_failures) == (4, 0, 4, 0)
        assert s.last_refused_id == 0x700
        a.shutdown()  # allowed frames on a closed bus fail (counted), refused ones are refused
        assert s.send_many(batch[:2]) == [False, False]
        assert (s.other, s.refused, s.tripped) == (1, 5, True)
    finally:
        a.shutdown()
        b.shutdown()


def test_send_many_sends_a_batch_or_counts_each_failure():
    from drivers.frame import Frame
    from drivers.inproc import InProcessBus

    ch = f"many-{uuid.uuid4().hex[:8]}"
    a, b = InProcessBus(channel=ch), InProcessBus(channel=ch)
    try:
        s = SafeSender(a)
        msgs = [Frame(0x100 + i, bytes([i])) for i in range(5)]
        assert s.send_many(msgs) is None and s.sent == 5
        got = b.drain()
        assert got == msgs and len({m.timestamp for m in got}) == 1 and got[0].timestamp > 0
        assert s.send_many([]) is None and s.sent == 5
        a.shutdown()  # the batch fails: each failure counted
        assert s.send_many(msgs[:3]) == [False] * 3
        assert s.other == 3 and s.sent == 5 and s.consecutive_failures == 3
    finally:
        a.shutdown()
        b.shutdown()
    # A bus without send_many (drivers.fast_bus.fast_bus gives it one): one send each; only the failed one is False.
    bus = FakeBus([None, OSError(errno.ENOBUFS, "full"), None])
    s = SafeSender(bus)
    assert s.send_many([Frame(1, b"a"), Frame(2, b"b"), Frame(3, b"c")]) == [True, False, True]
    assert [m.arbitration_id for m in bus.sent] == [1, 3] and s.queue_full == 1
    assert s.send_many([Frame(4, b"d")]) is None
