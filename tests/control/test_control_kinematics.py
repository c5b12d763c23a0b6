"""J and J̇ω against finite differences for every model; task-space errors on S¹ and SO(3);
the shipped Panda against Franka's published DH table; URDF loading by path."""
import math

import numpy as np
import pinocchio as pin
import pytest

from control import PANDA_READY, TaskSpace, load_urdf, panda, panda_urdf_path, planar_chain

H = 1e-6


def _models():
    rng = np.random.default_rng(7)
    yield "2-link xy", planar_chain([0.5, 0.4], [2.0, 1.5]), rng
    yield "3-link xy", planar_chain([0.4, 0.3, 0.25], density=2.0), rng
    yield "3-link xyphi", planar_chain([0.4, 0.3, 0.25], task_space=TaskSpace.XYPHI), rng
    yield "panda spatial", panda(TaskSpace.SPATIAL), rng
    yield "panda xy", panda(TaskSpace.XY), rng


MODELS = list(_models())


def _random_state(model, rng):
    if model.nv == 7:
        q = np.array(PANDA_READY) + rng.uniform(-0.4, 0.4, 7)
    else:
        q = rng.uniform(-np.pi, np.pi, model.nv)
    return q, rng.uniform(-2.0, 2.0, model.nv)


def _pose_derivative(model, q, dqdir, h=H):
    """Central difference of the end-point pose along the joint direction dqdir.

    Positions differentiate as vectors; orientations as world-frame angular velocity
    log3(R(q+h) R(q−h)ᵀ) / 2h, so the rotational rows are checked on SO(3), not on rotvecs.
    """
    pm, data = model.pin_model, model.pin_model.createData()

    def placement(qq):
        pin.framesForwardKinematics(pm, data, qq)
        return data.oMf[model.tip_id].copy()

    a, b = placement(q + h * dqdir), placement(q - h * dqdir)
    lin = (a.translation - b.translation) / (2 * h)
    ang = pin.log3(a.rotation @ b.rotation.T) / (2 * h)
    return np.concatenate((lin, ang))[model._rows]


@pytest.mark.parametrize("name, model, rng", MODELS, ids=[m[0] for m in MODELS])
def test_jacobian_matches_finite_differences(name, model, rng):
    for _ in range(5):
        q, _ = _random_state(model, rng)
        J = model.kinematics(q, np.zeros(model.nv)).J
        J_fd = np.column_stack([_pose_derivative(model, q, e) for e in np.eye(model.nv)])
        np.testing.assert_allclose(J, J_fd, atol=1e-8)


@pytest.mark.parametrize("name, model, rng", MODELS, ids=[m[0] for m in MODELS])
def test_drift_matches_finite_difference_of_jacobian(name, model, rng):
    """J̇ω = d/dt (J(θ(t))) ω at θ̇ = ω, by central difference of J along ω."""
    for _ in range(5):
        q, dq = _random_state(model, rng)
        kin = model.kinematics(q, dq)
        h = 1e-6
        Jp = model.kinematics(q + h * dq, np.zeros(model.nv)).J
        Jm = model.kinematics(q - h * dq, np.zeros(model.nv)).J
        np.testing.assert_allclose(kin.dJ_dq, (Jp - Jm) / (2 * h) @ dq, atol=1e-6)
        dyn = model.dynamics(q, dq)  # the one-pass variant agrees with the separate calls
        np.testing.assert_allclose(dyn.kin.dJ_dq, kin.dJ_dq, atol=1e-12)
        np.testing.assert_allclose(dyn.kin.J, kin.J, atol=1e-12)
        np.testing.assert_allclose(dyn.kin.x, kin.x, atol=1e-12)
        np.testing.assert_allclose(dyn.mass, model.mass_matrix(q), atol=1e-10)
        np.testing.assert_allclose(dyn.nle, model.coriolis(q, dq) + model.gravity(q), atol=1e-9)


