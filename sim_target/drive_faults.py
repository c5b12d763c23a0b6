"""Scripted faults of the [[joint]] drives (hil sim --protocol mit|odrive): their specs, their
script parser, their injector, and :func:`fault_targets` (the joints a script's entry names, also
for the CiA 402, moteus and F/T faults of :mod:`sim_target.drive_server`). The hil-arm target's
frame faults are :mod:`sim_target.faults`.

The same vocabulary for the simulated MIT motors and ODrive axes (sim_target.drive_server),
where there is no SYNC: a drive's "cycle" is the number of torque commands its joint has
received (an MIT command frame that is not a special frame; an ODrive Set_Input_Torque), so a
window in cycles follows the controller's cycles whatever the machine's timing; ``start_s`` is
the devices' time [s since hil sim started]. Faults name joints (their [[joint]] ``name``, or
"*"), and frames by what they carry. TOML::

    [[fault]]
    kind = "silent"
    joints = ["elbow"]
    start_cycle = 500

    [[fault]]
    kind = "fault_code"
    joints = ["shoulder"]
    start_s = 2.0
    code = 0xB               # DaMiao MOS over-temperature

============  ================================================================  ===================
kind          the drive                                                         the controller
============  ================================================================  ===================
drop          does not send the joint's ``frames`` (MIT "reply"; ODrive         MIT: MISSING;
              "heartbeat", "encoder_estimates", "torques"; "*": all)            ODrive: STALE
delay         sends them ``delay_cycles`` of the joint's commands later,        MIT: MISSING, then
              before the answer to that command                                 UNSOLICITED; ODrive:
                                                                                an old sample
silent        sends nothing at all for the joint (MIT: no reply; ODrive: no     MISSING / STALE,
              heartbeat, no estimates)                                          the safe stop
corrupt       the joint's frames carrying ``field`` carry ``value`` instead:    MIT: a wrong value
              MIT position, velocity, torque (device units, clamped as the      (motor_id: BAD_VALUE);
              motor would; default full scale) or motor_id (byte 0; default     ODrive: BAD_VALUE
              the id + 1); ODrive position, velocity (encoder estimates) or     (NaN)
              torque (Get_Torques) as float32 (default NaN)
fault_code    reports ``code`` and applies no torque: AK error byte 1-6,        drive_fault, the
              DaMiao ERR nibble 0x8-0xE (while the window lasts); ODrive axis   vendor code kept
              error bits (latched, the axis IDLE, until Clear_Errors)
============  ================================================================  ===================
"""
from __future__ import annotations

from collections import Counter
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Iterable

from hil.errors import ConfigError
from sim_target.fault_scripts import read_script, script_tables, window_active

DRIVE_KINDS = ("drop", "delay", "silent", "corrupt", "fault_code")
DRIVE_FRAMES = {"mit": ("reply",), "odrive": ("heartbeat", "encoder_estimates", "torques")}
CORRUPT_FIELDS = {"mit": ("position", "velocity", "torque", "motor_id"), "odrive": ("position", "velocity", "torque")}
AK_CODES = range(1, 7)
DAMIAO_CODES = range(0x8, 0xF)


