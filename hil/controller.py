"""The pure per-cycle computation, shared by the loop and by ``hil replay --verify``.

Given the decoded inputs of a cycle and the active setpoint, it returns every term of the law and
the torque after the safety stage. Same code, same config, same inputs → the same bits.
"""
from __future__ import annotations

from typing import NamedTuple

import numpy as np

from control.errors import NonFiniteTorque
from control.laws import Setpoint, StiffnessTerms, stiffness_damping
from control.model import RobotModel, TaskSpace, planar_chain
from hil.config import Config
from hil.safety import Fault, Health, SafetyResult, SafetySpec, SafetyStage, StopCategory


def build_model(cfg: Config) -> RobotModel:
    r = cfg.robot
    return planar_chain(r.links_m, r.masses_kg, gravity=r.gravity_m_s2, task_space=TaskSpace.XY,
                        name=r.name)


def safety_spec(cfg: Config) -> SafetySpec:
    s = cfg.safety
    names = {f.name.lower(): f for f in Fault}
    return SafetySpec(
        torque_limit_nm=cfg.limits.torque_nm, torque_rate_nm_s=s.torque_rate_nm_s,
        joint_min_rad=s.joint_min_rad, joint_max_rad=s.joint_max_rad, stale_cycles=s.stale_cycles,
        ramp_time_s=s.ramp_time_s, hold_damping_nm_s=s.hold_damping_nm_s,
        reactions={names[name]: StopCategory(cat) for name, cat in s.reactions},
    )


class CycleOutput(NamedTuple):
    terms: StiffnessTerms
    safety: SafetyResult

    @property
    def tau_limited(self) -> np.ndarray:
        return self.safety.tau


class Controller:
    """The law, then the safety stage (stateful: latched faults, rate limit, ramps)."""

    def __init__(self, cfg: Config, model: RobotModel | None = None):
        self.cfg = cfg
        self.model = model if model is not None else build_model(cfg)
        self.safety = SafetyStage(safety_spec(cfg), 1.0 / cfg.loop.rate_hz)
        self.gravity_compensation = cfg.controller.gravity_compensation

    def law(self, q: np.ndarray, dq: np.ndarray, f_int: np.ndarray, sp: Setpoint) -> StiffnessTerms:
        """Every term of the law; NaN-filled terms when it cannot give a finite torque."""
        try:
            return stiffness_damping(self.model, q, dq, sp, self.gravity_compensation)
        except NonFiniteTorque:
            n, m = self.model.nv, self.model.task_dim
            nan_m, nan_n = np.full(m, np.nan), np.full(n, np.nan)
            return StiffnessTerms(nan_m, nan_m, nan_m, nan_m, nan_n, nan_n, nan_n, nan_n)

    def compute(self, q: np.ndarray, dq: np.ndarray, f_int: np.ndarray, sp: Setpoint,
                health: Health) -> CycleOutput:
        terms = self.law(q, dq, f_int, sp)
        return CycleOutput(terms, self.safety.step(terms.tau, q, dq, terms.tau_gravity, health))
