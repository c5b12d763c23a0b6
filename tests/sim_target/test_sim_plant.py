"""The plant and its sensors: energy, gravity, friction, held body, force pulses, encoders, F/T."""
import numpy as np
import pytest

from control.model import planar_chain
from drivers.protocol import FtStatus
from sim_target.models import build_sim_model
from sim_target.plant import ForcePulse, FrictionSpec, Plant, WallSpec
from sim_target.sensors import FtSensor, JointSensors, SensorSpec

DT = 1e-3


def free_arm(integrator, substeps, n=2):
    links, masses = ([0.5, 0.4], [2.0, 1.5]) if n == 2 else ([0.4, 0.35, 0.25], [1.2, 1.05, 0.75])
    plant = Plant(planar_chain(links, masses, gravity=(0, 0, 0)), [0.3, 1.2, 0.5][:n], WallSpec(),
                  substeps=substeps, integrator=integrator)
    plant.dq[:] = [2.0, -3.0, 1.5][:n]
    return plant


@pytest.mark.parametrize("n", [2, 3])
@pytest.mark.parametrize("integrator,substeps,tolerance", [
    ("semi_implicit_euler", 4, 1e-2),  # measured 2.6e-3 (2 links), 9.0e-3 (3 links), bounded
    ("rk4", 1, 1e-8),  # measured 1.7e-11 and 1.4e-9
])
def test_energy_is_conserved_for_10_s(n, integrator, substeps, tolerance):
    """Zero torque, no friction, no gravity: |E(t) − E(0)| / E(0) stays within the tolerance."""
    plant = free_arm(integrator, substeps, n)
    e0 = plant.energy()
    errors = []
    for k in range(10_000):
        plant.step(np.zeros(n), DT)
        if k % 50 == 0:
            errors.append(abs(plant.energy() - e0) / e0)
    assert max(errors) < tolerance


@pytest.mark.parametrize("integrator", ["semi_implicit_euler", "rk4"])
def test_free_arm_falls_as_aba_predicts(integrator):
    model = planar_chain([0.5, 0.4], [2.0, 1.5], gravity=(0, -9.81, 0))
    plant = Plant(model, [0.0, 0.0], WallSpec(), substeps=10, integrator=integrator)
    ddq0 = model.forward_dynamics(np.zeros(2), np.zeros(2), np.zeros(2))
    plant.step(np.zeros(2), DT)
    np.testing.assert_allclose(plant.dq, ddq0 * DT, rtol=2e-3)
    np.testing.assert_allclose(plant.q, 0.5 * ddq0 * DT**2, rtol=0.1)
    assert ddq0[0] < 0
    # Over 50 ms, against a fine RK4 reference of the same ABA dynamics.
    ref = Plant(model, [0.0, 0.0], WallSpec(), substeps=50, integrator="rk4")
    for _ in range(50):
        ref.step(np.zeros(2), DT)
    for _ in range(49):
        plant.step(np.zeros(2), DT)
    np.testing.assert_allclose(plant.q, ref.q, rtol=0.02 if integrator != "rk4" else 1e-6)


def test_friction_removes_energy_viscous_and_coulomb():
    for friction in (FrictionSpec(viscous_nm_s_rad=0.5), FrictionSpec(coulomb_nm=0.3)):
        plant = Plant(planar_chain([0.5, 0.4], [2.0, 1.5], gravity=(0, 0, 0)), [0.3, 1.2], WallSpec(),
                      friction=friction)
        plant.dq[:] = [2.0, -3.0]
        e = [plant.energy()]
        for _ in range(10):
            for _ in range(100):
                plant.step(np.zeros(2), DT)
            e.append(plant.energy())
        assert all(b < a for a, b in zip(e, e[1:])) and e[-1] < 0.5 * e[0]
    np.testing.assert_allclose(FrictionSpec(0.5, 0.3, 1e-2).torque(np.array([1.0, -1.0])),
                               [-0.8, 0.8], rtol=1e-6)


