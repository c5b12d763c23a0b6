"""Setpoint validation: pure functions, no Zenoh, no clock.

A setpoint message (JSON) may carry any of ``x0`` [m], ``v0`` [m/s], ``K`` [N/m], ``B`` [N s/m];
absent keys keep their current target. K and B may be a number (isotropic), a list of m numbers
(diagonal) or an m×m matrix. Every accepted value is finite, of the right shape, inside the
configured limits, with K and B symmetric positive semi-definite and X0 inside the workspace box.
A refused setpoint raises :class:`~hil.errors.SetpointError` naming what was wrong and what is
allowed; the caller leaves the active setpoint untouched. The motion toward an accepted target
is :mod:`hil.smoother`'s.

:func:`psd_problem` is the gain rule both the setpoints and the config (:mod:`hil.config_fields`)
apply; this module needs only the config's types, for annotations, so the config may import it.
"""
from __future__ import annotations

import math
import reprlib
from typing import TYPE_CHECKING, NamedTuple

import numpy as np

from control.laws import Law
from hil.errors import SetpointError
from hil.payload import loads

if TYPE_CHECKING:
    from hil.config import LimitsConfig

SETPOINT_KEYS = ("x0", "v0", "K", "B", "M", "wrench", "posture", "posture_stiffness",
                 "posture_damping", "law")
_KEY_SET = frozenset(SETPOINT_KEYS)
_LAW_OF = {law.label: law for law in Law}  # a setpoint names its law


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

_GAIN = {"oneOf": [{"type": "number", "minimum": 0}, {"type": "array", "items": {"type": "number"}},
                   {"type": "array", "items": {"type": "array", "items": {"type": "number"}}}]}
SETPOINT_JSON_SCHEMA = {
    "$schema": "https://json-schema.org/draft/2020-12/schema",
    "title": "hil setpoint",
    "description": "Published on hil/<robot>/setpoint, or sent as {\"cmd\": \"setpoint\", "
                   "\"setpoint\": ...} on hil/<robot>/cmd. Absent keys keep their current target.",
    "type": "object",
    "additionalProperties": False,
    "minProperties": 1,
    "properties": {
        "x0": {"type": "array", "items": {"type": "number"}, "description": "virtual position X0 [m]"},
        "v0": {"type": "array", "items": {"type": "number"}, "description": "virtual velocity V0 [m/s]"},
        "K": dict(_GAIN, description="stiffness [N/m]: number (isotropic), list (diagonal) or "
                  "matrix; symmetric positive semi-definite, within limits"),
        "B": dict(_GAIN, description="damping [N s/m]: same forms as K"),
        "M": dict(_GAIN, description="apparent inertia [kg] for the inertia-shaping law: same forms, "
                  "positive definite, within limits"),
        "wrench": {"type": "array", "items": {"type": "number"},
                   "description": "feed-forward end-point force [N] (and torque [N m]) added to the spring"},
        "posture": {"type": "array", "items": {"type": "number"},
                    "description": "null-space posture q_d [rad], one per joint (redundant arms)"},
        "posture_stiffness": {"type": "number", "minimum": 0, "description": "[N m/rad]"},
        "posture_damping": {"type": "number", "minimum": 0, "description": "[N m s/rad]"},
        "law": {"enum": list(Law.labels()), "description": "stiffness: Jacobian-transpose K, B (eq. 4, 7); "
                "inertia: inertia shaping with force feedback (eq. 15)"},
    },
}


class SetpointRequest(NamedTuple):
    """A validated change of target; None keeps the current value. (A named tuple: made once a
    setpoint on the loop thread, and a frozen dataclass's __init__ cost ~14k instructions there,
    one object.__setattr__ a field.)"""

    x0: np.ndarray | None = None
    v0: np.ndarray | None = None
    K: np.ndarray | None = None
    B: np.ndarray | None = None
    M: np.ndarray | None = None
    law: Law | None = None
    wrench: np.ndarray | None = None
    posture: np.ndarray | None = None
    posture_stiffness: float | None = None
    posture_damping: float | None = None


