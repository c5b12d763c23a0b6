"""``hil replay --verify``: re-run the controller over a log's recorded inputs, compare torques.

The law and the safety stage are the same code the loop ran (:class:`hil.controller.Controller`),
fed with the recorded joint state, F/T sample and active setpoint of each cycle. For the same
code and config the torques are bit-exact: JSON keeps every float64 exactly.
"""
from __future__ import annotations

import numpy as np

from control.laws import Setpoint
from hil.config import parse_config
from hil.controller import Controller
from hil.errors import LogError
from logs.reader import config_text, iter_cycles


def verify(path, tolerance: float = 0.0) -> dict:
    cfg = parse_config(config_text(path), f"{path} (recorded config)")
    ctrl = Controller(cfg)
    n = 0
    max_cmd = max_lim = 0.0
    first_diff = None
    for rec in iter_cycles(path):
        sp = Setpoint(np.array(rec["x0"]), np.array(rec["v0"]), np.array(rec["K"]), np.array(rec["B"]))
        out = ctrl.compute(np.array(rec["q"]), np.array(rec["dq"]), np.array(rec["f_int"]), sp)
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
