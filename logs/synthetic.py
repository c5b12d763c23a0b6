"""Synthetic runs with a known answer, written through the real recorder and writer process.

The end-point is integrated as the second-order system the identification assumes (Hogan
eq. 12–13): M dV/dt = K (X0 − X) + B (V0 − V) + F_ext, with known K, B, M and force pulses
(zero-order hold per cycle, recorded on /hil/perturbation), plus sensor noise on X, V and the
F/T sample. Each cycle also carries a few CAN frames with known ids, data and timing, so replay
to a bus can be checked frame by frame. Used by the tests and by ``hil.bench.recording``.
"""
from __future__ import annotations

import json
import time
from dataclasses import dataclass, field
from typing import Iterator, NamedTuple

import numpy as np

from logs.reader import LogFile
from logs.recorder import Recorder
from logs.schema import FRAME_TX, TOPIC_CAN, TOPIC_CYCLE, TOPIC_PERTURBATION, CycleLayout, frames_of

# Frames per synthetic cycle: (id, direction flag, offset after the cycle start [ns])
FRAME_PLAN = ((0x080, FRAME_TX, 5_000), (0x181, 0, 120_000), (0x182, 0, 135_000),
              (0x201, FRAME_TX, 300_000), (0x202, FRAME_TX, 310_000))


@dataclass(frozen=True)
class Pulse:
    """A force of ``force`` [N] (task axes) from ``start_s`` for ``duration_s``."""

    start_s: float
    duration_s: float
    force: tuple[float, ...]


@dataclass(frozen=True)
class SyntheticSpec:
    rate_hz: float = 1000.0
    duration_s: float = 2.0
    K: tuple = ((400.0, 0.0), (0.0, 250.0))  # [N/m]
    B: tuple = ((30.0, 0.0), (0.0, 20.0))  # [N s/m]
    M: tuple = ((1.8, 0.0), (0.0, 1.2))  # [kg]
    x0: tuple = (0.5, 0.35)  # [m]
    pulses: tuple = field(default_factory=lambda: (
        Pulse(0.20, 0.15, (8.0, 0.0)), Pulse(0.70, 0.08, (0.0, -6.0)),
        Pulse(1.10, 0.30, (-5.0, 3.0)), Pulse(1.60, 0.05, (4.0, 5.0))))
    noise_x_m: float = 2e-5  # encoder-like position noise
    noise_v_m_s: float = 2e-3
    noise_f_n: float = 0.05
    substeps: int = 10
    seed: int = 7
    n_joints: int = 2
    overrun_every: int = 0  # mark every Nth cycle as an overrun (0: none)


class SyntheticCycle(NamedTuple):
    header: tuple
    values: np.ndarray
    frames: list[bytes]
    perturbation: tuple[int, list[float]] | None  # (cycle, force) when the force changes


def force_series(spec: SyntheticSpec) -> np.ndarray:
    """(n, m) external force held over each cycle [N]."""
    n = int(round(spec.duration_s * spec.rate_hz))
    m = len(spec.x0)
    t = np.arange(n) / spec.rate_hz
    f = np.zeros((n, m))
    for p in spec.pulses:
        on = (t >= p.start_s - 1e-12) & (t < p.start_s + p.duration_s - 1e-12)
        f[on] += np.asarray(p.force, dtype=float)
    return f


# integrate's results by input: its RK4 runs in Python (~80k small matrix products for a 2 s run)
# and the tests build the same few synthetic runs many times over (a bounded cache: oldest out).
_INTEGRATED: dict = {}
_INTEGRATED_MAX = 16