# What a refusal quotes of a value: a bounded picture (reprlib), however large or deep the value
# (a full repr of a 50 kB nested list took ms on the loop thread, and made a 50 kB reason).
_REPR = reprlib.Repr()
_REPR.maxlevel, _REPR.maxlist, _REPR.maxdict = 3, 8, 8
_REPR.maxstring = _REPR.maxlong = _REPR.maxother = 40
_show = _REPR.repr
VALUES_MAX = 64  # numbers (and lists) in one setpoint value: a 7x7 matrix is 56


def _too_many(value, limit: int = VALUES_MAX) -> bool:
    """True when ``value`` holds more than ``limit`` elements, counted without recursion and
    stopping at the first past the limit: numpy never sees a large one."""
    if type(value) is not list:
        return False
    n, stack = 0, [value]
    while stack:
        v = stack.pop()
        n += len(v)
        if n > limit:
            return True
        stack.extend(x for x in v if type(x) is list)
    return False


def _finite_array(key: str, value, shape_hint: str) -> np.ndarray:
    if _too_many(value):
        raise SetpointError(f"{key}: more than {VALUES_MAX} values; must be {shape_hint}")
    try:
        a = np.array(value, dtype=float)
    except (TypeError, ValueError):
        raise SetpointError(f"{key} = {_show(value)}: must be numbers ({shape_hint})") from None
    except OverflowError:  # a JSON integer beyond float64's range
        raise SetpointError(f"{key} = {_show(value)}: every value must be finite") from None
    if not np.all(np.isfinite(a)):
        raise SetpointError(f"{key} = {_show(value)}: every value must be finite")
    return a


# The fast path. A setpoint is parsed on the loop thread between its poll and the cycle's torques,
# so its cost is setpoint latency; and a stream's messages come 10-100 cycles apart, so the code
# runs cold every time: the verdict of an {"x0": ...} message took 80 us at p50 there with the
# general path (numpy on 2-element arrays) alone, 45 us with this one (measured in the loop).
# The plain shapes a stream sends (a list of m JSON numbers, a number or m numbers for a gain,
# inside the limits) are checked in plain Python and give the same arrays; anything else,
# including every refusal, takes the general path, so the reasons are unchanged.
def _plain_floats(value, m: int) -> list[float] | None:
    """``value`` as m finite floats when it is a list of m JSON numbers (no bools), else None."""
    if type(value) is not list or len(value) != m:
        return None
    out = []
    for v in value:
        t = type(v)
        if t is int:
            if not -1e300 < v < 1e300:  # float(v) could overflow
                return None
            v = float(v)
        elif t is not float or not math.isfinite(v):
            return None
        out.append(v)
    return out


def _vector(key: str, value, m: int) -> np.ndarray:
    f = _plain_floats(value, m)
    if f is not None:
        return np.array(f)
    a = _finite_array(key, value, f"a list of {m} numbers")
    if a.shape != (m,):
        raise SetpointError(f"{key} = {_show(value)}: must be a list of {m} numbers, got shape {a.shape}")
    return a


def _gain(key: str, value, m: int, max_value: float, unit: str) -> np.ndarray:
    t = type(value)
    if (t is float or t is int) and 0 <= value <= max_value:  # isotropic (no NaN: comparisons fail)
        return float(value) * np.eye(m)
    f = _plain_floats(value, m)
    if f is not None and min(f) >= 0 and max(f) <= max_value:  # diagonal
        return np.diag(f)
    a = _finite_array(key, value, f"a number, {m} numbers or an {m}x{m} matrix")
    if a.ndim == 0:
        a = float(a) * np.eye(m)
    elif a.shape == (m,):
        a = np.diag(a)
    elif a.shape != (m, m):
        raise SetpointError(f"{key}: shape {a.shape} not allowed; give a number, {m} numbers or "
                            f"an {m}x{m} matrix")
    problem, eig = psd_problem(a)
    if problem:
        raise SetpointError(f"{key} = {a.tolist()}: {problem}")
    a = 0.5 * a + 0.5 * a.T  # (the same bits as 0.5 * (a + a.T), without its overflow near float max)
    if eig.max() > max_value:
        raise SetpointError(f"{key}: largest eigenvalue {eig.max():.6g} {unit} exceeds the limit "
                            f"{max_value:g} {unit}")
    return a


