"""Crash safety: SIGKILL of the writer process (≤ 1 s lost), SIGKILL of a whole `hil demo`."""
import json
import os
import signal
import subprocess
import sys
import time

import pytest

from hil.errors import LogError
from logs.info import info
from logs.reader import LogFile, iter_cycles
from logs.recorder import Recorder
from logs.recover import recover
from logs.synthetic import SyntheticSpec, feed, run_meta, synthetic_cycles
from logs.writer import FLUSH_S

LOGS = [sys.executable, "-m", "hil.cli.logs"]
MAGIC = b"\x89MCAP0\r\n"


def test_writer_sigkill_loses_at_most_the_last_second(tmp_path):
    spec = SyntheticSpec(duration_s=3.0)
    path = tmp_path / "run.mcap"
    rec = Recorder(path, run_meta(spec))
    fed = feed(rec, spec, pace=True, stop_after=2500)  # 2.5 s at 1 kHz, as the loop would
    os.kill(rec.proc.pid, signal.SIGKILL)
    rec.proc.wait()
    # Records go on into the ring (never raised); once the recorder looks at the writer (ring
    # full, flush, close) they, and all later ones, are counted as dropped.
    for c in list(synthetic_cycles(SyntheticSpec(duration_s=0.2)))[:200]:
        rec.cycle(c.header, c.values, c.frames)
    rec.flush()
    assert rec.writer_dead and rec.dropped >= 2 * 200
    for c in list(synthetic_cycles(SyntheticSpec(duration_s=0.05)))[:20]:
        rec.cycle(c.header, c.values, c.frames)
    assert rec.dropped >= 2 * 220
    with pytest.raises(LogError, match="killed by signal 9"):
        rec.close()

    torn = info(path)
    assert torn["truncated"] and not torn["complete"]
    out = tmp_path / "recovered.mcap"
    r = recover(path, out)
    assert not r["source_complete"]
    assert r["first_cycle"] == 0 and r["cycle_gaps"] == [] and r["recovered_cycles"] == r["last_cycle"] + 1
    # Everything but the last chunk interval (0.5 s + the writer's 10 ms batching) is back.
    lost = fed - r["recovered_cycles"]
    assert 0 <= lost <= 1000, lost
    assert lost <= (FLUSH_S + 0.1) * 1000 + 50, lost
    # The recovered file is complete, indexed, and carries its config and the recovery note.
    full = info(out)
    assert full["complete"] and full["cycles"] == r["recovered_cycles"]
    assert "recovery" in full["metadata"] and "config" in full["metadata"]
    from logs.schema import CycleLayout

    layout = CycleLayout(spec.n_joints, 2)
    expected = {c.header[0]: layout.unpack(c.values) for c in synthetic_cycles(spec)}
    for got in list(iter_cycles(out))[-50:]:
        assert got["x"] == expected[got["cycle"]]["x"] and got["v"] == expected[got["cycle"]]["v"]


def test_recover_cli_json_contract(tmp_path):
    spec = SyntheticSpec(duration_s=0.5, pulses=())
    path = tmp_path / "run.mcap"
    rec = Recorder(path, run_meta(spec))
    feed(rec, spec)
    rec.close()
    data = path.read_bytes()
    (tmp_path / "cut.mcap").write_bytes(data[: len(data) // 2])
    p = subprocess.run(LOGS + ["logs", "recover", str(tmp_path / "cut.mcap"), "-o", str(tmp_path / "r.mcap"),
                               "--json"], capture_output=True, text=True, timeout=240)
    assert p.returncode == 0, p.stderr
    r = json.loads(p.stdout)
    for key in ("recovered_cycles", "first_cycle", "last_cycle", "lost_bytes", "cycle_gaps", "messages"):
        assert key in r
    assert r["first_cycle"] == 0 and r["recovered_cycles"] == r["last_cycle"] + 1 > 0
    assert (tmp_path / "r.mcap").read_bytes().endswith(MAGIC)


def test_demo_sigkill_leaves_a_complete_file(tmp_path):
    """Kill -9 a whole `hil demo` mid-run: its writer sees EOF and finishes the file."""
    out = tmp_path / "demo"
    # (60 s: the kill always comes mid-run, however long this machine takes to get to it)
    proc = subprocess.Popen([sys.executable, "-m", "hil.cli", "demo", "--duration", "60", "--out", str(out)],
                            stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    path = out / "run.mcap"
    deadline = time.monotonic() + 120  # (a bound on a failure only: how fast the demo runs is the machine's)
    # Killed once 600 cycles are on disk (the writer closes a chunk every 0.5 s of its clock).
    on_disk = 0
    while on_disk < 600:
        assert proc.poll() is None, proc.stderr.read().decode()
        assert time.monotonic() < deadline, f"{on_disk} cycles on disk after 120 s"
        time.sleep(0.2)
        try:  # (the writer may be half-way through its header)
            on_disk = sum(1 for _ in LogFile(path).messages(topics=["/hil/cycle"])) if path.exists() else 0
        except LogError:
            pass
    proc.kill()
    proc.wait()
    while time.monotonic() < deadline and not path.read_bytes().endswith(MAGIC):
        time.sleep(0.1)
    p = subprocess.run(LOGS + ["logs", "info", str(path), "--json"], capture_output=True, text=True, timeout=240)
    assert p.returncode == 0, p.stderr
    r = json.loads(p.stdout)
    assert r["complete"] and r["first_cycle"] == 0 and r["cycle_gaps"] == []
    # Killed part-way through the run: at least what was on disk before, not the whole 60 s.
    assert on_disk <= r["cycles"] < 60_000
    p = subprocess.run(LOGS + ["logs", "recover", str(path), "-o", str(tmp_path / "rec.mcap"), "--json"],
                       capture_output=True, text=True, timeout=240)
    assert p.returncode == 0, p.stderr
    rr = json.loads(p.stdout)
    assert rr["source_complete"] and rr["recovered_cycles"] == r["cycles"] and rr["last_cycle"] == r["cycles"] - 1
    # ... and what was recorded still replays bit for bit.
    p = subprocess.run(LOGS + ["replay", str(tmp_path / "rec.mcap"), "--verify", "--json"],
                       capture_output=True, text=True, timeout=240)
    assert p.returncode == 0, p.stdout + p.stderr
    v = json.loads(p.stdout)
    assert v["cycles"] == r["cycles"] and v["bit_exact"]
