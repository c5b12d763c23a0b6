"""``hil demo``: the whole loop on the embedded default, pushing against a wall.

The sim target runs in-process on the virtual bus; a second, separate Zenoh session publishes
the scripted task: approach the wall in free space, press X0 5 cm into it with K = 300 N/m,
double the stiffness part-way, and send one invalid setpoint that must be refused. Every cycle
goes to MCAP; afterwards the file is read back to measure the rendered stiffness: at rest in
contact, the wall's force on the end-point must balance K (X0 − X).

Durations (``DURATION_RANGE_S``): the script's times scale with the duration, the arm's motion
does not. X0 moves at most ``max_x0_speed_m_s`` (0.5 m/s), so the arm first touches the wall
about 0.2 d + 0.33 s after the start (measured: 0.61 s at d = 1.5 s, 0.72 s at d = 2 s), and the
K = 300 N/m phase is measured from 0.42 d: from d = 2 s on the arm has rested in contact for
0.1 s when the window opens (force error 0.1 %; at d = 1.5 s it has only just arrived, 3 %; at
d = 1 s it has not, and there is nothing to measure). The perturbation scenario's pulses last
0.1 d; from d = 1 s the estimates are within ~2 % (at 0.3 s, ~15 %). At most 600 s: the run is
read back whole afterwards (a cycle record is ~6 kB decoded), which is a demo, not a soak test;
for long runs use ``hil run`` with a config. A phase whose window the arm did not spend in
contact is reported as such (``contact``: false), never as a measured stiffness.
"""
from __future__ import annotations

import dataclasses
import json
import math
import os
import subprocess
import sys
from datetime import datetime
from pathlib import Path


from control.laws import Law
from hil import rt
from hil.config import Config, embedded_default, shipped_config
from hil.errors import HilError, LogError
from hil.service import Service, write_json
from hil.zenoh_io import free_tcp_port
from hil.demo_analysis import analyse, cycle_series, has_ft, plot

WALL_DEPTH_M = 0.05  # how far X0 is pressed past the wall


def script(cfg: Config, duration_s: float) -> list[tuple[float, dict, str]]:
    """(time from loop start [s], setpoint, what it does)."""
    wall = cfg.sim.wall_x_m
    y = 0.40
    d = duration_s
    return [
        (0.0, {"x0": [wall - 0.10, y], "K": 300.0, "B": 30.0}, "free space, 10 cm before the wall"),
        (0.2 * d, {"x0": [wall + WALL_DEPTH_M, y]}, "press X0 5 cm into the wall, K = 300 N/m"),
        (0.55 * d, {"K": 600.0}, "double the stiffness to K = 600 N/m"),
        (0.75 * d, {"K": [[600.0, 50.0], [0.0, 600.0]]}, "an invalid, non-symmetric K: must be refused"),
    ]


# The embedded twin of each drive protocol (hil/configs): the same 2-link arm, wall and script.
PROTOCOL_CONFIGS = {"hil": "embedded-sim.toml", "mit": "mit-2link-embedded.toml",
                    "odrive": "odrive-2link-embedded.toml", "cia402": "cia402-2link-embedded.toml",
                    "moteus": "moteus-2link-embedded.toml"}
PROTOCOL_TITLES = {"hil": "hil-arm drives", "mit": "AK motors in MIT mode", "odrive": "ODrives (CANSimple)",
                   "cia402": "CiA 402 drives (CST)", "moteus": "moteus servos (CAN FD)"}
SCENARIOS = ("wall", "perturbation")
# --ft: the F/T sensor of the demo's arm. "hil": the hil-arm drives' own sensor, on their bus
# (--protocol hil); "rft": a Robotous RFT (drivers/rft.py), the sensor of every [[joint]] twin's
# config ([ft]: MIT mode and ODrive on a bus of its own, CiA 402 on the elbow's bus, moteus on a
# classic bus of its own, where each bus budget has room).
FT_SENSORS = ("hil", "rft")
DEFAULT_FT = {"hil": "hil", "mit": "rft", "odrive": "rft", "cia402": "rft", "moteus": "rft"}
PUSH_N = 8.0  # the perturbation scenario's pulses [N]
# Allowed --duration per scenario [s] (why: the module docstring).
DURATION_RANGE_S = {"wall": (2.0, 600.0), "perturbation": (1.0, 600.0)}
# The loop kept the designed schedule unless it ran slower than this share of the configured rate,
# or skipped more than this share of its period slots.
MIN_RATE_SHARE = 0.9
MAX_SKIPPED_SHARE = 0.01


