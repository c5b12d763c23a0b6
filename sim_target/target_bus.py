"""The bus side of :class:`~sim_target.target.SimTarget` (its base :class:`TargetBus`): draining a
bus into the target, sending the replies through a :class:`~drivers.sender.SafeSender`, and the
emulated wire (``SimSpec.wire``: every frame occupies the bus for its worst-case duration, and
replies are released only when the wire has carried them).

The methods read what ``SimTarget.__init__`` makes (``spec``, ``clock``, ``protocol``, ``sender``,
``_outbox``, ``_bus_free_t``, ``_polled``, ``_poll``) and call its frame handling (``handle``,
``tick``, ``_catch_up``).
"""
from __future__ import annotations

from typing import Sequence

import can

from drivers.bus_load import frame_time_s
from drivers.fast_bus import fast_bus
from drivers.protocol import ID_NMT, ID_SYNC, ID_TORQUE_FD
from drivers.sender import SafeSender


class TargetBus:
    """SimTarget's bus: ``serve(bus)``, ``process``, ``flush`` and the emulated wire (module doc)."""

    def _frame_time(self, msg: can.Message) -> float:
        w = self.spec.wire
        return frame_time_s(len(msg.data), bool(msg.is_fd), w.bitrate, w.data_bitrate)

    def _queue(self, msgs: Sequence[can.Message], now: float) -> None:
        for m in msgs:
            self._bus_free_t = max(self._bus_free_t, now) + self._frame_time(m)
            self._outbox.append((self._bus_free_t, m))

    def next_release_s(self) -> float | None:
        """When the next emulated-wire frame is due (clock time), or None."""
        return self._outbox[0][0] if self._outbox else None

    def serve(self, bus: can.BusABC) -> int:
        """Handle every frame waiting on ``bus`` and send the replies. Returns frames handled.

        Sends go through a :class:`~drivers.sender.SafeSender` (``self.sender``): a full TX queue
        is counted, never raised. With wire emulation, replies leave when the wire has carried
        them; call again (or :meth:`flush`) to release later ones.
        """
        n = 0
        if bus is not self._polled:  # (the loop serves one bus every cycle: looked up once)
            self._polled, self._poll = bus, fast_bus(bus).recv_nowait
        poll = self._poll
        while True:
            msg = poll()
            if msg is None:
                break
            n += 1
            self.process(msg, bus)
        self._emit(self.tick(), bus)
        if self.spec.wire is not None:
            self.flush(bus)
        return n

    def process(self, msg: can.Message, bus: can.BusABC) -> None:
        """Handle one received frame and send (or, with wire emulation, queue) its replies.

        Realtime: the plant is first brought up to the wall clock, so that a command is applied
        (and the watchdog fed) at the time it is read, not at the plant time of the last tick
        (a sim kept off the CPU for 50 ms stamped NMT ENABLE 50 ms in the past, and its
        watchdog tripped on the next step)."""
        if self.spec.mode == "realtime":
            self._catch_up()
        replies = self.handle(msg)
        if self.spec.wire is not None:
            now = self.clock()
            self._bus_free_t = max(self._bus_free_t, now) + self._frame_time(msg)
        if replies or self.sender is None:  # (a torque command has no reply: nothing to emit)
            self._emit(replies, bus)

    def _emit(self, msgs: list[can.Message], bus: can.BusABC) -> None:
        if self.sender is None or self.sender.bus is not bus:
            self.sender = SafeSender(bus)
        if self.spec.wire is not None:
            self._queue(msgs, self.clock())
        elif msgs:
            self.sender.send_many(msgs)  # one batch (one call on the in-process bus)

    def read_ids(self) -> tuple[int, ...]:
        """The frames the target reads (for kernel filters): NMT, SYNC, torque commands."""
        p = self.protocol
        return tuple(sorted({ID_NMT, ID_SYNC, ID_TORQUE_FD, *p.torque_ids()}))

    def flush(self, bus: can.BusABC) -> int:
        """Send every emulated-wire frame whose time has come; returns how many."""
        if self.sender is None or self.sender.bus is not bus:
            self.sender = SafeSender(bus)
        now = self.clock()
        k = 0
        while self._outbox and self._outbox[0][0] <= now:
            self.sender.send(self._outbox.popleft()[1])
            k += 1
        return k
