"""``hil replay --csv`` and ``--plot``: a run's cycles as a table and as a picture.

CSV: one row per cycle, in recording order; every field of the cycle record flattened
(``q_0``, ``K_0_1``...) after ``cycle`` and ``t_s`` (seconds from the first cycle). Floats are
written with ``repr``, so they read back as the same float64. The header holds the plain names
(readers look columns up by them); with ``units=True`` (``--csv-units``) each name that has a
unit carries it, ``q_0 [rad]``, taken from the recorded schema's descriptions. Task-space fields
of a task space with rotation axes (3 or 6 axes) mix units per entry and are left without.

PNG: tracking (X against X0 per axis), force (−F/T, the F/T sample with its sign flipped: the
arm's push on the environment, against the law's K (X0 − X) + B (V0 − V); at rest in contact the
two are equal, the convention of ``hil demo``'s plot), torques (the law's and the limited one
sent), timing (compute time, wake-up lateness, overruns).
matplotlib's object API on the Agg canvas: no pyplot state, no display needed.
"""
from __future__ import annotations

import csv
import json
import re
from pathlib import Path

import numpy as np

from hil.errors import LogError
from logs.progress import Progress
from logs.reader import LogFile, require_cycles
from logs.schema import TOPIC_CYCLE

MAX_PLOT_POINTS = 20_000


def flatten(rec: dict) -> list[tuple[str, object]]:
    """[(column, value)] with lists flattened row-major: K [[a, b], [c, d]] → K_0_0 ... K_1_1."""
    out: list[tuple[str, object]] = []

    def walk(name: str, v) -> None:
        if isinstance(v, list):
            for i, item in enumerate(v):
                walk(f"{name}_{i}", item)
        elif isinstance(v, bool):
            out.append((name, int(v)))
        elif isinstance(v, float):
            out.append((name, repr(v)))
        elif v is None:
            out.append((name, ""))
        else:
            out.append((name, v))

    for key, value in rec.items():
        walk(key, value)
    return out


def _cycle_messages(paths, progress, label, with_schema: bool = False):
    paths = [paths] if isinstance(paths, (str, Path)) else list(paths)
    for p in paths:
        log = LogFile(p)
        bar = Progress(log.size, f"{label} {log.path.name}", progress)
        seen = False
        try:
            for ch, msg in log.messages(topics=[TOPIC_CYCLE], progress=bar.update):
                seen = True
                if with_schema:
                    yield msg.log_time, json.loads(msg.data), log.schemas.get(ch.schema_id)
                else:
                    yield msg.log_time, json.loads(msg.data)
        finally:
            bar.close()
        require_cycles(log, seen)


# Fields over the task axes: with rotation axes (3 or 6 of them) their entries mix units.
TASK_FIELDS = {"x", "v", "x0", "v0", "K", "B", "f_elastic", "f_viscous", "M", "wrench"}
_UNIT = re.compile(r"\[([^\]]+)\]")


def field_units(schema_data: bytes | None) -> dict[str, list[str]]:
    """field → the units named in its recorded description, in order (``[N] then torque [N m]``)."""
    try:
        props = json.loads(schema_data or b"{}").get("properties", {})
    except ValueError:
        return {}
    out = {}
    for name, spec in props.items():
        desc = spec.get("description") or spec.get("items", {}).get("description") or ""
        units = _UNIT.findall(desc)
        if units:
            out[name] = units
    return out


