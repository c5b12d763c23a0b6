"""The safety stage's force-chatter monitor and the inertia law's F/T-loop re-check at the pose
(hil/safety.py; docs/safety.md, "Limits beyond torque"; issue 20).

On the stage itself, with made force sequences and a simulated 1 kHz cycle count (no clock): a
chatter at the loop rate latches force_oscillation within a bounded number of cycles; the
sensor's noise and quantisation, a contact transient that settles at the F/T loop's margin and a
slow push do not. The re-check latches force_loop_gain at a pose where M is outside, not at one
inside, spreads its work one part a cycle, and stops with the law. The lockstep cases are in
tests/hil/test_rendering.py.
"""
import dataclasses
import math

import numpy as np
import pytest

from control.laws import Law
from control.rendering import FORCE_LOOP_STEPS, force_loop, force_loop_steps
from hil.config import embedded_default, embedded_default_text, parse_config
from hil.controller import build_model, force_loop_check, safety_spec
from hil.errors import ConfigError
from hil.safety import Fault, Health, SafetyStage, StopCategory

CFG = embedded_default()
DT = 1e-3
OK = Health(True, True, False, False)
Q, DQ, G = np.array([0.2, 1.0]), np.zeros(2), np.zeros(2)
S = CFG.safety
WINDOW = int(round(S.force_oscillation_window_s / DT))


def stage(brakes=(True, True), **reactions) -> SafetyStage:
    spec = dataclasses.replace(safety_spec(CFG), brakes=brakes)
    spec.reactions.update({Fault[k.upper()]: StopCategory(v) for k, v in reactions.items()})
    return SafetyStage(spec, DT)


def run_forces(s: SafetyStage, forces) -> list:
    """Step the stage once per F/T force (fx, or (fx, fy, fz)); the cycles at which faults latched."""
    latched = []
    for k, f in enumerate(forces):
        f3 = np.resize(np.asarray(f, dtype=float), 3) if np.ndim(f) else np.array([f, 0.0, 0.0])
        r = s.step(np.zeros(2), Q, DQ, G, OK, f_int=np.concatenate((f3, np.zeros(3))))
        latched += [(k, fault) for fault, _why in r.new_faults]
    return latched


def test_the_defaults_are_the_documented_ones():
    assert (S.force_oscillation_reversals, S.force_oscillation_window_s, S.force_oscillation_min_step_n,
            S.force_loop_recheck_hz) == (40, 0.5, 0.5, 4.0)
    assert dict(S.reactions)["force_oscillation"] == StopCategory.HOLD
    assert dict(S.reactions)["force_loop_gain"] == StopCategory.HOLD


@pytest.mark.parametrize("axis", [0, 1, 2])
def test_a_force_alternating_every_cycle_latches_after_the_configured_reversals(axis):
    """The M = 1.1 kg chatter's shape: a contact force alternating by 3.8 N every cycle. Each cycle's
    change reverses the last one's, so the count reaches force_oscillation_reversals after that
    many cycles and one (the first change only sets a sign), on any force axis."""
    f = np.zeros((300, 3))
    f[:, axis] = -15.0 + 1.9 * (-1.0) ** np.arange(300)
    s = stage()
    latched = run_forces(s, f)
    assert latched == [(S.force_oscillation_reversals + 1, Fault.FORCE_OSCILLATION)], latched
    why = s.latched[Fault.FORCE_OSCILLATION]
    assert f"along {'xyz'[axis]} changed direction 40 times within 0.5 s by more than 0.5 N" in why, why


def test_a_chatter_starting_late_in_a_window_is_caught_in_the_next():
    """The counts restart every window: a chatter that starts with fewer cycles left than the
    reversals needed is caught within the next window's first reversals cycles."""
    start = WINDOW - 20
    f = np.full(3 * WINDOW, -15.0)
    f[start:] += 1.9 * (-1.0) ** np.arange(f.size - start)
    latched = run_forces(stage(), f)
    # (the new window's first cycle counts a reversal already: the last change's sign carries over)
    assert latched == [(WINDOW + S.force_oscillation_reversals - 1, Fault.FORCE_OSCILLATION)], latched


def test_sensor_noise_and_quantisation_do_not_trip_it():
    """20 s of a constant 15 N contact read with Gaussian noise of 0.1 N (ten times the hil-arm
    frame's 0.01 N step, five times the RFT's 0.02 N) on each axis and quantised to 0.01 N: no fault."""
    rng = np.random.default_rng(1)
    f = np.round((np.array([-15.0, 3.0, 0.0]) + 0.1 * rng.standard_normal((20_000, 3))) / 0.01) * 0.01
    assert run_forces(stage(), f) == []


