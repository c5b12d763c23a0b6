"""The safety stage: limits on both sides, each stop category, latching and reset."""
import dataclasses

import numpy as np
import pytest

from hil.config import embedded_default
from hil.controller import safety_spec
from hil.safety import Fault, Health, SafetyStage, StopCategory
from logs.schema import COMMAND_DISABLE, COMMAND_ENABLE, COMMAND_RESET

CFG = embedded_default()
DT = 1e-3
OK = Health(True, True, False, False)
NO_STATE = Health(False, True, False, False)
Q, DQ, G = np.array([0.2, 1.0]), np.array([0.5, -0.3]), np.array([10.0, 3.0])


def stage(brakes=(True, True), **reactions):
    """The embedded config's stage; with brakes on every joint unless told, so that categories 0
    and 1 do what they do on such an arm (without brakes they hold: the tests at the end)."""
    spec = dataclasses.replace(safety_spec(CFG), brakes=brakes)
    spec.reactions.update({Fault[k.upper()]: StopCategory(v) for k, v in reactions.items()})
    return SafetyStage(spec, DT)


def settle(s, tau, n=200, health=OK, q=Q):
    for _ in range(n):
        r = s.step(np.array(tau, dtype=float), q, DQ, G, health)
    return r


@pytest.mark.parametrize("j", [0, 1])
def test_torque_limit_on_both_sides(j):
    lim = CFG.limits.torque_nm[j]
    for sign in (1, -1):
        for frac, clamped in ((0.99, False), (1.0, False), (1.01, True)):
            s = stage()
            tau = np.zeros(2)
            tau[j] = sign * frac * lim
            r = settle(s, tau)
            assert r.tau[j] == pytest.approx(sign * min(frac, 1.0) * lim)
            assert bool(r.flags & Fault.TORQUE_LIMITED) is clamped


def test_torque_rate_limit():
    s = stage()
    r = s.step(np.array([30.0, 0.0]), Q, DQ, G, OK)
    step = CFG.safety.torque_rate_nm_s[0] * DT
    assert r.tau[0] == pytest.approx(step) and r.flags & Fault.RATE_LIMITED
    r = s.step(np.array([30.0, 0.0]), Q, DQ, G, OK)
    assert r.tau[0] == pytest.approx(2 * step)
    small = stage()
    r = small.step(np.array([0.5 * step, 0.0]), Q, DQ, G, OK)
    assert r.tau[0] == 0.5 * step and not r.flags & Fault.RATE_LIMITED


def test_stale_state_needs_n_cycles_then_latches_category_1_ramp_then_disable():
    s = stage(stale_state=1)
    settle(s, [5.0, 2.0])
    for _ in range(CFG.safety.stale_cycles - 1):
        r = s.step(np.array([5.0, 2.0]), Q, DQ, G, NO_STATE)
        assert r.category == -1 and not r.new_faults
    r = s.step(np.array([5.0, 2.0]), Q, DQ, G, NO_STATE)
    assert r.new_faults and r.new_faults[0][0] is Fault.STALE_STATE and r.category == 1
    taus, disables = [r.tau.copy()], []
    for _ in range(int(CFG.safety.ramp_time_s / DT) + 5):
        r = s.step(np.array([5.0, 2.0]), Q, DQ, G, OK)  # data is back: the fault stays latched
        taus.append(r.tau.copy())
        disables.append(r.disable)
    taus = np.array(taus)
    assert np.all(np.diff(np.abs(taus[:, 0])) <= 1e-12)  # monotone ramp down
    assert np.all(taus[-1] == 0.0) and not r.torque_on
    assert disables.count(True) == 1  # the disable is requested once


def test_category_0_is_torque_off_at_once():
    s = stage(drive_fault=0)
    settle(s, [5.0, 2.0])
    r = s.step(np.array([5.0, 2.0]), Q, DQ, G, Health(True, True, True, False))
    assert r.category == 0 and np.all(r.tau == 0.0) and not r.torque_on and r.disable


def test_category_2_holds_with_gravity_and_damping():
    s = stage(joint_limit=2)
    q_out = np.array([np.radians(175.0), 1.0])
    r = settle(s, [5.0, 2.0], n=400, q=q_out)
    assert r.category == 2 and r.torque_on
    np.testing.assert_allclose(r.tau, G - np.array(CFG.safety.hold_damping_nm_s) * DQ)
    assert "joint 1 at 175.0 deg is outside" in s.latched[Fault.JOINT_LIMIT]


