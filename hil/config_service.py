"""How the service runs a loop and what the loop talks to: ``[loop]`` (its timing), ``[bus]`` (its
CAN bus), ``[zenoh]`` (setpoints, commands, telemetry), ``[sim]`` (the simulated target),
``[record]`` (the log) and ``[live]`` (the Foxglove view), each a frozen dataclass with one reader.
"""
from __future__ import annotations

import enum
from dataclasses import dataclass

from hil.config_fields import Section, path_kind
from hil.errors import ConfigError
from hil.live import parse_address  # (the Foxglove SDK itself loads only when a server starts)


class BusInterface(enum.StrEnum):
    """``[bus] interface``: the CAN bus the loop opens (drivers.bus.open_bus)."""

    INPROC = "inproc"  # this project's fast in-process bus
    VIRTUAL = "virtual"  # python-can's in-process bus
    SOCKETCAN = "socketcan"  # a Linux CAN interface (vcan or a real one)


IN_PROCESS_BUSES = (BusInterface.INPROC, BusInterface.VIRTUAL)


@dataclass(frozen=True)
class LoopConfig:
    rate_hz: float
    spin_us: float  # busy-wait this long before each deadline instead of sleeping
    reply_timeout_us: float  # after SYNC, wait at most this long for all replies
    cpu_affinity: str | int  # "auto" (last CPU), "off", or a CPU number
    sched_fifo_priority: int  # 0 = normal scheduling
    lock_memory: bool  # mlockall
    cpu_dma_latency_us: int  # PM QoS request while running; -1 = none
    phase_timing: bool = True  # time each phase of the cycle (four more clock reads a cycle)
    # Enable the drives at start (the arm moves to hold its X0): only where nobody can be near
    # it, a simulation; a real arm comes up disabled until an operator's ``enable``.
    enable_on_start: bool = False

    @property
    def period_ns(self) -> int:
        return int(round(1e9 / self.rate_hz))


@dataclass(frozen=True)
class BusConfig:
    interface: BusInterface
    channel: str
    fd: bool
    bitrate: int
    data_bitrate: int = 5_000_000  # CAN FD data phase [bit/s]


class ZenohMode(enum.StrEnum):
    """``[zenoh] mode``: how the session joins Zenoh (multicast scouting and gossip off in both)."""

    PEER = "peer"  # listens on its own endpoints; connects to peers or routers named in connect
    CLIENT = "client"  # through the routers in connect only; listens nowhere unless listen is given


@dataclass(frozen=True)
class ZenohConfig:
    listen: tuple[str, ...]
    connect: tuple[str, ...]
    config_file: str | None = None  # Zenoh JSON5 with TLS / user-password / access control
    # What one peer may make the loop do (docs/security.md): a payload longer than this is
    # refused before it is decoded or parsed; at most this many setpoints are validated and
    # commands run a cycle (a stream's newest wins, the older ones are counted as superseded).
    max_payload_bytes: int = 65536
    # (Defaults measured under hil.flood on this 2-CPU VM: with 4 and 4 the operator's steps took
    # 628 us of a 1 ms cycle at p50; each command's parse + reply ~55 us there, a 60 kB verdict
    # ~50-400 us.)
    setpoints_per_cycle: int = 2
    commands_per_cycle: int = 1
    mode: ZenohMode = ZenohMode.PEER
    # hil/<robot>/state messages a second, by cycle count: every round(rate_hz / state_rate_hz)-th
    # cycle (at most every cycle), so a loop at 250 Hz publishes 50 a second as one at 1 kHz does.
    state_rate_hz: float = 50.0

    def state_every(self, loop_rate_hz: float) -> int:
        """The cycles between two hil/<robot>/state messages at ``loop_rate_hz``."""
        return max(1, round(loop_rate_hz / self.state_rate_hz))


@dataclass(frozen=True)
class SimConfig:
    embedded: bool
    substeps: int
    wall_x_m: float | None
    wall_stiffness_n_m: float
    wall_damping_n_s_m: float
    watchdog_ms: float
    pulses: tuple[tuple[float, float, float, float, float], ...] = ()  # (start s, duration s, fx, fy, fz N)
    payload_kg: float = 0.0  # a rigid body held at the end-point (Hogan eq. 12-13)


@dataclass(frozen=True)
class RecordConfig:
    dir: str


@dataclass(frozen=True)
class LiveConfig:
    """``[live]``: the Foxglove live view (hil.live.LiveServer); off unless ``foxglove`` is set."""

    foxglove: str = ""  # "HOST:PORT" (e.g. "127.0.0.1:8765"; port 0: any free one); "" = off
    cycle_rate_hz: float = 50.0  # /hil/cycle samples a second, by the cycles' own time
    state_rate_hz: float = 5.0  # /hil/state messages a second
    events_max: int = 1024  # events waiting for the server thread before the oldest are dropped
    allow_remote: bool = False  # a non-loopback host (the server has no authentication)


