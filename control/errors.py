"""Errors raised by ``control``: the control branch of the project's one exception tree.

ControlError           (a HilError, and a ValueError)
├── UnusableSetpoint   a setpoint the law cannot use: inertia shaping without M, M singular,
│                      K/B/M of the wrong shape
└── NonFiniteTorque    the law produced NaN or inf (e.g. NaN joint positions from a faulty
                       encoder, or a nonlinear relation that returned inf): nothing is returned,
                       so a NaN can never reach the drives silently

The classes are defined in :mod:`hil.errors`, the project's one exception tree, which imports
nothing (``control`` stays free of the service and of I/O: that module is the only one of
``hil`` it imports), so ``except HilError`` catches them with every other error of the project.
"""
import math

import numpy as np

from hil.errors import ControlError, NonFiniteTorque, UnusableSetpoint

__all__ = ["ControlError", "NonFiniteTorque", "UnusableSetpoint", "finite_or_raise"]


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
