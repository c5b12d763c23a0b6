"""The machine floor: when the loop's CPU is taken away (``cpu_stalls``), and what those stalls
alone do to a loop on ``ControlLoop.run``'s schedule with the loop's cycle and no jitter of its
own (``ideal_loop``): the floor under its deadline misses and under the setpoint latency."""
from __future__ import annotations

import os
import time

import numpy as np

from hil.bench.machine import steal_ms, steal_ns
from hil.bench.report import p50_p99_max
from hil.schedule import next_slot

STALL_GAP_US = 20.0  # cpu_stalls records every gap in its clock reads longer than this
STALL_SPIN_MS, STALL_REST_MS = 9.0, 1.0  # cpu_stalls watches 90 % of the time (RT throttling: 95 %)


def cpu_stalls(seconds: float, cpu: int | None, fifo_priority: int, dma_latency_us: int) -> tuple[dict, np.ndarray]:
    """When the loop's CPU is taken away: a Python thread at the loop's CPU and scheduling policy
    reads the clock in a spin and records every gap longer than STALL_GAP_US (the host running
    another guest's work, an interrupt, a higher-priority thread). It rests STALL_REST_MS in every
    STALL_SPIN_MS + STALL_REST_MS, because the kernel throttles a SCHED_FIFO thread that keeps its
    CPU more than 95 % of a second (a 50 ms gap that is the probe's, not the machine's); the gaps it
    sees in the rest of the time are a lower bound. Returns the figures and the gaps, an (n, 2)
    array of [start, length] ns on the monotonic clock, for :func:`ideal_loop_misses`."""
    import array

    from hil import rt

    cpus = os.sched_getaffinity(0)
    gap_ns, spin_ns, rest_s = int(STALL_GAP_US * 1e3), int(STALL_SPIN_MS * 1e6), STALL_REST_MS / 1e3
    found = array.array("q")
    clock, sleep, append = time.monotonic_ns, time.sleep, found.append
    watched = 0
    s0 = steal_ns(cpu)
    rt.apply(cpu, fifo_priority, False, None, dma_latency_us)
    try:
        t0 = clock()
        t_end = t0 + int(seconds * 1e9)
        last = t0
        while last < t_end:
            seg_start = last
            seg_end = last + spin_ns
            while True:
                t = clock()
                if t - last > gap_ns:
                    append(last)
                    append(t - last)
                last = t
                if t >= seg_end:
                    break
            watched += last - seg_start
            sleep(rest_s)
            last = clock()
    finally:
        rt.restore()
        os.sched_setaffinity(0, cpus)
    s1 = steal_ns(cpu)
    gaps = np.frombuffer(found, dtype=np.int64).reshape(-1, 2).copy()
    lengths_us = gaps[:, 1] / 1e3
    span_ns = last - t0
    return ({"seconds": span_ns / 1e9, "watched_fraction": watched / span_ns, "gap_us": STALL_GAP_US,
             "gaps": int(gaps.shape[0]), "gaps_over_200_us": int(np.count_nonzero(lengths_us > 200)),
             "gaps_over_1000_us": int(np.count_nonzero(lengths_us > 1000)),
             "max_us": float(lengths_us.max()) if gaps.size else 0.0,
             "away_ms": float(gaps[:, 1].sum() / 1e6), "steal_ms": steal_ms(s0, s1),
             "t0_ns": t0, "t_end_ns": last,
             "policy": f"SCHED_FIFO {fifo_priority}" if fifo_priority > 0 else "SCHED_OTHER", "cpu": cpu},
            gaps)


