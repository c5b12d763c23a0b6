"""The laws on every model: eq. 15 produces the target end-point acceleration, nonlinear K[·] and
B[·], friction compensation, singular and redundant arms, typed errors, bit-exact determinism."""
import math

import numpy as np
import pinocchio as pin
import pytest

from control import (
    PANDA_READY, DirectionalStiffness, Fallback, InverseMode, InversePolicy, NonFiniteTorque,
    SaturatingSpring, Setpoint, TaskSpace, UnusableSetpoint, ViscousCoulombFriction,
    inertia_shaping, panda, planar_chain, stiffness_damping,
)
from control.inertia_shaping import damped_inverse


def _setpoint(model, q, rng, offset=0.02):
    m = model.task_dim
    x0 = model.endpoint(q) + rng.uniform(-offset, offset, m)
    A = rng.normal(size=(m, m))
    K = A @ A.T + m * np.eye(m) * 100.0
    B = np.diag(rng.uniform(5.0, 30.0, m))
    M = np.diag(rng.uniform(0.5, 3.0, m))
    return Setpoint(x0, rng.uniform(-0.1, 0.1, m), K, B, M)


CASES = {
    "2-link xy": (lambda: planar_chain([0.5, 0.4], [2.0, 1.5]), np.array([0.3, 1.1])),
    "3-link xyphi": (lambda: planar_chain([0.4, 0.3, 0.25], task_space=TaskSpace.XYPHI),
                     np.array([0.2, 0.9, -0.7])),
    "3-link xy (redundant)": (lambda: planar_chain([0.4, 0.3, 0.25]), np.array([0.2, 0.9, -0.7])),
    "panda spatial (redundant)": (lambda: panda(), np.array(PANDA_READY) + 0.1),
}


@pytest.mark.parametrize("name", CASES)
def test_inertia_shaping_gives_the_target_end_point_acceleration(name):
    """Plant I ω̇ + C + S = T + J'F_int  ⇒  J ω̇ + J̇ω = M⁻¹ (K[X0−X] + B[V0−V] + F_int)."""
    make, q = CASES[name]
    model = make()
    rng = np.random.default_rng(11)
    dq = rng.uniform(-1.0, 1.0, model.nv)
    sp = _setpoint(model, q, rng)
    f_int = rng.uniform(-5.0, 5.0, model.task_dim)
    t = inertia_shaping(model, q, dq, sp, f_int)
    kin = model.kinematics(q, dq)
    ddq = model.forward_dynamics(q, dq, t.tau + kin.J.T @ f_int)
    accel = kin.J @ ddq + kin.dJ_dq
    target = np.linalg.solve(sp.M, t.f_elastic + t.f_viscous + f_int)
    np.testing.assert_allclose(accel, target, rtol=1e-8, atol=1e-8)
    np.testing.assert_allclose(t.f_elastic, sp.K @ model.task_error(sp.x0, kin.x), atol=1e-9)
    parts = (t.tau_elastic + t.tau_viscous + t.tau_force + t.tau_drift + t.tau_coriolis
             + t.tau_gravity + t.tau_friction + t.tau_null)
    np.testing.assert_allclose(t.tau, parts, rtol=1e-12, atol=1e-12)
    redundant = model.nv > model.task_dim
    assert t.mode is (InverseMode.PSEUDOINVERSE if redundant else InverseMode.EXACT)
    assert np.any(t.tau_null != 0.0) == redundant


def test_null_space_damping_only_acts_in_the_null_space():
    """On a redundant arm the null-space term causes no end-point force, only self-motion decay."""
    model = planar_chain([0.4, 0.3, 0.25], gravity=(0.0, 0.0, -9.81))
    q, dq = np.array([0.2, 0.9, -0.7]), np.array([0.5, -1.0, 0.8])
    sp = Setpoint(model.endpoint(q), np.zeros(2), np.zeros((2, 2)), np.zeros((2, 2)), np.eye(2))
    t = inertia_shaping(model, q, dq, sp)
    J = model.kinematics(q, dq).J
    N = np.eye(3) - np.linalg.pinv(J) @ J
    ddq_null = model.forward_dynamics(q, dq, t.tau_null + t.tau_coriolis) - model.forward_dynamics(
        q, dq, t.tau_coriolis)
    np.testing.assert_allclose(ddq_null, -5.0 * N @ dq, atol=1e-9)  # default k_null = 5 /s
    np.testing.assert_allclose(J @ ddq_null, 0.0, atol=1e-9)


