"""The field readers of :mod:`hil.config`: one call per key, naming the key once.

A :class:`Section` is one ``[table]`` of the TOML file. Each reader takes the key, its default
(or :data:`REQUIRED`) and what is allowed, and returns the validated value, so a key is written
once: ``s.num("rate_hz", 1000.0, lo=10.0, hi=4000.0)``. Every refusal is a
:class:`~hil.errors.ConfigError` naming ``[section] key = value`` and what is allowed. The keys a
section's reader asked for are the allowed ones: :meth:`Section.check_unknown` refuses any other
by name and lists them.
"""
from __future__ import annotations

import enum
import ipaddress
import math
import os
from pathlib import Path
from typing import Any, TypeVar

import numpy as np

from hil.errors import ConfigError

REQUIRED: Any = object()  # the default of a key that must be given
E = TypeVar("E", bound=enum.Enum)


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


def path_kind(where: str, value: str) -> str | None:
    """"file", "dir" or None (nothing there) for a path from the config; a path the system
    cannot even look at (too long, a NUL in it) is the config's error, named (``where``:
    ``[section] key``)."""
    try:
        p = Path(value)
        return "file" if p.is_file() else "dir" if p.is_dir() else None
    except (OSError, ValueError) as exc:
        raise ConfigError(f"{where} = {value[:80]!r}{'...' if len(value) > 80 else ''}: "
                          f"not a usable path ({exc.strerror if isinstance(exc, OSError) else exc})") from None


class Section:
    """One ``[name]`` table of the config, read key by key."""

    def __init__(self, raw: dict, name: str, label: str | None = None):
        t = raw.get(name, {})
        if not isinstance(t, dict):
            raise ConfigError(f"[{label or name}]: must be a table, got {t!r}")
        self.name = label or name
        self.table = t
        self.asked: list[str] = []

    def where(self, key: str) -> str:
        return f"[{self.name}] {key}"

    def fail(self, key: str, value: Any, why: str) -> ConfigError:
        return ConfigError(f"[{self.name}] {key} = {value!r}: {why}")

    def has(self, key: str) -> bool:
        self._ask(key)
        return key in self.table

    def _ask(self, key: str) -> None:
        if key not in self.asked:
            self.asked.append(key)

    def value(self, key: str, default: Any = REQUIRED) -> Any:
        """The raw value of ``key``, or ``default``; a missing required key is refused."""
        self._ask(key)
        if key in self.table:
            return self.table[key]
        if default is REQUIRED:
            raise ConfigError(f"[{self.name}] {key}: missing; it is required")
        return default

    def check_unknown(self) -> None:
        unknown = sorted(set(self.table) - set(self.asked))
        if unknown:
            raise ConfigError(f"[{self.name}] unknown key(s) {unknown} (a typo, or not used with this "
                              f"[robot] model); allowed are {sorted(self.asked)}")

    # --- numbers -------------------------------------------------------------------------------
    def check_num(self, key: str, value: Any, lo: float | None = None, hi: float | None = None,
                  lo_open: bool = False) -> float:
        if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value):
            raise self.fail(key, value, "must be a finite number")
        bad_lo = lo is not None and (value <= lo if lo_open else value < lo)
        bad_hi = hi is not None and value > hi
        if bad_lo or bad_hi:
            lo_s = "-inf" if lo is None else f"{lo}"
            hi_s = "inf" if hi is None else f"{hi}"
            raise self.fail(key, value, f"allowed range is {'(' if lo_open else '['}{lo_s}, {hi_s}]")
        return float(value)

    def num(self, key: str, default: Any = REQUIRED, lo: float | None = None, hi: float | None = None,
            lo_open: bool = False) -> float:
        """A finite number in [lo, hi] (or (lo, hi] with ``lo_open``), as a float."""
        return self.check_num(key, self.value(key, default), lo, hi, lo_open)

    def whole(self, key: str, default: Any, lo: float, hi: float) -> int:
        """A number in [lo, hi], truncated to an int (a count the file may write as 3 or 3.0)."""
        return int(self.num(key, default, lo, hi))

    def integer(self, key: str, default: Any, lo: int, hi: int) -> int:
        """An integer (not a float, not a bool) in [lo, hi]."""
        value = self.value(key, default)
        if isinstance(value, bool) or not isinstance(value, int) or not lo <= value <= hi:
            raise self.fail(key, value, f"must be an integer in [{lo}, {hi}]")
        return value

    def check_vec(self, key: str, value: Any, n: int | None = None, lo: float | None = None,
                  lo_open: bool = False) -> tuple[float, ...]:
        if not isinstance(value, list):
            raise self.fail(key, value, "must be a list of numbers")
        if n is not None and len(value) != n:
            raise self.fail(key, value, f"must have {n} entries, has {len(value)}")
        return tuple(self.check_num(f"{key}[{i}]", v, lo=lo, lo_open=lo_open) for i, v in enumerate(value))

    def vec(self, key: str, default: Any = REQUIRED, n: int | None = None, lo: float | None = None,
            lo_open: bool = False) -> tuple[float, ...]:
        """A list of finite numbers (``n`` of them when given), each >= lo (> lo with ``lo_open``)."""
        return self.check_vec(key, self.value(key, default), n, lo, lo_open)

    def radians(self, key: str, default: Any = REQUIRED, n: int | None = None) -> tuple[float, ...]:
        """A list of angles the file gives in degrees, as radians."""
        return tuple(float(v) for v in np.deg2rad(self.vec(key, default, n)))

    def gain(self, key: str, default: Any, n: int) -> tuple[tuple[float, ...], ...]:
        """An n x n matrix, symmetric positive semi-definite (a stiffness, damping or inertia)."""
        value = self.value(key, default)
        if not isinstance(value, list) or len(value) != n:
            raise self.fail(key, value, f"must be a {n}x{n} list of lists")
        # (imported here: hil.setpoint loads control, and with it Pinocchio; endpoint_problem's
        # users, the CLI's --connect among them, import this module without parsing a config)
        from hil.setpoint import psd_problem

        rows = tuple(self.check_vec(f"{key}[{i}]", row, n) for i, row in enumerate(value))
        problem, _ = psd_problem(np.array(rows))
        if problem:
            raise self.fail(key, value, problem)
        return rows

    # --- words ---------------------------------------------------------------------------------
    def text(self, key: str, default: Any = REQUIRED) -> str:
        """A non-empty string."""
        value = self.value(key, default)
        if not isinstance(value, str) or not value:
            raise self.fail(key, value, "must be a non-empty string")
        return value

    def choice(self, key: str, default: Any, vocabulary: type[E]) -> E:
        """One of an enum's values (the file writes the value: ``law = "inertia"``)."""
        value = self.text(key, default if not isinstance(default, enum.Enum) else word(default))
        allowed = [word(v) for v in vocabulary]
        if value not in allowed:
            raise self.fail(key, value, f"allowed values are {allowed}")
        return next(v for v in vocabulary if word(v) == value)

    def flag(self, key: str, default: Any = REQUIRED) -> bool:
        value = self.value(key, default)
        if not isinstance(value, bool):
            raise self.fail(key, value, "must be true or false")
        return value

    def flags(self, key: str, default: Any, n: int) -> tuple[bool, ...]:
        """A list of ``n`` true / false."""
        value = self.value(key, default)
        if not isinstance(value, list | tuple) or len(value) != n or not all(isinstance(v, bool) for v in value):
            raise self.fail(key, value, f"must be a list of {n} true / false, one a joint")
        return tuple(value)

    def cpu(self, key: str, default: Any) -> str | int:
        """"auto", "off" or a CPU this process may run on."""
        value = self.value(key, default)
        if value in ("auto", "off"):
            return value
        allowed = sorted(os.sched_getaffinity(0))
        if isinstance(value, int) and not isinstance(value, bool) and value in allowed:
            return value
        raise self.fail(key, value, f"allowed are \"auto\", \"off\" or a CPU this process may run on: "
                        f"{', '.join(map(str, allowed))}")

    def endpoints(self, key: str, default: Any) -> tuple[str, ...]:
        """A list of Zenoh endpoints (:func:`endpoint_problem`)."""
        value = self.value(key, default)
        if not isinstance(value, list) or not all(isinstance(v, str) for v in value):
            raise self.fail(key, value, "must be a list of endpoint strings")
        for v in value:
            problem = endpoint_problem(v)
            if problem:
                raise ConfigError(f"[{self.name}] {key}: {problem}")
        return tuple(value)

    def existing_file(self, key: str, default: Any, what: str) -> str | None:
        """The path of an existing file (``what`` it must be, for the refusal), or None."""
        value = self.value(key, default)
        if value is None:
            return None
        if not isinstance(value, str) or path_kind(self.where(key), value) != "file":
            raise self.fail(key, value, f"must be the path of an existing {what}")
        return value

    def pulses(self, key: str, default: Any) -> tuple[tuple[float, ...], ...]:
        """A list of [start_s, duration_s, fx, fy, fz] force pulses."""
        value = self.value(key, default)
        if not isinstance(value, list):
            raise self.fail(key, value, "must be a list of [start_s, duration_s, fx, fy, fz]")
        out = []
        for i, p in enumerate(value):
            v = self.check_vec(f"{key}[{i}]", p, 5)
            if v[0] < 0 or v[1] <= 0:
                raise ConfigError(f"[{self.name}] {key}[{i}] = {list(p)}: start_s must be >= 0 and "
                                  "duration_s > 0")
            out.append(v)
        return tuple(out)


