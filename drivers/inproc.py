"""A lock-free in-process CAN bus for the embedded sim target: a python-can ``BusABC``.

python-can's ``virtual`` interface deep-copies every frame for every receiver and passes it
through a locked ``queue.Queue``: measured here ~4.4 us for the copy alone, ~7.5 us a frame in
all, which is ~130 us of a 1 ms cycle for a 7-DOF arm with F/T (17 frames). This bus hands the
same :class:`can.Message` object to every other bus on the channel through a ``deque`` (atomic
append/popleft in CPython), so a frame costs ~1 us. Frames are shared, not copied: a sender must
not change a message after sending it (nothing in this project does).

Blocking ``recv(timeout > 0)`` works too (an Event per bus), so a sim target in another thread
can use it; the embedded target is served from the loop's own thread and never blocks.
"""
from __future__ import annotations

import collections
import threading
import time

import can

_channels: dict[str, list["InProcessBus"]] = {}
_lock = threading.Lock()


class InProcessBus(can.BusABC):
    def __init__(self, channel: str = "hil0", can_filters=None, **kwargs):
        super().__init__(channel=channel, can_filters=can_filters, **kwargs)
        self.channel_name = str(channel)
        self.channel_info = f"in-process channel {self.channel_name!r}"
        self._queue: collections.deque[can.Message] = collections.deque()
        self._event = threading.Event()
        self._waiting = False  # a recv() is (about to be) blocked: senders must set the event
        self._open = True
        with _lock:
            _channels.setdefault(self.channel_name, []).append(self)
            self._peers = _channels[self.channel_name]

    def send(self, msg: can.Message, timeout: float | None = None) -> None:
        if not self._open:
            raise can.CanOperationError("cannot send on a closed in-process bus")
        msg.timestamp = time.time()
        for peer in self._peers:
            if peer is not self:
                peer._queue.append(msg)
                if peer._waiting:  # Event.set takes a lock (~4 us): only when someone waits
                    peer._event.set()

    def send_many(self, msgs) -> list[BaseException | None] | None:
        """Send a batch (drivers.fast_bus.FastBus): every message, in order, stamped with one clock
        read; None. On a closed bus none is sent, and each gets the error send would raise. What
        ``send`` does message by message, in one call (the loop sends its torque commands, the
        embedded target its replies, as one batch each)."""
        if not self._open:
            return [can.CanOperationError("cannot send on a closed in-process bus")] * len(msgs)
        t = time.time()
        for msg in msgs:
            msg.timestamp = t
        for peer in self._peers:
            if peer is not self:
                peer._queue.extend(msgs)
                if peer._waiting:
                    peer._event.set()
        return None

    def recv_nowait(self) -> can.Message | None:
        """The next waiting frame or None, without python-can's ``recv`` machinery (~1.6 us a
        call, measured; the loop polls ~19 times a cycle for a 7-DOF arm). Filters still apply."""
        if not self._open:
            raise can.CanOperationError("cannot receive on a closed in-process bus")
        q = self._queue
        if self._filters is None:
            return q.popleft() if q else None
        while q:
            msg = q.popleft()
            if self._matches_filters(msg):
                return msg
        return None

    def drain(self) -> list[can.Message]:
        """Every waiting frame at once, oldest first (filters apply): what ``recv_nowait`` would
        return call by call until None, for one call (the embedded loop reads a cycle's replies
        after the target's turn, when they are all in)."""
        if not self._open:
            raise can.CanOperationError("cannot receive on a closed in-process bus")
        q = self._queue
        out = []
        while q:
            out.append(q.popleft())
        if self._filters is not None:
            out = [m for m in out if self._matches_filters(m)]
        return out

    def _recv_internal(self, timeout: float | None):
        if not self._open:
            raise can.CanOperationError("cannot receive on a closed in-process bus")
        q = self._queue
        if q:
            return q.popleft(), False
        if timeout is not None and timeout <= 0:
            return None, False
        deadline = None if timeout is None else time.monotonic() + timeout
        # Set _waiting before the last look at the queue: a sender that appends after that look
        # sees _waiting and sets the event, so no frame is missed.
        self._waiting = True
        try:
            while True:
                self._event.clear()
                if q:
                    return q.popleft(), False
                remaining = None if deadline is None else deadline - time.monotonic()
                if remaining is not None and remaining <= 0:
                    return None, False
                self._event.wait(remaining)
        finally:
            self._waiting = False

    def shutdown(self) -> None:
        if self._open:
            self._open = False
            with _lock:
                peers = _channels.get(self.channel_name, [])
                if self in peers:
                    peers.remove(self)
                if not peers:
                    _channels.pop(self.channel_name, None)
        super().shutdown()
