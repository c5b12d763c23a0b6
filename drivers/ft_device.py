"""What every force/torque sensor implements (the sensor's counterpart of :mod:`drivers.drive_protocol`),
and the wrench in the task frame with the tool's gravity removed.

A sensor module (``drivers/rft.py``) is pure, as a drive protocol is: it returns
``(frame_id, data)`` pairs and takes received frames with their receive time. It offers
bring-up and shut-down as :class:`~drivers.drive_protocol.Step` sequences (played by
:class:`~drivers.drive_protocol.SequenceRunner` with its :meth:`FtDevice.waiting_for`), the
per-cycle :meth:`FtDevice.begin_cycle` / :meth:`FtDevice.feed` / :meth:`FtDevice.finish`, and
its bus load (:meth:`FtDevice.cycle_slots`). :meth:`FtDevice.finish` gives an
:class:`FtReading`: the six-vector in the *sensor's* frame, as measured.

:func:`task_wrench` then turns it into the wrench the law uses, pure and without state: the
tool's weight (mass, centre of mass in the sensor frame) removed, rotated into the task (base)
frame by the flange's orientation and the sensor's mounting, and its moment taken about a point
of the flange (default the flange origin):

    R_bs = R_bf R_fs                      sensor axes in the base frame
    f_g = R_bs^T m g,  m_g = c x f_g      the tool's weight as the sensor reads it [sensor frame]
    f_c = f - f_g,     m_c = m - m_g      the contact wrench [sensor frame, about its origin]
    F = R_bs f_c
    M = R_bs m_c + R_bf (o - p) x F       about the flange point p; o: the sensor origin [flange frame]

A bias (tare) taken by the sensor removes whatever it read at that moment: tare with the tool
off (then remove its gravity here), or with ``tool`` mass 0 when the tare is taken with the tool
on and the orientation does not change.
"""
from __future__ import annotations

import enum
from typing import NamedTuple, Protocol as TypingProtocol, Sequence, runtime_checkable

import numpy as np

from drivers.bus_load import FrameSlot
from drivers.drive_protocol import FrameVerdict, Step, Until
from hil.errors import ConfigError

GRAVITY = (0.0, 0.0, -9.81)  # [m/s^2] in the base frame


class FtStatus(enum.Enum):
    """A reading's status. STALE: no sample within ``max_age_s`` (or none yet); SATURATED: a
    value is at the end of its integer field (the load is larger); OVERLOAD: the sensor reports
    an axis past its rated load (its own overload bits)."""

    OK = "ok"
    STALE = "stale"
    SATURATED = "saturated"
    OVERLOAD = "overload"


class FtReading(NamedTuple):
    """One cycle's sample: wrench (6,) [Fx, Fy, Fz N, Tx, Ty, Tz N m] in the sensor frame (the
    latest accepted, held when not fresh); fresh: a sample newer than ``max_age_s``; status;
    age_s [s] (inf: never); overload: the sensor's overload bits (0 none); rejected, foreign:
    frames rejected since the last finish, frames of IDs the sensor does not send."""

    wrench: np.ndarray
    fresh: bool
    status: FtStatus
    age_s: float
    overload: int
    rejected: int
    foreign: int


@runtime_checkable
class FtDevice(TypingProtocol):
    """The interface (module doc). One instance reads one sensor on one bus."""

    name: str

    def tx_ids(self) -> frozenset[int]:
        """Every ID it sends (the bus sender's allow-list)."""

    def rx_ids(self) -> frozenset[int]:
        """Every ID it reads."""

    def bringup(self) -> tuple[Step, ...]:
        """From power-on to streaming: configuration, tare if asked, start."""

    def shutdown(self) -> tuple[Step, ...]:
        """Stop streaming."""

    def waiting_for(self, until: Until, since_s: float) -> list[str]:
        """What a step still waits for (empty: it holds)."""

    def begin_cycle(self, now_s: float) -> list[tuple[int, bytes]]:
        """Open a cycle; frames to send first (a streamed sensor: none)."""

    def feed(self, frame_id: int, data: bytes, t_s: float) -> FrameVerdict | None:
        """One received frame; its verdict, None for an ID it does not read. Never raises for
        bad frame content."""

    def finish(self, now_s: float) -> FtReading:
        """Close the cycle: the reading, judged by age."""

    def cycle_slots(self, rate_hz: float) -> tuple[FrameSlot, ...]:
        """The frames one cycle at ``rate_hz`` puts on its bus."""


