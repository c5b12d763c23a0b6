"""The CAN bus: opening it from config, its health, and sending that never raises into the loop.

- :func:`open_bus` is the only place that constructs a ``can.Bus``: ``socketcan`` (classic, or
  CAN FD with ``fd=True``), python-can's ``virtual``, or this project's ``inproc``. With
  ``receive_ids`` set, the kernel (socketcan) or python-can filters reception to those IDs; on
  socketcan, error frames still arrive (they have their own kernel filter).
- :class:`BusHealth` turns error frames into a bus state. python-can's socketcan bus always
  reports ``BusState.ACTIVE``; the kernel's error frames (``linux/can/error.h``) say more.
- :class:`FastBus` is what the loop, the sim target and :class:`SafeSender` call on a bus:
  python-can's ``recv``/``send`` plus ``recv_nowait``, ``drain`` and ``send_many``. Every bus
  :func:`open_bus` returns has them; :func:`fast_bus` gives any other python-can bus them.
- :class:`SafeSender` wraps ``bus.send``: a full TX queue (``ENOBUFS``, or python-can's
  "Transmit buffer full"), a bus that went down, or any other send failure is counted and
  reported, never raised into the loop. ``tripped`` says when failures have lasted long enough
  for the loop to treat the bus as lost. With ``allowed_ids`` (the controller's: SYNC, its
  torque frames, NMT) it refuses and counts any other frame, so nothing reaches the drives
  around the safety stage (opendbc's ``safety_tx_hook``).
"""
from __future__ import annotations

import enum
import errno
import select
import time
from collections import Counter
from dataclasses import dataclass, field
from typing import Collection, Iterable, NamedTuple, Protocol, Sequence, runtime_checkable

import can
from can.interfaces.socketcan.constants import (
    CAN_EFF_FLAG,
    CAN_ERR_FLAG,
    CAN_RTR_FLAG,
    CANFD_BRS,
    CANFD_ESI,
    CANFD_MTU,
)
from can.interfaces.socketcan.socketcan import SocketcanBus, build_can_frame, capture_message, dissect_can_frame
from can.interfaces.virtual import VirtualBus

from hil.errors import BusError

SUPPORTED_INTERFACES = ("inproc", "virtual", "socketcan")
# What a send can raise on python-can's buses (a full queue, a bus that went down, a closed one).
SEND_ERRORS = (can.CanError, OSError, ValueError)


@runtime_checkable
class FastBus(Protocol):
    """The bus the loop, the sim target and :class:`SafeSender` use: python-can's ``recv`` and
    ``send``, and the three below, which the in-process and SocketCAN buses implement with fewer
    calls than python-can's machinery (:func:`fast_bus` for any other bus)."""

    def recv(self, timeout: float | None = None) -> can.Message | None: ...

    def send(self, msg: can.Message, timeout: float | None = None) -> None: ...

    def recv_nowait(self) -> can.Message | None:
        """The next waiting frame that passes the filters, or None: never waits."""

    def drain(self) -> list[can.Message]:
        """Every waiting frame, oldest first (filters apply): recv_nowait until None."""

    def send_many(self, msgs: Sequence[can.Message]) -> list[BaseException | None] | None:
        """Send every message in order, without waiting; a failure does not stop the rest.
        None: all were handed to the bus; else, per message, the error its send raised (one of
        ``SEND_ERRORS``) or None where it went."""


class FastMethods:
    """FastBus's ``recv_nowait``, ``drain`` and ``send_many`` from a python-can bus's ``recv``
    and ``send``: mixed into the buses of :func:`open_bus` that have no faster ones."""

    def recv_nowait(self) -> can.Message | None:
        return self.recv(timeout=0.0)

    def drain(self) -> list[can.Message]:
        return list(iter(self.recv_nowait, None))

    def send_many(self, msgs: Sequence[can.Message]) -> list[BaseException | None] | None:
        errors = None
        send = self.send
        for i, msg in enumerate(msgs):
            try:
                send(msg, timeout=0.0)
            except SEND_ERRORS as exc:
                if errors is None:
                    errors = [None] * len(msgs)
                errors[i] = exc
        return errors


