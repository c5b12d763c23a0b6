"""Scripted fault injection on the simulated target's frames and sensors.

A script is a list of faults, each active from a cycle (the n-th SYNC, 0-based) or a time
[s of plant time] for a number of cycles or a duration (open-ended if neither is given), on a
set of frames named as in the DBC (``J1_STATE``, ``FT_FORCE``, ``STATE_FD``...), by sending node
(``J1``..``J7``, ``FT``, ``ARM``: every frame that node sends) or ``*`` (every frame the target
sends). TOML::

    [[fault]]
    kind = "drop"            # see KINDS
    frames = ["J2_STATE"]
    start_cycle = 100
    cycles = 5

    [[fault]]
    kind = "babble"
    start_s = 0.5
    duration_s = 0.1
    babble_id = 0x001        # above SYNC (0x080) in priority
    babble_frames = 20       # per cycle

or the same as JSON (``{"fault": [...]}``). What each kind does, and what the controller side
(:class:`~drivers.replies.ReplyCollector`) sees:

================  =================================================  ==========================
kind              the target                                         the controller
================  =================================================  ==========================
drop              does not send the frames                           MISSING
delay             sends them ``delay_cycles`` later, before that     MISSING, then
                  cycle's replies                                    WRONG_SEQUENCE (stale)
duplicate         sends each frame twice                             REPEATED (the copy)
reorder           sends this cycle's frames after the next cycle's   MISSING, WRONG_SEQUENCE
freeze_counter    keeps the counter it had when the fault began      REPEATED
bad_crc           flips a bit of the CRC                             BAD_CRC
babble            floods ``babble_frames`` frames of ``babble_id``   foreign frames; MISSING when
                  a cycle, ahead of its replies                      wire time is emulated
silent            sends nothing at all (also no heartbeats)          MISSING, no heartbeats
ft_nan            the F/T sensor reads NaN (sent as status FAULT)    ft_sensor FAULT, not applied
ft_saturate       the F/T sensor saturates at full scale             ft_sensor SATURATED
================  =================================================  ==========================

The [[joint]] drives' faults (hil sim --protocol mit|odrive) are :mod:`sim_target.drive_faults`.
"""
from __future__ import annotations

from collections import Counter
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Iterable

from drivers.protocol import Protocol
from hil.errors import ConfigError
from sim_target.fault_scripts import read_script, script_tables, window_active

KINDS = ("drop", "delay", "duplicate", "reorder", "freeze_counter", "bad_crc", "babble", "silent",
         "ft_nan", "ft_saturate")
_FRAME_KINDS = ("drop", "delay", "duplicate", "reorder", "freeze_counter", "bad_crc", "silent")


@dataclass(frozen=True)
class FaultSpec:
    """One scripted fault (module doc). A window: cycles [start_cycle, start_cycle + cycles) or
    times [start_s, start_s + duration_s); no count/duration: until the end."""

    kind: str
    frames: tuple[str, ...] = ("*",)
    start_cycle: int | None = None
    cycles: int | None = None
    start_s: float | None = None
    duration_s: float | None = None
    delay_cycles: int = 1
    babble_id: int = 0x001
    babble_frames: int = 8

    def __post_init__(self):
        where = f"fault {self.kind!r}"
        if self.kind not in KINDS:
            raise ConfigError(f"fault kind {self.kind!r}: allowed kinds are {list(KINDS)}")
        by_cycle = self.start_cycle is not None
        by_time = self.start_s is not None
        if by_cycle == by_time:
            raise ConfigError(f"{where}: give exactly one of start_cycle or start_s")
        if by_cycle and self.duration_s is not None or by_time and self.cycles is not None:
            raise ConfigError(f"{where}: start_cycle goes with cycles, start_s with duration_s")
        for name in ("start_cycle", "cycles", "delay_cycles", "babble_frames"):
            v = getattr(self, name)
            if v is not None and (not isinstance(v, int) or isinstance(v, bool) or v < 0):
                raise ConfigError(f"{where}: {name} = {v!r} must be an integer >= 0")
        if self.delay_cycles < 1:
            raise ConfigError(f"{where}: delay_cycles = {self.delay_cycles} must be >= 1")
        if not 0 <= self.babble_id <= 0x7FF:
            raise ConfigError(f"{where}: babble_id = {self.babble_id!r} must be an 11-bit ID 0..0x7FF")
        for name in ("start_s", "duration_s"):
            v = getattr(self, name)
            if v is not None and (isinstance(v, bool) or not isinstance(v, (int, float)) or v < 0):
                raise ConfigError(f"{where}: {name} = {v!r} must be a number >= 0")

    active = window_active  # (sim_target.fault_scripts: the window rule both families share)


_FIELDS = {f for f in FaultSpec.__dataclass_fields__}


