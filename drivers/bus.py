"""Opening the CAN bus from config. The only place that constructs a ``can.Bus``."""
from __future__ import annotations

from dataclasses import dataclass, field

import can

from hil.errors import BusError

SUPPORTED_INTERFACES = ("inproc", "virtual", "socketcan")


@dataclass(frozen=True)
class BusSpec:
    """Where the bus is.

    interface: ``inproc`` (this project's lock-free in-process bus, for the embedded sim),
    ``virtual`` (python-can's in-process bus) or ``socketcan`` (vcan0, can0...).
    """

    interface: str = "virtual"
    channel: str = "hil0"
    fd: bool = False
    bitrate: int = 1_000_000
    data_bitrate: int = 5_000_000
    receive_ids: tuple[int, ...] = field(default=())


def open_bus(spec: BusSpec) -> can.BusABC:
    """Open the bus; with ``receive_ids`` set, the kernel (or python-can) filters to those IDs.

    ``udp_multicast`` and every other interface are refused: they may send traffic off this host.
    """
    if spec.interface not in SUPPORTED_INTERFACES:
        raise BusError(
            f"bus interface {spec.interface!r} is not supported; use one of {SUPPORTED_INTERFACES}"
        )
    filters = [{"can_id": i, "can_mask": 0x7FF, "extended": False} for i in spec.receive_ids] or None
    if spec.interface == "inproc":
        from drivers.inproc import InProcessBus

        return InProcessBus(channel=spec.channel, can_filters=filters)
    kwargs: dict = {"interface": spec.interface, "channel": spec.channel, "can_filters": filters}
    if spec.interface == "socketcan":
        kwargs["fd"] = spec.fd
    else:
        kwargs["receive_own_messages"] = False
    try:
        return can.Bus(**kwargs)
    except (OSError, can.CanError, ValueError) as exc:
        raise BusError(f"cannot open {spec.interface} bus {spec.channel!r}: {exc}") from exc