class LeanVirtualBus(FastMethods, VirtualBus):
    """python-can's ``virtual`` bus as a :class:`FastBus`."""


class _FastBusAdapter(FastMethods):
    """A python-can bus that was not opened by :func:`open_bus` (a test's ``can.Bus``), with
    FastBus's methods; everything else is the bus's own."""

    def __init__(self, bus: can.BusABC):
        self.bus = bus
        self.recv, self.send = bus.recv, bus.send

    def __getattr__(self, name: str):
        return getattr(self.bus, name)


def fast_bus(bus: can.BusABC) -> FastBus:
    """``bus`` itself when it is a :class:`FastBus` (every bus :func:`open_bus` returns), else
    ``bus`` with FastBus's methods made from its ``recv`` and ``send``."""
    return bus if isinstance(bus, FastBus) else _FastBusAdapter(bus)


@dataclass(frozen=True)
class BusSpec:
    """Where the bus is.

    interface: ``inproc`` (this project's lock-free in-process bus, for the embedded sim),
    ``virtual`` (python-can's in-process bus) or ``socketcan`` (vcan0, can0...). fd: open for
    CAN FD frames (socketcan needs an interface with MTU 72). bitrate / data_bitrate [bit/s]:
    what the bus budget is computed for (:mod:`drivers.bus_load`); the kernel's bit timing is
    set with ``ip link``, not here. receive_ids: the frames to receive (kernel filters);
    empty: all. receive_error_frames: ask socketcan for error frames (for :class:`BusHealth`).
    receive_timestamps: socketcan stamps each received frame with the kernel's receive time;
    without, frames come with timestamp 0.0 and one system call fewer each (the sim target,
    which never looks at them).
    """

    interface: str = "virtual"
    channel: str = "hil0"
    fd: bool = False
    bitrate: int = 1_000_000
    data_bitrate: int = 5_000_000
    receive_ids: tuple[int, ...] = field(default=())
    receive_error_frames: bool = True
    receive_timestamps: bool = True


def _filters(ids: Iterable[int]) -> list[dict] | None:
    return [{"can_id": i, "can_mask": 0x7FF, "extended": False} for i in ids] or None


def open_bus(spec: BusSpec) -> FastBus:
    """Open the bus; with ``receive_ids`` set, the kernel (or python-can) filters to those IDs.

    ``udp_multicast`` and every other interface are refused: they may send traffic off this host.
    """
    if spec.interface not in SUPPORTED_INTERFACES:
        raise BusError(
            f"bus interface {spec.interface!r} is not supported; use one of {SUPPORTED_INTERFACES}"
        )
    filters = _filters(spec.receive_ids)
    if spec.interface == "inproc":
        from drivers.inproc import InProcessBus

        return InProcessBus(channel=spec.channel, can_filters=filters)
    try:
        if spec.interface == "socketcan":
            return LeanSocketcanBus(channel=spec.channel, can_filters=filters, fd=spec.fd,
                                    ignore_rx_error_frames=not spec.receive_error_frames,
                                    receive_timestamps=spec.receive_timestamps)
        return LeanVirtualBus(channel=spec.channel, can_filters=filters, receive_own_messages=False,
                              protocol=can.CanProtocol.CAN_FD if spec.fd else can.CanProtocol.CAN_20)
    except (OSError, can.CanError, ValueError) as exc:
        raise BusError(f"cannot open {spec.interface} bus {spec.channel!r}: {exc}") from exc


_AGAIN = {errno.EAGAIN, errno.EWOULDBLOCK}


