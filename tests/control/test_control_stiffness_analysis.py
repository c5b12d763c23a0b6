"""Stiffness through actuators (Appendix III): K0 = J'KxJ, reachability with mono-articular and
bi-articular actuators against the closed forms, closest values, the workspace map."""
import itertools
import math

import numpy as np
import pytest

from control import planar_chain
from control.stiffness_analysis import (
    analyse_stiffness, fit_actuators, joint_stiffness, reachability_map,
)

L1, L2 = 0.5, 0.4
ARM = planar_chain([L1, L2])


def closed_form_jtj(q2):
    """J'J of the two-link arm in relative angles: it depends on the elbow angle only."""
    c2 = math.cos(q2)
    return np.array([[L1**2 + L2**2 + 2 * L1 * L2 * c2, L1 * L2 * c2 + L2**2],
                     [L1 * L2 * c2 + L2**2, L2**2]])


@pytest.mark.parametrize("q", [[0.3, 0.7], [-1.0, 2.0], [2.0, -1.2]])
def test_joint_stiffness_is_jt_kx_j(q):
    k = 250.0
    res = analyse_stiffness(ARM, q, k * np.eye(2))
    np.testing.assert_allclose(res.K0, k * closed_form_jtj(q[1]), rtol=1e-12)
    Kx = np.array([[300.0, 40.0], [40.0, 120.0]])
    J = ARM.kinematics(np.array(q), np.zeros(2)).J
    np.testing.assert_allclose(analyse_stiffness(ARM, q, Kx).K0, J.T @ Kx @ J, rtol=1e-12)
    np.testing.assert_allclose(joint_stiffness(J, Kx), J.T @ Kx @ J, rtol=1e-12)


def test_isotropic_stiffness_with_biarticular_actuator_is_reachable_exactly_in_the_closed_form_band():
    """Kx = k 1 is reachable with Ks, Ke, Kt ≥ 0 iff −min(l1/l2, l2/l1) ≤ cos θ2 ≤ 0."""
    low = -min(L1 / L2, L2 / L1)
    for q2 in np.linspace(0.05, math.pi - 0.05, 120):
        c2 = math.cos(q2)
        res = analyse_stiffness(ARM, [0.4, q2])
        expected = low + 1e-9 <= c2 <= -1e-9
        if abs(c2) > 1e-6 and abs(c2 - low) > 1e-6:  # away from the band's edges
            assert res.biarticular.reachable == expected, (q2, c2)
        if res.biarticular.reachable:
            K0 = res.biarticular.K0
            np.testing.assert_allclose(K0, res.K0, atol=1e-12)
            assert min(res.biarticular.Ks, res.biarticular.Ke, res.biarticular.Kt) >= 0.0
            np.testing.assert_allclose(res.biarticular.Kx, np.eye(2), atol=1e-9)
            assert math.isclose(res.biarticular.Kt, L1 * L2 * c2 + L2**2, abs_tol=1e-12)


def test_isotropic_stiffness_with_monoarticular_actuators_only_needs_cos_theta2_of_minus_l2_over_l1():
    q2 = math.acos(-L2 / L1)  # the off-diagonal l1 l2 cos θ2 + l2² vanishes here only
    on = analyse_stiffness(ARM, [0.2, q2])
    assert on.monoarticular.reachable and on.monoarticular.Kt == 0.0
    assert math.isclose(on.monoarticular.Ks, L1**2 + L2**2 - 2 * L2**2, rel_tol=1e-9)
    assert math.isclose(on.monoarticular.Ke, L2**2, rel_tol=1e-12)
    for other in (q2 - 0.2, q2 + 0.2, 1.0):
        off = analyse_stiffness(ARM, [0.2, other])
        assert not off.monoarticular.reachable
        # the closest mono-articular values keep the diagonal and lose the coupling
        assert math.isclose(off.monoarticular.Ks, off.K0[0, 0]) and math.isclose(off.monoarticular.Ke, off.K0[1, 1])
        assert math.isclose(off.monoarticular.residual,
                            math.sqrt(2) * abs(off.K0[0, 1]) / np.linalg.norm(off.K0), rel_tol=1e-9)


def test_closest_biarticular_values_are_the_non_negative_least_squares_optimum():
    rng = np.random.default_rng(4)
    grid = np.linspace(0.0, 3.0, 61)
    for _ in range(6):
        A = rng.normal(size=(2, 2))
        K0 = A @ A.T
        K0[0, 1] = K0[1, 0] = -abs(K0[0, 1])  # negative coupling: Kt ≥ 0 cannot give it
        fit = fit_actuators(K0, biarticular=True)
        assert not fit.reachable and min(fit.Ks, fit.Ke, fit.Kt) >= 0.0
        err = np.linalg.norm(fit.K0 - K0)
        brute = min(np.linalg.norm(np.array([[s + t, t], [t, e + t]]) - K0)
                    for s, e, t in itertools.product(grid, grid, grid[:21]))
        assert err <= brute + 1e-12
        assert math.isclose(fit.residual, err / np.linalg.norm(K0), rel_tol=1e-9)


def test_reachability_map_marks_the_closed_form_band():
    rmap = reachability_map([L1, L2], resolution=41)
    X, Y = np.meshgrid(rmap.xs, rmap.ys)
    r = np.hypot(X, Y)
    c2 = (r**2 - L1**2 - L2**2) / (2 * L1 * L2)
    assert np.array_equal(rmap.inside, (r >= abs(L1 - L2) + 1e-9) & (c2 <= 1.0 + 1e-12))
    band = rmap.inside & (c2 >= -min(L1 / L2, L2 / L1) + 1e-6) & (c2 <= -1e-6)
    outside_band = rmap.inside & ((c2 < -min(L1 / L2, L2 / L1) - 1e-6) | (c2 > 1e-6))
    assert np.all(rmap.biarticular[band]) and not np.any(rmap.biarticular[outside_band])
    assert band.sum() > 100
    assert np.all(np.isnan(rmap.bi_residual[~rmap.inside]))
    assert not np.any(rmap.monoarticular & ~rmap.inside)


def test_bad_stiffness_inputs_are_refused():
    with pytest.raises(ValueError, match="symmetric"):
        analyse_stiffness(ARM, [0.1, 1.0], np.array([[1.0, 2.0], [0.0, 1.0]]))
    with pytest.raises(ValueError, match="two-link"):
        analyse_stiffness(planar_chain([0.3, 0.3, 0.3]), [0.1, 1.0])
    with pytest.raises(ValueError, match="two finite"):
        analyse_stiffness(ARM, [0.1, float("nan")])
