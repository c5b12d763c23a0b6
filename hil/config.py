"""One TOML file → frozen dataclasses, validated at load.

Every error names the key, the value found and what is allowed, and is a
:class:`~hil.errors.ConfigError`. Nothing outside this module reads the TOML.
"""
from __future__ import annotations

import ipaddress
import math
import os
import tomllib
from dataclasses import dataclass
from importlib import resources
from pathlib import Path
from typing import Any

import numpy as np

from hil.errors import ConfigError, SetpointError

EMBEDDED_DEFAULT = "embedded-sim.toml"


ROBOT_MODELS = ("planar", "panda", "urdf")
TASK_SPACES = {"xy": 2, "xyphi": 3, "spatial": 6}
PANDA_JOINTS = 7


@dataclass(frozen=True)
class RobotConfig:
    name: str
    model: str  # "planar" (uniform rods: links_m, masses_kg), "panda" (shipped URDF), "urdf"
    links_m: tuple[float, ...]  # planar only
    masses_kg: tuple[float, ...]  # planar only
    gravity_m_s2: tuple[float, float, float]
    q_init_rad: tuple[float, ...]
    task_space: str = "xy"
    urdf: str | None = None
    tip_frame: str | None = None
    joints: int = 0  # from the model; set at load

    @property
    def n_joints(self) -> int:
        return self.joints or len(self.links_m)

    @property
    def task_dim(self) -> int:
        return TASK_SPACES[self.task_space]

    @property
    def position_dim(self) -> int:
        return 3 if self.task_space == "spatial" else 2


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

    @property
    def period_ns(self) -> int:
        return int(round(1e9 / self.rate_hz))


@dataclass(frozen=True)
class BusConfig:
    interface: str
    channel: str
    fd: bool
    bitrate: int
    data_bitrate: int = 5_000_000  # CAN FD data phase [bit/s]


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


@dataclass(frozen=True)
class ControllerConfig:
    law: str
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
    reactions: tuple[tuple[str, int], ...]  # (fault name, stop category 0/1/2)
    max_cycle_gap_ms: float = 20.0  # longer without a torque command latches schedule_slip


REACTION_DEFAULTS = {"stale_state": 1, "stale_ft": 2, "non_finite": 0, "drive_fault": 0,
                     "joint_limit": 2, "bus_error": 1, "schedule_slip": 0, "joint_speed": 2, "oscillation": 2,
                     "endpoint_speed": 2, "contact_force": 2}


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
    source: str  # the TOML text, recorded in the MCAP metadata


# --- validation helpers ------------------------------------------------------------------------
_MISSING = object()


def _req(table: dict, section: str, key: str, default: Any = _MISSING) -> Any:
    if key in table:
        return table[key]
    if default is _MISSING:
        raise ConfigError(f"[{section}] {key}: missing; it is required")
    return default


def _num(section: str, key: str, value: Any, lo: float | None = None, hi: float | None = None,
         lo_open: bool = False) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value):
        raise ConfigError(f"[{section}] {key} = {value!r}: must be a finite number")
    bad_lo = lo is not None and (value <= lo if lo_open else value < lo)
    bad_hi = hi is not None and value > hi
    if bad_lo or bad_hi:
        lo_s = "-inf" if lo is None else f"{lo}"
        hi_s = "inf" if hi is None else f"{hi}"
        bracket = "(" if lo_open else "["
        raise ConfigError(f"[{section}] {key} = {value!r}: allowed range is {bracket}{lo_s}, {hi_s}]")
    return float(value)


def _int(section: str, key: str, value: Any, lo: int, hi: int) -> int:
    if isinstance(value, bool) or not isinstance(value, int) or not lo <= value <= hi:
        raise ConfigError(f"[{section}] {key} = {value!r}: must be an integer in [{lo}, {hi}]")
    return value


def _vec(section: str, key: str, value: Any, n: int | None = None, lo=None, lo_open=False) -> tuple:
    if not isinstance(value, list):
        raise ConfigError(f"[{section}] {key} = {value!r}: must be a list of numbers")
    if n is not None and len(value) != n:
        raise ConfigError(f"[{section}] {key} = {value!r}: must have {n} entries, has {len(value)}")
    return tuple(_num(section, f"{key}[{i}]", v, lo=lo, lo_open=lo_open) for i, v in enumerate(value))


