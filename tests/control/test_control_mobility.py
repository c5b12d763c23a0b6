"""End-point mobility W = J I⁻¹ J' (Appendix II): against independent computations, its physical
meaning dV/dt = W F, effective mass, ellipse of gyration; redundant-arm configuration choice."""
import math

import numpy as np
import pinocchio as pin
import pytest

from control import PANDA_READY, TaskSpace, panda, planar_chain
from control.mobility import (
    analyse_mobility, effective_mass, endpoint_mobility, gyration_ellipse, mobility,
)
from control.redundancy import (
    best_configuration, match_mobility, mobility_along, planar_link_lengths,
    self_motion_configuration, two_link_ik,
)

L1, L2, M1, M2 = 0.5, 0.4, 2.0, 1.5


def closed_form_W(q):
    """J I⁻¹ J' of two uniform rods from the textbook J and I(θ)."""
    q1, q12, c2 = q[0], q[0] + q[1], math.cos(q[1])
    J = np.array([[-L1 * math.sin(q1) - L2 * math.sin(q12), -L2 * math.sin(q12)],
                  [L1 * math.cos(q1) + L2 * math.cos(q12), L2 * math.cos(q12)]])
    lc2, i1, i2 = L2 / 2, M1 * L1**2 / 12, M2 * L2**2 / 12
    I = np.array([[M1 * L1**2 / 4 + i1 + M2 * (L1**2 + lc2**2 + 2 * L1 * lc2 * c2) + i2,
                   M2 * (lc2**2 + L1 * lc2 * c2) + i2],
                  [M2 * (lc2**2 + L1 * lc2 * c2) + i2, M2 * lc2**2 + i2]])
    return J @ np.linalg.inv(I) @ J.T


def independent_W(model, q):
    """W from a fresh Pinocchio Data: joint Jacobians and CRBA, inverted with inv()."""
    pm = model.pin_model
    d = pm.createData()
    pin.computeJointJacobians(pm, d, q)
    pin.updateFramePlacements(pm, d)
    J = pin.getFrameJacobian(pm, d, model.tip_id, pin.LOCAL_WORLD_ALIGNED)[model._rows]
    I = pin.crba(pm, d, q)
    I = np.triu(I) + np.triu(I, 1).T
    return J @ np.linalg.inv(I) @ J.T


@pytest.mark.parametrize("q", [[0.3, 0.7], [-1.2, 2.1], [2.5, -0.4], [0.0, 1.5707963]])
def test_two_link_mobility_matches_closed_form(q):
    arm = planar_chain([L1, L2], [M1, M2])
    W = endpoint_mobility(arm, np.array(q))
    np.testing.assert_allclose(W, closed_form_W(q), rtol=1e-9, atol=1e-12)


MODELS = [planar_chain([0.4, 0.3, 0.25], density=2.0),
          planar_chain([0.4, 0.3, 0.25], task_space=TaskSpace.XYPHI), panda(TaskSpace.SPATIAL)]


@pytest.mark.parametrize("model", MODELS, ids=["3-link xy", "3-link xyphi", "panda"])
def test_mobility_is_symmetric_psd_and_equals_independent_j_inv_i_jt(model):
    rng = np.random.default_rng(2)
    for _ in range(5):
        q = (np.array(PANDA_READY) + rng.uniform(-0.5, 0.5, 7)) if model.nv == 7 else rng.uniform(-3, 3, model.nv)
        mob = mobility(model, q)
        np.testing.assert_allclose(mob.W, independent_W(model, q), rtol=1e-9, atol=1e-12)
        np.testing.assert_array_equal(mob.W, mob.W.T)
        assert mob.eigenvalues.min() >= 0.0
        np.testing.assert_allclose(mob.W @ mob.eigenvectors, mob.eigenvectors * mob.eigenvalues,
                                   atol=1e-9)


def test_at_rest_a_force_on_the_end_point_accelerates_it_by_w_f():
    arm = planar_chain([L1, L2], [M1, M2], gravity=(0.0, 0.0, 0.0))
    q = np.array([0.4, 1.1])
    F = np.array([2.0, -1.0])
    J = arm.kinematics(q, np.zeros(2)).J
    dV = J @ arm.forward_dynamics(q, np.zeros(2), J.T @ F)
    np.testing.assert_allclose(dV, endpoint_mobility(arm, q) @ F, rtol=1e-10)


