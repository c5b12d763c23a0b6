"""``hil bench``: performance figures, each against a reference measured side by side in the same run.

This machine is shared and noisy, so no figure stands alone: wake-up lateness is compared with
``cyclictest`` (Debian ``rt-tests``) and two bare Python probes, the writer with the raw mcap
``Writer``, setpoint latency with raw Zenoh publish → subscriber, and the law with the bare
Pinocchio calls it makes (``control.bench``). Everything runs in-process on loopback.

What is measured (``--quick``: 3 s a case, under a minute in all; full: 10 s a case, ~3.5 min):

- the loop at 1 kHz (in-process bus, lockstep embedded sim, F/T) for the 2-link, 3-link and 7-DOF
  models, with and without the recorder, and on CAN FD (fewer, packed frames);
- ``deadline_miss_fraction``: (overruns + skipped slots) / (cycles + skipped slots): the share of
  the schedule's slots whose torque frames did not leave within their period; its reference,
  ``deadline_miss_floor``: the misses of a loop with the same schedule and cycle p50 but no jitter
  of its own, on the stalls of the loop's CPU (``cpu_stalls``: every gap in a clock-reading spin
  at the loop's CPU and policy, measured for as long as a case runs); and each case's
  ``steal_ms``, the time the host took the loop's virtual CPU away during it;
- ``compute_p99_us``: the controller's own compute per cycle, i.e. the loop's compute (wake-up to
  the last torque frame) minus the embedded sim's turn (the ``sim`` phase), which a real arm does
  not cost; the sim phase and the whole cycle (``cycle_p99_us``) are given separately; its
  reference, ``paced_work``: fixed work of the same kind (the law, repeated to the 7-DOF compute
  p50) run once a period with the loop's wait, CPU and policy: the machine's p99 / p50 at this rate;
- wake-up lateness p50/p99/max; the references run at the same period, for as many periods, on
  the CPU the loop is pinned to, with the same scheduling policy and ``cpu_dma_latency`` request;
- the record hand-off (the ``record`` phase, after the torques are out); the loop's cost per cycle
  (compute without sim + hand-off) with the recorder and without;
- setpoint latency: a second process with its own Zenoh session publishes X0 steps at random
  times; a bus analyser (one more in-process bus on the loop's channel) stamps the first torque
  frame of the first cycle whose setpoint target took the step; against raw Zenoh: the same
  publisher, script, payloads and key to a session here polled in a spin on the loop's CPU (Zenoh's
  threads off it, as with the loop), half measured just before the loop's run and half just after;
- scaling: compute against DOF and frames per cycle; the highest rate of a short sweep that keeps
  ``deadline_miss_fraction`` <= 0.1 %;
- where the time goes: the per-phase split and a cProfile top-10 of the 7-DOF cycle;
- the operator side under a flood (``flood``): the 2-link loop as ``hil run`` runs it, quiet,
  and while another process (``hil.flood``) sends setpoints (every other one 60 kB) as fast as it
  can, alone and with commands; per cycle, the time in the operator's steps (commands, the
  setpoint polls, their records), inside the cycle and in the wait before it, and the loop's
  misses, skipped periods and longest gap beside the quiet run's.

Every figure is a finite number, or ``null`` with an entry in ``errors`` saying why: kind
``not measured`` (a reference or a measurement failed, e.g. cyclictest not installed) or ``none
met the limit`` (e.g. no swept rate kept misses <= 0.1 %). ``hil bench`` exits 1 when a figure
could not be measured, 0 otherwise; a missed target is a result (``targets[].pass`` false).

``--only SECTION[,SECTION]`` runs a part (``SECTIONS``: wake, loop, recording, setpoint,
scaling, law, profile, flood, vcan; recording, scaling and profile bring the loop cases with
them) and judges only the targets those sections measure. ``vcan`` (:mod:`hil.bench_vcan`)
measures the loop on a real SocketCAN vcan0 where one exists, and says so where none does; it
has no target.

Output: the markdown report on stdout (``--json``: the JSON instead); ``--out FILE.md`` writes
the markdown to FILE.md and the JSON beside it (FILE.json); ``--out FILE.json`` writes the JSON
only. ``docs/bench.md`` and ``docs/bench.json`` are made with ``hil bench --out docs/bench.md``.
"""
from __future__ import annotations

import argparse
import json
import math
import os
import platform
import re
import shutil
import subprocess
import sys
import tempfile
import time
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np

from hil.errors import BenchUnavailable, HilError

SCHEMA = "hil-bench/1"
MODELS = ("2-link", "3-link", "7-DOF")
TARGET_MODEL = "7-DOF"
SWEEP_RATES_HZ = (500, 1000, 1500, 2000, 3000, 4000)
MISS_LIMIT = 0.001  # deadline misses <= 0.1 % of slots
STALL_US = 200.0  # a wake-up later than this counts as a stall
STALL_GAP_US = 20.0  # cpu_stalls records every gap in its clock reads longer than this
STALL_SPIN_MS, STALL_REST_MS = 9.0, 1.0  # cpu_stalls watches 90 % of the time (RT throttling: 95 %)
HIST_MAX_US = 100_000  # cyclictest histogram range [us]; beyond is an overflow
X0_STEP_M = 0.001  # the setpoint-latency probe steps X0 by this much along x
# What ``--only`` selects. recording, scaling and profile are figures of the loop's cases, so
# choosing one of them runs the loop cases too; wake_p99's ratio needs both wake and loop.
SECTIONS = {
    "wake": "wake-up references: cyclictest and the Python sleep / sleep+spin probes",
    "loop": "the loop at 1 kHz, each model, recorder on and off, and CAN FD",
    "recording": "the recorder's cost, the writer against the raw mcap writer, the hand-off",
    "setpoint": "setpoint latency (publish -> first torque frame) and raw Zenoh publish -> subscriber",
    "scaling": "compute against DOF and frames, and the rate sweep",
    "law": "the law against bare Pinocchio",
    "profile": "phase split and cProfile of the 7-DOF cycle",
    "flood": "the operator side's share of a cycle under a flood of setpoints and commands, against a quiet run",
    "vcan": "the loop on a real SocketCAN vcan0 against hil sim in another process, and the bus's round trip "
            "(where vcan0 exists; reported, no target)",
}
NEEDS_LOOP = ("recording", "scaling", "profile")
TARGETS = {  # id: (text, limit; the setpoint latency's is raw Zenoh p99 + one period, measured)
    "rate_7dof": ("1 kHz with <= 0.1 % deadline misses for the 7-DOF model", MISS_LIMIT),
    "wake_p99": ("wake p99 <= 2 x cyclictest p99", 2.0),
    "compute_7dof": ("cycle compute p99 <= 200 us for the 7-DOF model", 200.0),
    "record_handoff": ("record hand-off p99 <= 10 us", 10.0),
    "setpoint_latency": ("setpoint latency p99 <= raw Zenoh p99 + one period", None),
}


@dataclass(frozen=True)
class Plan:
    """How long each part runs."""

    mode: str  # "quick" or "full"
    seconds: float  # each 1 kHz loop case, cyclictest, each Python probe
    sweep_seconds: float  # each rate of the sweep
    sweep_models: tuple[str, ...]
    fd_models: tuple[str, ...]
    latency_samples: int  # setpoints published (and raw Zenoh samples)
    writer_cycles: int  # logs.bench.bench_writer
    handoff_seconds: float  # logs.bench.bench_handoff (synthetic records, live writer)
    law_repeats: int  # control.bench.bench_laws
    profile_cycles: int  # cycles under cProfile
    compute_rounds: int  # the compute target's rounds (compute_rounds): the 7-DOF loop and its reference
    compute_round_seconds: float  # each half of a round
    setpoint_rounds: int  # the setpoint latency's rounds (setpoint_rounds), latency_samples shared out
    sections: tuple[str, ...] = tuple(SECTIONS)  # what runs (--only), in the order of SECTIONS


def parse_sections(only: str | None) -> tuple[str, ...]:
    """``--only a,b``: those sections, plus ``loop`` when one of NEEDS_LOOP is asked for."""
    if only is None:
        return tuple(SECTIONS)
    asked = [x.strip() for x in only.split(",") if x.strip()]
    unknown = [x for x in asked if x not in SECTIONS]
    if unknown or not asked:
        raise HilError(f"--only {only!r}: unknown section{'s' if len(unknown) > 1 else ''} "
                       f"{', '.join(repr(x) for x in unknown) or '(none given)'}; allowed are "
                       f"{', '.join(SECTIONS)} (comma-separated)")
    want = set(asked) | ({"loop"} if set(asked) & set(NEEDS_LOOP) else set())
    return tuple(x for x in SECTIONS if x in want)


def make_plan(quick: bool, seconds: float | None = None, only: str | None = None) -> Plan:
    s = (3.0 if quick else 10.0) if seconds is None else float(seconds)
    if not s > 0:
        raise HilError(f"--seconds must be > 0, got {seconds}")
    return Plan(
        mode="quick" if quick else "full", seconds=s,
        sweep_seconds=max(0.2, s / 3.0) if quick else max(0.2, 0.3 * s),
        sweep_models=(TARGET_MODEL,) if quick else MODELS,
        fd_models=(TARGET_MODEL,) if quick else MODELS,
        # full: 1500 setpoints (~22 s), so the p99 is the 15th-largest sample, not the 5th
        latency_samples=max(20, int(round((50 if quick else 150) * s))),
        writer_cycles=max(1000, int(1000 * s if quick else 2000 * s)),
        handoff_seconds=min(1.0, s),
        law_repeats=1000 if quick else 5000,
        profile_cycles=max(50, int(100 * s)),
        compute_rounds=3 if quick else 5,
        compute_round_seconds=max(0.2, s / 3.0) if quick else max(0.2, 0.4 * s),
        setpoint_rounds=2 if quick else 3,
        sections=parse_sections(only),
    )


