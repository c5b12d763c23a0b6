"""The arm's sections of the config: ``[robot]`` (its model), ``[ft]`` (its force/torque sensor)
and ``[[joint]]`` (its drives), each a frozen dataclass with one reader, and the tables that write
them back (:meth:`hil.config.Config.to_toml`).
"""
from __future__ import annotations

import dataclasses
import enum
from dataclasses import dataclass
from typing import TYPE_CHECKING

from control.laws import Law
from control.model import TaskSpace
from drivers.joints import joints_from_list
from hil.config_fields import Section, degrees_back, path_kind
from hil.errors import ConfigError

if TYPE_CHECKING:
    from hil.config_control import ControllerConfig, LimitsConfig
    from hil.config_service import BusConfig

PANDA_JOINTS = 7


class RobotKind(enum.StrEnum):
    """``[robot] model``: where the arm's kinematics and dynamics come from."""

    PLANAR = "planar"  # uniform rods: links_m, masses_kg
    PANDA = "panda"  # the shipped Franka Panda URDF
    URDF = "urdf"  # a URDF file by path, with its tip frame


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


# --- the readers ------------------------------------------------------------------------------
def read_robot(s: Section) -> RobotConfig:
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


def read_ft(s: Section) -> FtConfig:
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


def read_joints(tables, robot: RobotConfig, bus: BusConfig, controller: ControllerConfig, limits: LimitsConfig,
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
def robot_table(r: RobotConfig) -> dict:
    """``[robot]`` as the table that reads back to ``r`` (only the keys its model reads)."""
    robot: dict = {"name": r.name, "model": r.model}
    if r.model == RobotKind.PLANAR:
        robot |= {"links_m": r.links_m, "masses_kg": r.masses_kg}
    if r.model == RobotKind.URDF:
        robot |= {"urdf": r.urdf, "tip_frame": r.tip_frame}
    robot |= {"gravity_m_s2": r.gravity_m_s2, "q_init_deg": tuple(map(degrees_back, r.q_init_rad)),
              "task_space": r.task_space}
    return robot


def ft_table(ft: FtConfig) -> dict:
    """``[ft]`` as the table that reads back to ``ft``."""
    if ft.device is FtDeviceKind.NONE:
        return {"device": ft.device}  # (no sensor: its other keys are not read)
    return {f.name: getattr(ft, f.name) for f in dataclasses.fields(ft)}


def joint_table(j) -> dict:
    """A JointSpec as the ``[[joint]]`` table that reads back to it (MIT ranges as numbers)."""
    out = {f.name: getattr(j, f.name) for f in dataclasses.fields(j) if f.name != "ranges"}
    if j.ranges is not None:
        out |= j.ranges._asdict()
    return {k: v for k, v in out.items() if v is not None}
