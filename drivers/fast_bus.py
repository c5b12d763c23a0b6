"""The bus every part of the loop calls: python-can's ``recv``/``send`` plus ``recv_nowait``,
``drain`` and ``send_many`` (:class:`FastBus`), on every bus :func:`drivers.bus.open_bus` returns and,
through :func:`fast_bus`, on any other python-can bus. ``SEND_ERRORS``: what a send can raise."""
from __future__ import annotations


from typing import Protocol, Sequence, runtime_checkable

import can
from can.interfaces.virtual import VirtualBus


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
