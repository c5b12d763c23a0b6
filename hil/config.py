"""One TOML file → frozen dataclasses, validated at load; and back (:meth:`Config.to_toml`).

Every error names the key, the value found and what is allowed, and is a
:class:`~hil.errors.ConfigError`; each section has one short reader (``_robot``, ``_loop``, ...)
that names each key once through :class:`hil.config_fields.Section`. The vocabularies are enums:
:class:`RobotKind`, :class:`control.model.TaskSpace`, :class:`BusInterface`,
:class:`control.laws.Law`, :class:`hil.safety.StopCategory`.

A log records :meth:`Config.to_toml`, the effective values (after any ``dataclasses.replace`` or
reload), which parse back to the same :class:`Config`; and the facts its readers need without
the parser (:meth:`Config.as_record`, read by :func:`logs.reader.recorded_config`).
"""
from __future__ import annotations

import dataclasses
import enum
import tomllib
from dataclasses import dataclass
from importlib import resources
from pathlib import Path

import numpy as np

from control.laws import Law
from control.model import TaskSpace
from control.rendering import FORCE_LOOP_STEPS
from drivers.joints import joints_from_list
from hil.config_fields import REQUIRED, Section, degrees_back, endpoint_problem, path_kind, toml_value
from hil.errors import ConfigError, SetpointError
from hil.live import parse_address  # (the Foxglove SDK itself loads only when a server starts)
from hil.safety import StopCategory
from hil.setpoint import parse_setpoint
from logs.schema import CONFIG_RECORD_FORMAT

__all__ = ["Config", "FtConfig", "FtDeviceKind", "RobotConfig",
           "LoopConfig", "BusConfig", "ZenohConfig", "ControllerConfig",
           "LimitsConfig", "SafetyConfig", "SimConfig", "RecordConfig",
           "LiveConfig", "RobotKind", "BusInterface",
           "Law", "TaskSpace", "StopCategory", "endpoint_problem", "parse_config", "load_config",
           "embedded_default", "embedded_default_text", "SECTIONS", "LIVE_SECTIONS"]

EMBEDDED_DEFAULT = "embedded-sim.toml"
PANDA_JOINTS = 7


class RobotKind(enum.StrEnum):
    """``[robot] model``: where the arm's kinematics and dynamics come from."""

    PLANAR = "planar"  # uniform rods: links_m, masses_kg
    PANDA = "panda"  # the shipped Franka Panda URDF
    URDF = "urdf"  # a URDF file by path, with its tip frame


class BusInterface(enum.StrEnum):
    """``[bus] interface``: the CAN bus the loop opens (drivers.bus.open_bus)."""

    INPROC = "inproc"  # this project's fast in-process bus
    VIRTUAL = "virtual"  # python-can's in-process bus
    SOCKETCAN = "socketcan"  # a Linux CAN interface (vcan or a real one)


IN_PROCESS_BUSES = (BusInterface.INPROC, BusInterface.VIRTUAL)


@dataclass(frozen=True)
class RobotConfig:
    name: str
    model: RobotKind
    links_m: tuple[float, ...]  # planar only
    masses_kg: tuple[float, ...]  # planar only
    gravity_m_s2: tuple[float, float, float]
    q_init_rad: tuple[float, ...]
    task_space: TaskSpace = TaskSpace.XY
    urdf: str | None = None
    tip_frame: str | None = None
    joints: int = 0  # from the model; set at load

    @property
    def n_joints(self) -> int:
        return self.joints or len(self.links_m)

    @property
    def task_dim(self) -> int:
        return TaskSpace(self.task_space).dim

    @property
    def position_dim(self) -> int:
        return 3 if self.task_space == TaskSpace.SPATIAL else 2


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
class ControllerConfig:
    law: Law
    gravity_compensation: bool
    x0_m: tuple[float, ...]
    stiffness_n_m: tuple[tuple[float, ...], ...]
    damping_n_s_m: tuple[tuple[float, ...], ...]
    max_x0_speed_m_s: float
    max_stiffness_rate_n_m_s: float
    max_damping_rate_n_s_m_s: float
    inertia_kg: tuple[tuple[float, ...], ...]
    max_inertia_rate_kg_s: float
    setpoint_timeout_s: float  # a moving stream (V0 != 0) silent this long → hold the pose
    max_rotation_speed_rad_s: float = 1.0  # smoothing of the orientation part of X0
    max_wrench_rate_n_s: float = 200.0  # smoothing of the feed-forward wrench


