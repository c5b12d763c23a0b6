"""The simulated hil-arm target's settings (:class:`SimSpec`, its emulated wire :class:`WireSpec`),
validated when made; :class:`~sim_target.target.SimTarget` runs them."""
from __future__ import annotations

from dataclasses import dataclass, field

from drivers.protocol import PROTOCOL_VERSION
from sim_target.faults import FaultSpec
from sim_target.plant import ForcePulse, FrictionSpec, WallSpec
from sim_target.sensors import SensorSpec

MODES = ("lockstep", "realtime")


@dataclass(frozen=True)
class WireSpec:
    """Emulated wire: nominal and (CAN FD) data-phase bit rates [bit/s]."""

    bitrate: int = 1_000_000
    data_bitrate: int = 5_000_000


@dataclass(frozen=True)
class SimSpec:
    """Simulated target settings.

    torque_limit_nm: per-drive saturation [N m] (one value, or one per joint). fd: reply with
    the packed CAN FD frames. mode: ``lockstep`` or ``realtime`` (:mod:`sim_target.target`). friction,
    payload_kg (a body of mass Me held at the end-point), pulses (external force pulses),
    integrator: see :mod:`sim_target.plant`. sensors: :mod:`sim_target.sensors`. wire: emulate
    frame durations (None: frames take no time). faults: a fault script. brakes: a joint whose
    drive is not enabled is locked by its holding brake (False: it moves freely).
    """

    wall: WallSpec = field(default_factory=WallSpec)
    substeps: int = 4
    watchdog_s: float = 0.020
    heartbeat_period_s: float = 0.100
    torque_limit_nm: float | tuple[float, ...] = 100.0
    protocol_version: int = PROTOCOL_VERSION
    fd: bool = False
    mode: str = "lockstep"
    friction: FrictionSpec = field(default_factory=FrictionSpec)
    payload_kg: float = 0.0
    pulses: tuple[ForcePulse, ...] = ()
    integrator: str = "semi_implicit_euler"
    sensors: SensorSpec = field(default_factory=SensorSpec)
    wire: WireSpec | None = None
    faults: tuple[FaultSpec, ...] = ()
    brakes: bool = True  # joints of drives that are not enabled are held (holding brakes)

    def __post_init__(self):
        if self.mode not in MODES:
            raise ValueError(f"mode must be one of {MODES}, got {self.mode!r}")
        if not self.watchdog_s > 0:
            raise ValueError(f"watchdog_s must be > 0, got {self.watchdog_s}")