@dataclass(frozen=True)
class DriveFaultSpec:
    """One scripted fault of a [[joint]] drive (module doc). A window: the joint's
    commands [start_cycle, start_cycle + cycles) or the devices' times [start_s, start_s +
    duration_s); no count or duration: until the end. What a kind needs is checked against the
    joints it names when the script meets the config (:class:`DriveFaultInjector`)."""

    kind: str
    joints: tuple[str, ...] = ("*",)
    frames: tuple[str, ...] = ("*",)
    start_cycle: int | None = None
    cycles: int | None = None
    start_s: float | None = None
    duration_s: float | None = None
    delay_cycles: int = 1
    field: str = "position"
    value: float | None = None
    code: int | None = None

    def __post_init__(self):
        where = f"fault {self.kind!r}"
        if self.kind not in DRIVE_KINDS:
            raise ConfigError(f"fault kind {self.kind!r}: allowed kinds for [[joint]] drives are {list(DRIVE_KINDS)}")
        if (self.start_cycle is None) == (self.start_s is None):
            raise ConfigError(f"{where}: give exactly one of start_cycle (the joint's commands) or start_s")
        if self.start_cycle is not None and self.duration_s is not None or \
                self.start_s is not None and self.cycles is not None:
            raise ConfigError(f"{where}: start_cycle goes with cycles, start_s with duration_s")
        for name in ("start_cycle", "cycles", "delay_cycles", "code"):
            v = getattr(self, name)
            if v is not None and (not isinstance(v, int) or isinstance(v, bool) or v < 0):
                raise ConfigError(f"{where}: {name} = {v!r} must be an integer >= 0")
        if self.delay_cycles < 1:
            raise ConfigError(f"{where}: delay_cycles = {self.delay_cycles} must be >= 1")
        for name in ("start_s", "duration_s"):
            v = getattr(self, name)
            if v is not None and (isinstance(v, bool) or not isinstance(v, (int, float)) or v < 0):
                raise ConfigError(f"{where}: {name} = {v!r} must be a number >= 0")
        if self.value is not None and (isinstance(self.value, bool) or not isinstance(self.value, (int, float))):
            raise ConfigError(f"{where}: value = {self.value!r} must be a number")
        if self.kind == "fault_code" and not self.code:
            raise ConfigError(f"{where}: give code (AK 1-6, DaMiao 0x8-0xE, ODrive axis error bits)")
        if self.kind != "fault_code" and self.code is not None:
            raise ConfigError(f"{where}: code goes with kind 'fault_code' only")
        if self.kind in ("silent", "corrupt", "fault_code") and self.frames != ("*",):
            raise ConfigError(f"{where}: frames applies to 'drop' and 'delay' (silent is every frame; corrupt "
                              "picks the frames that carry its field); remove it")
        all_fields = sorted({f for fs in CORRUPT_FIELDS.values() for f in fs})
        if self.field not in all_fields:
            raise ConfigError(f"{where}: field = {self.field!r}; allowed are {all_fields}")
        if not self.joints or not all(isinstance(j, str) and j for j in self.joints):
            raise ConfigError(f"{where}: joints = {list(self.joints)!r} must name joints (or '*')")

    active = window_active  # (the window fields of FaultSpec, the same rule)


_DRIVE_FIELDS = set(DriveFaultSpec.__dataclass_fields__)


def parse_drive_faults(raw: Any, origin: str = "<faults>") -> tuple[DriveFaultSpec, ...]:
    """A [[joint]] drives' script from parsed TOML/JSON: ``{"fault": [{...}, ...]}`` or a bare list."""
    out = []
    for i, item in script_tables(raw, origin, _DRIVE_FIELDS):
        if "kind" not in item:
            raise ConfigError(f"{origin}: fault[{i}] has no kind; allowed kinds are {list(DRIVE_KINDS)}")
        kw = dict(item)
        for key in ("joints", "frames"):
            if key in kw:
                v = [kw[key]] if isinstance(kw[key], str) else kw[key]
                if not isinstance(v, list) or not all(isinstance(x, str) for x in v):
                    raise ConfigError(f"{origin}: fault[{i}].{key} = {kw[key]!r} must be a list of names")
                kw[key] = tuple(v)
        try:
            out.append(DriveFaultSpec(**kw))
        except ConfigError as exc:
            raise ConfigError(f"{origin}: fault[{i}]: {exc}") from None
    return tuple(out)


def load_drive_faults(path: str | Path) -> tuple[DriveFaultSpec, ...]:
    """Read a [[joint]] drives' fault script, TOML (``.toml``) or JSON (anything else)."""
    return parse_drive_faults(read_script(path), str(Path(path)))


def parse_fault_option(text: str) -> dict:
    """One ``--fault`` option: ``KEY=VALUE,KEY=VALUE...`` (e.g.
    ``kind=silent,joints=elbow,start_cycle=500``) as a fault table; several joints or frames
    joined by ``+`` (``joints=shoulder+elbow``); integers in decimal or 0x hex."""
    table: dict = {}
    for part in text.split(","):
        key, sep, value = part.partition("=")
        key, value = key.strip(), value.strip()
        if not sep or not key or not value:
            raise ConfigError(f"--fault {text!r}: {part!r} is not KEY=VALUE; e.g. "
                              "kind=silent,joints=elbow,start_cycle=500")
        if key in table:
            raise ConfigError(f"--fault {text!r}: {key} given twice")
        if key in ("joints", "frames"):
            table[key] = value.split("+")
        elif key in ("kind", "field"):
            table[key] = value
        else:
            try:
                table[key] = int(value, 0)
            except ValueError:
                try:
                    table[key] = float(value)
                except ValueError:
                    raise ConfigError(f"--fault {text!r}: {key} = {value!r} is not a number") from None
    return table