def test_latched_fault_needs_reset_with_cause_gone_then_enable():
    s = stage(drive_fault=0)
    s.step(np.zeros(2), Q, DQ, G, Health(True, True, True, False))
    ok, why = s.reset()
    assert not ok and "cause still present: drive_fault" in why  # the drive still reports FAULT
    r = s.step(np.array([1.0, 1.0]), Q, DQ, G, OK)
    assert r.category == 0 and np.all(r.tau == 0.0)  # still latched though the cause is gone
    ok, why = s.enable()
    assert not ok and "reset_fault" in why
    res = s.apply_commands(COMMAND_RESET)
    assert res["reset_fault"][0]
    r = s.step(np.array([1.0, 1.0]), Q, DQ, G, OK)
    assert not r.torque_on  # reset does not re-enable by itself
    res = s.apply_commands(COMMAND_ENABLE)
    assert res["enable"] == (True, "enabled")
    r = s.step(np.array([1.0, 1.0]), Q, DQ, G, OK)
    assert r.torque_on and r.tau[0] > 0


def test_disable_command_turns_torque_off_once():
    s = stage()
    settle(s, [1.0, 1.0])
    s.apply_commands(COMMAND_DISABLE)
    r1 = s.step(np.array([1.0, 1.0]), Q, DQ, G, OK)
    r2 = s.step(np.array([1.0, 1.0]), Q, DQ, G, OK)
    assert not r1.torque_on and r1.disable and not r2.disable and np.all(r2.tau == 0)


def test_non_finite_law_output_never_reaches_the_drives():
    s = stage(non_finite=0)
    r = s.step(np.array([np.nan, 1.0]), Q, DQ, G, OK)
    assert np.all(np.isfinite(r.tau)) and np.all(r.tau == 0.0) and r.flags & Fault.NON_FINITE


def test_large_finite_torques_are_not_non_finite_and_flags_are_faults():
    s = stage()
    with np.errstate(over="ignore"):  # τ·τ overflows (and would warn); τ itself is finite
        r = s.step(np.array([1e200, 0.0]), Q, DQ, G, OK)
    assert not r.flags & Fault.NON_FINITE and isinstance(r.flags, Fault)
    assert r.flags == Fault.TORQUE_LIMITED | Fault.RATE_LIMITED
    r = s.step(np.array([np.nan, 0.0]), Q, DQ, G, OK)
    assert r.flags & Fault.NON_FINITE and isinstance(r.flags, Fault)


def _reference(tau, prev, limit, rate, qmin, qmax, q, ramp=False):
    """The stage's clamp and joint-limit test as whole-array numpy operations (what the
    per-joint float loops stand in for)."""
    flags = 0
    outside = (q < qmin) | (q > qmax)
    if outside.any():
        flags |= int(Fault.JOINT_LIMIT)
    clamped = np.minimum(np.maximum(tau, -limit), limit)
    if (clamped != tau).any():
        flags |= int(Fault.TORQUE_LIMITED)
    delta = clamped - prev
    step = np.minimum(np.maximum(delta, -rate), rate)
    if not ramp and (step != delta).any():
        return prev + step, flags | int(Fault.RATE_LIMITED), outside
    return clamped, flags, outside


def test_per_joint_clamp_is_the_array_clamp_bit_for_bit():
    """Random torques around the limits (exactly at them, beyond, ±0.0; NaN goes to the
    non-finite fault) and joints around their range: the same torque bits and flags as the
    array form, cycle after cycle."""
    rng = np.random.default_rng(11)
    s = stage(joint_limit=2)
    lim, rate = s.limit, s.rate
    specials = [0.0, -0.0, 1.0, -1.0]
    for k in range(4000):
        base = rng.choice([0.01, 1.0, 100.0])
        tau = rng.normal(0, base * lim)
        for j in range(tau.size):
            r = rng.random()
            if r < 0.1:
                tau[j] = rng.choice([lim[j], -lim[j], np.nextafter(lim[j], np.inf), -np.nextafter(lim[j], np.inf)])
            elif r < 0.2:
                tau[j] = rng.choice(specials) * lim[j]
            elif r < 0.3:
                tau[j] = s._tau_prev[j] + rng.choice([rate[j], -rate[j], 0.0])
        q = rng.normal(0, 1.2, tau.size)
        if rng.random() < 0.1:
            q[rng.integers(q.size)] = rng.choice([s.qmin[0], s.qmax[0]])
        prev = s._tau_prev.copy()
        want, flags, outside = _reference(tau, prev, lim, rate, s.qmin, s.qmax, q)
        r = s.step(tau, q, DQ, G, OK)
        if s.latched:  # a joint left its range: category 2 holds (its own torque); start again
            assert outside.any() and Fault.JOINT_LIMIT in s.latched
            s = stage(joint_limit=2)
            continue
        assert not outside.any()
        assert r.tau.tobytes() == want.tobytes()
        assert int(r.flags) == flags


