"""The 2-link arm of uniform rods against its closed forms: L(θ), J(θ), J̇ω, I(θ), C(θ, ω), S(θ),
forward dynamics, the stiffness law and the inertia-shaping law (eq. 15)."""
import numpy as np
import pytest

from control import InverseMode, Setpoint, TaskSpace, inertia_shaping, planar_chain, stiffness_damping

L1, L2, M1, M2, G = 0.5, 0.4, 2.0, 1.5, 9.81


def closed_form_endpoint(q):
    q1, q12 = q[0], q[0] + q[1]
    return np.array([L1 * np.cos(q1) + L2 * np.cos(q12), L1 * np.sin(q1) + L2 * np.sin(q12)])


def closed_form_jacobian(q):
    q1, q12 = q[0], q[0] + q[1]
    return np.array(
        [
            [-L1 * np.sin(q1) - L2 * np.sin(q12), -L2 * np.sin(q12)],
            [L1 * np.cos(q1) + L2 * np.cos(q12), L2 * np.cos(q12)],
        ]
    )


def closed_form_gravity(q):
    """Uniform rods, centres of mass at mid-length, gravity along −y."""
    q1, q12 = q[0], q[0] + q[1]
    s2 = M2 * G * (L2 / 2) * np.cos(q12)
    s1 = M1 * G * (L1 / 2) * np.cos(q1) + M2 * G * (L1 * np.cos(q1) + (L2 / 2) * np.cos(q12))
    return np.array([s1, s2])


CONFIGS = [np.array(q) for q in ([0.0, 0.0], [0.3, 0.7], [-1.2, 2.1], [2.5, -0.4], [np.pi / 2, 0])]


@pytest.fixture(scope="module")
def arm():
    return planar_chain([L1, L2], [M1, M2], gravity=(0.0, -G, 0.0))


@pytest.mark.parametrize("q", CONFIGS)
def test_endpoint_and_jacobian_match_closed_form(arm, q):
    kin = arm.kinematics(q, np.zeros(2))
    np.testing.assert_allclose(kin.x, closed_form_endpoint(q), atol=1e-12)
    np.testing.assert_allclose(kin.J, closed_form_jacobian(q), atol=1e-12)


@pytest.mark.parametrize("q", CONFIGS)
def test_gravity_matches_closed_form(arm, q):
    np.testing.assert_allclose(arm.gravity(q), closed_form_gravity(q), atol=1e-9)


def test_stiffness_law_is_jacobian_transpose_of_spring_and_damper(arm):
    q, dq = np.array([0.3, 0.7]), np.array([0.4, -0.9])
    K = np.array([[800.0, 50.0], [50.0, 300.0]])
    B = np.array([[20.0, 0.0], [0.0, 10.0]])
    x0, v0 = np.array([0.6, 0.5]), np.array([0.1, 0.0])
    terms = stiffness_damping(arm, q, dq, Setpoint(x0, v0, K, B))
    J = closed_form_jacobian(q)
    f = K @ (x0 - closed_form_endpoint(q)) + B @ (v0 - J @ dq)
    np.testing.assert_allclose(terms.tau_impedance, J.T @ f, atol=1e-10)
    np.testing.assert_allclose(terms.tau, J.T @ f + closed_form_gravity(q), atol=1e-9)
    off = stiffness_damping(arm, q, dq, Setpoint(x0, v0, K, B), gravity_compensation=False)
    np.testing.assert_allclose(off.tau, J.T @ f, atol=1e-10)


def test_bad_model_parameters_are_refused_with_what_is_allowed():
    with pytest.raises(ValueError, match="positive"):
        planar_chain([0.5, -0.1])
    with pytest.raises(ValueError, match="one per link"):
        planar_chain([0.5, 0.4], [1.0])


# --- Dynamics of two uniform rods: I(θ), C(θ, ω), J̇ω and eq. 15, all in closed form ---------

LC1, LC2 = L1 / 2, L2 / 2
IC1, IC2 = M1 * L1**2 / 12, M2 * L2**2 / 12  # rod about its centre, m L² / 12


def closed_form_mass_matrix(q):
    c2 = np.cos(q[1])
    i11 = M1 * LC1**2 + IC1 + M2 * (L1**2 + LC2**2 + 2 * L1 * LC2 * c2) + IC2
    i12 = M2 * (LC2**2 + L1 * LC2 * c2) + IC2
    i22 = M2 * LC2**2 + IC2
    return np.array([[i11, i12], [i12, i22]])


def closed_form_coriolis(q, dq):
    h = M2 * L1 * LC2 * np.sin(q[1])
    return np.array([-h * (2 * dq[0] * dq[1] + dq[1] ** 2), h * dq[0] ** 2])


def closed_form_drift(q, dq):
    """J̇ ω: the end-point acceleration at zero joint acceleration."""
    q1, q12, w1, w12 = q[0], q[0] + q[1], dq[0], dq[0] + dq[1]
    return np.array(
        [
            -L1 * np.cos(q1) * w1**2 - L2 * np.cos(q12) * w12**2,
            -L1 * np.sin(q1) * w1**2 - L2 * np.sin(q12) * w12**2,
        ]
    )


