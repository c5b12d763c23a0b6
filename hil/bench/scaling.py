"""Scaling: compute against DOF and frames per cycle, and the rate sweep."""
from __future__ import annotations

from pathlib import Path

from hil.bench.cases import run_loop_case
from hil.bench.report import NONE_MET, Report, progress
from hil.bench.targets import MISS_LIMIT

SWEEP_RATES_HZ = (500, 1000, 1500, 2000, 3000, 4000)


def scaling_row(c: dict) -> dict:
    io = c["phases"]["receive_decode"]["p50_us"] + c["phases"]["encode_send"]["p50_us"]
    return {"model": c["model"], "dof": c["dof"], "bus": c["bus"], "frames_per_cycle": c["frames_per_cycle"],
            "compute_p50_us": c["compute_p50_us"], "compute_p99_us": c["compute_p99_us"],
            "law_p50_us": c["phases"]["law"]["p50_us"], "io_p50_us": io,
            "io_p50_us_per_frame": io / c["frames_per_cycle"], "sim_p50_us": c["sim_p50_us"]}


def sweep(report: Report, index: int, model: str, seconds: float, tmp: Path) -> dict:
    """Rates upward until the loop saturates (more than half the slots missed); the highest rate
    that kept misses <= 0.1 %."""
    rows = []
    for rate in SWEEP_RATES_HZ:
        progress(f"sweep {model} {rate} Hz")
        c = run_loop_case(model, seconds, tmp, rate_hz=rate, record=True)
        ok = c["deadline_miss_fraction"] <= MISS_LIMIT
        rows.append({k: c[k] for k in ("rate_hz_target", "rate_hz", "deadline_miss_fraction", "deadline_misses",
                                        "skipped_periods", "wake_p99_us", "compute_p99_us", "cycle_p99_us")}
                    | {"pass": ok})
        if c["deadline_miss_fraction"] > 0.5:
            break
    passing = [r["rate_hz_target"] for r in rows if r["pass"]]
    out = {"model": model, "seconds": seconds, "rates": rows, "max_rate_hz": max(passing) if passing else None}
    if not passing:
        report.missing(f"scaling.rate_sweep[{index}].max_rate_hz",
                       f"no swept rate ({', '.join(str(r['rate_hz_target']) for r in rows)} Hz) kept deadline "
                       f"misses <= {MISS_LIMIT:.1%} over {seconds:g} s", NONE_MET)
    return out
