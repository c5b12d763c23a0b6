"""``hil bench``'s vcan section: the loop on a real SocketCAN bus against ``hil sim`` in another
process, and the bus's own round trip as its reference, where a vcan0 exists.

The vcan tests (tests/vcan) assert what the product does on a real bus and nothing about how
fast the machine schedules it; this is where that timing is measured, reported and never judged
against a limit (no target: the figures depend on the kernel far more than on the product). On a
machine whose kernel has no CAN, ``tests/vcan/run.py --bench`` runs this section inside
User-Mode Linux, as the tests are run.

Figures, each case in the same run as its reference:
- ``round_trip``: a frame sent to an echo process and its answer back (two processes, the
  kernel's vcan, no product code): p50 / p99 / max;
- ``cases``: the loop (hil/configs/vcan-sim.toml's 2-link arm, recorder on) at the vcan layer's
  rate on classic frames and at 1 kHz on CAN FD: deadline misses and skipped periods, SYNC out -> every reply decoded
  (``receive_decode``, against the round trip), compute, missing frames, and how busy the
  machine's CPUs were meanwhile (the share the vcan layer keeps under half on one CPU).
"""
from __future__ import annotations

import json
import os
import select
import socket
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from hil.errors import HilError

CHANNEL = "vcan0"
ECHO_ID, ANSWER_ID = 0x7A0, 0x7A1  # ids no hil-arm frame uses
STOP = b"\xff" * 8  # the echo's last frame (a sample's data ends in four zero bytes)
LAYER_RATE_HZ = 100.0  # hil/configs/vcan-sim.toml's rate (the vcan tests' rate)
# (rate, CAN FD): the vcan layer's rate on classic frames, and 1 kHz, which needs CAN FD's packed
# frames (classic CAN at 1 Mbit/s would carry 81 % of its capacity there: the loop refuses that)
CASES = ((LAYER_RATE_HZ, False), (1000.0, True))
SIM_PRIORITY = 40  # hil sim's SCHED_FIFO (root), equal to the config's loop: neither preempts the other
READY_S = 90.0  # bounds a failed start-up only (imports take ~6 s a process in User-Mode Linux)


def socketcan_problem(channel: str = CHANNEL) -> str | None:
    """None when a raw CAN socket can bind ``channel``; else what is wrong, in words."""
    if not hasattr(socket, "AF_CAN"):
        return "this Python has no AF_CAN sockets"
    try:
        s = socket.socket(socket.AF_CAN, socket.SOCK_RAW, socket.CAN_RAW)
    except OSError as exc:
        return f"this kernel has no SocketCAN (CAN_RAW socket: {exc.strerror})"
    try:
        s.bind((channel,))
    except OSError as exc:
        return f"{channel} does not exist ({exc.strerror})"
    finally:
        s.close()
    return None


def cpu_seconds() -> tuple[float, float]:
    """(busy, total) CPU seconds of every CPU since boot, from /proc/uptime: its uptime times the
    number of CPUs, and that less its idle time. Both are kept by the clock, not sampled at the
    timer tick as /proc/stat's user and system times are (in User-Mode Linux a 100 Hz loop wakes
    in step with the tick, and those said 4 % to 68 % for the same work)."""
    with open("/proc/uptime") as f:
        up, idle = (float(v) for v in f.read().split()[:2])
    total = up * (os.cpu_count() or 1)
    return total - idle, total


def busy_share(before: tuple[float, float], after: tuple[float, float]) -> float:
    """The share of every CPU's time that was busy between two :func:`cpu_seconds` readings."""
    return (after[0] - before[0]) / max(1e-9, after[1] - before[1])


# --- the reference: the bus's own round trip ------------------------------------------------
def _echo_main(channel: str) -> int:
    """The echo process: answer every ECHO_ID frame with ANSWER_ID and the same data."""
    s = socket.socket(socket.AF_CAN, socket.SOCK_RAW, socket.CAN_RAW)
    s.setsockopt(socket.SOL_CAN_RAW, socket.CAN_RAW_FILTER,
                 ECHO_ID.to_bytes(4, "little") + (0x7FF).to_bytes(4, "little"))
    s.bind((channel,))
    print("echo: ready", file=sys.stderr, flush=True)
    while True:
        frame = s.recv(16)
        if frame[8:16] == STOP:  # the last frame
            return 0
        s.send(ANSWER_ID.to_bytes(4, "little") + frame[4:])


def _fifo(priority: int):
    """preexec_fn: SCHED_FIFO ``priority`` for a child (root only; otherwise as it is)."""
    if os.geteuid() != 0 or priority <= 0:
        return None
    return lambda: os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(priority))