class LeanSocketcanBus(FastMethods, SocketcanBus):
    """python-can's SocketCAN bus with one system call per frame, and ``recv_nowait`` (a
    :class:`FastBus`).

    python-can's ``recv`` costs per frame a ``select``, a ``recvmsg`` and two clock reads,
    and its ``send`` a clock read, a ``select`` and the ``send``. On a normal kernel each is
    well under a microsecond, but in User-Mode Linux (where the vcan tests run on this
    project's machines) every system call, clock reads included, costs 10-35 us: four a
    frame was most of the controller's cycle there. This bus makes the socket non-blocking
    and reads or writes straight away: a frame that is waiting costs one ``recvmsg``, a sent
    one one ``send``; ``select`` is used only to wait. Frames, timestamps (the kernel's
    SO_TIMESTAMPNS), filters and errors are python-can's own (``capture_message``,
    ``build_can_frame``); a full TX queue raises ``CanOperationError`` with ENOBUFS, as
    :class:`SafeSender` expects.
    """

    def __init__(self, *args, receive_timestamps: bool = True, **kwargs):
        super().__init__(*args, **kwargs)
        self.socket.setblocking(False)
        self._get_channel = self.channel == ""
        # recvmsg (for the SO_TIMESTAMPNS receive time) makes Python look up the interface name
        # of the sender's address: an ioctl a frame. recv has neither.
        self._capture = capture_message if receive_timestamps or self._get_channel else self._capture_plain

    @staticmethod
    def _capture_plain(sock, _get_channel: bool) -> can.Message:
        """A frame without its receive time (timestamp 0.0): one ``recv``, no address."""
        try:
            cf = sock.recv(CANFD_MTU)
        except OSError as exc:
            raise can.CanOperationError(f"Error receiving: {exc.strerror}", exc.errno) from exc
        can_id, can_dlc, flags, data = dissect_can_frame(cf)
        fd = len(cf) == CANFD_MTU
        return can.Message(
            timestamp=0.0, arbitration_id=can_id & (0x1FFFFFFF if can_id & CAN_EFF_FLAG else 0x7FF),
            is_extended_id=bool(can_id & CAN_EFF_FLAG), is_remote_frame=bool(can_id & CAN_RTR_FLAG),
            is_error_frame=bool(can_id & CAN_ERR_FLAG), is_fd=fd, bitrate_switch=bool(flags & CANFD_BRS),
            error_state_indicator=bool(flags & CANFD_ESI), dlc=can_dlc, data=data)

    def recv_nowait(self) -> can.Message | None:
        """The next waiting frame that passes the filters, or None: never waits."""
        sock, capture = self.socket, self._capture
        while True:
            try:
                msg = capture(sock, self._get_channel)
            except can.CanOperationError as exc:
                if exc.error_code in _AGAIN:
                    return None
                raise
            if msg is None:
                return None
            if not msg.channel and self.channel:
                msg.channel = self.channel
            if self._is_filtered or self._matches_filters(msg):
                return msg

    def recv(self, timeout: float | None = None) -> can.Message | None:
        """Wait (select) up to ``timeout`` for a frame, then read it. Callers that expect one
        to be waiting already call :meth:`recv_nowait` first (the loop does): no read twice."""
        if timeout is not None and timeout <= 0:
            return self.recv_nowait()
        t0 = None if timeout is None else time.monotonic()
        remaining = timeout
        while True:
            try:
                ready = select.select([self.socket], [], [], remaining)[0]
            except OSError as exc:
                raise can.CanOperationError(f"Failed to receive: {exc.strerror}", exc.errno) from exc
            if not ready:
                return None
            msg = self.recv_nowait()
            if msg is not None:
                return msg
            if t0 is not None:  # woken by frames the filters dropped: wait out the rest
                remaining = timeout - (time.monotonic() - t0)
                if remaining <= 0:
                    return None

    def send(self, msg: can.Message, timeout: float | None = None) -> None:
        data = build_can_frame(msg)
        try:
            if self.channel == "" and msg.channel:
                sent = self.socket.sendto(data, (str(msg.channel),))
            else:
                sent = self.socket.send(data)
        except OSError as exc:
            code = exc.errno
            if code in _AGAIN or code == errno.ENOBUFS:
                if timeout:
                    # Wait for room as python-can does (the loop never asks for that).
                    if select.select([], [self.socket], [], timeout)[1]:
                        return self.send(msg, None)
                raise can.CanOperationError("Transmit buffer full", errno.ENOBUFS) from exc
            raise can.CanOperationError(f"Failed to transmit: {exc.strerror}", code) from exc
        if sent != len(data):
            raise can.CanOperationError(f"short write: {sent} of {len(data)} bytes", errno.EIO)


