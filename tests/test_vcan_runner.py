"""The vcan runner's own logic (tests/vcan/run.py), without booting anything: its arguments and
the host-side real-time settings it gives User-Mode Linux."""
from __future__ import annotations

import importlib.util
import os
import subprocess
import sys
from pathlib import Path

import pytest

RUN_PY = Path(__file__).resolve().parent / "vcan" / "run.py"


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