def psd_problem(a: np.ndarray) -> tuple[str | None, np.ndarray]:
    """Why the square matrix ``a`` is not a valid gain (symmetric positive semi-definite, to a
    tolerance relative to its size), or None; with its eigenvalues. Used by config and setpoints."""
    tol = 1e-9 * max(1.0, float(np.abs(a).max()))
    if not np.allclose(a, a.T, rtol=0, atol=tol):
        return "must be symmetric", np.array([])
    eig = np.linalg.eigvalsh(0.5 * a + 0.5 * a.T)  # (halves first: no overflow to inf near float max)
    if eig.min() < -tol:
        return f"must be positive semi-definite (smallest eigenvalue {eig.min():.6g})", eig
    return None, eig


def _mat(section: str, key: str, value: Any, n: int) -> tuple:
    if not isinstance(value, list) or len(value) != n:
        raise ConfigError(f"[{section}] {key} = {value!r}: must be a {n}x{n} list of lists")
    rows = tuple(_vec(section, f"{key}[{i}]", row, n) for i, row in enumerate(value))
    problem, _ = psd_problem(np.array(rows))
    if problem:
        raise ConfigError(f"[{section}] {key} = {value!r}: {problem}")
    return rows


def _str(section: str, key: str, value: Any, allowed: tuple[str, ...] | None = None) -> str:
    if not isinstance(value, str) or not value:
        raise ConfigError(f"[{section}] {key} = {value!r}: must be a non-empty string")
    if allowed is not None and value not in allowed:
        raise ConfigError(f"[{section}] {key} = {value!r}: allowed values are {list(allowed)}")
    return value


def _bool(section: str, key: str, value: Any) -> bool:
    if not isinstance(value, bool):
        raise ConfigError(f"[{section}] {key} = {value!r}: must be true or false")
    return value


def _cpu(section: str, key: str, value: Any) -> str | int:
    if value in ("auto", "off"):
        return value
    allowed = sorted(os.sched_getaffinity(0))
    if isinstance(value, int) and not isinstance(value, bool) and value in allowed:
        return value
    raise ConfigError(f"[{section}] {key} = {value!r}: allowed are \"auto\", \"off\" or a CPU this process "
                      f"may run on: {', '.join(map(str, allowed))}")


def _pulses(section: str, key: str, value: Any) -> tuple:
    if not isinstance(value, list):
        raise ConfigError(f"[{section}] {key} = {value!r}: must be a list of [start_s, duration_s, fx, fy, fz]")
    out = []
    for i, p in enumerate(value):
        v = _vec(section, f"{key}[{i}]", p, 5)
        if v[0] < 0 or v[1] <= 0:
            raise ConfigError(f"[{section}] {key}[{i}] = {list(p)}: start_s must be >= 0 and duration_s > 0")
        out.append(v)
    return tuple(out)


def _path_kind(section: str, key: str, value: str) -> str | None:
    """"file", "dir" or None (nothing there) for a path from the config; a path the system
    cannot even look at (too long, a NUL in it) is the config's error, named."""
    try:
        p = Path(value)
        return "file" if p.is_file() else "dir" if p.is_dir() else None
    except (OSError, ValueError) as exc:
        raise ConfigError(f"[{section}] {key} = {value[:80]!r}{'...' if len(value) > 80 else ''}: "
                          f"not a usable path ({exc.strerror if isinstance(exc, OSError) else exc})") from None


def _security_file(section: str, key: str, value: Any) -> str | None:
    if value is None:
        return None
    if not isinstance(value, str) or _path_kind(section, key, value) != "file":
        raise ConfigError(f"[{section}] {key} = {value!r}: must be the path of an existing Zenoh "
                          "JSON5 config file")
    return value


def _endpoints(section: str, key: str, value: Any) -> tuple[str, ...]:
    if not isinstance(value, list) or not all(isinstance(v, str) for v in value):
        raise ConfigError(f"[{section}] {key} = {value!r}: must be a list of endpoint strings")
    for v in value:
        problem = endpoint_problem(v)
        if problem:
            raise ConfigError(f"[{section}] {key}: {problem}")
    return tuple(value)


