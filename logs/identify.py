"""``hil identify``: the rendered stiffness, damping and inertia, estimated from a logged push.

Model (Hogan 1985, eq. 12–13): the end-point behaves as
    M dV/dt = K (X0 − X) + B (V0 − V) + F_ext,
so F_ext = K (X − X0) + B (V − V0) + M dV/dt, linear in K, B, M (a recorded feed-forward
wrench W, which the law adds to the spring, is added to F_ext). Least squares regresses the
external force on (X − X0, V − V0, dV/dt) and a constant (F/T bias, residual gravity) over the
axes that were pushed; with one axis pushed this is the per-axis regression, with several it
also estimates the cross terms (a full K, B, M over those axes).

Numerics:
- The force is either the known perturbation (``/hil/perturbation``, zero-order hold: it acts
  over a cycle's whole interval) or the F/T sample ``f_int`` (sampled at the cycle start). The
  equation is written at the middle of each cycle interval: X, V averaged over its two ends,
  dV/dt = (V[k+1] − V[k]) / dt, which is second-order accurate for a held force.
- Differentiating V amplifies its noise, and noise in a regressor biases least squares toward
  zero. Every signal of the regression (both sides) goes through the same zero-phase Gaussian
  low-pass (−3 dB at ``cutoff_hz``, default 20 Hz); a linear filter applied to every term keeps
  the linear equation exact, and the derivative is a central difference of the filtered V.
- A force timing offset of whole cycles (the sim applying a pulse one cycle late) is found by
  trying lags of ``-max_lag..max_lag`` cycles and keeping the smallest residual.
- Cycle gaps split the run into contiguous segments, each filtered and differentiated alone.

What was commanded: K and B as recorded in each cycle; M as recorded when every cycle of the
window ran the inertia-shaping law (``law`` = 1, ``M`` field), otherwise the arm's own
end-point inertia (J I⁻¹ J')⁻¹ at the recorded joint positions, which is what the stiffness law
renders.
"""
from __future__ import annotations

import json
import math
from typing import Callable

import numpy as np

from control.laws import Law
from hil.errors import LogError
from logs.reader import LogFile, RecordedConfig, config_of_metadata, require_cycles
from logs.schema import TOPIC_CYCLE, TOPIC_PERTURBATION

AXIS_NAMES = {1: ("x",), 2: ("x", "y"), 3: ("x", "y", "phi"), 6: ("x", "y", "z", "rx", "ry", "rz")}
# F/T components matching each task-space layout: planar (x, y[, phi]) uses Fx, Fy[, Tz].
FT_COMPONENTS = {1: (0,), 2: (0, 1), 3: (0, 1, 5), 6: (0, 1, 2, 3, 4, 5)}
# Below this R² on a pushed axis the model does not describe the force well: the estimates are
# reported with a warning (known pulses on the embedded sim give R² > 0.99).
POOR_FIT_R2 = 0.95


def check_max_lag(max_lag) -> int:
    if isinstance(max_lag, bool) or not isinstance(max_lag, (int, np.integer)) or max_lag < 0:
        raise LogError(f"identify: max-lag {max_lag!r}: max-lag must be >= 0 (a whole number of cycles)")
    return int(max_lag)


def gaussian_kernel(cutoff_hz: float, dt: float) -> np.ndarray:
    """Unit-gain Gaussian FIR with −3 dB at ``cutoff_hz``: H(f) = exp(−2π²σ²f²)."""
    # |H(fc)| = 1/sqrt(2)  <=>  2 pi^2 sigma^2 fc^2 = ln(2)/2
    sigma = math.sqrt(math.log(2)) / (2 * math.pi * cutoff_hz) / dt  # [samples]
    sigma = max(sigma, 0.5)
    half = int(math.ceil(4 * sigma))
    t = np.arange(-half, half + 1)
    g = np.exp(-0.5 * (t / sigma) ** 2)
    return g / g.sum()


def _filter(a: np.ndarray, g: np.ndarray) -> np.ndarray:
    """'valid' convolution along axis 0 (no edge effects: the ends are dropped)."""
    return np.stack([np.convolve(a[:, j], g, mode="valid") for j in range(a.shape[1])], axis=1)


