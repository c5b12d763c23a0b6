"""Hogan's impedance-control laws and analyses as pure functions on numpy and Pinocchio.

Nothing in this package touches a bus, a clock, Zenoh or MCAP: the same functions run in the
control loop, in log replay and in tests.
"""
from control.model import Kinematics, RobotModel, TaskSpace, planar_chain
from control.laws import Setpoint, StiffnessTerms, stiffness_damping

__all__ = [
    "Kinematics",
    "RobotModel",
    "TaskSpace",
    "planar_chain",
    "Setpoint",
    "StiffnessTerms",
    "stiffness_damping",
]
