"""`hil demo` and `hil replay` as a user runs them: the command-line contract of issue 2."""
import json
import subprocess
import sys
from pathlib import Path

import pytest

# What a demo run did in real time: run alone (make test runs the realtime tests after the rest)
pytestmark = pytest.mark.realtime

HIL = [sys.executable, "-m", "hil.cli"]


@pytest.fixture(scope="module")
def demo(tmp_path_factory):
    out = tmp_path_factory.mktemp("demo")
    proc = subprocess.run(HIL + ["demo", "--duration", "3", "--json", "--out", str(out)],
                          capture_output=True, text=True, timeout=240)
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
                          capture_output=True, text=True, timeout=240)
    assert proc.returncode == 0, proc.stderr
    result = json.loads(proc.stdout)
    assert result["cycles"] == report["cycles"]
    assert result["max_abs_torque_diff"] == 0


def test_replay_of_a_missing_file_is_a_clear_error(tmp_path):
    proc = subprocess.run(HIL + ["replay", str(tmp_path / "nope.mcap"), "--verify"],
                          capture_output=True, text=True, timeout=240)
    assert proc.returncode == 2
    assert "nope.mcap: no such file" in proc.stderr


@pytest.mark.parametrize("duration", ["-1", "0", "inf", "nan", "1e9", "0.5", "1.9"])
def test_demo_refuses_a_bad_duration(duration, tmp_path):
    proc = subprocess.run(HIL + ["demo", "--duration", duration, "--out", str(tmp_path / "d")],
                          capture_output=True, text=True, timeout=240)
    assert proc.returncode == 2 and "Traceback" not in proc.stderr, proc.stderr
    assert f"--duration {float(duration)}: must be a finite number of seconds in 2..600 for the wall scenario" \
        in proc.stderr
    assert not (tmp_path / "d").exists()  # refused before anything ran


def test_perturbation_scenario_has_its_own_minimum():
    from hil.demo import check_duration

    assert check_duration(1.0, "perturbation") == 1.0
    with pytest.raises(ValueError, match="in 1..600 for the perturbation scenario"):
        check_duration(0.5, "perturbation")
    with pytest.raises(ValueError, match="in 2..600 for the wall scenario"):
        check_duration(1.0, "wall")


def test_demo_out_must_be_a_usable_folder_without_a_run(tmp_path):
    afile = tmp_path / "a-file"
    afile.write_text("keep me")
    done = tmp_path / "done"
    done.mkdir()
    (done / "run.mcap").write_bytes(b"an earlier run")
    for out, words in ((afile, "exists and is not a folder"), (afile / "sub", "cannot create the folder"),
                       (done, "already holds a run")):
        proc = subprocess.run(HIL + ["demo", "--out", str(out), "--no-plot"], capture_output=True, text=True,
                              timeout=240)
        assert proc.returncode == 2 and "Traceback" not in proc.stderr, proc.stderr
        assert f"--out {out}: {words}" in proc.stderr, proc.stderr
    assert afile.read_text() == "keep me" and (done / "run.mcap").read_bytes() == b"an earlier run"


def test_a_phase_without_contact_says_so(tmp_path):
    """A run that never reaches the wall (synthetic: free space at x = 0.5 m, wall at 0.6 m)."""
    from hil.config import embedded_default
    from hil.demo import format_report
    from hil.demo_analysis import analyse
    from logs.synthetic import SyntheticSpec, write_synthetic

    write_synthetic(tmp_path / "run.mcap", SyntheticSpec(duration_s=2.0))
    result = analyse(tmp_path / "run.mcap", embedded_default(), 2.0)
    result.pop("series")
    assert [p["contact"] for p in result["phases"]] == [False, False]
    for p in result["phases"]:
        assert p["rendered_stiffness_n_m"] is None and p["force_error_percent"] is None
    json.dumps(result, allow_nan=False)  # no NaN in the JSON
    text = format_report(dict(REPORT, phases=result["phases"]))
    assert "K = 300 N/m  no contact in t = 0.84..1.10 s: nothing to measure" in text
    assert "nan" not in text.lower()


