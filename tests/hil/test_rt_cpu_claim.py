"""One loop a CPU: a loop claims the CPU it pins itself to, and a second one there is refused,
naming the arm that has it (hil.rt.claim_cpu); in one process or two."""
import os
import subprocess
import sys

import pytest

from hil import rt
from hil.config import embedded_default_text, parse_config
from hil.errors import StartupError

CPU = sorted(os.sched_getaffinity(0))[-1]


@pytest.fixture
def run_dir(tmp_path, monkeypatch):
    monkeypatch.setenv(rt.RUN_DIR_ENV, str(tmp_path / "run"))
    yield tmp_path / "run"
    rt.restore()


def arm(name: str, cpu) -> object:
    text = embedded_default_text().replace('name = "demo-arm"', f'name = "{name}"').replace(
        'cpu_affinity = "auto"', f"cpu_affinity = {cpu}").replace(
        'channel = "hil-demo"', f'channel = "claim-{name}"').replace(
        'listen = ["tcp/127.0.0.1:7447"]', "listen = []")
    return parse_config(text)


def test_two_loops_in_one_process_on_one_cpu_the_second_is_refused(run_dir):
    from hil.service import Service

    before = os.sched_getaffinity(0)
    with Service(arm("left", CPU), None) as left, Service(arm("right", CPU), None) as right:
        left.loop.prepare()
        assert f"CPU {CPU} claimed for arm 'left' ({run_dir / f'cpu{CPU}.claim'})" in left.loop.rt_report.applied
        with pytest.raises(StartupError, match=rf"CPU {CPU} already runs the loop of arm 'left' \(pid {os.getpid()}; "
                                               rf".*give arm 'right' another \[loop\] cpu_affinity"):
            right.loop.prepare()
        left.loop.unprepare()  # the claim goes with the loop's real-time settings
        right.loop.prepare()
        assert any("claimed for arm 'right'" in a for a in right.loop.rt_report.applied)
        right.loop.unprepare()
    assert os.sched_getaffinity(0) == before


def test_a_claim_held_by_another_process_is_refused_and_dies_with_it(run_dir):
    holder = subprocess.Popen(
        [sys.executable, "-c",
         "import sys\nfrom hil import rt\nr = rt.RtReport()\nrt.claim_cpu(%d, 'left', r)\n"
         "print(r.applied[0], flush=True)\nsys.stdin.read()" % CPU],
        stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True, env=dict(os.environ))
    try:
        assert "claimed for arm 'left'" in holder.stdout.readline()
        with pytest.raises(StartupError, match=rf"CPU {CPU} already runs the loop of arm 'left' \(pid {holder.pid}"):
            rt.apply(CPU, 0, False, None, owner="right")
        assert os.sched_getaffinity(0) != {CPU} or len(os.sched_getaffinity(0)) == 1  # nothing applied
    finally:
        holder.stdin.close()
        holder.wait(timeout=30)
    # the holder ended: its lock went with it, whatever its file still says
    report = rt.apply(CPU, 0, False, None, owner="right")
    assert any("claimed for arm 'right'" in a for a in report.applied)
    rt.restore()


def test_without_a_run_dir_nothing_is_claimed_and_the_report_says_so(monkeypatch):
    monkeypatch.delenv(rt.RUN_DIR_ENV, raising=False)
    if os.path.isdir(rt.DEFAULT_RUN_DIR):
        pytest.fail(f"{rt.DEFAULT_RUN_DIR} exists on this machine: this test needs a machine without it")
    report = rt.apply(CPU, 0, False, None, owner="left")
    try:
        assert any(f"CPU {CPU} claim: no $HIL_RUN_DIR" in r for r in report.refused)
        assert not any("claimed" in a for a in report.applied)
    finally:
        rt.restore()


def test_loops_on_different_cpus_both_claim(run_dir):
    cpus = sorted(os.sched_getaffinity(0))
    if len(cpus) < 2:
        pytest.fail("this test needs two CPUs")
    a = rt.RtReport()
    rt.claim_cpu(cpus[0], "left", a)
    rt.claim_cpu(cpus[1], "right", a)
    assert len([x for x in a.applied if "claimed" in x]) == 2
    rt.release_cpus()


def test_the_refusal_names_the_cpus_no_loop_holds(run_dir):
    cpus = sorted(os.sched_getaffinity(0))
    if len(cpus) < 2:
        pytest.fail("this test needs two CPUs")
    r = rt.RtReport()
    rt.claim_cpu(cpus[0], "gone", r)
    rt.release_cpus()  # its file stays, its lock does not
    rt.claim_cpu(cpus[-1], "left", r)
    with pytest.raises(StartupError, match=rf"\(unclaimed: {cpus[0]}"):
        rt.claim_cpu(cpus[-1], "right", r)
    rt.release_cpus()
