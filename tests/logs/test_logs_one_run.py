"""Replay takes one run: one file, or the segments of one rotated run in order (review fixes).

Files of different runs, a file given twice, two whole files of one run, segments out of order
or with segments missing are refused with exit 2 and a message naming the files; recover,
--tolerance, --max-lag and logs info on an empty file give clear errors or words, not tracebacks.
"""
import json
import shutil
import subprocess
import sys

import pytest

from hil.errors import LogError
from logs.recorder import Recorder
from logs.replay import check_one_run
from logs.synthetic import SyntheticSpec, run_meta, write_synthetic

LOGS = [sys.executable, "-m", "hil.cli.logs"]


def run(*args):
    return subprocess.run(LOGS + [str(a) for a in args], capture_output=True, text=True, timeout=240)


@pytest.fixture(scope="module")
def logs(tmp_path_factory):
    d = tmp_path_factory.mktemp("runs")
    spec = SyntheticSpec(duration_s=0.3, pulses=())
    write_synthetic(d / "a.mcap", spec)
    write_synthetic(d / "b.mcap", spec)  # another run: its own start time
    counts = write_synthetic(d / "rot" / "run.mcap", SyntheticSpec(duration_s=1.0, pulses=()), rotate_s=0.25)
    segs = [d / "rot" / p.rsplit("/", 1)[1] for p in counts["files"]]
    assert len(segs) == 4
    return d, segs


def assert_refused(p, *words):
    assert p.returncode == 2, (p.returncode, p.stdout, p.stderr)
    assert "Traceback" not in p.stderr, p.stderr
    for w in words:
        assert str(w) in p.stderr, (w, p.stderr)


def test_two_different_runs_are_refused_naming_both(logs, tmp_path):
    d, _ = logs
    p = run("replay", d / "a.mcap", d / "b.mcap", "--verify")
    assert_refused(p, d / "a.mcap", d / "b.mcap", "are from different runs", "replay each run on its own")
    p = run("replay", d / "a.mcap", d / "b.mcap", "--csv", tmp_path / "o.csv")
    assert_refused(p, "are from different runs")
    assert not (tmp_path / "o.csv").exists()


def test_the_same_file_twice_is_refused(logs):
    d, _ = logs
    assert_refused(run("replay", d / "a.mcap", d / "a.mcap", "--verify"), d / "a.mcap", "given twice")


def test_a_whole_run_and_its_copy_are_refused(logs, tmp_path):
    d, _ = logs
    shutil.copy(d / "a.mcap", tmp_path / "copy.mcap")
    p = run("replay", d / "a.mcap", tmp_path / "copy.mcap", "--verify")
    assert_refused(p, "holds a whole run", "give one file")


def test_segments_out_of_order_or_missing_are_refused_saying_which(logs, tmp_path):
    _, segs = logs
    p = run("replay", segs[1], segs[0], "--csv", tmp_path / "o.csv")
    assert_refused(p, "segments out of order", f"{segs[1]} is segment 2 but comes before {segs[0]} (segment 1)",
                   f"give them in order: {segs[0]} {segs[1]}")
    p = run("replay", segs[0], segs[2], segs[3], "--csv", tmp_path / "o.csv")
    assert_refused(p, f"segment 2 of the run missing between {segs[0]} (segment 1) and {segs[2]} (segment 3)")
    p = run("replay", segs[0], segs[3], "--csv", tmp_path / "o.csv")
    assert_refused(p, "segments 2, 3 of the run missing")
    with pytest.raises(LogError, match="given twice"):
        check_one_run([segs[0], segs[1], segs[0]])


def test_a_rotated_run_in_order_and_a_single_file_still_replay(logs, tmp_path):
    d, segs = logs
    assert check_one_run(segs) == segs
    assert check_one_run(segs[1:3]) == segs[1:3]  # a run may be replayed from a later segment
    p = run("replay", *segs, "--csv", tmp_path / "all.csv", "--json")
    assert p.returncode == 0, p.stderr
    assert json.loads(p.stdout)["csv"]["rows"] == 1000
    p = run("replay", d / "a.mcap", "--csv", tmp_path / "a.csv")
    assert p.returncode == 0, p.stderr


def test_a_negative_tolerance_is_refused(logs):
    d, _ = logs
    for bad in ("-1", "nan"):
        p = run("replay", d / "a.mcap", "--verify", "--tolerance", bad)
        assert_refused(p, f"--tolerance {float(bad)}: must be a number >= 0")
        assert "bit-exact" not in p.stdout


def test_a_negative_max_lag_is_refused(logs):
    d, _ = logs
    assert_refused(run("identify", d / "a.mcap", "--max-lag", "-1"), "max-lag must be >= 0")
    from logs.identify import identify

    with pytest.raises(LogError, match="max-lag must be >= 0"):
        identify(d / "a.mcap", max_lag=-1)


def test_recover_into_a_missing_folder_is_a_clear_error(logs, tmp_path):
    d, _ = logs
    p = run("logs", "recover", d / "a.mcap", "-o", tmp_path / "nope" / "x.mcap")
    assert_refused(p, f"{tmp_path / 'nope' / 'x.mcap'}: cannot write the output: the folder "
                      f"{tmp_path / 'nope'} does not exist")
    assert_refused(run("logs", "recover", d / "a.mcap", "-o", tmp_path), "is a folder")


def test_recover_never_overwrites_a_file_unless_forced(logs, tmp_path):
    d, _ = logs
    out = tmp_path / "kept.mcap"
    out.write_bytes(b"recorded before")
    assert_refused(run("logs", "recover", d / "a.mcap", "-o", out), "already exists (nothing was written)", "--force")
    assert out.read_bytes() == b"recorded before"
    p = run("logs", "recover", d / "a.mcap", "-o", out, "--force")
    assert p.returncode == 0, p.stderr
    assert out.read_bytes().startswith(b"\x89MCAP0")


def test_logs_info_on_a_file_without_cycles_says_so(tmp_path):
    path = tmp_path / "empty.mcap"
    Recorder(path, run_meta(SyntheticSpec())).close()  # channels and metadata, no cycle
    p = run("logs", "info", path)
    assert p.returncode == 0, p.stderr
    assert "None" not in p.stdout
    assert "cycles    none recorded" in p.stdout