class Mounting(NamedTuple):
    """The sensor on the flange: rotation (3, 3), the sensor's axes in the flange frame
    (R_fs); offset_m (3,), the sensor's origin in the flange frame [m]."""

    rotation: np.ndarray
    offset_m: np.ndarray


class ToolLoad(NamedTuple):
    """What hangs on the sensor: mass_kg [kg], com_m (3,) its centre of mass in the sensor frame [m]."""

    mass_kg: float
    com_m: np.ndarray


def mounting(rotation: Sequence[Sequence[float]] = ((1, 0, 0), (0, 1, 0), (0, 0, 1)),
             offset_m: Sequence[float] = (0.0, 0.0, 0.0)) -> Mounting:
    """A checked :class:`Mounting` (ConfigError for a rotation that is not one)."""
    r = np.asarray(rotation, dtype=float)
    o = np.asarray(offset_m, dtype=float)
    if r.shape != (3, 3) or o.shape != (3,) or not np.all(np.isfinite(r)) or not np.all(np.isfinite(o)):
        raise ConfigError(f"F/T mounting: rotation must be 3x3 and offset_m 3 finite numbers, got {r.shape}, {o.shape}")
    if not np.allclose(r @ r.T, np.eye(3), atol=1e-6) or not np.isclose(np.linalg.det(r), 1.0, atol=1e-6):
        raise ConfigError(f"F/T mounting: rotation {r.tolist()} is not a rotation (orthonormal, determinant 1)")
    return Mounting(r, o)


def tool_load(mass_kg: float = 0.0, com_m: Sequence[float] = (0.0, 0.0, 0.0)) -> ToolLoad:
    c = np.asarray(com_m, dtype=float)
    if not (np.isfinite(mass_kg) and mass_kg >= 0) or c.shape != (3,) or not np.all(np.isfinite(c)):
        raise ConfigError(f"F/T tool: mass_kg = {mass_kg!r} must be >= 0 and com_m 3 finite numbers")
    return ToolLoad(float(mass_kg), c)


def tool_gravity(rotation_base_flange: np.ndarray, mount: Mounting, tool: ToolLoad,
                 gravity=GRAVITY) -> np.ndarray:
    """(6,) the wrench the tool's weight puts on the sensor, in the sensor frame [N, N m]."""
    r_bs = np.asarray(rotation_base_flange, dtype=float) @ mount.rotation
    f = r_bs.T @ (tool.mass_kg * np.asarray(gravity, dtype=float))
    return np.concatenate((f, np.cross(tool.com_m, f)))


def task_wrench(wrench_sensor: np.ndarray, rotation_base_flange: np.ndarray, mount: Mounting,
                tool: ToolLoad, about_m: Sequence[float] = (0.0, 0.0, 0.0), gravity=GRAVITY) -> np.ndarray:
    """(6,) the contact wrench in the base frame, its moment about the flange point ``about_m``
    [m, flange frame], the tool's gravity removed (module doc). rotation_base_flange: (3, 3)."""
    w = np.asarray(wrench_sensor, dtype=float)
    r_bf = np.asarray(rotation_base_flange, dtype=float)
    r_bs = r_bf @ mount.rotation
    c = w - tool_gravity(r_bf, mount, tool, gravity)
    force = r_bs @ c[:3]
    lever = r_bf @ (mount.offset_m - np.asarray(about_m, dtype=float))
    return np.concatenate((force, r_bs @ c[3:] + np.cross(lever, force)))