def ideal_loop(gaps: np.ndarray, t0: int, t_end: int, period_ns: int, work_ns: int, poll_ns: int = 0) -> dict:
    """The cycles of a loop on ``ControlLoop.run``'s schedule (absolute deadlines, the same skip
    rule) that needs ``work_ns`` of CPU a cycle and has no jitter of its own, on a CPU that is
    away for ``gaps`` ([start, length] ns, sorted, from :func:`cpu_stalls`) between ``t0`` and
    ``t_end``: what the machine alone does to a loop with this cycle. Per cycle [ns]: ``slot``
    (its deadline's period start), ``poll`` (``poll_ns`` of its work done: where the loop polls
    its setpoints) and ``done`` (its torques out); ``skipped``: the slots skipped after late
    cycles."""
    starts = gaps[:, 0].tolist()
    ends = (gaps[:, 0] + gaps[:, 1]).tolist()
    n, gi = len(starts), 0

    def finish(t: int, work: int) -> int:  # the time ``work`` ns of CPU started at ``t`` are done
        nonlocal gi
        while True:
            while gi < n and ends[gi] <= t:
                gi += 1
            if gi == n:
                return t + work
            if starts[gi] <= t:  # the CPU is away: the loop runs again when it is back
                t = ends[gi]
                continue
            if t + work <= starts[gi]:
                return t + work
            work -= starts[gi] - t
            t = ends[gi]

    slot, poll, done = [], [], []
    t_next, skipped = t0, 0
    while t_next < t_end:
        t_poll = finish(t_next, poll_ns)
        t_done = finish(t_poll, work_ns - poll_ns)
        slot.append(t_next)
        poll.append(t_poll)
        done.append(t_done)
        t_next, passed = next_slot(t_next, t_done, period_ns, t_end)  # the loop's own rule
        skipped += passed
    return {"slot": np.array(slot, dtype=np.int64), "poll": np.array(poll, dtype=np.int64),
            "done": np.array(done, dtype=np.int64), "skipped": skipped, "period_ns": period_ns}


def ideal_loop_misses(gaps: np.ndarray, t0: int, t_end: int, period_ns: int, work_ns: int) -> tuple[int, int]:
    """(missed slots, slots) of :func:`ideal_loop`: overruns plus skipped slots, as the loop
    counts them: the floor under the loop's own deadline-miss fraction."""
    c = ideal_loop(gaps, t0, t_end, period_ns, work_ns)
    overruns = int(np.count_nonzero(c["done"] > c["slot"] + period_ns))
    return overruns + c["skipped"], c["slot"].size + c["skipped"]


def ideal_setpoint_latency(cycles: dict, delivery_us: np.ndarray, samples: int = 20000, seed: int = 2) -> np.ndarray:
    """Setpoint latency [us] of :func:`ideal_loop`'s cycles: publishes at uniform random times,
    each delivered after a delay drawn from ``delivery_us`` (raw Zenoh publish → subscriber,
    measured), taken by the first cycle that polls after it arrives, out with that cycle's
    torques: the floor under the setpoint latency on this machine's stalls and Zenoh."""
    poll, done = cycles["poll"], cycles["done"]
    rng = np.random.default_rng(seed)
    t_pub = rng.uniform(poll[0], poll[-1] - 20 * cycles["period_ns"], samples)
    arrive = t_pub + rng.choice(np.asarray(delivery_us, dtype=float), samples) * 1e3
    k = np.searchsorted(poll, arrive)  # poll[k-1] < arrival <= poll[k]: cycle k takes it
    ok = k < poll.size
    return (done[k[ok]] - t_pub[ok]) / 1e3


def setpoint_floor(case: dict, stalls: dict, gaps: np.ndarray, raw_us: np.ndarray, period_ns: int) -> dict:
    """The setpoint latency's floor: :func:`ideal_setpoint_latency` of a loop with ``case``'s
    cycle p50 (the setpoint probe's model, 2-link) polling where that case's setpoints phase
    starts, on the stalls ``cpu_stalls`` measured, with raw Zenoh's measured delivery."""
    ph = case["phases"]
    poll_us = sum(ph[n]["p50_us"] for n in ("commands_sync", "sim", "receive_decode"))
    cycles = ideal_loop(gaps, stalls["t0_ns"], stalls["t_end_ns"], period_ns, int(case["cycle_p50_us"] * 1e3),
                        int(poll_us * 1e3))
    lat = ideal_setpoint_latency(cycles, raw_us)
    return {**p50_p99_max(lat), "samples": int(lat.size), "model": case["model"], "poll_us": poll_us,
            "cycle_us": case["cycle_p50_us"],
            "method": "publishes at uniform random times over the stall probe's span, each delivered after a raw "
                      "Zenoh latency drawn from the measured ones, taken by the first cycle of a jitter-free loop "
                      "(the 2-link case's cycle p50, polling where its setpoints phase starts) that polls after "
                      "it arrives, on the loop CPU's stalls; latency = that cycle's end - publish time"}