def check_duration(duration_s, scenario: str = "wall") -> float:
    """The duration, if finite and within ``DURATION_RANGE_S[scenario]``; else a ValueError naming
    the range (inf, nan, 0, negative, too short for the scenario to reach its phases, too long)."""
    lo, hi = DURATION_RANGE_S[scenario]
    try:
        d = float(duration_s)
    except (TypeError, ValueError):
        d = math.nan
    if not (math.isfinite(d) and lo <= d <= hi):
        why = ("the arm reaches the wall and rests there in both stiffness phases" if scenario == "wall"
               else "the pulses are long enough to identify K, B, M within a few %")
        raise ValueError(f"--duration {duration_s}: must be a finite number of seconds in {lo:g}..{hi:g} "
                         f"for the {scenario} scenario (from {lo:g} s {why}; at most {hi:g} s, a demo: "
                         "use `hil run` for long runs)")
    return d


def timing_warning(rate_hz: float, configured_hz: float, cycles: int, skipped: int) -> str | None:
    """A sentence when the loop did not keep its schedule (an overloaded machine), else None."""
    slots = cycles + skipped
    why = []
    if configured_hz > 0 and rate_hz < MIN_RATE_SHARE * configured_hz:
        why.append(f"the loop ran at {rate_hz:.1f} Hz where {configured_hz:g} Hz is configured")
    if slots > 0 and skipped > MAX_SKIPPED_SHARE * slots:
        why.append(f"{skipped} of {slots} period slots were skipped ({100.0 * skipped / slots:.1f} %, "
                   f"more than {100 * MAX_SKIPPED_SHARE:g} %)")
    if not why:
        return None
    return ("; ".join(why) + ": the machine did not keep the loop's schedule (overloaded?), so the results "
            "are not those of the designed experiment; run it again on an idle machine")


def prepare_out(out_dir) -> Path:
    """The output folder, created; refused (HilError) when it is a file, cannot be created or
    written, or already holds a run (nothing recorded is ever overwritten)."""
    if out_dir is None:
        base = Path("runs") / datetime.now().strftime("demo-%Y%m%d-%H%M%S")
        out, i = base, 2
        while out.exists():  # two demos in the same second
            out, i = base.with_name(f"{base.name}-{i}"), i + 1
    else:
        out = Path(out_dir)
        if out.exists() and not out.is_dir():
            raise HilError(f"--out {out}: exists and is not a folder; give a folder (new, or one "
                           "without a run.mcap in it)")
        if (out / "run.mcap").exists():
            raise HilError(f"--out {out}: already holds a run ({out / 'run.mcap'}); give a new folder "
                           "or move that run away (nothing was overwritten)")
    try:
        out.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise HilError(f"--out {out}: cannot create the folder ({exc.strerror or exc})") from None
    if not os.access(out, os.W_OK | os.X_OK):
        raise HilError(f"--out {out}: the folder is not writable")
    return out


def perturbation_setup(cfg: Config, duration_s: float, law: str):
    """Free space (no wall); known force pulses along x then y, in the sim's (lockstep) time.

    Each pulse starts and ends a thousandth of a period before a period boundary: the plant's
    clock is a sum of periods, a few ulp off the boundary, and a pulse edge on the boundary itself
    may fall either side of it, so that the force acts over part of a period (its first
    sub-step, or all but it) while the F/T sample says the whole. Just before the boundary,
    every sub-step of a period and the sample at its start agree: the force is held over whole
    periods, as ``hil identify`` models it."""
    d = duration_s
    period = 1.0 / cfg.loop.rate_hz

    def edge(t: float) -> float:
        return round(t / period) * period - 1e-3 * period

    def pulse(start: float, length: float, fx: float, fy: float):
        return (edge(start), round(length / period) * period, fx, fy, 0.0)

    pulses = (pulse(0.25 * d, 0.1 * d, PUSH_N, 0.0), pulse(0.55 * d, 0.1 * d, 0.0, PUSH_N),
              pulse(0.8 * d, 0.08 * d, -PUSH_N, -PUSH_N))
    cfg = dataclasses.replace(cfg, sim=dataclasses.replace(cfg.sim, wall_x_m=None, pulses=pulses))
    steps = [(0.0, {"x0": [0.45, 0.40], "K": 300.0, "B": 25.0, "M": 1.5, "law": law},
              f"hold X0 in free space, K = 300 N/m, B = 25 N s/m, law {law}")]
    return cfg, steps