def integrate(spec: SyntheticSpec, force: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Exact-enough (RK4, ``substeps`` per cycle) X and V at each cycle's start, from rest at X0.
    A pure function of the spec's dynamics and the force series, so computed once per distinct
    input (each caller gets its own copies: none can change what another reads)."""
    force = np.asarray(force, dtype=float)
    key = (repr((spec.K, spec.B, spec.M, spec.x0, spec.rate_hz, spec.substeps)), force.shape, force.tobytes())
    got = _INTEGRATED.get(key)
    if got is None:
        got = _INTEGRATED[key] = _rk4(spec, force)
        while len(_INTEGRATED) > _INTEGRATED_MAX:
            del _INTEGRATED[next(iter(_INTEGRATED))]
    return got[0].copy(), got[1].copy()


def _rk4(spec: SyntheticSpec, force: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    K, B, M = (np.asarray(a, dtype=float) for a in (spec.K, spec.B, spec.M))
    Minv = np.linalg.inv(M)
    x0 = np.asarray(spec.x0, dtype=float)
    n, m = force.shape
    h = 1.0 / spec.rate_hz / spec.substeps
    x, v = x0.copy(), np.zeros(m)
    xs, vs = np.empty((n, m)), np.empty((n, m))

    def acc(x, v, f):
        return Minv @ (K @ (x0 - x) - B @ v + f)

    for k in range(n):
        xs[k], vs[k] = x, v
        f = force[k]
        for _ in range(spec.substeps):
            k1x, k1v = v, acc(x, v, f)
            k2x, k2v = v + 0.5 * h * k1v, acc(x + 0.5 * h * k1x, v + 0.5 * h * k1v, f)
            k3x, k3v = v + 0.5 * h * k2v, acc(x + 0.5 * h * k2x, v + 0.5 * h * k2v, f)
            k4x, k4v = v + h * k3v, acc(x + h * k3x, v + h * k3v, f)
            x = x + h / 6 * (k1x + 2 * k2x + 2 * k3x + k4x)
            v = v + h / 6 * (k1v + 2 * k2v + 2 * k3v + k4v)
    return xs, vs


def frame_data(k: int, j: int) -> bytes:
    """Known payload of frame j of cycle k: the cycle index and the frame's place."""
    return bytes([k & 0xFF, (k >> 8) & 0xFF, (k >> 16) & 0xFF, j, 0xA5, 0x5A, j * 17 & 0xFF, 0x00])


class ReadBack(NamedTuple):
    """What :func:`read_back` finds in a recorded synthetic run."""

    log: LogFile
    cycles: list[int]  # the cycle index of every /hil/cycle message, in file order
    frame_cycles: list[int]  # the cycle each /hil/can frame belongs to (frame_data), in file order
    perturbations: int  # /hil/perturbation messages


def read_back(path) -> ReadBack:
    """Read a recorded synthetic run back: the cycles, and the cycle each frame carries in its
    first three bytes (:func:`frame_data`); for checks that nothing was lost or reordered."""
    lf = LogFile(path)
    cycles, frames, perts = [], [], 0
    for ch, m in lf.messages():
        if ch.topic == TOPIC_CYCLE:
            cycles.append(json.loads(m.data)["cycle"])
        elif ch.topic == TOPIC_CAN:
            for f in frames_of(json.loads(m.data)):
                d = f["data"]
                frames.append(d[0] | d[1] << 8 | d[2] << 16)
        elif ch.topic == TOPIC_PERTURBATION:
            perts += 1
    return ReadBack(lf, cycles, frames, perts)


def synthetic_cycles(spec: SyntheticSpec, t0_wall_ns: int | None = None,
                     t0_mono_ns: int = 1_000_000_000) -> Iterator[SyntheticCycle]:
    rng = np.random.default_rng(spec.seed)
    force = force_series(spec)
    xs, vs = integrate(spec, force)
    n, m = force.shape
    layout = CycleLayout(spec.n_joints, m)
    sl = {k: s for k, (s, _shape) in layout.slices.items()}
    K, B, M = (np.asarray(a, dtype=float) for a in (spec.K, spec.B, spec.M))
    x0 = np.asarray(spec.x0, dtype=float)
    period = int(round(1e9 / spec.rate_hz))
    t0_wall = time.time_ns() if t0_wall_ns is None else t0_wall_ns
    prev_f = np.zeros(m)
    for k in range(n):
        x = xs[k] + rng.normal(0.0, spec.noise_x_m, m)
        v = vs[k] + rng.normal(0.0, spec.noise_v_m_s, m)
        f6 = np.zeros(6)
        f6[:m] = force[k] + rng.normal(0.0, spec.noise_f_n, m)
        vals = np.zeros(layout.size)
        vals[sl["wake_late_us"]] = 3.0 + (k % 7)
        vals[sl["compute_us"]] = 200.0 + (k % 13)
        vals[sl["f_int"]] = f6
        vals[sl["x"]] = x
        vals[sl["v"]] = v
        vals[sl["x0"]] = x0
        vals[sl["v0"]] = 0.0
        vals[sl["K"]] = K.ravel()
        vals[sl["B"]] = B.ravel()
        vals[sl["f_elastic"]] = K @ (x0 - x)
        vals[sl["f_viscous"]] = -(B @ v)
        if "M" in sl:  # the behaviour is that of the inertia-shaping law with this M
            vals[sl["M"]] = M.ravel()
            vals[sl["law"]] = 1.0
        t_wall = t0_wall + k * period
        overrun = int(spec.overrun_every > 0 and k % spec.overrun_every == spec.overrun_every - 1)
        header = (k, t0_mono_ns + k * period, t_wall, 0, 0, 0, overrun, 3, 0, -1)
        frames = [Recorder.pack_frame(t_wall + off, fid, flags, frame_data(k, j))
                  for j, (fid, flags, off) in enumerate(FRAME_PLAN)]
        pert = None
        if k == 0 or not np.array_equal(force[k], prev_f):
            pert = (k, force[k].tolist())
            prev_f = force[k]
        yield SyntheticCycle(header, vals, frames, pert)


def run_meta(spec: SyntheticSpec) -> dict:
    """The run's metadata, as the service hands it to the recorder. Its config is the service's
    embedded default (a 2-link planar arm in the embedded sim at 1 kHz), so replay, identify and
    --to-zenoh read a synthetic run as they read a real one. That is why this function, alone in
    ``logs``, imports from ``hil``: inside the function, for this fixture of the tests and of
    ``hil.bench.recording``, never on the recording or reading path."""
    from hil.config import embedded_default

    return {"n_joints": spec.n_joints, "task_dim": len(spec.x0), "config": embedded_default().as_record(),
            "run": {"synthetic": "logs.synthetic", "K": spec.K, "B": spec.B, "M": spec.M,
                    "started_unix_ns": time.time_ns()}}


def feed(rec: Recorder, spec: SyntheticSpec, pace: bool = False, stop_after: int | None = None,
         t0_wall_ns: int | None = None, before_cycle=None) -> int:
    """Hand a synthetic run to ``rec`` (optionally at real-time pace); returns cycles handed.
    ``before_cycle(k, t_wall_ns)``: called before each cycle (to record setpoints in order)."""
    period_s = 1.0 / spec.rate_hz
    t_start = None
    n = 0
    for c in synthetic_cycles(spec, t0_wall_ns):
        if t_start is None:
            t_start = time.monotonic()  # after the integration, which runs before the first cycle
        if stop_after is not None and n >= stop_after:
            break
        if before_cycle is not None:
            before_cycle(c.header[0], c.header[2])
        if c.perturbation is not None:
            k, f = c.perturbation
            rec.perturbation(c.header[2], f, cycle=k)
        rec.cycle(c.header, c.values, c.frames)
        n += 1
        if pace:
            delay = t_start + n * period_s - time.monotonic()
            if delay > 0:
                time.sleep(delay)
    return n


def write_synthetic(path, spec: SyntheticSpec | None = None, **recorder_kwargs) -> dict:
    """A complete synthetic run log at ``path``; returns the writer's counts."""
    spec = spec or SyntheticSpec()
    rec = Recorder(path, run_meta(spec), **recorder_kwargs)
    try:
        feed(rec, spec)
    finally:
        counts = rec.close()
    return counts
