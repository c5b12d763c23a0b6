"""Config: the embedded default loads; every bad value is named with what is allowed."""
from pathlib import Path

import pytest

from hil.config import embedded_default, embedded_default_text, load_config, parse_config
from hil.errors import ConfigError


def test_embedded_default_loads():
    cfg = embedded_default()
    assert cfg.robot.n_joints == 2 and cfg.loop.rate_hz == 1000
    assert cfg.sim.embedded and cfg.bus.interface == "inproc"
    assert all(e.startswith("tcp/127.0.0.1:") for e in cfg.zenoh.listen)


def _with(old: str, new: str) -> str:
    text = embedded_default_text()
    assert old in text, old
    return text.replace(old, new, 1)


BAD = [
    ("rate_hz = 1000", "rate_hz = -5", r"\[loop\] rate_hz = -5: allowed range is \[10.0, 4000.0\]"),
    ("rate_hz = 1000", 'rate_hz = "fast"', r"\[loop\] rate_hz = 'fast': must be a finite number"),
    ('interface = "inproc"', 'interface = "udp_multicast"', r"\[bus\] interface = 'udp_multicast': allowed values are \['inproc', 'virtual', 'socketcan'\]"),
    ("masses_kg = [2.0, 1.5]", "masses_kg = [2.0]", r"\[robot\] masses_kg = \[2.0\]: must have 2 entries, has 1"),
    ("links_m = [0.5, 0.4]", "links_m = [0.5, -0.4]", r"\[robot\] links_m\[1\] = -0.4: allowed range is \(0, inf\]"),
    ("stiffness_n_m = [[300.0, 0.0], [0.0, 300.0]]", "stiffness_n_m = [[300.0, 5.0], [0.0, 300.0]]", "must be symmetric"),
    ("stiffness_n_m = [[300.0, 0.0], [0.0, 300.0]]", "stiffness_n_m = [[-300.0, 0.0], [0.0, 300.0]]", "positive semi-definite"),
    ('listen = ["tcp/127.0.0.1:7447"]', 'listen = ["127.0.0.1:7447"]', "must look like 'tcp/127.0.0.1:7447'"),
    ('name = "demo-arm"', 'name = "demo arm/1"', "letters, digits"),
    ("reply_timeout_us = 500", "reply_timeout_us = 2000", "must be shorter than the period 1000 us"),
    ('cpu_affinity = "auto"', 'cpu_affinity = "fast"', 'allowed are "auto", "off" or a CPU this process may run on'),
    ('cpu_affinity = "auto"', 'cpu_affinity = 4096', r"cpu_affinity = 4096: .* a CPU this process may run on: 0"),
    ('listen = ["tcp/127.0.0.1:7447"]', 'listen = ["udp/224.0.0.224:7446"]', "is a multicast address"),
    ('listen = ["tcp/127.0.0.1:7447"]', 'listen = ["tcp/127.0.0.1"]', "a port 1-65535"),
    ('listen = ["tcp/127.0.0.1:7447"]', 'listen = ["tcp/127.0.0.1:70000"]', "a port 1-65535"),
    # The configured X0, K, B, M are the first setpoint: they meet the limits every setpoint meets.
    ("stiffness_n_m = [[300.0, 0.0], [0.0, 300.0]]", "stiffness_n_m = [[1e5, 0.0], [0.0, 300.0]]",
     r"\[controller\] stiffness_n_m: K: largest eigenvalue 100000 N/m exceeds the limit 5000 N/m"),
    ("damping_n_s_m = [[30.0, 0.0], [0.0, 30.0]]", "damping_n_s_m = [[9000.0, 0.0], [0.0, 30.0]]",
     r"\[controller\] damping_n_s_m: B: largest eigenvalue 9000 N s/m exceeds the limit 500"),
    ("x0_m = [0.45, 0.55]", "x0_m = [5.0, 0.55]", r"\[controller\] x0_m: x0 = \[5.0, 0.55\] is outside the workspace box"),
    ("inertia_kg = [[2.0, 0.0], [0.0, 2.0]]", "inertia_kg = [[0.1, 0.0], [0.0, 2.0]]",
     r"\[controller\] inertia_kg: M: smallest eigenvalue 0.1 kg is below the limit 0.2 kg"),
    ("embedded = true", "embedded = 1", r"\[sim\] embedded = 1: must be true or false"),
    ("[record]", "[recording]", r"unknown section\(s\) \['recording'\]"),
    ("rate_hz = 1000", "rate_hz = 1000\nspin_usec = 5", r"\[loop\] unknown key\(s\) \['spin_usec'\] .*allowed are \[.*'spin_us'"),
    ("rate_hz = 1000", "rate_hz = 1000\nphase_timing = 0", r"\[loop\] phase_timing = 0: must be true or false"),
    # [live]: the Foxglove server's address, loopback unless allow_remote
    ('foxglove = ""', 'foxglove = "0.0.0.0:8765"', r"\[live\] foxglove = '0.0.0.0:8765': host 0.0.0.0 is not a loopback"),
    ('foxglove = ""', 'foxglove = "localhost:8765"', r"\[live\] foxglove = 'localhost:8765': host 'localhost' is not an IP"),
    ('foxglove = ""', 'foxglove = "127.0.0.1:99999"', r"\[live\] foxglove = '127.0.0.1:99999': port 99999 is outside"),
    ('foxglove = ""', 'foxglove = 8765', r"\[live\] foxglove = 8765: give \"HOST:PORT\" as a string"),
    ("cycle_rate_hz = 50.0", "cycle_rate_hz = 0", r"\[live\] cycle_rate_hz = 0: allowed range is \(0, "),
    ("events_max = 1024", "events_max = 0", r"\[live\] events_max = 0: must be an integer in \[1, "),
]