VELOCITIES = [np.array(v) for v in ([0.0, 0.0], [1.0, -0.5], [-2.0, 3.0], [0.3, 0.3], [4.0, 0.0])]


@pytest.mark.parametrize("q, dq", list(zip(CONFIGS, VELOCITIES)))
def test_mass_matrix_coriolis_and_drift_match_closed_form(arm, q, dq):
    np.testing.assert_allclose(arm.mass_matrix(q), closed_form_mass_matrix(q), atol=1e-9)
    np.testing.assert_allclose(arm.coriolis(q, dq), closed_form_coriolis(q, dq), atol=1e-9)
    np.testing.assert_allclose(arm.kinematics(q, dq).dJ_dq, closed_form_drift(q, dq), atol=1e-12)
    dyn = arm.dynamics(q, dq)  # the one-pass variant the inertia-shaping law uses
    np.testing.assert_allclose(dyn.mass, closed_form_mass_matrix(q), atol=1e-9)
    np.testing.assert_allclose(dyn.nle, closed_form_coriolis(q, dq) + closed_form_gravity(q), atol=1e-9)
    np.testing.assert_allclose(dyn.gravity, closed_form_gravity(q), atol=1e-9)
    np.testing.assert_allclose(dyn.kin.J, closed_form_jacobian(q), atol=1e-12)


@pytest.mark.parametrize("q, dq", list(zip(CONFIGS, VELOCITIES)))
def test_forward_dynamics_matches_closed_form(arm, q, dq):
    tau = np.array([1.5, -0.7])
    expected = np.linalg.solve(
        closed_form_mass_matrix(q), tau - closed_form_coriolis(q, dq) - closed_form_gravity(q)
    )
    np.testing.assert_allclose(arm.forward_dynamics(q, dq, tau), expected, atol=1e-9)


def test_xyphi_task_space_adds_the_link_orientation():
    arm3 = planar_chain([L1, L2], [M1, M2], task_space=TaskSpace.XYPHI)
    q, dq = np.array([0.3, 0.7]), np.array([0.4, -0.9])
    kin = arm3.kinematics(q, dq)
    np.testing.assert_allclose(kin.x, [*closed_form_endpoint(q), q[0] + q[1]], atol=1e-12)
    np.testing.assert_allclose(kin.J, np.vstack((closed_form_jacobian(q), [1.0, 1.0])), atol=1e-12)
    np.testing.assert_allclose(kin.dJ_dq, [*closed_form_drift(q, dq), 0.0], atol=1e-12)


@pytest.mark.parametrize("q, dq", list(zip(CONFIGS[1:4], VELOCITIES[1:4])))  # J invertible
def test_inertia_shaping_law_matches_eq15_in_closed_form(arm, q, dq):
    """T = I J⁻¹ M⁻¹ (K(X0−X) + B(V0−V) + F) − J'F − I J⁻¹ G + C + S, term by term."""
    K = np.array([[800.0, 50.0], [50.0, 300.0]])
    B = np.array([[20.0, 3.0], [3.0, 10.0]])
    Mt = np.array([[1.5, 0.2], [0.2, 0.8]])
    x0, v0, f = np.array([0.6, 0.5]), np.array([0.1, -0.2]), np.array([3.0, -1.0])
    t = inertia_shaping(arm, q, dq, Setpoint(x0, v0, K, B, Mt), f)
    I, J = closed_form_mass_matrix(q), closed_form_jacobian(q)
    P = I @ np.linalg.inv(J) @ np.linalg.inv(Mt)
    x, v = closed_form_endpoint(q), J @ dq
    np.testing.assert_allclose(t.tau_elastic, P @ K @ (x0 - x), rtol=1e-9, atol=1e-9)
    np.testing.assert_allclose(t.tau_viscous, P @ B @ (v0 - v), rtol=1e-9, atol=1e-9)
    np.testing.assert_allclose(t.tau_force, P @ f - J.T @ f, rtol=1e-9, atol=1e-9)
    G = closed_form_drift(q, dq)
    np.testing.assert_allclose(t.tau_drift, -I @ np.linalg.solve(J, G), rtol=1e-9, atol=1e-9)
    np.testing.assert_allclose(t.tau_coriolis, closed_form_coriolis(q, dq), atol=1e-9)
    np.testing.assert_allclose(t.tau_gravity, closed_form_gravity(q), atol=1e-9)
    expected = (
        P @ (K @ (x0 - x) + B @ (v0 - v) + f) - J.T @ f - I @ np.linalg.solve(J, G)
        + closed_form_coriolis(q, dq) + closed_form_gravity(q)
    )
    np.testing.assert_allclose(t.tau, expected, rtol=1e-9, atol=1e-9)
    assert t.mode is InverseMode.EXACT and t.damping == 0.0
    np.testing.assert_array_equal(t.tau_null, np.zeros(2))