def column_units(rec: dict, units: dict[str, list[str]]) -> dict[str, str]:
    """column → unit for one record's flattened columns. A field naming k units over n entries
    gives entry i the unit i·k//n (f_int: N for the forces, N m for the torques)."""
    task_dim = len(rec.get("x") or ())
    out = {"t_s": "s"}
    for key, value in rec.items():
        if key not in units or (key in TASK_FIELDS and task_dim > 2):
            continue
        cols = [c for c, _ in flatten({key: value})]
        u = units[key]
        for i, c in enumerate(cols):
            out[c] = u[i * len(u) // len(cols)] if len(u) > 1 else u[0]
    return out


def to_csv(paths, out, progress: bool | None = None, units: bool = False) -> dict:
    out = Path(out)
    rows = 0
    t_first = None
    columns: list[str] | None = None
    col_units: dict[str, str] = {}
    try:
        f = out.open("w", newline="")
    except OSError as exc:
        raise LogError(f"{out}: cannot write the CSV ({exc.strerror})") from exc
    with f:
        w = csv.writer(f)
        for t, rec, schema in _cycle_messages(paths, progress, "csv", with_schema=True):
            if t_first is None:
                t_first = t
            cells = [("cycle", rec.get("cycle")), ("t_s", repr((t - t_first) / 1e9))]
            cells += [c for c in flatten(rec) if c[0] != "cycle"]
            if columns is None:
                columns = [c[0] for c in cells]
                col_units = column_units(rec, field_units(schema.data if schema else None))
                w.writerow([f"{c} [{col_units[c]}]" if units and c in col_units else c for c in columns])
            elif [c[0] for c in cells] != columns:
                by_name = dict(cells)
                cells = [(c, by_name.get(c, "")) for c in columns]
            w.writerow([c[1] for c in cells])
            rows += 1
    return {"csv": str(out), "rows": rows, "columns": len(columns or []), "units_in_header": units,
            "units": {c: col_units[c] for c in columns or [] if c in col_units}}


def _series(paths, progress):
    keys = ("x", "x0", "f_int", "f_elastic", "f_viscous", "tau_cmd", "tau_limited", "compute_us",
            "wake_late_us", "overrun")
    data: dict[str, list] = {k: [] for k in keys}
    t = []
    for tt, rec in _cycle_messages(paths, progress, "plot"):
        t.append(tt)
        for k in keys:
            data[k].append(rec.get(k, np.nan))
    if not t:
        raise LogError(f"{paths}: no cycle records to plot")
    t_s = (np.array(t, dtype=float) - t[0]) / 1e9
    arr = {k: np.array(v, dtype=float) for k, v in data.items()}
    return t_s, arr


def plot(paths, out, progress: bool | None = None, title: str | None = None) -> dict:
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    t, s = _series(paths, progress)
    n = len(t)
    stride = max(1, n // MAX_PLOT_POINTS)
    sl = slice(None, None, stride)
    m = s["x"].shape[1]
    from logs.identify import AXIS_NAMES, FT_COMPONENTS

    axis_names = AXIS_NAMES.get(m, tuple(str(i) for i in range(m)))
    ft = FT_COMPONENTS.get(m, tuple(range(min(m, 6))))  # the F/T component of each task axis
    fig = Figure(figsize=(10, 11))
    FigureCanvasAgg(fig)
    ax = fig.subplots(4, 1, sharex=True)
    for i in range(m):
        line, = ax[0].plot(t[sl], s["x"][sl, i], label=f"X {axis_names[i]}")
        ax[0].plot(t[sl], s["x0"][sl, i], "--", color=line.get_color(), label=f"X0 {axis_names[i]}")
    ax[0].set_ylabel("position [m]")
    ax[0].set_title("tracking: end-point X against virtual position X0")
    ax[0].legend(loc="best", fontsize="small", ncol=2)
    f_law = s["f_elastic"] + s["f_viscous"]
    for i in range(min(m, 3)):
        # The F/T sample is the force ON the end-point; its negative, the arm's push on the
        # environment, is what the law's spring and damper balance at rest (as in hil demo's plot).
        line, = ax[1].plot(t[sl], -s["f_int"][sl, ft[i]], label=f"-F/T {axis_names[i]} (sign flipped)")
        ax[1].plot(t[sl], f_law[sl, i], "--", color=line.get_color(),
                   label=f"K(X0-X)+B(V0-V) {axis_names[i]}")
    ax[1].set_ylabel("force [N]")
    ax[1].set_title("force: -F/T (the F/T sample, sign flipped: the arm's push on the environment) "
                    "against the impedance force; equal at rest", fontsize="medium")
    ax[1].legend(loc="best", fontsize="small", ncol=2)
    for j in range(s["tau_cmd"].shape[1]):
        line, = ax[2].plot(t[sl], s["tau_limited"][sl, j], label=f"joint {j + 1} sent")
        ax[2].plot(t[sl], s["tau_cmd"][sl, j], ":", color=line.get_color(), label=f"joint {j + 1} law")
    ax[2].set_ylabel("torque [N m]")
    ax[2].set_title("torques: law output and after the safety stage")
    ax[2].legend(loc="best", fontsize="small", ncol=2)
    ax[3].plot(t[sl], s["compute_us"][sl], lw=0.8, label="compute [us]")
    ax[3].plot(t[sl], s["wake_late_us"][sl], lw=0.8, label="wake-up late [us]")
    over = np.flatnonzero(s["overrun"] > 0)
    if len(over):
        ax[3].plot(t[over], s["compute_us"][over], "rx", label=f"overrun ({len(over)})")
    ax[3].set_ylabel("time [us]")
    ax[3].set_xlabel("time from the first cycle [s]")
    ax[3].set_title("timing")
    ax[3].legend(loc="best", fontsize="small")
    fig.suptitle(title or "hil run")
    fig.tight_layout()
    out = Path(out)
    try:
        fig.savefig(out, dpi=90, format="png")
    except OSError as exc:
        raise LogError(f"{out}: cannot write the plot ({exc.strerror})") from exc
    return {"plot": str(out), "cycles": n, "overruns": int(len(over))}
