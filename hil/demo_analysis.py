"""The demo's record read back (hil.demo runs it): the contact force against the commanded
stiffness in each phase of the wall scenario, the series for the plot, and the plot."""
from __future__ import annotations

import math
from pathlib import Path

import numpy as np

from hil.config import Config
from logs.reader import iter_cycles

# The wall scenario's phases: (name, start, end) as shares of the run's duration (hil.demo's
# script changes K at the start of each).
PHASES = (("K = 300 N/m", 0.42, 0.55), ("K = 600 N/m", 0.85, 1.0))
# A phase counts as in contact when the arm was past the wall in at least this share of its window.
CONTACT_SHARE = 0.99


def has_ft(cfg: Config) -> bool:
    """Whether the arm measures F_int: a hil-arm arm always (its sensor is on its bus), one on
    [[joint]] drives when [ft] names a sensor."""
    return not cfg.joints or str(cfg.ft.device) != "none"


def wall_push_n(cfg: Config, x: float, v: float) -> float:
    """The arm's push on the sim's wall along +x [N] at end-point x [m] moving at v [m/s]: the
    wall's own law (sim_target.plant.Plant.contact_force), for an arm without an F/T sensor."""
    s = cfg.sim
    if s.wall_x_m is None or x <= s.wall_x_m:
        return 0.0
    return max(s.wall_stiffness_n_m * (x - s.wall_x_m) + s.wall_damping_n_s_m * v, 0.0)


def cycle_series(mcap_path: Path, cfg: Config | None = None):
    """(t [s of wall time: skipped periods leave gaps], X, X0, the arm's push on the environment
    along +x [N] (-F_int x from the F/T sensor, the wall pushing the end-point along -x; with
    ``cfg`` of an arm without one, the wall's law at the recorded X, V), K_xx [N/m], torques
    sent [N m]) for every recorded cycle. Streamed: only these columns are kept."""
    t_ns, x, x0, f, kxx, tau = [], [], [], [], [], []
    for r in iter_cycles(mcap_path):
        t_ns.append(r["t_mono_ns"])
        x.append(r["x"])
        x0.append(r["x0"])
        f.append(-r["f_int"][0] if cfg is None else wall_push_n(cfg, r["x"][0], r["v"][0]))
        kxx.append(r["K"][0][0])
        tau.append(r["tau_limited"])
    t_ns = np.array(t_ns, dtype=np.int64)
    t = (t_ns - t_ns[0]) / 1e9 if len(t_ns) else t_ns.astype(float)
    return t, np.array(x, dtype=float), np.array(x0, dtype=float), np.array(f, dtype=float), \
        np.array(kxx, dtype=float), np.array(tau, dtype=float)


def _finite(v: float) -> float | None:
    return v if math.isfinite(v) else None


# A phase's measured figures (None where its window holds no cycle, or no contact for the last two).
_MEASURED = ("k_cmd_n_m", "contact_force_n", "k_times_displacement_n", "predicted_force_n",
             "rendered_stiffness_n_m", "penetration_mm", "force_error_percent")


def analyse(mcap_path: Path, cfg: Config, duration_s: float) -> dict:
    """Read the log back: contact force against commanded stiffness in each phase."""
    series = cycle_series(mcap_path, None if has_ft(cfg) else cfg)
    t, x, x0, f, kxx, _tau = series
    wall, kw = cfg.sim.wall_x_m, cfg.sim.wall_stiffness_n_m
    phases = []
    for name, a, b in PHASES:
        sel = (t >= a * duration_s) & (t < b * duration_s)
        row = {"phase": name, "window_s": [a * duration_s, b * duration_s], "cycles": int(np.sum(sel)),
               "contact": False, "contact_share": 0.0, **dict.fromkeys(_MEASURED)}
        phases.append(row)
        if not row["cycles"]:
            continue  # no cycle recorded in the window: nothing measured
        share = float(np.mean(x[sel, 0] > wall))
        contact = share >= CONTACT_SHARE
        k_cmd = float(np.mean(kxx[sel]))
        f_meas = float(np.mean(f[sel]))
        spring = float(np.mean(kxx[sel] * (x0[sel, 0] - x[sel, 0])))
        d = float(np.mean(x0[sel, 0])) - wall
        disp = float(np.mean(x0[sel, 0] - x[sel, 0]))
        row.update({
            "contact": contact, "contact_share": share,
            "k_cmd_n_m": k_cmd, "contact_force_n": f_meas,
            "k_times_displacement_n": spring,
            "predicted_force_n": k_cmd * kw * d / (k_cmd + kw),  # springs K and K_wall in series
            # Only a phase spent in contact measures the rendered stiffness.
            "rendered_stiffness_n_m": _finite(f_meas / disp) if contact and disp > 0 else None,
            "penetration_mm": float(np.mean(x[sel, 0]) - wall) * 1e3,
            "force_error_percent": _finite(100.0 * (f_meas - spring) / spring) if contact and spring else None,
        })
    return {"phases": phases, "max_contact_force_n": float(f.max()) if len(f) else 0.0,
            "series": series}


def plot(series, cfg: Config, path: Path) -> None:
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    t, x, x0, f, kxx, tau = series
    fig, ax = plt.subplots(3, 1, figsize=(9, 8), sharex=True)
    ax[0].plot(t, x[:, 0], label="X (end-point x)")
    ax[0].plot(t, x0[:, 0], "--", label="X0 (virtual position x)")
    if cfg.sim.wall_x_m is not None:
        ax[0].axhline(cfg.sim.wall_x_m, color="k", lw=0.8, label="wall")
    ax[0].set_ylabel("x [m]")
    ax[0].legend(loc="lower right")
    ax[1].plot(t, f, label="-F/T x (sign flipped: the arm's push on the environment)")
    ax[1].plot(t, kxx * (x0[:, 0] - x[:, 0]), "--", label="K (X0 - X), x")
    ax[1].set_ylabel("force along +x [N]")
    ax[1].legend(loc="upper left")
    for j in range(tau.shape[1]):
        ax[2].plot(t, tau[:, j], label=f"joint {j + 1}")
    ax[2].set_ylabel("torque [N m]")
    ax[2].set_xlabel("time [s]")
    ax[2].legend(loc="upper left")
    fig.suptitle("hil demo: Hogan stiffness control against a wall")
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)
