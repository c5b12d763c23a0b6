"""An arm's drives as protocol lanes: one :class:`~drivers.drive_protocol.DriveProtocol` per
(bus, protocol), and where each lane's joints sit in the arm (DESIGN.md §10).

Pure: it builds the protocol instances from the ``[[joint]]`` specs and scatters each lane's
:class:`~drivers.drive_protocol.DriveReplies` into the arm's joint order; the buses, the clock and
the waiting are the loop's (``hil.drive_loop``).
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Sequence

from drivers.drive_protocol import DriveProtocol
from drivers.joints import JointSpec, by_bus
from hil.errors import ConfigError


@dataclass(frozen=True)
class DriveLane:
    """``protocol`` drives the arm's joints ``joints`` (0-based, in the protocol's order) on the
    bus ``channel``, the arm's bus number ``bus`` (the order channels first appear in)."""

    channel: str
    bus: int
    protocol: DriveProtocol
    joints: tuple[int, ...]


def make_protocol(specs: Sequence[JointSpec]) -> DriveProtocol:
    """The protocol instance for the joints of one (bus, protocol) group."""
    kind = specs[0].protocol
    if kind == "mit":
        from drivers.mit import MitProtocol

        return MitProtocol(specs)
    if kind == "odrive":
        from drivers.odrive import OdriveProtocol

        return OdriveProtocol(specs)
    raise ConfigError(f"joint {specs[0].name}: protocol {kind!r} has no drive-protocol lane here "
                      "(hil-arm is configured by [robot] and [bus]); allowed are 'mit' and 'odrive'")


def lanes_for(joints: Sequence[JointSpec]) -> tuple[DriveLane, ...]:
    """One lane per (channel, protocol) of ``joints`` (the arm's joints in order), and the
    channels in the order they first appear. Refuses two protocols sending one ID on one bus."""
    channels: list[str] = []
    lanes = []
    index = {id(j): k for k, j in enumerate(joints)}
    for (channel, _kind), specs in by_bus(joints).items():
        if channel not in channels:
            channels.append(channel)
        lanes.append(DriveLane(channel, channels.index(channel), make_protocol(specs),
                               tuple(index[id(j)] for j in specs)))
    for a in lanes:
        for b in lanes:
            if a is not b and a.channel == b.channel and a.bus <= b.bus and id(a) < id(b):
                clash = (a.protocol.tx_ids() | a.protocol.rx_ids()) & (b.protocol.tx_ids() | b.protocol.rx_ids())
                if clash:
                    raise ConfigError(f"bus {a.channel}: {a.protocol.name} and {b.protocol.name} joints both use "
                                      f"the IDs {sorted(hex(i) for i in clash)}; give them other ids or buses")
    return tuple(lanes)


def channels_of(lanes: Sequence[DriveLane]) -> tuple[str, ...]:
    """The arm's buses by number."""
    out: dict[int, str] = {}
    for lane in lanes:
        out.setdefault(lane.bus, lane.channel)
    return tuple(out[k] for k in sorted(out))
