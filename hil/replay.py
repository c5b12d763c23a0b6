"""``hil replay --verify`` and ``--to-zenoh``: the replay modes that run the service's own code.

- ``--verify``: re-run the controller over a log's recorded inputs, compare torques. The law and
  the safety stage are the same code the loop ran (:class:`hil.controller.Controller`), fed with
  the recorded joint state, F/T sample and active setpoint of each cycle; the stateful safety
  stage is re-run in order over the recorded health bits and commands. For the same code and
  config the torques are bit-exact: JSON keeps every float64 exactly. The config is the one the
  log recorded (:func:`logs.reader.recorded_config`), and a reload's (``/hil/config``) is put in
  force at the cycle the loop put it in force.
- ``--to-zenoh``: /hil/cycle state to ``hil/<robot>/state`` (the loop's telemetry fields, every
  ``state_every``-th cycle, marked ``"replayed": true``) and the received setpoints, as they were
  received, to ``hil/<robot>/setpoint``, at the recorded pace (:class:`logs.player.Clock`). The
  session has multicast scouting and gossip off and connects only to the endpoints given.

They read the log with :mod:`logs` (which never imports the service); the other modes, which
need nothing of the service, are there: :mod:`logs.export` (CSV, plots), :mod:`logs.player`
(to a CAN bus).
"""
from __future__ import annotations

import json
import math
import time

import numpy as np
import zenoh

from control.laws import Setpoint
from hil.config import endpoint_problem, parse_config
from hil.controller import Controller
from hil.errors import LogError
from hil.operator import state_message
from hil.safety import Health
from hil.zenoh_io import key, session_config, wait_for_subscriber
from logs.player import Clock, recorded_messages
from logs.progress import Progress
from logs.reader import RecordedConfig, iter_cycles_and_configs, recorded_config
from logs.replay import as_paths, check_one_run
from logs.schema import (
    HEALTH_BUS_ERROR,
    HEALTH_DRIVE_FAULT,
    HEALTH_FT_FRESH,
    HEALTH_FT_SATURATED,
    HEALTH_SCHEDULE_SLIP,
    HEALTH_STATE_FRESH,
    TOPIC_CYCLE,
    TOPIC_SETPOINT,
)


# --- --verify --------------------------------------------------------------------------------
def health_of(bits: int) -> Health:
    return Health(bool(bits & HEALTH_STATE_FRESH), bool(bits & HEALTH_FT_FRESH),
                  bool(bits & HEALTH_DRIVE_FAULT), bool(bits & HEALTH_BUS_ERROR),
                  bool(bits & HEALTH_SCHEDULE_SLIP), bool(bits & HEALTH_FT_SATURATED))


def _floats(values) -> np.ndarray:
    """A recorded array as float64: null (a value that was not finite) becomes NaN."""
    return np.array(values, dtype=float)


def _torque_diff(replayed: np.ndarray, recorded: np.ndarray) -> float:
    """The largest |difference|; a joint non-finite on both sides (a failed law's NaN, recorded as
    null) agrees, non-finite on one side only is an infinite difference."""
    bad_a, bad_b = ~np.isfinite(replayed), ~np.isfinite(recorded)
    if not (bad_a.any() or bad_b.any()):
        return float(np.max(np.abs(replayed - recorded)))
    if (bad_a != bad_b).any():
        return math.inf
    ok = ~bad_a
    return float(np.max(np.abs(replayed[ok] - recorded[ok]))) if ok.any() else 0.0


def verify(path, tolerance: float = 0.0, progress: bool | None = None) -> dict:
    """Replay ``path`` (one file, or the files of a rotated run in order) through the controller.

    The stateful safety stage starts from its initial state, so a rotated run is verified from
    its first file on; a later file alone starts mid-run and may differ in its first cycles.
    """
    paths = as_paths(path)
    if not paths:
        raise LogError("replay --verify: no log file given")
    if not (isinstance(tolerance, (int, float)) and tolerance >= 0):  # also refuses NaN
        raise LogError(f"replay --verify: tolerance {tolerance!r} must be a number >= 0 [N m]")
    check_one_run(paths)
    cfg = parse_config(recorded_config(paths[0]).toml, f"{paths[0]} (recorded config)")
    ctrl = Controller(cfg)
    changes: list[tuple[RecordedConfig, str]] = []  # reloads not yet in force: (config, where)
    n = 0
    max_cmd = max_lim = 0.0
    first_diff = None
    detail = None
    for p in paths:
        bar = Progress(p.stat().st_size if p.is_file() else 0, f"verify {p.name}", progress)
        try:
            for rec in iter_cycles_and_configs(p, progress=bar.update):
                if isinstance(rec, RecordedConfig):
                    changes.append((rec, f"{p} (config recorded from cycle {rec.from_cycle})"))
                    continue
                while changes and changes[0][0].from_cycle <= rec["cycle"]:
                    (change, where), *changes = changes
                    ctrl.apply_live_config(parse_config(change.toml, where))
                sp = Setpoint(_floats(rec["x0"]), _floats(rec["v0"]), _floats(rec["K"]), _floats(rec["B"]),
                      _floats(rec["M"]))
                ctrl.safety.apply_commands(rec["commands"])
                out = ctrl.compute(_floats(rec["q"]), _floats(rec["dq"]), _floats(rec["f_int"]), sp,
                                   health_of(rec["health"]), int(rec["law"]), _floats(rec["wrench"]),
                                   (_floats(rec["posture"]), rec["posture_gains"][0], rec["posture_gains"][1]))
                tau_cmd, tau_lim = _floats(rec["tau_cmd"]), _floats(rec["tau_limited"])
                d_cmd = _torque_diff(out.terms.tau, tau_cmd)
                d_lim = _torque_diff(out.tau_limited, tau_lim)
                if first_diff is None and max(d_cmd, d_lim) > tolerance:
                    first_diff = rec["cycle"]
                    detail = {"cycle": rec["cycle"], "file": str(p),
                              "tau_cmd_recorded": tau_cmd.tolist(), "tau_cmd_replayed": out.terms.tau.tolist(),
                              "tau_limited_recorded": tau_lim.tolist(),
                              "tau_limited_replayed": out.tau_limited.tolist()}
                max_cmd, max_lim = max(max_cmd, d_cmd), max(max_lim, d_lim)
                n += 1
        finally:
            bar.close()
    if n == 0:
        raise LogError(f"{paths[0]}: no cycle records to replay")
    return {
        "cycles": n,
        "max_abs_torque_diff": max_cmd,
        "max_abs_limited_torque_diff": max_lim,
        "first_differing_cycle": first_diff,
        "first_difference": detail,
        "bit_exact": max_cmd == 0.0 and max_lim == 0.0,
        "tolerance": tolerance,
        "ok": first_diff is None,
    }