def endpoint_problem(endpoint: str) -> str | None:
    """What is wrong with a Zenoh endpoint, or None: PROTO/HOST:PORT with PROTO tcp, tls, quic or
    udp, a port 1-65535, and never a multicast address (it would send beyond this machine; Zenoh
    refuses it anyway, later and less clearly)."""
    proto, _, rest = endpoint.partition("/")
    host, sep, port = rest.rpartition(":")
    if proto not in ("tcp", "tls", "quic", "udp") or not sep or not host or not port.isdigit() \
            or not 1 <= int(port) <= 65535:
        return (f"endpoint {endpoint!r} must look like 'tcp/127.0.0.1:7447' (tcp, tls, quic or udp, "
                "a host, a port 1-65535)")
    try:
        addr = ipaddress.ip_address(host.strip("[]"))
    except ValueError:
        return None  # a host name
    if addr.is_multicast:
        return f"endpoint {endpoint!r} is a multicast address: only unicast endpoints are allowed"
    return None


class _Table(dict):
    """A config section that remembers which keys were looked up: the others are refused."""

    def __init__(self, name: str, items: dict):
        super().__init__(items)
        self.name = name
        self.asked: set[str] = set()

    def __contains__(self, key) -> bool:
        self.asked.add(key)
        return super().__contains__(key)

    def __getitem__(self, key):
        self.asked.add(key)
        return super().__getitem__(key)

    def get(self, key, default=None):
        self.asked.add(key)
        return super().get(key, default)

    def check_unknown(self) -> None:
        unknown = sorted(set(self) - self.asked)
        if unknown:
            raise ConfigError(f"[{self.name}] unknown key(s) {unknown} (a typo, or not used with this "
                              f"[robot] model); allowed are {sorted(self.asked)}")


def _table(raw: dict, name: str, tables: list | None = None) -> _Table:
    t = raw.get(name, {})
    if not isinstance(t, dict):
        raise ConfigError(f"[{name}]: must be a table, got {t!r}")
    table = _Table(name, t)
    if tables is not None:
        tables.append(table)
    return table


SECTIONS = ("robot", "loop", "bus", "zenoh", "controller", "limits", "safety", "sim", "record")


def _initial_setpoint_within_limits(controller: ControllerConfig, limits: LimitsConfig, task_dim: int,
                                    n_joints: int) -> None:
    """The configured X0, K, B and M are the loop's first setpoint, and a reload (SIGHUP) makes them
    live at once: they must meet the limits every setpoint message meets (the same validation,
    hil.setpoint.parse_setpoint), each refusal naming its [controller] key."""
    from hil.setpoint import parse_setpoint  # (hil.setpoint imports this module)

    for key, name in (("x0", "x0_m"), ("K", "stiffness_n_m"), ("B", "damping_n_s_m"), ("M", "inertia_kg")):
        value = np.array(getattr(controller, name), dtype=float).tolist()
        try:
            parse_setpoint({key: value}, limits, task_dim, n_joints)
        except SetpointError as exc:
            raise ConfigError(f"[controller] {name}: {exc} (the first setpoint must meet the [limits] every "
                              "setpoint meets)") from None