REPORT = {"cycles": 1978, "rate_hz": 659.3, "deadline_misses": 7, "overrun_max_us": 853934.0,
          "skipped_periods": 1022, "wake_late_p99_us": 80.0, "compute_p50_us": 300.0, "compute_p99_us": 500.0,
          "records": 1978, "dropped_records": 0, "can_frames_logged": 0, "setpoints_accepted": 3,
          "setpoints_rejected": 1, "phases": [], "files": {}, "scenario": "wall", "law": "stiffness"}


def test_an_overloaded_run_is_flagged():
    from hil.demo import format_report, timing_warning

    w = timing_warning(659.3, 1000.0, 1978, 1022)
    assert "659.3 Hz where 1000 Hz is configured" in w and "1022 of 3000 period slots were skipped" in w
    assert "not those of the designed experiment" in w
    assert timing_warning(999.8, 1000.0, 3000, 0) is None
    assert timing_warning(995.0, 1000.0, 2980, 20) is None  # 0.7 % skipped: within the design
    assert "period slots were skipped" in timing_warning(990.0, 1000.0, 2950, 50)
    text = format_report(dict(REPORT, timing_warning=w))
    assert "  WARNING   the loop ran at 659.3 Hz" in text
    assert "WARNING" not in format_report(dict(REPORT, timing_warning=None))


def test_demo_json_says_whether_the_timing_held(demo):
    report, _ = demo
    assert report["configured_rate_hz"] == 1000.0 and report["duration_s"] == 3.0
    assert report["timing_ok"] == (report["timing_warning"] is None)
    assert all(p["contact"] for p in report["phases"])


@pytest.mark.parametrize("law", ["inertia", "stiffness"])
def test_perturbation_scenario_identifies_the_rendered_impedance(tmp_path, law):
    """Known pulses on the lockstep sim; hil identify recovers K within 2 %, B and M within 5 %
    (M commanded with inertia shaping; with the stiffness law, the arm's own end-point inertia)."""
    proc = subprocess.run(HIL + ["demo", "--scenario", "perturbation", "--law", law, "--json",
                                 "--no-plot", "--out", str(tmp_path)],
                          capture_output=True, text=True, timeout=240)
    assert proc.returncode == 0, proc.stderr
    report = json.loads(proc.stdout)
    assert report["identification"] is not None, (report["identification_error"], report["timing_warning"])
    axes = report["identification"]["axes"]
    assert [a["axis"] for a in axes] == ["x", "y"]
    for a in axes:
        assert a["k_est"] == pytest.approx(a["k_cmd"], rel=0.02), a
        assert a["b_est"] == pytest.approx(a["b_cmd"], rel=0.05), a
        assert a["m_est"] == pytest.approx(a["m_cmd"], rel=0.05), a
    if law == "inertia":
        assert all(a["m_cmd"] == pytest.approx(1.5) for a in axes)
    ident = subprocess.run(HIL + ["identify", report["mcap"], "--json"], capture_output=True,
                           text=True, timeout=240)
    assert ident.returncode == 0, ident.stderr
    r = json.loads(ident.stdout)
    assert r["axes"][0]["k_cmd"] == pytest.approx(300.0)
    if law == "stiffness":
        # The arm's own inertia comes from the recorded config's model, which the service gives
        # logs.identify (logs does not import hil); without it that M is unknown, not guessed.
        assert r["m_source"].startswith("arm model") and r["axes"][0]["m_cmd"] == pytest.approx(axes[0]["m_cmd"])
        from logs.identify import identify

        bare = identify(report["mcap"])
        assert bare["m_source"].startswith("unknown (no arm model given") and bare["axes"][0]["m_cmd"] is None


def test_the_setpoint_publisher_stops_when_its_stdin_closes():
    """A killed demo must not leave its publisher sleeping out the script as an orphan."""
    import os
    import time

    from hil.demo_publisher import wait_until

    r, w = os.pipe()
    with os.fdopen(r) as stream:
        t = time.monotonic()
        assert wait_until(t + 0.05, stream) is True and time.monotonic() - t >= 0.05
        os.close(w)
        t = time.monotonic()
        # False, before its deadline: it returned on the closed stdin (how soon after is the machine's)
        assert wait_until(t + 30.0, stream) is False and time.monotonic() - t < 30.0