def _off_loop_cpu() -> None:
    """In the child before exec: keep the publisher off the CPU the loop will be pinned to."""
    cpu = rt.loop_cpu(None)
    if cpu is not None:
        os.sched_setaffinity(0, rt.other_cpus(cpu, os.sched_getaffinity(0)))


def start_publisher(endpoint: str, robot: str, steps) -> subprocess.Popen:
    """The setpoint application, in its own process; returns once it is connected and matched."""
    proc = subprocess.Popen([sys.executable, "-m", "hil.demo_publisher", endpoint, robot],
                            stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True,
                            preexec_fn=_off_loop_cpu)
    proc.stdin.write(json.dumps([[t, sp] for t, sp, _ in steps]) + "\n")
    proc.stdin.flush()
    line = proc.stdout.readline().strip()
    if line != "ready":
        proc.kill()
        raise HilError(f"the demo's setpoint publisher did not connect to {endpoint} "
                           f"(exit {proc.wait()})")
    return proc


def check_ft(ft: str | None, protocol: str) -> str:
    """The F/T sensor for ``protocol``: ``ft``, or the protocol's own (DEFAULT_FT) when None; a
    ValueError naming what each protocol can carry otherwise."""
    if ft is None:
        return DEFAULT_FT[protocol]
    if ft not in FT_SENSORS:
        raise ValueError(f"--ft {ft!r}: allowed are {list(FT_SENSORS)}")
    if ft == "hil" and protocol != "hil":
        raise ValueError(f"--ft hil --protocol {protocol}: the hil-arm F/T sensor answers on the hil-arm drives' "
                         f"bus, with --protocol hil only; an arm on {PROTOCOL_TITLES[protocol]} carries the "
                         "Robotous RFT (--ft rft, its default)")
    if ft == "rft" and protocol == "hil":
        raise ValueError("--ft rft --protocol hil: an arm on hil-arm drives reads its F/T sensor in the hil-arm "
                         "replies and cannot take a Robotous RFT on its bus (hil.config refuses [ft] without "
                         "[[joint]] drives); the RFT rides with --protocol mit, odrive, cia402 or moteus")
    return ft


def demo_config(protocol: str, ft: str) -> tuple:
    """The demo's config of ``protocol`` (the embedded default, or the shipped [[joint]] twin's) on
    a free loopback port and its own channel names (the in-process buses of two demos at once
    never meet); (config, its Zenoh endpoint)."""
    base = embedded_default() if protocol == "hil" else shipped_config(PROTOCOL_CONFIGS[protocol])
    if (ft == "rft") != (str(base.ft.device) == "rft"):  # (a shipped config changed under the table above)
        raise HilError(f"{PROTOCOL_CONFIGS[protocol]}: its [ft] device is {base.ft.device!r}, not the {ft!r} "
                       "sensor --ft asked for")
    port = free_tcp_port()
    endpoint = f"tcp/127.0.0.1:{port}"
    cfg = dataclasses.replace(
        base,
        zenoh=dataclasses.replace(base.zenoh, listen=(endpoint,), connect=()),
        bus=dataclasses.replace(base.bus, channel=f"hil-demo-{port}"),
        joints=tuple(dataclasses.replace(j, channel=f"{j.channel}-{port}") for j in base.joints),
        ft=base.ft if str(base.ft.device) == "none" else dataclasses.replace(base.ft,
                                                                             channel=f"{base.ft.channel}-{port}"),
    )
    return cfg, endpoint


def _run(cfg, mcap_path: Path, endpoint: str, steps: list, duration_s: float) -> tuple:
    """The service for ``duration_s``, the publisher's script starting once the drives are
    enabled; (the loop's summary, the writer's counts)."""
    with Service(cfg, mcap_path) as service:
        publisher = None

        def go() -> None:  # the drives are enabled: the publisher's script starts
            publisher.stdin.write("go\n")
            publisher.stdin.flush()

        try:
            publisher = start_publisher(endpoint, cfg.robot.name, steps)
            summary = service.run(duration_s, ready=go)
        finally:
            if publisher is not None:
                try:
                    publisher.communicate(timeout=5.0)
                except subprocess.TimeoutExpired:
                    publisher.kill()
                    publisher.wait()
    return summary, service.writer_counts or {}


