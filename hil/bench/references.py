"""The references the loop's timing is read against, each run like the loop (its period, wait,
CPU and scheduling policy): ``cyclictest``, the bare Python probes, and fixed work of the loop's
kind (the compute target's reference, also in rounds beside the loop)."""
from __future__ import annotations

import json
import os
import shutil
import subprocess
import time
from pathlib import Path

import numpy as np

from hil.bench.cases import run_loop_case
from hil.bench.plan import TARGET_MODEL
from hil.bench.report import STALL_US, medians, p50_p99_max
from hil.errors import BenchUnavailable

HIST_MAX_US = 100_000  # cyclictest histogram range [us]; beyond is an overflow


def cyclictest(seconds: float, period_us: int, cpu: int | None, fifo_priority: int,
               dma_latency_us: int, tmp: Path) -> dict:
    """cyclictest for as many periods as the loop runs, one thread, the loop's policy and CPU."""
    exe = shutil.which("cyclictest")
    if exe is None:
        raise BenchUnavailable("cyclictest not found on PATH: install Debian's rt-tests (apt-get install rt-tests)")
    loops = max(1, int(round(seconds * 1e6 / period_us)))
    out = tmp / "cyclictest.json"
    cmd = [exe, "-t1", f"-i{period_us}", f"-l{loops}", "-q", "-h", str(HIST_MAX_US), f"--json={out}"]
    cmd += ["-p", str(fifo_priority), "--policy=fifo"] if fifo_priority > 0 else ["-p0", "--policy=other"]
    cmd += ["--default-system"] if dma_latency_us < 0 else [f"--latency={dma_latency_us}"]
    if cpu is not None:
        cmd += ["-a", str(cpu)]
    try:
        p = subprocess.run(cmd, capture_output=True, text=True, timeout=2 * seconds + 15)
    except subprocess.TimeoutExpired as exc:
        raise BenchUnavailable(f"{' '.join(cmd)}: no result within {exc.timeout:.0f} s") from exc
    if p.returncode != 0 or not out.exists():
        raise BenchUnavailable(f"{' '.join(cmd)} exited {p.returncode}: {(p.stderr or p.stdout).strip()[-300:]}")
    res = json.loads(out.read_text())["thread"]["0"]
    hist = sorted((int(k), int(v)) for k, v in res["histogram"].items())
    overflows = sum(int(ln.split(":")[1]) for ln in p.stdout.splitlines() if ln.startswith("# Histogram Overflows"))
    total = sum(c for _, c in hist) + overflows
    if total == 0:
        raise BenchUnavailable(f"{' '.join(cmd)}: no samples")

    def pct(q: float) -> float:
        need, acc = q / 100.0 * total, 0
        for us, c in hist:
            acc += c
            if acc >= need:
                return float(us)
        raise BenchUnavailable(f"cyclictest: the {q}th percentile is beyond the histogram ({HIST_MAX_US} us)")

    return {"p50_us": pct(50), "p99_us": pct(99), "max_us": float(res["max"]), "avg_us": float(res["avg"]),
            "cycles": total, "stalls": sum(c for us, c in hist if us > STALL_US) + overflows,
            "policy": f"SCHED_FIFO {fifo_priority}" if fifo_priority > 0 else "SCHED_OTHER",
            "cpu": cpu, "command": " ".join(cmd[1:])}


def paced(seconds: float, period_ns: int, spin_ns: int, cpu: int | None, fifo_priority: int,
          dma_latency_us: int, sample) -> np.ndarray:
    """``sample(t_deadline_ns)`` once a period, as the loop runs its cycles: absolute deadlines,
    its wait (sleep to ``spin_ns`` before the deadline, then spin; ``spin_ns = 0``: sleep only, like
    cyclictest), its skip rule, CPU and scheduling policy; the samples, as many as the periods of
    ``seconds``. The references that run like the loop (python_probe, paced_work) share it."""
    from hil import rt
    from hil.schedule import next_slot

    cpus = os.sched_getaffinity(0)
    n = max(1, int(round(seconds * 1e9 / period_ns)))
    out = np.empty(n)
    clock, sleep = time.monotonic_ns, time.sleep
    rt.apply(cpu, fifo_priority, False, None, dma_latency_us)
    try:
        t_next = clock() + period_ns
        for k in range(n):
            rem = t_next - clock() - spin_ns
            if rem > 0:
                sleep(rem / 1e9)
            while clock() < t_next:
                pass
            out[k] = sample(t_next)
            t_next, _ = next_slot(t_next, clock(), period_ns)  # the loop's own skip rule
    finally:
        rt.restore()
        os.sched_setaffinity(0, cpus)
    return out


