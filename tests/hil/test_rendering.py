"""Gains the sampled loop can render (control/rendering.py; docs/safety.md; issue 20).

The closed form against the closed loop's own eigenvalues, the mobility bound against W(q), the
refusals' wording, and the lockstep sim: a damping just inside the bound renders without
oscillation, and one beyond it (past the check, to show what the check prevents) chatters.
"""
import dataclasses
import math

import numpy as np
import pytest
from conftest import run_cycles, steady
from hypothesis import assume, given, settings
from hypothesis import strategies as st

from control.mobility import endpoint_mobility
from control.rendering import (
    GainCheck, closed_loop_update, damping_max, damping_min, mobility_bound, scalar_stable, spectral_radius,
)
from hil.config import embedded_default
from hil.controller import build_model
from hil.errors import ConfigError
from hil.safety import Fault
from hil.service import Service
from logs.reader import iter_cycles


@given(k=st.floats(1e-4, 1.0), b=st.floats(1e-4, 1.5), delay=st.sampled_from([0, 1]))
@settings(max_examples=400, deadline=None)
def test_the_closed_form_is_the_closed_loops_stability(k, b, delay):
    """Jury's region (module doc) decides exactly what the eigenvalues decide, away from its edge."""
    A = closed_loop_update(np.array([[1.0]]), np.array([[k]]), np.array([[b]]), 1.0, delay)
    rho = spectral_radius(A)
    if abs(rho - 1.0) > 1e-6:
        assert scalar_stable(k, b, delay) == (rho < 1.0), (k, b, rho)


def test_the_characteristic_polynomial_is_the_documented_one():
    k, b = 0.03, 0.2
    A = closed_loop_update(np.array([[1.0]]), np.array([[k]]), np.array([[b]]), 1.0, 1)
    assert np.allclose(np.poly(A), [1.0, -2.0, 1.0 + b + k / 2, k / 2 - b])


def test_the_closed_forms_for_a_damper_and_for_a_spring():
    m, T = 0.5, 0.004
    assert damping_max(m, T, margin=1.0) == pytest.approx(m / T)            # delay 1: B < m/T
    assert damping_max(m, T, margin=1.0, delay_cycles=0) == pytest.approx(2 * m / T)
    assert damping_max(m, T, margin=2.0) == pytest.approx(m / (2 * T))
    assert damping_min(300.0, T) == pytest.approx(1.5 * 300.0 * T)
    one = np.array([[1.0 / m]])
    for B, stable in ((0.99 * m / T, True), (1.01 * m / T, False)):
        assert (spectral_radius(closed_loop_update(one, np.array([[1.0]]), np.array([[B]]), T)) < 1) == stable  # K = 1 N/m: a damper


def test_the_mobility_bound_dominates_W_at_every_sampled_pose(arm):
    model, lo, hi, cfg = arm
    D, where = mobility_bound(model, lo, hi, samples=256, seed=3, poses=(cfg.robot.q_init_rad,))
    assert np.count_nonzero(D - np.diag(np.diag(D))) == 0
    rng = np.random.default_rng(3)
    for q in [np.array(cfg.robot.q_init_rad)] + list(lo + (hi - lo) * rng.random((256, lo.size))):
        assert np.linalg.eigvalsh(D - endpoint_mobility(model, q)).min() >= -1e-12
    for axis, q in enumerate(where):  # the pose it names is where that axis's bound came from
        assert np.sum(np.abs(endpoint_mobility(model, q)), axis=1)[axis] == pytest.approx(D[axis, axis])


@pytest.fixture(scope="module")
def arm():
    """The embedded 2-link arm: its model and joint range."""
    cfg = embedded_default()
    return build_model(cfg), np.array(cfg.safety.joint_min_rad), np.array(cfg.safety.joint_max_rad), cfg


@pytest.fixture(scope="module")
def check_250(arm):
    model, lo, hi, cfg = arm
    D, _ = mobility_bound(model, lo, hi, poses=(cfg.robot.q_init_rad,))
    return GainCheck(D, 250.0)


def test_at_250_hz_the_issues_damping_is_refused_naming_gain_bound_and_rate(check_250):
    K = 300.0 * np.eye(2)
    msg = check_250.problem(K, 500.0 * np.eye(2))
    assert msg is not None and "damping B[0][0] = 500 exceeds" in msg and "250 Hz" in msg, msg
    bound = float(msg.split("exceeds ")[1].split(",")[0])
    assert bound == pytest.approx(check_250.damping_max()[0], rel=1e-3)
    assert check_250.problem(K, 250.0 * np.eye(2)) is not None
    assert check_250.problem(K, 30.0 * np.eye(2)) is None


def test_a_spring_without_damping_is_refused_and_named(check_250):
    msg = check_250.problem(3000.0 * np.eye(2), 0.5 * np.eye(2))
    assert msg is not None and "too low for stiffness K[0][0] = 3000" in msg and "B > 18" in msg, msg


@given(kd=st.lists(st.floats(1.0, 5000.0), min_size=2, max_size=2),
       bd=st.lists(st.floats(0.1, 500.0), min_size=2, max_size=2), off=st.floats(-0.9, 0.9))
@settings(max_examples=200, deadline=None)
def test_accepted_gains_are_stable_at_every_sampled_pose(check_250, arm, kd, bd, off):
    """What the check accepts on the bound is stable on the arm's own W at sampled poses (with the
    margin), coupled gains included."""
    K = np.diag(kd)
    B = np.diag(bd)
    B[0, 1] = B[1, 0] = off * min(bd)  # symmetric, positive definite
    if check_250.problem(K, B) is not None:
        return
    model, lo, hi, _ = arm
    for q in lo + (hi - lo) * np.random.default_rng(int(kd[0])).random((16, lo.size)):
        W = check_250.margin * endpoint_mobility(model, q)
        assert spectral_radius(closed_loop_update(W, K, B, check_250.period_s)) < 1.0, (q, K, B)


