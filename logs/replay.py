"""``hil replay --verify``: re-run the controller over a log's recorded inputs, compare torques.

The law and the safety stage are the same code the loop ran (:class:`hil.controller.Controller`),
fed with the recorded joint state, F/T sample and active setpoint of each cycle; the stateful
safety stage is re-run in order over the recorded health bits and commands. For the same
code and config the torques are bit-exact: JSON keeps every float64 exactly.
"""
from __future__ import annotations

import math

from pathlib import Path

import numpy as np

from control.laws import Setpoint
from hil.config import parse_config
from hil.controller import Controller
from hil_errors import LogError
from hil.safety import Health
from logs.progress import Progress
from logs.reader import LogFile, config_text, iter_cycles
from logs.schema import (
    HEALTH_BUS_ERROR,
    HEALTH_DRIVE_FAULT,
    HEALTH_FT_FRESH,
    HEALTH_STATE_FRESH,
    META_SEGMENT,
)


def health_of(bits: int) -> Health:
    return Health(bool(bits & HEALTH_STATE_FRESH), bool(bits & HEALTH_FT_FRESH),
                  bool(bits & HEALTH_DRIVE_FAULT), bool(bits & HEALTH_BUS_ERROR))



def _run_label(run: dict | None) -> str:
    """'started 2026-12-13 15:50:33 on vm' from a file's ``run`` metadata."""
    if not run:
        return "no 'run' metadata"
    parts = []
    try:
        from datetime import datetime

        start = datetime.fromtimestamp(int(run["started_unix_ns"]) / 1e9)
        parts.append(f"started {start:%Y-%m-%d %H:%M:%S}.{start.microsecond // 1000:03d}")
    except (KeyError, ValueError, OverflowError, OSError):
        pass
    if run.get("host"):
        parts.append(f"on {run['host']}")
    if run.get("synthetic"):
        parts.append(f"synthetic ({run['synthetic']})")
    return " ".join(parts) or "run " + ", ".join(f"{k}={v}" for k, v in sorted(run.items()))


def check_one_run(paths) -> list[Path]:
    """The files, if they are one run: a single file, or segments of one rotated run, in order.

    Every file of a run carries the same ``run`` metadata (versions, host, start time) and, when
    the run was rotated, a ``segment`` record (index from 1, the previous file's name). Refused
    with a :class:`LogError` naming the files: a file given twice, files of different runs, two
    whole (unrotated) files of one run, segments out of order or with segments missing between.
    A run may start at a later segment (verify then starts mid-run, see :func:`verify`).
    """
    paths = [Path(p) for p in ([paths] if isinstance(paths, (str, Path)) else paths)]
    if len(paths) <= 1:
        return paths
    seen: dict[Path, Path] = {}
    for p in paths:
        key = p.resolve()
        if key in seen:
            raise LogError(f"{p}: given twice" + ("" if str(seen[key]) == str(p) else f" (also as {seen[key]})")
                           + "; give each file of the run once, in order")
        seen[key] = p
    metas = [LogFile(p).read_metadata() for p in paths]
    runs = [m.get("run") for m in metas]
    for p, run in zip(paths, runs):
        if not run:
            raise LogError(f"{p}: no 'run' metadata, so it cannot be told whether it belongs to the same run "
                           f"as {paths[0] if p != paths[0] else paths[1]}; replay it on its own")
    for p, run in zip(paths[1:], runs[1:]):
        if run != runs[0]:
            raise LogError(
                f"{paths[0]} ({_run_label(runs[0])}) and {p} ({_run_label(run)}) are from different runs: "
                "replay takes one run, a single file or the files of one rotated run in order "
                "(run-0001.mcap, run-0002.mcap...); replay each run on its own")
    segs = [m.get(META_SEGMENT) for m in metas]
    for p, seg in zip(paths, segs):
        if not seg:
            raise LogError(f"{p} holds a whole run (it has no 'segment' record: the run was not rotated), "
                           f"and {len(paths) - 1} other file(s) of the same run were given; give one file")
    try:
        index = [int(seg["index"]) for seg in segs]
    except (KeyError, ValueError) as exc:
        raise LogError(f"{paths[0]}..{paths[-1]}: a 'segment' record without a valid index ({exc})") from None
    for i in range(1, len(paths)):
        a, b = index[i - 1], index[i]
        if b == a:
            raise LogError(f"{paths[i - 1]} and {paths[i]} are both segment {a} of the run "
                           "(a copy, e.g. a recovered one?); give each segment once")
        if b < a:
            order = [str(p) for _, p in sorted(zip(index, paths))]
            raise LogError(f"segments out of order: {paths[i - 1]} is segment {a} but comes before "
                           f"{paths[i]} (segment {b}); give them in order: {' '.join(order)}")
        if b > a + 1:
            missing = ", ".join(str(k) for k in range(a + 1, b))
            raise LogError(f"segment{'s' if b > a + 2 else ''} {missing} of the run missing between "
                           f"{paths[i - 1]} (segment {a}) and {paths[i]} (segment {b}); "
                           "give every segment, in order")
    return paths


def _floats(values) -> np.ndarray:
    """A recorded array as float64: null (a value that was not finite) becomes NaN."""
    return np.array(values, dtype=float)


def _torque_diff(replayed: np.ndarray, recorded: np.ndarray) -> float:
    """The largest |difference|; a joint non-finite on both sides (a failed law's NaN, recorded as
    null) agrees, non-finite on one side only is an infinite difference."""
    bad_a, bad_b = ~np.isfinite(replayed), ~np.isfinite(recorded)
    if not (bad_a.any() or bad_b.any()):
        return float(np.max(np.abs(replayed - recorded)))
    if (bad_a != bad_b).any():
        return math.inf
    ok = ~bad_a
    return float(np.max(np.abs(replayed[ok] - recorded[ok]))) if ok.any() else 0.0


def verify(path, tolerance: float = 0.0, progress: bool | None = None) -> dict:
    """Replay ``path`` (one file, or the files of a rotated run in order) through the controller.

    The stateful safety stage starts from its initial state, so a rotated run is verified from
    its first file on; a later file alone starts mid-run and may differ in its first cycles.
    """
    paths = [Path(path)] if isinstance(path, (str, Path)) else [Path(p) for p in path]
    if not paths:
        raise LogError("replay --verify: no log file given")
    if not (isinstance(tolerance, (int, float)) and tolerance >= 0):  # also refuses NaN
        raise LogError(f"replay --verify: tolerance {tolerance!r} must be a number >= 0 [N m]")
    check_one_run(paths)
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
                sp = Setpoint(_floats(rec["x0"]), _floats(rec["v0"]), _floats(rec["K"]), _floats(rec["B"]),
                      _floats(rec["M"]))
                ctrl.safety.apply_commands(rec["commands"])
                out = ctrl.compute(_floats(rec["q"]), _floats(rec["dq"]), _floats(rec["f_int"]), sp,
                                   health_of(rec["health"]), int(rec["law"]), _floats(rec["wrench"]),
                                   (_floats(rec["posture"]), rec["posture_gains"][0], rec["posture_gains"][1]))
                tau_cmd, tau_lim = _floats(rec["tau_cmd"]), _floats(rec["tau_limited"])
                d_cmd = _torque_diff(out.terms.tau, tau_cmd)
                d_lim = _torque_diff(out.tau_limited, tau_lim)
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
