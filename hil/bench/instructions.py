"""``hil bench --instructions``: instructions a warm cycle, counted by valgrind's callgrind.

Instruction counts, unlike times, do not depend on what else the machine is doing: the same code
on the same inputs gives the same count to within a few hundred instructions. They are the
budget a change to the hot path is held to (issue 18: every structural move keeps the 7-DOF cycle
within +2 %), and the figure the commit messages quote.

How: a child process (``python -m hil.bench.instructions child MODEL RECORD CYCLES``) builds the
shipped embedded config's service (the loop, the in-process bus and sim, the recorder with its
writer process when RECORD), starts it up, runs ``WARM`` cycles back to back, then CYCLES more,
and stops. It runs under ``valgrind --tool=callgrind --separate-threads=yes`` twice, with CYCLES
= ``LOW`` and ``HIGH``; the loop thread's difference over ``HIGH - LOW`` cycles is the cost of a
cycle, without the interpreter's start, the imports, the start-up and the warm-up (in both runs
alike), and without Zenoh's own threads (they work by the clock, and under valgrind the clock
runs 50x longer a cycle). The writer process is not traced: it is another process.

Cycles are driven as ``hil.bench.profile.profile_cycle`` drives them, ``loop.cycle(k, now)`` back to
back, with the steady setpoint of the config (an arm holding X0) and the drives' heartbeats
every 100 cycles (both runs' differences span whole hundreds). ``PYTHONHASHSEED=0``.
"""
from __future__ import annotations

import dataclasses
import json
import os
import re
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from hil.errors import BenchUnavailable, HilError

WARM = 300  # cycles before counting: every path of a steady cycle taken, loggers compiled
LOW, HIGH = 100, 300  # the two runs' counted cycles; their difference spans two heartbeats
CASES = (("7-DOF", True), ("7-DOF", False), ("2-link", True))  # (model, recorder on)
VALGRIND = "valgrind"
SLIP_NEVER_MS = 1e9  # the measured child's [safety] max_cycle_gap_ms: no gap a valgrind cycle has is a slip


def child(model: str, record: bool, cycles: int, warm: int = WARM) -> int:
    """The measured process: start-up, ``warm`` cycles, ``cycles`` cycles, shut-down."""
    from hil.bench.configs import model_config
    from hil.service import Service

    cfg = model_config(model)
    # No real-time settings: they change no instruction of a cycle, and SCHED_FIFO under valgrind
    # (a cycle takes ~50 ms) would hold a CPU for minutes.
    # And no schedule_slip: under valgrind a cycle takes ~50 ms, on a loaded machine more than
    # [safety] max_cycle_gap_ms, and the cycles then counted were the latched fault's path: a
    # figure that changed with the machine's load.
    cfg = dataclasses.replace(cfg, loop=dataclasses.replace(cfg.loop, sched_fifo_priority=0, cpu_affinity="off",
                                                            lock_memory=False, cpu_dma_latency_us=-1),
                              safety=dataclasses.replace(cfg.safety, max_cycle_gap_ms=SLIP_NEVER_MS))
    with tempfile.TemporaryDirectory(prefix="hil-instructions-") as d:
        service = Service(cfg, Path(d) / "run.mcap" if record else None)
        try:
            loop = service.loop
            loop.startup()
            for k in range(warm + cycles):
                loop.cycle(k, time.monotonic_ns())
            loop.shutdown()
        finally:
            service.close()
    return 0


def _thread_totals(out_dir: Path) -> dict[int, int]:
    """{thread number: instructions} from callgrind's per-thread files (``cg.out-NN``)."""
    totals = {}
    for f in out_dir.glob("cg.out-*"):
        m = re.search(r"-(\d+)$", f.name)
        if not m:
            continue
        text = f.read_text(errors="replace")
        s = re.search(r"^(?:summary|totals):\s*(\d+)", text, flags=re.MULTILINE)
        if s is None:
            raise HilError(f"bench --instructions: {f} has no summary line")
        totals[int(m[1])] = int(s[1])
    if not totals:
        raise HilError(f"bench --instructions: callgrind wrote no per-thread files in {out_dir}")
    return totals


