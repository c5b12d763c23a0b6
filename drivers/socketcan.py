"""python-can's SocketCAN bus with the :class:`~drivers.fast_bus.FastBus` methods done on the raw
socket: non-blocking reads of every pending frame and batched writes, without python-can's per-call
select and logging."""
from __future__ import annotations


import errno
import select
import time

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
from drivers.fast_bus import FastMethods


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