@dataclass(frozen=True)
class LimitsConfig:
    torque_nm: tuple[float, ...]
    stiffness_max_n_m: float
    damping_max_n_s_m: float
    inertia_min_kg: float
    inertia_max_kg: float
    wrench_max_n: float
    posture_gain_max: float
    max_x0_step_m: float
    workspace_min_m: tuple[float, ...]
    workspace_max_m: tuple[float, ...]


@dataclass(frozen=True)
class SafetyConfig:
    torque_rate_nm_s: tuple[float, ...]
    joint_min_rad: tuple[float, ...]
    joint_max_rad: tuple[float, ...]
    stale_cycles: int
    ramp_time_s: float
    hold_damping_nm_s: tuple[float, ...]
    reactions: tuple[tuple[str, StopCategory], ...]  # (fault name, its stop category)
    max_cycle_gap_ms: float = 20.0  # longer without a torque command latches schedule_slip
    # Beyond torque (docs/safety.md). Not given: no joint has a brake, and the limits below.
    brakes: tuple[bool, ...] = ()  # per joint: a holding brake (else a stop holds gravity)
    joint_speed_max_rad_s: tuple[float, ...] = ()
    endpoint_speed_max_m_s: float = 1.0
    contact_force_max_n: float = 100.0
    oscillation_reversals: int = 10  # velocity reversals in a window that latch oscillation; 0: off
    oscillation_window_s: float = 0.5
    oscillation_min_speed_rad_s: float = 0.05
    recovery_margin_deg: float = 1.0  # how much further out a joint recovering its range may go
    gain_margin: float = 2.0  # of the gains the sampled loop renders (control/rendering.py)
    force_loop_margin: float = 1.25  # of the inertia law's F/T loop gain (control/rendering.py)
    # F/T force changes reversing in a window that latch force_oscillation; 0: off (docs/safety.md)
    force_oscillation_reversals: int = 40
    force_oscillation_window_s: float = 0.5
    force_oscillation_min_step_n: float = 0.5  # smaller cycle-to-cycle changes are noise, not counted
    force_loop_recheck_hz: float = 4.0  # the inertia law's F/T loop re-checked at the measured pose; 0: off


_T, _R, _H = StopCategory.TORQUE_OFF, StopCategory.RAMP_DOWN, StopCategory.HOLD
REACTION_DEFAULTS = {"stale_state": _R, "stale_ft": _H, "non_finite": _T, "drive_fault": _T,
                     "joint_limit": _H, "bus_error": _R, "schedule_slip": _T, "joint_speed": _H, "oscillation": _H,
                     "endpoint_speed": _H, "contact_force": _H, "ft_overload": _H, "force_oscillation": _H,
                     "force_loop_gain": _H}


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


class FtDeviceKind(enum.StrEnum):
    """``[ft] device``: the force/torque sensor of an arm on [[joint]] drives (a hil-arm arm's
    sensor is on its hil-arm bus, with its drives)."""

    NONE = "none"
    RFT = "rft"  # Robotous RFT on CAN (drivers/rft.py)


@dataclass(frozen=True)
class FtConfig:
    """``[ft]``: the F/T sensor of an arm on [[joint]] drives (drivers.ft_device, drivers.rft).
    The wrench it measures (in its own axes) is turned into F_int, the environment's wrench on
    the end-point in the base frame about the flange, with the sensor's mounting on the flange
    and the tool's weight removed (drivers.ft_device.task_wrench)."""

    device: FtDeviceKind = FtDeviceKind.NONE
    channel: str = ""  # its bus (one of the joints' or its own)
    rx_id: int = 0x64  # the sensor's command ID; it answers on tx_id1, tx_id2
    tx_id1: int = 0x01
    tx_id2: int = 0x02
    output_rate_hz: int = 1000
    filter_cutoff_hz: float = 0.0  # the sensor's own low-pass; 0 = off
    tare: bool = True  # bias at bring-up (with the tool on: then tool_mass_kg = 0)
    max_age_s: float = 0.0  # a sample older than this is stale; 0 = two output periods
    mount_rotation: tuple = ((1.0, 0.0, 0.0), (0.0, 1.0, 0.0), (0.0, 0.0, 1.0))  # the sensor's axes in the flange frame
    mount_offset_m: tuple = (0.0, 0.0, 0.0)  # its origin in the flange frame [m]
    tool_mass_kg: float = 0.0
    tool_com_m: tuple = (0.0, 0.0, 0.0)  # the tool's centre of mass in the sensor frame [m]


