"""One joint's drive, configured on its own: bus, ids, protocol, model ranges, units.

A :class:`JointSpec` is read from a plain dict (a TOML ``[[joint]]`` table's contents) by
:func:`joint_from_dict`, which names the key and what is allowed for anything wrong. It holds
everything a protocol codec needs to turn device values into joint values, once, at the codec:

- the device reports (and takes) values on one side of its gearbox, ``reports = "output"`` (MIT
  firmware divides by its gear ratio itself) or ``"motor"`` (ODrive has no gear ratio);
- ``direction`` ±1 turns the device's positive sense into the joint's;
- ``zero_offset_rad`` is the output-side device position at the joint's zero.

So, with g = gear_ratio on the motor side and 1 on the output side, and d = direction::

    q   = d * (p_dev / g - zero_offset_rad)       [rad]
    dq  = d * v_dev / g                           [rad/s]
    tau = d * t_dev * g                           [N m]; a command: t_dev = d * tau / g

(a gearbox's losses are not modelled). ``torque_constant_nm_per_a`` is needed only where a
device reports torque as current (ODrive's Iq on fw 0.5).
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any, Mapping

from drivers.motor_models import MitRanges, motor_model
from hil.errors import ConfigError

PROTOCOLS = {"hil-arm": ("1",), "mit": ("katz", "ak", "damiao"), "odrive": ("0.6", "0.5"), "cia402": ("cst",),
             "moteus": ("fd",)}
SIDES = ("output", "motor")
# (a CiA 402 drive counts its motor encoder's increments and its torque is the motor's)
_DEFAULT_SIDE = {"hil-arm": "output", "mit": "output", "odrive": "motor", "cia402": "motor", "moteus": "output"}
# The controller's feedback staleness bound when a joint does not set max_age_s [s]: a
# command-reply or SYNC-driven joint's feedback is judged by presence each cycle; a streamed
# one by age (ODrive's estimates at 1 ms: a sample may be two periods old before it is stale).
_DEFAULT_MAX_AGE_S = {"hil-arm": 0.0, "mit": 0.0, "odrive": 0.0025, "cia402": 0.0, "moteus": 0.0}
_KEYS = ("name", "channel", "protocol", "variant", "command_id", "reply_id", "model", "direction",
         "zero_offset_rad", "gear_ratio", "reports", "torque_constant_nm_per_a", "timeout_s",
         "max_age_s", "feedback_period_s", "p_max", "v_max", "t_max", "kp_max", "kd_max",
         "encoder_increments_per_rev", "velocity_units_per_rev_s", "rated_torque_nm", "max_torque_permille")
# CiA 402 scaling (PROTOCOLS.md 4.2): 0x6064 in increments, 0x606C in the drive's velocity unit,
# 0x6071/0x6077 in per mille of the rated torque 0x6076, limited by 0x6072
_CIA402_KEYS = ("encoder_increments_per_rev", "velocity_units_per_rev_s", "rated_torque_nm", "max_torque_permille")


@dataclass(frozen=True)
class JointSpec:
    """One joint's drive (module doc). ``command_id``: the ID (MIT motor id, ODrive node id,
    hil-arm joint number) it is addressed by; ``reply_id``: the MIT master id its replies come
    on (Katz and AK: shared, default 0; DaMiao: one per motor, never 0), None elsewhere.
    ``ranges``: MIT scaling (None for other protocols). ``timeout_s``: the drive's own command
    timeout, as set in the drive (Katz CAN_TIMEOUT, DaMiao TIMEOUT, ODrive watchdog) [s], used
    by its simulated twin and the docs; ``max_age_s``: how old a streamed sample may be [s];
    ``feedback_period_s``: a streamed drive's feedback period (ODrive encoder_msg_rate_ms).
    CiA 402: ``encoder_increments_per_rev``, ``velocity_units_per_rev_s``, ``rated_torque_nm``,
    ``max_torque_permille`` convert 0x6064, 0x606C and the per-mille torques (fields below)."""

    name: str
    channel: str
    protocol: str
    variant: str
    command_id: int
    reply_id: int | None = None
    model: str | None = None
    ranges: MitRanges | None = None
    direction: int = 1
    zero_offset_rad: float = 0.0
    gear_ratio: float = 1.0
    reports: str = "output"
    torque_constant_nm_per_a: float | None = None
    timeout_s: float = 0.02
    max_age_s: float = 0.0
    feedback_period_s: float = 0.001
    # CiA 402 only (None elsewhere): increments of 0x6064 per device revolution; 0x606C units per
    # device rev/s (increments/s by default; 60 for a drive reporting rpm); 0x6076 [N m]; 0x6072
    encoder_increments_per_rev: float | None = None
    velocity_units_per_rev_s: float | None = None
    rated_torque_nm: float | None = None
    max_torque_permille: int | None = None

    @property
    def _g(self) -> float:
        return self.gear_ratio if self.reports == "motor" else 1.0

    def position_to_joint(self, p_dev_rad: float) -> float:
        return self.direction * (p_dev_rad / self._g - self.zero_offset_rad)

    def velocity_to_joint(self, v_dev_rad_s: float) -> float:
        return self.direction * v_dev_rad_s / self._g

    def torque_to_joint(self, t_dev_nm: float) -> float:
        return self.direction * t_dev_nm * self._g

    def torque_to_device(self, tau_nm: float) -> float:
        return self.direction * tau_nm / self._g

    def position_to_device(self, q_rad: float) -> float:
        """The device position at joint angle ``q_rad`` (the twins' side of the conversion)."""
        return (self.direction * q_rad + self.zero_offset_rad) * self._g

    def velocity_to_device(self, dq_rad_s: float) -> float:
        return self.direction * dq_rad_s * self._g


def _int(d: Mapping, key: str, where: str, lo: int, hi: int, default=None) -> int | None:
    v = d.get(key, default)
    if v is None:
        return None
    if isinstance(v, bool) or not isinstance(v, int) or not lo <= v <= hi:
        raise ConfigError(f"{where}.{key} = {v!r}: must be an integer in {lo}..{hi} (0x{lo:X}..0x{hi:X})")
    return v


def _num(d: Mapping, key: str, where: str, default, positive: bool = False, nonneg: bool = False):
    v = d.get(key, default)
    if v is None:
        return None
    if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
        raise ConfigError(f"{where}.{key} = {v!r}: must be a finite number")
    if positive and not v > 0:
        raise ConfigError(f"{where}.{key} = {v!r}: must be > 0")
    if nonneg and v < 0:
        raise ConfigError(f"{where}.{key} = {v!r}: must be >= 0")
    return float(v)


def _choice(d: Mapping, key: str, where: str, allowed, default=None) -> str:
    v = d.get(key, default)
    if v not in allowed:
        raise ConfigError(f"{where}.{key} = {v!r}: allowed are {list(allowed)}")
    return v


def joint_from_dict(d: Mapping[str, Any], where: str = "joint") -> JointSpec:
    """A :class:`JointSpec` from a TOML table's contents; ``where`` names it in errors (e.g.
    ``joint[2]``). Raises :class:`~hil.errors.ConfigError` naming the key and what is allowed."""
    if not isinstance(d, Mapping):
        raise ConfigError(f"{where}: must be a table of keys, got {type(d).__name__}")
    unknown = sorted(set(d) - set(_KEYS))
    if unknown:
        raise ConfigError(f"{where}: unknown keys {unknown}; allowed are {list(_KEYS)}")
    for key in ("name", "channel", "protocol", "command_id"):
        if key not in d:
            raise ConfigError(f"{where}.{key} is required")
    name, channel = d["name"], d["channel"]
    for key, v in (("name", name), ("channel", channel)):
        if not isinstance(v, str) or not v:
            raise ConfigError(f"{where}.{key} = {v!r}: must be a non-empty string")
    where = f"{where} ({name})"
    protocol = _choice(d, "protocol", where, PROTOCOLS)
    variants = PROTOCOLS[protocol]
    if protocol == "mit" and "variant" not in d:
        raise ConfigError(f"{where}.variant is required for protocol 'mit': one of {list(variants)}")
    variant = _choice(d, "variant", where, variants, variants[0])
    command_id, reply_id = _ids(d, where, protocol, variant)
    direction = d.get("direction", 1)
    if direction not in (1, -1) or isinstance(direction, bool):
        raise ConfigError(f"{where}.direction = {direction!r}: allowed are 1 and -1")
    model = d.get("model")
    if model is not None and not isinstance(model, str):
        raise ConfigError(f"{where}.model = {model!r}: must be a model name")
    ranges = _mit_ranges(d, where, variant, model) if protocol == "mit" else None
    if protocol != "mit":
        for key in ("p_max", "v_max", "t_max", "kp_max", "kd_max"):
            if key in d:
                raise ConfigError(f"{where}.{key}: MIT ranges apply to protocol 'mit' only")
    reports = _choice(d, "reports", where, SIDES, _DEFAULT_SIDE[protocol])
    cia = _cia402_fields(d, where) if protocol == "cia402" else {}
    if protocol != "cia402":
        for key in _CIA402_KEYS:
            if key in d:
                raise ConfigError(f"{where}.{key}: applies to protocol 'cia402' only")
    return JointSpec(
        name=name, channel=channel, protocol=protocol, variant=variant, command_id=command_id,
        reply_id=reply_id, model=model, ranges=ranges, direction=direction,
        zero_offset_rad=_num(d, "zero_offset_rad", where, 0.0),
        gear_ratio=_num(d, "gear_ratio", where, 1.0, positive=True), reports=reports,
        torque_constant_nm_per_a=_num(d, "torque_constant_nm_per_a", where, None, positive=True),
        timeout_s=_num(d, "timeout_s", where, 0.02, nonneg=True),
        max_age_s=_num(d, "max_age_s", where, _DEFAULT_MAX_AGE_S[protocol], nonneg=True),
        feedback_period_s=_num(d, "feedback_period_s", where, 0.001, positive=True), **cia)


def _ids(d: Mapping, where: str, protocol: str, variant: str) -> tuple[int, int | None]:
    """command_id in its protocol's range, and reply_id (MIT only: DaMiao's master id, required;
    Katz/AK's, default 0); a reply_id of another protocol refused."""
    if protocol == "odrive":
        command_id = _int(d, "command_id", where, 0, 0x3E)  # 0x3F: fw 0.6's "unaddressed"
    elif protocol == "hil-arm":
        command_id = _int(d, "command_id", where, 1, 7)
    elif protocol in ("cia402", "moteus"):
        command_id = _int(d, "command_id", where, 1, 127)  # the CANopen node id, the moteus servo id
    else:
        command_id = _int(d, "command_id", where, 1, 0x7FE)  # 0x7FF: DaMiao's register access
    if protocol != "mit":
        if "reply_id" in d:
            raise ConfigError(f"{where}.reply_id: {protocol} drives reply on their own ids; remove the key")
        return command_id, None
    if variant != "damiao":
        return command_id, _int(d, "reply_id", where, 0, 0x7FE, default=0)
    if "reply_id" not in d:
        raise ConfigError(f"{where}.reply_id is required for DaMiao motors (their master id, "
                          "e.g. command_id + 0x10; never 0)")
    reply_id = _int(d, "reply_id", where, 1, 0x7FE)
    if reply_id == command_id:
        raise ConfigError(f"{where}.reply_id = 0x{reply_id:X}: must differ from command_id")
    return command_id, reply_id


def _mit_ranges(d: Mapping, where: str, variant: str, model: str | None) -> MitRanges:
    """An MIT joint's ranges: its model's (drivers/motor_models.py), each overridable by key,
    or given whole (p_max, v_max, t_max; kp_max, kd_max default to the Katz firmware's)."""
    base = None
    if model is not None:
        try:
            m = motor_model(model)
        except ConfigError as exc:
            raise ConfigError(f"{where}.model: {exc}") from None
        if (m.family == "damiao") != (variant == "damiao"):  # (Katz and AK speak one layout)
            raise ConfigError(f"{where}.model = {model!r} is a {m.family} motor; variant is {variant!r}")
        base = m.ranges
    fields = {}
    for key in ("p_max", "v_max", "t_max", "kp_max", "kd_max"):
        v = _num(d, key, where, getattr(base, key) if base is not None else None, positive=True)
        if v is None and key in ("kp_max", "kd_max"):
            v = getattr(MitRanges(1, 1, 1), key)
        if v is None:
            raise ConfigError(f"{where}.{key}: give a model (one of the table in "
                              f"drivers/motor_models.py) or p_max, v_max and t_max")
        fields[key] = v
    return MitRanges(**fields)


def _cia402_fields(d: Mapping, where: str) -> dict:
    """The CiA 402 scaling keys: the encoder resolution and the rated torque are required (no
    default is right for every drive: read them from the drive's data sheet or 0x608F, 0x6076)."""
    for key in ("encoder_increments_per_rev", "rated_torque_nm"):
        if key not in d:
            raise ConfigError(f"{where}.{key} is required for protocol 'cia402' (encoder_increments_per_rev: "
                              "0x6064 increments per revolution at the encoder's side; rated_torque_nm: 0x6076 "
                              "/ 1000)")
    enc = _num(d, "encoder_increments_per_rev", where, None, positive=True)
    per_mille = _int(d, "max_torque_permille", where, 1, 0x7FFF, default=1000)
    return dict(encoder_increments_per_rev=enc,
                velocity_units_per_rev_s=_num(d, "velocity_units_per_rev_s", where, enc, positive=True),
                rated_torque_nm=_num(d, "rated_torque_nm", where, None, positive=True),
                max_torque_permille=per_mille)


def joints_from_list(tables, where: str = "joint") -> tuple[JointSpec, ...]:
    """Every ``[[joint]]`` table; refuses two joints with one name, or one ID twice on a bus."""
    if not isinstance(tables, (list, tuple)) or not tables:
        raise ConfigError(f"{where}: must be a non-empty list of [[{where}]] tables")
    joints = tuple(joint_from_dict(t, f"{where}[{i}]") for i, t in enumerate(tables))
    names, used = set(), {}
    for j in joints:
        if j.name in names:
            raise ConfigError(f"{where}: two joints are named {j.name!r}")
        names.add(j.name)
        ids = [("command_id", j.command_id)] + ([("reply_id", j.reply_id)] if j.variant == "damiao" else [])
        for key, fid in ids:
            other = used.get((j.channel, j.protocol, fid))
            if other is not None:
                raise ConfigError(f"{where} ({j.name}).{key} = 0x{fid:X} on {j.channel} is already "
                                  f"used by {other}")
            used[(j.channel, j.protocol, fid)] = j.name
    return joints


def by_bus(joints) -> dict[tuple[str, str], tuple[JointSpec, ...]]:
    """The joints grouped by (channel, protocol), in configuration order: one protocol
    instance (:mod:`drivers.drive_protocol`) per group."""
    out: dict[tuple[str, str], list[JointSpec]] = {}
    for j in joints:
        out.setdefault((j.channel, j.protocol), []).append(j)
    return {k: tuple(v) for k, v in out.items()}