def test_near_a_singularity_damped_least_squares_is_finite_and_continuous():
    arm = planar_chain([0.5, 0.4], [2.0, 1.5])
    sp = Setpoint(np.array([0.7, 0.2]), np.zeros(2), np.eye(2) * 500.0, np.eye(2) * 20.0, np.eye(2))
    dq = np.array([0.3, -0.4])
    policy = InversePolicy(sigma_threshold=0.05, max_damping=0.05)
    taus, modes = [], []
    for q2 in np.linspace(0.3, 0.0, 301):  # straighten the elbow into the singularity
        t = inertia_shaping(arm, np.array([0.2, q2]), dq, sp, np.array([1.0, 2.0]), policy=policy)
        assert np.all(np.isfinite(t.tau))
        taus.append(t.tau)
        modes.append(t.mode)
    assert modes[0] is InverseMode.EXACT and modes[-1] is InverseMode.DAMPED
    steps = np.abs(np.diff(np.array(taus), axis=0)).max(axis=1)
    assert steps.max() < 5.0 * np.median(steps) + 1e-9  # no jump where damping starts
    t = inertia_shaping(arm, np.array([0.2, 0.0]), dq, sp, policy=policy)
    assert t.sigma_min < 1e-12 and math.isclose(t.damping, 0.05**2)
    Jinv, lam2, smin, mode = damped_inverse(arm.kinematics(np.array([0.2, 0.0]), dq).J, policy)
    assert mode is InverseMode.DAMPED and np.linalg.norm(Jinv, 2) <= 1.0 / (2 * 0.05) + 1e-9


def test_fewer_joints_than_task_coordinates_is_always_damped():
    arm = planar_chain([0.5, 0.4], task_space=TaskSpace.XYPHI)  # 2 joints, 3 coordinates
    q = np.array([0.3, 0.8])
    sp = Setpoint(arm.endpoint(q) + 0.01, np.zeros(3), np.eye(3) * 100, np.eye(3) * 5, np.eye(3))
    t = inertia_shaping(arm, q, np.zeros(2), sp)
    assert t.mode is InverseMode.DAMPED and np.all(np.isfinite(t.tau))


def test_stiffness_fallback_is_exactly_the_stiffness_law():
    arm = planar_chain([0.5, 0.4], [2.0, 1.5])
    q, dq = np.array([0.2, 1e-4]), np.array([0.3, -0.4])
    sp = Setpoint(np.array([0.7, 0.2]), np.zeros(2), np.eye(2) * 500.0, np.eye(2) * 20.0, np.eye(2))
    policy = InversePolicy(fallback=Fallback.STIFFNESS)
    t = inertia_shaping(arm, q, dq, sp, np.array([5.0, 0.0]), policy=policy)
    ref = stiffness_damping(arm, q, dq, sp)
    assert t.mode is InverseMode.STIFFNESS
    np.testing.assert_allclose(t.tau, ref.tau, rtol=1e-12)
    np.testing.assert_array_equal(t.tau_force, np.zeros(2))
    away = inertia_shaping(arm, np.array([0.2, 1.0]), dq, sp, policy=policy)
    assert away.mode is InverseMode.EXACT


def test_saturating_spring_is_linear_near_x0_and_bounded_far_from_it():
    spring = SaturatingSpring(np.diag([1000.0, 400.0]), f_max=20.0)
    small = np.array([1e-4, -2e-4])
    # tanh(s)/s = 1 − s²/3 + …: linear to 2e-5 at |f| = 0.13 N against f_max = 20 N
    np.testing.assert_allclose(spring(small), np.diag([1000.0, 400.0]) @ small, rtol=2e-5)
    np.testing.assert_array_equal(spring(np.zeros(2)), np.zeros(2))
    big = spring(np.array([0.5, 0.3]))
    assert 19.9 < np.linalg.norm(big) < 20.0
    lin = np.array([500.0, 120.0])
    np.testing.assert_allclose(big / np.linalg.norm(big), lin / np.linalg.norm(lin), atol=1e-12)
    with pytest.raises(ValueError, match="f_max"):
        SaturatingSpring(np.eye(2), f_max=0.0)