def _run_figures(summary, counts: dict, cfg, duration_s: float, warning: str | None) -> dict:
    """The report's figures of the run itself: rate, timing, records, frames, setpoints."""
    return {
        "cycles": summary.cycles,
        "rate_hz": summary.rate_hz,
        "configured_rate_hz": cfg.loop.rate_hz,
        "duration_s": duration_s,
        "timing_ok": warning is None,
        "timing_warning": warning,
        "deadline_misses": summary.deadline_misses,
        "overrun_max_us": summary.overrun_max_us,
        "skipped_periods": summary.skipped_periods,
        "schedule_slips": summary.schedule_slips,
        "schedule_gap_max_ms": summary.schedule_gap_max_ms,
        "wake_late_p99_us": summary.wake_late_p99_us,
        "compute_p50_us": summary.compute_p50_us,
        "compute_p99_us": summary.compute_p99_us,
        "records": counts.get("cycles", 0),
        "dropped_records": summary.dropped_records,
        "can_frames_logged": counts.get("frames", 0),
        "rejected_frames": summary.rejected_frames,
        "missing_frames": summary.missing_frames,
        "setpoints_accepted": summary.setpoints_accepted,
        "setpoints_rejected": summary.setpoints_rejected,
    }


def run_demo(duration_s: float = 3.0, out_dir: Path | None = None, make_plot: bool = True,
             scenario: str = "wall", law: str = "stiffness", protocol: str = "hil", ft: str | None = None) -> dict:
    if scenario not in SCENARIOS:
        raise ValueError(f"--scenario {scenario!r}: allowed are {list(SCENARIOS)}")
    if law not in Law.labels():
        raise ValueError(f"--law {law!r}: allowed are {list(Law.labels())}")
    if protocol not in PROTOCOL_CONFIGS:
        raise ValueError(f"--protocol {protocol!r}: allowed are {list(PROTOCOL_CONFIGS)}")
    ft = check_ft(ft, protocol)
    duration_s = check_duration(duration_s, scenario)
    cfg, endpoint = demo_config(protocol, ft)
    out = prepare_out(out_dir)
    mcap_path = out / "run.mcap"
    if scenario == "perturbation":
        cfg, steps = perturbation_setup(cfg, duration_s, law)
    else:
        steps = script(cfg, duration_s)
        if law != Law.STIFFNESS.label:
            steps[0][1]["law"] = law
    summary, counts = _run(cfg, mcap_path, endpoint, steps, duration_s)
    identification = identification_error = None
    if scenario == "perturbation":
        from hil.controller import recorded_model
        from logs.identify import identify

        try:
            identification = identify(mcap_path, force_source="perturbation", arm_model=recorded_model)
        except LogError as exc:  # the run is recorded; say why there is no estimate
            identification_error = str(exc)
        result = {"phases": [], "max_contact_force_n": 0.0,
                  "series": cycle_series(mcap_path, None if has_ft(cfg) else cfg)}
    else:
        result = analyse(mcap_path, cfg, duration_s)
    series = result.pop("series")
    files = {"mcap": str(mcap_path)}
    if make_plot:
        plot(series, cfg, out / "demo.png")
        files["plot"] = str(out / "demo.png")
    warning = timing_warning(summary.rate_hz, cfg.loop.rate_hz, summary.cycles, summary.skipped_periods)
    report = {
        **_run_figures(summary, counts, cfg, duration_s, warning),
        "max_contact_force_n": result["max_contact_force_n"],
        "phases": result["phases"],
        "scenario": scenario,
        "law": law,
        "protocol": protocol,
        "ft": ft,
        "contact_force_from": ("the F/T sensor (hil-arm's)" if not cfg.joints else
                               f"the F/T sensor ({cfg.ft.device} on {cfg.ft.channel})") if has_ft(cfg) else
        "the wall's law at the recorded end-point (the arm has no F/T sensor)",
        "buses": sorted({j.channel for j in cfg.joints}) or [cfg.bus.channel],
        "identification": None if identification is None else {
            "axes": identification["axes"], "force_source": identification["force_source"],
            "warnings": identification.get("warnings", [])},
        "identification_error": identification_error,
        "script": [{"t_s": t, "setpoint": sp, "what": what} for t, sp, what in steps],
        "mcap": str(mcap_path),
        "files": files,
    }
    write_json(out / "summary.json", report)
    files["summary"] = str(out / "summary.json")
    return report


