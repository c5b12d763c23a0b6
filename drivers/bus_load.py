"""The bus budget: worst-case bus time of one cycle, from the DBC and the loop rate.

vcan has no bit rate, so it hides overload; this computes what the configured real bus would
carry. Every frame's duration is its worst case with bit stuffing, for 11-bit identifiers:

- classic CAN, n data bytes (Davis, Burns, Bril, Lukkien 2007, "Controller Area Network (CAN)
  schedulability analysis"): ``8n + 47 + floor((34 + 8n - 1) / 4)`` bits at the bit rate; the
  34 bits SOF..CRC are exposed to stuffing, 13 (CRC delimiter, ACK, EOF, intermission) are not.
  An 8-byte frame is 135 bits.
- CAN FD with bit-rate switch, n data bytes (ISO 11898-1:2015): the arbitration phase — SOF, ID,
  RRS, IDE, FDF, res, BRS (17 bits) plus at most 4 stuff bits — and the tail — CRC delimiter,
  ACK slot, ACK delimiter, EOF, intermission (13 bits) — at the nominal rate; the data phase —
  ESI, DLC, 8n data bits, the dynamic stuff bits of all of SOF..data (at most
  ``floor((22 + 8n - 1) / 4)``, of which the 4 counted in arbitration), the stuff count (4), the
  CRC (17 bits up to 16 bytes, 21 above) and its fixed stuff bits (6 or 7) — at the data rate.
  Counting the CRC delimiter at the nominal rate and the most stuff bits in arbitration makes
  this an upper bound.

A hil-arm cycle is SYNC, every reply the codec expects, the torque frame(s), plus each joint's
heartbeat averaged over its period. The load is the bus time of a cycle over the period; a
configuration fits if it is at most ``limit_percent`` (70 %, leaving room for retransmissions
after errors and for frames nobody planned).

Other drive protocols (MIT mode, ODrive; :mod:`drivers.drive_protocol`) describe their cycle
as :class:`FrameSlot` s, the frames one cycle puts on one bus (a frame sent every n-th cycle
counts 1/n), and :func:`slots_load` prices them the same way, per bus: an arm on several buses
has one budget per bus.
"""
from __future__ import annotations

from typing import NamedTuple

from drivers.cycle_frames import CycleCodec
from drivers.protocol import ID_SYNC, Protocol
from hil.errors import BusLoadError

DEFAULT_LIMIT_PERCENT = 70.0
FD_LENGTHS = (0, 1, 2, 3, 4, 5, 6, 7, 8, 12, 16, 20, 24, 32, 48, 64)


def classic_frame_bits(n_bytes: int, extended: bool = False) -> int:
    """Worst-case bits of a classic data frame with ``n_bytes`` (0..8) of data."""
    if not 0 <= n_bytes <= 8:
        raise ValueError(f"a classic CAN frame has 0..8 data bytes, got {n_bytes}")
    g = 54 if extended else 34
    return g + 8 * n_bytes + 13 + (g + 8 * n_bytes - 1) // 4


def fd_frame_bits(n_bytes: int, extended: bool = False) -> tuple[int, int]:
    """Worst-case (nominal-rate bits, data-rate bits) of a CAN FD frame with bit-rate switch.
    extended: a 29-bit identifier, whose arbitration phase is SOF, base ID, SRR, IDE, the 18
    extension bits, RRS, FDF, res, BRS (36 bits instead of 17; moteus commands are such)."""
    if n_bytes not in FD_LENGTHS:
        raise ValueError(f"a CAN FD frame has one of {FD_LENGTHS} data bytes, got {n_bytes}")
    arb = 36 if extended else 17
    arb_stuff = (arb - 1) // 4
    nominal = arb + arb_stuff + 13
    dynamic_stuff = (arb + 5 + 8 * n_bytes - 1) // 4 - arb_stuff
    crc, fixed_stuff = (17, 6) if n_bytes <= 16 else (21, 7)
    data = 1 + 4 + 8 * n_bytes + dynamic_stuff + 4 + crc + fixed_stuff
    return nominal, data


def frame_time_s(n_bytes: int, fd: bool, bitrate: float, data_bitrate: float | None = None) -> float:
    """Worst-case time [s] one frame occupies the bus."""
    if fd:
        nominal, data = fd_frame_bits(n_bytes)
        return nominal / bitrate + data / (data_bitrate or bitrate)
    return classic_frame_bits(n_bytes) / bitrate