@pytest.mark.parametrize("reaction", [0, 1, 2])
def test_writing_into_a_given_array_is_the_same_stage(reaction):
    """step(..., out=array) (the loop's cycle record): the same torques, flags and state as
    without, through limits, rate limits, a stale-state fault of each stop category, reset and
    enable; the torque is the array whenever torque is on."""
    a, b = stage(stale_state=reaction), stage(stale_state=reaction)
    out = np.full(2, np.nan)
    rng = np.random.default_rng(reaction)
    for k in range(300):
        health = NO_STATE if 100 <= k < 110 else OK
        if k == 150:
            assert a.apply_commands(COMMAND_RESET) == b.apply_commands(COMMAND_RESET)
        if k == 160:
            assert a.apply_commands(COMMAND_ENABLE) == b.apply_commands(COMMAND_ENABLE)
        tau = rng.uniform(-1.5, 1.5, 2) * np.array(CFG.limits.torque_nm)
        ra, rb = a.step(tau, Q, DQ, G, health), b.step(tau, Q, DQ, G, health, out=out)
        assert ra.tau.tobytes() == rb.tau.tobytes() and ra[1:] == rb[1:], k
        assert (rb.tau is out) == rb.torque_on
        assert a._tau_prev.tobytes() == b._tau_prev.tobytes()


# --- arms without brakes, limits beyond torque, joint-limit recovery (issue 20) --------------------

def test_without_brakes_a_category_0_stop_holds_gravity_while_the_state_is_valid():
    s = stage(brakes=(True, False), drive_fault=0)
    settle(s, [5.0, 2.0])
    first = s.step(np.array([5.0, 2.0]), Q, DQ, G, Health(True, True, True, False))
    r = settle(s, [5.0, 2.0], n=50, health=Health(True, True, True, False))  # (the rate limit's steps)
    assert r.torque_on and not r.disable and r.category == 2 and not first.disable
    np.testing.assert_allclose(r.tau, G - np.array(CFG.safety.hold_damping_nm_s) * DQ)
    (fault, why), = first.new_faults
    assert fault is Fault.DRIVE_FAULT and "holding gravity: joint(s) 2 have no brake" in why


def test_without_brakes_torque_drops_only_when_the_state_is_lost_and_the_event_says_the_arm_may_fall():
    s = stage(brakes=(), bus_error=1, stale_state=0)
    settle(s, [5.0, 2.0])
    r = s.step(np.array([5.0, 2.0]), Q, DQ, G, Health(True, True, False, True))  # bus error: held
    assert r.category == 2 and r.torque_on
    for _ in range(CFG.safety.stale_cycles):
        r = s.step(np.array([5.0, 2.0]), Q, DQ, G, Health(False, True, False, False))
    assert r.category == 0 and not r.torque_on and r.disable and np.all(r.tau == 0.0)
    assert any("joint(s) 1, 2 have no brake and the arm may fall" in why for _, why in r.new_faults), r.new_faults
    r = s.step(np.array([5.0, 2.0]), Q, np.array([np.nan, 0.0]), G, OK)  # a non-finite velocity is no state
    assert not r.torque_on and not r.new_faults  # said once


def test_with_brakes_everywhere_category_0_is_still_torque_off():
    s = stage(brakes=(True, True), drive_fault=0)
    r = s.step(np.array([5.0, 2.0]), Q, DQ, G, Health(True, True, True, False))
    assert r.category == 0 and not r.torque_on and "brake" not in r.new_faults[0][1]


def speed_stage(**kw):
    spec = dataclasses.replace(safety_spec(CFG), brakes=(True, True), **kw)
    return SafetyStage(spec, DT)


def test_a_joint_faster_than_its_limit_latches_joint_speed_with_its_reaction():
    s = speed_stage(joint_speed_max_rad_s=(2.0, 3.0))
    r = s.step(np.zeros(2), Q, np.array([1.99, -2.99]), G, OK)
    assert not r.new_faults
    r = s.step(np.zeros(2), Q, np.array([1.0, -3.01]), G, OK)
    (fault, why), = r.new_faults
    assert fault is Fault.JOINT_SPEED and "joint 2 at -3.01 rad/s is faster than its limit 3 rad/s" in why
    assert r.category == CFG_REACTION("joint_speed")


def CFG_REACTION(name):
    return dict(CFG.safety.reactions)[name]


def _vibrate(s, freq_hz, amp, n, start=0):
    """Joint 1's velocity a sine at freq_hz of amplitude amp [rad/s] for n cycles; the results."""
    out = []
    for k in range(start, start + n):
        w = amp * np.sin(2 * np.pi * freq_hz * k * DT)
        out.append(s.step(np.zeros(2), Q, np.array([w, 0.0]), G, OK))
    return out


