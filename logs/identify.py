"""``hil identify``: the rendered stiffness, damping and inertia, estimated from a logged push.

The model and the estimator on arrays: :mod:`logs.identify_fit`; here the log is read into
them (the window, its contiguous segments, the force source) and the estimates are reported
against what was commanded.

The law delay comes from the record (``delay="auto"``): 0 for the hil-arm drives' SYNC loop in
the lockstep sim (the sim steps the plant under the last torques, then samples: the torques
computed from that sample act over the next step), 1 for [[joint]] drives (a command-reply
drive answers cycle k's command with its state before it applies it, as drivers of the market
do; sim_target.drive_twins plays every protocol so). ``delay=N`` sets it.

What was commanded: K and B as recorded in each cycle; M as recorded when every cycle of the
window ran the inertia-shaping law (``law`` = 1, ``M`` field), otherwise the arm's own
end-point inertia (J I⁻¹ J')⁻¹ at the recorded joint positions, which is what the stiffness law
renders.
"""
from __future__ import annotations

import json
import math
import tomllib
from typing import Callable

import numpy as np

from control.laws import Law
from hil.errors import LogError
from logs.reader import LogFile, RecordedConfig, config_of_metadata, require_cycles
from logs.identify_fit import DEFAULT_CUTOFF_HZ, check_delay, check_max_lag, identify_arrays
from logs.schema import TOPIC_CYCLE, TOPIC_PERTURBATION

AXIS_NAMES = {1: ("x",), 2: ("x", "y"), 3: ("x", "y", "phi"), 6: ("x", "y", "z", "rx", "ry", "rz")}
# F/T components matching each task-space layout: planar (x, y[, phi]) uses Fx, Fy[, Tz].
FT_COMPONENTS = {1: (0,), 2: (0, 1), 3: (0, 1, 5), 6: (0, 1, 2, 3, 4, 5)}
# Below this R² on a pushed axis the model does not describe the force well: the estimates are
# reported with a warning (known pulses on the embedded sim give R² > 0.99).
POOR_FIT_R2 = 0.95
# The law delay of each kind of arm in the record (module doc): hil-arm drives, [[joint]] drives.
LAW_DELAY_HIL_ARM, LAW_DELAY_JOINT_DRIVES = 0, 1


def _perturbation_series(msgs: list[dict], cycles: np.ndarray, times: np.ndarray, m: int) -> np.ndarray:
    """Zero-order-hold force per cycle from /hil/perturbation messages."""
    f = np.zeros((len(cycles), m))
    events = []
    for rec in msgs:
        force = np.asarray(rec["force"], dtype=float)
        if force.size == 6 and m != 6:
            force = force[list(FT_COMPONENTS[m])]
        if force.size != m:
            raise LogError(f"{TOPIC_PERTURBATION}: force has {force.size} entries; expected {m} "
                           f"(task axes) or 6")
        if rec.get("cycle") is not None:
            pos = int(np.searchsorted(cycles, int(rec["cycle"]), side="left"))
        else:
            pos = int(np.searchsorted(times, int(rec["t_ns"]), side="left"))
        events.append((pos, force))
    events.sort(key=lambda e: e[0])
    for i, (pos, force) in enumerate(events):
        end = events[i + 1][0] if i + 1 < len(events) else len(cycles)
        f[pos:end] = force
    return f


