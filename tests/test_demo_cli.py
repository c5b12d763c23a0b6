"""`hil demo` and `hil replay` as a user runs them: the command-line contract of issue 2."""
import json
import subprocess
import sys
from pathlib import Path

import pytest

HIL = [sys.executable, "-m", "hil.cli"]


@pytest.fixture(scope="module")
def demo(tmp_path_factory):
    out = tmp_path_factory.mktemp("demo")
    proc = subprocess.run(HIL + ["demo", "--duration", "3", "--json", "--out", str(out)],
                          capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0, proc.stderr
    lines = [line for line in proc.stdout.splitlines() if line.strip()]
    assert len(lines) == 1, f"--json must print exactly one JSON object, got: {proc.stdout!r}"
    return json.loads(lines[0]), out


def test_demo_json_contract(demo):
    report, out = demo
    for key in ("cycles", "rate_hz", "deadline_misses", "records", "mcap", "max_contact_force_n"):
        assert key in report, key
    assert report["cycles"] + report["skipped_periods"] in (3000, 3001)
    assert report["deadline_misses"] <= report["cycles"]
    assert report["records"] == report["cycles"]
    assert report["dropped_records"] == 0
    assert Path(report["mcap"]).is_file() and Path(report["mcap"]).parent == out
    assert (out / "demo.png").is_file() and (out / "summary.json").is_file()
    assert report["setpoints_accepted"] == 3 and report["setpoints_rejected"] == 1


def test_contact_force_matches_commanded_stiffness(demo):
    report, _ = demo
    phases = {p["phase"]: p for p in report["phases"]}
    assert set(phases) == {"K = 300 N/m", "K = 600 N/m"}
    for p in phases.values():
        # At rest in contact the wall's push balances the virtual spring: F = K (X0 - X).
        assert p["contact_force_n"] > 5.0
        assert abs(p["force_error_percent"]) < 2.0
        # ... and the two springs in series predict it from the geometry alone.
        assert p["contact_force_n"] == pytest.approx(p["predicted_force_n"], rel=0.02)
    assert phases["K = 600 N/m"]["contact_force_n"] > 1.7 * phases["K = 300 N/m"]["contact_force_n"]


def test_replay_verify_is_bit_exact(demo):
    report, _ = demo
    proc = subprocess.run(HIL + ["replay", report["mcap"], "--verify", "--json"],
                          capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0, proc.stderr
    result = json.loads(proc.stdout)
    assert result["cycles"] == report["cycles"]
    assert result["max_abs_torque_diff"] == 0


def test_replay_of_a_missing_file_is_a_clear_error(tmp_path):
    proc = subprocess.run(HIL + ["replay", str(tmp_path / "nope.mcap"), "--verify"],
                          capture_output=True, text=True, timeout=60)
    assert proc.returncode == 2
    assert "nope.mcap: no such file" in proc.stderr


def test_demo_refuses_a_bad_duration():
    proc = subprocess.run(HIL + ["demo", "--duration", "-1"], capture_output=True, text=True, timeout=60)
    assert proc.returncode == 2 and "--duration must be a positive number" in proc.stderr


@pytest.mark.parametrize("law", ["inertia", "stiffness"])
def test_perturbation_scenario_identifies_the_rendered_impedance(tmp_path, law):
    """Known pulses on the lockstep sim; hil identify recovers K within 2 %, B and M within 5 %
    (M commanded with inertia shaping; with the stiffness law, the arm's own end-point inertia)."""
    proc = subprocess.run(HIL + ["demo", "--scenario", "perturbation", "--law", law, "--json",
                                 "--no-plot", "--out", str(tmp_path)],
                          capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0, proc.stderr
    report = json.loads(proc.stdout)
    axes = report["identification"]["axes"]
    assert [a["axis"] for a in axes] == ["x", "y"]
    for a in axes:
        assert a["k_est"] == pytest.approx(a["k_cmd"], rel=0.02), a
        assert a["b_est"] == pytest.approx(a["b_cmd"], rel=0.05), a
        assert a["m_est"] == pytest.approx(a["m_cmd"], rel=0.05), a
    if law == "inertia":
        assert all(a["m_cmd"] == pytest.approx(1.5) for a in axes)
    ident = subprocess.run(HIL + ["identify", report["mcap"], "--json"], capture_output=True,
                           text=True, timeout=120)
    assert ident.returncode == 0, ident.stderr
    assert json.loads(ident.stdout)["axes"][0]["k_cmd"] == pytest.approx(300.0)
