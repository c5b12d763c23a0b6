"""An arm's drives as protocol lanes: one :class:`~drivers.drive_protocol.DriveProtocol` per
(bus, protocol), and where each lane's joints sit in the arm (DESIGN.md §10).

Pure: it builds the protocol instances from the ``[[joint]]`` specs and scatters each lane's
:class:`~drivers.drive_protocol.DriveReplies` into the arm's joint order; the buses, the clock and
the waiting are the loop's (``hil.drive_loop``).
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Sequence

from drivers.bus_load import DEFAULT_LIMIT_PERCENT, BusLoad, slots_load
from drivers.drive_protocol import DriveProtocol
from drivers.joints import JointSpec, by_bus
from hil.errors import ConfigError


LANE_PROTOCOLS = ("mit", "odrive", "cia402", "moteus")  # what the loop drives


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
    if kind == "cia402":
        from drivers.cia402 import Cia402Protocol

        return Cia402Protocol(specs)
    if kind == "moteus":
        from drivers.moteus_fd import MoteusProtocol

        return MoteusProtocol(specs)
    raise ConfigError(f"joint {specs[0].name}: protocol {kind!r} has no drive-protocol lane here "
                      f"(hil-arm is configured by [robot] and [bus]); allowed are {list(LANE_PROTOCOLS)}")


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
    for i, a in enumerate(lanes):
        for b in lanes[i + 1:]:
            if a.channel == b.channel:
                clash = (a.protocol.tx_ids() | a.protocol.rx_ids()) & (b.protocol.tx_ids() | b.protocol.rx_ids())
                if clash:
                    raise ConfigError(f"bus {a.channel}: {a.protocol.name} and {b.protocol.name} joints both use "
                                      f"the IDs {sorted(hex(i) for i in clash)}; give them other ids or buses")
    return tuple(lanes)


def channels_of(lanes: Sequence[DriveLane], ft: "FtLane | None" = None) -> tuple[str, ...]:
    """The arm's buses by number (the F/T sensor's last, when it has a bus of its own)."""
    out: dict[int, str] = {}
    for lane in lanes:
        out.setdefault(lane.bus, lane.channel)
    if ft is not None:
        out.setdefault(ft.bus, ft.channel)
    return tuple(out[k] for k in sorted(out))


@dataclass(frozen=True)
class FtLane:
    """The arm's force/torque sensor (a drivers.ft_device.FtDevice) on bus ``channel``, the
    arm's bus number ``bus``; ``mount`` and ``tool`` turn its reading into F_int
    (drivers.ft_device.task_wrench, with ``gravity`` [m/s^2] in the base frame)."""

    channel: str
    bus: int
    device: object
    mount: object
    tool: object
    gravity: tuple


def ft_lane_for(ft_cfg, gravity, lanes: Sequence[DriveLane]) -> FtLane | None:
    """The sensor of a config's ``[ft]`` (hil.config.FtConfig), on one of the joints' buses or a
    bus of its own (numbered after theirs); None without one."""
    if ft_cfg is None or str(ft_cfg.device) == "none":
        return None
    from drivers.ft_device import mounting, tool_load
    from drivers.rft import RftSensor

    channels = list(channels_of(lanes))
    bus = channels.index(ft_cfg.channel) if ft_cfg.channel in channels else len(channels)
    device = RftSensor(ft_cfg.rx_id, ft_cfg.tx_id1, ft_cfg.tx_id2, ft_cfg.output_rate_hz,
                       ft_cfg.filter_cutoff_hz or None, ft_cfg.tare, max_age_s=ft_cfg.max_age_s or None)
    ids = device.tx_ids() | device.rx_ids()
    for lane in lanes:
        if lane.channel == ft_cfg.channel and ids & (lane.protocol.tx_ids() | lane.protocol.rx_ids()):
            raise ConfigError(f"[ft] on bus {ft_cfg.channel}: the sensor's IDs "
                              f"{sorted(hex(i) for i in ids & (lane.protocol.tx_ids() | lane.protocol.rx_ids()))} "
                              f"are {lane.protocol.name} joints' too; give it other ids or another bus")
    return FtLane(ft_cfg.channel, bus, device, mounting(ft_cfg.mount_rotation, ft_cfg.mount_offset_m),
                  tool_load(ft_cfg.tool_mass_kg, ft_cfg.tool_com_m), tuple(gravity))


def loads_for_joints(cfg, limit_percent: float | None = None) -> list[tuple[str, BusLoad]]:
    """(channel, its :class:`BusLoad`) for every bus of a config's ``[[joint]]`` drives: the
    frames of every protocol lane on that bus (drivers.drive_set), at the loop's rate and
    ``[bus] bitrate``. Each bus has its own budget; the service checks each at start."""
    rate, limit = cfg.loop.rate_hz, DEFAULT_LIMIT_PERCENT if limit_percent is None else limit_percent
    by_channel: dict[str, list] = {}
    for lane in lanes_for(cfg.joints):
        by_channel.setdefault(lane.channel, []).append(lane)
    lanes_all = [lane for group in by_channel.values() for lane in group]
    ft = ft_lane_for(getattr(cfg, "ft", None), cfg.robot.gravity_m_s2, lanes_all)
    if ft is not None:
        by_channel.setdefault(ft.channel, [])
    out = []
    for channel, lanes in by_channel.items():
        slots = tuple(s for lane in lanes for s in lane.protocol.cycle_slots(rate))
        names = [lane.protocol.name for lane in lanes]
        if ft is not None and ft.channel == channel:
            slots += tuple(ft.device.cycle_slots(rate))
            names.append(ft.device.name)
        out.append((channel, slots_load(slots, sum(len(lane.joints) for lane in lanes), rate, cfg.bus.bitrate,
                                        "+".join(dict.fromkeys(names)),
                                        data_bitrate=cfg.bus.data_bitrate if cfg.bus.fd else None,
                                        limit_percent=limit)))
    return out
