"""Where a cycle's time goes: the record hand-off timed from outside, and a cProfile top 10."""
from __future__ import annotations

import os
import time
from pathlib import Path

import numpy as np

from hil.bench.configs import model_config


def profile_cycle(model: str, cycles: int, tmp: Path) -> dict:
    """Where a cycle's time goes (recorder on): first ``cycles`` paced cycles with the staged
    put (``Recorder.staged_put``: header, copy into the ring) timed from outside (the record
    phase = completing the record in the loop + that put), then cProfile of as many back-to-back
    cycles; top 10 by own time, per cycle."""
    import cProfile
    import pstats

    from hil.service import Service
    from logs.ring import HANDOFF_COMPILED

    cfg = model_config(model)
    cpus = os.sched_getaffinity(0)
    service = Service(cfg, tmp / "profile.mcap")
    handoff: list[int] = []
    try:
        loop = service.loop
        loop.startup()
        clock, put = time.perf_counter_ns, loop._put

        def timed(*args):
            t = clock()
            ok = put(*args)
            handoff.append(clock() - t)
            return ok

        loop._put = timed  # this loop only, for this measurement
        try:
            loop.run(cycles / cfg.loop.rate_hz)
        finally:
            loop._put = put
            os.sched_setaffinity(0, cpus)
        record_phase = np.frombuffer(loop.record_ns, dtype=np.int64) / 1e3
        k0 = loop.cycles
        prof = cProfile.Profile()
        t0 = time.perf_counter_ns()
        prof.enable()
        for k in range(k0, k0 + cycles):
            loop.cycle(k, time.monotonic_ns())
        prof.disable()
        per_cycle_us = (time.perf_counter_ns() - t0) / 1e3 / cycles
        loop.shutdown()
    finally:
        os.sched_setaffinity(0, cpus)
        service.close()
    for f in service.writer_counts.get("files", []):
        Path(f).unlink(missing_ok=True)
    stats = pstats.Stats(prof)
    root = str(Path(__file__).resolve().parents[2]) + "/"  # the repository: hil/bench/profile.py
    rows = []

    def name(file: str, line: int, fn: str) -> str:
        return f"{file.replace(root, '').split('site-packages/')[-1]}:{line}({fn})"

    for func, (_cc, nc, tt, ct, callers) in sorted(stats.stats.items(), key=lambda kv: -kv[1][2])[:10]:
        top = sorted(callers.items(), key=lambda kv: -kv[1][1])
        rows.append({"function": name(*func), "calls_per_cycle": nc / cycles,
                     "own_us_per_cycle": tt * 1e6 / cycles, "cumulative_us_per_cycle": ct * 1e6 / cycles,
                     "called_from": ", ".join(f"{name(*c)} x{v[1] / cycles:g}" for c, v in top[:3])})
    h = np.array(handoff) / 1e3
    return {"model": model, "cycles": cycles, "profiled_cycle_us": per_cycle_us, "top10": rows,
            "record_phase": {"p50_us": float(np.percentile(record_phase, 50)),
                             "p99_us": float(np.percentile(record_phase, 99)),
                             "staged_put_p50_us": float(np.percentile(h, 50)),
                             "staged_put_p99_us": float(np.percentile(h, 99)), "compiled": HANDOFF_COMPILED,
                             "filling_p50_us": float(np.percentile(record_phase, 50) - np.percentile(h, 50))}}