def test_held_body_weighs_on_the_sensor_and_on_the_joints():
    model = planar_chain([0.5, 0.4], [2.0, 1.5], gravity=(0, -9.81, 0))
    plain = Plant(model, [0.0, 0.0], WallSpec())
    held = Plant(model, [0.0, 0.0], WallSpec(), payload_kg=1.0)
    # Held still by the torque that balances arm and body: the sensor reads the body's weight.
    tau_hold = held.model.gravity(np.zeros(2))
    held.step(tau_hold, DT)
    np.testing.assert_allclose(held.last_contact_force, [0.0, -9.81, 0.0], atol=1e-6)
    np.testing.assert_allclose(tau_hold - plain.model.gravity(np.zeros(2)), [9.81 * 0.9, 9.81 * 0.4], rtol=1e-6)
    # Falling freely, the body is weightless on the sensor (up to the arm's own acceleration).
    held2 = Plant(model, [0.0, 0.0], WallSpec(), payload_kg=1.0)
    held2.step(np.zeros(2), DT)
    assert abs(held2.last_contact_force[1]) < 9.81


def test_force_pulse_moves_the_arm_and_is_measured():
    model = planar_chain([0.5, 0.4], [2.0, 1.5], gravity=(0, 0, 0))
    plant = Plant(model, [0.3, 1.2], WallSpec(), pulses=[ForcePulse(0.0105, 0.005, (0.0, 20.0, 0.0))])
    for _ in range(10):
        plant.step(np.zeros(2), DT)
    assert np.all(plant.dq == 0.0) and np.all(plant.last_contact_force == 0.0)
    plant.step(np.zeros(2), DT)
    np.testing.assert_allclose(plant.last_contact_force, [0.0, 20.0, 0.0])
    for _ in range(10):
        plant.step(np.zeros(2), DT)
    assert np.all(plant.last_contact_force == 0.0)
    v = model.kinematics(plant.q, plant.dq).v
    assert v[1] > 0.02  # pushed along +y (20 N for 5 ms on ~2 kg of apparent mass)


def test_models_the_cli_knows():
    m2 = build_sim_model("planar2")
    assert m2.nv == 2 and m2.endpoint(np.zeros(2)) == pytest.approx([0.9, 0.0])
    m3 = build_sim_model("planar3", gravity="horizontal")
    assert m3.nv == 3 and m3.endpoint(np.zeros(3)) == pytest.approx([1.0, 0.0])
    assert np.allclose(m3.gravity(np.zeros(3)), 0.0)
    with pytest.raises(ValueError, match="known models"):
        build_sim_model("panda")


def test_encoder_quantisation_and_velocity_estimate():
    s = JointSensors(SensorSpec(encoder_counts_per_rev=4096), 1)
    step = 2 * np.pi / 4096
    q, v = s.measure(np.array([0.1]), np.array([9.9]), DT)
    assert abs(q[0] - 0.1) <= step / 2 and (q[0] / step) == pytest.approx(round(q[0] / step))
    assert v[0] == 0.0  # no previous sample yet
    q2, v2 = s.measure(np.array([0.1 + 10 * step]), np.array([9.9]), DT)
    assert v2[0] == pytest.approx(10 * step / DT)  # estimated from counts, not the true 9.9
    ideal = JointSensors(SensorSpec(), 1)
    assert ideal.measure(np.array([0.123456789]), np.array([1.5]), DT) == (np.array([0.123456789]), np.array([1.5]))
    filt = JointSensors(SensorSpec(encoder_counts_per_rev=4096, velocity_filter_hz=50.0), 1)
    filt.measure(np.array([0.0]), np.zeros(1), DT)
    _, vf = filt.measure(np.array([10 * step]), np.zeros(1), DT)
    assert 0 < vf[0] < 10 * step / DT  # low-passed