@dataclass(frozen=True)
class LiveConfig:
    """``[live]``: the Foxglove live view (hil.live.LiveServer); off unless ``foxglove`` is set."""

    foxglove: str = ""  # "HOST:PORT" (e.g. "127.0.0.1:8765"; port 0: any free one); "" = off
    cycle_rate_hz: float = 50.0  # /hil/cycle samples a second, by the cycles' own time
    state_rate_hz: float = 5.0  # /hil/state messages a second
    events_max: int = 1024  # events waiting for the server thread before the oldest are dropped
    allow_remote: bool = False  # a non-loopback host (the server has no authentication)


@dataclass(frozen=True)
class Config:
    robot: RobotConfig
    loop: LoopConfig
    bus: BusConfig
    zenoh: ZenohConfig
    controller: ControllerConfig
    limits: LimitsConfig
    safety: SafetyConfig
    sim: SimConfig
    record: RecordConfig
    live: LiveConfig = LiveConfig()
    ft: FtConfig = FtConfig()
    # [[joint]] tables: one drive a joint, in the joints' order (drivers.joints.JointSpec; MIT
    # mode and ODrive, over one or several buses). Empty: hil-arm drives on [bus] channel.
    joints: tuple = ()
    source: str = ""  # the text it was parsed from; a log records to_toml(), the effective values

    def to_toml(self) -> str:
        """The effective values as TOML that :func:`parse_config` reads back to this very config
        (every float exact, degrees chosen so they convert back to the same radians)."""
        return _to_toml(self)

    def as_record(self, from_cycle: int = 0) -> dict:
        """What a log records of this config (logs.reader.recorded_config reads it): the TOML of
        the effective values and the facts readers need without the parser, and the first cycle
        it applies to (0 at the start; a reload's next cycle)."""
        return {"format": CONFIG_RECORD_FORMAT, "toml": self.to_toml(), "robot": self.robot.name,
                "rate_hz": self.loop.rate_hz, "embedded": self.sim.embedded, "from_cycle": int(from_cycle)}



SECTIONS = ("robot", "loop", "bus", "zenoh", "controller", "limits", "safety", "sim", "record", "live", "ft")
LIVE_SECTIONS = ("controller", "limits", "safety")  # what a running loop may take (apply_live_config)


# --- the readers, one a section ----------------------------------------------------------------
def _robot(s: Section) -> RobotConfig:
    kind = s.choice("model", RobotKind.PLANAR, RobotKind)
    urdf = tip = None
    links: tuple = ()
    masses: tuple = ()
    if kind is RobotKind.PLANAR:
        links = s.vec("links_m", lo=0, lo_open=True)
        n = len(links)
        if not 1 <= n <= 7:
            raise ConfigError(f"[robot] links_m = {list(links)}: 1 to 7 links are supported, got {n}")
        masses = s.vec("masses_kg", n=n, lo=0, lo_open=True)
        default_space, default_g = TaskSpace.XY, [0.0, -9.81, 0.0]
    else:
        if kind is RobotKind.URDF:
            urdf = s.text("urdf")
            if path_kind(s.where("urdf"), urdf) != "file":
                raise s.fail("urdf", urdf, "no such file")
            tip = s.text("tip_frame")
        q_deg = s.value("q_init_deg", None)
        n = len(q_deg) if isinstance(q_deg, list) else PANDA_JOINTS
        if q_deg is None:
            s.value("q_init_deg")  # (refused as missing)
        if kind is RobotKind.PANDA and n != PANDA_JOINTS:
            raise ConfigError(f"[robot] q_init_deg: the Panda has {PANDA_JOINTS} joints, got {n} values")
        if not 1 <= n <= 7:
            raise ConfigError(f"[robot] q_init_deg: 1 to 7 joints are supported, got {n}")
        default_space, default_g = TaskSpace.SPATIAL, [0.0, 0.0, -9.81]
    name = s.text("name")
    if not all(c.isalnum() or c in "-_" for c in name):
        raise ConfigError(f"[robot] name = {name!r}: use letters, digits, '-' and '_' only "
                          "(it is part of Zenoh key expressions)")
    return RobotConfig(
        name=name, model=kind, links_m=links, masses_kg=masses,
        gravity_m_s2=s.vec("gravity_m_s2", default_g, n=3),
        q_init_rad=s.radians("q_init_deg", n=n),
        task_space=s.choice("task_space", default_space, TaskSpace),
        urdf=urdf, tip_frame=tip, joints=n,
    )