def segment_rows(x, v, x0, v0, f, dt: float, g: np.ndarray, hold: bool, lag: int):
    """Filtered regressors (e, ev, a) and force of one contiguous segment, at interval middles.

    x, v, x0, v0, f: (n, m). ``hold``: f[k] acts over [t_k, t_k+1) (perturbation); else f is
    sampled at t_k and its interval value is the trapezoid mean. ``lag``: the force was recorded
    ``lag`` cycles late, so f[k + lag] acts over cycle k's interval (negative: early).
    """
    n = len(x)
    lag = -lag  # below: f[k] pairs with the state of cycle k + lag
    if lag > 0:
        f = f[:n - lag] if n > lag else f[:0]
        x, v, x0, v0 = x[lag:], v[lag:], x0[lag:], v0[lag:]
    elif lag < 0:
        f = f[-lag:]
        x, v, x0, v0 = x[:lag], v[:lag], x0[:lag], v0[:lag]
    if len(x) < len(g) + 2:
        return None
    e = x - x0
    ev = v - v0
    e_mid = 0.5 * (e[:-1] + e[1:])
    ev_mid = 0.5 * (ev[:-1] + ev[1:])
    a_mid = np.diff(v, axis=0) / dt
    f_mid = f[:-1] if hold else 0.5 * (f[:-1] + f[1:])
    return tuple(_filter(s, g) for s in (e_mid, ev_mid, a_mid, f_mid))


def _solve(rows, excited: list[int]):
    e = np.concatenate([r[0] for r in rows])
    ev = np.concatenate([r[1] for r in rows])
    a = np.concatenate([r[2] for r in rows])
    f = np.concatenate([r[3] for r in rows])
    E = excited
    phi = np.hstack([e[:, E], ev[:, E], a[:, E], np.ones((len(e), 1))])
    scale = phi.std(axis=0)
    scale[-1] = 1.0
    scale[scale == 0] = 1.0
    theta_s, _res, _rank, sv = np.linalg.lstsq(phi / scale, f[:, E], rcond=None)
    theta = theta_s / scale[:, None]
    resid = f[:, E] - phi @ theta
    cond = float(sv[0] / sv[-1]) if sv[-1] > 0 else math.inf
    return theta, resid, f[:, E], cond


def identify_arrays(x, v, x0, v0, force, dt: float, *, hold: bool = True, cutoff_hz: float = 20.0,
                    max_lag: int = 2, segments=None, excite_ratio: float = 0.05) -> dict:
    """Estimate K, B, M (m, m) from arrays (n, m). ``segments``: list of (start, stop) index
    ranges that are contiguous in time (default: all). Returns matrices over the pushed axes."""
    max_lag = check_max_lag(max_lag)
    x, v, x0, v0, force = (np.asarray(a, dtype=float) for a in (x, v, x0, v0, force))
    n, m = x.shape
    if not cutoff_hz > 0 or not cutoff_hz < 0.5 / dt:
        raise LogError(f"identify: cutoff_hz = {cutoff_hz} must be in (0, {0.5 / dt:g}) Hz (Nyquist)")
    g = gaussian_kernel(cutoff_hz, dt)
    segments = segments or [(0, n)]
    std = force.std(axis=0)
    if not np.any(std > 0):
        raise LogError("identify: the external force never changes; nothing was pushed")
    excited = [j for j in range(m) if std[j] > excite_ratio * std.max()]
    best = None
    for lag in range(-max_lag, max_lag + 1):
        rows = [r for a, b in segments
                if (r := segment_rows(x[a:b], v[a:b], x0[a:b], v0[a:b], force[a:b], dt, g, hold, lag))
                is not None]
        if not rows:
            continue
        theta, resid, fy, cond = _solve(rows, excited)
        sse = float(np.sum(resid ** 2))
        if best is None or sse < best[0]:
            best = (sse, lag, theta, resid, fy, cond, sum(len(r[0]) for r in rows))
    if best is None:
        raise LogError(f"identify: too few contiguous cycles (need more than {len(g) + 2 + max_lag} "
                       f"in a row for a {cutoff_hz} Hz filter)")
    _sse, lag, theta, resid, fy, cond, n_rows = best
    p = len(excited)
    if n_rows < 20 * (3 * p + 1):
        raise LogError(f"identify: only {n_rows} usable samples for {3 * p + 1} unknowns per axis "
                       f"(need {20 * (3 * p + 1)}); the run has too few contiguous cycles in the window")
    K = np.full((m, m), np.nan)
    B = np.full((m, m), np.nan)
    M = np.full((m, m), np.nan)
    for col, i in enumerate(excited):
        K[i, excited] = theta[0:p, col]
        B[i, excited] = theta[p:2 * p, col]
        M[i, excited] = theta[2 * p:3 * p, col]
    var = fy.var(axis=0)
    r2 = 1.0 - resid.var(axis=0) / np.where(var > 0, var, 1.0)
    return {"K": K, "B": B, "M": M, "offset": theta[-1], "excited": excited, "lag": lag,
            "r2": r2, "resid_rms": np.sqrt((resid ** 2).mean(axis=0)), "samples": n_rows,
            "condition": cond, "kernel_samples": len(g)}