def parse_faults(raw: Any, origin: str = "<faults>") -> tuple[FaultSpec, ...]:
    """A script from parsed TOML/JSON: ``{"fault": [{...}, ...]}`` or a bare list."""
    out = []
    for i, item in script_tables(raw, origin, _FIELDS):
        kw = dict(item)
        if "frames" in kw:
            fr = kw["frames"]
            if isinstance(fr, str):
                fr = [fr]
            if not isinstance(fr, list) or not all(isinstance(f, str) for f in fr):
                raise ConfigError(f"{origin}: fault[{i}].frames = {fr!r} must be a list of names")
            kw["frames"] = tuple(fr)
        if "kind" not in kw:
            raise ConfigError(f"{origin}: fault[{i}] has no kind; allowed kinds are {list(KINDS)}")
        try:
            out.append(FaultSpec(**kw))
        except ConfigError as exc:
            raise ConfigError(f"{origin}: fault[{i}]: {exc}") from None
    return tuple(out)


def load_faults(path: str | Path) -> tuple[FaultSpec, ...]:
    """Read a TOML (``.toml``) or JSON (anything else) fault script."""
    return parse_faults(read_script(path), str(Path(path)))


class FaultInjector:
    """Applies a script to each cycle's outgoing frames (``transform``), counters and sensors.

    counts: {kind: frames (or samples) affected}.
    """

    def __init__(self, faults: Iterable[FaultSpec], protocol: Protocol):
        self.faults = tuple(faults)
        self.counts: Counter = Counter()
        names = {m.name: m.frame_id for m in protocol.db.messages}
        senders: dict[str, set[int]] = {}
        for m in protocol.db.messages:
            for s in m.senders:
                senders.setdefault(s, set()).add(m.frame_id)
        every = set(names.values())
        self._targets = []
        for f in self.faults:
            ids: set[int] = set()
            for name in f.frames:
                if name == "*":
                    ids |= every
                elif name in names:
                    ids.add(names[name])
                elif name in senders:
                    ids |= senders[name]
                else:
                    raise ConfigError(f"fault {f.kind!r}: frame {name!r} is neither a DBC message nor a "
                                      f"node; messages are {sorted(names)}, nodes {sorted(senders)}")
            self._targets.append(frozenset(ids))
        self._held: list[tuple[int, bool, int, bytes]] = []  # (release cycle, after?, id, data)
        self._frozen: dict[tuple[int, int], int] = {}

    def _active(self, cycle: int, t: float, kinds: tuple[str, ...]):
        for f, ids in zip(self.faults, self._targets):
            if f.kind in kinds and f.active(cycle, t):
                yield f, ids

    def counter(self, frame_id: int, counter: int, cycle: int, t: float) -> int:
        """The counter to put in ``frame_id``: frozen while a freeze_counter fault is active."""
        for i, (f, ids) in enumerate(zip(self.faults, self._targets)):
            if f.kind == "freeze_counter" and frame_id in ids:
                key = (i, frame_id)
                if f.active(cycle, t):
                    self.counts["freeze_counter"] += 1
                    return self._frozen.setdefault(key, counter)
                self._frozen.pop(key, None)
        return counter

    def ft_fault(self, cycle: int, t: float) -> str | None:
        for f, _ in self._active(cycle, t, ("ft_nan", "ft_saturate")):
            self.counts[f.kind] += 1
            return "nan" if f.kind == "ft_nan" else "saturate"
        return None

    def transform(self, cycle: int, t: float, frames: list[tuple[int, bytes]],
                  cycle_start: bool = True) -> list[tuple[int, bytes]]:
        """The frames as the faults let them out. cycle_start: these are the replies to a SYNC —
        frames held from earlier cycles are released and babble is added; otherwise (e.g.
        heartbeats after an NMT command) only the per-frame faults apply."""
        out: list[tuple[int, bytes]] = []
        late: list[tuple[int, bytes]] = []
        active = list(self._active(cycle, t, _FRAME_KINDS + ("babble",)))
        if cycle_start:
            out = [(fid, data) for due, after, fid, data in self._held if due <= cycle and not after]
            late = [(fid, data) for due, after, fid, data in self._held if due <= cycle and after]
            self._held = [h for h in self._held if h[0] > cycle]
            for f, _ in active:
                if f.kind == "babble":
                    self.counts["babble"] += f.babble_frames
                    out += [(f.babble_id, bytes([0xA5] * 8))] * f.babble_frames
        for fid, data in frames:
            emit = [data]
            for f, ids in active:
                if fid not in ids or f.kind in ("babble", "freeze_counter"):
                    continue
                if f.kind in ("drop", "silent"):
                    emit = []
                elif f.kind == "delay":
                    self._held += [(cycle + f.delay_cycles, False, fid, d) for d in emit]
                    emit = []
                elif f.kind == "reorder":
                    self._held += [(cycle + 1, True, fid, d) for d in emit]
                    emit = []
                elif f.kind == "duplicate":
                    emit = [d for d in emit for _ in (0, 1)]
                elif f.kind == "bad_crc":
                    emit = [bytes([d[0] ^ 0x01]) + d[1:] for d in emit]
                self.counts[f.kind] += 1
            out += [(fid, d) for d in emit]
        return out + late