def _loop(s: Section) -> LoopConfig:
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


def _bus(s: Section) -> BusConfig:
    return BusConfig(
        interface=s.choice("interface", BusInterface.INPROC, BusInterface),
        channel=s.text("channel", "hil0"),
        fd=s.flag("fd", False),
        bitrate=s.whole("bitrate", 1_000_000, lo=10_000, hi=1_000_000),
        data_bitrate=s.whole("data_bitrate", BusConfig.data_bitrate, lo=1_000_000, hi=8_000_000),
    )


def _zenoh(s: Section) -> ZenohConfig:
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


def _limits(s: Section, robot: RobotConfig) -> LimitsConfig:
    n, pd = robot.n_joints, robot.position_dim
    limits = LimitsConfig(
        torque_nm=s.vec("torque_nm", n=n, lo=0, lo_open=True),
        stiffness_max_n_m=s.num("stiffness_max_n_m", 5000.0, lo=0, lo_open=True),
        damping_max_n_s_m=s.num("damping_max_n_s_m", 500.0, lo=0, lo_open=True),
        inertia_min_kg=s.num("inertia_min_kg", 0.2, lo=0, lo_open=True),
        inertia_max_kg=s.num("inertia_max_kg", 50.0, lo=0, lo_open=True),
        wrench_max_n=s.num("wrench_max_n", 50.0, lo=0),
        posture_gain_max=s.num("posture_gain_max", 100.0, lo=0),
        max_x0_step_m=s.num("max_x0_step_m", 0.3, lo=0, lo_open=True),
        workspace_min_m=s.vec("workspace_min_m", [-2.0] * pd, n=pd),
        workspace_max_m=s.vec("workspace_max_m", [2.0] * pd, n=pd),
    )
    if any(lo >= hi for lo, hi in zip(limits.workspace_min_m, limits.workspace_max_m)):
        raise ConfigError(f"[limits] workspace_min_m = {list(limits.workspace_min_m)} must be below "
                          f"workspace_max_m = {list(limits.workspace_max_m)} on every axis")
    return limits


def _controller(s: Section, robot: RobotConfig, limits: LimitsConfig) -> ControllerConfig:
    m = robot.task_dim
    controller = ControllerConfig(
        law=s.choice("law", Law.STIFFNESS, Law),
        gravity_compensation=s.flag("gravity_compensation", True),
        x0_m=s.vec("x0_m", n=m),
        stiffness_n_m=s.gain("stiffness_n_m", REQUIRED, m),
        damping_n_s_m=s.gain("damping_n_s_m", REQUIRED, m),
        max_x0_speed_m_s=s.num("max_x0_speed_m_s", 0.5, lo=0, lo_open=True),
        max_stiffness_rate_n_m_s=s.num("max_stiffness_rate_n_m_s", 2000.0, lo=0, lo_open=True),
        max_damping_rate_n_s_m_s=s.num("max_damping_rate_n_s_m_s", 200.0, lo=0, lo_open=True),
        inertia_kg=s.gain("inertia_kg", (2.0 * np.eye(m)).tolist(), m),
        max_inertia_rate_kg_s=s.num("max_inertia_rate_kg_s", 10.0, lo=0, lo_open=True),
        setpoint_timeout_s=s.num("setpoint_timeout_s", 0.2, lo=0.001, hi=60.0),
        max_rotation_speed_rad_s=s.num("max_rotation_speed_rad_s", 1.0, lo=0, lo_open=True),
        max_wrench_rate_n_s=s.num("max_wrench_rate_n_s", 200.0, lo=0, lo_open=True),
    )
    _initial_setpoint_within_limits(controller, limits, m, robot.n_joints)
    return controller