# --- the readers ------------------------------------------------------------------------------
def read_loop(s: Section) -> LoopConfig:
    loop = LoopConfig(
        rate_hz=s.num("rate_hz", 1000.0, lo=10.0, hi=4000.0),
        spin_us=s.num("spin_us", 300.0, lo=0.0, hi=5000.0),
        reply_timeout_us=s.num("reply_timeout_us", 500.0, lo=10.0, hi=100000.0),
        cpu_affinity=s.cpu("cpu_affinity", "auto"),
        sched_fifo_priority=s.whole("sched_fifo_priority", 0, lo=0, hi=99),
        lock_memory=s.flag("lock_memory", False),
        cpu_dma_latency_us=s.whole("cpu_dma_latency_us", -1, lo=-1, hi=10000),
        phase_timing=s.flag("phase_timing", True),
        enable_on_start=s.flag("enable_on_start", False),
    )
    if loop.reply_timeout_us * 1e3 >= loop.period_ns:
        raise ConfigError(f"[loop] reply_timeout_us = {loop.reply_timeout_us}: must be shorter than "
                          f"the period {loop.period_ns / 1e3:.0f} us")
    return loop


def read_bus(s: Section) -> BusConfig:
    return BusConfig(
        interface=s.choice("interface", BusInterface.INPROC, BusInterface),
        channel=s.text("channel", "hil0"),
        fd=s.flag("fd", False),
        bitrate=s.whole("bitrate", 1_000_000, lo=10_000, hi=1_000_000),
        data_bitrate=s.whole("data_bitrate", BusConfig.data_bitrate, lo=1_000_000, hi=8_000_000),
    )


def read_zenoh(s: Section) -> ZenohConfig:
    mode = s.choice("mode", ZenohMode.PEER, ZenohMode)
    connect = s.endpoints("connect", [])
    if mode == ZenohMode.CLIENT and not connect:
        raise ConfigError('[zenoh] mode = "client": connect must name the router(s) to go through, '
                          'e.g. connect = ["tcp/127.0.0.1:7447"] (or use mode = "peer")')
    return ZenohConfig(
        # a client is reached through its routers: it listens only where it is told to
        listen=s.endpoints("listen", ["tcp/127.0.0.1:7447"] if mode == ZenohMode.PEER else []),
        connect=connect,
        config_file=s.existing_file("config_file", None, "Zenoh JSON5 config file"),
        max_payload_bytes=s.integer("max_payload_bytes", 65536, 256, 16 << 20),
        setpoints_per_cycle=s.integer("setpoints_per_cycle", 2, 1, 64),
        commands_per_cycle=s.integer("commands_per_cycle", 1, 1, 64),
        mode=mode,
        state_rate_hz=s.num("state_rate_hz", 50.0, lo=0.0, hi=4000.0, lo_open=True),
    )


def read_sim(s: Section, bus: BusConfig) -> SimConfig:
    wall = s.value("wall_x_m", None)
    sim = SimConfig(
        embedded=s.flag("embedded", False),
        substeps=s.whole("substeps", 4, lo=1, hi=100),
        wall_x_m=None if wall is None else s.num("wall_x_m"),
        wall_stiffness_n_m=s.num("wall_stiffness_n_m", 5000.0, lo=0),
        wall_damping_n_s_m=s.num("wall_damping_n_s_m", 20.0, lo=0),
        watchdog_ms=s.num("watchdog_ms", 20.0, lo=1.0, hi=1000.0),
        pulses=s.pulses("pulses", []),
        payload_kg=s.num("payload_kg", 0.0, lo=0.0, hi=100.0),
    )
    if sim.embedded and bus.interface not in IN_PROCESS_BUSES:
        raise ConfigError(f"[sim] embedded = true needs [bus] interface = 'inproc' or 'virtual' "
                          f"(in-process), got {str(bus.interface)!r}")
    return sim


def read_record(s: Section) -> RecordConfig:
    record = RecordConfig(dir=s.text("dir", "runs"))
    if path_kind(s.where("dir"), record.dir) == "file":
        raise ConfigError(f"[record] dir = {record.dir!r} is a file: must be a directory (made when missing)")
    return record


def read_live(s: Section) -> LiveConfig:
    allow_remote = s.flag("allow_remote", False)
    foxglove = s.value("foxglove", "")
    if foxglove != "":
        parse_address(foxglove, allow_remote)  # ConfigError naming [live] foxglove and what is allowed
    return LiveConfig(
        foxglove=foxglove,
        cycle_rate_hz=s.num("cycle_rate_hz", 50.0, lo=0, hi=10_000.0, lo_open=True),
        state_rate_hz=s.num("state_rate_hz", 5.0, lo=0, hi=1000.0, lo_open=True),
        events_max=s.integer("events_max", 1024, 1, 1 << 20),
        allow_remote=allow_remote,
    )