# --- figures and their reasons ----------------------------------------------------------------
def _stats(a, prefix: str = "") -> dict:
    a = np.asarray(a, dtype=float)
    if a.size == 0:
        raise HilError(f"no samples for {prefix or 'a figure'}")
    return {f"{prefix}p50_us": float(np.percentile(a, 50)), f"{prefix}p99_us": float(np.percentile(a, 99)),
            f"{prefix}max_us": float(a.max())}


NOT_MEASURED = "not measured"  # a measurement or a reference failed: ``hil bench`` exits 1
NONE_MET = "none met the limit"  # measured, and no value qualified (e.g. no swept rate)


class Report(dict):
    """The JSON report. ``missing(path, reason)``: the figure at ``path`` is null, and why."""

    def __init__(self):
        super().__init__(errors=[])

    def missing(self, path: str, reason: str, kind: str = NOT_MEASURED) -> None:
        self["errors"].append({"figure": path, "kind": kind, "reason": reason})

    def not_measured(self) -> list[dict]:
        return [e for e in self["errors"] if e["kind"] == NOT_MEASURED]


def unexplained(report: dict) -> list[str]:
    """Paths of figures that are neither finite numbers nor nulls with a reason in ``errors``."""
    reasons = [e["figure"] for e in report.get("errors", [])]

    def explained(path: str) -> bool:
        return any(path == r or path.startswith(r + ".") or path.startswith(r + "[") for r in reasons)

    bad = []

    def walk(v, path: str) -> None:
        if isinstance(v, dict):
            for k, x in v.items():
                if path == "" and k == "errors":
                    continue
                walk(x, f"{path}.{k}" if path else str(k))
        elif isinstance(v, (list, tuple)):
            for i, x in enumerate(v):
                walk(x, f"{path}[{i}]")
        elif v is None:
            if not explained(path):
                bad.append(f"{path}: null without a reason")
        elif isinstance(v, float) and not math.isfinite(v):
            bad.append(f"{path}: {v}")

    walk(report, "")
    return bad


# --- the machine ------------------------------------------------------------------------------
def _read(path: str) -> str | None:
    try:
        return Path(path).read_text().strip()
    except OSError:
        return None


def machine() -> dict:
    import pinocchio
    import zenoh

    cpuinfo = _read("/proc/cpuinfo") or ""
    model = next((ln.split(":", 1)[1].strip() for ln in cpuinfo.splitlines() if ln.startswith("model name")),
                 platform.processor() or "unknown")
    flags = next((ln for ln in cpuinfo.splitlines() if ln.startswith("flags")), "")
    u = platform.uname()
    return {
        "cpu_model": model, "cores": os.cpu_count(), "cores_allowed": len(os.sched_getaffinity(0)),
        "virtualized": " hypervisor" in flags,
        "kernel": f"{u.system} {u.release} {u.version}", "machine": u.machine,
        "clocksource": _read("/sys/devices/system/clocksource/clocksource0/current_clocksource") or "unknown",
        "cpuidle_driver": _read("/sys/devices/system/cpu/cpuidle/current_driver") or "unknown",
        "python": platform.python_version(), "numpy": np.__version__, "pinocchio": pinocchio.__version__,
        "zenoh": getattr(zenoh, "__version__", "unknown"),
        "load_average_start": list(os.getloadavg()),
    }


# --- configs ----------------------------------------------------------------------------------
_SOURCES = {"2-link": "embedded-sim.toml", "3-link": "planar3-embedded.toml", "7-DOF": "panda-embedded.toml"}


def _replace(text: str, old: str, new: str) -> str:
    if old not in text:
        raise HilError(f"bench: the shipped config no longer contains {old!r}")
    return text.replace(old, new)


def model_config(model: str, rate_hz: float = 1000.0, fd: bool = False):
    """The shipped embedded config for ``model`` on a free loopback port and a private channel."""
    from importlib import resources

    from hil.config import parse_config
    from hil.zenoh_io import free_tcp_port

    if model not in _SOURCES:
        raise HilError(f"unknown model {model!r}; one of {', '.join(MODELS)}")
    name = _SOURCES[model]
    text = resources.files("hil").joinpath("configs", name).read_text()
    port = free_tcp_port()
    edits = [('listen = ["tcp/127.0.0.1:7447"]', f'listen = ["tcp/127.0.0.1:{port}"]'),
             ("rate_hz = 1000", f"rate_hz = {rate_hz:g}"), ("fd = false", f"fd = {str(fd).lower()}")]
    if rate_hz > 1000.0:  # the reply timeout must fit the period (in-process replies come within the cycle)
        edits.append(("reply_timeout_us = 500", f"reply_timeout_us = {0.5e6 / rate_hz:g}"))
    for old, new in edits:
        text = _replace(text, old, new)
    text, n = re.subn(r'^channel = "[^"]*"', f'channel = "bench-{port}"', text, flags=re.MULTILINE)
    if n != 1:
        raise HilError(f"bench: hil/configs/{name} has {n} [bus] channel lines, expected 1")
    return parse_config(text, f"hil/configs/{name} ({model}, {rate_hz:g} Hz{', CAN FD' if fd else ''}, bench)")


def _loop_cpu(cfg) -> int | None:
    """The CPU the loop will pin itself to (call with this thread's affinity unrestricted)."""
    from hil import rt

    a = cfg.loop.cpu_affinity
    if a == "off":
        return None
    return rt.loop_cpu(None) if a == "auto" else int(a)


# --- the loop ---------------------------------------------------------------------------------
def _frames_per_cycle(loop) -> int:
    from drivers.cycle_codec import TxCounters
    from drivers.protocol import TorqueMode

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
        "model": model, "dof": loop.protocol.n_joints, "task_dim": loop.model.task_dim,
        "bus": "CAN FD" if cfg.bus.fd else "classic", "record": record,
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
    cpu = _loop_cpu(cfg)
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
    fig["steal_ms"] = _steal_ms(s0, s1)  # the host's share of the loop's CPU during the run
    return fig