def _arm_inertia(cfg_text: str | None, q: np.ndarray, arm_model) -> tuple[np.ndarray | None, str]:
    if cfg_text is None:
        return None, "unknown (no config metadata)"
    if arm_model is None:
        return None, "unknown (no arm model given: identify(..., arm_model=...), as `hil identify` does)"
    try:
        from control.mobility import endpoint_mobility

        model = arm_model(cfg_text)
        Ms = []
        for qk in q[:: max(1, len(q) // 200)]:
            W = endpoint_mobility(model, qk)
            if np.linalg.cond(W) > 1e8:
                continue
            Ms.append(np.linalg.inv(W))
        if not Ms:
            return None, "arm model (singular at the recorded joint positions)"
        return np.mean(Ms, axis=0), "arm model: (J I^-1 J')^-1 at the recorded q (the stiffness law renders it)"
    except Exception as exc:  # noqa: BLE001 - the estimate stands without a commanded M
        return None, f"unknown ({type(exc).__name__}: {exc})"


def _clipped_wrench(cfg_text: str | None, q: np.ndarray, tau_cmd: np.ndarray, tau_limited: np.ndarray,
                    arm_model) -> np.ndarray | None:
    """The task wrench the safety stage took off the law's, J⁺ᵀ (τ_limited − τ_cmd) per cycle
    (n, m) (its torque-rate limit acts at the steps of a push), or None without an arm model
    (then the cycles it limited are fitted as if it had not)."""
    d_tau = tau_limited - tau_cmd
    hit = np.flatnonzero(np.any(d_tau != 0.0, axis=1))
    if cfg_text is None or arm_model is None or not len(hit):
        return None
    try:
        model = arm_model(cfg_text)
    except Exception:  # noqa: BLE001 - the estimate stands without the correction
        return None
    out = np.zeros((len(q), model.task_dim))
    for k in hit:
        J = model.kinematics(q[k], np.zeros_like(q[k]), drift=False).J
        out[k] = np.linalg.lstsq(J.T, d_tau[k], rcond=None)[0]
    return out


def _num(v):
    v = float(v)
    return v if math.isfinite(v) else None


def law_delay(cfg: RecordedConfig | None) -> int:
    """The law delay of the recorded arm (module doc): LAW_DELAY_JOINT_DRIVES when its config has
    [[joint]] tables, else (hil-arm drives, or no config recorded) LAW_DELAY_HIL_ARM."""
    if cfg is None:
        return LAW_DELAY_HIL_ARM
    try:
        joints = tomllib.loads(cfg.toml).get("joint")
    except tomllib.TOMLDecodeError:
        joints = None
    return LAW_DELAY_JOINT_DRIVES if joints else LAW_DELAY_HIL_ARM


def _timebase(cfg: RecordedConfig | None, timebase: str) -> tuple[str, float | None]:
    """("cycles" | "clock", period [s] from the config). The embedded sim advances its plant one
    period per SYNC (lockstep), so its time is the cycle count, whatever the wall clock did."""
    rate = None if cfg is None else cfg.rate_hz
    period = 1.0 / rate if rate else None
    if timebase == "auto":
        timebase = "cycles" if cfg is not None and cfg.embedded else "clock"
    return timebase, period


def _checked(force_source: str, timebase: str, max_lag, delay) -> tuple[int, int | str]:
    """identify's options checked before the log is read: (max_lag, delay)."""
    if force_source not in ("auto", "perturbation", "f_int"):
        raise LogError(f"force source {force_source!r}: use auto, perturbation or f_int")
    if timebase not in ("auto", "cycles", "clock"):
        raise LogError(f"timebase {timebase!r}: use auto, cycles or clock")
    return check_max_lag(max_lag), (delay if delay == "auto" else check_delay(delay))


def _read(log: LogFile) -> tuple[list[dict], list[dict]]:
    """The cycle records and the perturbation records of ``log`` (each with its log time, ``_t``)."""
    recs, perts = [], []
    for ch, msg in log.messages(topics=[TOPIC_CYCLE, TOPIC_PERTURBATION]):
        (recs if ch.topic == TOPIC_CYCLE else perts).append(json.loads(msg.data) | {"_t": msg.log_time})
    require_cycles(log, bool(recs))
    if not recs:
        raise LogError(f"{log.path}: the {TOPIC_CYCLE} channel has no messages")
    return recs, perts


def _times(log, cfg, timebase: str, recs: list, cycles: np.ndarray) -> tuple[str, np.ndarray, float]:
    """(the time base used, each cycle's time [ns], the period [s]): the recorded cycle starts,
    or (time base "cycles") cycle k at k periods of the recorded config."""
    timebase, period = _timebase(cfg, timebase)
    t_mono = np.array([r["t_mono_ns"] for r in recs], dtype=float)
    dt = float(np.median(np.diff(t_mono))) / 1e9 if len(t_mono) > 1 else 0.0
    if timebase == "cycles":
        dt = period or dt
        t_mono = t_mono[0] + (cycles - cycles[0]) * dt * 1e9
    if not dt > 0:
        raise LogError(f"{log.path}: cannot tell the cycle period (fewer than two cycles)")
    return timebase, t_mono, dt


def _force(log, force_source: str, recs: list, perts: list, cycles: np.ndarray, m: int) -> tuple[str, np.ndarray]:
    """(the force source used, the external force per cycle): the recorded pulses, or the F/T
    sample in the task axes."""
    source = force_source
    if source == "auto":
        source = "perturbation" if perts else "f_int"
    if source == "f_int":
        return source, np.array([r["f_int"] for r in recs], dtype=float)[:, list(FT_COMPONENTS[m])]
    if not perts:
        raise LogError(f"{log.path}: no {TOPIC_PERTURBATION} messages (the force pulses were not "
                       "recorded); use --force f_int to regress on the F/T sample")
    return source, _perturbation_series(perts, cycles, np.array([r["_t"] for r in recs]), m)


def _segments(c: np.ndarray, tm: np.ndarray, dt: float) -> list[tuple[int, int]]:
    """The window's runs contiguous in index and in time (the loop skips schedule slots after a
    late cycle), as (start, end) indices."""
    breaks = np.flatnonzero((np.diff(c) != 1) | (np.abs(np.diff(tm) / 1e9 - dt) > 0.25 * dt)) + 1
    bounds = np.concatenate([[0], breaks, [len(c)]])
    return [(int(a), int(b)) for a, b in zip(bounds[:-1], bounds[1:])]


def _window(start_s, end_s, source: str, force: np.ndarray, t_rel: np.ndarray, recs: list) -> tuple[float, float]:
    """The fit's window [s from the first cycle]: given, or from 0.2 s before the first push to
    1 s after the last one ends, but not before the last change of the commanded law, K, B or M
    ahead of the first push (a setpoint that arrived late: the model is that of one law with
    constant gains)."""
    if start_s is None and end_s is None and source == "perturbation":
        active = np.flatnonzero(np.any(force != 0, axis=1))
        if not len(active):
            return t_rel[0], t_rel[-1]
        lo, hi = t_rel[active[0]] - 0.2, t_rel[active[-1]] + 1.0
        gains = np.array([[r.get("law", 0), *np.ravel(r["K"]), *np.ravel(r["B"]), *np.ravel(r.get("M", ()))]
                          for r in recs[:active[0] + 1]], dtype=float)
        changed = np.flatnonzero(np.any(np.diff(gains, axis=0) != 0, axis=1))
        if len(changed):
            lo = max(lo, t_rel[changed[-1] + 1])
        return lo, hi
    return (t_rel[0] if start_s is None else start_s), (t_rel[-1] if end_s is None else end_s)


def _axes(est: dict, Kc: np.ndarray, Bc: np.ndarray, Mc, names: tuple) -> list[dict]:
    """Per task axis: the commanded and estimated K, B, M (their diagonals), the errors, and the
    fit's offset, R2 and residual (an axis no push excited has no estimate)."""
    axes = []
    for i, name in enumerate(names):
        pushed = i in est["excited"]
        col = est["excited"].index(i) if pushed else None
        a = {
            "axis": name,
            "k_cmd": _num(Kc[:, i, i].mean()), "k_est": _num(est["K"][i, i]) if pushed else None,
            "b_cmd": _num(Bc[:, i, i].mean()), "b_est": _num(est["B"][i, i]) if pushed else None,
            "m_cmd": None if Mc is None else _num(Mc[i, i]),
            "m_est": _num(est["M"][i, i]) if pushed else None,
            "excited": pushed,
            "offset_n": _num(est["offset"][col]) if pushed else None,
            "r2": _num(est["r2"][col]) if pushed else None,
            "resid_rms_n": _num(est["resid_rms"][col]) if pushed else None,
        }
        for key in ("k", "b", "m"):
            cmd, e = a[f"{key}_cmd"], a[f"{key}_est"]
            a[f"{key}_err_percent"] = (100.0 * (e - cmd) / cmd) if (cmd and e is not None) else None
        axes.append(a)
    return axes


def _warnings(pulses_recorded: bool, max_lag: int, est: dict, axes: list[dict]) -> list[str]:
    warnings = []
    if not pulses_recorded:
        warnings.append(f"the file has no recorded perturbation pulses ({TOPIC_PERTURBATION}): the force is the "
                        "F/T sample f_int, and without a known excitation the estimates may not be the rendered "
                        "impedance (a run made for it: `hil demo --scenario perturbation`)")
    if max_lag > 0 and abs(est["lag"]) == max_lag:
        warnings.append(f"the force timing offset found, {est['lag']} cycles, is at the edge of the search range "
                        f"-{max_lag}..{max_lag}: the true offset may lie outside it, or the model does not fit "
                        "(try a larger --max-lag)")
    poor = [f"{a['axis']} (R2 {a['r2']:.3f})" for a in axes if a["r2"] is not None and a["r2"] < POOR_FIT_R2]
    if poor:
        warnings.append(f"poor fit on axis {', '.join(poor)}, below {POOR_FIT_R2}: the model "
                        f"M dV/dt = K(X0-X) + B(V0-V) + F, the law acting {est['delay']} cycles after its "
                        "sample, explains the force badly, so the estimates are unreliable")
    return warnings


def identify(path, *, force_source: str = "auto", start_s: float | None = None,
             end_s: float | None = None, cutoff_hz: float = DEFAULT_CUTOFF_HZ, max_lag: int = 2,
             timebase: str = "auto", arm_model: Callable[[str], object] | None = None,
             delay: int | str = "auto") -> dict:
    """Estimate the rendered impedance from a log. force_source: auto | perturbation | f_int.
    start_s / end_s: window from the first cycle [s]; default: around the pushes.
    timebase: cycles (lockstep sim: cycle k is at k periods), clock (recorded cycle start
    times; schedule slips split segments), auto (cycles for an embedded sim).
    arm_model: the robot model (``control.RobotModel``) of the recorded config's TOML text, for
    the commanded M of a window that ran the stiffness law (the arm's own end-point inertia);
    the service passes :func:`hil.controller.recorded_model` (logs never imports the service).
    Without it, that M is reported unknown.
    delay: the law delay in cycles (module doc), or "auto": :func:`law_delay` of the record."""
    max_lag, delay = _checked(force_source, timebase, max_lag, delay)
    log = LogFile(path)
    recs, perts = _read(log)
    cycles = np.array([r["cycle"] for r in recs])
    x = np.array([r["x"] for r in recs], dtype=float)
    m = x.shape[1]
    source, force = _force(log, force_source, recs, perts, cycles, m)
    # A feed-forward wrench joins the spring: M dV/dt = K(X0-X) + B(V0-V) + W + F_ext.
    wrench = np.array([r["wrench"] for r in recs], dtype=float) if "wrench" in recs[0] else None
    cfg = config_of_metadata(log.metadata, str(log.path)) if "config" in log.metadata else None
    timebase, t_mono, dt = _times(log, cfg, timebase, recs, cycles)
    t_rel = (t_mono - t_mono[0]) / 1e9
    lo, hi = _window(start_s, end_s, source, force, t_rel, recs)
    sel = np.flatnonzero((t_rel >= lo - 1e-12) & (t_rel <= hi + 1e-12))
    if len(sel) < 3:
        raise LogError(f"{log.path}: the window {lo:.3f}..{hi:.3f} s holds {len(sel)} cycles")
    segments = _segments(cycles[sel], t_mono[sel], dt)
    take = lambda key: np.array([recs[i][key] for i in sel], dtype=float)  # noqa: E731
    v, x0, v0 = take("v"), take("x0"), take("v0")
    inertia_law = "M" in recs[0] and all(int(recs[i].get("law", 0)) == Law.INERTIA for i in sel)
    # The inertia-shaping law feeds the F/T sample back (f_int, in the task axes); the stiffness law
    # does not, and a window mixing the two laws is fitted as if none did.
    f_fed = take("f_int")[:, list(FT_COMPONENTS[m])] if inertia_law else None
    clipped = _clipped_wrench(None if cfg is None else cfg.toml, take("q"), take("tau_cmd"),
                              take("tau_limited"), arm_model) if "tau_cmd" in recs[0] else None
    est = identify_arrays(x[sel], v, x0, v0, force[sel], dt, hold=(source == "perturbation"),
                          cutoff_hz=cutoff_hz, max_lag=max_lag, segments=segments, f_int=f_fed,
                          wrench=None if wrench is None else wrench[sel],
                          delay=law_delay(cfg) if delay == "auto" else delay, clipped=clipped)
    Kc, Bc = take("K"), take("B")
    if inertia_law:
        Mc, m_source = take("M").mean(axis=0), "recorded M (inertia-shaping law: commanded apparent inertia)"
    else:
        Mc, m_source = _arm_inertia(None if cfg is None else cfg.toml, take("q"), arm_model)
    names = AXIS_NAMES.get(m, tuple(str(i) for i in range(m)))
    axes = _axes(est, Kc, Bc, Mc, names)
    sub = np.ix_(est["excited"], est["excited"])
    warnings = _warnings(bool(perts), max_lag, est, axes)
    return {
        "path": str(log.path),
        "axes": axes,
        "force_source": source,
        "window_s": [float(t_rel[sel[0]]), float(t_rel[sel[-1]])],
        "cycles": int(len(sel)),
        "samples": est["samples"],
        "segments": len(segments),
        "force_lag_cycles": est["lag"],
        "law_delay_cycles": est["delay"],
        "law_delay_from": "the record" if delay == "auto" else "given",
        "force_feedback": f_fed is not None,
        "cutoff_hz": cutoff_hz,
        "timebase": timebase,
        "commanded_constant": bool(np.ptp(Kc, axis=0).max() < 1e-9 and np.ptp(Bc, axis=0).max() < 1e-9),
        "m_source": m_source,
        "condition": est["condition"],
        "perturbations": len(perts),
        "warnings": warnings,
        "matrices": {"axes": [names[i] for i in est["excited"]],
                     "K_est": est["K"][sub].tolist(), "B_est": est["B"][sub].tolist(),
                     "M_est": est["M"][sub].tolist(),
                     "feedthrough_est": est["feedthrough"][sub].tolist() if f_fed is not None else None},
    }


def format_identify(r: dict) -> str:
    def f(v, fmt="{:10.3f}"):
        return f"{'-':>10}" if v is None else fmt.format(v)

    lines = [f"{r['path']}: force from {r['force_source']}, window {r['window_s'][0]:.3f}..{r['window_s'][1]:.3f} s, "
             f"{r['samples']} samples, force lag {r['force_lag_cycles']} cycles, law delay {r['law_delay_cycles']} "
             f"cycles ({r['law_delay_from']}), m: {r['m_source']}",
             f"  {'axis':<6}{'K cmd':>10}{'K est':>10}{'B cmd':>10}{'B est':>10}{'M cmd':>10}{'M est':>10}{'R2':>10}"]
    for a in r["axes"]:
        lines.append(f"  {a['axis']:<6}{f(a['k_cmd'])}{f(a['k_est'])}{f(a['b_cmd'])}{f(a['b_est'])}"
                     f"{f(a['m_cmd'])}{f(a['m_est'])}{f(a['r2'], '{:10.4f}')}")
    if not r["commanded_constant"]:
        lines.append("  note: the commanded K or B changed inside the window; k_cmd/b_cmd are means")
    for w in r.get("warnings", []):
        lines.append(f"  warning: {w}")
    return "\n".join(lines)