def test_ft_noise_and_bias_are_seeded_and_saturation_is_flagged():
    spec = SensorSpec(ft_noise_force_n=0.5, ft_noise_torque_nm=0.01, ft_bias_force_n=(1.0, 0.0, 0.0), seed=7)
    a = [FtSensor(spec).measure(np.zeros(3), np.zeros(3))[0] for _ in range(2)]
    np.testing.assert_array_equal(a[0], a[1])  # same seed, same draws
    sensor = FtSensor(spec)
    readings = np.array([sensor.measure(np.zeros(3), np.zeros(3))[0] for _ in range(4000)])
    assert readings[:, 0].mean() == pytest.approx(1.0, abs=0.05)
    assert readings[:, 1].std() == pytest.approx(0.5, rel=0.05)
    big, status = FtSensor(SensorSpec()).measure(np.array([400.0, 0.0, 0.0]), np.zeros(3))
    assert status is FtStatus.SATURATED and big[0] == pytest.approx(327.67)
    nan, status = FtSensor(SensorSpec()).measure(np.array([np.nan, 0.0, 0.0]), np.zeros(3))
    assert status is FtStatus.FAULT and np.all(nan == 0.0)


def test_quiet_ft_path_is_the_numpy_path_bit_for_bit():
    """Without noise or an injected fault the sensor reads six floats in Python; the numpy path
    it stands in for gives the same bits and status (NaN, inf, saturation, -0.0, a bias)."""
    rng = np.random.default_rng(3)
    for spec in (SensorSpec(), SensorSpec(ft_bias_force_n=(0.3, -1.0, 2.0), ft_bias_torque_nm=(0.01, 0.0, -0.2))):
        s = FtSensor(spec)
        for _ in range(3000):
            f, t = rng.normal(0, 200, 3), rng.normal(0, 25, 3)
            if rng.random() < 0.05:
                f[rng.integers(3)] = np.nan
            if rng.random() < 0.05:
                t[rng.integers(3)] = -np.inf
            if rng.random() < 0.05:
                f[:] = -0.0
            quiet = s.measure(f, t)
            s._noisy = True  # force the general path (sigma is 0: the noise adds zeros)
            general = s.measure(f, t)
            s._noisy = False
            assert quiet[1] == general[1] and quiet[0].tobytes() == general[0].tobytes()


@pytest.mark.parametrize("x_wall", [None, 0.3, 0.55, 10.0])
def test_free_space_skips_kinematics_without_changing_a_bit(x_wall, monkeypatch):
    """Away from the wall (and without pulses) the plant skips the kinematics and J' F, which
    would add exact zeros: the trajectory is the same, bit for bit, as with them; in contact
    (x_wall 0.3, 0.55: the arm swings through it) it takes the full path as before."""
    from control.model import TaskSpace

    arm = planar_chain([0.5, 0.4], [2.0, 1.5], task_space=TaskSpace.XY)

    def run(force_full):
        plant = Plant(arm, [0.3, 1.2], WallSpec(x_wall), substeps=4)
        plant.dq[:] = [2.0, -3.0]
        if force_full:
            plant._env_force_possible = lambda q, t: plant._env_active(t)
        xs, contacts = [], 0
        for _ in range(400):
            plant.step(np.array([0.5, -0.2]), DT)
            contacts += bool(plant.last_contact_force.any())
            xs.append(plant.q.tobytes() + plant.dq.tobytes() + plant.last_contact_force.tobytes())
        return xs, contacts

    (fast, contacts), (full, _) = run(False), run(True)
    assert fast == full
    assert (contacts > 0) == (x_wall in (0.3, 0.55))


def test_tip_position_is_the_kinematics_position():
    from control.urdf import panda

    rng = np.random.default_rng(4)
    for model in (panda(), planar_chain([0.5, 0.4, 0.3])):
        for _ in range(200):
            q, dq = rng.uniform(-2, 2, model.nv), rng.uniform(-2, 2, model.nv)
            npos = 3 if model.task_dim == 6 else 2
            assert (model.tip_position(q)[:npos] == model.kinematics(q, dq).x[:npos]).all()