def python_probe(seconds: float, period_ns: int, spin_ns: int, cpu: int | None, dma_latency_us: int,
                 fifo_priority: int = 0) -> dict:
    """A bare Python loop with the loop's wait, skip rule and scheduling policy (:func:`paced`),
    doing no work: its wake-up lateness [us]."""
    clock = time.monotonic_ns
    late = paced(seconds, period_ns, spin_ns, cpu, fifo_priority, dma_latency_us, lambda t: clock() - t) / 1e3
    return {**p50_p99_max(late), "cycles": int(late.size), "stalls": int(np.count_nonzero(late > STALL_US)),
            "spin_us": spin_ns / 1e3}


def paced_work(seconds: float, period_ns: int, spin_ns: int, cpu: int | None, fifo_priority: int,
               dma_latency_us: int, target_us: float) -> dict:
    """The compute target's reference: a fixed workload of the loop's kind (Hogan's stiffness law
    on the 7-DOF model, the same state every time, repeated to take ``target_us``, the loop's
    compute p50) run once a period with the loop's wait, CPU and policy. Its p99 / p50 is what
    this machine does to ~``target_us`` of the same work at this rate; whatever the loop's compute
    p99 has beyond that is the loop's own."""
    from control.laws import Setpoint, stiffness_damping
    from control.model import TaskSpace
    from control.urdf import PANDA_READY, panda

    model = panda(TaskSpace.SPATIAL)
    q, dq = np.array(PANDA_READY) + 0.1, np.linspace(-0.5, 0.5, model.nv)
    x = model.endpoint(q)
    sp = Setpoint(x + 0.01, np.zeros(model.task_dim), np.diag([800.0] * 3 + [40.0] * 3),
                  np.diag([40.0] * 3 + [2.0] * 3), np.eye(model.task_dim))
    clock = time.monotonic_ns
    t0 = clock()
    for _ in range(200):
        stiffness_damping(model, q, dq, sp)
    reps = range(max(1, round(target_us * 1e3 / ((clock() - t0) / 200))))

    def work(_t_deadline: int) -> int:
        t = clock()
        for _ in reps:
            stiffness_damping(model, q, dq, sp)
        return clock() - t

    took = paced(seconds, period_ns, spin_ns, cpu, fifo_priority, dma_latency_us, work) / 1e3
    p50 = float(np.percentile(took, 50))
    return {**p50_p99_max(took), "p99_over_p50": float(np.percentile(took, 99)) / p50, "law_calls": len(reps),
            "target_us": target_us, "cycles": int(took.size)}


def compute_rounds(rounds: int, seconds: float, tmp: Path, period_ns: int, spin_ns: int, cpu: int | None,
                   fifo_priority: int, dma_latency_us: int) -> dict:
    """The compute target, judged on rounds: the 7-DOF loop at 1 kHz (recorder on) for
    ``seconds``, then its reference (:func:`paced_work` at that round's compute p50) as long,
    ``rounds`` times. This machine's slow spells come and go over seconds (the host's steal time
    differs between runs of the same case by a factor of three): a p99 over one run says whether
    a spell fell in it as much as what the cycle costs. A spell now lands in one or two rounds;
    the verdict is the median of the rounds' p99, with every round (and its reference beside it)
    in the report."""
    out = []
    for _ in range(rounds):
        c = run_loop_case(TARGET_MODEL, seconds, tmp, record=True)
        ref = paced_work(seconds, period_ns, spin_ns, cpu, fifo_priority, dma_latency_us, c["compute_p50_us"])
        out.append({"compute_p50_us": c["compute_p50_us"], "compute_p99_us": c["compute_p99_us"],
                    "deadline_miss_fraction": c["deadline_miss_fraction"], "steal_ms": c["steal_ms"],
                    "reference_p50_us": ref["p50_us"], "reference_p99_us": ref["p99_us"]})
    return {"model": TARGET_MODEL, "seconds": seconds, "rounds": out,
            **medians(out, ("compute_p99_us", "compute_p50_us", "reference_p99_us"))}