def _initial_setpoint_within_limits(controller: ControllerConfig, limits: LimitsConfig, task_dim: int,
                                    n_joints: int) -> None:
    """The configured X0, K, B and M are the loop's first setpoint, and a reload (SIGHUP) makes them
    live at once: they must meet the limits every setpoint message meets (the same validation,
    hil.setpoint.parse_setpoint), each refusal naming its [controller] key."""
    for key, name in (("x0", "x0_m"), ("K", "stiffness_n_m"), ("B", "damping_n_s_m"), ("M", "inertia_kg")):
        value = np.array(getattr(controller, name), dtype=float).tolist()
        try:
            parse_setpoint({key: value}, limits, task_dim, n_joints)
        except SetpointError as exc:
            raise ConfigError(f"[controller] {name}: {exc} (the first setpoint must meet the [limits] every "
                              "setpoint meets)") from None


def _reactions(s: Section) -> tuple[tuple[str, StopCategory], ...]:
    r = s.value("reactions", {})
    if not isinstance(r, dict):
        raise ConfigError(f"[safety.reactions]: must be a table of fault = category, got {r!r}")
    unknown = sorted(set(r) - set(REACTION_DEFAULTS))
    if unknown:
        raise ConfigError(f"[safety.reactions] unknown fault(s) {unknown}; allowed are {sorted(REACTION_DEFAULTS)}")
    reactions = []
    for name, default in REACTION_DEFAULTS.items():
        v = r.get(name, default)
        if v not in (0, 1, 2) or isinstance(v, bool):
            raise ConfigError(f"[safety.reactions] {name} = {v!r}: allowed stop categories are 0 (torque off), "
                              "1 (ramp down then disable), 2 (hold with damping)")
        reactions.append((name, StopCategory(int(v))))
    return tuple(reactions)


def _safety(s: Section, robot: RobotConfig, loop: LoopConfig) -> SafetyConfig:
    n = robot.n_joints
    reactions = _reactions(s)
    safety = SafetyConfig(
        torque_rate_nm_s=s.vec("torque_rate_nm_s", [2000.0] * n, n=n, lo=0, lo_open=True),
        joint_min_rad=s.radians("joint_min_deg", [-180.0] * n, n=n),
        joint_max_rad=s.radians("joint_max_deg", [180.0] * n, n=n),
        stale_cycles=s.whole("stale_cycles", 3, lo=1, hi=1000),
        ramp_time_s=s.num("ramp_time_s", 0.2, lo=0, hi=10.0, lo_open=True),
        hold_damping_nm_s=s.vec("hold_damping_nm_s", [1.0] * n, n=n, lo=0),
        reactions=reactions,
        # (the drives' watchdog time, 20 ms by default here and in the sim; at least 2 periods)
        max_cycle_gap_ms=s.num("max_cycle_gap_ms", 20.0, lo=2e3 / loop.rate_hz, hi=10_000.0),
        brakes=s.flags("brakes", [False] * n, n=n),
        joint_speed_max_rad_s=s.vec("joint_speed_max_rad_s", [3.0] * n, n=n, lo=0, lo_open=True),
        endpoint_speed_max_m_s=s.num("endpoint_speed_max_m_s", 1.0, lo=0, hi=100.0, lo_open=True),
        contact_force_max_n=s.num("contact_force_max_n", 100.0, lo=0, hi=1e5, lo_open=True),
        oscillation_reversals=s.whole("oscillation_reversals", 10, lo=0, hi=10_000),
        oscillation_window_s=s.num("oscillation_window_s", 0.5, lo=0, hi=60.0, lo_open=True),
        oscillation_min_speed_rad_s=s.num("oscillation_min_speed_rad_s", 0.05, lo=0, hi=100.0),
        recovery_margin_deg=s.num("recovery_margin_deg", 1.0, lo=0, hi=90.0),
        gain_margin=s.num("gain_margin", 2.0, lo=1.0, hi=100.0),
        force_loop_margin=s.num("force_loop_margin", 1.25, lo=1.0, hi=100.0),
        force_oscillation_reversals=s.whole("force_oscillation_reversals", 40, lo=0, hi=100_000),
        force_oscillation_window_s=s.num("force_oscillation_window_s", 0.5, lo=0, hi=60.0, lo_open=True),
        force_oscillation_min_step_n=s.num("force_oscillation_min_step_n", 0.5, lo=0, hi=1000.0, lo_open=True),
        # (a re-check is spread over FORCE_LOOP_STEPS cycles, one part a cycle: at most every other
        # cycle carries one)
        force_loop_recheck_hz=s.num("force_loop_recheck_hz", min(4.0, loop.rate_hz / (2 * FORCE_LOOP_STEPS)), lo=0,
                                    hi=loop.rate_hz / (2 * FORCE_LOOP_STEPS)),
    )
    window = int(round(safety.force_oscillation_window_s * loop.rate_hz))
    if safety.force_oscillation_reversals > max(1, window):
        raise ConfigError(f"[safety] force_oscillation_reversals = {safety.force_oscillation_reversals}: more "
                          f"reversals than the {max(1, window)} cycles of force_oscillation_window_s = "
                          f"{safety.force_oscillation_window_s:g} s at [loop] rate_hz = {loop.rate_hz:g} (at most one "
                          "a cycle): it could never latch; allowed are 0 (off) to the window's cycles")
    if any(lo >= hi for lo, hi in zip(safety.joint_min_rad, safety.joint_max_rad)):
        raise ConfigError("[safety] joint_min_deg must be below joint_max_deg for every joint")
    if any(not lo <= q <= hi for lo, q, hi in zip(safety.joint_min_rad, robot.q_init_rad, safety.joint_max_rad)):
        raise ConfigError("[robot] q_init_deg must lie inside [safety] joint_min_deg .. joint_max_deg")
    return safety


