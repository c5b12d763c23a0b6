"""The operator side under a flood: the 2-link loop as ``hil run`` runs it, recording, quiet or
while ``hil.flood`` in another process sends setpoints (and commands) as fast as it can; the time
per cycle in the operator's steps, inside the cycle and in the wait before it; what ``hil logs
info`` says of the run's record (its schedule: slips, periods skipped, the longest gap); and
whether status answered throughout, asked by a third process (``python -m hil.bench.flood
status``, an operator's ``hil send cmd status``) every STATUS_EVERY_S."""
from __future__ import annotations

import json
import os
import subprocess
import sys
import time

import numpy as np

from hil.bench.configs import model_config
from hil.errors import HilError

OPERATOR_STEPS = ("handle_commands", "drain_setpoints", "end_cycle")  # (hil.operator.Operator's)
STATUS_EVERY_S = 0.1  # the status poller asks this often
STATUS_TIMEOUT_S = 1.0  # and counts a reply later than this as not answered


def flood_case(seconds: float, flood: bool, commands: bool = True) -> dict:
    """The 2-link loop for ``seconds``, recording, quiet or under hil.flood (with its commands,
    or setpoints alone as in issue 23's report), a status poller asking throughout; per cycle
    the time in OPERATOR_STEPS inside the cycle and in the wait before it (each step timed by a
    wrapper around it: ~1 us of its own a call); ``log_info``: logs.info of the record."""
    import tempfile
    import threading
    from pathlib import Path

    from hil.service import Service
    from logs.info import info

    cfg = model_config("2-link")
    cpus = os.sched_getaffinity(0)
    tmp = tempfile.TemporaryDirectory(prefix="hil-bench-flood-")
    path = Path(tmp.name) / "run.mcap"
    service = Service(cfg, path)
    loop = service.loop
    in_cycle, in_wait = _time_operator_steps(loop)
    started, done, sent = threading.Event(), threading.Event(), {}
    # made before the loop takes its CPU, so it and its process run off it
    t = threading.Thread(target=_peer, args=(cfg, seconds, flood, commands, started, done, sent))
    t.start()
    try:
        loop.startup()
        started.set()
        summary = loop.run(None, stop=done)
        loop.shutdown()
    finally:
        started.set()
        t.join()
        os.sched_setaffinity(0, cpus)
        service.close()
    try:
        if not sent:
            raise HilError("hil.flood reported nothing" if flood else "the quiet run did not finish")
        rec = info(path, progress=False)
    finally:
        tmp.cleanup()
    status = sent.pop("status")
    per_cycle = np.array([in_cycle.get(k, 0) for k in range(loop.cycles)], dtype=float) / 1e3
    per_wait = np.array([in_wait.get(k, 0) for k in range(loop.cycles)], dtype=float) / 1e3
    counts = loop.operator.input_counts()
    return {
        "flood": flood, "commands": flood and commands, "sent": sent, "cycles": summary.cycles,
        "duration_s": summary.duration_s,
        "deadline_misses": summary.deadline_misses, "skipped_periods": summary.skipped_periods,
        "schedule_gap_max_ms": summary.schedule_gap_max_ms, "schedule_slips": summary.schedule_slips,
        "operator_in_cycle_p50_us": float(np.percentile(per_cycle, 50)),
        "operator_in_cycle_p99_us": float(np.percentile(per_cycle, 99)),
        "operator_in_cycle_max_us": float(per_cycle.max()),
        "operator_in_wait_p99_us": float(np.percentile(per_wait, 99)),
        "operator_in_wait_max_us": float(per_wait.max()),
        "operator_work_max": loop.operator.work_max, "operator_work_bound": loop.operator.work_bound,
        **counts,
        "latched_faults": sorted(n for n in loop.operator.status()["latched_faults"]),
        "log_info": {k: rec[k] for k in ("cycles", "schedule_slips", "skipped_periods", "longest_gap_ms",
                                         "overruns", "dropped_records")},
        "status": status,
        "rt": loop.rt_report.as_dict() if loop.rt_report is not None else {"applied": [], "refused": []},
    }