# --- from a log --------------------------------------------------------------------------------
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


def _num(v):
    v = float(v)
    return v if math.isfinite(v) else None


def _timebase(cfg: RecordedConfig | None, timebase: str) -> tuple[str, float | None]:
    """("cycles" | "clock", period [s] from the config). The embedded sim advances its plant one
    period per SYNC (lockstep), so its time is the cycle count, whatever the wall clock did."""
    rate = None if cfg is None else cfg.rate_hz
    period = 1.0 / rate if rate else None
    if timebase == "auto":
        timebase = "cycles" if cfg is not None and cfg.embedded else "clock"
    return timebase, period


def identify(path, *, force_source: str = "auto", start_s: float | None = None,
             end_s: float | None = None, cutoff_hz: float = 20.0, max_lag: int = 2,
             timebase: str = "auto", arm_model: Callable[[str], object] | None = None) -> dict:
    """Estimate the rendered impedance from a log. force_source: auto | perturbation | f_int.
    start_s / end_s: window from the first cycle [s]; default: around the pushes.
    timebase: cycles (lockstep sim: cycle k is at k periods), clock (recorded cycle start
    times; schedule slips split segments), auto (cycles for an embedded sim).
    arm_model: the robot model (``control.RobotModel``) of the recorded config's TOML text, for
    the commanded M of a window that ran the stiffness law (the arm's own end-point inertia);
    the service passes :func:`hil.controller.recorded_model` (logs never imports the service).
    Without it, that M is reported unknown."""
    if force_source not in ("auto", "perturbation", "f_int"):
        raise LogError(f"force source {force_source!r}: use auto, perturbation or f_int")
    if timebase not in ("auto", "cycles", "clock"):
        raise LogError(f"timebase {timebase!r}: use auto, cycles or clock")
    max_lag = check_max_lag(max_lag)
    log = LogFile(path)
    recs, perts = [], []
    for ch, msg in log.messages(topics=[TOPIC_CYCLE, TOPIC_PERTURBATION]):
        (recs if ch.topic == TOPIC_CYCLE else perts).append(json.loads(msg.data) | {"_t": msg.log_time})
    require_cycles(log, bool(recs))
    if not recs:
        raise LogError(f"{log.path}: the {TOPIC_CYCLE} channel has no messages")
    cycles = np.array([r["cycle"] for r in recs])
    times = np.array([r["_t"] for r in recs])
    x = np.array([r["x"] for r in recs], dtype=float)
    m = x.shape[1]
    source = force_source
    if source == "auto":
        source = "perturbation" if perts else "f_int"
    if source == "perturbation":
        if not perts:
            raise LogError(f"{log.path}: no {TOPIC_PERTURBATION} messages (the force pulses were not "
                           "recorded); use --force f_int to regress on the F/T sample")
        force = _perturbation_series(perts, cycles, times, m)
    else:
        force = np.array([r["f_int"] for r in recs], dtype=float)[:, list(FT_COMPONENTS[m])]
    if "wrench" in recs[0]:
        # A feed-forward wrench joins the spring: M dV/dt = K(X0-X) + B(V0-V) + W + F_ext.
        force = force + np.array([r["wrench"] for r in recs], dtype=float)
    cfg = config_of_metadata(log.metadata, str(log.path)) if "config" in log.metadata else None
    timebase, period = _timebase(cfg, timebase)
    t_mono = np.array([r["t_mono_ns"] for r in recs], dtype=float)
    dt = float(np.median(np.diff(t_mono))) / 1e9 if len(t_mono) > 1 else 0.0
    if timebase == "cycles":
        dt = period or dt
        t_mono = t_mono[0] + (cycles - cycles[0]) * dt * 1e9
    t_rel = (t_mono - t_mono[0]) / 1e9
    if not dt > 0:
        raise LogError(f"{log.path}: cannot tell the cycle period (fewer than two cycles)")
    # Window: given, or from 0.2 s before the first push to 1 s after the last one ends.
    if start_s is None and end_s is None and source == "perturbation":
        active = np.flatnonzero(np.any(force != 0, axis=1))
        if len(active):
            lo, hi = t_rel[active[0]] - 0.2, t_rel[active[-1]] + 1.0
        else:
            lo, hi = t_rel[0], t_rel[-1]
    else:
        lo = t_rel[0] if start_s is None else start_s
        hi = t_rel[-1] if end_s is None else end_s
    sel = np.flatnonzero((t_rel >= lo - 1e-12) & (t_rel <= hi + 1e-12))
    if len(sel) < 3:
        raise LogError(f"{log.path}: the window {lo:.3f}..{hi:.3f} s holds {len(sel)} cycles")
    # Contiguous in index and in time (the loop skips schedule slots after a late cycle).
    c, tm = cycles[sel], t_mono[sel]
    breaks = np.flatnonzero((np.diff(c) != 1) | (np.abs(np.diff(tm) / 1e9 - dt) > 0.25 * dt)) + 1
    bounds = np.concatenate([[0], breaks, [len(c)]])
    segments = [(int(a), int(b)) for a, b in zip(bounds[:-1], bounds[1:])]
    take = lambda key: np.array([recs[i][key] for i in sel], dtype=float)  # noqa: E731
    v, x0, v0 = take("v"), take("x0"), take("v0")
    est = identify_arrays(x[sel], v, x0, v0, force[sel], dt, hold=(source == "perturbation"),
                          cutoff_hz=cutoff_hz, max_lag=max_lag, segments=segments)
    Kc, Bc = take("K"), take("B")
    if "M" in recs[0] and all(int(recs[i].get("law", 0)) == Law.INERTIA for i in sel):
        Mc, m_source = take("M").mean(axis=0), "recorded M (inertia-shaping law: commanded apparent inertia)"
    else:
        Mc, m_source = _arm_inertia(None if cfg is None else cfg.toml, take("q"), arm_model)
    names = AXIS_NAMES.get(m, tuple(str(i) for i in range(m)))
    axes = []
    for i in range(m):
        pushed = i in est["excited"]
        col = est["excited"].index(i) if pushed else None
        axes.append({
            "axis": names[i],
            "k_cmd": _num(Kc[:, i, i].mean()), "k_est": _num(est["K"][i, i]) if pushed else None,
            "b_cmd": _num(Bc[:, i, i].mean()), "b_est": _num(est["B"][i, i]) if pushed else None,
            "m_cmd": None if Mc is None else _num(Mc[i, i]),
            "m_est": _num(est["M"][i, i]) if pushed else None,
            "excited": pushed,
            "offset_n": _num(est["offset"][col]) if pushed else None,
            "r2": _num(est["r2"][col]) if pushed else None,
            "resid_rms_n": _num(est["resid_rms"][col]) if pushed else None,
        })
    for a in axes:
        for key in ("k", "b", "m"):
            cmd, e = a[f"{key}_cmd"], a[f"{key}_est"]
            a[f"{key}_err_percent"] = (100.0 * (e - cmd) / cmd) if (cmd and e is not None) else None
    sub = np.ix_(est["excited"], est["excited"])
    warnings = []
    if not perts:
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
                        "M dV/dt = K(X0-X) + B(V0-V) + F explains the force badly, so the estimates are unreliable")
    return {
        "path": str(log.path),
        "axes": axes,
        "force_source": source,
        "window_s": [float(t_rel[sel[0]]), float(t_rel[sel[-1]])],
        "cycles": int(len(sel)),
        "samples": est["samples"],
        "segments": len(segments),
        "force_lag_cycles": est["lag"],
        "cutoff_hz": cutoff_hz,
        "timebase": timebase,
        "commanded_constant": bool(np.ptp(Kc, axis=0).max() < 1e-9 and np.ptp(Bc, axis=0).max() < 1e-9),
        "m_source": m_source,
        "condition": est["condition"],
        "perturbations": len(perts),
        "warnings": warnings,
        "matrices": {"axes": [names[i] for i in est["excited"]],
                     "K_est": est["K"][sub].tolist(), "B_est": est["B"][sub].tolist(),
                     "M_est": est["M"][sub].tolist()},
    }


def format_identify(r: dict) -> str:
    def f(v, fmt="{:10.3f}"):
        return f"{'-':>10}" if v is None else fmt.format(v)

    lines = [f"{r['path']}: force from {r['force_source']}, window {r['window_s'][0]:.3f}..{r['window_s'][1]:.3f} s, "
             f"{r['samples']} samples, lag {r['force_lag_cycles']} cycles, m: {r['m_source']}",
             f"  {'axis':<6}{'K cmd':>10}{'K est':>10}{'B cmd':>10}{'B est':>10}{'M cmd':>10}{'M est':>10}{'R2':>10}"]
    for a in r["axes"]:
        lines.append(f"  {a['axis']:<6}{f(a['k_cmd'])}{f(a['k_est'])}{f(a['b_cmd'])}{f(a['b_est'])}"
                     f"{f(a['m_cmd'])}{f(a['m_est'])}{f(a['r2'], '{:10.4f}')}")
    if not r["commanded_constant"]:
        lines.append("  note: the commanded K or B changed inside the window; k_cmd/b_cmd are means")
    for w in r.get("warnings", []):
        lines.append(f"  warning: {w}")
    return "\n".join(lines)