@pytest.mark.parametrize("old,new,message", BAD, ids=[b[1] for b in BAD])
def test_bad_values_name_key_value_and_what_is_allowed(old, new, message):
    with pytest.raises(ConfigError, match=message):
        parse_config(_with(old, new))


def test_the_live_view_is_off_by_default_and_not_live_reloadable():
    from hil.config import LIVE_SECTIONS, SECTIONS

    assert all(load_config(p).live.foxglove == "" for p in SHIPPED)
    assert "live" in SECTIONS and "live" not in LIVE_SECTIONS
    cfg = parse_config(_with('foxglove = ""', 'foxglove = "[::1]:0"'))
    assert cfg.live.foxglove == "[::1]:0"
    remote = parse_config(_with('foxglove = ""\n', 'foxglove = "192.0.2.1:8765"\n')
                          .replace("allow_remote = false", "allow_remote = true"))
    assert remote.live.allow_remote and remote.live.foxglove == "192.0.2.1:8765"
    assert _same(parse_config(remote.to_toml()), remote)


def test_missing_required_key_is_named():
    with pytest.raises(ConfigError, match=r"\[robot\] links_m: missing"):
        parse_config(_with("links_m = [0.5, 0.4]", ""))


def test_embedded_sim_needs_an_in_process_bus():
    with pytest.raises(ConfigError, match="embedded = true needs"):
        parse_config(_with('interface = "inproc"', 'interface = "socketcan"'))


def test_not_toml_and_unreadable_file(tmp_path):
    with pytest.raises(ConfigError, match="not valid TOML"):
        parse_config("[robot\nname=")
    with pytest.raises(ConfigError, match="cannot read config file"):
        load_config(tmp_path / "absent.toml")


SHIPPED = sorted((Path(__file__).parent.parent.parent / "hil" / "configs").glob("*.toml"))


def test_the_three_example_configs_are_shipped():
    assert {p.name for p in SHIPPED} >= {"embedded-sim.toml", "vcan-sim.toml", "can0-arm.toml"}


@pytest.mark.parametrize("path", SHIPPED, ids=[p.name for p in SHIPPED])
def test_every_shipped_config_is_valid(path):
    cfg = load_config(path)
    assert cfg.zenoh.listen and all("127.0.0.1" in e for e in cfg.zenoh.listen)


def test_zenoh_config_file_must_exist(tmp_path):
    with pytest.raises(ConfigError, match=r"\[zenoh\] config_file = .*existing Zenoh"):
        parse_config(_with("connect = []", f'connect = []\nconfig_file = "{tmp_path}/none.json5"'))


def test_record_dir_must_not_be_a_file(tmp_path):
    f = tmp_path / "a-file"
    f.write_text("")
    with pytest.raises(ConfigError, match=r"\[record\] dir = .*a-file' is a file: must be a directory"):
        parse_config(_with('dir = "runs"', f'dir = "{f}"'))


def test_the_shipped_setpoint_schema_file_is_the_one_the_service_publishes():
    import json

    from hil.setpoint import SETPOINT_JSON_SCHEMA

    path = Path(__file__).parent.parent.parent / "hil" / "schemas" / "setpoint.schema.json"
    assert json.loads(path.read_text()) == SETPOINT_JSON_SCHEMA, (
        "hil/schemas/setpoint.schema.json is stale: regenerate it from hil.setpoint.SETPOINT_JSON_SCHEMA")