def test_directional_stiffness_is_stiff_one_way_and_soft_the_other():
    wall = DirectionalStiffness(np.array([0.0, 2.0]), k_positive=2000.0, k_negative=50.0,
                                k_across=200.0)
    np.testing.assert_allclose(wall(np.array([0.01, 0.01])), [2.0, 20.0])
    np.testing.assert_allclose(wall(np.array([0.01, -0.01])), [2.0, -0.5])
    np.testing.assert_allclose(wall.stiffness(np.array([0.0, 1.0])), np.diag([200.0, 2000.0]))
    with pytest.raises(ValueError, match="direction"):
        DirectionalStiffness(np.zeros(2), 1.0, 1.0, 1.0)
    with pytest.raises(ValueError, match="k_negative"):
        DirectionalStiffness(np.ones(2), 1.0, -1.0, 1.0)


def test_laws_accept_nonlinear_relations_and_friction_compensation():
    arm = planar_chain([0.5, 0.4], [2.0, 1.5])
    q, dq = np.array([0.3, 1.1]), np.array([0.5, -0.8])
    x = arm.endpoint(q)
    K = SaturatingSpring(np.eye(2) * 800.0, f_max=10.0)
    B = lambda de: 15.0 * de + 2.0 * de**3  # noqa: E731 - a nonlinear damper as any callable
    fr = ViscousCoulombFriction([0.2, 0.1], [0.5, 0.3], smoothing=0.01)
    sp = Setpoint(x + np.array([0.2, -0.1]), np.zeros(2), K, B, np.eye(2))
    t = stiffness_damping(arm, q, dq, sp, friction=fr)
    kin = arm.kinematics(q, dq)
    f = K(sp.x0 - kin.x) + B(-kin.v)
    np.testing.assert_allclose(t.f_elastic, K(sp.x0 - kin.x))
    np.testing.assert_allclose(t.tau_friction, [0.2 * 0.5 + 0.5 * np.tanh(50), -0.08 - 0.3 * np.tanh(80)])
    np.testing.assert_allclose(t.tau, kin.J.T @ f + arm.gravity(q) + t.tau_friction, atol=1e-12)
    s = inertia_shaping(arm, q, dq, sp, friction=fr)
    np.testing.assert_allclose(s.tau_friction, t.tau_friction)
    np.testing.assert_allclose(s.f_viscous, t.f_viscous)
    with pytest.raises(ValueError, match="shape"):
        stiffness_damping(arm, q, dq, sp._replace(K=lambda e: np.zeros(3)))


def test_spatial_stiffness_law_on_the_panda_is_j_transpose_of_the_wrench():
    model = panda()
    q, dq = np.array(PANDA_READY), np.zeros(7)
    x = model.endpoint(q)
    R0 = pin.exp3(np.array([0.0, 0.1, 0.0])) @ pin.exp3(x[3:])
    x0 = np.concatenate((x[:3] + [0.02, 0.0, 0.0], pin.log3(R0)))
    K = np.diag([500.0, 500.0, 500.0, 20.0, 20.0, 20.0])
    t = stiffness_damping(model, q, dq, Setpoint(x0, np.zeros(6), K, np.zeros((6, 6))),
                          gravity_compensation=False)
    np.testing.assert_allclose(t.f_elastic, [10.0, 0.0, 0.0, 0.0, 2.0, 0.0], atol=1e-10)
    np.testing.assert_allclose(t.tau, model.kinematics(q, dq).J.T @ t.f_elastic, atol=1e-10)