# --- bus health from error frames ---------------------------------------------------------------
# linux/can/error.h: error class (in the CAN ID of an error frame) and controller status (data[1]).
CAN_ERR_TX_TIMEOUT = 0x001
CAN_ERR_LOSTARB = 0x002
CAN_ERR_CRTL = 0x004
CAN_ERR_PROT = 0x008
CAN_ERR_TRX = 0x010
CAN_ERR_ACK = 0x020
CAN_ERR_BUSOFF = 0x040
CAN_ERR_BUSERROR = 0x080
CAN_ERR_RESTARTED = 0x100
CAN_ERR_CNT = 0x200
CAN_ERR_CRTL_RX_OVERFLOW = 0x01
CAN_ERR_CRTL_TX_OVERFLOW = 0x02
CAN_ERR_CRTL_RX_WARNING = 0x04
CAN_ERR_CRTL_TX_WARNING = 0x08
CAN_ERR_CRTL_RX_PASSIVE = 0x10
CAN_ERR_CRTL_TX_PASSIVE = 0x20
CAN_ERR_CRTL_ACTIVE = 0x40

_CLASS_NAMES = {CAN_ERR_TX_TIMEOUT: "tx_timeout", CAN_ERR_LOSTARB: "lost_arbitration",
                CAN_ERR_CRTL: "controller", CAN_ERR_PROT: "protocol_violation",
                CAN_ERR_TRX: "transceiver", CAN_ERR_ACK: "no_ack", CAN_ERR_BUSOFF: "bus_off",
                CAN_ERR_BUSERROR: "bus_error", CAN_ERR_RESTARTED: "restarted"}


class BusState(enum.Enum):
    """The controller's fault confinement state (ISO 11898-1)."""

    ERROR_ACTIVE = "error_active"
    ERROR_PASSIVE = "error_passive"
    BUS_OFF = "bus_off"


class BusHealth:
    """Bus state derived from error frames. Feed every received message to :meth:`observe`.

    state: ERROR_ACTIVE until error frames say otherwise; warning: an error counter passed 96;
    tx_error_counter / rx_error_counter: the last values the kernel reported (CAN_ERR_CNT);
    error_frames: how many were seen; by_class: {class name: n}, e.g. ``no_ack``, ``bus_off``.
    """

    def __init__(self) -> None:
        self.state = BusState.ERROR_ACTIVE
        self.warning = False
        self.tx_error_counter = 0
        self.rx_error_counter = 0
        self.error_frames = 0
        self.by_class: Counter = Counter()
        self.transitions = 0

    def _set(self, state: BusState) -> None:
        if state is not self.state:
            self.state = state
            self.transitions += 1

    def observe(self, msg: can.Message) -> bool:
        """True if ``msg`` was an error frame (consumed here), False for a data frame."""
        if not msg.is_error_frame:
            return False
        self.error_frames += 1
        cls = msg.arbitration_id
        data = bytes(msg.data) + bytes(8 - len(msg.data)) if len(msg.data) < 8 else bytes(msg.data)
        for bit, name in _CLASS_NAMES.items():
            if cls & bit:
                self.by_class[name] += 1
        if cls & CAN_ERR_CNT:
            self.tx_error_counter, self.rx_error_counter = data[6], data[7]
        ctrl = data[1] if cls & CAN_ERR_CRTL else 0
        if cls & CAN_ERR_BUSOFF:
            self._set(BusState.BUS_OFF)
            return True
        if cls & CAN_ERR_RESTARTED or ctrl & CAN_ERR_CRTL_ACTIVE:
            self._set(BusState.ERROR_ACTIVE)
            self.warning = False
        if ctrl & (CAN_ERR_CRTL_RX_PASSIVE | CAN_ERR_CRTL_TX_PASSIVE):
            self._set(BusState.ERROR_PASSIVE)
        if ctrl & (CAN_ERR_CRTL_RX_WARNING | CAN_ERR_CRTL_TX_WARNING):
            self.warning = True
        if cls & CAN_ERR_CNT:
            worst = max(self.tx_error_counter, self.rx_error_counter)
            if worst >= 128:
                self._set(BusState.ERROR_PASSIVE)
            elif self.state is BusState.ERROR_PASSIVE and not ctrl & (
                    CAN_ERR_CRTL_RX_PASSIVE | CAN_ERR_CRTL_TX_PASSIVE):
                self._set(BusState.ERROR_ACTIVE)
            self.warning = worst >= 96
        return True


