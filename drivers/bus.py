"""The CAN bus: opening it from config. :func:`open_bus` is the only place that constructs a
``can.Bus``: ``socketcan`` (classic, or CAN FD with ``fd=True``), python-can's ``virtual``, or this
project's ``inproc``. With ``receive_ids`` set, the kernel (socketcan) or python-can filters
reception to those IDs; on socketcan, error frames still arrive (they have their own kernel
filter). Every bus it returns is a :class:`~drivers.fast_bus.FastBus`.

The rest of the bus is a module each: :mod:`drivers.fast_bus` (the methods the loop calls on any
bus), :mod:`drivers.socketcan` (the raw-socket SocketCAN bus), :mod:`drivers.bus_health` (bus
state from error frames), :mod:`drivers.frame` (the project's frame and ``frames_of``),
:mod:`drivers.sender` (``SafeSender``: sending that never raises, with a TX allow-list).
"""
from __future__ import annotations

from dataclasses import dataclass, field
from typing import Iterable

import can

from hil.errors import BusError
from drivers.fast_bus import FastBus, LeanVirtualBus
from drivers.socketcan import LeanSocketcanBus

SUPPORTED_INTERFACES = ("inproc", "virtual", "socketcan")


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
