"""The loop's cases: the service of a config run for some seconds, and its figures from the
loop's own per-cycle arrays (deadline misses, wake-up lateness, compute without the sim, the
phases, the record hand-off, the host's steal time)."""
from __future__ import annotations

import os
from pathlib import Path

import numpy as np

from hil.bench.configs import loop_cpu, model_config
from hil.bench.machine import steal_ms, steal_ns
from hil.bench.report import STALL_US
from hil.errors import HilError


def _frames_per_cycle(loop) -> int:
    from drivers.cycle_frames import TxCounters
    from drivers.protocol import TorqueMode

    lanes = getattr(loop, "lanes", None)
    if lanes is not None:  # drive protocols (hil.drive_loop): their cyclic frames, by the bus-load model
        return round(sum(s.per_cycle for lane in lanes for s in lane.protocol.cycle_slots(loop.cfg.loop.rate_hz)
                         if s.cyclic))
    tx = 1 + len(loop.codec.command_frames(np.zeros(loop.protocol.n_joints), TorqueMode.TORQUE, TxCounters()))
    return tx + len(loop.codec.expected_reply_ids())


def _overrun_causes(late, comp, ph, phases, period_us: float) -> dict:
    """Each overrun (wake lateness + compute > period) put on its largest part: a late wake-up,
    or the phase of the cycle that took longest."""
    over = np.flatnonzero(late + comp > period_us)
    causes = {"late_wake": 0, **{p: 0 for p in phases}}
    for i in over:
        j = int(np.argmax(ph[i]))
        causes["late_wake" if late[i] >= ph[i, j] else phases[j]] += 1
    return causes


def loop_figures(model: str, cfg, loop, summary, record: bool, writer_counts: dict | None) -> dict:
    """One run's figures from the loop's own per-cycle arrays."""
    n = loop.cycles
    if n < 10:
        raise HilError(f"{model}: only {n} cycles ran")
    late = np.frombuffer(loop.late_us, dtype=float)
    comp = np.frombuffer(loop.compute_us, dtype=float)
    ph = np.frombuffer(loop.phase_ns, dtype=np.int64).reshape(-1, len(loop.PHASES)) / 1e3
    sim = ph[:, loop.PHASES.index("sim")]
    ctrl = comp - sim
    slots = summary.cycles + summary.skipped_periods
    fig = {
        "model": model, "dof": loop.n_joints, "task_dim": loop.model.task_dim,
        "bus": "CAN FD" if cfg.bus.fd else "classic", "record": record,
        "buses": len(getattr(loop, "channels", (cfg.bus.channel,))),
        "rate_hz_target": cfg.loop.rate_hz, "rate_hz": summary.rate_hz, "duration_s": summary.duration_s,
        "cycles": summary.cycles, "deadline_misses": summary.deadline_misses,
        "skipped_periods": summary.skipped_periods, "missing_frames": summary.missing_frames,
        "deadline_miss_fraction": (summary.deadline_misses + summary.skipped_periods) / slots,
        "overrun_fraction": summary.deadline_misses / summary.cycles,
        "overrun_max_us": summary.overrun_max_us,
        "wake_p50_us": float(np.percentile(late, 50)), "wake_p99_us": float(np.percentile(late, 99)),
        "wake_max_us": float(late.max()), "wake_stalls": int(np.count_nonzero(late > STALL_US)),
        "compute_p50_us": float(np.percentile(ctrl, 50)), "compute_p99_us": float(np.percentile(ctrl, 99)),
        "sim_p50_us": float(np.percentile(sim, 50)), "sim_p99_us": float(np.percentile(sim, 99)),
        "cycle_p50_us": float(np.percentile(comp, 50)), "cycle_p99_us": float(np.percentile(comp, 99)),
        "phases": {name: {"p50_us": float(np.percentile(ph[:, i], 50)), "p99_us": float(np.percentile(ph[:, i], 99))}
                   for i, name in enumerate(loop.PHASES)},
        "overrun_causes": _overrun_causes(late, comp, ph, loop.PHASES, 1e6 / cfg.loop.rate_hz),
        "frames_per_cycle": _frames_per_cycle(loop),
        "rt": loop.rt_report.as_dict() if loop.rt_report is not None else {"applied": [], "refused": []},
    }
    cost = ctrl
    if record:
        rec = np.frombuffer(loop.record_ns, dtype=np.int64) / 1e3
        if len(rec) != n:
            raise HilError(f"{model}: {len(rec)} record hand-offs for {n} cycles")
        fig["phases"]["record"] = {"p50_us": float(np.percentile(rec, 50)), "p99_us": float(np.percentile(rec, 99))}
        fig["record_handoff_p50_us"] = fig["phases"]["record"]["p50_us"]
        fig["record_handoff_p99_us"] = fig["phases"]["record"]["p99_us"]
        fig["dropped_records"] = summary.dropped_records
        fig["frames_per_cycle_logged"] = writer_counts["frames"] / writer_counts["cycles"]
        cost = ctrl + rec
    fig["cost_p50_us"] = float(np.percentile(cost, 50))
    fig["cost_p99_us"] = float(np.percentile(cost, 99))
    return fig


def run_loop_case(model: str, seconds: float, tmp: Path, rate_hz: float = 1000.0, fd: bool = False,
                  record: bool = True) -> dict:
    return run_case(model, model_config(model, rate_hz, fd), seconds, tmp, record)


def run_case(model: str, cfg, seconds: float, tmp: Path, record: bool = True, around_run=None) -> dict:
    """The loop of ``cfg`` for ``seconds`` after its start-up: its figures (loop_figures).
    ``around_run("start")`` and ``around_run("end")`` are called right around the run."""
    from hil.service import Service

    path = tmp / f"{model}-{cfg.loop.rate_hz:g}-{'fd' if cfg.bus.fd else 'classic'}.mcap" if record else None
    cpus = os.sched_getaffinity(0)
    cpu = loop_cpu(cfg)
    service = Service(cfg, path)
    try:
        service.loop.startup()
        s0 = steal_ns(cpu)
        if around_run is not None:
            around_run("start")
        summary = service.loop.run(seconds)
        if around_run is not None:
            around_run("end")
        s1 = steal_ns(cpu)
        service.loop.shutdown()
    finally:
        os.sched_setaffinity(0, cpus)  # the loop pinned this thread; rt.restore() leaves that
        service.close()
    if path is not None:
        for f in service.writer_counts.get("files", [path]):
            Path(f).unlink(missing_ok=True)
    fig = loop_figures(model, cfg, service.loop, summary, record, service.writer_counts)
    fig["steal_ms"] = steal_ms(s0, s1)  # the host's share of the loop's CPU during the run
    return fig


def main_cases(r: dict) -> list[dict]:
    """The production cases: 1 kHz, classic frames, recorder on (one per model)."""
    return [c for c in r["loop"] if c["record"] and c["bus"] == "classic" and c["rate_hz_target"] == 1000.0]
