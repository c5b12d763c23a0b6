"""What the two families of fault scripts share: reading a script file (TOML or JSON) into its
fault tables, and the window a fault is active in. The target's frame faults are
:mod:`sim_target.faults`; the [[joint]] drives' faults :mod:`sim_target.drive_faults`.
"""
from __future__ import annotations

import json
import tomllib
from pathlib import Path
from typing import Any

from hil.errors import ConfigError


def read_script(path: str | Path):
    """A fault script's contents, TOML (``.toml``) or JSON (anything else); ConfigError naming the
    file for one that cannot be read or parsed."""
    p = Path(path)
    try:
        text = p.read_text()
    except OSError as exc:
        raise ConfigError(f"cannot read fault script {p}: {exc.strerror}") from exc
    try:
        return tomllib.loads(text) if p.suffix == ".toml" else json.loads(text)
    except (tomllib.TOMLDecodeError, json.JSONDecodeError) as exc:
        raise ConfigError(f"{p}: not valid {'TOML' if p.suffix == '.toml' else 'JSON'}: {exc}") from exc


def script_tables(raw: Any, origin: str, fields: set) -> list[tuple[int, dict]]:
    """(i, table) of each fault of a script (``{"fault": [{...}, ...]}`` or a bare list), each a
    table of keys in ``fields``; ConfigError naming what is not."""
    items = raw.get("fault", []) if isinstance(raw, dict) else raw
    if isinstance(raw, dict) and set(raw) - {"fault"}:
        raise ConfigError(f"{origin}: unknown key(s) {sorted(set(raw) - {'fault'})}; faults go in [[fault]]")
    if not isinstance(items, list):
        raise ConfigError(f"{origin}: 'fault' must be a list of tables, got {items!r}")
    for i, item in enumerate(items):
        if not isinstance(item, dict):
            raise ConfigError(f"{origin}: fault[{i}] = {item!r} must be a table")
        unknown = set(item) - fields
        if unknown:
            raise ConfigError(f"{origin}: fault[{i}] has unknown key(s) {sorted(unknown)}; allowed {sorted(fields)}")
    return list(enumerate(items))


def window_active(fault, cycle: int, t: float) -> bool:
    """Whether ``fault`` (a FaultSpec or DriveFaultSpec: start_cycle and cycles, or start_s and
    duration_s) is active at cycle ``cycle`` and time ``t`` [s]."""
    if fault.start_cycle is not None:
        return cycle >= fault.start_cycle and (fault.cycles is None or cycle < fault.start_cycle + fault.cycles)
    return t >= fault.start_s and (fault.duration_s is None or t < fault.start_s + fault.duration_s)
