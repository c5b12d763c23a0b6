"""The sampled law's delay in ``hil identify`` (logs/identify.py, module doc): on a closed loop
with a known law delay the model without it reads a low M, the model with it recovers K, B, M;
and end to end, ``hil demo --scenario perturbation --law inertia`` then ``hil identify``."""
import json
import subprocess
import sys

import numpy as np
import pytest

from hil.errors import LogError
from logs.identify import LAW_DELAY_HIL_ARM, LAW_DELAY_JOINT_DRIVES, law_delay
from logs.identify_fit import identify_arrays
from logs.reader import RecordedConfig

HIL = [sys.executable, "-m", "hil.cli"]
DT = 1e-3
K = np.diag([300.0, 300.0])
B = np.diag([25.0, 25.0])
M = np.diag([1.5, 1.5])
# The arm's own end-point inertia [kg], not diagonal: a light arm rendering a heavier M, as the
# demo's 2-link arm is along x (0.52 kg).
LAMBDA = np.array([[0.35, 0.08], [0.08, 0.25]])
PULSES = ((750, 1050, (8.0, 0.0)), (1650, 1950, (0.0, 8.0)), (2400, 2640, (-8.0, -8.0)))  # cycles, N


def sampled_inertia_loop(delay: int, n: int = 3000):
    """The inertia-shaping law in task space on an arm of constant inertia LAMBDA, sampled: cycle j
    reads X_j, V_j and the F/T sample F_int,j = F_ext,j (the force held over [t_j, t_j+1)), and its
    wrench Λ M⁻¹ (K(X0 − X) + B(V0 − V) + F_int) − F_int acts over the interval j + ``delay``.
    The ZOH motion is integrated exactly. Returns x, v, x0, v0, f_ext, f_int (n, 2)."""
    x0 = np.array([0.45, 0.40])
    f_ext = np.zeros((n, 2))
    for a, b, f in PULSES:
        f_ext[a:b] = f
    f_int = f_ext.copy()
    x, v = np.zeros((n, 2)), np.zeros((n, 2))
    x[0] = x0
    lam_inv, gain = np.linalg.inv(LAMBDA), LAMBDA @ np.linalg.inv(M)
    act = np.zeros((n, 2))
    for j in range(n - 1):
        act[j] = gain @ (K @ (x0 - x[j]) + B @ (-v[j]) + f_int[j]) - f_int[j]
        applied = act[j - delay] if j >= delay else np.zeros(2)
        a = lam_inv @ (applied + f_ext[j])
        x[j + 1] = x[j] + v[j] * DT + 0.5 * a * DT * DT
        v[j + 1] = v[j] + a * DT
    return x, v, np.tile(x0, (n, 1)), np.zeros((n, 2)), f_ext, f_int


def errors(est):
    """Largest relative errors of the diagonals of K, B, M [%]."""
    return tuple(float(np.max(np.abs(np.diag(est[k]) / np.diag(ref) - 1))) * 100 for k, ref in
                 (("K", K), ("B", B), ("M", M)))


@pytest.mark.parametrize("delay", [1, 2])
def test_a_law_delay_biases_m_without_the_model_of_it_and_not_with_it(delay):
    x, v, x0, v0, f_ext, f_int = sampled_inertia_loop(delay)
    # Hogan's equation as the old estimator wrote it: no delay, no force feedback term.
    naive = identify_arrays(x, v, x0, v0, f_ext, DT, delay=0)
    assert np.all(np.diag(naive["M"]) < 0.96 * np.diag(M)), naive["M"]  # the low M the demo showed
    # The delay alone is not enough: for `delay` cycles at each step of a push the arm meets it
    # with its own inertia, and that is the feedthrough term.
    no_feedthrough = identify_arrays(x, v, x0, v0, f_ext, DT, delay=delay)
    assert errors(no_feedthrough)[2] > 5.0
    est = identify_arrays(x, v, x0, v0, f_ext, DT, delay=delay, f_int=f_int)
    k_err, b_err, m_err = errors(est)
    assert k_err < 0.1 and b_err < 0.2 and m_err < 0.2, (k_err, b_err, m_err)
    assert est["delay"] == delay and est["lag"] == 0
    # C = M Λ⁻¹: what the arm's own inertia did in the delayed cycles.
    np.testing.assert_allclose(est["feedthrough"], M @ np.linalg.inv(LAMBDA), rtol=0.01, atol=0.02)