# --- wake-up references -----------------------------------------------------------------------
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
            t_next += period_ns
            behind = clock() - t_next
            if behind > period_ns // 2:
                t_next += (behind // period_ns + 1) * period_ns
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
    return {**_stats(late), "cycles": int(late.size), "stalls": int(np.count_nonzero(late > STALL_US)),
            "spin_us": spin_ns / 1e3}


def steal_ns(cpu: int | None) -> int | None:
    """The host's steal time of ``cpu`` so far [ns]: time the hypervisor ran something else while
    this virtual CPU had work (``/proc/stat``, 8th field; None when unknown or no CPU given)."""
    if cpu is None:
        return None
    try:
        with open("/proc/stat") as f:
            for line in f:
                if line.startswith(f"cpu{cpu} "):
                    return int(line.split()[8]) * 1_000_000_000 // os.sysconf("SC_CLK_TCK")
    except (OSError, IndexError, ValueError):
        return None
    return None


def _steal_ms(before: int | None, after: int | None) -> float | None:
    return None if before is None or after is None else (after - before) / 1e6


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
             "away_ms": float(gaps[:, 1].sum() / 1e6), "steal_ms": _steal_ms(s0, s1),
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
        t_next += period_ns
        late = t_done - t_next
        if late > period_ns // 2:
            k = late // period_ns + 1
            skipped += min(k, max(0, -(-(t_end - t_next) // period_ns)))
            t_next += k * period_ns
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
    return {**_stats(took), "p99_over_p50": float(np.percentile(took, 99)) / p50, "law_calls": len(reps),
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
            **_medians(out, ("compute_p99_us", "compute_p50_us", "reference_p99_us"))}


OPERATOR_STEPS = ("handle_commands", "drain_setpoints", "end_cycle")  # (hil.operator.Operator's)


def flood_case(seconds: float, flood: bool, commands: bool = True) -> dict:
    """The 2-link loop for ``seconds`` (recorder off), quiet or under hil.flood (with its
    commands, or setpoints alone as in issue 23's report); per cycle the
    time in OPERATOR_STEPS inside the cycle and in the wait before it (each step timed by a
    wrapper around it: ~1 us of its own a call)."""
    import subprocess
    import sys
    import threading

    from hil.service import Service

    cfg = model_config("2-link")
    cpus = os.sched_getaffinity(0)
    service = Service(cfg, None)
    loop = service.loop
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
    started, done, sent = threading.Event(), threading.Event(), {}

    def peer():  # made before the loop takes its CPU, so it and its process run off it
        try:
            if not started.wait(60.0):
                return
            if flood:
                p = subprocess.run([sys.executable, "-m", "hil.flood", "--connect", cfg.zenoh.listen[0],
                                    "--robot", cfg.robot.name, "--seconds", f"{seconds:g}",
                                    *(() if commands else ("--no-commands",))],
                                   capture_output=True, text=True, timeout=seconds + 60)
                if p.returncode != 0:
                    raise HilError(f"hil.flood failed: {p.stderr.strip()[-300:]}")
                sent.update(json.loads(p.stdout))
            else:
                time.sleep(seconds)
                sent.update(setpoints=0, big_setpoints=0, bytes=0, commands=0, seconds=seconds)
        finally:
            done.set()

    t = threading.Thread(target=peer)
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
    if not sent:
        raise HilError("hil.flood reported nothing" if flood else "the quiet run did not finish")
    per_cycle = np.array([in_cycle.get(k, 0) for k in range(loop.cycles)], dtype=float) / 1e3
    per_wait = np.array([in_wait.get(k, 0) for k in range(loop.cycles)], dtype=float) / 1e3
    counts = loop.operator.input_counts()
    return {
        "flood": flood, "commands": flood and commands, "sent": sent, "cycles": summary.cycles, "duration_s": summary.duration_s,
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
        "rt": loop.rt_report.as_dict() if loop.rt_report is not None else {"applied": [], "refused": []},
    }


def skipped_over_quiet(quiet: dict | None, *flooded: dict | None) -> list[float | None]:
    """Issue 23's criterion as a figure: each flooded run's periods skipped a cycle over the
    quiet run's of the same bench run (this machine's own; at least one skip a run, so a quiet
    run without any does not divide by zero); 1 or less: no period skipped beyond the machine's."""
    if quiet is None:
        return [None for _ in flooded]
    floor = max(quiet["skipped_periods"], 1) / max(quiet["cycles"], 1)
    return [None if f is None else f["skipped_periods"] / max(f["cycles"], 1) / floor for f in flooded]


def _medians(rounds: list[dict], keys: tuple[str, ...]) -> dict:
    """{key: the median of the rounds' values of key}: a target's verdict over its rounds."""
    return {k: float(np.median([x[k] for x in rounds])) for k in keys}


# --- Zenoh: a publisher in its own process ----------------------------------------------------
class Publisher:
    """``python -m hil.bench _publish MODE ENDPOINT NAME`` with a script of [gap_s, payload]:
    MODE ``setpoint`` puts each payload as a setpoint for robot NAME; ``raw`` puts it on key NAME.
    The child prints ``ready`` once matched, publishes after ``go`` and prints the publish times."""

    def __init__(self, mode: str, endpoint: str, name: str, script: list, off_cpus: set[int] | None):
        pre = (lambda: os.sched_setaffinity(0, off_cpus)) if off_cpus else None
        self.proc = subprocess.Popen([sys.executable, "-m", "hil.bench", "_publish", mode, endpoint, name],
                                     stdin=subprocess.PIPE, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                                     text=True, preexec_fn=pre)
        self.proc.stdin.write(json.dumps(script) + "\n")
        self.proc.stdin.flush()
        line = self.proc.stdout.readline().strip()
        if line != "ready":
            self.proc.kill()
            _, err = self.proc.communicate()
            raise BenchUnavailable(f"the {mode} publisher did not match a subscriber on {endpoint}: {err.strip()[-300:]}")

    def go(self) -> None:
        self.proc.stdin.write("go\n")
        self.proc.stdin.flush()

    def times_ns(self, timeout_s: float) -> list[int]:
        try:
            out, err = self.proc.communicate(timeout=timeout_s)
        except subprocess.TimeoutExpired as exc:
            self.proc.kill()
            self.proc.communicate()
            raise BenchUnavailable(f"the publisher did not finish within {timeout_s:.0f} s") from exc
        if self.proc.returncode != 0:
            raise BenchUnavailable(f"the publisher exited {self.proc.returncode}: {err.strip()[-300:]}")
        return json.loads(out.strip().splitlines()[-1])["t_pub_ns"]

    def kill(self) -> None:
        if self.proc.poll() is None:
            self.proc.kill()
            self.proc.communicate()


def _publish_main(mode: str, endpoint: str, name: str) -> int:
    import zenoh

    from hil.zenoh_io import SetpointPublisher, session_config, wait_for_subscriber

    script = json.loads(sys.stdin.readline())
    if mode == "setpoint":
        sp = SetpointPublisher(name, (endpoint,))
        pub, session = sp.pub, sp.session
    else:
        session = zenoh.open(session_config(connect=(endpoint,)))
        pub = session.declare_publisher(name)
    try:
        if not wait_for_subscriber(pub, 5.0):
            print(f"no subscriber for {name} on {endpoint}", file=sys.stderr)
            return 1
        print("ready", flush=True)
        if sys.stdin.readline().strip() != "go":
            return 1
        times = []
        for gap_s, payload in script:
            # Relative gaps: a publisher that was itself held up does not catch up in a burst.
            time.sleep(gap_s)
            data = json.dumps(payload).encode()
            times.append(time.time_ns())
            pub.put(data)
        time.sleep(0.05)  # let the last sample leave before the session closes
        print(json.dumps({"t_pub_ns": times}), flush=True)
        return 0
    finally:
        pub.undeclare()
        session.close()


def _script(samples: int, start_s: float, seed: int, make) -> list:
    """[gap before it [s], payload]: ``start_s``, then gaps uniform in [10, 20] ms (a random
    phase to the loop's period)."""
    gaps = np.concatenate([[start_s], np.random.default_rng(seed).uniform(0.010, 0.020, samples - 1)])
    return [[float(g), make(i)] for i, g in enumerate(gaps)]


def _step_script(cfg, samples: int) -> list:
    """The setpoint-latency probe's script: X0 steps of X0_STEP_M along x and back."""
    a = [float(v) for v in cfg.controller.x0_m]
    b = [a[0] + X0_STEP_M] + a[1:]
    return _script(samples, 0.6, 1, lambda i: {"x0": b if i % 2 == 0 else a})


def zenoh_raw(parts: list[np.ndarray]) -> dict:
    """Raw Zenoh publish → subscriber latency [us] (``raw_latencies``): the parts measured before
    and after each round of the setpoint latency, pooled (the reference then spans the same
    stretch of time as the figure it is compared with, on a machine whose load comes and goes)."""
    lat = np.concatenate(parts)
    return {**_stats(lat), "samples": int(lat.size), "runs": len(parts),
            "method": "the setpoint probe's publisher, script and key, without the loop: a spin on the loop's "
                      "CPU polls the FIFO; latency = receive - publish time; half of each round's share measured "
                      "before that round's setpoint latency, half after, all pooled"}


def setpoint_floor(case: dict, stalls: dict, gaps: np.ndarray, raw_us: np.ndarray, period_ns: int) -> dict:
    """The setpoint latency's floor: :func:`ideal_setpoint_latency` of a loop with ``case``'s
    cycle p50 (the setpoint probe's model, 2-link) polling where that case's setpoints phase
    starts, on the stalls ``cpu_stalls`` measured, with raw Zenoh's measured delivery."""
    ph = case["phases"]
    poll_us = sum(ph[n]["p50_us"] for n in ("commands_sync", "sim", "receive_decode"))
    cycles = ideal_loop(gaps, stalls["t0_ns"], stalls["t_end_ns"], period_ns, int(case["cycle_p50_us"] * 1e3),
                        int(poll_us * 1e3))
    lat = ideal_setpoint_latency(cycles, raw_us)
    return {**_stats(lat), "samples": int(lat.size), "model": case["model"], "poll_us": poll_us,
            "cycle_us": case["cycle_p50_us"],
            "method": "publishes at uniform random times over the stall probe's span, each delivered after a raw "
                      "Zenoh latency drawn from the measured ones, taken by the first cycle of a jitter-free loop "
                      "(the 2-link case's cycle p50, polling where its setpoints phase starts) that polls after "
                      "it arrives, on the loop CPU's stalls; latency = that cycle's end - publish time"}


def raw_latencies(samples: int, cpu: int | None, dma_latency_us: int) -> np.ndarray:
    """Raw Zenoh, the setpoint path without the loop: the same publisher (another process,
    ``SetpointPublisher``, its own session, pinned off the loop's CPU) puts the same script (the
    same X0 steps, payloads and gaps) on the same key hil/<robot>/setpoint to a session here with
    the same config and FIFO as the service's; one thread pinned to the loop's CPU (Zenoh's threads
    moved off it, as the loop does) polls the FIFO in a spin and stamps each sample as it comes.
    One link keeps the order, so the i-th sample is the i-th put (each payload is checked)."""
    import zenoh

    from hil import rt
    from hil.zenoh_io import SETPOINT_FIFO, free_tcp_port, key, session_config

    cfg = model_config("2-link")  # only for the robot name and the script: no service here
    endpoint = f"tcp/127.0.0.1:{free_tcp_port()}"
    script = _step_script(cfg, samples)
    cpus = os.sched_getaffinity(0)
    session = zenoh.open(session_config(listen=(endpoint,)))
    pub = None
    try:
        sub = session.declare_subscriber(key(cfg.robot.name, "setpoint"), zenoh.handlers.FifoChannel(SETPOINT_FIFO))
        pub = Publisher("setpoint", endpoint, cfg.robot.name, script,
                        rt.other_cpus(cpu, cpus) if cpu is not None else None)
        got: list[tuple[int, object]] = []
        rt.apply(cpu, 0, False, None, dma_latency_us)
        try:
            pub.go()
            deadline = time.monotonic() + 2.0 * sum(g for g, _ in script) + 3.0
            clock, try_recv, append = time.time_ns, sub.try_recv, got.append
            while len(got) < samples and time.monotonic() < deadline:
                s = try_recv()
                if s is not None:
                    append((clock(), s))
        finally:
            rt.restore()
            os.sched_setaffinity(0, cpus)
        t_pub = pub.times_ns(10.0)
        payloads = [s.payload.to_bytes() for _, s in got]
        sub.undeclare()
    finally:
        if pub is not None:
            pub.kill()
        session.close()
    if len(got) != samples:
        raise BenchUnavailable(f"raw Zenoh: {len(got)} of {samples} samples arrived")
    for i, data in enumerate(payloads):
        if data != json.dumps(script[i][1]).encode():
            raise BenchUnavailable(f"raw Zenoh: sample {i} is {data!r}, {script[i][1]} was put")
    return np.array([(t - t_pub[i]) / 1e3 for i, (t, _) in enumerate(got)])


SUPERSEDED_MAX = 0.10  # of the setpoints published; more: the loop did not poll every period


def check_superseded(superseded: int, published: int) -> None:
    """Setpoints 10-20 ms apart are overtaken by the next one in the same poll only when the loop
    stopped polling for that long. Past SUPERSEDED_MAX of them, the loop was not running as a
    loop (stalled, or starved by another real-time thread on its CPU: once, all but one of 600
    came in one poll and the "p99" was one 77 s sample), so there is no latency figure."""
    if superseded > SUPERSEDED_MAX * published:
        raise BenchUnavailable(
            f"setpoint latency: {superseded} of {published} setpoints were overtaken by the next one "
            f"in the same poll (more than {SUPERSEDED_MAX:.0%}): the loop did not poll every period "
            "(stalled, or another real-time thread held its CPU); no latency figure from this run")


def setpoint_latency(samples: int, tmp: Path) -> dict:
    """Publish → first torque frame of the first cycle that takes the setpoint (2-link, 1 kHz,
    recorder on): the figures (:func:`setpoint_figures`) of one run (:func:`setpoint_run`)."""
    return setpoint_figures([setpoint_run(samples, tmp)])


def setpoint_run(samples: int, tmp: Path) -> dict:
    """One run of the setpoint-latency probe: ``samples`` X0 steps published from another process,
    each one's latency to the first torque frame of the first cycle that takes it (2-link, 1 kHz,
    recorder on), as arrays (``setpoint_figures`` makes the figures). A bus analyser (one more bus
    on the loop's in-process channel) stamps the frames; the loop's hook, every cycle after its
    torques are out, notes the cycle whose setpoint count went up: that cycle's torques are the
    first computed with the new target."""
    from drivers.inproc import InProcessBus
    from drivers.protocol import ID_SYNC
    from hil import rt
    from hil.service import Service

    cfg = model_config("2-link")
    script = _step_script(cfg, samples)
    cpus = os.sched_getaffinity(0)
    cpu = _loop_cpu(cfg)
    service = Service(cfg, tmp / "latency.mcap")
    tap = InProcessBus(channel=cfg.bus.channel)
    pub = None
    torque_ids = set(service.protocol.torque_ids())
    # (setpoints taken, target x0[0], t_sync_s, t_first_torque_s, frames of 3 cycles, SYNC - previous
    # cycle's SYNC [s], that cycle's setpoints phase [ns])
    hits: list[tuple] = []
    history: list[list] = [[], [], []]
    taken = [0]
    last_sync = [None]
    n_phases, i_setpoints = len(service.loop.PHASES), service.loop.PHASES.index("setpoints")

    def hook(loop) -> bool:
        t_sync = t_tq = None
        frames = []
        while True:
            m = tap.recv(0.0)
            if m is None:
                break
            if m.arbitration_id == ID_SYNC:
                t_sync = m.timestamp
            elif m.arbitration_id in torque_ids:
                t_tq = m.timestamp if t_tq is None else t_tq
                frames.append((m.arbitration_id, bytes(m.data)))
        history.pop(0)
        history.append(frames)
        n = loop.setpoints_accepted + loop.setpoints_rejected
        if n != taken[0]:
            gap = None if t_sync is None or last_sync[0] is None else t_sync - last_sync[0]
            ph = loop.phase_ns
            sp_ns = ph[len(ph) - n_phases + i_setpoints] if len(ph) >= n_phases else None
            hits.append((n - taken[0], float(loop.smoother.target.x0[0]), t_sync, t_tq, [list(h) for h in history],
                         gap, sp_ns))
            taken[0] = n
        if t_sync is not None:
            last_sync[0] = t_sync
        return n >= samples

    try:
        pub = Publisher("setpoint", cfg.zenoh.listen[0], cfg.robot.name, script,
                        rt.other_cpus(cpu, cpus) if cpu is not None else None)
        service.loop.startup()
        while tap.recv(0.0) is not None:
            pass
        pub.go()
        try:
            summary = service.loop.run(2.0 * sum(g for g, _ in script) + 1.0, hook=hook, hook_every=1)
        finally:
            os.sched_setaffinity(0, cpus)
        service.loop.shutdown()
        t_pub = pub.times_ns(10.0)
    finally:
        if pub is not None:
            pub.kill()
        tap.shutdown()
        service.close()
    for f in service.writer_counts.get("files", []):
        Path(f).unlink(missing_ok=True)
    if summary.setpoints_rejected:
        raise HilError(f"setpoint latency: {summary.setpoints_rejected} setpoints refused")
    if sum(h[0] for h in hits) != samples:
        raise BenchUnavailable(f"setpoint latency: the loop took {sum(h[0] for h in hits)} of {samples} setpoints")
    lat, wait, in_cycle, confirmed, superseded, i = [], [], [], 0, 0, -1
    gaps, taking = [], []
    proto = service.protocol
    for n, x, t_sync, t_tq, frames, gap, sp_ns in hits:
        # n > 1: setpoints that arrived in one poll; the earlier ones never reach a torque frame.
        i += n
        superseded += n - 1
        want = script[i][1]["x0"][0]
        if x != want or t_sync is None or t_tq is None:
            raise HilError(f"setpoint latency: sample {i}: the loop took x0 = {x}, {want} was published")
        lat.append((round(t_tq * 1e9) - t_pub[i]) / 1e3)
        wait.append((round(t_sync * 1e9) - t_pub[i]) / 1e3)
        in_cycle.append((t_tq - t_sync) * 1e6)
        gaps.append(math.nan if gap is None else gap * 1e6)  # None: the first cycle's (no previous SYNC)
        if sp_ns is not None:
            taking.append(sp_ns / 1e3)
        tau = [np.array([proto.decode(fid, d).signals["Torque"] for fid, d in sorted(h)]) for h in frames]
        if all(len(t) == proto.n_joints for t in tau):
            step, before = np.abs(tau[2] - tau[1]).max(), np.abs(tau[1] - tau[0]).max()
            confirmed += bool(step > 2.0 * before)
    check_superseded(superseded, samples)
    return {"lat": np.array(lat), "wait": np.array(wait), "in_cycle": np.array(in_cycle), "gaps": np.array(gaps),
            "taking": np.array(taking), "published": samples, "superseded": superseded,
            "confirmed": confirmed, "period_us": 1e6 / cfg.loop.rate_hz}


def setpoint_figures(runs: list[dict]) -> dict:
    """The setpoint latency's figures over one or more runs of :func:`setpoint_run`, their samples
    pooled."""
    cat = {k: np.concatenate([r[k] for r in runs]) for k in ("lat", "wait", "in_cycle", "gaps", "taking")}
    lat_a, period_us = cat["lat"], runs[0]["period_us"]
    # A sample whose cycle came more than 1.5 periods after the one before waited through a stall
    # or skipped slots of the loop (a slow cycle, the vCPU or another task holding the loop's CPU).
    after = np.nan_to_num(cat["gaps"], nan=0.0) > 1.5 * period_us
    tail = lat_a >= np.percentile(lat_a, 99)
    return {**_stats(lat_a), "samples": int(lat_a.size), "published": sum(r["published"] for r in runs),
            "superseded": sum(r["superseded"] for r in runs), "period_us": period_us, "runs": len(runs),
            **_stats(cat["wait"], "publish_to_sync_"), **_stats(cat["in_cycle"], "sync_to_torque_"),
            **(_stats(cat["taking"], "setpoints_phase_") if cat["taking"].size else {}),
            "after_stall": int(np.count_nonzero(after)),
            "tail_after_stall": int(np.count_nonzero(tail & after)), "tail": int(np.count_nonzero(tail)),
            "torque_step_confirmed": sum(r["confirmed"] for r in runs),
            "method": f"X0 steps of {X0_STEP_M * 1e3:g} mm from another process at random 10-20 ms gaps; "
                      "latency = first torque frame of the cycle that took the step (bus analyser time) "
                      "- publish time; superseded: steps overtaken by the next one in the same poll (never in a "
                      "torque frame, left out); torque_step_confirmed: samples whose torque changed by more "
                      "than twice the previous cycle's change; setpoints_phase: that cycle's setpoints phase (poll, "
                      "validate, take, smooth); after_stall: samples whose cycle came more than 1.5 periods after "
                      "the previous one (tail_after_stall: of the tail, latency >= p99)"}


def setpoint_rounds(rounds: int, samples: int, tmp: Path, cpu: int | None, dma_latency_us: int) -> tuple:
    """The setpoint-latency target in ``rounds`` rounds of ``samples / rounds`` setpoints, each
    between two halves of as many raw Zenoh samples (:func:`raw_latencies`), so that each round
    has its own reference measured around it. Like the compute target's rounds: one of this
    machine's slow spells decides one round, not the verdict, which is the median of the rounds'
    p99 against the median of their limits (raw Zenoh p99 + one period). Returns (the pooled
    figures, pooled raw Zenoh, the rounds, every raw Zenoh sample)."""
    runs, raw_parts, out = [], [], []
    for r in range(rounds):
        n = samples // rounds + (1 if r < samples % rounds else 0)
        before = raw_latencies(n // 2, cpu, dma_latency_us)
        run = setpoint_run(n, tmp)
        after = raw_latencies(n - n // 2, cpu, dma_latency_us)
        runs.append(run)
        raw_parts += [before, after]
        raw = np.concatenate([before, after])
        p99, raw_p99 = float(np.percentile(run["lat"], 99)), float(np.percentile(raw, 99))
        out.append({"samples": int(run["lat"].size), "p50_us": float(np.percentile(run["lat"], 50)), "p99_us": p99,
                    "raw_p50_us": float(np.percentile(raw, 50)), "raw_p99_us": raw_p99,
                    "limit_us": raw_p99 + run["period_us"]})
    rounds_fig = {"rounds": out, **_medians(out, ("p99_us", "limit_us", "raw_p99_us"))}
    return setpoint_figures(runs), zenoh_raw(raw_parts), rounds_fig, np.concatenate(raw_parts)


# --- profile ----------------------------------------------------------------------------------
def profile_cycle(model: str, cycles: int, tmp: Path) -> dict:
    """Where a cycle's time goes (recorder on): first ``cycles`` paced cycles with the staged
    put (``Recorder.staged_put``: header, copy into the ring) timed from outside (the record
    phase = completing the record in the loop + that put), then cProfile of as many back-to-back
    cycles; top 10 by own time, per cycle."""
    import cProfile
    import pstats

    from hil.service import Service
    from logs.recorder import HANDOFF_COMPILED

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
    root = str(Path(__file__).resolve().parents[1]) + "/"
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


# --- the whole bench --------------------------------------------------------------------------
def _progress(msg: str) -> None:
    print(f"hil bench: {msg}", file=sys.stderr, flush=True)


def _main_cases(r: dict) -> list[dict]:
    """The production cases: 1 kHz, classic frames, recorder on (one per model)."""
    return [c for c in r["loop"] if c["record"] and c["bus"] == "classic" and c["rate_hz_target"] == 1000.0]


def _section(report: Report, paths: list[str], fn, *args):
    """Run one measurement; on failure its figures are null, with the reason."""
    try:
        return fn(*args)
    except Exception as exc:  # noqa: BLE001 - reported in the JSON, exit status 1
        reason = f"{type(exc).__name__}: {exc}"
        for p in paths:
            report.missing(p, reason)
        _progress(f"{paths[0]}: {reason}")
        return None


def run_bench(plan: Plan, command: str = "hil bench") -> Report:
    """Every measurement, in order; ``command``: how it was started, for the report."""
    from control.bench import bench_laws
    from logs.bench import bench_handoff, bench_writer
    from drivers.codec import FRAMES_COMPILED
    from logs.recorder import HANDOFF_COMPILED

    report = Report()
    report.update(schema=SCHEMA, command=command, generated_unix_s=time.time(),
                  generated=time.strftime("%Y-%m-%d %H:%M:%S %Z"), plan=asdict(plan), machine=machine(),
                  compiled={"record_handoff": HANDOFF_COMPILED, "frame_codecs": FRAMES_COMPILED})
    ref_cfg = model_config(TARGET_MODEL)
    cpu = _loop_cpu(ref_cfg)
    lc = ref_cfg.loop
    period_ns = lc.period_ns
    with tempfile.TemporaryDirectory(prefix="hil-bench-") as d:
        tmp = Path(d)
        _progress(f"{plan.mode}: {plan.seconds:g} s per case; warm-up")
        run_loop_case("2-link", min(0.5, plan.seconds), tmp)

        want = set(plan.sections)
        ct = stall_gaps = None
        if "wake" in want:
            _progress("references: cyclictest, Python sleep and sleep+spin probes")
            ct = _section(report, ["cyclictest", "cyclictest_p99_us"], cyclictest, plan.seconds,
                          period_ns // 1000, cpu, lc.sched_fifo_priority, lc.cpu_dma_latency_us, tmp)
            report["cyclictest"] = ct
            report["cyclictest_p99_us"] = ct["p99_us"] if ct else None
            _progress("reference: the loop's CPU taken away (stall probe)")
            stalls, stall_gaps = cpu_stalls(plan.seconds, cpu, lc.sched_fifo_priority, lc.cpu_dma_latency_us)
            report["cpu_stalls"] = stalls
            report["python_probes"] = {
                "sleep": python_probe(plan.seconds, period_ns, 0, cpu, lc.cpu_dma_latency_us,
                                      lc.sched_fifo_priority),
                "sleep_spin": python_probe(plan.seconds, period_ns, int(lc.spin_us * 1e3), cpu,
                                           lc.cpu_dma_latency_us, lc.sched_fifo_priority),
            }

        cases = []
        if "loop" in want:
            for model in MODELS:
                for record in (True, False):
                    _progress(f"loop {model} 1 kHz, recorder {'on' if record else 'off'}")
                    cases.append(run_loop_case(model, plan.seconds, tmp, record=record))
            for model in plan.fd_models:
                _progress(f"loop {model} 1 kHz, CAN FD, recorder on")
                cases.append(run_loop_case(model, plan.seconds, tmp, fd=True, record=True))
            report["loop"] = cases
            production = _main_cases(report)  # 1 kHz, classic frames, recorder on
            t7 = next(c for c in production if c["model"] == TARGET_MODEL)
            if stall_gaps is not None:
                st = report["cpu_stalls"]
                for c in production:  # the floor under each model's misses, with its own cycle
                    missed, slots = ideal_loop_misses(stall_gaps, st["t0_ns"], st["t_end_ns"], period_ns,
                                                      int(c["cycle_p50_us"] * 1e3))
                    c["deadline_miss_floor"] = missed / slots
                report["deadline_miss_floor"] = t7["deadline_miss_floor"]
            if "wake" in want:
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
            _progress("reference: fixed work of the loop's kind, paced like the loop")
            report["paced_work"] = paced_work(plan.seconds, period_ns, int(lc.spin_us * 1e3), cpu,
                                              lc.sched_fifo_priority, lc.cpu_dma_latency_us, t7["compute_p50_us"])
            _progress(f"compute target: {plan.compute_rounds} rounds of the {TARGET_MODEL} loop and its reference")
            report["compute_rounds"] = compute_rounds(plan.compute_rounds, plan.compute_round_seconds, tmp, period_ns,
                                                      int(lc.spin_us * 1e3), cpu, lc.sched_fifo_priority,
                                                      lc.cpu_dma_latency_us)
            worst_rec = max(production, key=lambda c: c["record_handoff_p99_us"])
            report["record_handoff_p50_us"] = worst_rec["record_handoff_p50_us"]
            report["record_handoff_p99_us"] = worst_rec["record_handoff_p99_us"]
            report["record_handoff_model"] = worst_rec["model"]
            report["record_handoff_compiled"] = HANDOFF_COMPILED  # logs/_handoff.c built, or its Python twin

        if "recording" in want:
            _progress("recording: writer against the raw mcap writer")
            report["recording"] = {
                "per_model": [_recording_row(cases, m) for m in MODELS],
                "writer": bench_writer(plan.writer_cycles, tmp),
                "handoff_synthetic": bench_handoff(plan.handoff_seconds, tmp),
            }

        if "setpoint" in want:
            _progress(f"setpoint latency ({plan.latency_samples} samples) in {plan.setpoint_rounds} rounds, each "
                      "between two parts of raw Zenoh")
            got = _section(report, ["setpoint_latency", "setpoint_latency_p50_us", "setpoint_latency_p99_us",
                                    "setpoint_rounds", "zenoh_raw", "zenoh_raw_p50_us", "zenoh_raw_p99_us"],
                           setpoint_rounds, plan.setpoint_rounds, plan.latency_samples, tmp, cpu,
                           lc.cpu_dma_latency_us)
            sl, zr, rounds, raw_us = got if got is not None else (None, None, None, None)
            c2 = next((c for c in cases if c["model"] == "2-link" and c["record"] and c["bus"] == "classic"), None)
            if zr is not None and stall_gaps is not None and c2 is not None:
                report["setpoint_latency_floor"] = setpoint_floor(c2, report["cpu_stalls"], stall_gaps, raw_us,
                                                                  period_ns)
            report["setpoint_latency"] = sl
            report["setpoint_latency_p50_us"] = sl["p50_us"] if sl else None
            report["setpoint_latency_p99_us"] = sl["p99_us"] if sl else None
            report["setpoint_rounds"] = rounds
            report["zenoh_raw"] = zr
            report["zenoh_raw_p50_us"] = zr["p50_us"] if zr else None
            report["zenoh_raw_p99_us"] = zr["p99_us"] if zr else None

        if "scaling" in want:
            _progress("scaling: rate sweep")
            report["scaling"] = {"by_dof_and_frames": [_scaling_row(c) for c in cases if c["record"]],
                                 "rate_sweep": [_sweep(report, i, m, plan.sweep_seconds, tmp)
                                                for i, m in enumerate(plan.sweep_models)]}

        if "law" in want:
            _progress("law against bare Pinocchio")
            report["law_vs_pinocchio"] = bench_laws(plan.law_repeats)
        if "profile" in want:
            _progress("cProfile of the 7-DOF cycle")
            report["profile"] = {
                "phase_split": {c["model"]: c["phases"] for c in _main_cases(report)},
                "cprofile": profile_cycle(TARGET_MODEL, plan.profile_cycles, tmp),
            }
        if "flood" in want:
            _progress(f"flood: the operator side, quiet and under hil.flood ({plan.seconds:g} s each)")
            quiet = _section(report, ["flood.quiet"], flood_case, plan.seconds, False)
            setpoints = _section(report, ["flood.setpoints_only"], flood_case, plan.seconds, True, False)
            flooded = _section(report, ["flood.flooded"], flood_case, plan.seconds, True)
            report["flood"] = {"quiet": quiet, "setpoints_only": setpoints, "flooded": flooded,
                               "skipped_over_quiet": skipped_over_quiet(quiet, setpoints, flooded)}
        if "vcan" in want:
            from hil.bench_vcan import vcan_section

            report["vcan"] = _section(report, ["vcan"], vcan_section, plan.seconds,
                                      max(200, int(100 * plan.seconds)), _progress)
    report["machine"]["load_average_end"] = list(os.getloadavg())
    report["targets"] = targets(report)
    bad = unexplained(report)
    if bad:
        raise HilError("bench: figures without a value or a reason: " + "; ".join(bad))
    return report


def _recording_row(cases: list, model: str) -> dict:
    on = next(c for c in cases if c["model"] == model and c["record"] and c["bus"] == "classic")
    off = next(c for c in cases if c["model"] == model and not c["record"])
    return {"model": model, "cost_p50_us_with": on["cost_p50_us"], "cost_p99_us_with": on["cost_p99_us"],
            "cost_p50_us_without": off["cost_p50_us"], "cost_p99_us_without": off["cost_p99_us"],
            "cost_p50_us_added": on["cost_p50_us"] - off["cost_p50_us"],
            "record_handoff_p50_us": on["record_handoff_p50_us"], "record_handoff_p99_us": on["record_handoff_p99_us"],
            "deadline_miss_fraction_with": on["deadline_miss_fraction"],
            "deadline_miss_fraction_without": off["deadline_miss_fraction"], "dropped_records": on["dropped_records"]}


def _scaling_row(c: dict) -> dict:
    io = c["phases"]["receive_decode"]["p50_us"] + c["phases"]["encode_send"]["p50_us"]
    return {"model": c["model"], "dof": c["dof"], "bus": c["bus"], "frames_per_cycle": c["frames_per_cycle"],
            "compute_p50_us": c["compute_p50_us"], "compute_p99_us": c["compute_p99_us"],
            "law_p50_us": c["phases"]["law"]["p50_us"], "io_p50_us": io,
            "io_p50_us_per_frame": io / c["frames_per_cycle"], "sim_p50_us": c["sim_p50_us"]}


def _sweep(report: Report, index: int, model: str, seconds: float, tmp: Path) -> dict:
    """Rates upward until the loop saturates (more than half the slots missed); the highest rate
    that kept misses <= 0.1 %."""
    rows = []
    for rate in SWEEP_RATES_HZ:
        _progress(f"sweep {model} {rate} Hz")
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


def targets(report: dict) -> list[dict]:
    """Each target of the issue whose sections ran (``--only``), with its measured value,
    pass/fail, and the reference measured in the same run that it is read against (``reference``,
    a sentence)."""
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


# --- markdown ---------------------------------------------------------------------------------
def _f(v, nd: int = 1) -> str:
    if v is None:
        return "n/a"
    if isinstance(v, bool):
        return "yes" if v else "no"
    if isinstance(v, int):
        return str(v)
    return f"{v:.{nd}f}"


def _pp(d: dict, prefix: str = "", nd: int = 1) -> str:
    """'p50 / p99' of a figure dict."""
    return f"{_f(d.get(prefix + 'p50_us'), nd)} / {_f(d.get(prefix + 'p99_us'), nd)}"


def _table(head: list[str], rows: list[list]) -> list[str]:
    return ["| " + " | ".join(head) + " |", "|" + "|".join("---" for _ in head) + "|",
            *("| " + " | ".join(str(c) for c in row) + " |" for row in rows), ""]


def _md_head(r: dict) -> list[str]:
    m, p = r["machine"], r["plan"]
    load = lambda v: " ".join(f"{x:.2f}" for x in v)  # noqa: E731
    out = ["# `hil bench`: performance against references measured in the same run", "",
           f"Generated by `{r['command']}` on {r['generated']}: {p['mode']} mode, {p['seconds']:g} s per 1 kHz "
           "case (`--out FILE.md` writes this table and the JSON beside it, FILE.json). "
           "One run on one shared machine: read each figure against the reference measured beside it, not "
           "across machines. Definitions are in `hil/bench.py`."
           + ("" if "compiled" not in r else " Compiled parts: the record hand-off (`logs/_handoff.c`) "
              f"{'built' if r['compiled']['record_handoff'] else '**not built** (its Python twin ran)'}, the frame "
              "codecs (`drivers/_frames.c`) "
              f"{'built' if r['compiled']['frame_codecs'] else '**not built** (the loop-based reference codec ran)'}.")
           + ("" if tuple(p.get("sections", SECTIONS)) == tuple(SECTIONS) else
              f" Sections run (`--only`): {', '.join(p['sections'])}; only their targets are judged."),
           "", "## Machine", ""]
    out += _table(["CPU", "cores", "kernel", "clocksource / idle driver", "python", "load average: start → end"],
                  [[m["cpu_model"] + (" (virtual machine)" if m["virtualized"] else ""), m["cores"], m["kernel"],
                    f"{m['clocksource']} / {m['cpuidle_driver']}", m["python"],
                    f"{load(m['load_average_start'])} → {load(m.get('load_average_end', []))}"]])
    out += ["## Targets", ""]
    out += _table(["target", "case", "measured", "limit", "result", "reference in the same run"],
                  [[t["target"], t["case"], f"{_f(t['measured'], 4 if t['id'] == 'rate_7dof' else 1)} {t['unit']}",
                    _f(t["limit"], 4 if t["id"] == "rate_7dof" else 1),
                    {True: "pass", False: "**FAIL**"}.get(t["pass"], "not measured"), t["reference"]]
                   for t in r["targets"]])
    return out


def _md_loop(r: dict) -> list[str]:
    if "loop" not in r:
        return []
    out = ["## The loop at 1 kHz (in-process bus, lockstep sim, F/T)", "",
           "Misses = (overruns + skipped slots) / slots. Compute = wake-up to the last torque frame without the "
           "embedded sim's turn, which is shown apart. Times in µs. Steal: the time the host took the loop's "
           "virtual CPU away during the run (`/proc/stat`, 10 ms resolution).", ""]
    out += _table(["model", "bus", "recorder", "rate Hz", "misses (overruns + skipped)", "wake p50 / p99 / max",
                   "wake p99 / cyclictest p99", "compute p50 / p99", "sim p50 / p99", "record p50 / p99",
                   "frames / cycle", "steal ms"],
                  [[c["model"], c["bus"], _f(c["record"]), _f(c["rate_hz"]),
                    f"{c['deadline_miss_fraction']:.2%} ({c['deadline_misses']} + {c['skipped_periods']})",
                    f"{_pp(c, 'wake_')} / {_f(c['wake_max_us'], 0)}", _f(c.get("wake_p99_ratio"), 2),
                    _pp(c, "compute_"), _pp(c, "sim_"), _pp(c, "record_handoff_") if c["record"] else "-",
                    c["frames_per_cycle"], _f(c.get("steal_ms"), 0)] for c in r["loop"]])
    cr = r.get("compute_rounds")
    if cr:
        out += [f"**The compute target in rounds** (`compute_rounds`): the {cr['model']} loop, recorder on, "
                f"{cr['seconds']:g} s, then its reference (the stiffness law paced like the loop, as long as that "
                "round's compute p50) as long; judged on the median of the rounds' p99, so that one of the "
                "machine's slow spells (see the steal column) decides one round, not the verdict.", ""]
        out += _table(["round", "compute p50 / p99 µs", "misses", "steal ms", "reference p50 / p99 µs"],
                      [[i + 1, _pp(x, "compute_"), f"{x['deadline_miss_fraction']:.2%}", _f(x["steal_ms"], 0),
                        _pp(x, "reference_")] for i, x in enumerate(cr["rounds"])]
                      + [["median", _pp(cr, "compute_"), "", "", f"- / {_f(cr['reference_p99_us'])}"]])
    return out


def _md_wake(r: dict) -> list[str]:
    if "python_probes" not in r:
        return []
    ct, pp = r.get("cyclictest"), r["python_probes"]
    out = ["## Wake-up lateness: the loop against its references", "",
            f"Same period, as many periods, the loop's CPU and scheduling policy. Stalls: wake-ups later than "
            f"{STALL_US:g} µs.", ""]
    rows = [["cyclictest " + ct["policy"], *([_f(ct[k]) for k in ("p50_us", "p99_us")]), _f(ct["max_us"], 0),
             ct["stalls"], ct["cycles"]] if ct else
            ["cyclictest", "n/a", "n/a", "n/a", "n/a",
             next((e["reason"] for e in r["errors"] if e["figure"] == "cyclictest"), "")]]
    for name, probe in (("Python sleep probe (no work)", pp["sleep"]),
                        (f"Python sleep + {pp['sleep_spin']['spin_us']:g} µs spin probe (the loop's wait, no work)",
                         pp["sleep_spin"])):
        rows.append([name, _f(probe["p50_us"]), _f(probe["p99_us"]), _f(probe["max_us"], 0), probe["stalls"],
                     probe["cycles"]])
    rows += [[f"loop, {c['model']}", _f(c["wake_p50_us"]), _f(c["wake_p99_us"]), _f(c["wake_max_us"], 0),
              c["wake_stalls"], c["cycles"]] for c in (_main_cases(r) if "loop" in r else [])]
    out += _table(["", "p50 µs", "p99 µs", "max µs", "stalls", "cycles"], rows)
    st = r.get("cpu_stalls")
    if st:
        floors = [f"{c['model']} {c['deadline_miss_floor']:.2%} (the loop: {c['deadline_miss_fraction']:.2%})"
                  for c in (_main_cases(r) if "loop" in r else []) if "deadline_miss_floor" in c]
        out += [f"**The loop's CPU taken away** (`cpu_stalls`: a spin on the clock at the loop's CPU and "
                f"{st['policy']}, watching {st['watched_fraction']:.0%} of {st['seconds']:.1f} s): "
                f"{st['gaps']} gaps over {st['gap_us']:g} µs, {st['gaps_over_200_us']} over 200 µs, "
                f"{st['gaps_over_1000_us']} over 1 ms, the longest {st['max_us']:.0f} µs; {st['away_ms']:.0f} ms "
                f"away in all, of which the host's steal time on that CPU {_f(st['steal_ms'], 0)} ms."
                + (" A loop that needs each model's cycle p50 (with the sim) and has no jitter of its own, on "
                   "the loop's schedule, would miss on these stalls: " + "; ".join(floors) + "." if floors else ""),
                ""]
    return out


def _md_recording(r: dict) -> list[str]:
    if "recording" not in r:
        return []
    rec = r["recording"]
    w, hs = rec["writer"], rec["handoff_synthetic"]
    out = ["## Recording", "", "Loop cost per cycle = compute (without sim) + record hand-off; with the recorder "
           "and without, separate runs of the same model in this run.", ""]
    out += _table(["model", "with: p50 / p99 µs", "without: p50 / p99 µs", "added at p50 µs",
                   "hand-off p50 / p99 µs", "dropped records"],
                  [[x["model"], f"{_f(x['cost_p50_us_with'])} / {_f(x['cost_p99_us_with'])}",
                    f"{_f(x['cost_p50_us_without'])} / {_f(x['cost_p99_us_without'])}", _f(x["cost_p50_us_added"]),
                    _pp(x, "record_handoff_"), x["dropped_records"]] for x in rec["per_model"]])
    return out + [
        f"Writer (`logs.bench`, {w['cycles']} synthetic cycles): {w['writer_msgs_per_s']:,.0f} messages/s "
        f"({w['writer_cycles_per_s']:,.0f} cycles/s: {w['cpu_share_at_1khz']:.1%} of a CPU at 1 kHz) against the raw "
        f"mcap writer's {w['raw_mcap_msgs_per_s']:,.0f} messages/s on the same records: ratio "
        f"{w['ratio_writer_vs_raw']:.2f}. `Recorder.cycle` alone on synthetic records at 1 kHz: p50 "
        f"{hs['handoff_p50_us']:.1f} µs, p99 {hs['handoff_p99_us']:.1f} µs.", ""]


def _md_latency(r: dict) -> list[str]:
    if "setpoint_latency" not in r:
        return []
    sl, zr = r.get("setpoint_latency"), r.get("zenoh_raw")
    out, rows = ["## Setpoint latency", ""], []
    if sl:
        rows += [["publish → first torque frame (the loop, 2-link, 1 kHz)", _f(sl["p50_us"]), _f(sl["p99_us"]),
                  _f(sl["max_us"], 0), sl["samples"]],
                 ["… publish → SYNC of the cycle that takes it", _f(sl["publish_to_sync_p50_us"]),
                  _f(sl["publish_to_sync_p99_us"]), _f(sl["publish_to_sync_max_us"], 0), ""],
                 ["… that SYNC → its first torque frame", _f(sl["sync_to_torque_p50_us"]),
                  _f(sl["sync_to_torque_p99_us"]), _f(sl["sync_to_torque_max_us"], 0), ""]]
        if "setpoints_phase_p50_us" in sl:
            rows.append(["… … of which that cycle's setpoints phase (poll, validate, take, smooth; one that came "
                         "while the loop slept was validated and taken in the wait before the cycle)",
                         _f(sl["setpoints_phase_p50_us"]), _f(sl["setpoints_phase_p99_us"]),
                         _f(sl["setpoints_phase_max_us"], 0), ""])
    if zr:
        rows.append(["raw Zenoh publish → subscriber (same publisher, payloads and key; spin poll)",
                     _f(zr["p50_us"]), _f(zr["p99_us"]),
                     _f(zr["max_us"], 0), zr["samples"]])
    fl = r.get("setpoint_latency_floor")
    if fl:
        rows.append(["machine floor: a jitter-free loop with this cycle, on the loop CPU's stalls and raw Zenoh's "
                     "delivery (simulated)", _f(fl["p50_us"]), _f(fl["p99_us"]), _f(fl["max_us"], 0), fl["samples"]])
    out += _table(["", "p50 µs", "p99 µs", "max µs", "samples"], rows) if rows else []
    spr = r.get("setpoint_rounds")
    if spr:
        out += [f"**The target in rounds** (`setpoint_rounds`): {len(spr['rounds'])} rounds, each between two halves "
                "of as many raw Zenoh samples; the figures above pool them; the target is judged on the median of "
                "the rounds' p99 against the median of their limits.", ""]
        out += _table(["round", "samples", "latency p50 / p99 µs", "raw Zenoh p50 / p99 µs", "limit µs"],
                      [[i + 1, x["samples"], _pp(x), _pp(x, "raw_"), _f(x["limit_us"])]
                       for i, x in enumerate(spr["rounds"])]
                      + [["median", "", f"- / {_f(spr['p99_us'])}", f"- / {_f(spr['raw_p99_us'])}",
                          _f(spr["limit_us"])]])
    if sl:
        out += [f"Method: {sl['method']}; {sl['torque_step_confirmed']} of {sl['samples']} confirmed.", ""]
    out += [f"`{e['figure']}` not measured: {e['reason']}" for e in r["errors"]
            if e["figure"] in ("setpoint_latency", "zenoh_raw")]
    return out


def _md_scaling(r: dict) -> list[str]:
    if "scaling" not in r:
        return []
    sc = r["scaling"]
    out = ["## Scaling", "", "Compute (without sim) against DOF and frames per cycle, 1 kHz, recorder on; "
           "I/O = receive_decode + encode_send phases.", ""]
    out += _table(["model", "DOF", "bus", "frames / cycle", "compute p50 / p99 µs", "law p50 µs", "I/O p50 µs",
                   "I/O per frame µs", "sim p50 µs"],
                  [[x["model"], x["dof"], x["bus"], x["frames_per_cycle"], _pp(x, "compute_"), _f(x["law_p50_us"]),
                    _f(x["io_p50_us"]), _f(x["io_p50_us_per_frame"], 2), _f(x["sim_p50_us"])]
                   for x in sc["by_dof_and_frames"]])
    for s in sc["rate_sweep"]:
        best = f"{s['max_rate_hz']:g} Hz" if s["max_rate_hz"] is not None else "none of the rates swept"
        out += [f"Rate sweep, {s['model']}, recorder on, {s['seconds']:g} s a rate, upward until more than half "
                f"the slots miss. Highest rate with misses <= {MISS_LIMIT:.1%}: **{best}**.", ""]
        out += _table(["rate Hz", "achieved Hz", "misses", "wake p99 µs", "compute p99 µs", "cycle p99 µs (with sim)",
                       f"<= {MISS_LIMIT:.1%}"],
                      [[f"{x['rate_hz_target']:g}", _f(x["rate_hz"]), f"{x['deadline_miss_fraction']:.2%}",
                        _f(x["wake_p99_us"]), _f(x["compute_p99_us"]), _f(x["cycle_p99_us"]), _f(x["pass"])]
                       for x in s["rates"]])
    return out


def _md_law(r: dict) -> list[str]:
    if "law_vs_pinocchio" not in r:
        return []
    out = ["## The law against bare Pinocchio (`control.bench`)", ""]
    return out + _table(["model", "law", "median / p99 µs", "Pinocchio median µs", "ratio"],
                        [[mdl, law, f"{_f(v['median_us'])} / {_f(v['p99_us'])}", _f(v["pinocchio_median_us"], 2),
                          _f(v["ratio"], 1)] for mdl, laws in r["law_vs_pinocchio"].items()
                         for law, v in laws.items()])


def _md_vcan(r: dict) -> list[str]:
    if "vcan" not in r:
        return []
    from hil.bench_vcan import markdown as vcan_markdown

    return vcan_markdown(r["vcan"])


def _md_where(r: dict) -> list[str]:
    """For each missed target, where its time goes."""
    failed = {t["id"] for t in r["targets"] if t["pass"] is False}
    if not failed:
        return []
    # (--only: the loop's targets are there only with the loop's cases; their details need the
    # profile and wake sections, and are left out without them)
    t7 = next((c for c in _main_cases(r) if c["model"] == TARGET_MODEL), None) if "loop" in r else None
    prof = r.get("profile")
    out = ["## Where the time goes (missed: " + ", ".join(sorted(failed)) + ")", ""]
    if failed & {"rate_7dof", "wake_p99"} and t7 is not None:
        ct, probe = r.get("cyclictest"), r.get("python_probes", {}).get("sleep_spin", {"stalls": "n/a"})
        causes = ", ".join(f"{k} {v}" for k, v in t7["overrun_causes"].items() if v)
        out += [f"**Deadline misses, {TARGET_MODEL}**: {t7['deadline_misses']} overruns (largest "
                f"{t7['overrun_max_us']:.0f} µs) and {t7['skipped_periods']} slots skipped after them in "
                f"{t7['cycles']} cycles. Each overrun put on its largest part: {causes or 'none'}. "
                f"Wake-up stalls over {STALL_US:g} µs in the same duration: loop {t7['wake_stalls']}, the bare "
                f"sleep + spin probe {probe['stalls']}, cyclictest {ct['stalls'] if ct else 'n/a'}. The cycle "
                f"(with the sim) takes {_pp(t7, 'cycle_')} µs at p50 / p99 of the {1e6 / t7['rate_hz_target']:.0f} µs "
                "period. The host took the loop's CPU away for "
                f"{_f(t7.get('steal_ms'), 0)} ms of the run (steal time)."
                + ("" if "deadline_miss_floor" not in t7 else
                   f" On the CPU's stalls measured by `cpu_stalls` in this run, a loop with this cycle and no "
                   f"jitter of its own would miss {t7['deadline_miss_floor']:.2%} of its slots: the target "
                   f"({MISS_LIMIT:.1%}) is {'below' if t7['deadline_miss_floor'] > MISS_LIMIT else 'above'} "
                   "what this machine allows any loop with this cycle."), ""]
    pw = r.get("paced_work")
    if "compute_7dof" in failed and pw and t7 is not None:
        out += [f"**Compute, {TARGET_MODEL}**: p50 / p99 {_pp(t7, 'compute_')} µs, p99 / p50 "
                f"{t7['compute_p99_us'] / t7['compute_p50_us']:.2f}. The same kind of work with no variation of its "
                f"own (the stiffness law on one state, {pw['law_calls']} calls, p50 {pw['p50_us']:.1f} µs) run once a "
                f"period on the loop's CPU and policy took p99 {pw['p99_us']:.1f} µs, p99 / p50 "
                f"{pw['p99_over_p50']:.2f}: the machine's share of the tail. At that ratio, p99 <= "
                f"{TARGETS['compute_7dof'][1]:.0f} µs needs a compute p50 of about "
                f"{TARGETS['compute_7dof'][1] / pw['p99_over_p50']:.0f} µs.", ""]
    if failed & {"compute_7dof", "rate_7dof", "record_handoff"} and prof:
        split = prof["phase_split"]
        out += ["**Phase split of the 1 kHz cycle**, recorder on, p50 / p99 µs (the controller's compute is every "
                "phase but `sim`; `record`, the hand-off alone, comes after the torques are out):", ""]
        out += _table(["phase", *split], [[n, *(_pp(split[m][n]) for m in split)] for n in next(iter(split.values()))])
    if "record_handoff" in failed and prof:
        rp = prof["cprofile"]["record_phase"]
        out += [f"**Record hand-off, {prof['cprofile']['model']}**: the `record` phase, {_pp(rp)} µs at p50 / p99, is "
                f"the staged put (`Recorder.staged_put`, {'compiled' if rp.get('compiled') else 'Python'}: the "
                f"header packed and the record with its frames copied into the shared-memory ring the writer process "
                f"reads; no system call), {_pp(rp, 'staged_put_')} µs, plus about {rp['filling_p50_us']:.1f} µs at "
                "p50 around it: completing the record (the setpoint's values when they change, the limited "
                "torque) and the put's arguments (the values are written into the cycle record as the cycle "
                "runs, `logs.schema.CycleBuffer`; `ControlLoop._pack_values` packs them only on its fallback "
                "path).", ""]
    if "setpoint_latency" in failed and r.get("setpoint_latency"):
        sl = r["setpoint_latency"]
        c2 = next((c for c in _main_cases(r) if c["model"] == "2-link"), None) if "loop" in r else None
        zr = r.get("zenoh_raw") or {}
        out += [f"**Setpoint latency** ({_pp(sl)} µs at p50 / p99; raw Zenoh {_pp(zr)} µs): publish → SYNC of the "
                f"cycle that takes it {_pp(sl, 'publish_to_sync_')} µs (Zenoh, then waiting for the next poll, in "
                "the wait's spin before a cycle or in the cycle after its replies, and for that cycle: half a "
                "period on average, a whole one at worst, more after a stall of the loop or of Zenoh's threads), then SYNC → first torque frame {_pp(sl, 'sync_to_torque_')} µs"
                + (f", of which that cycle's setpoints phase (poll, validate, take, smooth) "
                   f"{_pp(sl, 'setpoints_phase_')} µs" if "setpoints_phase_p50_us" in sl else "")
                + (f" and the embedded sim's turn {_pp(c2, 'sim_')} µs" if c2 else "")
                + f". {sl['after_stall']} of {sl['samples']} samples were taken by a cycle that came more than 1.5 "
                f"periods after the one before (the loop stalled or skipped slots while they waited), "
                f"{sl['tail_after_stall']} of the {sl['tail']} at or above p99."
                + (f" {sl['superseded']} of {sl['published']} steps arrived together with the next one (a stall "
                   "longer than 10 ms) and never reached a torque frame." if sl["superseded"] else "")
                + ("" if "setpoint_latency_floor" not in r else
                   f" A loop with the same cycle and no jitter of its own, on the stalls `cpu_stalls` measured on "
                   f"the loop's CPU in this run and with raw Zenoh's measured delivery, would have p50 / p99 "
                   f"{_pp(r['setpoint_latency_floor'])} µs (simulated; the limit is "
                   f"{next(t['limit'] for t in r['targets'] if t['id'] == 'setpoint_latency'):.1f} µs)."), ""]
    if failed & {"compute_7dof", "rate_7dof"} and prof:
        cp = prof["cprofile"]
        out += [f"**cProfile** of {cp['cycles']} back-to-back {cp['model']} cycles, recorder on (sim included; "
                f"{cp['profiled_cycle_us']:.0f} µs a cycle under the profiler, which inflates small calls), top 10 "
                "by own time:", ""]
        out += _table(["function", "calls / cycle", "own µs / cycle", "cumulative µs / cycle",
                       "called from (calls / cycle)"],
                      [[f"`{x['function']}`", _f(x["calls_per_cycle"], 1), _f(x["own_us_per_cycle"]),
                        _f(x["cumulative_us_per_cycle"]), x["called_from"]] for x in cp["top10"]])
    return out


def _md_flood(r: dict) -> list[str]:
    f = r.get("flood")
    if not f:
        return []
    rows = []
    for name, c in (("quiet", f.get("quiet")), ("hil.flood, setpoints alone", f.get("setpoints_only")),
                    ("hil.flood, setpoints and commands", f.get("flooded"))):
        if c is None:
            rows.append([name] + ["-"] * 8)
            continue
        rows.append([name, str(c["cycles"]), str(c["deadline_misses"]), str(c["skipped_periods"]),
                     _f(c["schedule_gap_max_ms"]),
                     f"{_f(c['operator_in_cycle_p50_us'])} / {_f(c['operator_in_cycle_p99_us'])} / "
                     f"{_f(c['operator_in_cycle_max_us'])}",
                     f"{_f(c['operator_in_wait_p99_us'])} / {_f(c['operator_in_wait_max_us'])}",
                     f"{c['setpoints_accepted']} / {c['setpoints_rejected']} / {c['setpoints_superseded']}",
                     f"{c['commands_run']} / {c['commands_refused']}"])
    out = ["## The operator side under a flood", "",
           "The 2-link loop at 1 kHz as `hil run` runs it, quiet and while another process (`hil.flood`) sends "
           "setpoints (every other one 60 kB, refused) as fast as it can, alone (issue 23's flood) and with "
           "commands. Operator time: commands, setpoint polls and verdicts, their records, per cycle [µs].", ""]
    out += _table(["run", "cycles", "misses", "skipped", "longest gap [ms]", "operator in cycle p50/p99/max",
                   "in the wait p99/max", "setpoints acc/ref/superseded", "commands run/refused"], rows)
    ratios = f.get("skipped_over_quiet") or [None, None]
    for (name, key), ratio in zip((("setpoints alone", "setpoints_only"), ("with commands", "flooded")), ratios):
        if ratio is not None:
            out += [f"Periods skipped a cycle ({name}) over the quiet run's: {ratio:.2f} (at most 1: none "
                    "beyond the machine's own).", ""]
        fl = f.get(key)
        if fl and fl.get("sent"):
            sent = fl["sent"]
            out += [f"Sent in {sent['seconds']:g} s ({name}): {sent['setpoints']} setpoints "
                    f"({sent['bytes'] / 1e6:.0f} MB), {sent['commands']} commands.", ""]
    return out + [""]


def markdown(r: dict) -> str:
    out = (_md_head(r) + _md_loop(r) + _md_wake(r) + _md_recording(r) + _md_latency(r) + _md_scaling(r)
           + _md_law(r) + _md_flood(r) + _md_vcan(r) + _md_where(r))
    if r["errors"]:
        out += ["## Figures without a value", ""]
        out += _table(["figure", "kind", "reason"], [[f"`{e['figure']}`", e["kind"], e["reason"]] for e in r["errors"]])
    return "\n".join(out)


# --- command line -----------------------------------------------------------------------------
def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--quick", action="store_true", help="a few seconds a case (under a minute in all)")
    p.add_argument("--json", action="store_true", help="print the JSON instead of the markdown report")
    p.add_argument("--out", metavar="FILE", help="FILE.md: write the markdown and FILE.json beside it; "
                   "FILE.json: the JSON only (docs: hil bench --out docs/bench.md)")
    p.add_argument("--seconds", type=float, default=None,
                   help="seconds per 1 kHz case (default 3 with --quick, 10 otherwise); scales the rest")
    p.add_argument("--instructions", action="store_true",
                   help="instead of times: instructions a warm cycle under valgrind's callgrind (7-DOF with "
                        "the recorder on and off, 2-link), each the difference of two runs "
                        "(hil/bench_instructions.py; ~6 min)")
    p.add_argument("--only", metavar="SECTION[,SECTION]", default=None,
                   help="run only these sections: " + ", ".join(SECTIONS) + " (recording, scaling and "
                   "profile run the loop cases too); only their targets are judged")


def _cmd(args) -> int:
    out = Path(args.out) if args.out else None
    if out is not None and out.suffix not in (".md", ".json"):
        raise HilError(f"--out {args.out}: give a .md file (markdown + JSON beside it) or a .json file")
    if args.instructions:
        if args.quick or args.seconds is not None or args.only is not None:
            raise HilError("--instructions counts instructions, not time: it takes no --quick, --seconds or --only")
        from hil.bench_instructions import main_instructions

        return main_instructions(out, args.json)
    plan = make_plan(args.quick, args.seconds, args.only)  # a bad --seconds or --only fails before any work
    command = " ".join(["hil bench"] + (["--quick"] if args.quick else [])
                       + ([f"--seconds {args.seconds:g}"] if args.seconds is not None else [])
                       + ([f"--only {','.join(plan.sections)}"] if args.only is not None else [])
                       + ([f"--out {args.out}"] if args.out else []))
    report = run_bench(plan, command)
    text = json.dumps(report, indent=2, allow_nan=False) + "\n"
    if out is not None:
        out.parent.mkdir(parents=True, exist_ok=True)
        out.with_suffix(".json").write_text(text)
        if out.suffix == ".md":
            out.write_text(markdown(report) + "\n")
    print(text if args.json else markdown(report))
    return 1 if report.not_measured() else 0


def register(subparsers) -> None:
    """Add ``bench`` to ``hil``'s sub-parsers."""
    p = subparsers.add_parser("bench", help="performance figures against references measured in the same run",
                              description=__doc__.split("\n\n")[0])
    add_arguments(p)
    p.set_defaults(func=_cmd)


def main(argv=None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    if argv[:1] == ["_publish"]:
        return _publish_main(*argv[1:4])
    p = argparse.ArgumentParser(prog="hil bench", description=__doc__.split("\n\n")[0])
    add_arguments(p)
    args = p.parse_args(argv)
    try:
        return _cmd(args)
    except HilError as exc:
        print(f"hil bench: error: {exc}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    raise SystemExit(main())