def test_a_contact_settling_at_the_force_loops_margin_does_not_trip_it():
    """The slowest transient the F/T-loop check lets through: |1 - μ| = 0.8 (the margin's gain), the
    force's deviation multiplied by 1 - μ = -0.8 every two cycles (z² = 1 - μ: a period of four
    cycles), from a 100 N impact (the contact-force limit) down to the noise: its changes reverse
    every other cycle, 23 times before they fall under the floor, fewer than 40."""
    dev = [100.0, 0.0]
    for _ in range(400):
        dev.append(-0.8 * dev[-2])
    assert run_forces(stage(), -15.0 + np.array(dev)) == []


def test_a_slow_push_does_not_trip_it():
    """A person pushing rhythmically at 3 Hz, ±20 N: 3 reversals of the change a window (a vibration
    at the loop's rate makes hundreds)."""
    t = np.arange(5000) * DT
    assert run_forces(stage(), -15.0 + 20.0 * np.sin(2 * math.pi * 3.0 * t)) == []


def test_free_space_does_not_trip_it():
    assert run_forces(stage(), np.zeros(5000)) == []


def test_the_reaction_is_the_configured_one():
    """Default 2 (hold: no spring, no force feedback, gravity held); 0 when configured (on an arm
    with brakes; without them a category 0 stop holds while the joint state is valid)."""
    chatter = -15.0 + 1.9 * (-1.0) ** np.arange(100)
    for reactions, category in (({}, StopCategory.HOLD), ({"force_oscillation": 0}, StopCategory.TORQUE_OFF),
                                ({"force_oscillation": 1}, StopCategory.RAMP_DOWN)):
        s = stage(**reactions)
        run_forces(s, chatter)
        assert s.category == category, (reactions, s.category)
    s = stage(brakes=(False, False), force_oscillation=0)
    run_forces(s, chatter)
    assert s.category == StopCategory.HOLD


def test_off_with_zero_reversals():
    spec = dataclasses.replace(safety_spec(CFG), force_oscillation_reversals=0)
    assert run_forces(SafetyStage(spec, DT), -15.0 + 1.9 * (-1.0) ** np.arange(300)) == []


def _with(**keys) -> str:
    text = embedded_default_text()
    lines = "".join(f"{k} = {v}\n" for k, v in keys.items())
    return text.replace("[safety]\n", "[safety]\n" + lines, 1)


@pytest.mark.parametrize("keys, words", [
    ({"force_oscillation_reversals": -1}, "[safety] force_oscillation_reversals = -1: allowed range is [0"),
    ({"force_oscillation_reversals": 600}, "force_oscillation_reversals = 600: more reversals than the 500 cycles"),
    ({"force_oscillation_window_s": 0}, "[safety] force_oscillation_window_s = 0: allowed range is (0"),
    ({"force_oscillation_min_step_n": 0}, "[safety] force_oscillation_min_step_n = 0: allowed range is (0"),
    ({"force_oscillation_min_step_n": '"x"'}, "[safety] force_oscillation_min_step_n = 'x': must be a finite number"),
    ({"force_loop_recheck_hz": -1}, "[safety] force_loop_recheck_hz = -1: allowed range is [0"),
    ({"force_loop_recheck_hz": 200}, "[safety] force_loop_recheck_hz = 200: allowed range is [0, 83.3"),
])
def test_bad_keys_are_refused_naming_the_key_and_what_is_allowed(keys, words):
    assert "[safety]\n" in embedded_default_text()
    with pytest.raises(ConfigError) as e:
        parse_config(_with(**keys), "test")
    assert words in str(e.value), str(e.value)


def test_the_keys_are_read_and_round_trip():
    cfg = parse_config(_with(force_oscillation_reversals=25, force_oscillation_min_step_n=1.5,
                             force_loop_recheck_hz=2.0), "test")
    assert (cfg.safety.force_oscillation_reversals, cfg.safety.force_oscillation_min_step_n,
            cfg.safety.force_loop_recheck_hz) == (25, 1.5, 2.0)
    assert parse_config(cfg.to_toml(), "again").safety == cfg.safety


# --- the F/T loop's re-check at the measured pose ---------------------------------------------

MODEL = build_model(CFG)
START = np.array(CFG.robot.q_init_rad)
HEAVY = np.array([START[0], math.radians(35.0)])  # 4.5 kg along its heaviest direction


