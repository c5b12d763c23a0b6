"""Sending that never raises into the loop: :class:`SafeSender` counts a full TX queue, a bus
that went down or any other send failure, reports when failures have lasted long enough to treat
the bus as lost, and, with an allow-list (the controller's: SYNC, its torque frames, NMT), refuses
and counts any other frame, so nothing reaches the drives around the safety stage (opendbc's
``safety_tx_hook``)."""
from __future__ import annotations


import errno
from typing import Collection, Iterable, NamedTuple, Sequence

import can
from drivers.fast_bus import SEND_ERRORS, fast_bus
from drivers.frame import Frame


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
