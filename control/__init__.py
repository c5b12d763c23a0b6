"""Hogan's impedance-control laws and analyses as pure functions on numpy and Pinocchio.

Nothing in this package touches a bus, a clock, Zenoh or MCAP: the same functions run in the
control loop, in log replay and in tests (timing the laws is ``hil bench``'s job:
:mod:`hil.bench.law`).

Modules: ``model`` (the Pinocchio adapter, task spaces, planar chains), ``urdf`` (any URDF, the
shipped Panda), ``laws`` (stiffness + damping), ``inertia_shaping`` (eq. 15), ``relations``
(nonlinear K[·], B[·], friction V(ω)), ``mobility`` and ``redundancy`` (Appendix II),
``stiffness_analysis`` (Appendix III), ``plotting`` (figures), ``errors``.
"""
from control.errors import ControlError, NonFiniteTorque, UnusableSetpoint
from control.inertia_shaping import (
    DEFAULT_POLICY,
    Fallback,
    InertiaShapingTerms,
    InverseMode,
    InversePolicy,
    inertia_shaping,
)
from control.laws import Setpoint, StiffnessTerms, stiffness_damping
from control.model import Dynamics, Kinematics, RobotModel, TaskSpace, planar_chain
from control.relations import (
    DirectionalStiffness,
    SaturatingSpring,
    ViscousCoulombFriction,
    apply_relation,
)
from control.urdf import PANDA_READY, load_urdf, panda, panda_urdf_path

__all__ = [
    "ControlError",
    "NonFiniteTorque",
    "UnusableSetpoint",
    "DEFAULT_POLICY",
    "Fallback",
    "InertiaShapingTerms",
    "InverseMode",
    "InversePolicy",
    "inertia_shaping",
    "Setpoint",
    "StiffnessTerms",
    "stiffness_damping",
    "Dynamics",
    "Kinematics",
    "RobotModel",
    "TaskSpace",
    "planar_chain",
    "DirectionalStiffness",
    "SaturatingSpring",
    "ViscousCoulombFriction",
    "apply_relation",
    "PANDA_READY",
    "load_urdf",
    "panda",
    "panda_urdf_path",
]
