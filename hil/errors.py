"""The product's exception tree: every error it raises on purpose is a :class:`HilError`.

``except HilError`` catches them all, from the control laws to the log reader. The tree lives in
this one module, which imports nothing (and ``hil/__init__.py`` only names the version), so
every layer raises these classes without depending on the layers above it: ``control`` (pure
math), ``drivers``, ``sim_target`` and ``logs`` import ``hil.errors`` and nothing else of the
service. ``control.errors`` re-exports the control branch.

HilError
├── ConfigError        a config file or value is invalid (names key, value and what is allowed)
├── ProtocolError      a CAN frame cannot be encoded or decoded
│   ├── UnknownFrameError   an ID that the DBC does not define or we do not read
│   ├── FrameLengthError    a payload shorter/longer than the DBC says
│   ├── CrcError            the E2E CRC does not match (frame rejected whole)
│   └── EncodeRangeError    a value outside the signal's range in the DBC
├── SetpointError      a setpoint was refused (the active setpoint is untouched)
├── CommandError       a command over Zenoh was malformed or unknown
├── BusError           the CAN bus cannot be opened or used
│   └── BusLoadError        the configured cycle needs more than the allowed bus load (70 %)
├── StartupError       drives or sensor did not come up (wrong protocol version, no answer)
├── LogError           an MCAP log cannot be written, read or replayed
├── ControlError       a control law or analysis cannot use its input (also a ValueError)
│   ├── UnusableSetpoint    a setpoint the law cannot use: inertia shaping without M, M
│   │                       singular, K/B/M of the wrong shape
│   └── NonFiniteTorque     the law produced NaN or inf (e.g. NaN joint positions from a faulty
│                           encoder, or a nonlinear relation that returned inf): nothing is
│                           returned, so a NaN can never reach the drives silently
└── BenchUnavailable   a benchmark reference cannot be measured here (e.g. no cyclictest)

``SetpointError`` is the refusal of an incoming setpoint by the service's validation, before it
reaches the law; ``UnusableSetpoint`` is raised by the law itself (``hil.controller`` turns it
into a non-finite-torque fault of the cycle).
"""


class HilError(Exception):
    """Root of every error the project raises on purpose."""


class ConfigError(HilError, ValueError):
    """Invalid configuration. Example: ``loop.rate_hz = -5`` → names the key and the range."""


class ProtocolError(HilError):
    """A CAN frame could not be encoded or decoded."""


class UnknownFrameError(ProtocolError):
    """Example: a frame with ID 0x7FF on our bus, which the DBC does not define."""


class FrameLengthError(ProtocolError):
    """Example: a joint-state frame with 5 data bytes where the DBC says 8."""


class CrcError(ProtocolError):
    """Example: a bit flipped on the wire; the frame is rejected whole and counted."""


class EncodeRangeError(ProtocolError):
    """Example: a torque of 400 N m where the DBC signal spans ±327.68 N m."""


class SetpointError(HilError, ValueError):
    """Example: a stiffness matrix that is not symmetric; the active setpoint stays."""


class CommandError(HilError, ValueError):
    """Example: ``{"cmd": "explode"}`` on hil/<robot>/cmd; the reply lists the commands."""


class BusError(HilError):
    """Example: ``socketcan`` channel ``can0`` does not exist."""


class StartupError(HilError):
    """Example: a drive reports protocol version 2 where this controller speaks 1."""


class LogError(HilError):
    """Example: replaying an MCAP file that has no ``/hil/cycle`` channel."""


class BusLoadError(BusError):
    """Example: 7 joints and F/T at 1 kHz need ~200 % of a classic 1 Mbit/s bus; refused at start."""


class ControlError(HilError, ValueError):
    """Root of the errors raised by the control laws and analyses (``control``)."""


class UnusableSetpoint(ControlError):
    """The setpoint cannot be used by this law. Example: the inertia-shaping law with a singular
    or missing M, or a 3x3 K for a 2-D task space."""


class NonFiniteTorque(ControlError):
    """The computed joint torque is not finite; the message names the offending inputs."""


class BenchUnavailable(HilError):
    """A reference cannot be measured here. Example: ``cyclictest`` is not installed
    (``apt-get install rt-tests``); a helper process could not connect to Zenoh."""
