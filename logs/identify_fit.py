"""The estimator of ``hil identify`` on arrays (logs.identify reads them from a log): the
rendered stiffness, damping and inertia from a push, by least squares on the sampled law.

Model. Hogan (1985, eq. 12–13) asks the end-point to behave as
    M dV/dt = K (X0 − X) + B (V0 − V) + W + F_ext
(W: a recorded feed-forward wrench, which the law adds to the spring). The loop renders it as a
sampled law: cycle j reads X_j, V_j (at t_j) and the F/T sample F_int,j, and the task wrench it
computes is held by the drives over one period, ``d`` periods later (the law delay: over
[t_{j+d}, t_{j+d+1})). In the task space the arm is Λ(q) dV/dt = F_act + F_ext (+ gravity and
velocity terms the law cancels); over interval i = [t_i, t_{i+1}) the mean acceleration is
exactly a_i = (V_{i+1} − V_i) / dt, the velocity change under the held torque. So:

- the stiffness law, F_act,j = K(X0−X)_j + B(V0−V)_j + W_j (M is the arm's own Λ):
      M a_i = K(X0−X)_{i−d} + B(V0−V)_{i−d} + W_{i−d} + F_ext,i
- the inertia-shaping law (eq. 15), F_act,j = Λ M⁻¹ (K(X0−X)_j + B(V0−V)_j + W_j + F_int,j) − F_int,j:
      M a_i = K(X0−X)_{i−d} + B(V0−V)_{i−d} + W_{i−d} + F_int,{i−d} + C (F_ext,i − F_int,{i−d}),
  C = M Λ⁻¹. With d = 0 and F_int = F_ext this is Hogan's equation. With d ≥ 1 the law answers a
  change of F_ext d cycles late, and for those cycles the arm meets the change with its own
  inertia Λ, not M: at each step of a pulse it gains the velocity Λ⁻¹ ΔF d·dt where M⁻¹ ΔF d·dt
  was asked for. A model without the C term reads that extra velocity as a smaller M: the
  estimator before this one found M 1.33 kg for 1.5 commanded on MIT-mode drives.

The regression is linear in K, B, M and C (C a free matrix over the pushed axes: no arm model is
needed, and Λ's slow change over a small push is second order), with a constant (F/T bias,
residual gravity) per pushed axis, over the axes that were pushed (with one axis this is the
per-axis regression; with several it also estimates the cross terms).

Why it is unbiased. Every term but a_i is what the law itself used in cycle i − d (the recorded
X, V, F_int, K, B, W) or the known force F_ext, and the equations hold exactly for the interval
means; least squares on exact regressors recovers the parameters, and zero-mean noise on the
left-hand side (the F/T sample's) leaves the estimate unbiased. What is left is noise in a_i,
from the drives' velocity resolution (MIT mode's 12-bit velocity: 0.024 rad/s), an error in a
regressor that biases M toward zero in proportion to its variance after the filter below, which
is why the default cutoff is 10 Hz. (The velocity, not a second difference of X: the drives
resolve V far better than X, moteus's int16 position being 1e-4 rev.)

Numerics:
- The force is either the known perturbation (``/hil/perturbation``, zero-order hold: it acts
  over a cycle's whole interval) or the F/T sample ``f_int`` (sampled at the cycle start: its
  interval value is the trapezoid mean).
- Differentiating V amplifies its noise. Every signal of the regression (both sides) goes
  through the same zero-phase Gaussian low-pass (−3 dB at ``cutoff_hz``, default 10 Hz); a
  linear filter applied to every term keeps the linear equation exact.
- A force timing offset of whole cycles (the sim applying a pulse one cycle late) is found by
  trying lags of ``-max_lag..max_lag`` cycles and keeping the smallest residual.
- Cycle gaps split the run into contiguous segments, each filtered and differentiated alone.
"""
from __future__ import annotations

import math

import numpy as np

from hil.errors import LogError

