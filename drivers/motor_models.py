"""The MIT-mode ranges of the motors the project knows, per model (PROTOCOLS.md §1.1-1.3).

An MIT frame scales position, velocity and torque symmetrically over ±P_MAX, ±V_MAX, ±T_MAX
and the gains over 0..KP_MAX, 0..KD_MAX; host and motor must use the same ranges or every
value is wrong. The figures below are the vendors' defaults as the cited sources give them;
a joint's config overrides any of them (``p_max`` ... ``kd_max``), and a DaMiao motor's own
PMAX, VMAX, TMAX (registers 21-23, user-editable) are read at bring-up and win.

Sources: Katz ``bgkatz/motorcontrol`` (Mini-Cheetah defaults); AK:
``neurobionics/TMotorCANControl`` ``mit_can.py`` and
``dfki-ric-underactuated-lab/mini-cheetah-tmotor-python-can`` ``canmotorlib.py``; DaMiao:
``enactic/openarm_can`` ``dm_motor_constants.hpp`` and ``huggingface/lerobot``
``motors/damiao/tables.py``. Where they disagree the choice is noted.
"""
from __future__ import annotations

from typing import NamedTuple

from hil.errors import ConfigError


class MitRanges(NamedTuple):
    """Symmetric ranges p ±p_max [rad], v ±v_max [rad/s], t ±t_max [N m]; gains 0..kp_max
    [N m/rad], 0..kd_max [N m s/rad]."""

    p_max: float
    v_max: float
    t_max: float
    kp_max: float = 500.0
    kd_max: float = 5.0


class MotorModel(NamedTuple):
    name: str
    family: str  # the MIT variant it speaks: "katz", "ak" or "damiao"
    ranges: MitRanges
    source: str


def _m(name, family, p, v, t, source):
    return MotorModel(name, family, MitRanges(p, v, t), source)


MOTOR_MODELS: dict[str, MotorModel] = {m.name: m for m in (
    _m("MINI-CHEETAH", "katz", 12.5, 65.0, 18.0, "bgkatz/motorcontrol defaults"),
    _m("AK80-9", "ak", 12.5, 50.0, 18.0, "TMotorCANControl"),
    _m("AK80-9-V2", "ak", 12.5, 25.64, 18.0, "dfki canmotorlib"),
    _m("AK80-6-V2", "ak", 12.5, 76.0, 12.0, "dfki canmotorlib, TMotorCANControl"),
    # dfki says ±24 N m, TMotorCANControl ±25: the wider one, so a torque the motor reports is
    # never outside the host's range; override t_max for a motor flashed with the other
    _m("AK70-10", "ak", 12.5, 50.0, 25.0, "TMotorCANControl (dfki: t_max 24)"),
    _m("AK60-6", "ak", 12.5, 50.0, 15.0, "TMotorCANControl"),
    _m("AK10-9-V1.1", "ak", 12.5, 50.0, 65.0, "dfki canmotorlib, TMotorCANControl"),
    _m("AK80-64", "ak", 12.5, 8.0, 144.0, "TMotorCANControl"),
    _m("DM4310", "damiao", 12.5, 30.0, 10.0, "openarm_can, lerobot"),
    _m("DM4310-48V", "damiao", 12.5, 50.0, 10.0, "openarm_can"),
    # openarm_can says 10 rad/s, lerobot and the Seeed wiki 8 (the factory default): 8
    _m("DM4340", "damiao", 12.5, 8.0, 28.0, "lerobot, Seeed wiki (openarm_can: v_max 10)"),
    _m("DM6006", "damiao", 12.5, 45.0, 20.0, "openarm_can"),
    _m("DM8006", "damiao", 12.5, 45.0, 40.0, "openarm_can"),
    _m("DM8009", "damiao", 12.5, 45.0, 54.0, "openarm_can, lerobot"),
    _m("DM10010L", "damiao", 12.5, 25.0, 200.0, "openarm_can"),
    _m("DM10010", "damiao", 12.5, 20.0, 200.0, "openarm_can"),
    _m("DMH3510", "damiao", 12.5, 280.0, 1.0, "openarm_can"),
    _m("DMH6215", "damiao", 12.5, 45.0, 10.0, "openarm_can"),
)}


def motor_model(name: str) -> MotorModel:
    """The model called ``name`` (case-insensitive); ConfigError listing the known ones if none."""
    m = MOTOR_MODELS.get(name.upper())
    if m is None:
        raise ConfigError(f"motor model {name!r} is not in the table; known models are "
                       f"{sorted(MOTOR_MODELS)} (or give p_max, v_max, t_max for the joint)")
    return m
