"""``hil logs info``: cycles per fault flag, latching faults apart from the stage's limiting."""
from hil.safety import Fault
from logs.info import format_info, info
from logs.recorder import Recorder
from logs.synthetic import SyntheticSpec, run_meta, synthetic_cycles


def test_info_counts_each_flag_and_only_latching_faults_as_faults(tmp_path):
    spec = SyntheticSpec(duration_s=0.1, pulses=())
    flags = {3: int(Fault.RATE_LIMITED), 4: int(Fault.RATE_LIMITED | Fault.TORQUE_LIMITED),
             7: int(Fault.STALE_FT), 8: int(Fault.STALE_FT | Fault.RATE_LIMITED)}
    path = tmp_path / "flags.mcap"
    rec = Recorder(path, run_meta(spec))
    try:
        for c in synthetic_cycles(spec):
            h = list(c.header)
            h[3] = flags.get(h[0], 0)  # the header's fault_flags
            rec.cycle(tuple(h), c.values, c.frames)
    finally:
        rec.close()
    r = info(path)
    assert r["fault_cycles"] == 2  # cycles 7 and 8: stale F/T latches; limiting does not
    assert r["flag_cycles"] == {"torque_limited": 1, "stale_ft": 2, "rate_limited": 3}
    text = format_info(r)
    assert "2 cycles with a latching fault; flags: torque_limited 1, stale_ft 2, rate_limited 3" in text
