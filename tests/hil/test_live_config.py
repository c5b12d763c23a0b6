"""The recorded config is the effective one: a reload mid-run is recorded with the cycle it applies
from, and replay --verify stays bit-exact across it; what cannot change live is refused by name
with the running config kept; and a log recorded before (the original TOML text only) replays
bit-exactly still."""
import dataclasses

import pytest
from conftest import run_cycles, steady

from hil.config import parse_config
from hil.daemon import reload_config
from hil.errors import ConfigError
from hil.replay import robot_name, verify
from hil.service import Service
from logs.reader import config_changes, iter_cycles, recorded_config
from logs.schema import TOPIC_CONFIG

RELOAD_AT = 250  # the first cycle the reloaded limits apply to


def _tighter(cfg):
    """Torque limits below what the law asks while the arm holds itself up, a slower torque rate
    and another hold damping: every cycle after the reload is clamped differently."""
    return dataclasses.replace(
        cfg,
        limits=dataclasses.replace(cfg.limits, torque_nm=(9.0, 4.0)),
        safety=dataclasses.replace(cfg.safety, torque_rate_nm_s=(500.0, 300.0), hold_damping_nm_s=(3.0, 2.0)),
        controller=dataclasses.replace(cfg.controller, stiffness_n_m=((500.0, 0.0), (0.0, 500.0))),
    )


def _run(cfg, path, hook=None, cycles=600):
    """``cycles`` of the embedded arm (counted, not timed: the lockstep target makes them the same
    cycles on a loaded machine); ``hook(loop)`` after every cycle."""
    service = Service(cfg, path)
    try:
        service.loop.startup()
        summary = run_cycles(service.loop, cycles, hook=hook)
        service.loop.shutdown()
    finally:
        service.close()
    return service, summary


def _copy_log(path, out, keep_config_messages=True, config_meta=None):
    """Rewrite a log: without its /hil/config messages, and/or with other "config" metadata."""
    from mcap.reader import make_reader
    from mcap.writer import Writer

    with open(path, "rb") as f_in, open(out, "wb") as f_out:
        reader = make_reader(f_in)
        w = Writer(f_out)
        w.start()
        for meta in reader.iter_metadata():
            data = dict(meta.metadata)
            if meta.name == "config" and config_meta is not None:
                data = config_meta
            w.add_metadata(meta.name, data)
        channels = {}
        for schema, channel, message in reader.iter_messages():
            if channel.topic == TOPIC_CONFIG and not keep_config_messages:
                continue
            if channel.id not in channels:
                sid = w.register_schema(schema.name, schema.encoding, schema.data)
                channels[channel.id] = w.register_channel(channel.topic, channel.message_encoding, sid)
            w.add_message(channels[channel.id], message.log_time, message.data, message.publish_time)
        w.finish()
    return out


@pytest.fixture
def reloaded(embedded_cfg, tmp_path):
    """600 cycles at 1 kHz; the limits tightened (in-process, as SIGHUP does) before cycle RELOAD_AT."""
    cfg = steady(embedded_cfg)
    new = _tighter(cfg)
    applied = []

    def hook(loop):
        if loop.cycles == RELOAD_AT:
            applied.append(loop.apply_live_config(new))

    path = tmp_path / "reload.mcap"
    service, summary = _run(cfg, path, hook)
    assert len(applied) == 1 and summary.cycles == 600
    return cfg, new, path, service


def test_a_reload_is_recorded_with_the_cycle_it_applies_from(reloaded):
    cfg, new, path, service = reloaded
    start = recorded_config(path)
    assert start.effective and start.from_cycle == 0 and start.robot == cfg.robot.name
    assert start.rate_hz == cfg.loop.rate_hz and start.embedded is True
    # the effective config, not the file's text: the test's free port and channel are in it
    assert parse_config(start.toml).zenoh.listen == cfg.zenoh.listen
    (change,) = config_changes(path)
    assert change.from_cycle == RELOAD_AT
    running = parse_config(change.toml)
    assert running.limits == new.limits and running.safety == new.safety
    assert service.loop.cfg.limits == new.limits and running.bus == cfg.bus


def test_replay_is_bit_exact_across_a_reload_that_changed_the_limits(reloaded):
    cfg, _new, path, _service = reloaded
    recs = list(iter_cycles(path))
    limited = [max(abs(t) for t in r["tau_limited"]) for r in recs]
    assert max(limited[RELOAD_AT:]) <= 9.0 < max(limited[:RELOAD_AT])  # the new limits clamped
    result = verify(path)
    assert result["bit_exact"] and result["cycles"] == len(recs), result


def test_without_the_reload_record_replay_diverges_where_the_reload_applied(reloaded, tmp_path):
    _cfg, _new, path, _service = reloaded
    stripped = _copy_log(path, tmp_path / "stripped.mcap", keep_config_messages=False)
    result = verify(stripped)
    assert not result["ok"] and result["first_differing_cycle"] >= RELOAD_AT, result