def test_xyphi_error_wraps_to_the_short_way_round():
    arm = planar_chain([0.5, 0.4], task_space=TaskSpace.XYPHI)
    e = arm.task_error(np.array([0.1, 0.2, math.pi - 0.1]), np.array([0.0, 0.0, -math.pi + 0.1]))
    np.testing.assert_allclose(e, [0.1, 0.2, -0.2], atol=1e-12)
    e = arm.task_error(np.array([0.0, 0.0, -3.0]), np.array([0.0, 0.0, 3.5]))
    assert -math.pi < e[2] <= math.pi and math.isclose(e[2], -6.5 + 2 * math.pi)
    small = np.array([0.0, 0.0, 0.3])
    assert arm.task_error(small, np.zeros(3))[2] == 0.3  # in-range values are untouched, bit for bit


def test_spatial_error_is_the_rotation_vector_of_r0_rt():
    model = panda(TaskSpace.SPATIAL)
    x = model.endpoint(np.array(PANDA_READY))
    axis = np.array([1.0, -2.0, 0.5]) / np.linalg.norm([1.0, -2.0, 0.5])
    R = pin.exp3(x[3:])
    R0 = pin.exp3(0.4 * axis) @ R  # the target: a 0.4 rad turn about `axis`, in world axes
    x0 = np.concatenate((x[:3] + [0.01, 0.0, -0.02], pin.log3(R0)))
    e = model.task_error(x0, x)
    np.testing.assert_allclose(e[:3], [0.01, 0.0, -0.02], atol=1e-12)
    np.testing.assert_allclose(e[3:], 0.4 * axis, atol=1e-12)
    # near π the rotation-vector difference would jump; the SO(3) error stays the short turn
    R1 = pin.exp3(np.array([0.0, 0.0, math.pi - 0.05]))
    R2 = pin.exp3(np.array([0.0, 0.0, -math.pi + 0.05]))
    e = model.task_error(np.concatenate((np.zeros(3), pin.log3(R1))),
                         np.concatenate((np.zeros(3), pin.log3(R2))))
    np.testing.assert_allclose(e[3:], [0.0, 0.0, -0.1], atol=1e-12)


def _mdh(a, d, alpha, theta):
    """Craig's modified DH transform Rx(alpha) Tx(a) Rz(theta) Tz(d)."""
    ca, sa, ct, st = math.cos(alpha), math.sin(alpha), math.cos(theta), math.sin(theta)
    return np.array(
        [
            [ct, -st, 0, a],
            [st * ca, ct * ca, -sa, -d * sa],
            [st * sa, ct * sa, ca, d * ca],
            [0, 0, 0, 1],
        ]
    )


FRANKA_DH = [  # a, d, alpha from the Franka documentation
    (0.0, 0.333, 0.0), (0.0, 0.0, -math.pi / 2), (0.0, 0.316, math.pi / 2),
    (0.0825, 0.0, math.pi / 2), (-0.0825, 0.384, -math.pi / 2), (0.0, 0.0, math.pi / 2),
    (0.088, 0.0, math.pi / 2),
]


def test_panda_urdf_matches_the_published_dh_table():
    model = panda(TaskSpace.SPATIAL)
    assert model.nq == model.nv == 7
    rng = np.random.default_rng(3)
    data = model.pin_model.createData()
    for q in [np.zeros(7), np.array(PANDA_READY), *rng.uniform(-2.5, 2.5, (5, 7))]:
        T = np.eye(4)
        for (a, d, alpha), theta in zip(FRANKA_DH, q):
            T = T @ _mdh(a, d, alpha, theta)
        T = T @ _mdh(0.0, 0.107, 0.0, 0.0)  # flange
        pin.framesForwardKinematics(model.pin_model, data, q)
        np.testing.assert_allclose(data.oMf[model.tip_id].homogeneous, T, atol=1e-12)
    x = model.endpoint(np.zeros(7))  # at q = 0 the flange is 0.088 m out, 0.926 m up
    np.testing.assert_allclose(x[:3], [0.088, 0.0, 0.926], atol=1e-12)


def test_panda_inertial_parameters_are_those_of_gaz_et_al():
    pm = panda().pin_model
    masses = [pm.inertias[j].mass for j in range(1, 8)]
    np.testing.assert_allclose(
        masses, [4.970684, 0.646926, 3.228604, 3.587895, 1.225946, 1.666555, 0.735522])
    np.testing.assert_allclose(pm.inertias[4].lever, [-5.317e-02, 1.04419e-01, 2.7454e-02])
    np.testing.assert_allclose(pm.effortLimit, [87, 87, 87, 87, 12, 12, 12])
    np.testing.assert_allclose(pm.lowerPositionLimit[3], -3.0718)
    assert panda_urdf_path().name == "panda.urdf" and panda_urdf_path().is_file()