def _run_service(cfg, path, seconds=2.0, ft_noise_n=0.0) -> dict:
    """Start, run ``seconds`` of cycles (counted: the lockstep embedded arm's seconds, whatever this
    machine's load) and stop the in-process loop of ``cfg``; the faults latched, with their reasons.
    ft_noise_n: the simulated F/T sensor's Gaussian noise [N] (then quantised by its frame)."""
    cfg = steady(cfg)
    service = Service(cfg, path)
    if ft_noise_n:
        from sim_target.sensors import FtSensor, SensorSpec

        service.embedded[0].ft_sensor = FtSensor(SensorSpec(ft_noise_force_n=ft_noise_n, seed=11))
    try:
        service.loop.startup()
        run_cycles(service.loop, round(seconds * cfg.loop.rate_hz))
        service.loop.shutdown()
    finally:
        service.close()
    return dict(service.loop.safety.latched)


def _run_at_250_hz(cfg, B, path, monkeypatch=None, monitor=True):
    """2 s of the embedded arm at 250 Hz with damping B; with ``monkeypatch``, past the gain
    check (to show what it prevents); ``monitor`` False: the oscillation monitor off too."""
    cfg = dataclasses.replace(
        cfg, loop=dataclasses.replace(cfg.loop, rate_hz=250.0),
        controller=dataclasses.replace(cfg.controller, damping_n_s_m=((B, 0.0), (0.0, B))),
        safety=dataclasses.replace(cfg.safety, oscillation_reversals=cfg.safety.oscillation_reversals if monitor else 0))
    if monkeypatch is not None:
        import hil.loop
        monkeypatch.setattr(hil.loop, "check_config_gains", lambda cfg, check: None)
    _run_at_250_hz.latched = _run_service(cfg, path)
    recs = list(iter_cycles(path))
    v = np.array([r["v"] for r in recs])
    tau = np.array([r["tau_limited"] for r in recs])
    late = slice(len(recs) // 2, None)  # the second second: the start-up step has settled
    moving = np.abs(v[late]) > 1e-4  # [m/s]: sign changes of a settled arm's rounding are not motion
    signs = np.where(moving, np.sign(v[late]), 0.0)
    reversals = int(sum(np.sum(np.diff(c[c != 0]) != 0) for c in signs.T))
    return reversals, float(np.ptp(tau[late], axis=0).max()), len(recs)


def test_lockstep_sim_a_damping_just_inside_renders_without_oscillation(embedded_cfg, tmp_path, check_250,
                                                                        monkeypatch):
    """The start-up step to X0 at 250 Hz with B at 95 % of the bound: the end-point settles, and its
    velocity does not alternate, no fault; B past the bound (run past the check and with the
    oscillation monitor off) chatters; with the monitor on, it latches oscillation."""
    B_in = 0.95 * float(check_250.damping_max().min())
    assert check_250.problem(300.0 * np.eye(2), B_in * np.eye(2)) is None
    reversals, swing, n = _run_at_250_hz(embedded_cfg, B_in, tmp_path / "inside.mcap")
    assert n == 500 and not _run_at_250_hz.latched, _run_at_250_hz.latched
    print(f"B = {B_in:.1f}: {reversals} velocity reversals, torque swing {swing:.3g} N m")
    assert reversals <= 4 and swing < 1.0, (reversals, swing)
    assert check_250.problem(300.0 * np.eye(2), 250.0 * np.eye(2)) is not None
    with pytest.raises(ConfigError, match="damping B.0..0. = 250 exceeds"):
        Service(dataclasses.replace(embedded_cfg, loop=dataclasses.replace(embedded_cfg.loop, rate_hz=250.0),
                                    controller=dataclasses.replace(embedded_cfg.controller,
                                                                   damping_n_s_m=((250.0, 0.0), (0.0, 250.0)))),
                tmp_path / "refused.mcap")
    reversals, swing, n = _run_at_250_hz(embedded_cfg, 250.0, tmp_path / "outside.mcap", monkeypatch, monitor=False)
    print(f"B = 250: {reversals} velocity reversals, torque swing {swing:.3g} N m")
    assert reversals > 50 and swing > 5.0, (reversals, swing)
    _run_at_250_hz(embedded_cfg, 250.0, tmp_path / "monitored.mcap", monkeypatch)
    assert Fault.OSCILLATION in _run_at_250_hz.latched, _run_at_250_hz.latched


def test_at_250_hz_a_setpoint_with_b_500_is_refused_naming_damping_and_bound_and_b_30_accepted(embedded_cfg,
                                                                                                  tmp_path):
    """Issue 20's case through the loop: setpoints over Zenoh to the embedded arm at 250 Hz."""
    from test_loop_inprocess import run_with

    from logs.reader import iter_messages
    from logs.schema import TOPIC_SETPOINT

    cfg = dataclasses.replace(embedded_cfg, loop=dataclasses.replace(embedded_cfg.loop, rate_hz=250.0))
    path = tmp_path / "run.mcap"
    run_with(cfg, path, [{"B": 500.0}, {"B": 30.0}], 250)
    verdicts = [m for _t, m in iter_messages(path, TOPIC_SETPOINT)]
    assert [v["accepted"] for v in verdicts] == [False, True], verdicts
    why = verdicts[0]["error"]
    assert "damping B[0][0] = 500 exceeds 46.28" in why and "250 Hz" in why, why


def test_a_config_whose_gains_the_loop_cannot_render_is_refused_at_check(tmp_path):
    import subprocess
    import sys

    from hil.config import embedded_default_text

    text = embedded_default_text().replace("rate_hz = 1000", "rate_hz = 100")
    assert "rate_hz = 100\n" in text
    cfg = tmp_path / "slow.toml"
    cfg.write_text(text.replace('reply_timeout_us = 500', 'reply_timeout_us = 6000'))
    p = subprocess.run([sys.executable, "-m", "hil.cli", "run", "--config", str(cfg), "--check"],
                       capture_output=True, text=True, timeout=240)
    assert p.returncode == 2, p.stdout + p.stderr
    assert "damping B[0][0] = 30 exceeds 18.51" in p.stderr and "100 Hz" in p.stderr, p.stderr


def _press_wall(cfg, wall_stiffness, path):
    """2 s at 250 Hz pressing X0 5 cm into a wall at x = 0.5 m of the given stiffness (B = 30,
    inside the check); the faults latched."""
    cfg = dataclasses.replace(
        cfg, loop=dataclasses.replace(cfg.loop, rate_hz=250.0),
        controller=dataclasses.replace(cfg.controller, x0_m=(0.55, 0.55)),
        sim=dataclasses.replace(cfg.sim, wall_x_m=0.5, wall_stiffness_n_m=wall_stiffness, substeps=16),
        # the impact's force peak would latch contact_force first and stop the push: the limit is
        # raised here so that the monitor alone is what stops the chatter
        safety=dataclasses.replace(cfg.safety, contact_force_max_n=1e4))
    return _run_service(cfg, path)


def test_the_oscillation_monitor_stops_what_validation_cannot_rule_out(embedded_cfg, tmp_path):
    """B = 30 N s/m at 250 Hz passes the check, but against a wall of 10^6 N/m (far stiffer than
    anything the check models) the contact chatters: the monitor latches oscillation. Against
    the demo's 5000 N/m wall it does not."""
    assert _press_wall(embedded_cfg, 5000.0, tmp_path / "soft.mcap") == {}
    assert Fault.OSCILLATION in _press_wall(embedded_cfg, 1e6, tmp_path / "stiff.mcap")


def test_a_coupled_lightly_damped_pair_is_refused_along_its_weakest_direction(check_250):
    """The case hypothesis found: K = diag(1, 125), B = [[1, .5], [.5, 1]] at 250 Hz passed on the
    bound's diagonal and grew at some poses; B's smallest eigenvalue 0.5 is below 3 K T / 2 = 0.75."""
    msg = check_250.problem(np.diag([1.0, 125.0]), np.array([[1.0, 0.5], [0.5, 1.0]]))
    assert msg is not None and "smallest eigenvalue 0.5" in msg and "B > 0.75" in msg, msg


# --- the inertia law's M against its F/T loop (ForceLoopCheck) ---------------------------------

# A pose of the embedded arm whose heaviest direction is the wall's normal (x): q = (-60°, 60°),
# the end-point at (0.65, -0.433) m, 2.57 kg along x, 0.49 kg across.
CONTACT_Q = (-math.pi / 3, math.pi / 3)


def test_the_rigid_contact_force_loop_is_z2_equals_1_minus_mu(arm):
    """Against a rigid contact, the force sampled two periods on is (1 − μ) times today's plus a
    constant: the measured force sequence of the law's own torque, computed here by the static
    balance of a held torque, follows it exactly, and μ is Λ/m along the contact's direction."""
    from control.inertia_shaping import inertia_shaping
    from control.laws import Setpoint

    model, *_ = arm
    q = np.array(CONTACT_Q)
    m = 1.7
    sp = Setpoint(model.endpoint(q) + np.array([0.05, 0.0]), np.zeros(2), 300.0 * np.eye(2), 30.0 * np.eye(2),
                  m * np.eye(2))
    u = np.array([1.0, 0.0])  # the wall's normal: the arm cannot move along it
    W = endpoint_mobility(model, q)
    J = model.kinematics(q, np.zeros(2)).J
    lam_u = 1.0 / (u @ W @ u)
    f = [0.0, 0.0]  # the measured force along u, two periods of delay from sample to sample
    for _ in range(30):
        t = inertia_shaping(model, q, np.zeros(2), sp, f[-2] * u, gravity_compensation=False)
        # the arm at rest against the wall: W (J'^-1 τ along u) + W f_wall u = 0 along u
        a_free = u @ (J @ np.linalg.solve(model.mass_matrix(q), t.tau))
        f.append(-a_free * lam_u)
    mu = (u @ (J @ np.linalg.pinv(J)) @ u) * lam_u / m
    steady = -300.0 * 0.05
    for k in range(4, len(f)):
        assert f[k] - steady == pytest.approx((1.0 - mu) * (f[k - 2] - steady), abs=1e-9)


def test_the_force_loop_check_names_the_inertia_its_bound_and_the_rate(arm):
    """At the start pose M = 2 (the configs') and 1.5 (the demo's) pass; M = 1 is past the rigid
    contact's own bound (gain 1.2), M = 20 past the margin on the light side; the reason names M,
    the gain, its bound and the rate."""
    from hil.controller import gain_check

    model, _lo, _hi, cfg = arm
    check = gain_check(cfg, model).force_loop
    assert check.problem(2.0 * np.eye(2)) is None and check.problem(1.5 * np.eye(2)) is None
    why = check.problem(1.0 * np.eye(2))
    assert why is not None and "inertia M = [[1.0, 0.0], [0.0, 1.0]]" in why and "is 1.2 along" in why, why
    assert "1000 Hz" in why and "below 0.8" in why and "1.22 < m < 2.49 kg" in why, why
    assert check.problem(20.0 * np.eye(2)) is not None
    lo, hi = check.inertia_range_kg(check_range := tuple(
        __import__("control.rendering", fromlist=["force_loop"]).force_loop(model, check.pose, np.eye(2)).mass_range_kg))
    for m, ok in ((lo * 1.001, True), (lo * 0.999, False), (hi * 0.999, True), (hi * 1.001, False)):
        assert (check.problem(m * np.eye(2)) is None) == ok, (m, check_range)


def test_the_inertia_laws_k_and_b_check_stays_on_m(arm):
    """for_inertia is unchanged by the F/T loop's check: K and B are checked on M alone."""
    from hil.controller import gain_check

    model, _lo, _hi, cfg = arm
    check = gain_check(cfg, model)
    on_m = check.for_inertia(2.0 * np.eye(2))
    assert on_m.force_loop is None and np.allclose(on_m.W_bound, 0.5 * np.eye(2))
    assert on_m.damping_max() == pytest.approx(damping_max(2.0, 1e-3, 2.0))


def _press_with_inertia(cfg, m, path, monkeypatch=None, ft_noise_n=0.0, **safety):
    """3 s of the inertia law with M = m 1 at CONTACT_Q, X0 pressed 5 cm into a stiff, well damped
    wall (10⁷ N/m, 3·10⁴ N s/m: its contact settles within a period at 1 kHz, as a rigid one does)
    on the end-point; with ``monkeypatch``,
    past the gain check; ``safety``: [safety] keys. (force swing, how often its change alternates,
    faults, cycles, mean force, in the second half; ``.records``: every cycle's f_int[0],
    fault_flags and stop_category)"""
    from hil.config import Law

    model = build_model(cfg)
    x = model.endpoint(np.array(CONTACT_Q))
    cfg = dataclasses.replace(
        cfg, robot=dataclasses.replace(cfg.robot, q_init_rad=CONTACT_Q),
        controller=dataclasses.replace(cfg.controller, law=Law.INERTIA, x0_m=(float(x[0]) + 0.05, float(x[1])),
                                       inertia_kg=((m, 0.0), (0.0, m))),
        sim=dataclasses.replace(cfg.sim, wall_x_m=float(x[0]), wall_stiffness_n_m=1e7, wall_damping_n_s_m=3e4,
                                substeps=64),
        safety=dataclasses.replace(cfg.safety, contact_force_max_n=1e4, **safety))
    if monkeypatch is not None:
        import hil.loop
        monkeypatch.setattr(hil.loop, "check_config_gains", lambda cfg, check: None)
    latched = _run_service(cfg, path, 3.0, ft_noise_n)
    recs = list(iter_cycles(path))
    f = np.array([r["f_int"][0] for r in recs])
    _press_with_inertia.records = (f, np.array([r["fault_flags"] for r in recs]),
                                   np.array([r["stop_category"] for r in recs]))
    late = f[len(f) // 2:]
    step = np.diff(late)
    step = step[np.abs(step) > 1e-3]  # [N]: the settled force's rounding is not a vibration
    alternating = float(np.mean(np.diff(np.sign(step)) != 0)) if step.size > 1 else 0.0
    return float(np.ptp(late)), alternating, latched, len(f), float(np.mean(late))


def test_lockstep_sim_an_inertia_just_inside_the_force_loop_bound_presses_a_wall_without_oscillation(
        embedded_cfg, tmp_path, monkeypatch):
    """The inertia law pressing a near-rigid wall along the arm's heaviest direction: M just inside
    the check (at the pose) settles to the spring's force, no fault; just outside is refused at
    construction; past the rigid contact's own bound (run around the check) the contact chatters
    (the force monitors off: what they stop is the next test's)."""
    from control.rendering import force_loop
    from hil.controller import gain_check

    model = build_model(embedded_cfg)
    check = dataclasses.replace(gain_check(embedded_cfg, model).force_loop, pose=np.array(CONTACT_Q))
    lo, _hi = check.inertia_range_kg(force_loop(model, np.array(CONTACT_Q), np.eye(2)).mass_range_kg)
    assert 1.40 < lo < 1.45, lo
    swing, alternating, latched, n, f_mean = _press_with_inertia(embedded_cfg, 1.01 * lo, tmp_path / "inside.mcap")
    print(f"M = {1.01 * lo:.3f}: F/T swing {swing:.3g} N, alternating {alternating:.2f}, mean {f_mean:.3g} N")
    assert n >= 300 and not latched, (n, latched)  # (cycles as the machine's load allows)
    assert swing < 0.5 and f_mean == pytest.approx(-15.0, rel=0.05), (swing, f_mean)  # K (X0 - X) = 15 N
    with pytest.raises(ConfigError, match=r"inertia M = .*F/T loop's gain .* 1000 Hz"):
        _press_with_inertia(embedded_cfg, 0.99 * lo, tmp_path / "refused.mcap")
    # μ = 2.3: the force alternates every cycle, held at ±2 N only by the torque-rate limit
    swing, alternating, latched, n, _ = _press_with_inertia(embedded_cfg, 1.1, tmp_path / "outside.mcap", monkeypatch,
                                                            force_oscillation_reversals=0, force_loop_recheck_hz=0.0)
    print(f"M = 1.1 past the check: F/T swing {swing:.3g} N, alternating {alternating:.2f}, faults {latched}")
    assert swing > 2.0 and alternating > 0.9, (swing, alternating)
    assert not latched, latched  # the joint-velocity monitor and the contact-force limit do not see it


def _force_reversals(f, floor, window):
    """The force monitor's count, offline: per window of cycles, the sign reversals of the force's
    changes larger than ``floor``; the largest count of any window."""
    d = np.diff(f)
    worst = 0
    sign = 0
    for start in range(0, len(d), window):
        count = 0
        for x in d[start:start + window]:
            s = 1 if x > floor else -1 if x < -floor else 0
            if s and s != sign:
                count += bool(sign)
                sign = s
        worst = max(worst, count)
    return worst


def test_lockstep_sim_the_force_oscillation_monitor_stops_the_wall_chatter_the_joint_monitor_cannot_see(
        embedded_cfg, tmp_path, monkeypatch):
    """M = 1.1 kg (μ ≈ 2.3) past the F/T-loop check against the near-rigid wall, with the pose
    re-check off so that the force monitor alone acts: force_oscillation latches within a window
    and the reversal count of the chatter's start (the counts restart every window), and its
    reaction is the configured one (2, hold, by default; 0, torque off, when configured on an arm
    with brakes). The joint-velocity monitor does not latch; replay --verify is bit-exact."""
    s = embedded_cfg.safety
    window = int(round(s.force_oscillation_window_s * embedded_cfg.loop.rate_hz))
    for reaction, category in ((None, 2), (0, 0)):
        safety = {"force_loop_recheck_hz": 0.0}
        if reaction is not None:
            safety["reactions"] = tuple((f, (reaction if f == "force_oscillation" else c)) for f, c in s.reactions)
            safety["brakes"] = (True, True)  # (without brakes a category 0 stop holds: docs/safety.md)
        _swing, _alt, latched, _n, _ = _press_with_inertia(embedded_cfg, 1.1, tmp_path / f"chatter{reaction}.mcap",
                                                           monkeypatch, **safety)
        f, flags, categories = _press_with_inertia.records
        assert Fault.FORCE_OSCILLATION in latched and Fault.OSCILLATION not in latched, latched
        assert "contact is chattering" in latched[Fault.FORCE_OSCILLATION], latched
        tripped = int(np.flatnonzero(flags & int(Fault.FORCE_OSCILLATION))[0])
        # the chatter's start: the first change larger than the monitor's floor whose sign the next reverses
        d = np.diff(f)
        big = np.abs(d) > s.force_oscillation_min_step_n
        start = int(np.flatnonzero(big[:-1] & big[1:] & (np.sign(d[:-1]) != np.sign(d[1:])))[0])
        print(f"reaction {category}: chatter from cycle {start}, force_oscillation at cycle {tripped}")
        assert 0 < tripped - start <= window + s.force_oscillation_reversals + 1, (start, tripped)
        assert set(categories[tripped:].tolist()) == {category}, set(categories[tripped:].tolist())
    from hil.replay import verify  # the stage re-runs the monitor over the recorded F/T samples

    assert verify(tmp_path / "chatter0.mcap")["bit_exact"]


def test_lockstep_sim_a_contact_that_settles_does_not_trip_the_force_monitor_nor_does_sensor_noise(
        embedded_cfg, tmp_path):
    """M inside the bound (1.01 of it at the pose) pressing the near-rigid wall, every monitor on,
    the F/T sensor ideal and then with 0.05 N of Gaussian noise (five times the frame's 0.01 N
    step), which the inertia law feeds back: no fault; the force's changes reverse (offline, the
    monitor's count) far fewer times a window than force_oscillation_reversals."""
    from control.rendering import force_loop
    from hil.controller import force_loop_check

    model = build_model(embedded_cfg)
    check = dataclasses.replace(force_loop_check(embedded_cfg, model), pose=np.array(CONTACT_Q))
    lo, _hi = check.inertia_range_kg(force_loop(model, np.array(CONTACT_Q), np.eye(2)).mass_range_kg)
    s = embedded_cfg.safety
    window = int(round(s.force_oscillation_window_s * embedded_cfg.loop.rate_hz))
    for noise in (0.0, 0.05):
        swing, _alt, latched, n, f_mean = _press_with_inertia(embedded_cfg, 1.01 * lo, tmp_path / f"n{noise}.mcap",
                                                              ft_noise_n=noise)
        f = _press_with_inertia.records[0]
        worst = _force_reversals(f, s.force_oscillation_min_step_n, window)
        print(f"noise {noise} N: swing {swing:.3g} N, mean {f_mean:.3g} N, most reversals in a window {worst}")
        assert n >= 300 and not latched, (noise, latched)
        assert f_mean == pytest.approx(-15.0, rel=0.05), f_mean
        assert worst < s.force_oscillation_reversals // 2, worst


def _move_with_inertia(cfg, m, q_to, path):
    """3 s of the inertia law with M = m 1 in free space, from the config's start pose to the
    end-point of q_to (the start-up step to X0), without gravity; the faults latched, the first
    cycle of each, the last q and every cycle's q."""
    from hil.config import Law

    model = build_model(cfg)
    x = model.endpoint(np.array(q_to))
    cfg = dataclasses.replace(
        cfg, controller=dataclasses.replace(cfg.controller, law=Law.INERTIA, x0_m=(float(x[0]), float(x[1])),
                                            inertia_kg=((m, 0.0), (0.0, m))),
        robot=dataclasses.replace(cfg.robot, gravity_m_s2=(0.0, 0.0, 0.0)),  # (a horizontal arm: it gets to X0)
        sim=dataclasses.replace(cfg.sim, wall_x_m=None))  # (free space: no wall)
    latched = _run_service(cfg, path, 3.0)
    recs = list(iter_cycles(path))
    q_end = np.array(recs[-1]["q"])
    flags = np.array([r["fault_flags"] for r in recs])
    first = {f: int(np.flatnonzero(flags & int(f))[0]) for f in latched}
    return latched, first, q_end, np.array([r["q"] for r in recs])


def test_lockstep_sim_the_force_loop_is_re_checked_as_the_arm_moves_into_a_heavier_pose(embedded_cfg, tmp_path):
    """M = 1.5 kg passes at the start pose (10°, 80°: 1.22 < m < 2.49 there). The arm moving in
    free space (no wall, no gravity) to an elbow of 60° (1.43 < m there) stays inside: no fault.
    Moving on toward 35° (4.5 kg along the heaviest direction there: past the rigid contact's own
    bound) latches force_loop_gain, naming M, the gain and the measured pose, within one re-check
    period (4 Hz) and the check's FORCE_LOOP_STEPS cycles of the first cycle whose pose is
    outside; nothing else latches (free space: no contact to chatter); replay --verify is
    bit-exact."""
    from control.rendering import FORCE_LOOP_STEPS, force_loop
    from hil.controller import force_loop_check

    model = build_model(embedded_cfg)
    check = force_loop_check(embedded_cfg, model)
    m = 1.5
    start = np.array(embedded_cfg.robot.q_init_rad)
    assert check.problem(m * np.eye(2), start) is None
    q1 = start[0]
    inside, outside = (q1, math.radians(60.0)), (q1, math.radians(35.0))
    assert check.problem(m * np.eye(2), np.array(inside)) is None
    assert check.problem(m * np.eye(2), np.array(outside)) is not None
    latched, _first, q_end, qs = _move_with_inertia(embedded_cfg, m, inside, tmp_path / "inside.mcap")
    assert not latched, latched
    assert abs(math.degrees(q_end[1]) - 60.0) < 1.0, np.degrees(q_end)  # (it got there)
    worst = max(force_loop(model, q, m * np.eye(2)).gain for q in qs[::50])
    print(f"inside: elbow at {math.degrees(q_end[1]):.1f} deg, the largest F/T loop gain on the way {worst:.3f}")
    assert worst < check.gain_max, worst
    latched, first, q_end, qs = _move_with_inertia(embedded_cfg, m, outside, tmp_path / "outside.mcap")
    print(f"outside: elbow at {math.degrees(q_end[1]):.1f} deg at the end, faults {latched}")
    assert set(latched) == {Fault.FORCE_LOOP_GAIN}, latched
    why = latched[Fault.FORCE_LOOP_GAIN]
    assert why.startswith("re-checked as the arm moved: inertia M = [[1.5, 0.0], [0.0, 1.5]]") and \
        "the measured pose q = [" in why and "below 0.8" in why, why
    # the first cycle whose pose is outside (the check at the recorded q of each cycle)
    left = next(k for k, q in enumerate(qs) if force_loop(model, q, m * np.eye(2)).gain >= check.gain_max)
    every = int(round(embedded_cfg.loop.rate_hz / embedded_cfg.safety.force_loop_recheck_hz))
    print(f"outside the range from cycle {left}, force_loop_gain at cycle {first[Fault.FORCE_LOOP_GAIN]}")
    assert 0 < first[Fault.FORCE_LOOP_GAIN] - left <= every + FORCE_LOOP_STEPS, (left, first)
    from hil.replay import verify  # the stage re-runs the re-check over the recorded q and M: the same cycle

    assert verify(tmp_path / "outside.mcap")["bit_exact"]


# --- the ramp between the corners (hil.smoother) -----------------------------------------------

def _smoother_at(cfg, check, K, B):
    from control.laws import Setpoint
    from hil.smoother import Smoother

    s = Smoother(cfg.controller, np.array(cfg.controller.x0_m), check)
    a = s.active
    s.active = Setpoint(a.x0, a.v0, K, B, a.M)
    s.target = Setpoint(s.target.x0, s.target.v0, K, B, a.M)
    return s


@given(ka=st.lists(st.floats(1.0, 1500.0), min_size=2, max_size=2),
       kt=st.lists(st.floats(1.0, 1500.0), min_size=2, max_size=2),
       ba=st.lists(st.floats(4.0, 45.0), min_size=2, max_size=2),
       bt=st.lists(st.floats(4.0, 45.0), min_size=2, max_size=2),
       k_rate=st.floats(1000.0, 1e5), b_rate=st.floats(100.0, 1e4))
@settings(max_examples=200, deadline=None)
def test_every_gain_a_checked_ramp_passes_through_is_renderable(check_250, arm, ka, kt, ba, bt, k_rate, b_rate):
    """Drawn ramps of diagonal gains at 250 Hz: where the smoother accepts a setpoint (its ramp's
    vertices pass), every gain pair its own steps pass through, cycle by cycle, passes the check."""
    from hil.setpoint import SetpointRequest

    cfg = arm[3]
    cfg = dataclasses.replace(cfg, controller=dataclasses.replace(cfg.controller, max_stiffness_rate_n_m_s=k_rate,
                                                                  max_damping_rate_n_s_m_s=b_rate))
    Ka, Ba, Kt, Bt = np.diag(ka), np.diag(ba), np.diag(kt), np.diag(bt)
    assume(check_250.problem(Ka, Ba) is None)  # (the active gains were accepted once)
    s = _smoother_at(cfg, check_250, Ka, Ba)
    req = SetpointRequest(K=Kt, B=Bt)
    assume(s.step_error(req, 1.0) is None)
    s.apply(req)
    for _ in range(100_000):
        a = s.step(1.0 / 250.0)
        assert check_250.problem(a.K, a.B) is None, (a.K, a.B)
        if a.K is s.target.K and a.B is s.target.B:
            break
    else:
        raise AssertionError("the ramp did not arrive")


def test_a_ramp_whose_bend_is_unrenderable_is_refused_though_both_ends_are_fine(check_250, arm):
    """From a soft spring with light damping to a stiff one with more: K arrives first (its rate is
    far faster), so the ramp passes (K = 1000, B ≈ 3.5), a spring the loop cannot damp at 250 Hz
    (it needs B > 6), though the gains at both ends render."""
    from hil.setpoint import SetpointRequest

    cfg = arm[3]
    Ka, Ba, Kt, Bt = 10.0 * np.eye(2), 1.0 * np.eye(2), 1000.0 * np.eye(2), 30.0 * np.eye(2)
    assert check_250.problem(Ka, Ba) is None and check_250.problem(Kt, Bt) is None
    s = _smoother_at(cfg, check_250, Ka, Ba)  # 2000 N/m/s and 200 N s/m/s: K's ramp 0.5 s, B's 0.145 s
    assert s.step_error(SetpointRequest(K=Kt, B=Bt), 1.0) is None  # B arrives first: fine
    slow_b = dataclasses.replace(cfg.controller, max_damping_rate_n_s_m_s=5.0)
    s = _smoother_at(dataclasses.replace(cfg, controller=slow_b), check_250, Ka, Ba)
    why = s.step_error(SetpointRequest(K=Kt, B=Bt), 1.0)
    assert why is not None and "too low for stiffness K[0][0] = 1000" in why, why


def test_right_after_an_enable_a_damping_setpoint_is_accepted(check_250, arm):
    """The enable's ramp starts from no spring and no damper (renderable: nothing to vibrate), and
    a damper alone (K = 0) renders: the path from there to the new gains passes."""
    from hil.setpoint import SetpointRequest

    s = _smoother_at(arm[3], check_250, 300.0 * np.eye(2), 30.0 * np.eye(2))
    s.rebase(np.array(arm[3].controller.x0_m))
    assert s.step_error(SetpointRequest(B=40.0 * np.eye(2)), 1.0) is None
    assert check_250.problem(np.zeros((2, 2)), 30.0 * np.eye(2)) is None
    assert check_250.problem(np.zeros((2, 2)), 60.0 * np.eye(2)) is not None  # B past m/(g T) still refused



# --- the posture gains of a redundant arm (PostureCheck) ----------------------------------------

@pytest.fixture(scope="module")
def three_link():
    from pathlib import Path

    from hil.config import load_config
    from hil.controller import gain_check

    cfg = load_config(Path(__file__).parent.parent.parent / "hil" / "configs" / "planar3-embedded.toml")
    model = build_model(cfg)
    return cfg, model, gain_check(cfg, model)


def test_the_null_space_mobility_is_the_posture_torques_joint_acceleration(three_link):
    """Y_N τ is I⁻¹ of the posture torque (the projector of control/posture.py), and Y_N is zero
    along the task: J Y_N = 0."""
    from control.posture import posture_torque
    from control.rendering import null_space_mobility

    cfg, model, _ = three_link
    rng = np.random.default_rng(5)
    for q in rng.uniform(-2.5, 2.5, (8, 3)):
        J = model.kinematics(q, np.zeros(3)).J
        I = model.mass_matrix(q)
        y = rng.normal(size=3)
        tau = posture_torque(J, q, np.zeros(3), q + y / 7.0, 7.0, 0.0, I)  # N' y
        Y = null_space_mobility(model, q)
        np.testing.assert_allclose(Y @ y, np.linalg.solve(I, tau), atol=1e-6)  # (its 1e-9 regularisation)
        np.testing.assert_allclose(J @ Y, 0.0, atol=1e-8)


def test_accepted_posture_gains_are_stable_in_the_null_space_at_every_sampled_pose(three_link):
    """What PostureCheck accepts is stable, with the margin, along every null-space direction of
    the arm's own Y_N at sampled poses; a damping 1 % past its bound is refused, 1 % inside is not."""
    from control.rendering import null_space_mobility

    cfg, model, check = three_link
    p = check.posture
    T = 1.0 / p.rate_hz
    rng = np.random.default_rng(9)
    qs = np.array(cfg.safety.joint_min_rad) + (np.array(cfg.safety.joint_max_rad) - np.array(cfg.safety.joint_min_rad)) \
        * rng.random((64, 3))
    ws = [w for q in qs for w in np.linalg.eigvalsh(null_space_mobility(model, q)) if w > 1e-9]
    accepted = 0
    for k, d in zip(rng.uniform(0.0, 100.0, 300), rng.uniform(0.0, 6.0, 300)):
        if p.problem(k, d) is not None:
            continue
        accepted += 1
        for w in ws:
            A = closed_loop_update(np.array([[p.margin * w]]), np.array([[max(k, 1e-9)]]), np.array([[d]]), T)
            assert spectral_radius(A) < 1.0 + 1e-12, (k, d, w)
    assert accepted > 100
    d_max = p.damping_max()
    assert p.problem(0.0, 0.99 * d_max) is None and p.problem(4.0, 0.99 * d_max) is None
    why = p.problem(4.0, 1.01 * d_max)
    assert why is not None and f"posture_damping = {1.01 * d_max:g} exceeds {d_max:.4g}" in why and "1000 Hz" in why, why
    why = p.problem(100.0, 0.1)
    assert why is not None and "too low for posture_stiffness = 100" in why, why
    assert p.problem(0.0, 0.0) is None  # off


def _posture_run(embedded_cfg, tmp_path, name, d, monkeypatch=None):
    """2000 cycles (2 s) of the planar 3-link holding its end-point, posture target (0.6, 0.6, 0.6) with k = 4 and
    damping d; with ``monkeypatch``, past the check. (verdicts, the torque's amplitude at half the
    loop rate and its swing, the largest over the joints in the second second, and the faults)"""
    from test_loop_inprocess import run_with, three_link_cfg

    from logs.reader import iter_messages
    from logs.schema import TOPIC_SETPOINT

    cfg = three_link_cfg(embedded_cfg)
    if monkeypatch is not None:
        import hil.smoother
        monkeypatch.setattr(hil.smoother.Smoother, "posture_error", lambda self, *a, **k: None)
    x = build_model(cfg).endpoint(np.array(cfg.robot.q_init_rad))
    path = tmp_path / f"{name}.mcap"
    _summary, service = run_with(cfg, path, [
        {"x0": x.tolist(), "K": 800.0, "B": 60.0, "posture": [0.6, 0.6, 0.6], "posture_stiffness": 4.0,
         "posture_damping": d}], 2000)
    verdicts = [m for _t, m in iter_messages(path, TOPIC_SETPOINT)]
    tau = np.array([r["tau_limited"] for r in iter_cycles(path)])
    late = tau[len(tau) // 2:]
    # a vibration at half the loop rate of amplitude A has second differences of 4 A; a motion, ~0
    chatter = float(np.median(np.abs(np.diff(late, 2, axis=0)), axis=0).max()) / 4.0
    return verdicts, chatter, float(np.ptp(late, axis=0).max()), set(service.loop.safety.latched)


def test_lockstep_sim_a_posture_damping_just_inside_renders_and_one_outside_is_refused(embedded_cfg, tmp_path,
                                                                                       three_link, monkeypatch):
    """The planar 3-link at 1 kHz: a posture damping at 95 % of the bound moves the self-motion
    without a vibration; 101 % is refused naming posture_damping, its bound and the rate; 60 N m s/rad
    (past the check, the null-space inertia at this pose is 0.016 kg m²) runs away into a fault."""
    d_max = three_link[2].posture.damping_max()
    verdicts, chatter, swing, latched = _posture_run(embedded_cfg, tmp_path, "inside", 0.95 * d_max)
    print(f"d = {0.95 * d_max:.3g}: chatter {chatter:.3g} N m, swing {swing:.3g} N m")
    assert [v["accepted"] for v in verdicts] == [True] and not latched, (verdicts, latched)
    assert chatter < 0.01 and swing < 1.0, (chatter, swing)
    verdicts, *_ = _posture_run(embedded_cfg, tmp_path, "refused", 1.01 * d_max)
    assert [v["accepted"] for v in verdicts] == [False], verdicts
    assert "posture_damping" in verdicts[0]["error"] and f"exceeds {d_max:.4g}" in verdicts[0]["error"], verdicts
    assert "1000 Hz" in verdicts[0]["error"]
    # 60 N m s/rad on 0.016 kg m²: |1 - d T / I| = 2.7 a cycle: the self-motion runs away until a
    # speed or oscillation fault holds the arm
    verdicts, chatter, swing, latched = _posture_run(embedded_cfg, tmp_path, "outside", 60.0, monkeypatch)
    print(f"d = 60 past the check: chatter {chatter:.3g} N m, swing {swing:.3g} N m, faults {latched}")
    assert [v["accepted"] for v in verdicts] == [True], verdicts
    assert latched & {Fault.OSCILLATION, Fault.JOINT_SPEED, Fault.ENDPOINT_SPEED}, latched


def test_the_running_posture_gains_are_checked_against_a_new_check(three_link):
    """Smoother.posture_error with no gains: the running ones, against the smoother's check or a
    given one (a reload's: a larger gain margin can leave them outside)."""
    from hil.controller import gain_check
    from hil.setpoint import SetpointRequest

    cfg, model, check = three_link
    s = _smoother_at(cfg, check, 800.0 * np.eye(2), 60.0 * np.eye(2))
    d = 0.9 * check.posture.damping_max()
    assert s.step_error(SetpointRequest(posture_stiffness=4.0, posture_damping=d), 1.0) is None
    s.apply(SetpointRequest(posture_stiffness=4.0, posture_damping=d))
    assert s.posture_error() is None
    stricter = gain_check(dataclasses.replace(cfg, safety=dataclasses.replace(cfg.safety, gain_margin=4.0)), model)
    why = s.posture_error(check=stricter, what="reload refused:")
    assert why is not None and why.startswith("reload refused: posture_damping") and "gain margin 4" in why, why


@given(ka=st.floats(1.0, 1500.0), kt=st.floats(1.0, 1500.0), ba=st.floats(4.0, 45.0), bt=st.floats(4.0, 45.0),
       ma=st.lists(st.floats(1.25, 2.4), min_size=2, max_size=2),
       mt=st.lists(st.floats(0.3, 3.0), min_size=2, max_size=2), m_rate=st.floats(0.5, 50.0))
@settings(max_examples=60, deadline=None)
def test_every_gain_and_inertia_an_accepted_inertia_law_ramp_passes_through_is_renderable(
        arm, ka, kt, ba, bt, ma, mt, m_rate):
    """The inertia law at 250 Hz, K, B and a diagonal M ramping together at their own rates:
    where the smoother accepts the setpoint, every cycle's K and B render on that cycle's M, and
    that M's F/T loop converges with the margin at the arm's pose."""
    from control.laws import Law, Setpoint
    from hil.controller import gain_check
    from hil.setpoint import SetpointRequest

    model, _lo, _hi, cfg = arm
    cfg = dataclasses.replace(cfg, loop=dataclasses.replace(cfg.loop, rate_hz=250.0),
                              controller=dataclasses.replace(cfg.controller, max_inertia_rate_kg_s=m_rate))
    check = gain_check(cfg, model)
    Ka, Ba, Ma = ka * np.eye(2), ba * np.eye(2), np.diag(ma)
    assume(check.for_inertia(Ma).problem(Ka, Ba) is None and check.force_loop.problem(Ma) is None)
    s = _smoother_at(cfg, check, Ka, Ba)
    s.active = s.active._replace(M=Ma)
    s.target = s.target._replace(M=Ma)
    s.law = Law.INERTIA
    req = SetpointRequest(K=kt * np.eye(2), B=bt * np.eye(2), M=np.diag(mt))
    assume(s.step_error(req, 1.0) is None)
    s.apply(req)
    for _ in range(100_000):
        a: Setpoint = s.step(1.0 / 250.0)
        assert check.for_inertia(a.M).problem(a.K, a.B) is None, (a.K, a.B, a.M)
        assert check.force_loop.problem(a.M) is None, a.M
        if a.K is s.target.K and a.B is s.target.B and a.M is s.target.M:
            break
    else:
        raise AssertionError("the ramp did not arrive")