def test_effective_mass_and_the_ellipse_of_gyration():
    arm = planar_chain([L1, L2], [M1, M2])
    q = np.array([0.3, 1.2])
    mob = mobility(arm, q)
    for k in range(2):  # along an eigenvector the apparent mass is 1/λ
        assert math.isclose(effective_mass(mob.W, mob.eigenvectors[:, k]), 1.0 / mob.eigenvalues[k],
                            rel_tol=1e-10)
    u = np.array([1.0, 1.0])
    assert math.isclose(effective_mass(mob.W, 3.0 * u), 1.0 / (u @ mob.W @ u / 2.0), rel_tol=1e-12)
    pts = gyration_ellipse(mob.W, points=50)
    np.testing.assert_allclose(np.einsum("ni,ij,nj->n", pts, mob.W, pts), 1.0, rtol=1e-10)
    # its radius along u is √(apparent mass along u)
    r = np.linalg.norm(pts, axis=1)
    k = int(np.argmax(r))
    assert math.isclose(r[k] ** 2, effective_mass(mob.W, pts[k]), rel_tol=1e-10)
    np.testing.assert_allclose(mob.gyration_radii, 1.0 / np.sqrt(mob.eigenvalues), rtol=1e-12)
    with pytest.raises(ValueError, match="non-zero"):
        effective_mass(mob.W, np.zeros(2))


def test_at_a_singularity_w_exists_and_the_mass_along_the_arm_is_infinite():
    arm = planar_chain([L1, L2], [M1, M2])
    mob = mobility(arm, np.array([0.0, 0.0]))  # arm straight along +x
    assert mob.eigenvalues[0] == 0.0 and mob.eigenvalues[1] > 0.0
    assert math.isinf(effective_mass(mob.W, np.array([1.0, 0.0])))
    assert math.isinf(mob.axis_mass[0]) and math.isfinite(mob.axis_mass[1])
    with pytest.raises(ValueError, match="singular"):
        gyration_ellipse(mob.W)
    with pytest.raises(ValueError, match="square"):
        analyse_mobility(np.ones((2, 3)))


# --- redundant planar arm -------------------------------------------------------------------

ARM3 = planar_chain([0.4, 0.3, 0.25], [1.2, 0.9, 0.5])
TARGET = np.array([0.45, 0.3])


def self_motion_samples(count=720):
    lengths = planar_link_lengths(ARM3)
    for elbow in (1, -1):
        for a in np.linspace(-math.pi, math.pi, count, endpoint=False):
            q = self_motion_configuration(lengths, TARGET, [a], elbow)
            if q is not None:
                yield q


def test_self_motion_keeps_the_end_point_but_changes_the_mobility():
    along_y = [float(endpoint_mobility(ARM3, q)[1, 1]) for q in self_motion_samples(180)]
    for q in self_motion_samples(36):
        np.testing.assert_allclose(ARM3.endpoint(q), TARGET, atol=1e-12)
    assert max(along_y) > 1.5 * min(along_y)


@pytest.mark.parametrize("maximise", [True, False])
def test_best_configuration_beats_every_sampled_self_motion(maximise):
    u = np.array([0.0, 1.0])  # e.g. the normal of a horizontal surface
    choice = best_configuration(ARM3, TARGET, mobility_along(u, maximise))
    np.testing.assert_allclose(ARM3.endpoint(choice.q), TARGET, atol=1e-9)
    sign = 1.0 if maximise else -1.0
    best = sign * float(u @ choice.W @ u)
    sampled = [sign * float(u @ endpoint_mobility(ARM3, q) @ u) for q in self_motion_samples()]
    assert best >= max(sampled) - 1e-9


def test_best_configuration_recovers_a_wanted_mobility():
    q_star = self_motion_configuration(planar_link_lengths(ARM3), TARGET, [0.8], -1)
    W_star = endpoint_mobility(ARM3, q_star)
    choice = best_configuration(ARM3, TARGET, match_mobility(W_star))
    assert choice.cost < 1e-6
    np.testing.assert_allclose(choice.W, W_star, rtol=1e-5, atol=1e-8)


def test_redundancy_inputs_are_checked():
    assert planar_link_lengths(ARM3) == pytest.approx((0.4, 0.3, 0.25))
    with pytest.raises(ValueError, match="planar"):
        planar_link_lengths(panda(TaskSpace.SPATIAL))
    with pytest.raises(ValueError, match="planar_chain"):  # z joints, but not in one plane
        planar_link_lengths(panda(TaskSpace.XY))
    with pytest.raises(ValueError, match="out of reach"):
        best_configuration(ARM3, [2.0, 0.0], mobility_along([1.0, 0.0]))
    assert two_link_ik(0.5, 0.4, 1.0, 0.0) is None
    q = two_link_ik(0.5, 0.4, 0.3, 0.5, elbow=-1)
    assert q[1] < 0
    np.testing.assert_allclose(planar_chain([0.5, 0.4]).endpoint(q), [0.3, 0.5], atol=1e-12)