DEFAULT_CUTOFF_HZ = 10.0


def check_max_lag(max_lag) -> int:
    if isinstance(max_lag, bool) or not isinstance(max_lag, (int, np.integer)) or max_lag < 0:
        raise LogError(f"identify: max-lag {max_lag!r}: max-lag must be >= 0 (a whole number of cycles)")
    return int(max_lag)


def check_delay(delay) -> int:
    if isinstance(delay, bool) or not isinstance(delay, (int, np.integer)) or delay < 0:
        raise LogError(f"identify: delay {delay!r}: the law delay must be a whole number of cycles >= 0 "
                       "(or \"auto\": from the record)")
    return int(delay)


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


def segment_rows(x, v, x0, v0, force, f_int, wrench, dt: float, g: np.ndarray, hold: bool, lag: int,
                 delay: int, clipped=None):
    """Filtered rows (y, e, ev, a, dF) of the sampled-law model (module doc) for one contiguous
    segment; dF is None without force feedback (``f_int`` None: the stiffness law).

    x, v, x0, v0, force, f_int, wrench: (n, m). Row i: y = F_int[i-d] + W[i-d] (force feedback)
    or F_ext,i + W[i-d] (none); e = (X - X0)[i-d]; ev = (V - V0)[i-d]; a = (V[i+1] - V[i]) / dt;
    dF = F_ext,i - F_int[i-d]. F_ext,i is ``force[i + lag]`` (``hold``: the force acts over
    interval i) or the mean of ``force[i + lag]`` and ``force[i + lag + 1]`` (sampled): a force
    recorded ``lag`` cycles late (negative: early). ``delay`` = d. ``clipped``: the task wrench the
    safety stage took off the law's (J⁺ᵀ (τ_limited − τ_cmd), module doc), added where it acts.
    """
    n = len(x)
    lo = max(delay, -lag, 0)
    hi = min(n - 1, n - lag - (0 if hold else 1))  # i + 1 < n for a; i + lag (+ 1) < n
    if hi - lo < len(g) + 2:
        return None
    i = np.arange(lo, hi)
    src = i - delay
    fe = force[i + lag] if hold else 0.5 * (force[i + lag] + force[i + lag + 1])
    w = 0.0 if wrench is None else wrench[src]
    c = 0.0 if clipped is None else clipped[src]
    if f_int is None:
        y, df = fe + w + c, None
    else:
        y, df = f_int[src] + w, fe - f_int[src] + c
    a = (v[i + 1] - v[i]) / dt
    rows = [_filter(s, g) for s in (y, (x - x0)[src], (v - v0)[src], a)]
    return (*rows, None if df is None else _filter(df, g))


def _solve(rows, excited: list[int]):
    """Least squares over the stacked rows (y, e, ev, a, dF): y[:, E] on e[:, E], ev[:, E],
    a[:, E] (and dF[:, E] when given) and a constant. Returns (theta, residuals, y[:, E], cond)."""
    y, e, ev, a = (np.concatenate([r[k] for r in rows]) for k in range(4))
    E = excited
    parts = [e[:, E], ev[:, E], a[:, E]]
    if rows[0][4] is not None:
        parts.append(np.concatenate([r[4] for r in rows])[:, E])
    phi = np.hstack(parts + [np.ones((len(e), 1))])
    scale = phi.std(axis=0)
    scale[-1] = 1.0
    scale[scale == 0] = 1.0
    theta_s, _res, _rank, sv = np.linalg.lstsq(phi / scale, y[:, E], rcond=None)
    theta = theta_s / scale[:, None]
    resid = y[:, E] - phi @ theta
    cond = float(sv[0] / sv[-1]) if sv[-1] > 0 else math.inf
    return theta, resid, y[:, E], cond