def _wait_line(proc: subprocess.Popen, needle: str, timeout_s: float, what: str) -> None:
    deadline = time.monotonic() + timeout_s
    seen = []
    while time.monotonic() < deadline:
        r, _, _ = select.select([proc.stderr], [], [], 0.2)
        if r:
            line = proc.stderr.readline()
            if not line:
                break
            seen.append(line.rstrip())
            if needle in line:
                return
        elif proc.poll() is not None:
            break
    raise HilError(f"bench vcan: {what} printed no {needle!r} within {timeout_s:g} s (exit "
                   f"{proc.poll()}): {' | '.join(seen[-10:])}")


def round_trip(samples: int, channel: str = CHANNEL, priority: int = SIM_PRIORITY) -> dict:
    """``samples`` frames to the echo process and back, one at a time: the bus's own latency."""
    echo = subprocess.Popen([sys.executable, "-m", "hil.bench.vcan", "echo", channel],
                            stdin=subprocess.DEVNULL, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE,
                            text=True, preexec_fn=_fifo(priority))
    s = socket.socket(socket.AF_CAN, socket.SOCK_RAW, socket.CAN_RAW)
    try:
        _wait_line(echo, "echo: ready", READY_S, "the echo process")
        s.setsockopt(socket.SOL_CAN_RAW, socket.CAN_RAW_FILTER,
                     ANSWER_ID.to_bytes(4, "little") + (0x7FF).to_bytes(4, "little"))
        s.bind((channel,))
        s.settimeout(1.0)
        head = ECHO_ID.to_bytes(4, "little") + bytes([8, 0, 0, 0])
        rtt = np.empty(samples)
        lost = 0
        for i in range(samples):
            data = (i & 0xFFFFFFFF).to_bytes(4, "little") + b"\x00" * 4
            t0 = time.perf_counter_ns()
            s.send(head + data)
            try:
                while s.recv(16)[8:12] != data[:4]:
                    pass
            except socket.timeout:
                lost += 1
                rtt[i] = np.nan
                continue
            rtt[i] = (time.perf_counter_ns() - t0) / 1e3
            # One every 5 ms: the path is cold each time, as a loop's SYNC is, and the CPU stays
            # mostly idle (in User-Mode Linux a round trip costs ~1 ms of it; at one a millisecond
            # the guest's RT throttle stopped both processes)
            time.sleep(0.005)
        s.send(head + STOP)
        echo.wait(10.0)
    finally:
        s.close()
        if echo.poll() is None:
            echo.kill()
            echo.wait()
    ok = rtt[~np.isnan(rtt)]
    if ok.size < samples // 2:
        raise HilError(f"bench vcan: {lost} of {samples} echo frames got no answer within 1 s")
    return {"samples": samples, "lost": lost, "p50_us": float(np.percentile(ok, 50)),
            "p99_us": float(np.percentile(ok, 99)), "max_us": float(ok.max())}


# --- the loop on vcan -------------------------------------------------------------------------
def vcan_config(rate_hz: float, fd: bool, tmp: Path):
    """hil/configs/vcan-sim.toml at ``rate_hz`` (CAN FD with ``fd``), a free loopback port,
    phases timed."""
    from importlib import resources

    from hil.bench.configs import replace_in_config
    from hil.config import parse_config
    from hil.zenoh_io import free_tcp_port

    text = resources.files("hil").joinpath("configs", "vcan-sim.toml").read_text()
    period_us = 1e6 / rate_hz
    for old, new in (('listen = ["tcp/127.0.0.1:7447"]', f'listen = ["tcp/127.0.0.1:{free_tcp_port()}"]'),
                     (f"rate_hz = {LAYER_RATE_HZ:g}\n", f"rate_hz = {rate_hz:g}\n"),
                     ("reply_timeout_us = 6000", f"reply_timeout_us = {min(6000.0, 0.6 * period_us):g}"),
                     ("phase_timing = false", "phase_timing = true"),
                     ("fd = false", f"fd = {str(fd).lower()}"),
                     ('dir = "runs"', f'dir = "{tmp}"')):
        text = replace_in_config(text, old, new)
    return parse_config(text, f"hil/configs/vcan-sim.toml ({rate_hz:g} Hz{', CAN FD' if fd else ''}, bench)")


def sim_argv(rate_hz: float, fd: bool, channel: str = CHANNEL) -> list[str]:
    argv = [sys.executable, "-m", "hil.cli", "sim", "--channel", channel, "--model", "planar2",
            "--mode", "lockstep", "--rate", f"{rate_hz:g}", "--interface", "socketcan", "--wall", "0.6",
            "--watchdog-ms", "100", "--json"] + (["--fd"] if fd else [])
    if os.geteuid() == 0:
        argv += ["--sched-fifo", str(SIM_PRIORITY)]
    return argv