def _sim(s: Section, bus: BusConfig) -> SimConfig:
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


def _record(s: Section) -> RecordConfig:
    record = RecordConfig(dir=s.text("dir", "runs"))
    if path_kind(s.where("dir"), record.dir) == "file":
        raise ConfigError(f"[record] dir = {record.dir!r} is a file: must be a directory (made when missing)")
    return record


def _live(s: Section) -> LiveConfig:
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


def _ft(s: Section) -> FtConfig:
    from drivers import rft
    from drivers.ft_device import mounting, tool_load

    device = s.choice("device", FtDeviceKind.NONE, FtDeviceKind)
    if device is FtDeviceKind.NONE:
        return FtConfig()
    rate = s.integer("output_rate_hz", 1000, 1, 1000)
    if rate not in rft.OUTPUT_RATES:
        raise ConfigError(f"[ft] output_rate_hz = {rate}: the RFT streams at {sorted(rft.OUTPUT_RATES)} Hz")
    cutoff = s.num("filter_cutoff_hz", 0.0, lo=0.0)
    if cutoff and cutoff not in rft.FILTER_CUTOFFS:
        raise ConfigError(f"[ft] filter_cutoff_hz = {cutoff:g}: 0 (off) or one of {sorted(rft.FILTER_CUTOFFS)} Hz")
    rot = s.value("mount_rotation", FtConfig.mount_rotation)
    off = s.vec("mount_offset_m", list(FtConfig.mount_offset_m), n=3)
    try:
        m = mounting(rot, off)
    except (TypeError, ValueError) as exc:
        raise ConfigError(f"[ft] mount_rotation = {rot!r}: a 3 x 3 rotation, rows of numbers ({exc})") from None
    except ConfigError as exc:
        raise ConfigError(f"[ft] {exc}") from None
    mass, com = s.num("tool_mass_kg", 0.0, lo=0.0), s.vec("tool_com_m", list(FtConfig.tool_com_m), n=3)
    tool_load(mass, com)
    cfg = FtConfig(device=device, channel=s.text("channel"), rx_id=s.integer("rx_id", 0x64, 0, 0x7FF),
                   tx_id1=s.integer("tx_id1", 0x01, 0, 0x7FF), tx_id2=s.integer("tx_id2", 0x02, 0, 0x7FF),
                   output_rate_hz=rate, filter_cutoff_hz=cutoff, tare=s.flag("tare", True),
                   max_age_s=s.num("max_age_s", 0.0, lo=0.0, hi=1.0),
                   mount_rotation=tuple(tuple(float(v) for v in row) for row in m.rotation),
                   mount_offset_m=tuple(off), tool_mass_kg=mass, tool_com_m=tuple(com))
    if len({cfg.rx_id, cfg.tx_id1, cfg.tx_id2}) != 3:
        raise ConfigError(f"[ft] rx_id, tx_id1, tx_id2 = 0x{cfg.rx_id:X}, 0x{cfg.tx_id1:X}, 0x{cfg.tx_id2:X}: "
                          "three different IDs")
    return cfg