def count(model: str, record: bool, cycles: int, tmp: Path) -> int:
    """The loop thread's instructions (thread 1: Python's main thread runs the loop) in a run."""
    if shutil.which(VALGRIND) is None:
        raise BenchUnavailable("valgrind is not installed (Debian package valgrind)")
    out_dir = Path(tempfile.mkdtemp(prefix=f"cg-{model}-{int(record)}-{cycles}-", dir=tmp))
    env = dict(os.environ, PYTHONHASHSEED="0", OPENBLAS_NUM_THREADS="1", MALLOC_ARENA_MAX="1")
    cmd = [VALGRIND, "--tool=callgrind", "--separate-threads=yes", f"--callgrind-out-file={out_dir / 'cg.out'}",
           f"--log-file={out_dir / 'valgrind.log'}", sys.executable, "-m", "hil.bench.instructions", "child",
           model, "on" if record else "off", str(cycles)]
    r = subprocess.run(cmd, env=env, capture_output=True, text=True, timeout=1800)
    if r.returncode != 0:
        vlog = out_dir / "valgrind.log"
        log = vlog.read_text(errors="replace")[-2000:] if vlog.exists() else ""
        raise HilError(f"bench --instructions: {model} (recorder {'on' if record else 'off'}, {cycles} cycles) "
                       f"exited {r.returncode}: {r.stderr[-2000:]}{log}")
    return _thread_totals(out_dir)[1]


def per_cycle(low_total: int, high_total: int, low: int = LOW, high: int = HIGH) -> float:
    """Instructions a cycle from two runs that differ only in how many cycles they counted."""
    if high <= low:
        raise ValueError(f"high ({high}) must be more cycles than low ({low})")
    if high_total <= low_total:
        raise HilError(f"bench --instructions: {high} cycles counted {high_total} instructions, "
                       f"not more than {low} cycles' {low_total}")
    return (high_total - low_total) / (high - low)


def run(progress=lambda msg: None) -> dict:
    """Every case: instructions a warm cycle, and each run's loop-thread total."""
    out = {"schema": "hil-instructions/1", "generated": time.strftime("%Y-%m-%d %H:%M:%S %Z"),
           "python": sys.version.split()[0], "warm": WARM, "low": LOW, "high": HIGH, "cases": []}
    with tempfile.TemporaryDirectory(prefix="hil-instructions-") as d:
        for model, record in CASES:
            totals = {}
            for n in (LOW, HIGH):
                progress(f"instructions: {model}, recorder {'on' if record else 'off'}, {WARM} + {n} cycles "
                         "under callgrind")
                totals[n] = count(model, record, n, Path(d))
            out["cases"].append({"model": model, "record": record, "totals": {str(k): v for k, v in totals.items()},
                                 "per_cycle": round(per_cycle(totals[LOW], totals[HIGH]))})
    on = next(c for c in out["cases"] if c["model"] == "7-DOF" and c["record"])
    off = next(c for c in out["cases"] if c["model"] == "7-DOF" and not c["record"])
    out["recording_7dof"] = on["per_cycle"] - off["per_cycle"]
    return out


def markdown(r: dict) -> str:
    rows = [f"| {c['model']} | {'on' if c['record'] else 'off'} | {c['per_cycle']:,} |" for c in r["cases"]]
    return "\n".join([
        "# Instructions a cycle (`hil bench --instructions`)", "",
        f"callgrind, the loop thread, a warm cycle: ({r['high']} - {r['low']} cycles) after {r['warm']} warm ones, "
        f"the shipped embedded configs (loop, in-process bus and sim, recorder), steady setpoint; Python "
        f"{r['python']}; {r['generated']}.", "",
        "| model | recorder | instructions a cycle |", "|---|---|---|", *rows, "",
        f"The recording's share of a 7-DOF cycle: {r['recording_7dof']:,} instructions.", ""])


def main_instructions(out: Path | None, as_json: bool) -> int:
    def progress(msg: str) -> None:
        print(f"hil bench: {msg}", file=sys.stderr, flush=True)

    r = run(progress)
    text = json.dumps(r, indent=2) + "\n"
    if out is not None:
        out.parent.mkdir(parents=True, exist_ok=True)
        out.with_suffix(".json").write_text(text)
        if out.suffix == ".md":
            out.write_text(markdown(r))
    print(text if as_json else markdown(r))
    return 0


if __name__ == "__main__":
    if len(sys.argv) == 5 and sys.argv[1] == "child" and sys.argv[3] in ("on", "off"):
        sys.exit(child(sys.argv[2], sys.argv[3] == "on", int(sys.argv[4])))
    sys.exit("usage: python -m hil.bench.instructions child MODEL on|off CYCLES")