def test_the_check_in_parts_is_the_check_whole():
    """force_loop_steps yields FORCE_LOOP_STEPS - 1 times, then returns force_loop's value."""
    for q, m in ((START, 1.5), (HEAVY, 1.5), (START, 20.0)):
        steps = force_loop_steps(MODEL, q, m * np.eye(2))
        parts = 0
        while True:
            try:
                next(steps)
                parts += 1
            except StopIteration as done:
                loop = done.value
                break
        assert parts == FORCE_LOOP_STEPS - 1
        whole = force_loop(MODEL, q, m * np.eye(2))
        assert loop.gain == whole.gain and loop.mass_range_kg == whole.mass_range_kg


def recheck_stage(**spec) -> SafetyStage:
    s = SafetyStage(dataclasses.replace(safety_spec(CFG), **spec), DT)
    s.set_force_loop(force_loop_check(CFG, MODEL))
    return s


def run_poses(s: SafetyStage, q, M, cycles, law=Law.INERTIA) -> list:
    latched = []
    for k in range(cycles):
        r = s.step(np.zeros(2), q, DQ, G, OK, f_int=np.zeros(6), law=law, inertia=M)
        latched += [(k, fault) for fault, _why in r.new_faults]
    return latched


def test_the_recheck_latches_at_a_pose_where_m_is_outside_and_not_at_one_inside():
    every = int(round(1.0 / (S.force_loop_recheck_hz * DT)))
    M = 1.5 * np.eye(2)
    s = recheck_stage()
    assert run_poses(s, START, M, 3 * every) == []
    s = recheck_stage()
    latched = run_poses(s, HEAVY, M, 3 * every)
    # the first check starts after one period and takes FORCE_LOOP_STEPS cycles
    assert latched == [(every + FORCE_LOOP_STEPS - 2, Fault.FORCE_LOOP_GAIN)], latched
    why = s.latched[Fault.FORCE_LOOP_GAIN]
    assert why.startswith("re-checked as the arm moved: inertia M = [[1.5, 0.0], [0.0, 1.5]]") and \
        "the measured pose q = [10.0, 35.0] deg" in why and "no M = m 1 passes at this pose" in why, why


def test_the_recheck_spreads_its_parts_one_a_cycle(monkeypatch):
    """No cycle carries more than one part of a check, and parts run on FORCE_LOOP_STEPS cycles of
    every period only."""
    import control.rendering

    calls = []
    real = control.rendering.force_loop_steps

    def counted(*a, **k):  # (each part: a next() of the real generator, on the cycle k_now)
        inner = real(*a, **k)
        while True:
            calls.append(k_now[0])
            try:
                part = next(inner)
            except StopIteration as done:
                return done.value
            yield part

    monkeypatch.setattr(control.rendering, "force_loop_steps", counted)
    every = int(round(1.0 / (S.force_loop_recheck_hz * DT)))
    s = recheck_stage()
    k_now = [0]
    for k in range(3 * every + FORCE_LOOP_STEPS):
        k_now[0] = k
        s.step(np.zeros(2), START, DQ, G, OK, f_int=np.zeros(6), law=Law.INERTIA, inertia=1.5 * np.eye(2))
    assert len(calls) == 3 * FORCE_LOOP_STEPS and len(set(calls)) == len(calls), calls
    assert calls[:FORCE_LOOP_STEPS] == list(range(every - 1, every - 1 + FORCE_LOOP_STEPS)), calls


def test_the_recheck_runs_only_under_the_inertia_law_and_its_cause_goes_with_the_law():
    every = int(round(1.0 / (S.force_loop_recheck_hz * DT)))
    M = 1.5 * np.eye(2)
    assert run_poses(recheck_stage(), HEAVY, M, 3 * every, law=Law.STIFFNESS) == []
    s = recheck_stage()
    run_poses(s, HEAVY, M, 2 * every)
    assert Fault.FORCE_LOOP_GAIN in s.latched
    assert s.reset()[0] is False  # the cause is there: M outside at this pose
    run_poses(s, HEAVY, M, 1, law=Law.STIFFNESS)  # the operator switched the law
    ok, why = s.reset()
    assert ok and "cleared force_loop_gain" in why, why
    # at an elbow of 45° (1.86 < m < 2.39 there) a heavier M makes the next check pass: the cause goes
    mid = np.array([START[0], math.radians(45.0)])
    s = recheck_stage()
    run_poses(s, mid, M, 2 * every)
    assert Fault.FORCE_LOOP_GAIN in s.latched and s.reset()[0] is False
    run_poses(s, mid, 2.1 * np.eye(2), every + FORCE_LOOP_STEPS)
    ok, why = s.reset()
    assert ok and "cleared force_loop_gain" in why, why


def test_off_with_zero_hz():
    s = recheck_stage(force_loop_recheck_hz=0.0)
    assert run_poses(s, HEAVY, 1.5 * np.eye(2), 2000) == []
