"""The 2-link arm against its closed forms: L(θ), J(θ), S(θ), and the stiffness law."""
import numpy as np
import pytest

from control import Setpoint, planar_chain, stiffness_damping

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
