"""``hil replay --verify``: re-run the controller over a log's recorded inputs, compare torques.

The law and the safety stage are the same code the loop ran (:class:`hil.controller.Controller`),
fed with the recorded joint state, F/T sample and active setpoint of each cycle; the stateful
safety stage is re-run in order over the recorded health bits and commands. For the same
code and config the torques are bit-exact: JSON keeps every float64 exactly.
"""
from __future__ import annotations

import numpy as np

from control.laws import Setpoint
from hil.config import parse_config
from hil.controller import Controller
from hil.errors import LogError
from hil.safety import Health
from logs.reader import config_text, iter_cycles
from logs.schema import (
    HEALTH_BUS_ERROR,
    HEALTH_DRIVE_FAULT,
    HEALTH_FT_FRESH,
    HEALTH_STATE_FRESH,
)


def health_of(bits: int) -> Health:
    return Health(bool(bits & HEALTH_STATE_FRESH), bool(bits & HEALTH_FT_FRESH),
                  bool(bits & HEALTH_DRIVE_FAULT), bool(bits & HEALTH_BUS_ERROR))



def verify(path, tolerance: float = 0.0) -> dict:
    cfg = parse_config(config_text(path), f"{path} (recorded config)")
    ctrl = Controller(cfg)
    n = 0
    max_cmd = max_lim = 0.0
    first_diff = None
    for rec in iter_cycles(path):
        sp = Setpoint(np.array(rec["x0"]), np.array(rec["v0"]), np.array(rec["K"]), np.array(rec["B"]))
        ctrl.safety.apply_commands(rec["commands"])
        out = ctrl.compute(np.array(rec["q"]), np.array(rec["dq"]), np.array(rec["f_int"]), sp,
                           health_of(rec["health"]))
        d_cmd = float(np.max(np.abs(out.terms.tau - np.array(rec["tau_cmd"]))))
        d_lim = float(np.max(np.abs(out.tau_limited - np.array(rec["tau_limited"]))))
        if first_diff is None and max(d_cmd, d_lim) > tolerance:
            first_diff = rec["cycle"]
        max_cmd, max_lim = max(max_cmd, d_cmd), max(max_lim, d_lim)
        n += 1
    if n == 0:
        raise LogError(f"{path}: no cycle records to replay")
    return {
        "cycles": n,
        "max_abs_torque_diff": max_cmd,
        "max_abs_limited_torque_diff": max_lim,
        "first_differing_cycle": first_diff,
        "bit_exact": max_cmd == 0.0 and max_lim == 0.0,
        "tolerance": tolerance,
        "ok": first_diff is None,
    }