def test_bad_setpoints_and_states_raise_typed_errors_not_nan():
    arm = planar_chain([0.5, 0.4])
    q, dq = np.array([0.3, 1.1]), np.zeros(2)
    sp = Setpoint(arm.endpoint(q), np.zeros(2), np.eye(2), np.eye(2))
    with pytest.raises(UnusableSetpoint, match="Setpoint.M"):
        inertia_shaping(arm, q, dq, sp)  # no M
    with pytest.raises(UnusableSetpoint, match="2x2"):
        inertia_shaping(arm, q, dq, sp._replace(M=np.eye(3)))
    with pytest.raises(UnusableSetpoint, match="positive-definite"):
        inertia_shaping(arm, q, dq, sp._replace(M=np.zeros((2, 2))))
    for bad_q in (np.array([np.nan, 0.0]), np.array([0.0, np.inf])):
        with pytest.raises(NonFiniteTorque, match="non-finite"):
            inertia_shaping(arm, bad_q, dq, sp._replace(M=np.eye(2)))
        with pytest.raises(NonFiniteTorque):
            stiffness_damping(arm, bad_q, dq, sp)
    with pytest.raises(NonFiniteTorque):
        inertia_shaping(arm, q, np.array([np.nan, 0.0]), sp._replace(M=np.eye(2)))
    with pytest.raises(NonFiniteTorque):
        stiffness_damping(arm, q, dq, sp._replace(x0=np.array([np.nan, 0.0])))
    with pytest.raises(ValueError, match="null_damping"):
        InversePolicy(null_damping=-1.0)


@pytest.mark.parametrize("law", [stiffness_damping, inertia_shaping])
def test_laws_are_bit_exact_across_calls_and_model_instances(law):
    """Replay re-runs the law on a fresh model: torques must match to the last bit."""
    a, b = panda(), panda()
    rng = np.random.default_rng(5)
    states = [(np.array(PANDA_READY) + rng.uniform(-0.3, 0.3, 7), rng.uniform(-1, 1, 7))
              for _ in range(20)]
    sp = _setpoint(a, states[0][0], rng)
    first = [law(a, q, dq, sp).tau for q, dq in states]
    for q, dq in reversed(states):  # another order on another instance
        b_tau = law(b, q, dq, sp).tau
        a_tau = first[[i for i, s in enumerate(states) if s[0] is q][0]]
        assert a_tau.tobytes() == b_tau.tobytes()


def test_public_numpy_fallback_of_the_fast_linear_algebra_gives_the_same_law(monkeypatch):
    """control._linalg uses numpy's LAPACK gufuncs directly; without them it must agree."""
    import control._linalg as la

    model = panda()
    rng = np.random.default_rng(9)
    q, dq = np.array(PANDA_READY) + 0.1, rng.uniform(-1, 1, 7)
    sp = _setpoint(model, q, rng)
    fast = inertia_shaping(model, q, dq, sp, np.ones(6))
    stretched = np.array([0.0, 0.0, 0.0, -0.07, 0.0, 0.0, 0.0])  # σ_min ≈ 0.04
    damped = InversePolicy(sigma_threshold=0.1)
    near = inertia_shaping(model, stretched, dq, sp, policy=damped)
    assert near.mode is InverseMode.DAMPED
    monkeypatch.setattr(la, "_ul", None)
    slow = inertia_shaping(model, q, dq, sp, np.ones(6))
    np.testing.assert_allclose(slow.tau, fast.tau, rtol=1e-12, atol=1e-12)
    assert slow.mode is fast.mode and math.isclose(slow.sigma_min, fast.sigma_min, rel_tol=1e-12)
    slow_near = inertia_shaping(model, stretched, dq, sp, policy=damped)
    np.testing.assert_allclose(slow_near.tau, near.tau, rtol=1e-12, atol=1e-12)
    with pytest.raises(UnusableSetpoint):
        inertia_shaping(model, q, dq, sp._replace(M=np.zeros((6, 6))))
    with pytest.raises(NonFiniteTorque):
        inertia_shaping(model, np.full(7, np.nan), dq, sp)


@pytest.mark.parametrize("name", sorted(CASES))
def test_first_order_kinematics_and_the_shared_jacobian(name):
    """kinematics(drift=False), what the stiffness law uses, is kinematics() without J̇ω (to
    rounding); the law hands back the J it used, for the posture term."""
    make, q0 = CASES[name]
    model = make()
    rng = np.random.default_rng(7)
    for _ in range(50):
        q, dq = q0 + rng.uniform(-0.3, 0.3, model.nv), rng.uniform(-1, 1, model.nv)
        full, first = model.kinematics(q, dq), model.kinematics(q, dq, drift=False)
        assert first.dJ_dq is None
        np.testing.assert_array_equal(first.x, full.x)
        np.testing.assert_allclose(first.J, full.J, rtol=0, atol=1e-14)
        np.testing.assert_allclose(first.v, full.v, rtol=0, atol=1e-13)
        sp = _setpoint(model, q, rng)
        np.testing.assert_allclose(stiffness_damping(model, q, dq, sp).J, full.J, rtol=0, atol=1e-14)
        np.testing.assert_allclose(inertia_shaping(model, q, dq, sp).J, full.J, rtol=0, atol=1e-14)