def test_the_delay_is_the_one_the_record_has_and_a_wrong_one_is_biased():
    x, v, x0, v0, f_ext, f_int = sampled_inertia_loop(1)
    wrong = identify_arrays(x, v, x0, v0, f_ext, DT, delay=0, f_int=f_int)
    right = identify_arrays(x, v, x0, v0, f_ext, DT, delay=1, f_int=f_int)
    assert errors(right)[1] < 0.2 and errors(wrong)[1] > 1.0  # B off by about K dt / B per cycle


def test_the_law_delay_of_a_record():
    hil_arm = RecordedConfig(toml='[robot]\nname = "a"\n', robot="a", rate_hz=1000.0, embedded=True)
    drives = RecordedConfig(toml='[robot]\nname = "a"\n\n[[joint]]\nname = "j"\nprotocol = "mit"\n', robot="a",
                            rate_hz=1000.0, embedded=True)
    assert law_delay(hil_arm) == LAW_DELAY_HIL_ARM == 0
    assert law_delay(drives) == LAW_DELAY_JOINT_DRIVES == 1
    assert law_delay(None) == LAW_DELAY_HIL_ARM


@pytest.mark.parametrize("delay", [-1, 1.5, True, "1"])
def test_a_bad_delay_is_refused(delay):
    x, v, x0, v0, f_ext, _ = sampled_inertia_loop(1, n=500)
    with pytest.raises(LogError, match="the law delay must be a whole number of cycles >= 0"):
        identify_arrays(x, v, x0, v0, f_ext, DT, delay=delay)


def test_the_cli_refuses_a_bad_delay(tmp_path):
    proc = subprocess.run(HIL + ["identify", str(tmp_path / "none.mcap"), "--delay", "one"], capture_output=True,
                          text=True, timeout=240)
    assert proc.returncode == 2 and "--delay one: the law delay is auto" in proc.stderr, proc.stderr


@pytest.mark.realtime  # (a demo run in real time, asserted on: run alone, as tests/hil/test_demo_cli.py)
@pytest.mark.parametrize("protocol, ft, delay", [("hil", None, 0), ("cia402", "rft", 1), ("mit", "rft", 1)])
def test_demo_perturbation_inertia_then_identify(tmp_path, protocol, ft, delay):
    """The issue's check: K, B, M within 2, 5, 5 % of the commanded, on hil-arm drives (law delay
    0) and on drives of the market with the RFT (delay 1; MIT mode was the worst before: M 1.33
    for 1.5 kg)."""
    args = ["demo", "--scenario", "perturbation", "--law", "inertia", "--protocol", protocol, "--json",
            "--no-plot", "--out", str(tmp_path)] + ([] if ft is None else ["--ft", ft])
    proc = subprocess.run(HIL + args, capture_output=True, text=True, timeout=180)
    assert proc.returncode == 0, proc.stderr
    report = json.loads(proc.stdout)
    assert report["ft"] == ("hil" if protocol == "hil" else "rft")
    ident = subprocess.run(HIL + ["identify", report["mcap"], "--json"], capture_output=True, text=True,
                           timeout=240)
    assert ident.returncode == 0, ident.stderr
    r = json.loads(ident.stdout)
    assert r["law_delay_cycles"] == delay and r["law_delay_from"] == "the record" and r["force_feedback"]
    assert [a["axis"] for a in r["axes"]] == ["x", "y"]
    for a in r["axes"]:
        assert a["excited"], (a, report["timing_warning"])  # (a run that skipped its later pulses says why)
        assert (a["k_cmd"], a["b_cmd"], a["m_cmd"]) == pytest.approx((300.0, 25.0, 1.5)), a
        assert abs(a["k_err_percent"]) < 2 and abs(a["b_err_percent"]) < 5 and abs(a["m_err_percent"]) < 5, a
    # The demo's own table is the same identification.
    assert [a["m_est"] for a in report["identification"]["axes"]] == pytest.approx([a["m_est"] for a in r["axes"]])


@pytest.mark.parametrize("protocol, ft, why", [
    ("hil", "rft", "--ft rft --protocol hil: an arm on hil-arm drives reads its F/T sensor in the hil-arm replies"),
    ("moteus", "hil", "--ft hil --protocol moteus: the hil-arm F/T sensor answers on the hil-arm drives' bus"),
])
def test_demo_refuses_a_sensor_the_protocol_cannot_carry(tmp_path, protocol, ft, why):
    proc = subprocess.run(HIL + ["demo", "--protocol", protocol, "--ft", ft, "--out", str(tmp_path / "d")],
                          capture_output=True, text=True, timeout=240)
    assert proc.returncode == 2 and why in proc.stderr, proc.stderr
    assert not (tmp_path / "d").exists()
