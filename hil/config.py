"""One TOML file → frozen dataclasses, validated at load; and back (:meth:`Config.to_toml`).

Every error names the key, the value found and what is allowed, and is a
:class:`~hil.errors.ConfigError`; each section has one short reader (``read_robot``,
``read_loop``, ...) that names each key once through :class:`hil.config_fields.Section`. The
sections live with their readers in three modules, by what they describe: the arm
(:mod:`hil.config_arm`: ``[robot]``, ``[ft]``, ``[[joint]]``), what a running loop may take
(:mod:`hil.config_control`: ``[controller]``, ``[limits]``, ``[safety]``) and how the service runs
and talks (:mod:`hil.config_service`: ``[loop]``, ``[bus]``, ``[zenoh]``, ``[sim]``, ``[record]``,
``[live]``). This module puts them together into :class:`Config`, and every name stays importable
from here. The vocabularies are enums: :class:`RobotKind`, :class:`control.model.TaskSpace`,
:class:`BusInterface`, :class:`control.laws.Law`, :class:`hil.safety.StopCategory`.

A log records :meth:`Config.to_toml`, the effective values (after any ``dataclasses.replace`` or
reload), which parse back to the same :class:`Config`; and the facts its readers need without
the parser (:meth:`Config.as_record`, read by :func:`logs.reader.recorded_config`).
"""
from __future__ import annotations

import dataclasses
import tomllib
from dataclasses import dataclass
from importlib import resources
from pathlib import Path

from control.laws import Law
from control.model import TaskSpace
from hil.config_arm import (PANDA_JOINTS, FtConfig, FtDeviceKind, RobotConfig, RobotKind, ft_table, joint_table,
                            read_ft, read_joints, read_robot, robot_table)
from hil.config_control import (REACTION_DEFAULTS, ControllerConfig, LimitsConfig, SafetyConfig, reactions_table,
                                read_controller, read_limits, read_safety, safety_table)
from hil.config_fields import Section, endpoint_problem, toml_value
from hil.config_service import (IN_PROCESS_BUSES, BusConfig, BusInterface, LiveConfig, LoopConfig, RecordConfig,
                                SimConfig, ZenohConfig, ZenohMode, read_bus, read_live, read_loop, read_record,
                                read_sim, read_zenoh)
from hil.errors import ConfigError
from hil.safety import StopCategory
from logs.schema import CONFIG_RECORD_FORMAT

__all__ = ["Config", "FtConfig", "FtDeviceKind", "RobotConfig",
           "LoopConfig", "BusConfig", "ZenohConfig", "ZenohMode", "ControllerConfig",
           "LimitsConfig", "SafetyConfig", "SimConfig", "RecordConfig",
           "LiveConfig", "RobotKind", "BusInterface", "IN_PROCESS_BUSES", "PANDA_JOINTS", "REACTION_DEFAULTS",
           "Law", "TaskSpace", "StopCategory", "ConfigError", "endpoint_problem", "joint_table", "parse_config",
           "load_config", "shipped_config", "embedded_default", "embedded_default_text", "SECTIONS",
           "LIVE_SECTIONS"]

EMBEDDED_DEFAULT = "embedded-sim.toml"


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
    robot = read_robot(sections["robot"])
    loop = read_loop(sections["loop"])
    bus = read_bus(sections["bus"])
    zenoh = read_zenoh(sections["zenoh"])
    limits = read_limits(sections["limits"], robot)
    controller = read_controller(sections["controller"], robot, limits)
    safety = read_safety(sections["safety"], robot, loop)
    sim = read_sim(sections["sim"], bus)
    record = read_record(sections["record"])
    live = read_live(sections["live"])
    ft = read_ft(sections["ft"])
    joints = read_joints(raw.get("joint"), robot, bus, controller, limits, ft)
    for section in sections.values():  # (after every value: a bad value is named before a typo)
        section.check_unknown()
    return Config(robot, loop, bus, zenoh, controller, limits, safety, sim, record, live, ft=ft, joints=joints,
                  source=text)


# --- back to TOML ------------------------------------------------------------------------------
def _config_tables(cfg: Config) -> dict[str, dict]:
    """Every section's table, in the order of :data:`SECTIONS` (``[safety.reactions]`` after
    ``[safety]``); a section without a writer of its own writes every field."""
    tables = {}
    for name in SECTIONS:
        section = getattr(cfg, name)
        writer = _TABLE_WRITERS.get(name)
        tables[name] = writer(section) if writer else {f.name: getattr(section, f.name)
                                                       for f in dataclasses.fields(section)}
        if name == "safety":
            tables["safety.reactions"] = reactions_table(section)
    return tables


_TABLE_WRITERS = {"robot": robot_table, "safety": safety_table, "ft": ft_table}


def _to_toml(cfg: Config) -> str:
    lines = ["# The effective config of this run (hil.config.Config.to_toml)."]
    for name, table in _config_tables(cfg).items():
        lines += ["", f"[{name}]"]
        lines += [f"{key} = {toml_value(v)}" for key, v in table.items() if v is not None]
    for j in cfg.joints:
        lines += ["", "[[joint]]"]
        lines += [f"{key} = {toml_value(v)}" for key, v in joint_table(j).items()]
    return "\n".join(lines) + "\n"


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