def parse_setpoint(payload: bytes | str | dict, limits: LimitsConfig, task_dim: int,
                   n_joints: int | None = None) -> SetpointRequest:
    """Validate a setpoint message into a :class:`SetpointRequest` or raise SetpointError."""
    msg = loads(payload, "setpoint", SetpointError) if isinstance(payload, (bytes, str)) else payload
    return validate_setpoint(msg, limits, task_dim, n_joints)


def validate_setpoint(msg, limits: LimitsConfig, task_dim: int, n_joints: int | None = None) -> SetpointRequest:
    """A parsed setpoint message (any JSON value) into a :class:`SetpointRequest`, or SetpointError."""
    if not isinstance(msg, dict):
        raise SetpointError(f"setpoint must be a JSON object with keys {list(SETPOINT_KEYS)}")
    if not _KEY_SET.issuperset(msg):  # (no set made for a message of known keys)
        unknown = sorted(msg.keys() - _KEY_SET)
        raise SetpointError(f"unknown setpoint key(s) {unknown}; allowed are {list(SETPOINT_KEYS)}")
    if not msg:
        raise SetpointError(f"empty setpoint; give at least one of {list(SETPOINT_KEYS)}")
    m = task_dim
    x0 = v0 = K = B = M = law = wrench = None
    if "x0" in msg:
        x0 = _vector("x0", msg["x0"], m)
        lo, hi = limits.workspace_min_m, limits.workspace_max_m
        for v, a, b in zip(x0.tolist(), lo, hi):  # the position part (a loop: no generator made)
            if not a <= v <= b:
                raise SetpointError(f"x0 = {x0.tolist()} is outside the workspace box "
                                    f"{[float(v) for v in lo]} .. {[float(v) for v in hi]} m")
    if "v0" in msg:
        v0 = _vector("v0", msg["v0"], m)
    if "K" in msg:
        K = _gain("K", msg["K"], m, limits.stiffness_max_n_m, "N/m")
    if "B" in msg:
        B = _gain("B", msg["B"], m, limits.damping_max_n_s_m, "N s/m")
    if "M" in msg:
        M = _gain("M", msg["M"], m, limits.inertia_max_kg, "kg")
        low = float(np.linalg.eigvalsh(M).min())
        if low < limits.inertia_min_kg:
            raise SetpointError(f"M: smallest eigenvalue {low:.6g} kg is below the limit "
                                f"{limits.inertia_min_kg:g} kg (M must be positive definite)")
    if "wrench" in msg:
        wrench = _vector("wrench", msg["wrench"], m)
        if np.abs(wrench).max() > limits.wrench_max_n:
            raise SetpointError(f"wrench = {wrench.tolist()}: largest component exceeds the limit "
                                f"{limits.wrench_max_n:g} N")
    if "law" in msg:
        name = msg["law"]
        law = _LAW_OF.get(name) if type(name) is str else None
        if law is None:
            raise SetpointError(f"law = {_show(name)}: allowed are {list(Law.labels())}")
    posture = pk = pd = None
    if "posture" in msg:
        if n_joints is None:
            raise SetpointError("posture: this controller does not know its joint count")
        posture = _vector("posture", msg["posture"], n_joints)
    for key in ("posture_stiffness", "posture_damping"):
        if key in msg:
            v = msg[key]
            if isinstance(v, bool) or not isinstance(v, (int, float)) or not -math.inf < v < math.inf or v < 0:
                raise SetpointError(f"{key} = {_show(v)}: must be a finite number >= 0")
            if v > limits.posture_gain_max:
                raise SetpointError(f"{key} = {_show(v)}: exceeds the limit {limits.posture_gain_max:g}")
            if key == "posture_stiffness":
                pk = float(v)
            else:
                pd = float(v)
    # (made as a tuple is: the named tuple's own __new__ is Python code, ~1.5k instructions)
    return _new_tuple(SetpointRequest, (x0, v0, K, B, M, law, wrench, posture, pk, pd))


_new_tuple = tuple.__new__