@pytest.mark.parametrize("section,field,value,named", [
    ("loop", "rate_hz", 500.0, "[loop] rate_hz"),
    ("bus", "channel", "another-bus", "[bus] channel"),
    ("robot", "name", "another-arm", "[robot] name"),
])
def test_what_cannot_change_live_is_refused_by_name_and_the_running_config_stays(
        embedded_cfg, tmp_path, section, field, value, named):
    service = Service(embedded_cfg, tmp_path / "refused.mcap")
    try:
        loop = service.loop
        before, limits_before = loop.cfg, loop.safety.spec
        new = _tighter(embedded_cfg)
        new = dataclasses.replace(new, **{section: dataclasses.replace(getattr(new, section), **{field: value})})
        with pytest.raises(ConfigError, match=rf"^{named.replace('[', '.').replace(']', '.')} cannot change "
                                              r"while running \(only \[controller\], \[limits\], \[safety\] can\)"):
            loop.apply_live_config(new)
        assert loop.cfg is before and loop.safety.spec is limits_before
        assert loop.controller.cfg is before
    finally:
        service.close()
    assert config_changes(tmp_path / "refused.mcap") == []


def test_the_daemons_reload_refuses_a_file_that_changes_the_rate_and_keeps_the_config(embedded_cfg, tmp_path):
    text = embedded_cfg.to_toml()
    service = Service(embedded_cfg, None)
    try:
        before = service.loop.cfg
        f = tmp_path / "arm.toml"
        f.write_text(text.replace("rate_hz = 1000.0", "rate_hz = 500.0").replace(
            "torque_nm = [60.0, 30.0]", "torque_nm = [50.0, 30.0]"))
        ok, message = reload_config(service, f)
        assert not ok and message.startswith("reload refused, old config stays: [loop] rate_hz cannot change")
        assert service.loop.cfg is before and service.cfg is embedded_cfg
        f.write_text(text.replace("torque_nm = [60.0, 30.0]", "torque_nm = [50.0, 30.0]"))
        ok, message = reload_config(service, f)
        assert ok and message == "reloaded gains and limits"
        assert service.loop.cfg.limits.torque_nm == (50.0, 30.0) and service.cfg is service.loop.cfg
        assert list(service.loop.safety.limit) == [50.0, 30.0]
    finally:
        service.close()


def test_a_log_recorded_before_the_effective_config_still_replays_bit_exactly(embedded_cfg, tmp_path):
    """Such a log carries {"toml": the config file's original text} and nothing else."""
    from hil.config import embedded_default_text

    path = tmp_path / "run.mcap"
    _run(embedded_cfg, path, cycles=300)
    old = _copy_log(path, tmp_path / "old-format.mcap", config_meta={"toml": embedded_default_text()})
    rc = recorded_config(old)
    assert not rc.effective and rc.toml == embedded_default_text()
    assert (rc.robot, rc.rate_hz, rc.embedded, rc.from_cycle) == ("demo-arm", 1000.0, True, 0)
    assert robot_name(old) == "demo-arm"
    result = verify(old)
    assert result["bit_exact"] and result["cycles"] == len(list(iter_cycles(path))), result


def test_a_reload_whose_margin_the_running_posture_gains_break_is_refused(tmp_path):
    """A redundant arm holding posture gains inside the null-space bound at the running gain
    margin; a reload raising [safety] gain_margin so far that they are past it is refused, naming
    the posture gain, and the running config stays."""
    import numpy as np

    from hil.config import shipped_config
    from hil.zenoh_io import free_tcp_port

    base = shipped_config("planar3-embedded.toml")
    cfg = dataclasses.replace(base, zenoh=dataclasses.replace(base.zenoh, listen=(f"tcp/127.0.0.1:{free_tcp_port()}",)),
                              bus=dataclasses.replace(base.bus, channel=f"posture-{free_tcp_port()}"),
                              loop=dataclasses.replace(base.loop, sched_fifo_priority=0, cpu_affinity="off"))
    with Service(cfg, None) as service:
        loop = service.loop
        loop.startup()
        bound = loop.smoother.gain_check.posture
        assert bound is not None
        d = 0.9 * bound.damping_max()  # inside the bound at the running margin
        loop.smoother.posture_gains = np.array([0.0, d])
        assert loop.smoother.posture_error() is None
        stricter = dataclasses.replace(cfg, safety=dataclasses.replace(cfg.safety, gain_margin=cfg.safety.gain_margin * 4))
        with pytest.raises(ConfigError, match="reload refused:.*posture"):
            loop.apply_live_config(stricter)
        assert loop.cfg.safety.gain_margin == cfg.safety.gain_margin
        loop.shutdown()


def test_a_reload_applies_the_gains_and_law_it_changes_and_leaves_the_others(embedded_cfg):
    """The reloaded file's M and law reach the smoother (its target and law); a reload that
    changes only a limit leaves the operator's K as the setpoint made it."""
    import numpy as np

    from control.laws import Law

    with Service(embedded_cfg, None) as service:
        loop = service.loop
        loop.startup()
        s = loop.smoother
        s.target = s.target._replace(K=np.diag([450.0, 450.0]))  # as an operator's setpoint left it
        limits_only = dataclasses.replace(embedded_cfg, limits=dataclasses.replace(embedded_cfg.limits,
                                                                                   wrench_max_n=40.0))
        loop.apply_live_config(limits_only)
        np.testing.assert_array_equal(s.target.K, np.diag([450.0, 450.0]))
        c = embedded_cfg.controller
        law_and_m = dataclasses.replace(limits_only, controller=dataclasses.replace(
            c, law=Law.INERTIA, inertia_kg=((2.2, 0.0), (0.0, 2.2))))
        loop.apply_live_config(law_and_m)
        assert s.law == Law.INERTIA
        np.testing.assert_array_equal(s.target.M, np.diag([2.2, 2.2]))
        np.testing.assert_array_equal(s.target.K, np.diag([450.0, 450.0]))
        loop.shutdown()
