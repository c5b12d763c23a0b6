"""``hil replay --verify``: re-run the controller over a log's recorded inputs, compare torques.

The law and the safety stage are the same code the loop ran (:class:`hil.controller.Controller`),
fed with the recorded joint state, F/T sample and active setpoint of each cycle; the stateful
safety stage is re-run in order over the recorded health bits and commands. For the same
code and config the torques are bit-exact: JSON keeps every float64 exactly.
"""
from __future__ import annotations

from pathlib import Path

import numpy as np

from control.laws import Setpoint
from hil.config import parse_config
from hil.controller import Controller
from hil.errors import LogError
from hil.safety import Health
from logs.progress import Progress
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



def verify(path, tolerance: float = 0.0, progress: bool | None = None) -> dict:
    """Replay ``path`` (one file, or the files of a rotated run in order) through the controller.

    The stateful safety stage starts from its initial state, so a rotated run is verified from
    its first file on; a later file alone starts mid-run and may differ in its first cycles.
    """
    paths = [Path(path)] if isinstance(path, (str, Path)) else [Path(p) for p in path]
    if not paths:
        raise LogError("replay --verify: no log file given")
    cfg = parse_config(config_text(paths[0]), f"{paths[0]} (recorded config)")
    ctrl = Controller(cfg)
    n = 0
    max_cmd = max_lim = 0.0
    first_diff = None
    detail = None
    for p in paths:
        bar = Progress(p.stat().st_size if p.is_file() else 0, f"verify {p.name}", progress)
        try:
            for rec in iter_cycles(p, progress=bar.update):
                sp = Setpoint(np.array(rec["x0"]), np.array(rec["v0"]), np.array(rec["K"]), np.array(rec["B"]),
                      np.array(rec["M"]))
                ctrl.safety.apply_commands(rec["commands"])
                out = ctrl.compute(np.array(rec["q"]), np.array(rec["dq"]), np.array(rec["f_int"]), sp,
                                   health_of(rec["health"]), int(rec["law"]), np.array(rec["wrench"]),
                                   (np.array(rec["posture"]), rec["posture_gains"][0], rec["posture_gains"][1]))
                tau_cmd, tau_lim = np.array(rec["tau_cmd"]), np.array(rec["tau_limited"])
                d_cmd = float(np.max(np.abs(out.terms.tau - tau_cmd)))
                d_lim = float(np.max(np.abs(out.tau_limited - tau_lim)))
                if first_diff is None and max(d_cmd, d_lim) > tolerance:
                    first_diff = rec["cycle"]
                    detail = {"cycle": rec["cycle"], "file": str(p),
                              "tau_cmd_recorded": tau_cmd.tolist(), "tau_cmd_replayed": out.terms.tau.tolist(),
                              "tau_limited_recorded": tau_lim.tolist(),
                              "tau_limited_replayed": out.tau_limited.tolist()}
                max_cmd, max_lim = max(max_cmd, d_cmd), max(max_lim, d_lim)
                n += 1
        finally:
            bar.close()
    if n == 0:
        raise LogError(f"{paths[0]}: no cycle records to replay")
    return {
        "cycles": n,
        "max_abs_torque_diff": max_cmd,
        "max_abs_limited_torque_diff": max_lim,
        "first_differing_cycle": first_diff,
        "first_difference": detail,
        "bit_exact": max_cmd == 0.0 and max_lim == 0.0,
        "tolerance": tolerance,
        "ok": first_diff is None,
    }


def format_verify(r: dict) -> str:
    return (f"{r['cycles']} cycles replayed; max |torque difference| {r['max_abs_torque_diff']:.3g} N m (law), "
            f"{r['max_abs_limited_torque_diff']:.3g} N m (after safety); "
            + ("bit-exact" if r["bit_exact"] else
               ("within tolerance" if r["ok"] else f"first differing cycle {r['first_differing_cycle']}")))