def test_a_vibrating_joint_latches_oscillation_and_slow_motion_does_not():
    kw = dict(oscillation_reversals=10, oscillation_window_s=0.5, oscillation_min_speed_rad_s=0.05)
    calm = speed_stage(**kw)
    assert not any(r.new_faults for r in _vibrate(calm, 4.0, 1.0, 3000))  # 8 reversals a window: motion
    tiny = speed_stage(**kw)
    assert not any(r.new_faults for r in _vibrate(tiny, 40.0, 0.04, 3000))  # below the minimum speed
    shaking = speed_stage(**kw)
    res = _vibrate(shaking, 40.0, 0.5, 1000)
    first = next(k for k, r in enumerate(res) if r.new_faults)
    assert first < 1000 * 0.5 * 2  # within two windows
    (fault, why), = res[first].new_faults
    assert fault is Fault.OSCILLATION and "joint 1 reversed its velocity 10 times within 0.5 s" in why
    off = speed_stage(oscillation_reversals=0)
    assert not any(r.new_faults for r in _vibrate(off, 40.0, 0.5, 1000))


def test_a_joint_limit_reset_outside_the_range_recovers_toward_it():
    s = stage(joint_limit=2)
    hi = CFG.safety.joint_max_rad[0]
    q_out = np.array([hi + 0.05, 1.0])
    r = s.step(np.array([1.0, 1.0]), q_out, DQ, G, OK)
    assert Fault.JOINT_LIMIT in s.latched
    ok, why = s.reset()
    assert ok and "joint(s) 1 outside their range: recovering" in why, why
    assert s.enable()[0]
    for _ in range(50):  # torque outward (positive, above the upper limit) is removed; inward passes
        r = s.step(np.array([3.0, 1.0]), q_out, DQ, G, OK)
        assert r.tau[0] == 0.0 and r.tau[1] > 0 and not r.new_faults
    r = settle(s, [-3.0, 1.0], n=300, q=q_out)
    assert r.tau[0] == pytest.approx(-3.0) and r.category == -1
    r = s.step(np.array([3.0, 1.0]), np.array([hi - 0.01, 1.0]), DQ, G, OK)  # back inside: ordinary again
    assert not s.recovering and r.tau[0] > -3.0
    s.step(np.array([3.0, 1.0]), q_out, DQ, G, OK)
    assert Fault.JOINT_LIMIT in s.latched  # out again after recovering: a new fault


def test_a_recovering_joint_that_goes_further_out_latches_again():
    s = stage(joint_limit=2)
    hi = CFG.safety.joint_max_rad[0]
    s.step(np.zeros(2), np.array([hi + 0.05, 1.0]), DQ, G, OK)
    assert s.reset()[0] and s.enable()[0]
    r = s.step(np.zeros(2), np.array([hi + 0.06, 1.0]), DQ, G, OK)
    assert not r.new_faults  # within the margin
    r = s.step(np.zeros(2), np.array([hi + 0.05 + 0.02, 1.0]), DQ, G, OK)
    assert r.new_faults and r.new_faults[0][0] is Fault.JOINT_LIMIT


def test_an_end_point_faster_than_its_limit_latches_endpoint_speed():
    s = speed_stage(endpoint_speed_max_m_s=0.5, linear_dims=2)
    r = s.step(np.zeros(2), Q, DQ, G, OK, v_task=np.array([0.3, 0.39]))
    assert not r.new_faults  # 0.494 m/s
    r = s.step(np.zeros(2), Q, DQ, G, OK, v_task=np.array([0.3, 0.41, 9.0]))  # only the linear part counts
    (fault, why), = r.new_faults
    assert fault is Fault.ENDPOINT_SPEED and "the end-point at 0.508 m/s is faster than its limit 0.5 m/s" in why
    assert r.category == CFG_REACTION("endpoint_speed") == 2
    nan = speed_stage(endpoint_speed_max_m_s=0.5, linear_dims=2)
    assert not nan.step(np.zeros(2), Q, DQ, G, OK, v_task=np.array([np.nan, 0.0])).new_faults


def test_a_contact_force_above_its_limit_latches_contact_force():
    s = speed_stage(contact_force_max_n=40.0)
    f = np.array([30.0, 20.0, 10.0, 99.0, 99.0, 99.0])  # 37.4 N; the torques do not count
    assert not s.step(np.zeros(2), Q, DQ, G, OK, f_int=f).new_faults
    r = s.step(np.zeros(2), Q, DQ, G, OK, f_int=f * np.array([1, 1, 2, 1, 1, 1]))
    (fault, why), = r.new_faults
    assert fault is Fault.CONTACT_FORCE and "contact force 41.2 N is above its limit 40 N" in why
