"""Identification on synthetic data with a known answer: M dV/dt = K(X0 - X) + B(V0 - V) + F_ext."""
import json
import subprocess
import sys

import numpy as np
import pytest

from hil.errors import LogError
from logs.identify import identify
from logs.identify_fit import gaussian_kernel, identify_arrays
from logs.synthetic import Pulse, SyntheticSpec, force_series, integrate, write_synthetic

LOGS = [sys.executable, "-m", "hil.cli.logs"]


def simulate(spec, seed=3):
    f = force_series(spec)
    xs, vs = integrate(spec, f)
    rng = np.random.default_rng(seed)
    x = xs + rng.normal(0, spec.noise_x_m, xs.shape)
    v = vs + rng.normal(0, spec.noise_v_m_s, vs.shape)
    f_meas = f + rng.normal(0, spec.noise_f_n, f.shape)
    x0 = np.tile(spec.x0, (len(x), 1))
    return x, v, x0, np.zeros_like(x), f, f_meas


def check(est, spec):
    K, B, M = (np.diag(np.asarray(a)) for a in (spec.K, spec.B, spec.M))
    np.testing.assert_allclose(np.diag(est["K"]), K, rtol=0.02)
    np.testing.assert_allclose(np.diag(est["B"]), B, rtol=0.05)
    np.testing.assert_allclose(np.diag(est["M"]), M, rtol=0.05)


@pytest.mark.parametrize("noise", [(0.0, 0.0, 0.0), (2e-5, 2e-3, 0.05), (5e-5, 5e-3, 0.1)])
def test_recovers_k_b_m_from_known_pulses(noise):
    spec = SyntheticSpec(duration_s=2.5, noise_x_m=noise[0], noise_v_m_s=noise[1], noise_f_n=noise[2])
    x, v, x0, v0, f, f_meas = simulate(spec)
    est = identify_arrays(x, v, x0, v0, f, 1e-3, hold=True)
    check(est, spec)
    assert est["excited"] == [0, 1] and est["lag"] == 0


def test_recovers_k_b_m_from_the_noisy_ft_sample():
    spec = SyntheticSpec(duration_s=2.5)
    x, v, x0, v0, f, f_meas = simulate(spec)
    check(identify_arrays(x, v, x0, v0, f_meas, 1e-3, hold=False), spec)


def test_coupled_impedance_gives_the_full_matrices():
    spec = SyntheticSpec(duration_s=3.0, K=((400.0, 60.0), (60.0, 250.0)), B=((30.0, 5.0), (5.0, 20.0)),
                         M=((1.8, 0.3), (0.3, 1.2)))
    x, v, x0, v0, f, _ = simulate(spec)
    est = identify_arrays(x, v, x0, v0, f, 1e-3)
    np.testing.assert_allclose(est["K"], spec.K, rtol=0.02, atol=3.0)
    np.testing.assert_allclose(est["B"], spec.B, rtol=0.05, atol=0.5)
    np.testing.assert_allclose(est["M"], spec.M, rtol=0.05, atol=0.03)


def test_one_axis_pushed_is_the_per_axis_regression_and_the_other_is_not_estimated():
    spec = SyntheticSpec(duration_s=2.0, pulses=(Pulse(0.2, 0.1, (6.0, 0.0)), Pulse(1.0, 0.3, (-4.0, 0.0))))
    x, v, x0, v0, f, _ = simulate(spec)
    est = identify_arrays(x, v, x0, v0, f, 1e-3)
    assert est["excited"] == [0] and np.isnan(est["K"][1, 1])
    assert est["K"][0, 0] == pytest.approx(400.0, rel=0.02) and est["M"][0, 0] == pytest.approx(1.8, rel=0.05)


def test_a_force_recorded_one_cycle_late_is_found():
    spec = SyntheticSpec(duration_s=2.5)
    x, v, x0, v0, f, _ = simulate(spec)
    late = np.vstack([np.zeros((1, 2)), f[:-1]])
    est = identify_arrays(x, v, x0, v0, late, 1e-3)
    assert est["lag"] == 1
    check(est, spec)


def test_gaussian_filter_is_minus_3_db_at_the_cutoff():
    g = gaussian_kernel(20.0, 1e-3)
    h = abs(np.sum(g * np.exp(-2j * np.pi * 20.0 * 1e-3 * np.arange(len(g)))))
    assert g.sum() == pytest.approx(1.0) and h == pytest.approx(1 / np.sqrt(2), rel=0.01)