def test_finite_screen_does_not_mistake_large_torques_for_non_finite():
    from control.errors import finite_or_raise

    with np.errstate(over="ignore"):  # τ·τ overflows (and would warn): τ is still finite
        finite_or_raise(np.array([1e200, -1e200, 3.0]), None, None, "test")
    for bad in (np.nan, np.inf, -np.inf):
        with pytest.raises(NonFiniteTorque):
            finite_or_raise(np.array([1.0, bad]), np.zeros(2), np.zeros(2), "test")
    with pytest.raises(NonFiniteTorque):
        finite_or_raise([1.0, np.nan], np.zeros(2), np.zeros(2), "test")


def test_spatial_task_error_from_the_rotation_itself():
    """kinematics(drift=False) hands the end-point rotation R (a copy, not a view into Pinocchio's
    Data); task_error from R is task_error from x[3:] = log3(R), to rounding."""
    model = panda(task_space=TaskSpace.SPATIAL)
    rng = np.random.default_rng(5)
    for _ in range(200):
        q = PANDA_READY + rng.uniform(-0.5, 0.5, 7)
        kin = model.kinematics(q, np.zeros(7), drift=False)
        R = kin.R.copy()
        model.kinematics(q + 0.3, np.zeros(7), drift=False)
        np.testing.assert_array_equal(kin.R, R)  # not overwritten by the next call
        np.testing.assert_allclose(pin.log3(R), kin.x[3:], atol=1e-12)
        x0 = kin.x + rng.uniform(-0.3, 0.3, 6)
        np.testing.assert_allclose(model.task_error(x0, kin.x, kin.R), model.task_error(x0, kin.x),
                                   rtol=0, atol=1e-9)  # (log3 near |r| = π magnifies rounding)


@pytest.mark.parametrize("name", CASES)
def test_stiffness_law_into_given_arrays_is_the_same_bits(name):
    """stiffness_damping(..., out=arrays) writes every term there, the same bits as without, and
    returns those arrays; kinematics and gravity likewise (the loop passes its record's views)."""
    from control.laws import StiffnessTerms

    make, q0 = CASES[name]
    model = make()
    rng = np.random.default_rng(11)
    m, n = model.task_dim, model.nv
    out = StiffnessTerms(*(np.full(k, np.nan) for k in (m, m, m, m, n, n, n)))
    friction = ViscousCoulombFriction(np.full(n, 0.3), np.full(n, 0.1))
    nonlinear = SaturatingSpring(200.0 * np.eye(m), 5.0)
    for i in range(30):
        q, dq = q0 + rng.uniform(-0.3, 0.3, n), rng.uniform(-1, 1, n)
        sp = _setpoint(model, q, rng)
        if i % 5 == 1:
            sp = sp._replace(K=nonlinear)
        kw = {"gravity_compensation": i % 3 != 2, "friction": friction if i % 4 == 3 else None}
        ref = stiffness_damping(model, q, dq, sp, **kw)
        got = stiffness_damping(model, q, dq, sp, **kw, out=out)
        for k in range(7):
            assert got[k] is out[k]
            assert got[k].tobytes() == ref[k].tobytes(), (i, StiffnessTerms._fields[k])
        assert got.tau_friction.tobytes() == ref.tau_friction.tobytes() and got.J.tobytes() == ref.J.tobytes()
        x, v = np.zeros(m), np.zeros(m)
        kin = model.kinematics(q, dq, drift=False, out=(x, v))
        kref = model.kinematics(q, dq, drift=False)
        assert kin.x is x and kin.v is v and x.tobytes() == kref.x.tobytes() and v.tobytes() == kref.v.tobytes()
        g = np.zeros(n)
        assert model.gravity(q, out=g) is g and g.tobytes() == model.gravity(q).tobytes()
    with pytest.raises(ValueError, match="drift=False"):
        model.kinematics(q0, q0 * 0, out=(np.zeros(m), np.zeros(m)))
