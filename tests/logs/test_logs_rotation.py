"""Rotation by time and by size: every cycle in exactly one file, each file self-contained."""
import pytest

from logs.schema import TOPIC_CAN, TOPIC_CYCLE, TOPIC_LOG, TOPIC_PERTURBATION, TOPIC_SETPOINT, segment_path
from logs.synthetic import FRAME_PLAN, SyntheticSpec, read_back, write_synthetic

ALL_TOPICS = {TOPIC_CYCLE, TOPIC_CAN, TOPIC_SETPOINT, TOPIC_LOG, TOPIC_PERTURBATION}


def check_segments(files, n_cycles):
    all_cycles = []
    for i, f in enumerate(files, start=1):
        lf, cycles, frame_cycles, _perturbations = read_back(f)
        assert not lf.truncated
        assert set(lf.topics()) == ALL_TOPICS, f  # schemas and channels in every file
        assert all(lf.schemas[c.schema_id].encoding == "jsonschema" for c in lf.channels.values())
        assert "[robot]" in lf.metadata["config"]["toml"] and "run" in lf.metadata
        seg = lf.metadata["segment"]
        assert seg["index"] == str(i) and seg["previous"] == ("" if i == 1 else files[i - 2].name)
        assert lf.metadata["segment_end"]["next"] == ("" if i == len(files) else files[i].name)
        # The frames of a cycle are in that cycle's file, all of them.
        assert sorted(set(frame_cycles)) == cycles and len(frame_cycles) == len(FRAME_PLAN) * len(cycles)
        all_cycles += cycles
    assert all_cycles == list(range(n_cycles))  # none lost, none duplicated, in order


def test_rotation_by_time(tmp_path):
    spec = SyntheticSpec(duration_s=2.0)
    counts = write_synthetic(tmp_path / "run.mcap", spec, rotate_s=0.5)
    files = [tmp_path / f"run-{i:04d}.mcap" for i in range(1, 5)]
    assert counts["files"] == [str(f) for f in files] and not (tmp_path / "run.mcap").exists()
    assert not segment_path(tmp_path / "run.mcap", 5).exists()
    check_segments(files, 2000)
    assert [s["cycles"] for s in counts["segments"]] == [500, 500, 500, 500]


def test_rotation_by_size(tmp_path):
    spec = SyntheticSpec(duration_s=3.0)
    counts = write_synthetic(tmp_path / "run.mcap", spec, rotate_mib=0.1)
    files = [tmp_path / p.rsplit("/", 1)[1] for p in counts["files"]]
    assert len(files) >= 3
    check_segments(files, 3000)
    for f in files[:-1]:
        # A file ends at the first cycle boundary after N MiB: at most one chunk (256 KiB
        # uncompressed, ~40 KiB here) past the limit.
        assert 0.1 * 2**20 <= f.stat().st_size <= 0.1 * 2**20 + 64 * 1024


def test_rotation_options_are_checked(tmp_path):
    from hil.errors import LogError
    from logs.recorder import Recorder
    from logs.synthetic import run_meta

    with pytest.raises(LogError, match="rotate_s = 0"):
        Recorder(tmp_path / "x.mcap", run_meta(SyntheticSpec()), rotate_s=0)


def test_a_file_after_a_reload_records_the_config_then_in_force(tmp_path):
    """A reload's config (/hil/config, from its cycle on) is the "config" metadata of the files
    that follow, so a later file read alone still names the config its cycles ran."""
    import dataclasses

    from hil.config import embedded_default, parse_config
    from logs.reader import config_changes, recorded_config
    from logs.recorder import Recorder
    from logs.synthetic import feed, run_meta

    spec = SyntheticSpec(duration_s=1.0)
    base = embedded_default()
    new = dataclasses.replace(base, limits=dataclasses.replace(base.limits, torque_nm=(40.0, 20.0)))
    rec = Recorder(tmp_path / "run.mcap", run_meta(spec), rotate_s=0.5)

    def before_cycle(k, t_wall_ns):
        if k == 300:
            rec.config(t_wall_ns, new.as_record(from_cycle=300))

    try:
        feed(rec, spec, before_cycle=before_cycle)
    finally:
        counts = rec.close()
    first, second = [tmp_path / p.rsplit("/", 1)[1] for p in counts["files"]]
    assert recorded_config(first).from_cycle == 0
    assert parse_config(recorded_config(first).toml).limits == base.limits
    (change,) = config_changes(first)
    assert change.from_cycle == 300 and parse_config(change.toml).limits == new.limits
    later = recorded_config(second)
    assert later.from_cycle == 300 and later.effective and parse_config(later.toml).limits == new.limits
    assert config_changes(second) == []