def test_identify_cli_on_a_recorded_log(tmp_path):
    spec = SyntheticSpec(duration_s=2.5)
    write_synthetic(tmp_path / "push.mcap", spec)
    p = subprocess.run(LOGS + ["identify", str(tmp_path / "push.mcap"), "--json"], capture_output=True,
                       text=True, timeout=240)
    assert p.returncode == 0, p.stderr
    r = json.loads(p.stdout)
    assert r["force_source"] == "perturbation" and r["force_lag_cycles"] == 0
    axes = {a["axis"]: a for a in r["axes"]}
    assert set(axes) == {"x", "y"}
    for i, name in enumerate(("x", "y")):
        a = axes[name]
        assert set(a) >= {"axis", "k_cmd", "k_est", "b_cmd", "b_est", "m_cmd", "m_est"}
        assert (a["k_cmd"], a["b_cmd"], a["m_cmd"]) == pytest.approx((spec.K[i][i], spec.B[i][i], spec.M[i][i]))
        assert abs(a["k_err_percent"]) < 2 and abs(a["b_err_percent"]) < 5 and abs(a["m_err_percent"]) < 5
    # From the F/T sample instead of the known pulses: same answer within the same bounds.
    r2 = identify(tmp_path / "push.mcap", force_source="f_int", start_s=0.0)
    for a in r2["axes"]:
        assert abs(a["k_err_percent"]) < 2 and abs(a["b_err_percent"]) < 5 and abs(a["m_err_percent"]) < 5


def test_identify_needs_a_push(tmp_path):
    write_synthetic(tmp_path / "still.mcap", SyntheticSpec(duration_s=0.3, pulses=(), noise_f_n=0.0))
    with pytest.raises(LogError, match="nothing was pushed"):
        identify(tmp_path / "still.mcap")
    p = subprocess.run(LOGS + ["identify", str(tmp_path / "still.mcap"), "--force", "perturbation"],
                       capture_output=True, text=True, timeout=240)
    assert p.returncode == 2 and "nothing was pushed" in p.stderr


def test_too_few_contiguous_samples_is_refused_not_fitted():
    spec = SyntheticSpec(duration_s=2.5)
    x, v, x0, v0, f, _ = simulate(spec)
    short = [(a, a + 60) for a in range(150, 2400, 100)]  # many 60-cycle pieces: ~1 sample each
    with pytest.raises(LogError, match="usable samples"):  # (a 20 Hz kernel: 55 samples long)
        identify_arrays(x, v, x0, v0, f, 1e-3, segments=short, cutoff_hz=20.0)
    est = identify_arrays(x, v, x0, v0, f, 1e-3, segments=[(0, 1200), (1300, 2500)])  # one gap
    check(est, spec)


def _write(path, spec, shift=0, pulses=True):
    """A synthetic run; the pulses recorded ``shift`` cycles late, or not at all."""
    from logs.recorder import Recorder
    from logs.synthetic import run_meta, synthetic_cycles

    rec = Recorder(path, run_meta(spec))
    cs = list(synthetic_cycles(spec))
    for i, c in enumerate(cs):
        if pulses and i >= shift and cs[i - shift].perturbation is not None:
            rec.perturbation(c.header[2], cs[i - shift].perturbation[1], cycle=c.header[0])
        rec.cycle(c.header, c.values, c.frames)
    rec.close()
    return path


def test_warns_without_recorded_pulses_and_on_a_poor_fit(tmp_path):
    r = identify(_write(tmp_path / "np.mcap", SyntheticSpec(duration_s=2.0), pulses=False))
    assert r["force_source"] == "f_int" and r["perturbations"] == 0
    assert any("no recorded perturbation pulses" in w for w in r["warnings"])
    noisy = identify(_write(tmp_path / "noisy.mcap", SyntheticSpec(duration_s=2.0, noise_f_n=3.0), pulses=False))
    assert any(w.startswith("poor fit on axis") for w in noisy["warnings"]), noisy["warnings"]
    good = identify(_write(tmp_path / "good.mcap", SyntheticSpec(duration_s=2.0)))
    assert good["warnings"] == []


def test_warns_when_the_lag_is_at_the_edge_of_the_search_range(tmp_path):
    path = _write(tmp_path / "late.mcap", SyntheticSpec(duration_s=2.0), shift=3)
    r = identify(path, max_lag=2)
    assert abs(r["force_lag_cycles"]) == 2
    assert any("at the edge of the search range -2..2" in w for w in r["warnings"]), r["warnings"]
    r = identify(path, max_lag=4)
    assert abs(r["force_lag_cycles"]) == 3 and r["warnings"] == []
    p = subprocess.run(LOGS + ["identify", str(path)], capture_output=True, text=True, timeout=240)
    assert p.returncode == 0 and "warning: the force timing offset found" in p.stdout, p.stderr


def test_a_negative_max_lag_is_refused_by_the_library():
    x = np.zeros((500, 2))
    with pytest.raises(LogError, match="max-lag must be >= 0"):
        identify_arrays(x, x, x, x, np.ones((500, 2)), 1e-3, max_lag=-1)
