"""The project's exception tree, under the service's name: ``from hil.errors import HilError``.

Every error the project raises on purpose is a :class:`HilError`, from the control laws to the
log reader. The classes are defined in :mod:`hil_errors` (the tree and what each class means is
documented there), which imports nothing, so that ``control``, ``drivers``, ``sim_target`` and
``logs`` raise the same classes without importing the service; this module is the same tree
for the service and its users.
"""
from hil_errors import (
    BenchUnavailable,
    BusError,
    BusLoadError,
    CommandError,
    ConfigError,
    ControlError,
    CrcError,
    EncodeRangeError,
    FrameLengthError,
    HilError,
    LogError,
    NonFiniteTorque,
    ProtocolError,
    SetpointError,
    StartupError,
    UnknownFrameError,
    UnusableSetpoint,
)

__all__ = [
    "BenchUnavailable",
    "BusError",
    "BusLoadError",
    "CommandError",
    "ConfigError",
    "ControlError",
    "CrcError",
    "EncodeRangeError",
    "FrameLengthError",
    "HilError",
    "LogError",
    "NonFiniteTorque",
    "ProtocolError",
    "SetpointError",
    "StartupError",
    "UnknownFrameError",
    "UnusableSetpoint",
]