def test_check_refuses_a_socketcan_config_above_the_bus_load_limit():
    import subprocess
    import sys

    root = Path(__file__).parent.parent.parent / "examples" / "bus-load"
    r = subprocess.run([sys.executable, "-m", "hil.cli", "run", "--config", str(root / "arm7-classic.toml"),
                        "--check"], capture_output=True, text=True, timeout=240)
    assert r.returncode == 2 and "above the 70 % limit" in r.stderr and "OK" not in r.stdout, r.stderr
    r = subprocess.run([sys.executable, "-m", "hil.cli", "run", "--config", str(root / "arm7-fd.toml"),
                        "--check"], capture_output=True, text=True, timeout=240)
    assert r.returncode == 0 and r.stdout.strip().endswith(": OK"), r.stderr


# --- the effective config as TOML, and the vocabularies ----------------------------------------
def _same(a, b) -> bool:
    import dataclasses

    return dataclasses.replace(a, source="") == dataclasses.replace(b, source="")


@pytest.mark.parametrize("path", SHIPPED, ids=[p.name for p in SHIPPED])
def test_to_toml_parses_back_to_the_same_config(path):
    cfg = load_config(path)
    assert _same(parse_config(cfg.to_toml()), cfg)


def test_to_toml_writes_the_values_a_replace_made_not_the_original_text():
    import dataclasses

    from control.laws import Law
    from control.urdf import panda_urdf_path
    from hil.config import RobotKind
    from hil.safety import StopCategory

    base = embedded_default()
    cfg = dataclasses.replace(
        base,
        sim=dataclasses.replace(base.sim, wall_x_m=None, pulses=((0.5, 0.1, 8.0, 0.0, 0.0),)),
        controller=dataclasses.replace(base.controller, law=Law.INERTIA),
        safety=dataclasses.replace(base.safety, reactions=(("stale_state", StopCategory.HOLD),)
                                   + base.safety.reactions[1:]),
        record=dataclasses.replace(base.record, dir='runs/"quoted" \\ back\tslash é \x7f'),
    )
    again = parse_config(cfg.to_toml())
    assert _same(again, cfg)
    assert again.sim.wall_x_m is None and again.controller.law is Law.INERTIA
    assert dict(again.safety.reactions)["stale_state"] is StopCategory.HOLD
    # degrees that are no round number still give back the very radians
    text = _with("q_init_deg = [10.0, 80.0]", "q_init_deg = [12.3456789012345, 79.99999999999]")
    cfg = parse_config(text)
    assert _same(parse_config(cfg.to_toml()), cfg)
    urdf = parse_config(load_config(SHIPPED[[p.name for p in SHIPPED].index("panda-embedded.toml")]).to_toml()
                        .replace('model = "panda"', f'model = "urdf"\nurdf = "{panda_urdf_path()}"\n'
                                 'tip_frame = "panda_hand_tcp"'))
    assert urdf.robot.model is RobotKind.URDF and _same(parse_config(urdf.to_toml()), urdf)


def test_the_vocabularies_are_enums_that_compare_as_the_files_words():
    from control.laws import Law
    from control.model import TaskSpace
    from hil.config import BusInterface, RobotKind

    cfg = embedded_default()
    assert cfg.robot.model is RobotKind.PLANAR and cfg.robot.task_space is TaskSpace.XY
    assert cfg.bus.interface is BusInterface.INPROC and cfg.bus.interface == "inproc"
    assert cfg.controller.law is Law.STIFFNESS and cfg.controller.law == 0
    assert Law.labels() == ("stiffness", "inertia") and Law.of("inertia") is Law.INERTIA
    with pytest.raises(ValueError, match=r"'admittance': allowed are \['stiffness', 'inertia'\]"):
        Law.of("admittance")
    with pytest.raises(ConfigError, match=r"\[controller\] law = 'admittance': allowed values are "
                                          r"\['stiffness', 'inertia'\]"):
        parse_config(_with('law = "stiffness"', 'law = "admittance"'))
    with pytest.raises(ConfigError, match=r"\[robot\] task_space = 'xyz': allowed values are "
                                          r"\['xy', 'xyphi', 'spatial'\]"):
        parse_config(_with('name = "demo-arm"', 'name = "demo-arm"\ntask_space = "xyz"'))


def test_an_unknown_key_is_named_with_every_allowed_key_of_its_section():
    with pytest.raises(ConfigError) as e:
        parse_config(_with("torque_nm = [60.0, 30.0]", "torque_nm = [60.0, 30.0]\ntorque_max = 1"))
    message = str(e.value)
    assert message.startswith("[limits] unknown key(s) ['torque_max']")
    for key in ("torque_nm", "stiffness_max_n_m", "workspace_min_m", "workspace_max_m", "max_x0_step_m"):
        assert repr(key) in message