# --- frames ------------------------------------------------------------------------------------
class Frame(can.Message):
    """A :class:`can.Message` of this project's kind (standard 11-bit ID, data frame, CAN FD with
    bit-rate switch when ``is_fd``; by default, when longer than 8 bytes), built in ~0.2 us instead of ``can.Message(...)``'s ~0.7 us
    (measured here): a control cycle of the 7-DOF arm builds 17. Every attribute of a
    ``can.Message`` is set, so buses, python-can's tools and ``copy`` treat it as one. ``data``
    is kept as given (the codecs' ``bytes``, which nobody can change after sending), not copied
    into a ``bytearray``; ``dlc`` is its length."""

    __slots__ = ()

    def __init__(self, arbitration_id: int, data: bytes, is_fd: bool | None = None, timestamp: float = 0.0):
        if is_fd is None:
            is_fd = len(data) > 8
        self.timestamp = timestamp
        self.arbitration_id = arbitration_id
        self.is_extended_id = False
        self.is_remote_frame = False
        self.is_error_frame = False
        self.channel = None
        self.is_fd = is_fd
        self.is_rx = True
        self.bitrate_switch = is_fd
        self.error_state_indicator = False
        self.data = data
        self.dlc = len(data)


def _frames_of_reference(pairs: Iterable[tuple[int, bytes]]) -> list[Frame]:
    """``[Frame(frame_id, data) for frame_id, data in pairs]``: ``frames_of`` where drivers/_frames.c
    is not built, and what the tests hold its FrameMaker to."""
    return [Frame(frame_id, data) for frame_id, data in pairs]


# The slots of a Frame, in the order drivers/_frames.c's FrameMaker takes them.
_FRAME_SLOTS = ("timestamp", "arbitration_id", "is_extended_id", "is_remote_frame", "is_error_frame", "channel",
                "is_fd", "is_rx", "bitrate_switch", "error_state_indicator", "data", "dlc")
try:
    from drivers import _frames
except ImportError:  # pragma: no cover - the tests require it built
    _frames = None
frames_of = _frames_of_reference
if _frames is not None:
    if set(_FRAME_SLOTS) != set(can.Message.__slots__) - {"__weakref__"}:
        raise ImportError(f"drivers.bus: can.Message's slots {can.Message.__slots__} are not the {_FRAME_SLOTS} "
                          "drivers/_frames.c sets")
    # frames_of compiled: every slot set directly, without a Python __init__ a frame. The loop
    # sends its frames through here, and the embedded target its replies.
    frames_of = _frames.FrameMaker(Frame, tuple(getattr(can.Message, a) for a in _FRAME_SLOTS)).frames



# --- sending that never raises ------------------------------------------------------------------
class TxStats(NamedTuple):
    """Counts of :class:`SafeSender`. queue_full: ENOBUFS or a full TX buffer; bus_down: the
    interface is down or gone; other: any other send failure; refused: frames outside the
    sender's allow-list, never handed to the bus (not failures: they do not trip it)."""

    sent: int
    failed: int
    queue_full: int
    bus_down: int
    other: int
    consecutive_failures: int
    last_error: str
    refused: int


_DOWN = {errno.ENETDOWN, errno.ENXIO, errno.ENODEV, errno.EBADF}


def _errno_of(exc: BaseException) -> int | None:
    for e in (exc, exc.__cause__, exc.__context__):
        if e is None:
            continue
        code = getattr(e, "error_code", None)
        if isinstance(code, int):
            return code
        code = getattr(e, "errno", None)
        if isinstance(code, int):
            return code
    return None


