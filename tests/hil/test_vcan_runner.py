"""The vcan runner's own logic (tests/vcan/run.py), without booting anything: its arguments and
the host-side real-time settings it gives User-Mode Linux."""
from __future__ import annotations

import importlib.util
import os
import subprocess
import sys
import time
from pathlib import Path

import pytest

RUN_PY = Path(__file__).resolve().parent.parent / "vcan" / "run.py"


@pytest.fixture(scope="module")
def runner():
    spec = importlib.util.spec_from_file_location("hil_vcan_runner", RUN_PY)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def test_host_priority_defaults_to_fifo_10_and_follows_the_environment(runner, monkeypatch):
    monkeypatch.delenv("HIL_VCAN_HOST_PRIORITY", raising=False)
    args, pytest_args = runner.parse_args(["--", "-k", "fd"])
    assert args.host_priority == runner.DEFAULT_HOST_PRIORITY == 10
    assert pytest_args == [*runner.DEFAULT_PYTEST_ARGS, "-k", "fd"]
    monkeypatch.setenv("HIL_VCAN_HOST_PRIORITY", "0")
    assert runner.parse_args([])[0].host_priority == 0


@pytest.mark.parametrize("bad", ["-1", "100"])
def test_out_of_range_host_priority_is_refused_naming_the_allowed_range(runner, bad, capsys):
    with pytest.raises(SystemExit) as exc:
        runner.parse_args(["--host-priority", bad])
    assert exc.value.code == 2
    err = capsys.readouterr().err
    assert f"--host-priority {bad}" in err and "allowed are 0 (off) or 1..99" in err


def test_host_priority_0_changes_nothing(runner):
    preexec, pm_qos, said = runner.host_realtime(0)
    assert preexec is None and pm_qos is None
    assert "off" in said


def test_host_priority_reaches_the_child_and_pm_qos_is_held_until_closed(runner):
    before = os.sched_getscheduler(0), os.sched_getparam(0).sched_priority
    preexec, pm_qos, said = runner.host_realtime(10)
    try:
        # The runner's own policy is left as it was (it only checked that it may set it).
        assert (os.sched_getscheduler(0), os.sched_getparam(0).sched_priority) == before
        probe = "import os; print(os.sched_getscheduler(0), os.sched_getparam(0).sched_priority)"
        out = subprocess.run([sys.executable, "-c", probe], preexec_fn=preexec, capture_output=True,
                             text=True, check=True).stdout.split()
        if os.geteuid() == 0:
            assert "UML at SCHED_FIFO 10 on the host" in said
            assert out == [str(os.SCHED_FIFO), "10"]
            assert pm_qos is not None and "cpu_dma_latency 0" in said
        else:  # said loudly, and the child runs at normal priority
            assert "refused (not root)" in said and preexec is None
            assert out[0] == str(os.SCHED_OTHER)
    finally:
        if pm_qos is not None:
            pm_qos.close()


@pytest.mark.parametrize("bad", ["0", "-2"])
def test_repeat_below_one_is_refused_naming_what_is_allowed(runner, bad, capsys):
    with pytest.raises(SystemExit) as exc:
        runner.parse_args(["--repeat", bad])
    assert exc.value.code == 2
    assert f"--repeat {bad}: allowed are 1 or more runs" in capsys.readouterr().err


def test_repeat_follows_the_environment(runner, monkeypatch):
    monkeypatch.setenv("HIL_VCAN_REPEAT", "5")
    assert runner.parse_args([])[0].repeat == 5


def test_junit_outcome_names_the_tests_that_did_not_pass(runner, tmp_path):
    xml = tmp_path / "junit.xml"
    xml.write_text(
        '<?xml version="1.0"?><testsuites><testsuite name="pytest" tests="3" failures="1" errors="1" '
        'skipped="0"><testcase name="test_a"/><testcase name="test_b"><failure message="x"/></testcase>'
        '<testcase name="test_c"><error message="y"/></testcase></testsuite></testsuites>')
    assert runner.junit_outcome(xml) == "3 tests, 2 not passed: test_b (failure), test_c (error)"
    assert runner.junit_outcome(tmp_path / "none.xml") == "no test report (FileNotFoundError)"


def test_repeat_runs_every_run_prints_a_line_each_and_exits_with_the_first_failure(runner, monkeypatch,
                                                                                  capsys, tmp_path):
    outcomes = iter([(0, "passed in 1 s: 10 tests, 0 not passed"), (1, "FAILED (exit status 1) in 1 s: x"),
                     (0, "passed in 1 s: 10 tests, 0 not passed")])
    seen_args = []

    def fake_run_once(args, pytest_args, python):
        seen_args.append(pytest_args)
        return next(outcomes)

    monkeypatch.setattr(runner, "run_once", fake_run_once)
    monkeypatch.setattr(runner, "become_subreaper", lambda: None)
    rc = runner.main(["--repeat", "3", "--python", sys.executable, "--", "-k", "fd"])
    err = capsys.readouterr().err
    assert rc == 1 and len(seen_args) == 3
    assert all(a == [*runner.DEFAULT_PYTEST_ARGS, "-k", "fd"] for a in seen_args)
    assert "2 of 3 runs passed:" in err
    for i, word in ((1, "passed"), (2, "FAILED"), (3, "passed")):
        assert f"run {i}/3" in err and word in err.split(f"run {i}/3", 1)[1].splitlines()[0]


def test_cpu_share_of_the_machine_is_measured_from_proc_uptime():
    spec = importlib.util.spec_from_file_location("hil_vcanlib", RUN_PY.parent / "vcanlib.py")
    lib = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(lib)
    busy0, total0 = lib.cpu_seconds()
    assert 0 <= busy0 <= total0
    cpu = lib.CpuShare()
    cpu.start()
    t_end = time.monotonic() + 0.3
    while time.monotonic() < t_end:  # one CPU busy for 0.3 s: the share is above 0
        pass
    r = cpu.stop(cycles=30)
    assert r["cycles"] == 30 and r["cpus"] == os.cpu_count()
    assert 0.0 < r["busy_share"] <= 1.0
    assert r["busy_ms_per_cycle"] == pytest.approx(1e3 * r["busy_share"] * r["cpus"] * r["wall_s"] / 30, rel=0.01)