def format_verify(r: dict) -> str:
    return (f"{r['cycles']} cycles replayed; max |torque difference| {r['max_abs_torque_diff']:.3g} N m (law), "
            f"{r['max_abs_limited_torque_diff']:.3g} N m (after safety); "
            + ("bit-exact" if r["bit_exact"] else
               ("within tolerance" if r["ok"] else f"first differing cycle {r['first_differing_cycle']}")))


# --- --to-zenoh ------------------------------------------------------------------------------
def check_endpoint(endpoint: str) -> str:
    """``--connect``'s endpoint, checked as the config's are (hil.config.endpoint_problem)."""
    problem = endpoint_problem(endpoint)
    if problem:
        raise LogError(f"--connect: {problem}")
    return endpoint


def robot_name(path) -> str:
    name = recorded_config(path).robot
    if name is None:
        raise LogError(f"{path}: the recorded config names no [robot] name; give --robot")
    return name


def state_of(rec: dict) -> dict:
    """The loop's hil/<robot>/state telemetry message, from a cycle record."""
    return state_message(rec["cycle"], rec.get("t_ns"), rec["q"], rec["dq"], rec["x"], rec["x0"], rec["f_int"],
                         rec["tau_limited"], rec.get("stop_category", -1), rec.get("fault_flags", 0), replayed=True)


def to_zenoh(paths, connect: str, robot: str | None = None, speed: float = 1.0, state_every: int = 1,
             setpoints: bool = True, accepted_only: bool = False, wait_s: float = 5.0,
             progress: bool | None = None) -> dict:
    check_endpoint(connect)
    if state_every < 1:
        raise LogError(f"--state-every {state_every}: must be 1 or more")
    first = as_paths(paths)[0]
    robot = robot or robot_name(first)
    clock = Clock(speed)
    session = zenoh.open(session_config(connect=(connect,)))
    counts = {"state": 0, "setpoints": 0, "setpoints_skipped": 0}
    wall0 = None
    seen_cycle = False
    try:
        pub_state = session.declare_publisher(key(robot, "state"))
        pub_sp = session.declare_publisher(key(robot, "setpoint"))
        matched = wait_for_subscriber(pub_state, wait_s / 2) or wait_for_subscriber(pub_sp, wait_s / 2)
        wall0 = time.perf_counter()
        topics = [TOPIC_CYCLE] + ([TOPIC_SETPOINT] if setpoints else [])
        for ch, msg, log in recorded_messages(paths, topics, progress, "to-zenoh"):
            rec = json.loads(msg.data)
            if ch.topic == TOPIC_CYCLE:
                seen_cycle = True
                if rec["cycle"] % state_every:
                    continue
                clock.wait(msg.log_time)
                pub_state.put(json.dumps(state_of(rec | {"t_ns": msg.log_time})).encode())
                counts["state"] += 1
            else:
                sp, source = rec.get("setpoint"), rec.get("source") or "/setpoint"
                if sp is None or not source.endswith("setpoint") or (accepted_only and not rec.get("accepted")):
                    counts["setpoints_skipped"] += 1
                    continue
                payload = sp["raw"] if set(sp) == {"raw"} else json.dumps(sp)
                clock.wait(msg.log_time)
                pub_sp.put(payload.encode() if isinstance(payload, str) else payload)
                counts["setpoints"] += 1
        pub_state.undeclare()
        pub_sp.undeclare()
    finally:
        session.close()
    if not seen_cycle:
        raise LogError(f"{first}: no {TOPIC_CYCLE} messages to re-publish")
    return {"to_zenoh": connect, "robot": robot, "state_key": key(robot, "state"),
            "setpoint_key": key(robot, "setpoint"), "matched_subscriber": matched, **counts,
            "elapsed_s": time.perf_counter() - wall0, "speed": speed, "state_every": state_every,
            **clock.stats()}
