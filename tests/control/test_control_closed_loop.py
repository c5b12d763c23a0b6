"""Closed loop in simulation: the laws driving a simulated arm (Pinocchio forward dynamics, RK4).

1. Inertia shaping holding a rigid body Me, external force step F_ext on it: the end-point must
   follow (Me + M) dV/dt = K(X0 − X) + B(V0 − V) + F_ext (eq. 12–13) within 1 % of the step.
2. Stiffness law with gravity compensation under a constant force F: it settles at X0 + K⁻¹F
   within 1 %, on the 2-link arm in a vertical plane and on the 7-DOF Panda in 6-D.
Each has a negative control (F_int not fed back; gravity not compensated) that misses by far.
"""
import math

import numpy as np
import pinocchio as pin
import pytest

from control import (
    PANDA_READY, RobotModel, Setpoint, TaskSpace, inertia_shaping, panda, planar_chain,
    stiffness_damping,
)


def rk4(accel, q, dq, dt, steps, observe):
    """Integrate q̈ = accel(q, q̇) with classic RK4; observe(q, dq) after every step."""
    out = [observe(q, dq)]
    for _ in range(steps):
        k1q, k1v = dq, accel(q, dq)
        k2q, k2v = dq + 0.5 * dt * k1v, accel(q + 0.5 * dt * k1q, dq + 0.5 * dt * k1v)
        k3q, k3v = dq + 0.5 * dt * k2v, accel(q + 0.5 * dt * k2q, dq + 0.5 * dt * k2v)
        k4q, k4v = dq + dt * k3v, accel(q + dt * k3q, dq + dt * k3v)
        q = q + dt / 6.0 * (k1q + 2 * k2q + 2 * k3q + k4q)
        dq = dq + dt / 6.0 * (k1v + 2 * k2v + 2 * k3v + k4v)
        out.append(observe(q, dq))
    return np.array(out), q, dq


def with_held_mass(arm: RobotModel, Me: float) -> RobotModel:
    """The arm holding a point mass Me rigidly at its end-point (the plant of eq. 12)."""
    pm = pin.Model(arm.pin_model)
    tip = pm.frames[arm.tip_id]
    pm.appendBodyToJoint(tip.parentJoint, pin.Inertia(Me, tip.placement.translation, np.zeros((3, 3))),
                         pin.SE3.Identity())
    return RobotModel(pm, "tip", arm.task_space, name=arm.name + "+Me")


def second_order_step(Mt, K, B, F, t):
    """Response from rest of Mt ẍ + B ẋ + K x = F (underdamped), per axis."""
    wn = math.sqrt(K / Mt)
    zeta = B / (2.0 * math.sqrt(K * Mt))
    wd = wn * math.sqrt(1.0 - zeta**2)
    decay = np.exp(-zeta * wn * t)
    return F / K * (1.0 - decay * (np.cos(wd * t) + zeta / math.sqrt(1.0 - zeta**2) * np.sin(wd * t)))


def held_mass_accel(ctrl, plant, sp, Me, F_ext, feed_force=True):
    """Plant accelerations with the force sensor between arm and held mass, read without delay.

    The sensor reads the force of the mass on the arm, F_int = F_ext − Me a_tip, and a_tip
    depends on the torque, which depends on F_int; the law is affine in F_int, so the loop is
    solved exactly: T(F) = T0 + D F, ω̇ = I_p⁻¹(T(F) − n_p + J'F_ext), F = F_ext − Me(J ω̇ + G).
    """
    m = ctrl.task_dim

    def accel(q, dq):
        T0 = inertia_shaping(ctrl, q, dq, sp, np.zeros(m)).tau
        kin = plant.kinematics(q, dq)
        A = np.linalg.inv(plant.mass_matrix(q))
        base = A @ (T0 - plant.coriolis(q, dq) - plant.gravity(q) + kin.J.T @ F_ext)
        if not feed_force:
            return base
        D = np.column_stack([inertia_shaping(ctrl, q, dq, sp, e).tau - T0 for e in np.eye(m)])
        F = np.linalg.solve(np.eye(m) + Me * kin.J @ A @ D, F_ext - Me * (kin.J @ base + kin.dJ_dq))
        return base + A @ D @ F

    return accel


ARMS = {
    "2-link": (lambda: planar_chain([0.5, 0.4], [2.0, 1.5], gravity=(0, 0, -9.81)), [0.4, 1.3]),
    "3-link redundant": (lambda: planar_chain([0.4, 0.3, 0.25], [1.6, 1.2, 0.8], gravity=(0, 0, -9.81)),
                         [0.3, 1.0, -0.6]),
}
M_T, ME = np.array([1.0, 1.5]), 0.5
K_T, B_T = np.array([400.0, 900.0]), np.array([16.0, 30.0])
F_STEP = np.array([4.0, -9.0])  # static deflection 1 cm along x and −1 cm along y
DT, DURATION = 1e-3, 1.5


