"""Setpoint latency: publish (another process, its own Zenoh session) → the first torque frame of
the first cycle that takes the setpoint, against raw Zenoh publish → subscriber measured around
it, in rounds."""
from __future__ import annotations

import json
import math
import os
import time
from pathlib import Path

import numpy as np

from hil.bench.configs import loop_cpu, model_config
from hil.bench.publisher import Publisher
from hil.bench.report import medians, p50_p99_max
from hil.errors import BenchUnavailable, HilError

X0_STEP_M = 0.001  # the setpoint-latency probe steps X0 by this much along x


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
    return {**p50_p99_max(lat), "samples": int(lat.size), "runs": len(parts),
            "method": "the setpoint probe's publisher, script and key, without the loop: a spin on the loop's "
                      "CPU polls the FIFO; latency = receive - publish time; half of each round's share measured "
                      "before that round's setpoint latency, half after, all pooled"}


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
    from hil import rt
    from hil.service import Service

    cfg = model_config("2-link")
    script = _step_script(cfg, samples)
    cpus = os.sched_getaffinity(0)
    cpu = loop_cpu(cfg)
    service = Service(cfg, tmp / "latency.mcap")
    tap = InProcessBus(channel=cfg.bus.channel)
    pub = None
    hook, hits = _taking_hook(tap, set(service.protocol.torque_ids()), service.loop.PHASES, samples)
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
    return _samples(hits, script, t_pub, service.protocol, samples, 1e6 / cfg.loop.rate_hz)


def _taking_hook(tap, torque_ids: set[int], phases: tuple[str, ...], samples: int) -> tuple:
    """(the loop's hook, the list it fills): every cycle, the frames the bus analyser ``tap`` saw;
    for each cycle whose setpoint count went up, a hit: (setpoints taken, target x0[0], t_sync_s,
    t_first_torque_s, frames of 3 cycles, SYNC - previous cycle's SYNC [s], that cycle's
    setpoints phase [ns]). The hook returns True once ``samples`` setpoints were taken."""
    from drivers.protocol import ID_SYNC

    hits: list[tuple] = []
    history: list[list] = [[], [], []]
    taken = [0]
    last_sync = [None]
    n_phases, i_setpoints = len(phases), phases.index("setpoints")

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

    return hook, hits


def _samples(hits: list[tuple], script: list, t_pub: list[int], proto, samples: int, period_us: float) -> dict:
    """Each published step's latency and its parts from the hook's hits, as arrays; each hit
    checked against what was published."""
    lat, wait, in_cycle, confirmed, superseded, i = [], [], [], 0, 0, -1
    gaps, taking = [], []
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
            "confirmed": confirmed, "period_us": period_us}


def setpoint_figures(runs: list[dict]) -> dict:
    """The setpoint latency's figures over one or more runs of :func:`setpoint_run`, their samples
    pooled."""
    cat = {k: np.concatenate([r[k] for r in runs]) for k in ("lat", "wait", "in_cycle", "gaps", "taking")}
    lat_a, period_us = cat["lat"], runs[0]["period_us"]
    # A sample whose cycle came more than 1.5 periods after the one before waited through a stall
    # or skipped slots of the loop (a slow cycle, the vCPU or another task holding the loop's CPU).
    after = np.nan_to_num(cat["gaps"], nan=0.0) > 1.5 * period_us
    tail = lat_a >= np.percentile(lat_a, 99)
    return {**p50_p99_max(lat_a), "samples": int(lat_a.size), "published": sum(r["published"] for r in runs),
            "superseded": sum(r["superseded"] for r in runs), "period_us": period_us, "runs": len(runs),
            **p50_p99_max(cat["wait"], "publish_to_sync_"), **p50_p99_max(cat["in_cycle"], "sync_to_torque_"),
            **(p50_p99_max(cat["taking"], "setpoints_phase_") if cat["taking"].size else {}),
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
    rounds_fig = {"rounds": out, **medians(out, ("p99_us", "limit_us", "raw_p99_us"))}
    return setpoint_figures(runs), zenoh_raw(raw_parts), rounds_fig, np.concatenate(raw_parts)