class FrameCost(NamedTuple):
    """One frame of the cycle: per_cycle [frames], bits [nominal, data-rate], time_us per frame."""

    frame_id: int
    name: str
    length: int
    fd: bool
    per_cycle: float
    nominal_bits: int
    data_bits: int
    time_us: float


class FrameSlot(NamedTuple):
    """One frame of a protocol's cycle on one bus: per_cycle frames of it each cycle (1: every
    cycle; a heartbeat every 100 ms at 1 kHz: 0.01). extended: a 29-bit identifier. cyclic:
    sent (or answered) every cycle, counted in ``frames_per_cycle``; else averaged over time
    (heartbeats), counted in ``heartbeat_frames_per_cycle``."""

    frame_id: int
    name: str
    length: int
    per_cycle: float
    extended: bool = False
    fd: bool = False
    cyclic: bool = True


class BusLoad(NamedTuple):
    """The budget of one configuration (module doc). bits_per_cycle = nominal + data-rate bits.
    protocol: the drive protocol whose frames these are; n_joints: the joints on this bus."""

    n_joints: int
    rate_hz: float
    ft: bool
    fd: bool
    bitrate: int
    data_bitrate: int | None
    frames_per_cycle: int  # cyclic frames: SYNC, replies, torque commands
    heartbeat_frames_per_cycle: float
    nominal_bits_per_cycle: float
    data_bits_per_cycle: float
    bits_per_cycle: float
    bus_time_per_cycle_us: float
    period_us: float
    load_percent: float
    limit_percent: float
    fits: bool
    frames: tuple[FrameCost, ...]
    protocol: str = "hil-arm"

    def to_dict(self) -> dict:
        d = self._asdict()
        d["frames"] = [f._asdict() for f in self.frames]
        return d


def bus_load(n_joints: int, rate_hz: float, ft: bool, bitrate: int, fd: bool = False,
             data_bitrate: int | None = None, heartbeat_period_s: float = 0.1,
             limit_percent: float = DEFAULT_LIMIT_PERCENT, protocol: Protocol | None = None) -> BusLoad:
    """The worst-case load of one cycle at ``rate_hz`` [Hz] on a bus of ``bitrate`` [bit/s]
    (and ``data_bitrate`` for CAN FD; default 5 Mbit/s)."""
    if not rate_hz > 0:
        raise ValueError(f"rate_hz must be > 0, got {rate_hz}")
    if not bitrate > 0:
        raise ValueError(f"bitrate must be > 0, got {bitrate}")
    if fd:
        data_bitrate = int(data_bitrate or 5_000_000)
        if data_bitrate < bitrate:
            raise ValueError(f"data_bitrate {data_bitrate} must be >= the nominal bitrate {bitrate}")
    else:
        data_bitrate = None
    p = protocol if protocol is not None and protocol.n_joints == n_joints else Protocol(n_joints)
    codec = CycleCodec(p, fd=fd, ft=ft)
    cyclic = [ID_SYNC, *sorted(codec.expected_reply_ids())]
    cyclic += [fid for fid, _ in codec.command_frames([0.0] * n_joints, 0, {})]
    per_cycle = [(fid, 1.0) for fid in cyclic]
    hb_rate = 1.0 / (heartbeat_period_s * rate_hz) if heartbeat_period_s > 0 else 0.0
    per_cycle += [(fid, hb_rate) for fid in p.heartbeat_ids()]
    frames = []
    nominal_total = data_total = time_total = 0.0
    for fid, k in per_cycle:
        c = p.codec(fid)
        if c.is_fd:
            nb, db = fd_frame_bits(c.length)
        else:
            nb, db = classic_frame_bits(c.length), 0
        t_us = (nb / bitrate + (db / data_bitrate if db else 0.0)) * 1e6
        frames.append(FrameCost(fid, c.name, c.length, c.is_fd, k, nb, db, t_us))
        nominal_total += k * nb
        data_total += k * db
        time_total += k * t_us
    period_us = 1e6 / rate_hz
    load = 100.0 * time_total / period_us
    return BusLoad(n_joints, float(rate_hz), ft, fd, int(bitrate), data_bitrate, len(cyclic),
                   hb_rate * n_joints, nominal_total, data_total, nominal_total + data_total,
                   time_total, period_us, load, limit_percent, load <= limit_percent, tuple(frames))


