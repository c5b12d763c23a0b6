"""The project's CAN frame (a :class:`can.Message` built in a fraction of its constructor's time)
and :func:`frames_of`, many frames from (id, data) pairs in one C call."""
from __future__ import annotations


from typing import Iterable

import can


class Frame(can.Message):
    """A :class:`can.Message` of this project's kind (standard 11-bit ID, data frame, CAN FD with
    bit-rate switch when ``is_fd``; by default, when longer than 8 bytes), built in ~0.2 us
    instead of ``can.Message(...)``'s ~0.7 us (measured here): a control cycle of the 7-DOF arm
    builds 17. Every attribute of a ``can.Message`` is set, so buses, python-can's tools and
    ``copy`` treat it as one. ``data`` is kept as given (the codecs' ``bytes``, which nobody can
    change after sending), not copied into a ``bytearray``; ``dlc`` is its length."""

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
        raise ImportError(f"drivers.frame: can.Message's slots {can.Message.__slots__} are not the {_FRAME_SLOTS} "
                          "drivers/_frames.c sets")
    # frames_of compiled: every slot set directly, without a Python __init__ a frame. The loop
    # sends its frames through here, and the embedded target its replies.
    frames_of = _frames.FrameMaker(Frame, tuple(getattr(can.Message, a) for a in _FRAME_SLOTS)).frames
