"""Time per call of each law, against the bare Pinocchio calls it makes.

``bench_laws`` is a measurement, not a law: it reads the clock (time.perf_counter_ns), so it
lives here and not in ``control`` (which reads no clock); ``hil bench`` calls it, and so can
anyone by hand (``python -m hil.bench.law``). Figures are per call, in µs:
median and 99th percentile over ``repeats`` calls after a warm-up, with the garbage collector
paused (as the loop runs with gc frozen). ``ratio`` = law median / Pinocchio median: how much the
Python around Pinocchio costs, comparable across machines.
"""
from __future__ import annotations

import gc
import time
from typing import Callable

import numpy as np
import pinocchio as pin

from control.inertia_shaping import inertia_shaping
from control.laws import Setpoint, stiffness_damping
from control.model import RobotModel, TaskSpace, planar_chain
from control.urdf import PANDA_READY, panda

_LWA = pin.ReferenceFrame.LOCAL_WORLD_ALIGNED


def _time_us(fn: Callable[[], object], repeats: int) -> dict:
    for _ in range(min(200, repeats)):
        fn()
    samples = np.empty(repeats)
    clock = time.perf_counter_ns
    was_enabled = gc.isenabled()
    gc.disable()
    try:
        for i in range(repeats):
            t0 = clock()
            fn()
            samples[i] = clock() - t0
    finally:
        if was_enabled:
            gc.enable()
    return {"median_us": float(np.median(samples)) / 1e3,
            "p99_us": float(np.percentile(samples, 99)) / 1e3}


def _pinocchio_calls(model: RobotModel, q, dq):
    """The Pinocchio calls each law makes, with nothing around them."""
    m, d, fid = model.pin_model, model.data, model.tip_id
    zero = np.zeros(model.nv)

    def stiffness():
        pin.forwardKinematics(m, d, q, dq, zero)
        pin.updateFramePlacement(m, d, fid)
        pin.computeFrameJacobian(m, d, q, fid, _LWA)
        pin.getFrameClassicalAcceleration(m, d, fid, _LWA)
        pin.computeGeneralizedGravity(m, d, q)

    def shaping():
        pin.computeAllTerms(m, d, q, dq)
        pin.updateFramePlacement(m, d, fid)
        pin.getFrameJacobian(m, d, fid, _LWA)
        pin.getFrameClassicalAcceleration(m, d, fid, _LWA)

    return stiffness, shaping


def _cases():
    two = planar_chain([0.5, 0.4], [2.0, 1.5], gravity=(0.0, 0.0, -9.81), name="2-link")
    q2 = np.array([0.4, 1.2])
    arm7 = panda(TaskSpace.SPATIAL)
    q7 = np.array(PANDA_READY) + 0.1
    cases = []
    for model, q, k, b, mass in (
        (two, q2, [800.0, 800.0], [40.0, 40.0], [2.0, 2.0]),
        (arm7, q7, [800.0] * 3 + [40.0] * 3, [40.0] * 3 + [2.0] * 3, [2.0] * 3 + [0.05] * 3),
    ):
        dq = np.linspace(-0.5, 0.5, model.nv)
        x = model.endpoint(q)
        sp = Setpoint(x + 0.01, np.zeros(model.task_dim), np.diag(k), np.diag(b), np.diag(mass))
        cases.append((model, q, dq, sp, np.full(model.task_dim, 1.0)))
    return cases


def bench_laws(repeats: int = 5000) -> dict:
    """{model name: {law: {median_us, p99_us, pinocchio_median_us, pinocchio_p99_us, ratio}}}.

    Laws: ``stiffness_damping`` (with gravity compensation) and ``inertia_shaping`` (with a
    measured F_int), on the planar 2-link arm (x, y) and the 7-DOF Panda (spatial 6-D).
    """
    if int(repeats) < 10:
        raise ValueError(f"repeats must be at least 10, got {repeats}")
    repeats = int(repeats)
    out = {}
    for model, q, dq, sp, f in _cases():
        pin_sd, pin_is = _pinocchio_calls(model, q, dq)
        laws = {
            "stiffness_damping": (lambda: stiffness_damping(model, q, dq, sp), pin_sd),
            "inertia_shaping": (lambda: inertia_shaping(model, q, dq, sp, f), pin_is),
        }
        rows = {}
        for name, (law, bare) in laws.items():
            t_law = _time_us(law, repeats)
            t_pin = _time_us(bare, repeats)
            rows[name] = {
                **t_law,
                "pinocchio_median_us": t_pin["median_us"],
                "pinocchio_p99_us": t_pin["p99_us"],
                "ratio": t_law["median_us"] / t_pin["median_us"],
            }
        out[f"{model.name} ({model.nv}-DOF, {model.task_space.value})"] = rows
    return out


if __name__ == "__main__":  # python -m hil.bench.law
    for model_name, rows in bench_laws().items():
        print(model_name)
        for law, r in rows.items():
            print(f"  {law:18s} median {r['median_us']:7.2f} µs  p99 {r['p99_us']:7.2f} µs  "
                  f"pinocchio {r['pinocchio_median_us']:6.2f} µs  ratio {r['ratio']:5.2f}")