def run_held_mass(name, feed_force=True):
    make, q0 = ARMS[name]
    ctrl = make()
    plant = with_held_mass(ctrl, ME)
    q0 = np.array(q0)
    x0 = ctrl.endpoint(q0)
    sp = Setpoint(x0, np.zeros(2), np.diag(K_T), np.diag(B_T), np.diag(M_T))
    accel = held_mass_accel(ctrl, plant, sp, ME, F_STEP, feed_force)
    steps = int(round(DURATION / DT))
    xs, _, _ = rk4(accel, q0, np.zeros(ctrl.nv), DT, steps, lambda q, dq: plant.endpoint(q))
    t = np.arange(steps + 1) * DT
    ref = np.column_stack([second_order_step(ME + M_T[i], K_T[i], B_T[i], F_STEP[i], t) for i in (0, 1)])
    return xs - x0, ref


@pytest.mark.parametrize("name", ARMS)
def test_inertia_shaping_with_held_mass_follows_the_coupled_second_order_model(name):
    dx, ref = run_held_mass(name)
    step = np.abs(F_STEP / K_T)
    err = np.abs(dx - ref).max(axis=0)
    assert np.all(err <= 0.01 * step), f"max error {err} vs 1 % of the step {0.01 * step}"
    assert np.all(np.abs(ref).max(axis=0) > 1.2 * step)  # the reference does overshoot: a real test


def test_without_force_feedback_the_held_mass_response_misses():
    dx, ref = run_held_mass("2-link", feed_force=False)
    err = np.abs(dx - ref).max(axis=0)
    assert np.any(err > 0.05 * np.abs(F_STEP / K_T))


def settle_stiffness(model, plant_friction, sp, wrench, q0, dt, duration, gravity_compensation=True):
    """Semi-implicit Euler of the arm under the stiffness law and a constant end-point wrench."""
    q, dq = np.array(q0, dtype=float), np.zeros(model.nv)
    plant = RobotModel(pin.Model(model.pin_model), model.pin_model.frames[model.tip_id].name,
                       model.task_space)
    for _ in range(int(round(duration / dt))):
        tau = stiffness_damping(model, q, dq, sp, gravity_compensation).tau
        J = plant.kinematics(q, dq).J
        ddq = plant.forward_dynamics(q, dq, tau + J.T @ wrench - plant_friction * dq)
        dq = dq + dt * ddq
        q = q + dt * dq
    return q, dq


def test_stiffness_law_with_gravity_compensation_settles_at_k_inverse_f():
    arm = planar_chain([0.5, 0.4], [2.0, 1.5], gravity=(0.0, -9.81, 0.0))  # vertical plane
    q0 = np.array([0.5, 1.2])
    K = np.array([[300.0, 40.0], [40.0, 500.0]])
    F = np.array([3.0, -5.0])
    sp = Setpoint(arm.endpoint(q0), np.zeros(2), K, np.eye(2) * 25.0)
    q, dq = settle_stiffness(arm, 0.0, sp, F, q0, 1e-3, 4.0)
    expected = np.linalg.solve(K, F)
    offset = arm.endpoint(q) - sp.x0
    assert np.linalg.norm(offset - expected) <= 0.01 * np.linalg.norm(expected)
    assert np.linalg.norm(dq) < 1e-3
    q, _ = settle_stiffness(arm, 0.0, sp, F, q0, 1e-3, 4.0, gravity_compensation=False)
    sag = arm.endpoint(q) - sp.x0 - expected
    assert np.linalg.norm(sag) > 0.2 * np.linalg.norm(expected)  # gravity would dominate


def test_panda_spatial_stiffness_law_settles_at_k_inverse_wrench_on_so3():
    model = panda(TaskSpace.SPATIAL)
    q0 = np.array(PANDA_READY)
    K = np.diag([800.0, 800.0, 800.0, 30.0, 30.0, 30.0])
    B = np.diag([40.0, 40.0, 40.0, 1.5, 1.5, 1.5])
    W = np.array([5.0, -3.0, 4.0, 0.3, -0.2, 0.1])  # [N, N m] on the flange, world axes
    sp = Setpoint(model.endpoint(q0), np.zeros(6), K, B)
    q, dq = settle_stiffness(model, 1.0, sp, W, q0, 5e-4, 3.0)  # joint friction damps self-motion
    e = model.task_error(sp.x0, model.endpoint(q))
    expected = -np.linalg.solve(K, W)  # K e + W = 0 at rest
    assert np.all(np.abs(e - expected) <= 0.01 * np.abs(expected)), (e, expected)
