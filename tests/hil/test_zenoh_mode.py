"""[zenoh] mode and state_rate_hz: read, refused with the allowed values, passed to the session."""
import json

import pytest

from hil.config import ZenohMode, embedded_default_text, parse_config
from hil.errors import ConfigError, HilError
from hil.zenoh_io import link_config, session_config


def with_zenoh(section: str):
    text = embedded_default_text()
    start, end = text.index("[zenoh]"), text.index("[controller]")
    return parse_config(text[:start] + "[zenoh]\n" + section + "\n\n" + text[end:])


def test_peer_is_the_default_and_listens_on_its_endpoint():
    cfg = with_zenoh('listen = ["tcp/127.0.0.1:7447"]')
    assert cfg.zenoh.mode is ZenohMode.PEER and cfg.zenoh.listen == ("tcp/127.0.0.1:7447",)
    assert json.loads(link_config(cfg).get_json("mode")) == "peer"


def test_a_client_goes_through_its_routers_and_listens_nowhere_unless_told():
    cfg = with_zenoh('mode = "client"\nconnect = ["tcp/127.0.0.1:7448"]')
    assert cfg.zenoh.mode is ZenohMode.CLIENT and cfg.zenoh.listen == ()
    conf = link_config(cfg)
    assert json.loads(conf.get_json("mode")) == "client"
    assert json.loads(conf.get_json("listen/endpoints")) == []
    assert json.loads(conf.get_json("connect/endpoints")) == ["tcp/127.0.0.1:7448"]
    for path in ("scouting/multicast/enabled", "scouting/gossip/enabled"):
        assert json.loads(conf.get_json(path)) is False, path
    told = with_zenoh('mode = "client"\nconnect = ["tcp/127.0.0.1:7448"]\nlisten = ["tcp/127.0.0.1:7449"]')
    assert told.zenoh.listen == ("tcp/127.0.0.1:7449",)


def test_a_mode_not_allowed_is_refused_naming_the_allowed_ones():
    with pytest.raises(ConfigError, match=r"\[zenoh\] mode = 'router': allowed values are \['peer', 'client'\]"):
        with_zenoh('mode = "router"\nconnect = ["tcp/127.0.0.1:7448"]')
    with pytest.raises(ConfigError, match=r'mode = "client": connect must name the router'):
        with_zenoh('mode = "client"')
    with pytest.raises(ConfigError, match="Zenoh mode 'router': allowed are 'peer', 'client'"):
        session_config(connect=("tcp/127.0.0.1:7448",), mode="router")
    with pytest.raises(ConfigError, match="a Zenoh client needs a router"):
        session_config(mode="client")


def test_mode_and_state_rate_go_back_to_toml():
    cfg = with_zenoh('mode = "client"\nconnect = ["tcp/127.0.0.1:7448"]\nstate_rate_hz = 12.5')
    again = parse_config(cfg.to_toml())
    assert again.zenoh == cfg.zenoh
    assert 'mode = "client"' in cfg.to_toml()


@pytest.mark.parametrize("loop_hz, state_hz, every", [
    (1000, 50.0, 20),  # the old STATE_DECIMATION at 1 kHz
    (250, 50.0, 5),  # 50 a second at 250 Hz too (it was 12.5)
    (1000, 1000.0, 1), (250, 4000.0, 1),  # at most every cycle
    (1000, 3.0, 333), (100, 0.5, 200),
])
def test_state_rate_is_a_cycle_count_from_the_loops_rate(loop_hz, state_hz, every):
    text = embedded_default_text().replace("rate_hz = 1000", f"rate_hz = {loop_hz}")
    start, end = text.index("[zenoh]"), text.index("[controller]")
    cfg = parse_config(text[:start] + f"[zenoh]\nstate_rate_hz = {state_hz}\n\n" + text[end:])
    assert cfg.zenoh.state_every(cfg.loop.rate_hz) == every


@pytest.mark.parametrize("bad", ["0", "-1", "5000", '"fast"'])
def test_a_state_rate_out_of_range_is_refused(bad):
    with pytest.raises(ConfigError, match=r"\[zenoh\] state_rate_hz"):
        with_zenoh(f"state_rate_hz = {bad}")


def test_the_client_refuses_a_mode_it_does_not_know():
    from hil.client import HilClient

    with pytest.raises(HilError, match="--mode 'router': allowed are 'peer', 'client'"):
        HilClient("demo-arm", ("tcp/127.0.0.1:7447",), mode="router")


class _StateRecorder:
    """The loop's OperatorIO, recording the cycles its state messages came from."""

    def __init__(self, io):
        self.io, self.cycles = io, []

    def publish_state(self, state: dict) -> None:
        self.cycles.append(state["cycle"])

    def __getattr__(self, name):
        return getattr(self.io, name)


def test_the_loop_publishes_state_on_every_state_every_th_cycle():
    """Counted, not timed: at 250 Hz and state_rate_hz = 50 the loop publishes cycles 0, 5, 10..."""
    from hil.service import Service

    text = embedded_default_text().replace("rate_hz = 1000", "rate_hz = 250").replace(
        'channel = "hil-demo"', 'channel = "state-rate"')
    start, end = text.index("[zenoh]"), text.index("[controller]")
    cfg = parse_config(text[:start] + "[zenoh]\nlisten = []\nstate_rate_hz = 50.0\n\n" + text[end:])
    service = Service(cfg, None)
    loop = service.loop
    assert loop.operator.state_every == 5
    recorder = _StateRecorder(loop.operator.io)
    loop.operator.io = recorder
    try:
        loop.startup()
        loop.run(None, hook=lambda lp: lp.cycles >= 60, hook_every=10)
        loop.shutdown()
    finally:
        service.close()
    assert recorder.cycles and recorder.cycles == list(range(0, loop.cycles, 5))


def test_hil_send_and_list_follow_the_arms_config_and_the_options_win(tmp_path):
    from argparse import Namespace

    from hil.cli.common import zenoh_target

    text = embedded_default_text()
    start, end = text.index("[zenoh]"), text.index("[controller]")
    path = tmp_path / "left.toml"
    path.write_text(text[:start] + '[zenoh]\nmode = "client"\nconnect = ["tcp/127.0.0.1:7448"]\n\n' + text[end:])
    args = Namespace(config=str(path), connect=None, robot=None, mode=None, zenoh_config=None)
    assert zenoh_target(args) == ("demo-arm", ("tcp/127.0.0.1:7448",), None, "client")
    args = Namespace(config=str(path), connect=["tcp/127.0.0.1:7449"], robot="right", mode="peer", zenoh_config=None)
    assert zenoh_target(args) == ("right", ("tcp/127.0.0.1:7449",), None, "peer")
    args = Namespace(config=None, connect=["tcp/127.0.0.1:7449"], mode=None, zenoh_config=None)
    assert zenoh_target(args, need_robot=False) == (None, ("tcp/127.0.0.1:7449",), None, "peer")
    with pytest.raises(HilError, match="give --connect ENDPOINT"):
        zenoh_target(Namespace(config=None, connect=None, mode=None, zenoh_config=None), need_robot=False)
    with pytest.raises(HilError, match="--robot 'a b'"):
        zenoh_target(Namespace(config=None, connect=["tcp/127.0.0.1:1"], robot="a b", mode=None, zenoh_config=None))
