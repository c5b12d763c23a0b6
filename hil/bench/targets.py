"""The issue's targets: each one's measured value, its limit, pass or fail, and the reference
measured in the same run that it is read against."""
from __future__ import annotations

from hil.bench.configs import model_config
from hil.bench.plan import TARGET_MODEL
from hil.bench.report import NOT_MEASURED

MISS_LIMIT = 0.001  # deadline misses <= 0.1 % of slots
TARGETS = {  # id: (text, limit; the setpoint latency's is raw Zenoh p99 + one period, measured)
    "rate_7dof": ("1 kHz with <= 0.1 % deadline misses for the 7-DOF model", MISS_LIMIT),
    "wake_p99": ("wake p99 <= 2 x cyclictest p99", 2.0),
    "compute_7dof": ("cycle compute p99 <= 200 us for the 7-DOF model", 200.0),
    "record_handoff": ("record hand-off p99 <= 10 us", 10.0),
    "setpoint_latency": ("setpoint latency p99 <= raw Zenoh p99 + one period", None),
    "drive_compute_7dof": ("7-DOF cycle compute p99 on MIT mode and ODrive <= 1.3 x on hil-arm", 1.3),
}


def _measured_rows(report: dict) -> list[tuple]:
    """(target id, measured value, unit, case) of each target whose sections ran."""
    rows = []
    if "loop" in report:
        t7 = next(c for c in report["loop"] if c["model"] == TARGET_MODEL and c["record"] and c["bus"] == "classic")
        rows.append(("rate_7dof", t7["deadline_miss_fraction"], "fraction of slots", f"{TARGET_MODEL}, recorder on"))
        if "wake_p99_ratio" in report:
            rows.append(("wake_p99", report["wake_p99_ratio"], "x cyclictest p99",
                         f"worst model ({report['wake_p99_ratio_model']})"))
        cr = report.get("compute_rounds")
        if cr:  # judged on the rounds (compute_rounds), the single long case shown beside them
            each = ", ".join(f"{x['compute_p99_us']:.1f}" for x in cr["rounds"])
            rows.append(("compute_7dof", cr["compute_p99_us"], "us",
                         f"{TARGET_MODEL}, without the sim's share, recorder on: median of {len(cr['rounds'])} "
                         f"rounds' p99 ({cr['seconds']:g} s each: {each}; one {report['plan']['seconds']:g} s run: "
                         f"{t7['compute_p99_us']:.1f})"))
        else:
            rows.append(("compute_7dof", t7["compute_p99_us"], "us", f"{TARGET_MODEL}, without the sim's share"))
        rows.append(("record_handoff", report["record_handoff_p99_us"], "us",
                     f"worst model ({report['record_handoff_model']}); "
                     f"{'compiled' if report.get('record_handoff_compiled') else 'Python (logs._handoff not built)'}"))
    raw = report.get("zenoh_raw_p99_us")
    spr = report.get("setpoint_rounds")
    if "setpoint_latency" in report:
        if spr:  # judged on the rounds (setpoint_rounds), the pooled figure shown beside them
            each = ", ".join(f"{x['p99_us']:.1f} / {x['limit_us']:.1f}" for x in spr["rounds"])
            rows.append(("setpoint_latency", spr["p99_us"], "us",
                         f"2-link: median of {len(spr['rounds'])} rounds' p99 against the median of their limits "
                         f"(raw Zenoh p99 + one period, measured around each round; p99 / limit: {each}; "
                         f"pooled: {report['setpoint_latency_p99_us']:.1f} / "
                         f"{raw + report['setpoint_latency']['period_us']:.1f})"))
        else:
            rows.append(("setpoint_latency", report["setpoint_latency_p99_us"], "us",
                         "2-link; limit = raw Zenoh p99 + one period"))
    dr = report.get("drives")
    if "drives" in report:
        if dr:
            per = dr["protocols"]
            worst = max((p for p in per if p != "hil-arm"), key=lambda p: per[p]["ratio_to_hil_arm"] or 0.0)
            rows.append(("drive_compute_7dof", dr["worst_ratio"], "x hil-arm",
                         f"worst protocol ({worst}): median of {dr['rounds']} rounds' p99 "
                         + ", ".join(f"{p} {per[p]['compute_p99_us']:.1f} us" for p in per)))
        else:
            rows.append(("drive_compute_7dof", None, "x hil-arm", "the drives section failed"))
    return rows


def targets(report: dict) -> list[dict]:
    """Each target of the issue whose sections ran (``--only``), with its measured value,
    pass/fail, and the reference measured in the same run that it is read against (``reference``,
    a sentence)."""
    rows = _measured_rows(report)
    raw = report.get("zenoh_raw_p99_us")
    spr = report.get("setpoint_rounds")
    dr = report.get("drives")
    period_us = (report.get("setpoint_latency") or {}).get("period_us", 1e6 / model_config("2-link").loop.rate_hz)
    out = []
    floor, ct = report.get("deadline_miss_floor"), report.get("cyclictest_p99_us")
    references = {
        "rate_7dof": "not measured (needs the wake section)" if floor is None else
        f"machine floor {floor:.4f}: a loop with this cycle and no jitter of its own, on this CPU's stalls "
        "measured in this run",
        "wake_p99": "not measured" if ct is None else f"cyclictest p99 {ct:.1f} us",
        "compute_7dof": "not measured" if "paced_work" not in report else
        "fixed work of the loop's kind (the stiffness law {law_calls} times, p50 {p50_us:.1f} us) paced at the "
        "loop's rate, CPU and policy: p99 {p99_us:.1f} us".format(**report["paced_work"]) + (
            "" if not report.get("compute_rounds") else
            "; in each round, after the loop: median p99 {reference_p99_us:.1f} us".format(**report["compute_rounds"])),
        "drive_compute_7dof": "not measured" if not dr else
        "the 7-DOF loop on hil-arm in the same rounds: median p99 {:.1f} us".format(
            dr["protocols"]["hil-arm"]["compute_p99_us"]),
        "setpoint_latency": "not measured" if raw is None else (
            f"raw Zenoh p99 {spr['raw_p99_us']:.1f} us (median of the rounds'; pooled {raw:.1f} us)" if spr else
            f"raw Zenoh p99 {raw:.1f} us") + (
            "" if "setpoint_latency_floor" not in report else
            f"; machine floor p99 {report['setpoint_latency_floor']['p99_us']:.1f} us: a loop with the 2-link "
            "cycle and no jitter of its own, on this CPU's stalls and raw Zenoh's delivery"),
    }
    for i, (tid, measured, unit, case) in enumerate(rows):
        limit = TARGETS[tid][1] if tid != "setpoint_latency" else (
            spr["limit_us"] if spr else None if raw is None else raw + period_us)
        row = {"id": tid, "target": TARGETS[tid][0], "case": case, "measured": measured, "limit": limit,
               "unit": unit, "reference": references.get(tid, "none: an absolute limit")}
        if measured is None or limit is None:
            row.update({"pass": None, "status": "not measured"})
            report["errors"].append({"figure": f"targets[{i}]", "kind": NOT_MEASURED,
                                     "reason": "a figure it needs is null (see errors)"})
        else:
            ok = measured <= limit
            row.update({"pass": ok, "status": "pass" if ok else "FAIL"})
        out.append(row)
    return out