def parse_config(text: str, origin: str = "<string>") -> Config:
    """Validate TOML text into a :class:`Config`."""
    try:
        raw = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(f"{origin}: not valid TOML: {exc}") from exc
    unknown = sorted(set(raw) - set(SECTIONS) - {"joint"})
    if unknown:
        raise ConfigError(f"{origin}: unknown section(s) {unknown}; allowed are {list(SECTIONS)} and "
                          "[[joint]] tables")
    sections = {name: Section(raw, name) for name in SECTIONS}
    robot = _robot(sections["robot"])
    loop = _loop(sections["loop"])
    bus = _bus(sections["bus"])
    zenoh = _zenoh(sections["zenoh"])
    limits = _limits(sections["limits"], robot)
    controller = _controller(sections["controller"], robot, limits)
    safety = _safety(sections["safety"], robot, loop)
    sim = _sim(sections["sim"], bus)
    record = _record(sections["record"])
    live = _live(sections["live"])
    ft = _ft(sections["ft"])
    joints = _joints(raw.get("joint"), robot, bus, controller, limits, ft)
    for section in sections.values():  # (after every value: a bad value is named before a typo)
        section.check_unknown()
    return Config(robot, loop, bus, zenoh, controller, limits, safety, sim, record, live, ft=ft, joints=joints,
                  source=text)


def _joints(tables, robot: RobotConfig, bus: BusConfig, controller: ControllerConfig, limits: LimitsConfig,
            ft: FtConfig) -> tuple:
    """``[[joint]]``: a drive per joint (drivers.joints), one table a joint in the joints' order;
    none: the hil-arm drives on ``[bus] channel``."""
    if tables is None:
        if ft.device is not FtDeviceKind.NONE:
            raise ConfigError(f"[ft] device = \"{ft.device}\" is for an arm on [[joint]] drives; a hil-arm arm's "
                              "F/T sensor is on its hil-arm bus: set device = \"none\" or remove [ft]")
        return ()
    joints = joints_from_list(tables)
    if len(joints) != robot.n_joints:
        raise ConfigError(f"[[joint]]: {len(joints)} tables for an arm of {robot.n_joints} joints; give one "
                          "table a joint, in the joints' order")
    from drivers.drive_set import LANE_PROTOCOLS

    hil = [j.name for j in joints if j.protocol == "hil-arm"]
    if hil:
        raise ConfigError(f"[[joint]] {', '.join(hil)}: protocol 'hil-arm' is configured by [robot] and [bus] "
                          f"(no [[joint]] tables); [[joint]] tables are for protocols {list(LANE_PROTOCOLS)}")
    later = [f"{j.name} ({j.protocol})" for j in joints if j.protocol not in LANE_PROTOCOLS]
    if later:
        raise ConfigError(f"[[joint]] {', '.join(later)}: the loop does not drive this protocol yet (its codec and "
                          f"simulated twin exist, docs/drives/); the loop drives {list(LANE_PROTOCOLS)}")
    moteus = [j.name for j in joints if j.protocol == "moteus"]
    if moteus and not bus.fd:
        raise ConfigError(f"[[joint]] {', '.join(moteus)}: moteus speaks CAN FD (16-byte frames, bit-rate switch); "
                          "set [bus] fd = true")
    if bus.fd and len(moteus) != len(joints):
        classic = [f"{j.name} ({j.protocol})" for j in joints if j.protocol != "moteus"]
        raise ConfigError(f"[bus] fd = true: {', '.join(classic)} speak classic CAN; CAN FD is for an arm of moteus "
                          "servos only (set fd = false)")
    if controller.law == Law.INERTIA and ft.device is FtDeviceKind.NONE:
        raise ConfigError("[controller] law = \"inertia\" needs a force/torque sensor, and this arm has none "
                          "([ft] device = \"none\"): configure one in [ft], or use law = \"stiffness\"")
    for j, limit in zip(joints, limits.torque_nm):
        if j.ranges is not None:
            # An MIT frame cannot carry more than ±t_max (the codec clamps): a larger limit would
            # let the safety stage pass torques the drive never applies.
            t_joint = abs(j.torque_to_joint(j.ranges.t_max))
            if limit > t_joint * (1 + 1e-12):
                raise ConfigError(f"[limits] torque_nm = {limit:g} for joint {j.name}: more than its drive's "
                                  f"range ±{t_joint:g} N m (t_max {j.ranges.t_max:g} of "
                                  f"{j.model or 'its [[joint]] table'}); at most {t_joint:g}")
    return joints