class SafeSender:
    """``bus.send`` that counts failures instead of raising them (module doc).

    trip_after: this many failed sends in a row set ``tripped`` (the loop's cue to stop: a bus
    whose queue stays full carries no torque commands). A successful send clears the run.
    allowed_ids: the only frame IDs this sender puts on the bus (None: any); a frame of another
    ID is refused, counted in ``refused`` (its ID in ``last_refused_id``) and reported as not
    sent, never raised.
    """

    def __init__(self, bus: can.BusABC, trip_after: int = 10, allowed_ids: Collection[int] | None = None):
        if trip_after < 1:
            raise ValueError(f"trip_after must be >= 1, got {trip_after}")
        self.bus = bus
        self._send_many = fast_bus(bus).send_many
        self.trip_after = trip_after
        self.allowed_ids = None if allowed_ids is None else frozenset(allowed_ids)
        self.sent = 0
        self.queue_full = 0
        self.bus_down = 0
        self.other = 0
        self.consecutive_failures = 0
        self.last_error = ""
        self.refused = 0
        self.last_refused_id: int | None = None

    @property
    def failed(self) -> int:
        return self.queue_full + self.bus_down + self.other

    @property
    def tripped(self) -> bool:
        return self.consecutive_failures >= self.trip_after

    def _failure(self, exc: BaseException) -> bool:
        """Count a failed send by its cause; False (not sent)."""
        code = _errno_of(exc)
        if code == errno.ENOBUFS or code == errno.EAGAIN or "buffer full" in str(exc).lower():
            self.queue_full += 1
        elif code in _DOWN:
            self.bus_down += 1
        else:
            self.other += 1
        self.consecutive_failures += 1
        self.last_error = f"{type(exc).__name__}: {exc}"
        return False

    def _refuse(self, msg: can.Message) -> bool:
        self.refused += 1
        self.last_refused_id = msg.arbitration_id
        return False

    def send(self, msg: can.Message) -> bool:
        """Send ``msg``; True if it was handed to the bus. Never raises for a send failure or a
        refused frame."""
        if self.allowed_ids is not None and msg.arbitration_id not in self.allowed_ids:
            return self._refuse(msg)
        try:
            self.bus.send(msg, timeout=0.0)
        except SEND_ERRORS as exc:
            return self._failure(exc)
        self.sent += 1
        self.consecutive_failures = 0
        return True

    def send_many(self, msgs: Sequence[can.Message]) -> list[bool] | None:
        """Send every message in order (a failure or a refused frame does not stop the rest), in
        one call of the bus's ``send_many``. Returns None when all were handed to the bus, else
        one bool per message."""
        allowed = self.allowed_ids
        if allowed is not None:
            for msg in msgs:
                if msg.arbitration_id not in allowed:
                    return self._send_allowed(msgs)
        errors = self._send_many(msgs)
        if errors is None:
            self.sent += len(msgs)
            if msgs:
                self.consecutive_failures = 0
            return None
        return [self._counted(e) for e in errors]

    def _counted(self, error: BaseException | None) -> bool:
        if error is not None:
            return self._failure(error)
        self.sent += 1
        self.consecutive_failures = 0
        return True

    def _send_allowed(self, msgs: Sequence[can.Message]) -> list[bool]:
        """send_many for a batch with frames outside the allow-list: those refused, the rest sent."""
        allowed = self.allowed_ids
        ok_msgs = [m for m in msgs if m.arbitration_id in allowed]
        oks = self.send_many(ok_msgs) if ok_msgs else None
        went = iter(oks if oks is not None else [True] * len(ok_msgs))
        return [next(went) if m.arbitration_id in allowed else self._refuse(m) for m in msgs]

    def send_frame(self, frame_id: int, data: bytes) -> bool:
        """Send one ``(frame_id, data)``; frames longer than 8 bytes go as CAN FD with BRS."""
        return self.send(Frame(frame_id, data))

    def send_frames(self, frames: Iterable[tuple[int, bytes]]) -> int:
        """Send every frame (a failure does not stop the rest); returns how many were sent."""
        n = 0
        for fid, data in frames:
            n += self.send_frame(fid, data)
        return n

    def stats(self) -> TxStats:
        return TxStats(self.sent, self.failed, self.queue_full, self.bus_down, self.other,
                       self.consecutive_failures, self.last_error, self.refused)