def check_bus_load(load: BusLoad) -> None:
    """Refuse a configuration above its limit with a message that says what would fit."""
    if load.fits:
        return
    kind = (f"CAN FD {load.bitrate / 1e6:g}/{load.data_bitrate / 1e6:g} Mbit/s" if load.fd
            else f"classic CAN {load.bitrate / 1e6:g} Mbit/s")
    if load.protocol != "hil-arm":
        hint = (f"spread the {load.protocol} joints over more buses (each bus has its own "
                f"budget; PROTOCOLS.md section 0)")
    elif not load.fd:
        hint = "use CAN FD (bus fd = true, packed frames)"
    else:
        hint = "raise the data bit rate or lower the loop rate"
    raise BusLoadError(
        f"{'' if load.protocol == 'hil-arm' else load.protocol + ' '}bus load {load.load_percent:.0f} % of {kind} "
        f"at {load.rate_hz:g} Hz for {load.n_joints} "
        f"joints{' and F/T' if load.ft else ''} ({load.frames_per_cycle} frames, "
        f"{load.bits_per_cycle:.0f} worst-case bits a cycle) is above the {load.limit_percent:g} % "
        f"limit; {hint}, or lower the rate to at most "
        f"{load.rate_hz * load.limit_percent / load.load_percent:.0f} Hz")


def slots_load(slots, n_joints: int, rate_hz: float, bitrate: int, protocol: str,
               data_bitrate: int | None = None, limit_percent: float = DEFAULT_LIMIT_PERCENT) -> BusLoad:
    """The worst-case load on one bus of ``bitrate`` [bit/s] of the :class:`FrameSlot` s a
    protocol puts there each cycle at ``rate_hz`` [Hz], for its ``n_joints`` joints on that bus."""
    if not rate_hz > 0:
        raise ValueError(f"rate_hz must be > 0, got {rate_hz}")
    if not bitrate > 0:
        raise ValueError(f"bitrate must be > 0, got {bitrate}")
    slots = tuple(slots)
    fd = any(s.fd for s in slots)
    dbr = int(data_bitrate or DEFAULT_DATA_BITRATE) if fd else None
    frames = []
    nominal_total = data_total = time_total = 0.0
    cyclic = occasional = 0.0
    for s in slots:
        if s.fd:
            nb, db = fd_frame_bits(s.length, extended=s.extended)
        else:
            nb, db = classic_frame_bits(s.length, extended=s.extended), 0
        t_us = (nb / bitrate + (db / dbr if db else 0.0)) * 1e6
        frames.append(FrameCost(s.frame_id, s.name, s.length, s.fd, s.per_cycle, nb, db, t_us))
        nominal_total += s.per_cycle * nb
        data_total += s.per_cycle * db
        time_total += s.per_cycle * t_us
        if s.cyclic:
            cyclic += s.per_cycle
        else:
            occasional += s.per_cycle
    period_us = 1e6 / rate_hz
    load = 100.0 * time_total / period_us
    return BusLoad(n_joints, float(rate_hz), False, fd, int(bitrate), dbr, round(cyclic), occasional,
                   nominal_total, data_total, nominal_total + data_total, time_total, period_us, load,
                   limit_percent, load <= limit_percent, tuple(frames), protocol)


DEFAULT_DATA_BITRATE = 5_000_000  # CAN FD's data phase when a config does not say [bit/s]


def load_for_config(cfg, data_bitrate: int | None = None, limit_percent: float | None = None) -> BusLoad:
    """The :class:`BusLoad` of a loaded config (``hil.config.Config``: its robot's joints, loop
    rate and bus; the F/T sensor is always on a configured arm). ``[bus] data_bitrate`` is used
    when the config has it, else ``data_bitrate`` (default 5 Mbit/s). The service runs
    :func:`check_bus_load` on it at start."""
    bus = cfg.bus
    dbr = data_bitrate or getattr(bus, "data_bitrate", None) or DEFAULT_DATA_BITRATE
    return bus_load(cfg.robot.n_joints, cfg.loop.rate_hz, ft=True, bitrate=bus.bitrate, fd=bus.fd,
                    data_bitrate=dbr if bus.fd else None,
                    limit_percent=DEFAULT_LIMIT_PERCENT if limit_percent is None else limit_percent)

