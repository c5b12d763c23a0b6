"""The whole bench: every section of the plan, in the order of SECTIONS, into one report.

Each section is a function that adds its figures to the report; the later ones read what the
earlier ones measured (the loop's cases, the wake section's stalls and cyclictest)."""
from __future__ import annotations

import os
import tempfile
import time
from dataclasses import asdict, dataclass
from pathlib import Path

from hil.bench.cases import main_cases, run_loop_case
from hil.bench.configs import loop_cpu, model_config
from hil.bench.floor import cpu_stalls, ideal_loop_misses, setpoint_floor
from hil.bench.machine import machine
from hil.bench.plan import MODELS, TARGET_MODEL, Plan
from hil.bench.references import compute_rounds, cyclictest, paced_work, python_probe
from hil.bench.report import SCHEMA, Report, progress, unexplained
from hil.bench.targets import targets
from hil.errors import HilError


@dataclass(frozen=True)


class LoopRt:
    """The loop's real-time settings (the 7-DOF config's): its CPU, policy, period and wait; the
    references run with the same."""

    cpu: int | None
    fifo_priority: int
    dma_latency_us: int
    period_ns: int
    spin_ns: int

    @classmethod
    def of(cls, cfg) -> LoopRt:
        lc = cfg.loop
        return cls(loop_cpu(cfg), lc.sched_fifo_priority, lc.cpu_dma_latency_us, lc.period_ns, int(lc.spin_us * 1e3))


def _section(report: Report, paths: list[str], fn, *args):
    """Run one measurement; on failure its figures are null, with the reason."""
    try:
        return fn(*args)
    except Exception as exc:  # noqa: BLE001 - reported in the JSON, exit status 1
        reason = f"{type(exc).__name__}: {exc}"
        for p in paths:
            report.missing(p, reason)
        progress(f"{paths[0]}: {reason}")
        return None


def run_bench(plan: Plan, command: str = "hil bench") -> Report:
    """Every measurement, in order; ``command``: how it was started, for the report."""
    from drivers.codec import FRAMES_COMPILED
    from logs.ring import HANDOFF_COMPILED

    report = Report()
    report.update(schema=SCHEMA, command=command, generated_unix_s=time.time(),
                  generated=time.strftime("%Y-%m-%d %H:%M:%S %Z"), plan=asdict(plan), machine=machine(),
                  compiled={"record_handoff": HANDOFF_COMPILED, "frame_codecs": FRAMES_COMPILED})
    loop_rt = LoopRt.of(model_config(TARGET_MODEL))
    with tempfile.TemporaryDirectory(prefix="hil-bench-") as d:
        tmp = Path(d)
        progress(f"{plan.mode}: {plan.seconds:g} s per case; warm-up")
        run_loop_case("2-link", min(0.5, plan.seconds), tmp)

        want = set(plan.sections)
        ct, stall_gaps = _wake(report, plan, loop_rt, tmp) if "wake" in want else (None, None)
        cases = _loop(report, plan, loop_rt, tmp, ct, stall_gaps, "wake" in want) if "loop" in want else []
        if "recording" in want:
            _recording(report, plan, cases, tmp)
        if "setpoint" in want:
            _setpoint(report, plan, loop_rt, tmp, cases, stall_gaps)
        if "scaling" in want:
            _scaling(report, plan, cases, tmp)
        if "law" in want:
            from hil.bench.law import bench_laws

            progress("law against bare Pinocchio")
            report["law_vs_pinocchio"] = bench_laws(plan.law_repeats)
        if "profile" in want:
            from hil.bench.profile import profile_cycle

            progress("cProfile of the 7-DOF cycle")
            report["profile"] = {
                "phase_split": {c["model"]: c["phases"] for c in main_cases(report)},
                "cprofile": profile_cycle(TARGET_MODEL, plan.profile_cycles, tmp),
            }
        if "flood" in want:
            _flood(report, plan)
        if "vcan" in want:
            from hil.bench.vcan import vcan_section

            report["vcan"] = _section(report, ["vcan"], vcan_section, plan.seconds,
                                      max(200, int(100 * plan.seconds)), progress)
        if "live" in want:
            from hil.bench.live import live_section

            progress(f"live: the {TARGET_MODEL} loop, the live view off and on with a client ({plan.seconds:g} s each)")
            report["live"] = _section(report, ["live"], live_section, plan.seconds, tmp)
        if "drives" in want:
            from hil.bench.drives import drives_section

            report["drives"] = _section(report, ["drives"], drives_section, plan.compute_rounds,
                                        plan.compute_round_seconds, tmp, progress)
    report["machine"]["load_average_end"] = list(os.getloadavg())
    report["targets"] = targets(report)
    bad = unexplained(report)
    if bad:
        raise HilError("bench: figures without a value or a reason: " + "; ".join(bad))
    return report