def format_report(r: dict) -> str:
    title = ("hil demo: planar 2-link arm, wall at x = 0.6 m" if r.get("scenario", "wall") == "wall"
             else "hil demo: planar 2-link arm, known force pulses in free space")
    lines = [
        f"{title}, law {r.get('law', 'stiffness')}, {PROTOCOL_TITLES[r.get('protocol', 'hil')]}",
        f"  loop      {r['cycles']} cycles at {r['rate_hz']:.1f} Hz, {r['deadline_misses']} deadline misses "
        f"(worst {r['overrun_max_us']:.0f} us over), {r['skipped_periods']} periods skipped, "
        f"wake p99 {r['wake_late_p99_us']:.0f} us, "
        f"compute p50/p99 {r['compute_p50_us']:.0f}/{r['compute_p99_us']:.0f} us",
        f"  schedule  {r['skipped_periods']} periods skipped, longest gap {r.get('schedule_gap_max_ms', 0.0):.1f} ms, "
        f"{r.get('schedule_slips', 0)} slips past the watchdog limit (each a schedule_slip fault)",
    ]
    if r.get("timing_warning"):
        lines.append(f"  WARNING   {r['timing_warning']}")
    lines += [
        f"  log       {r['records']} cycle records, {r['dropped_records']} dropped, "
        f"{r['can_frames_logged']} CAN frames",
        f"  setpoints {r['setpoints_accepted']} accepted, {r['setpoints_rejected']} refused"
        + (" (one invalid K on purpose)" if r.get("scenario", "wall") == "wall" else ""),
        "",
    ]
    if r["phases"]:
        lines += [f"  contact force from {r.get('contact_force_from', 'the F/T sensor')}"] + [
            f"  {'phase':<13}{'K cmd':>9}{'F contact':>11}{'K(X0-X)':>10}{'predicted':>11}"
            f"{'K rendered':>12}{'error':>8}",
            f"  {'':<13}{'[N/m]':>9}{'[N]':>11}{'[N]':>10}{'[N]':>11}{'[N/m]':>12}{'[%]':>8}",
        ]
    for p in r["phases"]:
        if p.get("contact", True):
            def num(key, width, digits):
                v = p.get(key)
                return f"{'-':>{width}}" if v is None else f"{v:{width}.{digits}f}"
            lines.append(f"  {p['phase']:<13}{num('k_cmd_n_m', 9, 1)}{num('contact_force_n', 11, 3)}"
                         f"{num('k_times_displacement_n', 10, 3)}{num('predicted_force_n', 11, 3)}"
                         f"{num('rendered_stiffness_n_m', 12, 1)}{num('force_error_percent', 8, 2)}")
        else:
            a, b = p.get("window_s", (None, None))
            where = f" in t = {a:.2f}..{b:.2f} s" if a is not None else ""
            share = p.get("contact_share") or 0.0
            how = ("no cycle recorded" if p.get("cycles") == 0 else "no contact" if share == 0 else
                   f"no steady contact (past the wall in {100 * share:.0f} % of the window)")
            lines.append(f"  {p['phase']:<13}{how}{where}: nothing to measure")
    ident = r.get("identification")
    if ident:
        lines.append("  identified from the pulses (hil identify), against what was commanded:")
        lines.append(f"  {'axis':<6}{'K cmd':>9}{'K est':>9}{'B cmd':>9}{'B est':>9}{'M cmd':>9}{'M est':>9}")
        for a in ident["axes"]:
            def f(v):
                return f"{v:9.2f}" if isinstance(v, (int, float)) else f"{'-':>9}"
            lines.append(f"  {a['axis']:<6}{f(a.get('k_cmd'))}{f(a.get('k_est'))}{f(a.get('b_cmd'))}"
                         f"{f(a.get('b_est'))}{f(a.get('m_cmd'))}{f(a.get('m_est'))}")
    if ident:
        for w in ident.get("warnings", []):
            lines.append(f"  warning: {w}")
    if r.get("identification_error"):
        lines.append(f"  no identification: {r['identification_error']}")
    lines.append("")
    lines.append("  files:")
    for k, v in r["files"].items():
        lines.append(f"    {k:<8} {v}")
    lines.append("  open the MCAP in Foxglove and plot /hil/cycle.x[0], /hil/cycle.f_int[0]")
    return "\n".join(lines)