def parse_config(text: str, origin: str = "<string>") -> Config:
    """Validate TOML text into a :class:`Config`."""
    try:
        raw = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(f"{origin}: not valid TOML: {exc}") from exc
    unknown = sorted(set(raw) - set(SECTIONS))
    if unknown:
        raise ConfigError(f"{origin}: unknown section(s) {unknown}; allowed are {list(SECTIONS)}")
    tables: list[_Table] = []

    t = _table(raw, "robot", tables)
    kind = _str("robot", "model", _req(t, "robot", "model", "planar"), ROBOT_MODELS)
    urdf = tip = None
    links: tuple = ()
    masses: tuple = ()
    if kind == "planar":
        links = _vec("robot", "links_m", _req(t, "robot", "links_m"), lo=0, lo_open=True)
        n = len(links)
        if not 1 <= n <= 7:
            raise ConfigError(f"[robot] links_m = {list(links)}: 1 to 7 links are supported, got {n}")
        masses = _vec("robot", "masses_kg", _req(t, "robot", "masses_kg"), n, lo=0, lo_open=True)
        default_space, default_g = "xy", [0.0, -9.81, 0.0]
    else:
        if kind == "urdf":
            urdf = _str("robot", "urdf", _req(t, "robot", "urdf"))
            if _path_kind("robot", "urdf", urdf) != "file":
                raise ConfigError(f"[robot] urdf = {urdf!r}: no such file")
            tip = _str("robot", "tip_frame", _req(t, "robot", "tip_frame"))
        n = len(_req(t, "robot", "q_init_deg")) if isinstance(t.get("q_init_deg"), list) else PANDA_JOINTS
        if kind == "panda" and n != PANDA_JOINTS:
            raise ConfigError(f"[robot] q_init_deg: the Panda has {PANDA_JOINTS} joints, got {n} values")
        if not 1 <= n <= 7:
            raise ConfigError(f"[robot] q_init_deg: 1 to 7 joints are supported, got {n}")
        default_space, default_g = "spatial", [0.0, 0.0, -9.81]
    robot = RobotConfig(
        name=_str("robot", "name", _req(t, "robot", "name")),
        model=kind,
        links_m=links,
        masses_kg=masses,
        gravity_m_s2=_vec("robot", "gravity_m_s2", _req(t, "robot", "gravity_m_s2", default_g), 3),
        q_init_rad=tuple(float(v) for v in np.deg2rad(_vec("robot", "q_init_deg", _req(t, "robot", "q_init_deg"), n))),
        task_space=_str("robot", "task_space", _req(t, "robot", "task_space", default_space), tuple(TASK_SPACES)),
        urdf=urdf, tip_frame=tip, joints=n,
    )
    if not all(c.isalnum() or c in "-_" for c in robot.name):
        raise ConfigError(f"[robot] name = {robot.name!r}: use letters, digits, '-' and '_' only "
                          "(it is part of Zenoh key expressions)")

    t = _table(raw, "loop", tables)
    loop = LoopConfig(
        rate_hz=_num("loop", "rate_hz", _req(t, "loop", "rate_hz", 1000.0), 10.0, 4000.0),
        spin_us=_num("loop", "spin_us", _req(t, "loop", "spin_us", 300.0), 0.0, 5000.0),
        reply_timeout_us=_num("loop", "reply_timeout_us", _req(t, "loop", "reply_timeout_us", 500.0), 10.0, 100000.0),
        cpu_affinity=_cpu("loop", "cpu_affinity", _req(t, "loop", "cpu_affinity", "auto")),
        sched_fifo_priority=int(_num("loop", "sched_fifo_priority", _req(t, "loop", "sched_fifo_priority", 0), 0, 99)),
        lock_memory=_bool("loop", "lock_memory", _req(t, "loop", "lock_memory", False)),
        cpu_dma_latency_us=int(_num("loop", "cpu_dma_latency_us", _req(t, "loop", "cpu_dma_latency_us", -1), -1, 10000)),
        phase_timing=_bool("loop", "phase_timing", _req(t, "loop", "phase_timing", True)),
    )
    if loop.reply_timeout_us * 1e3 >= loop.period_ns:
        raise ConfigError(f"[loop] reply_timeout_us = {loop.reply_timeout_us}: must be shorter than "
                          f"the period {loop.period_ns / 1e3:.0f} us")

    t = _table(raw, "bus", tables)
    bus = BusConfig(
        interface=_str("bus", "interface", _req(t, "bus", "interface", "inproc"), ("inproc", "virtual", "socketcan")),
        channel=_str("bus", "channel", _req(t, "bus", "channel", "hil0")),
        fd=_bool("bus", "fd", _req(t, "bus", "fd", False)),
        bitrate=int(_num("bus", "bitrate", _req(t, "bus", "bitrate", 1_000_000), 10_000, 1_000_000)),
        data_bitrate=int(_num("bus", "data_bitrate", _req(t, "bus", "data_bitrate", 5_000_000), 1_000_000, 8_000_000)),
    )

    t = _table(raw, "zenoh", tables)
    zenoh = ZenohConfig(
        listen=_endpoints("zenoh", "listen", _req(t, "zenoh", "listen", ["tcp/127.0.0.1:7447"])),
        connect=_endpoints("zenoh", "connect", _req(t, "zenoh", "connect", [])),
        config_file=_security_file("zenoh", "config_file", _req(t, "zenoh", "config_file", None)),
        max_payload_bytes=_int("zenoh", "max_payload_bytes", _req(t, "zenoh", "max_payload_bytes", 65536),
                               256, 16 << 20),
        setpoints_per_cycle=_int("zenoh", "setpoints_per_cycle", _req(t, "zenoh", "setpoints_per_cycle", 2), 1, 64),
        commands_per_cycle=_int("zenoh", "commands_per_cycle", _req(t, "zenoh", "commands_per_cycle", 1), 1, 64),
    )

    t = _table(raw, "limits", tables)
    m = robot.task_dim
    pd = robot.position_dim
    limits = LimitsConfig(
        torque_nm=_vec("limits", "torque_nm", _req(t, "limits", "torque_nm"), n, lo=0, lo_open=True),
        stiffness_max_n_m=_num("limits", "stiffness_max_n_m", _req(t, "limits", "stiffness_max_n_m", 5000.0), 0, lo_open=True),
        damping_max_n_s_m=_num("limits", "damping_max_n_s_m", _req(t, "limits", "damping_max_n_s_m", 500.0), 0, lo_open=True),
        inertia_min_kg=_num("limits", "inertia_min_kg", _req(t, "limits", "inertia_min_kg", 0.2), 0, lo_open=True),
        inertia_max_kg=_num("limits", "inertia_max_kg", _req(t, "limits", "inertia_max_kg", 50.0), 0, lo_open=True),
        wrench_max_n=_num("limits", "wrench_max_n", _req(t, "limits", "wrench_max_n", 50.0), 0),
        posture_gain_max=_num("limits", "posture_gain_max", _req(t, "limits", "posture_gain_max", 100.0), 0),
        max_x0_step_m=_num("limits", "max_x0_step_m", _req(t, "limits", "max_x0_step_m", 0.3), 0, lo_open=True),
        workspace_min_m=_vec("limits", "workspace_min_m", _req(t, "limits", "workspace_min_m", [-2.0] * pd), pd),
        workspace_max_m=_vec("limits", "workspace_max_m", _req(t, "limits", "workspace_max_m", [2.0] * pd), pd),
    )
    if any(lo >= hi for lo, hi in zip(limits.workspace_min_m, limits.workspace_max_m)):
        raise ConfigError(f"[limits] workspace_min_m = {list(limits.workspace_min_m)} must be below "
                          f"workspace_max_m = {list(limits.workspace_max_m)} on every axis")

    t = _table(raw, "controller", tables)
    controller = ControllerConfig(
        law=_str("controller", "law", _req(t, "controller", "law", "stiffness"), ("stiffness", "inertia")),
        gravity_compensation=_bool("controller", "gravity_compensation", _req(t, "controller", "gravity_compensation", True)),
        x0_m=_vec("controller", "x0_m", _req(t, "controller", "x0_m"), m),
        stiffness_n_m=_mat("controller", "stiffness_n_m", _req(t, "controller", "stiffness_n_m"), m),
        damping_n_s_m=_mat("controller", "damping_n_s_m", _req(t, "controller", "damping_n_s_m"), m),
        max_x0_speed_m_s=_num("controller", "max_x0_speed_m_s", _req(t, "controller", "max_x0_speed_m_s", 0.5), 0, lo_open=True),
        max_stiffness_rate_n_m_s=_num("controller", "max_stiffness_rate_n_m_s", _req(t, "controller", "max_stiffness_rate_n_m_s", 2000.0), 0, lo_open=True),
        max_damping_rate_n_s_m_s=_num("controller", "max_damping_rate_n_s_m_s", _req(t, "controller", "max_damping_rate_n_s_m_s", 200.0), 0, lo_open=True),
        inertia_kg=_mat("controller", "inertia_kg", _req(t, "controller", "inertia_kg", (2.0 * np.eye(m)).tolist()), m),
        max_inertia_rate_kg_s=_num("controller", "max_inertia_rate_kg_s", _req(t, "controller", "max_inertia_rate_kg_s", 10.0), 0, lo_open=True),
        setpoint_timeout_s=_num("controller", "setpoint_timeout_s", _req(t, "controller", "setpoint_timeout_s", 0.2), 0.001, 60.0),
        max_rotation_speed_rad_s=_num("controller", "max_rotation_speed_rad_s", _req(t, "controller", "max_rotation_speed_rad_s", 1.0), 0, lo_open=True),
        max_wrench_rate_n_s=_num("controller", "max_wrench_rate_n_s", _req(t, "controller", "max_wrench_rate_n_s", 200.0), 0, lo_open=True),
    )
    _initial_setpoint_within_limits(controller, limits, m, n)

    t = _table(raw, "safety", tables)
    r = t.get("reactions", {})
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
        reactions.append((name, int(v)))
    safety = SafetyConfig(
        torque_rate_nm_s=_vec("safety", "torque_rate_nm_s", _req(t, "safety", "torque_rate_nm_s", [2000.0] * n), n, lo=0, lo_open=True),
        joint_min_rad=tuple(float(v) for v in np.deg2rad(_vec("safety", "joint_min_deg", _req(t, "safety", "joint_min_deg", [-180.0] * n), n))),
        joint_max_rad=tuple(float(v) for v in np.deg2rad(_vec("safety", "joint_max_deg", _req(t, "safety", "joint_max_deg", [180.0] * n), n))),
        stale_cycles=int(_num("safety", "stale_cycles", _req(t, "safety", "stale_cycles", 3), 1, 1000)),
        ramp_time_s=_num("safety", "ramp_time_s", _req(t, "safety", "ramp_time_s", 0.2), 0, 10.0, lo_open=True),
        hold_damping_nm_s=_vec("safety", "hold_damping_nm_s", _req(t, "safety", "hold_damping_nm_s", [1.0] * n), n, lo=0),
        reactions=tuple(reactions),
        # (the drives' watchdog time, 20 ms by default here and in the sim; at least 2 periods)
        max_cycle_gap_ms=_num("safety", "max_cycle_gap_ms", _req(t, "safety", "max_cycle_gap_ms", 20.0),
                              2e3 / loop.rate_hz, 10_000.0),
    )
    if any(lo >= hi for lo, hi in zip(safety.joint_min_rad, safety.joint_max_rad)):
        raise ConfigError("[safety] joint_min_deg must be below joint_max_deg for every joint")
    if any(not lo <= q <= hi for lo, q, hi in zip(safety.joint_min_rad, robot.q_init_rad, safety.joint_max_rad)):
        raise ConfigError("[robot] q_init_deg must lie inside [safety] joint_min_deg .. joint_max_deg")

    t = _table(raw, "sim", tables)
    wall = _req(t, "sim", "wall_x_m", None)
    sim = SimConfig(
        embedded=_bool("sim", "embedded", _req(t, "sim", "embedded", False)),
        substeps=int(_num("sim", "substeps", _req(t, "sim", "substeps", 4), 1, 100)),
        wall_x_m=None if wall is None else _num("sim", "wall_x_m", wall),
        wall_stiffness_n_m=_num("sim", "wall_stiffness_n_m", _req(t, "sim", "wall_stiffness_n_m", 5000.0), 0),
        wall_damping_n_s_m=_num("sim", "wall_damping_n_s_m", _req(t, "sim", "wall_damping_n_s_m", 20.0), 0),
        watchdog_ms=_num("sim", "watchdog_ms", _req(t, "sim", "watchdog_ms", 20.0), 1.0, 1000.0),
        pulses=_pulses("sim", "pulses", _req(t, "sim", "pulses", [])),
        payload_kg=_num("sim", "payload_kg", _req(t, "sim", "payload_kg", 0.0), 0.0, 100.0),
    )
    if sim.embedded and bus.interface not in ("inproc", "virtual"):
        raise ConfigError(f"[sim] embedded = true needs [bus] interface = 'inproc' or 'virtual' "
                          f"(in-process), got {bus.interface!r}")

    t = _table(raw, "record", tables)
    record = RecordConfig(dir=_str("record", "dir", _req(t, "record", "dir", "runs")))
    if _path_kind("record", "dir", record.dir) == "file":
        raise ConfigError(f"[record] dir = {record.dir!r} is a file: must be a directory (made when missing)")
    for table in tables:
        table.check_unknown()
    return Config(robot, loop, bus, zenoh, controller, limits, safety, sim, record, source=text)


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


def embedded_default() -> Config:
    """The shipped config that runs the sim target inside the process, on the virtual bus."""
    return parse_config(embedded_default_text(), f"hil/configs/{EMBEDDED_DEFAULT}")