# --- back to TOML ------------------------------------------------------------------------------
def _config_tables(cfg: Config) -> dict[str, dict]:
    r, sf = cfg.robot, cfg.safety
    robot: dict = {"name": r.name, "model": r.model}
    if r.model == RobotKind.PLANAR:
        robot |= {"links_m": r.links_m, "masses_kg": r.masses_kg}
    if r.model == RobotKind.URDF:
        robot |= {"urdf": r.urdf, "tip_frame": r.tip_frame}
    robot |= {"gravity_m_s2": r.gravity_m_s2, "q_init_deg": tuple(map(degrees_back, r.q_init_rad)),
              "task_space": r.task_space}
    safety = {f.name: getattr(sf, f.name) for f in dataclasses.fields(sf)
              if f.name not in ("joint_min_rad", "joint_max_rad", "reactions")}
    safety |= {"joint_min_deg": tuple(map(degrees_back, sf.joint_min_rad)),
               "joint_max_deg": tuple(map(degrees_back, sf.joint_max_rad))}
    tables = {"robot": robot}
    for name in SECTIONS[1:]:
        if name == "safety":
            tables["safety"] = safety
            tables["safety.reactions"] = {fault: int(category) for fault, category in sf.reactions}
        else:
            section = getattr(cfg, name)
            tables[name] = {f.name: getattr(section, f.name) for f in dataclasses.fields(section)}
            if name == "ft" and section.device is FtDeviceKind.NONE:
                tables[name] = {"device": section.device}  # (no sensor: its other keys are not read)
    return tables


def _to_toml(cfg: Config) -> str:
    lines = ["# The effective config of this run (hil.config.Config.to_toml)."]
    for name, table in _config_tables(cfg).items():
        lines += ["", f"[{name}]"]
        lines += [f"{key} = {toml_value(v)}" for key, v in table.items() if v is not None]
    for j in cfg.joints:
        lines += ["", "[[joint]]"]
        lines += [f"{key} = {toml_value(v)}" for key, v in joint_table(j).items()]
    return "\n".join(lines) + "\n"


def joint_table(j) -> dict:
    """A JointSpec as the ``[[joint]]`` table that reads back to it (MIT ranges as numbers)."""
    out = {f.name: getattr(j, f.name) for f in dataclasses.fields(j) if f.name != "ranges"}
    if j.ranges is not None:
        out |= j.ranges._asdict()
    return {k: v for k, v in out.items() if v is not None}


def load_config(path: str | Path) -> Config:
    p = Path(path)
    try:
        text = p.read_text(encoding="utf-8")
    except OSError as exc:
        raise ConfigError(f"cannot read config file {p}: {exc.strerror}") from exc
    except UnicodeDecodeError as exc:
        raise ConfigError(f"config file {p} is not UTF-8 text (byte {exc.start}): TOML must be UTF-8") from exc
    return parse_config(text, str(p))


def embedded_default_text() -> str:
    return resources.files("hil").joinpath("configs", EMBEDDED_DEFAULT).read_text()


def shipped_config(name: str) -> Config:
    """A config shipped in hil/configs, by file name."""
    return parse_config(resources.files("hil").joinpath("configs", name).read_text(), f"hil/configs/{name}")


def embedded_default() -> Config:
    """The shipped config that runs the sim target inside the process, on the virtual bus."""
    return parse_config(embedded_default_text(), f"hil/configs/{EMBEDDED_DEFAULT}")
