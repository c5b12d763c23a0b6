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
from hil.safety import Fault, SafetyStage


def build_model(cfg: Config) -> RobotModel:
    r = cfg.robot
    return planar_chain(r.links_m, r.masses_kg, gravity=r.gravity_m_s2, task_space=TaskSpace.XY,
                        name=r.name)


class CycleOutput(NamedTuple):
    terms: StiffnessTerms
    tau_limited: np.ndarray
    flags: Fault


class Controller:
    def __init__(self, cfg: Config, model: RobotModel | None = None):
        self.cfg = cfg
        self.model = model if model is not None else build_model(cfg)
        self.safety = SafetyStage(cfg.limits.torque_nm)
        self.gravity_compensation = cfg.controller.gravity_compensation

    def compute(self, q: np.ndarray, dq: np.ndarray, f_int: np.ndarray, sp: Setpoint) -> CycleOutput:
        """The law's terms and the torque to send. A non-finite law output sends zero torque."""
        try:
            terms = stiffness_damping(self.model, q, dq, sp, self.gravity_compensation)
        except NonFiniteTorque:
            n, m = self.model.nv, self.model.task_dim
            nan_m, nan_n = np.full(m, np.nan), np.full(n, np.nan)
            terms = StiffnessTerms(nan_m, nan_m, nan_m, nan_m, nan_n, nan_n, nan_n, nan_n)
        safe = self.safety.apply(terms.tau)
        return CycleOutput(terms, safe.tau, safe.flags)