def _time_operator_steps(loop) -> tuple[dict, dict]:
    """Wrap ``loop``'s OPERATOR_STEPS and its cycle (this loop only, for this measurement):
    {cycle number: ns in the steps} inside the cycle, and in the wait before it."""
    in_cycle, in_wait = {}, {}
    where = {"cycle": False}
    clock = time.monotonic_ns

    def timed(fn):
        def step(*a):
            t = clock()
            try:
                return fn(*a)
            finally:
                acc = in_cycle if where["cycle"] else in_wait
                acc[loop.cycles] = acc.get(loop.cycles, 0) + clock() - t
        return step

    for name in OPERATOR_STEPS:
        setattr(loop.operator, name, timed(getattr(loop.operator, name)))
    cycle = loop.cycle

    def cycle_marked(k, t):
        where["cycle"] = True
        try:
            cycle(k, t)
        finally:
            where["cycle"] = False

    loop.cycle = cycle_marked
    return in_cycle, in_wait


def _peer(cfg, seconds: float, flood: bool, commands: bool, started, done, sent: dict) -> None:
    """The other side, once ``started``: the status poller, and hil.flood for ``seconds`` (its
    report into ``sent``) or quiet; ``done`` set at the end either way."""
    try:
        if not started.wait(60.0):
            return
        connect, robot = cfg.zenoh.listen[0], cfg.robot.name
        poller = subprocess.Popen([sys.executable, "-m", "hil.bench.flood", "status", connect, robot, f"{seconds:g}"],
                                  stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
        try:
            if flood:
                p = subprocess.run([sys.executable, "-m", "hil.flood", "--connect", connect, "--robot", robot,
                                    "--seconds", f"{seconds:g}", *(() if commands else ("--no-commands",))],
                                   capture_output=True, text=True, timeout=seconds + 60)
                if p.returncode != 0:
                    raise HilError(f"hil.flood failed: {p.stderr.strip()[-300:]}")
                report = json.loads(p.stdout)
            else:
                time.sleep(seconds)
                report = dict(setpoints=0, big_setpoints=0, bytes=0, commands=0, seconds=seconds)
            out, err = poller.communicate(timeout=seconds + 60)
        finally:
            if poller.poll() is None:
                poller.kill()
                poller.wait()
        if poller.returncode != 0:
            raise HilError(f"the status poller failed: {err.strip()[-300:]}")
        sent.update(report, status=json.loads(out))
    finally:
        done.set()


def poll_status(connect: str, robot: str, seconds: float) -> dict:
    """Ask ``robot``'s status every STATUS_EVERY_S for ``seconds`` (as an operator's ``hil send
    cmd status`` does, from its own process): how many were asked, answered within
    STATUS_TIMEOUT_S, and the slowest answer [ms]."""
    from hil.client import HilClient

    asked = answered = 0
    slowest = 0.0
    with HilClient(robot, (connect,)) as arm:
        end = time.monotonic() + seconds
        while time.monotonic() < end:
            t0 = time.monotonic()
            asked += 1
            try:
                if arm.status(timeout_s=STATUS_TIMEOUT_S).get("ok"):
                    answered += 1
                    slowest = max(slowest, (time.monotonic() - t0) * 1e3)
            except HilError:
                pass  # (no reply in time: not answered)
            time.sleep(max(0.0, STATUS_EVERY_S - (time.monotonic() - t0)))
    return {"asked": asked, "answered": answered, "slowest_ms": slowest}


def skipped_over_quiet(quiet: dict | None, *flooded: dict | None) -> list[float | None]:
    """Issue 23's criterion as a figure: each flooded run's periods skipped a cycle over the
    quiet run's of the same bench run (this machine's own; at least one skip a run, so a quiet
    run without any does not divide by zero); 1 or less: no period skipped beyond the machine's."""
    if quiet is None:
        return [None for _ in flooded]
    floor = max(quiet["skipped_periods"], 1) / max(quiet["cycles"], 1)
    return [None if f is None else f["skipped_periods"] / max(f["cycles"], 1) / floor for f in flooded]


if __name__ == "__main__":
    if len(sys.argv) == 5 and sys.argv[1] == "status":
        print(json.dumps(poll_status(sys.argv[2], sys.argv[3], float(sys.argv[4]))))
        sys.exit(0)
    sys.exit("usage: python -m hil.bench.flood status CONNECT ROBOT SECONDS")