def _wake(report: Report, plan: Plan, loop_rt: LoopRt, tmp: Path) -> tuple:
    """cyclictest, the stall probe and the Python probes: (cyclictest's figures or None, the stalls)."""
    progress("references: cyclictest, Python sleep and sleep+spin probes")
    ct = _section(report, ["cyclictest", "cyclictest_p99_us"], cyclictest, plan.seconds,
                  loop_rt.period_ns // 1000, loop_rt.cpu, loop_rt.fifo_priority, loop_rt.dma_latency_us, tmp)
    report["cyclictest"] = ct
    report["cyclictest_p99_us"] = ct["p99_us"] if ct else None
    progress("reference: the loop's CPU taken away (stall probe)")
    stalls, stall_gaps = cpu_stalls(plan.seconds, loop_rt.cpu, loop_rt.fifo_priority, loop_rt.dma_latency_us)
    report["cpu_stalls"] = stalls
    report["python_probes"] = {
        "sleep": python_probe(plan.seconds, loop_rt.period_ns, 0, loop_rt.cpu, loop_rt.dma_latency_us,
                              loop_rt.fifo_priority),
        "sleep_spin": python_probe(plan.seconds, loop_rt.period_ns, loop_rt.spin_ns, loop_rt.cpu,
                                   loop_rt.dma_latency_us, loop_rt.fifo_priority),
    }
    return ct, stall_gaps


def _loop(report: Report, plan: Plan, loop_rt: LoopRt, tmp: Path, ct, stall_gaps, wake: bool) -> list[dict]:
    """The loop's cases, their floors and wake ratios (with the wake section), the compute
    target's reference and rounds, and the worst record hand-off."""
    from logs.ring import HANDOFF_COMPILED

    cases = []
    for model in MODELS:
        for record in (True, False):
            progress(f"loop {model} 1 kHz, recorder {'on' if record else 'off'}")
            cases.append(run_loop_case(model, plan.seconds, tmp, record=record))
    for model in plan.fd_models:
        progress(f"loop {model} 1 kHz, CAN FD, recorder on")
        cases.append(run_loop_case(model, plan.seconds, tmp, fd=True, record=True))
    report["loop"] = cases
    production = main_cases(report)  # 1 kHz, classic frames, recorder on
    t7 = next(c for c in production if c["model"] == TARGET_MODEL)
    if stall_gaps is not None:
        st = report["cpu_stalls"]
        for c in production:  # the floor under each model's misses, with its own cycle
            missed, slots = ideal_loop_misses(stall_gaps, st["t0_ns"], st["t_end_ns"], loop_rt.period_ns,
                                              int(c["cycle_p50_us"] * 1e3))
            c["deadline_miss_floor"] = missed / slots
        report["deadline_miss_floor"] = t7["deadline_miss_floor"]
    if wake:
        for i, c in enumerate(cases):
            if ct:
                c["wake_p99_ratio"] = c["wake_p99_us"] / ct["p99_us"]
            else:
                c["wake_p99_ratio"] = None
                report.missing(f"loop[{i}].wake_p99_ratio", "cyclictest_p99_us is null")
        worst_wake = max(production, key=lambda c: c["wake_p99_us"])
        report["wake_p99_ratio"] = worst_wake["wake_p99_ratio"]
        report["wake_p99_ratio_model"] = worst_wake["model"]
        if not ct:
            report.missing("wake_p99_ratio", "cyclictest_p99_us is null")
    progress("reference: fixed work of the loop's kind, paced like the loop")
    report["paced_work"] = paced_work(plan.seconds, loop_rt.period_ns, loop_rt.spin_ns, loop_rt.cpu,
                                      loop_rt.fifo_priority, loop_rt.dma_latency_us, t7["compute_p50_us"])
    progress(f"compute target: {plan.compute_rounds} rounds of the {TARGET_MODEL} loop and its reference")
    report["compute_rounds"] = compute_rounds(plan.compute_rounds, plan.compute_round_seconds, tmp,
                                              loop_rt.period_ns, loop_rt.spin_ns, loop_rt.cpu, loop_rt.fifo_priority,
                                              loop_rt.dma_latency_us)
    worst_rec = max(production, key=lambda c: c["record_handoff_p99_us"])
    report["record_handoff_p50_us"] = worst_rec["record_handoff_p50_us"]
    report["record_handoff_p99_us"] = worst_rec["record_handoff_p99_us"]
    report["record_handoff_model"] = worst_rec["model"]
    report["record_handoff_compiled"] = HANDOFF_COMPILED  # logs/_handoff.c built, or its Python twin
    return cases


def _recording(report: Report, plan: Plan, cases: list[dict], tmp: Path) -> None:
    from hil.bench.recording import bench_handoff, bench_writer, recording_row

    progress("recording: writer against the raw mcap writer")
    report["recording"] = {
        "per_model": [recording_row(cases, m) for m in MODELS],
        "writer": bench_writer(plan.writer_cycles, tmp),
        "handoff_synthetic": bench_handoff(plan.handoff_seconds, tmp),
    }


def _setpoint(report: Report, plan: Plan, loop_rt: LoopRt, tmp: Path, cases: list[dict], stall_gaps) -> None:
    from hil.bench.setpoint_latency import setpoint_rounds

    progress(f"setpoint latency ({plan.latency_samples} samples) in {plan.setpoint_rounds} rounds, each "
             "between two parts of raw Zenoh")
    got = _section(report, ["setpoint_latency", "setpoint_latency_p50_us", "setpoint_latency_p99_us",
                            "setpoint_rounds", "zenoh_raw", "zenoh_raw_p50_us", "zenoh_raw_p99_us"],
                   setpoint_rounds, plan.setpoint_rounds, plan.latency_samples, tmp, loop_rt.cpu,
                   loop_rt.dma_latency_us)
    sl, zr, rounds, raw_us = got if got is not None else (None, None, None, None)
    c2 = next((c for c in cases if c["model"] == "2-link" and c["record"] and c["bus"] == "classic"), None)
    if zr is not None and stall_gaps is not None and c2 is not None:
        report["setpoint_latency_floor"] = setpoint_floor(c2, report["cpu_stalls"], stall_gaps, raw_us,
                                                          loop_rt.period_ns)
    report["setpoint_latency"] = sl
    report["setpoint_latency_p50_us"] = sl["p50_us"] if sl else None
    report["setpoint_latency_p99_us"] = sl["p99_us"] if sl else None
    report["setpoint_rounds"] = rounds
    report["zenoh_raw"] = zr
    report["zenoh_raw_p50_us"] = zr["p50_us"] if zr else None
    report["zenoh_raw_p99_us"] = zr["p99_us"] if zr else None


def _scaling(report: Report, plan: Plan, cases: list[dict], tmp: Path) -> None:
    from hil.bench.scaling import scaling_row, sweep

    progress("scaling: rate sweep")
    report["scaling"] = {"by_dof_and_frames": [scaling_row(c) for c in cases if c["record"]],
                         "rate_sweep": [sweep(report, i, m, plan.sweep_seconds, tmp)
                                        for i, m in enumerate(plan.sweep_models)]}


def _flood(report: Report, plan: Plan) -> None:
    from hil.bench.flood import flood_case, skipped_over_quiet

    progress(f"flood: the operator side, quiet and under hil.flood ({plan.seconds:g} s each)")
    quiet = _section(report, ["flood.quiet"], flood_case, plan.seconds, False)
    setpoints = _section(report, ["flood.setpoints_only"], flood_case, plan.seconds, True, False)
    flooded = _section(report, ["flood.flooded"], flood_case, plan.seconds, True)
    report["flood"] = {"quiet": quiet, "setpoints_only": setpoints, "flooded": flooded,
                       "skipped_over_quiet": skipped_over_quiet(quiet, setpoints, flooded)}