def fault_targets(fault, names: dict[str, int], n_joints: int, also: str = "") -> frozenset[int]:
    """The indices a fault script's entry names: each of ``fault.joints`` a name of ``names``
    ({name: index}), or "*" for every one of the ``n_joints`` joints. ConfigError for a name
    that is none of them (``also``: what else a name may be, in the reason)."""
    ks: set[int] = set()
    for name in fault.joints:
        if name == "*":
            ks |= set(range(n_joints))
        elif name in names:
            ks.add(names[name])
        else:
            raise ConfigError(f"fault {fault.kind!r}: joint {name!r} is not a [[joint]] of the config{also}; "
                              f"allowed are {sorted(names)}")
    return frozenset(ks)


class DriveFaultInjector:
    """Applies a [[joint]] drives' script (module doc) to what the simulated drives send,
    counting each joint's commands as its cycles. ``joints``: the arm's JointSpecs, in order.

    The server (:mod:`sim_target.drive_server`) calls :meth:`command` for every frame from the
    controller (the frames held by ``delay`` that fall due, to send first), :meth:`outgoing` on
    what the drives answer or stream, and :meth:`codes` for the fault codes to set or clear.
    counts: {kind: frames affected (fault_code: times set)}."""

    def __init__(self, faults: Iterable[DriveFaultSpec], joints):
        from drivers import odrive as od

        self.faults = tuple(faults)
        self.joints = tuple(joints)
        self.counts: Counter = Counter()
        names = {j.name: k for k, j in enumerate(self.joints)}
        self._targets: list[frozenset[int]] = []
        for f in self.faults:
            ks = fault_targets(f, names, len(self.joints))
            for k in sorted(ks):
                self._check(f, self.joints[k])
            self._targets.append(ks)
        self.cycles = [0] * len(self.joints)  # commands received, per joint
        # which joint a received command feeds, and which joint a sent frame is of
        self._commands: dict[tuple[str, int], int] = {}
        self._mit_by_reply: dict[tuple[str, int], dict[int, int] | int] = {}
        self._odrive: dict[tuple[str, int], tuple[int, str]] = {}
        kinds = {od.Cmd.HEARTBEAT: "heartbeat", od.Cmd.GET_ENCODER_ESTIMATES: "encoder_estimates",
                 od.Cmd.GET_TORQUES: "torques"}
        for k, j in enumerate(self.joints):
            if j.protocol == "mit":
                self._commands[(j.channel, j.command_id)] = k
                if j.variant == "damiao":
                    self._mit_by_reply[(j.channel, j.reply_id)] = k
                else:
                    self._mit_by_reply.setdefault((j.channel, j.reply_id), {})[j.command_id & 0xFF] = k
            else:
                self._commands[(j.channel, od.arbitration_id(j.command_id, od.Cmd.SET_INPUT_TORQUE))] = k
                for cmd, what in kinds.items():
                    self._odrive[(j.channel, od.arbitration_id(j.command_id, cmd))] = (k, what)
        self._held: list[tuple[int, int, int, bytes]] = []  # (joint, release cycle, id, data)
        self._code_on: dict[tuple[int, int], bool] = {}

    @staticmethod
    def _check(f: DriveFaultSpec, j) -> None:
        where = f"fault {f.kind!r} on joint {j.name} ({j.protocol} {j.variant})"
        frames = DRIVE_FRAMES[j.protocol]
        bad = [x for x in f.frames if x != "*" and x not in frames]
        if bad:
            raise ConfigError(f"{where}: frames {bad}; a {j.protocol} drive sends {list(frames)} (or '*')")
        if f.kind == "corrupt" and f.field not in CORRUPT_FIELDS[j.protocol]:
            raise ConfigError(f"{where}: field {f.field!r}; allowed are {list(CORRUPT_FIELDS[j.protocol])}")
        if f.kind == "fault_code":
            if j.protocol == "mit" and j.variant == "katz":
                raise ConfigError(f"{where}: a Katz motor's reply has no error code (6 bytes); use an AK or "
                                  "DaMiao joint, or kind 'silent'")
            allowed = AK_CODES if j.variant == "ak" else DAMIAO_CODES if j.variant == "damiao" else None
            if allowed is not None and f.code not in allowed:
                raise ConfigError(f"{where}: code 0x{f.code:X}; allowed are 0x{allowed[0]:X}..0x{allowed[-1]:X}")
            if allowed is None and not 0 < f.code <= 0xFFFFFFFF:
                raise ConfigError(f"{where}: code 0x{f.code:X}: must be ODrive axis error bits (u32, not 0)")

    def _joint_of(self, channel: str, frame_id: int, data: bytes) -> tuple[int, str] | None:
        hit = self._odrive.get((channel, frame_id))
        if hit is not None:
            return hit
        route = self._mit_by_reply.get((channel, frame_id))
        if route is None:
            return None
        if isinstance(route, dict):
            k = route.get(data[0]) if data else None
            return None if k is None else (k, "reply")
        return route, "reply"

    def command(self, channel: str, frame_id: int, data: bytes) -> list[tuple[int, bytes]]:
        """A frame from the controller: a joint's torque command counts a cycle of it. Returns
        the frames ``delay`` held that are due now (to go before the drives' answer)."""
        k = self._commands.get((channel, frame_id))
        if k is None:
            return []
        if self.joints[k].protocol == "mit" and (len(data) != 8 or bytes(data[:7]) == b"\xff" * 7):
            return []  # a special frame, not a command
        self.cycles[k] += 1
        if not self._held:
            return []
        c = self.cycles[k]
        due = [(fid, d) for j, rel, fid, d in self._held if j == k and rel <= c]
        if due:
            self._held = [h for h in self._held if not (h[0] == k and h[1] <= c)]
        return due

    def outgoing(self, channel: str, frames, t: float) -> list[tuple[int, bytes]]:
        """What the drives answer or stream, as the active faults let it out."""
        out = []
        for frame in frames:
            fid, data = frame[0], frame[1]
            owner = self._joint_of(channel, fid, data)
            if owner is None:
                out.append((fid, data))
                continue
            k, what = owner
            emit: bytes | None = data
            for f, ks in zip(self.faults, self._targets):
                if emit is None or k not in ks or f.kind == "fault_code" or not f.active(self.cycles[k], t):
                    continue
                if f.kind == "silent" or f.kind == "drop" and ("*" in f.frames or what in f.frames):
                    emit = None
                elif f.kind == "delay" and ("*" in f.frames or what in f.frames):
                    self._held.append((k, self.cycles[k] + f.delay_cycles, fid, emit))
                    emit = None
                elif f.kind == "corrupt":
                    changed = _corrupt(self.joints[k], what, emit, f.field, f.value)
                    if changed is None:
                        continue
                    emit = changed
                else:
                    continue
                self.counts[f.kind] += 1
            if emit is not None:
                out.append((fid, emit))
        return out

    def codes(self, t: float) -> list[tuple[int, int]]:
        """(joint, code) for every fault code to set now (a window opening) or clear (0, a
        window closing; MIT only: an ODrive axis keeps its error until Clear_Errors)."""
        out = []
        for i, (f, ks) in enumerate(zip(self.faults, self._targets)):
            if f.kind != "fault_code":
                continue
            for k in ks:
                on = f.active(self.cycles[k], t)
                if on != self._code_on.get((i, k), False):
                    self._code_on[(i, k)] = on
                    if on:
                        self.counts["fault_code"] += 1
                        out.append((k, f.code))
                    elif self.joints[k].protocol == "mit":
                        out.append((k, 0))
        return out

    @property
    def has_codes(self) -> bool:
        return any(f.kind == "fault_code" for f in self.faults)


