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


def _planar3():
    from hil.config import load_config
    from hil.controller import build_model
    from pathlib import Path
    cfg = load_config(Path(__file__).parents[2] / "hil" / "configs" / "planar3-embedded.toml")
    return build_model(cfg), np.array(cfg.robot.q_init_rad)


def test_the_dynamically_consistent_posture_torque_does_not_accelerate_the_end_point():
    """Khatib's projector: J I⁻¹ τ_p = 0 on the planar 3-link (the static one accelerates it at
    tens of m/s²), and τ_p still steers the self-motion (J̄' τ_p = 0, τ_p ≠ 0)."""
    model, q = _planar3()
    n = model.nv
    dq = np.zeros(n)
    J = model.kinematics(q, dq).J
    M = model.mass_matrix(q)
    qd = q + np.array([0.3, -0.4, 0.5])
    dc = posture_torque(J, q, dq, qd, 50.0, 5.0, M)
    static = posture_torque(J, q, dq, qd, 50.0, 5.0)
    acc_dc = J @ np.linalg.solve(M, dc)
    acc_static = J @ np.linalg.solve(M, static)
    assert np.linalg.norm(acc_static) > 5.0, acc_static  # what issue 20 found (32 m/s² for its case)
    assert np.linalg.norm(acc_dc) < 1e-6 * np.linalg.norm(acc_static), acc_dc
    Jbar = np.linalg.solve(M, J.T) @ np.linalg.inv(J @ np.linalg.solve(M, J.T))
    assert np.linalg.norm(Jbar.T @ dc) < 1e-8 * np.linalg.norm(dc)
    assert np.abs(dc).max() > 1.0


def test_the_controller_uses_the_dynamically_consistent_projector():
    from hil.config import load_config
    from hil.controller import Controller
    from pathlib import Path
    from control import Setpoint
    cfg = load_config(Path(__file__).parents[2] / "hil" / "configs" / "planar3-embedded.toml")
    ctl = Controller(cfg)
    model = ctl.model
    q = np.array(cfg.robot.q_init_rad)
    dq = np.zeros(model.nv)
    x = model.kinematics(q, dq).x
    sp = Setpoint(x, np.zeros(2), np.eye(2) * 300.0, np.eye(2) * 30.0)
    terms = ctl.law(q, dq, np.zeros(6), sp, posture=(q + 0.3, 50.0, 5.0))
    J = model.kinematics(q, dq).J
    acc = J @ np.linalg.solve(model.mass_matrix(q), terms.tau_posture)
    assert np.abs(terms.tau_posture).max() > 1.0 and np.linalg.norm(acc) < 1e-6, (terms.tau_posture, acc)