def identify_arrays(x, v, x0, v0, force, dt: float, *, hold: bool = True, cutoff_hz: float = DEFAULT_CUTOFF_HZ,
                    max_lag: int = 2, segments=None, excite_ratio: float = 0.05, f_int=None, wrench=None,
                    delay: int = 0, clipped=None) -> dict:
    """Estimate K, B, M (m, m) from arrays (n, m). ``segments``: list of (start, stop) index
    ranges that are contiguous in time (default: all). Returns matrices over the pushed axes.

    force: the external force F_ext per cycle (held over the cycle: ``hold``; else sampled at its
    start). f_int: the F/T sample the law fed back each cycle (the inertia-shaping law), or None
    (the stiffness law: no force feedback). wrench: the recorded feed-forward wrench, or None.
    delay: the law delay d [cycles] (module doc). ``feedthrough`` is C (with force feedback).
    clipped: (n, m) the task wrench the safety stage took off the law's each cycle, or None.
    """
    max_lag = check_max_lag(max_lag)
    delay = check_delay(delay)
    x, v, x0, v0, force = (np.asarray(a, dtype=float) for a in (x, v, x0, v0, force))
    f_int = None if f_int is None else np.asarray(f_int, dtype=float)
    wrench = None if wrench is None else np.asarray(wrench, dtype=float)
    clipped = None if clipped is None else np.asarray(clipped, dtype=float)
    n, m = x.shape
    if not cutoff_hz > 0 or not cutoff_hz < 0.5 / dt:
        raise LogError(f"identify: cutoff_hz = {cutoff_hz} must be in (0, {0.5 / dt:g}) Hz (Nyquist)")
    g = gaussian_kernel(cutoff_hz, dt)
    segments = segments or [(0, n)]
    std = force.std(axis=0)
    if not np.any(std > 0):
        raise LogError("identify: the external force never changes; nothing was pushed")
    excited = [j for j in range(m) if std[j] > excite_ratio * std.max()]
    cut = (lambda a_, b_, s: None if s is None else s[a_:b_])  # noqa: E731
    best = None
    for lag in range(-max_lag, max_lag + 1):
        rows = [r for a, b in segments
                if (r := segment_rows(x[a:b], v[a:b], x0[a:b], v0[a:b], force[a:b], cut(a, b, f_int),
                                      cut(a, b, wrench), dt, g, hold, lag, delay, cut(a, b, clipped))) is not None]
        if not rows:
            continue
        theta, resid, fy, cond = _solve(rows, excited)
        sse = float(np.sum(resid ** 2))
        if best is None or sse < best[0]:
            best = (sse, lag, theta, resid, fy, cond, sum(len(r[0]) for r in rows))
    if best is None:
        raise LogError(f"identify: too few contiguous cycles (need more than {len(g) + 2 + max_lag + delay} "
                       f"in a row for a {cutoff_hz} Hz filter)")
    _sse, lag, theta, resid, fy, cond, n_rows = best
    p = len(excited)
    n_par = theta.shape[0]
    if n_rows < 20 * n_par:
        raise LogError(f"identify: only {n_rows} usable samples for {n_par} unknowns per axis "
                       f"(need {20 * n_par}); the run has too few contiguous cycles in the window")
    K, B, M, C = (np.full((m, m), np.nan) for _ in range(4))
    for col, i in enumerate(excited):
        K[i, excited] = theta[0:p, col]
        B[i, excited] = theta[p:2 * p, col]
        M[i, excited] = theta[2 * p:3 * p, col]
        if n_par > 3 * p + 1:
            C[i, excited] = -theta[3 * p:4 * p, col]  # (y = ... - C dF)
    var = fy.var(axis=0)
    r2 = 1.0 - resid.var(axis=0) / np.where(var > 0, var, 1.0)
    return {"K": K, "B": B, "M": M, "feedthrough": C, "offset": theta[-1], "excited": excited, "lag": lag,
            "delay": delay, "r2": r2, "resid_rms": np.sqrt((resid ** 2).mean(axis=0)), "samples": n_rows,
            "condition": cond, "kernel_samples": len(g)}