def _corrupt(j, what: str, data: bytes, field: str, value: float | None) -> bytes | None:
    """``data`` (a frame of joint ``j``, of kind ``what``) with ``field`` set to ``value``; None
    when this frame does not carry the field."""
    import math
    import struct

    if j.protocol == "odrive":
        at = {("encoder_estimates", "position"): 0, ("encoder_estimates", "velocity"): 4,
              ("torques", "torque"): 4}.get((what, field))
        if at is None or len(data) < at + 4:
            return None
        b = bytearray(data)
        struct.pack_into("<f", b, at, math.nan if value is None else value)
        return bytes(b)
    from drivers import mit

    if len(data) < 6:
        return None
    b = bytearray(data)
    r = j.ranges
    if field == "motor_id":
        wrong = int(value) if value is not None else (j.command_id + 1)
        b[0] = (b[0] & 0xF0) | (wrong & 0x0F) if j.variant == "damiao" else wrong & 0xFF
    elif field == "position":
        u = 0xFFFF if value is None else mit.clamped_uint(value, -r.p_max, r.p_max, 16)
        b[1], b[2] = u >> 8, u & 0xFF
    elif field == "velocity":
        u = 0xFFF if value is None else mit.clamped_uint(value, -r.v_max, r.v_max, 12)
        b[3], b[4] = u >> 4, ((u & 0xF) << 4) | (b[4] & 0x0F)
    else:
        u = 0xFFF if value is None else mit.clamped_uint(value, -r.t_max, r.t_max, 12)
        b[4], b[5] = (b[4] & 0xF0) | (u >> 8), u & 0xFF
    return bytes(b)
