"""Errors raised by ``control``. All derive from :class:`ControlError`, itself a ``ValueError``.

ControlError
├── SetpointError      a setpoint the law cannot use: inertia shaping without M, M singular,
│                      K/B/M of the wrong shape
└── NonFiniteTorque    the law produced NaN or inf (e.g. NaN joint positions from a faulty
                       encoder, or a nonlinear relation that returned inf): nothing is returned,
                       so a NaN can never reach the drives silently
"""
import math

import numpy as np


class ControlError(ValueError):
    """Root of the errors raised by the control laws and analyses."""


class SetpointError(ControlError):
    """The setpoint cannot be used by this law (wrong shape, missing or singular M)."""


class NonFiniteTorque(ControlError):
    """The computed joint torque is not finite; the message names the offending inputs."""


def finite_or_raise(tau, q, dq, law: str) -> None:
    """Raise :class:`NonFiniteTorque` unless every torque is finite (~0.3 µs on the good path:
    a finite τ·τ means every τ is finite; only an overflow of it needs the element-wise test)."""
    if isinstance(tau, np.ndarray) and tau.ndim == 1 and math.isfinite(tau.dot(tau)):
        return
    if np.isfinite(tau).all():
        return
    raise NonFiniteTorque(
        f"{law} produced a non-finite torque {np.asarray(tau).tolist()} at q={np.asarray(q).tolist()}, "
        f"dq={np.asarray(dq).tolist()}; check the joint state and the setpoint for NaN/inf"
    )