PENDULUM = """<?xml version="1.0"?>
<robot name="pendulum">
  <link name="base"/>
  <link name="rod">
    <inertial><origin xyz="0 0 -0.25"/><mass value="2.0"/>
      <inertia ixx="0.01" ixy="0" ixz="0" iyy="0.01" iyz="0" izz="0.001"/></inertial>
  </link>
  <joint name="hinge" type="revolute">
    <parent link="base"/><child link="rod"/><axis xyz="0 1 0"/>
    <limit lower="-3" upper="3" velocity="5" effort="10"/>
  </joint>
  <link name="tip"/>
  <joint name="tip_joint" type="fixed">
    <parent link="rod"/><child link="tip"/><origin xyz="0 0 -0.5"/>
  </joint>
</robot>
"""


def test_any_urdf_by_path_with_its_last_frame_as_default_tip(tmp_path):
    path = tmp_path / "pendulum.urdf"
    path.write_text(PENDULUM)
    model = load_urdf(path)
    assert model.name == "pendulum" and model.nv == 1 and model.task_dim == 6
    q = np.array([0.3])
    # a 2 kg rod, centre of mass 0.25 m below the hinge: S = m g r sin(q) about +y
    np.testing.assert_allclose(model.gravity(q), [2.0 * 9.81 * 0.25 * math.sin(0.3)], atol=1e-12)
    np.testing.assert_allclose(model.endpoint(q)[:3], [-0.5 * math.sin(0.3), 0, -0.5 * math.cos(0.3)],
                               atol=1e-12)


def test_bad_urdf_inputs_name_what_is_wrong(tmp_path):
    with pytest.raises(ValueError, match="does not exist"):
        load_urdf(tmp_path / "missing.urdf")
    bad = tmp_path / "bad.urdf"
    bad.write_text("<robot name='x'><link name='a'/><joint")
    with pytest.raises(ValueError, match="cannot build a model"):
        load_urdf(bad)
    good = tmp_path / "p.urdf"
    good.write_text(PENDULUM)
    with pytest.raises(ValueError, match="frames are"):
        load_urdf(good, tip_frame="hand")
    with pytest.raises(ValueError, match="gravity"):
        load_urdf(good, gravity=(0.0, float("nan"), 0.0))


def test_forward_dynamics_and_tip_position_are_fresh_arrays_of_pinocchio_s_numbers():
    """forward_dynamics is pin.aba's dω/dt and tip_position the tip frame's placement (from the
    model's live views, without a copy made twice): the same bits, and arrays of their own that
    a later call does not rewrite."""
    model = panda(TaskSpace.SPATIAL)
    rng = np.random.default_rng(7)
    m, d = model.pin_model, model.pin_model.createData()
    q1, q2 = PANDA_READY + 0.1 * rng.standard_normal(7), PANDA_READY + 0.1 * rng.standard_normal(7)
    dq, tau1, tau2 = rng.standard_normal(7), rng.standard_normal(7), rng.standard_normal(7)
    a1 = model.forward_dynamics(q1, dq, tau1)
    assert (a1 == pin.aba(m, d, q1, dq, tau1)).all()
    a2 = model.forward_dynamics(q2, dq, tau2)
    assert (a1 == pin.aba(m, d, q1, dq, tau1)).all() and (a2 == pin.aba(m, d, q2, dq, tau2)).all()
    assert not np.shares_memory(a1, model.data.ddq) and not np.shares_memory(a1, a2)
    p1 = model.tip_position(q1)
    pin.framesForwardKinematics(m, d, q1)
    want1 = d.oMf[model.tip_id].translation.copy()
    assert (p1 == want1).all()
    p2 = model.tip_position(q2)
    assert (p1 == want1).all() and not np.shares_memory(p1, p2)
    assert (p2 == model.kinematics(q2, dq).x[:3]).all()