def loop_case(rate_hz: float, fd: bool, seconds: float, tmp: Path) -> dict:
    """``hil sim`` in another process, the loop here, for ``seconds``: the loop's figures, the
    machine's busy share meanwhile and what ``hil sim`` counted."""
    from hil.bench.cases import run_case

    cfg = vcan_config(rate_hz, fd, tmp)
    sim = subprocess.Popen(sim_argv(rate_hz, fd, cfg.bus.channel), stdin=subprocess.DEVNULL, stdout=subprocess.PIPE,
                           stderr=subprocess.PIPE, text=True)
    try:
        _wait_line(sim, "hil sim: ready", READY_S, "hil sim")
        marks = {}
        fig = run_case(f"2-link on {cfg.bus.channel}", cfg, seconds, tmp, record=True,
                       around_run=lambda when: marks.__setitem__(when, cpu_seconds()))
        sim.terminate()
        out, _err = sim.communicate(timeout=30.0)
    finally:
        if sim.poll() is None:
            sim.kill()
            sim.wait()
    if fig.get("steal_ms") is None:
        fig.pop("steal_ms", None)  # no steal time in this kernel's /proc/stat (User-Mode Linux)
    fig["busy_share"] = busy_share(marks["start"], marks["end"])
    fig["cpus"] = os.cpu_count()
    fig["receive_decode_p50_us"] = fig["phases"]["receive_decode"]["p50_us"]
    fig["receive_decode_p99_us"] = fig["phases"]["receive_decode"]["p99_us"]
    last = out.strip().splitlines()[-1] if out.strip() else "{}"
    fig["sim"] = {k: v for k, v in json.loads(last).items() if k in ("syncs", "rejected_frames", "drive_states")}
    return fig


def vcan_section(seconds: float, samples: int, progress=lambda msg: None) -> dict:
    """The section's figures, or why there are none here (then ``available`` is False)."""
    problem = socketcan_problem(CHANNEL)
    if problem is not None:
        return {"available": False,
                "reason": f"{problem}; where the kernel has no CAN, `tests/vcan/run.py --bench` runs this "
                          "section inside User-Mode Linux"}
    out = {"available": True, "channel": CHANNEL, "uname": os.uname().release, "cases": []}
    progress(f"vcan: the bus's own round trip ({samples} frames, two processes)")
    out["round_trip"] = round_trip(samples)
    with tempfile.TemporaryDirectory(prefix="hil-bench-vcan-") as d:
        for rate, fd in CASES:
            progress(f"vcan: the loop at {rate:g} Hz, {'CAN FD' if fd else 'classic'}, against hil sim in "
                     f"another process ({seconds:g} s)")
            case = loop_case(rate, fd, seconds, Path(d))
            case["receive_decode_p99_over_round_trip_p99"] = (case["receive_decode_p99_us"]
                                                              / out["round_trip"]["p99_us"])
            out["cases"].append(case)
    return out


def markdown(v: dict | None) -> list[str]:
    """The section in the report (reported, not judged)."""
    out = ["## The loop on a real SocketCAN bus (vcan; reported, no target)", ""]
    if v is None:
        return out + ["Not measured: the section failed (its reason is in the JSON's `missing`).", ""]
    if not v["available"]:
        return out + [f"**Not measured here**: {v['reason']}.", ""]
    rt = v["round_trip"]
    out += [f"On `{v['channel']}` (kernel {v['uname']}), `hil sim` in another process, the 2-link arm of "
            "`hil/configs/vcan-sim.toml`, recorder on. Reference: a frame to an echo process and back, "
            f"{rt['samples']} samples: p50 {rt['p50_us']:.0f} us, p99 {rt['p99_us']:.0f} us, max "
            f"{rt['max_us']:.0f} us ({rt['lost']} lost).", "",
            "| rate, frames | cycles | deadline misses | skipped periods | missing frames "
            "| SYNC -> replies decoded p50 / p99 "
            "| / round trip p99 | compute p50 / p99 | CPUs busy |",
            "|---|---|---|---|---|---|---|---|---|"]
    for c in v["cases"]:
        out.append(f"| {c['rate_hz_target']:g} Hz, {c['bus']} | {c['cycles']} | {c['deadline_misses']} "
                   f"({100 * c['overrun_fraction']:.2f} %) | {c['skipped_periods']} | {c['missing_frames']} "
                   f"| {c['receive_decode_p50_us']:.0f} / {c['receive_decode_p99_us']:.0f} us "
                   f"| {c['receive_decode_p99_over_round_trip_p99']:.1f}x "
                   f"| {c['compute_p50_us']:.0f} / {c['compute_p99_us']:.0f} us "
                   f"| {100 * c['busy_share']:.0f} % of {c['cpus']} |")
    return out + [""]


if __name__ == "__main__":
    if len(sys.argv) == 3 and sys.argv[1] == "echo":
        sys.exit(_echo_main(sys.argv[2]))
    sys.exit("usage: python -m hil.bench.vcan echo CHANNEL")