def word(v: enum.Enum) -> str:
    """How the config file writes an enum member (what :meth:`Section.choice` reads): its value,
    or an int enum's lower-case name (``Law.INERTIA`` → "inertia")."""
    return v.name.lower() if isinstance(v, int) else v.value


# --- back to TOML (hil.config.Config.to_toml) --------------------------------------------------
def degrees_back(rad: float) -> float:
    """A float d in degrees that the reader's np.deg2rad turns back into exactly ``rad``. Every
    radian value of a parsed config came from such a d; math.degrees lands within an ulp or two."""
    d = math.degrees(rad)
    for _ in range(8):
        if float(np.deg2rad(d)) == rad:
            return d
        d = math.nextafter(d, math.inf if float(np.deg2rad(d)) < rad else -math.inf)
    raise ConfigError(f"{rad!r} rad has no degree value that reads back to it exactly")


def toml_value(v) -> str:
    """``v`` (a number, bool, string, enum, or a list of them) as TOML that reads back to it."""
    if isinstance(v, enum.Enum):
        return toml_value(word(v))
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, int):
        return str(v)
    if isinstance(v, float):
        return repr(v)  # the shortest text that reads back to the same float; TOML's syntax
    if isinstance(v, str):
        out = []
        for ch in v:
            if ch in '"\\':
                out.append("\\" + ch)
            elif ord(ch) < 0x20 or ord(ch) == 0x7F:
                out.append(f"\\u{ord(ch):04x}")
            else:
                out.append(ch)
        return '"' + "".join(out) + '"'
    if isinstance(v, (tuple, list)):
        return "[" + ", ".join(toml_value(x) for x in v) + "]"
    raise TypeError(f"no TOML form for {type(v).__name__}")
