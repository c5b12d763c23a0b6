"""A log recorded before issue 18's structural step replays bit-exact with today's code.

The file's config record, metadata and cycle layout are the old format; whatever the recorder
writes today, the reader and the controller must still rebuild exactly the torques it recorded.
"""
import json
import subprocess
import sys
from pathlib import Path

OLD_LOG = Path(__file__).parent.parent / "data" / "demo-wall-before-step.mcap"


def test_the_old_demo_log_replays_bit_exact():
    assert OLD_LOG.stat().st_size > 100_000, f"{OLD_LOG} is missing or truncated (git LFS pointer?)"
    p = subprocess.run([sys.executable, "-m", "hil.cli", "replay", str(OLD_LOG), "--verify", "--json"],
                       capture_output=True, text=True, timeout=240)
    assert p.returncode == 0, p.stdout + p.stderr
    verify = json.loads(p.stdout)
    assert verify["cycles"] == 2000, verify
    assert verify["bit_exact"] is True and verify["max_abs_torque_diff"] == 0.0, verify
    assert verify["first_differing_cycle"] is None, verify
