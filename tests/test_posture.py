"""control.posture.posture_torque: the null-space posture torque N' (k (q_d - q) - d ω), held to
its closed form and to the plain expression it is computed by, bit for bit."""
import warnings

import numpy as np
import pytest

from control._linalg import quiet, solve
from control.posture import posture_torque


def plain(J, q, dq, posture, k, d):
    """y - J' (J J' + 1e-9 1)⁻¹ J y, y = k (q_d - q) - d ω, written as the doc says."""
    m = J.shape[0]
    y = k * (posture - q) - d * dq
    JJt = J.dot(J.T)
    JJt.flat[:: m + 1] += 1e-9
    with quiet():
        return y - J.T.dot(solve(JJt, J.dot(y)[:, None])[:, 0])


def test_posture_torque_is_the_plain_expression_bit_for_bit():
    rng = np.random.default_rng(5)
    for i in range(3000):
        m = int(rng.choice([2, 3, 6]))
        n = m + int(rng.integers(1, 3))
        J = rng.normal(size=(m, n)) * 10 ** rng.uniform(-3, 3)
        if i % 5 == 0:
            J[:, int(rng.integers(n))] = 0.0  # a joint that moves nothing (zeros, signed zeros)
        q, dq, qd = rng.normal(size=n), rng.normal(size=n), rng.normal(size=n)
        k, d = float(rng.uniform(0, 100)), float(rng.uniform(0, 20))
        assert posture_torque(J, q, dq, qd, k, d).tobytes() == plain(J, q, dq, qd, k, d).tobytes()


def test_posture_torque_changes_no_end_point_force_and_is_zero_without_a_null_space():
    rng = np.random.default_rng(6)
    J = rng.normal(size=(6, 7))
    tau = posture_torque(J, rng.normal(size=7), rng.normal(size=7), rng.normal(size=7), 50.0, 5.0)
    assert np.linalg.norm(np.linalg.solve(J @ J.T, J @ tau)) < 1e-7 * np.linalg.norm(tau)  # J'⁺ τ = 0
    assert np.abs(tau).max() > 1.0  # (and not by being nothing)
    np.testing.assert_array_equal(posture_torque(J[:, :6], np.zeros(6), np.zeros(6), np.ones(6), 50.0, 5.0),
                                  np.zeros(6))


@pytest.mark.parametrize("where", ["J", "Jinf", "q", "dq", "posture"])
def test_non_finite_inputs_give_nan_and_no_warning(where):
    rng = np.random.default_rng(7)
    args = {"J": rng.normal(size=(6, 7)), "q": rng.normal(size=7), "dq": rng.normal(size=7),
            "posture": rng.normal(size=7)}
    args["J" if where == "Jinf" else where].flat[3] = np.inf if where == "Jinf" else np.nan
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        tau = posture_torque(args["J"], args["q"], args["dq"], args["posture"], 3.0, 0.5)
    assert not np.isfinite(tau).all()
