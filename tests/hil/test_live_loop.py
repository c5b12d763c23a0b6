"""The live view wired into the running service ([live] foxglove): the in-process loop serves
its cycles, events and status to a Foxglove-protocol client (tests/hil/test_live.py's), and what the
client gets is what the MCAP holds for the same cycles; with the live view off no server is made.
"""
import dataclasses
import json
import time

import jsonschema
import pytest
from conftest import WAIT_S

from control.laws import Law
from hil.live import LiveProcess, NullLive
from hil.service import Service
from hil.zenoh_io import SetpointPublisher
from logs.reader import iter_cycles, iter_messages
from logs.schema import STATE_SCHEMA, TOPIC_CYCLE, TOPIC_LOG, TOPIC_STATE
from tests.hil.test_live import FoxgloveClient, wait_subscribed


def _live_cfg(cfg, law: Law = Law.STIFFNESS):
    return dataclasses.replace(cfg, live=dataclasses.replace(cfg.live, foxglove="127.0.0.1:0"),
                               controller=dataclasses.replace(cfg.controller, law=law))


def _until_event(client: FoxgloveClient, text: str) -> list[tuple[str, int, dict]]:
    """Every message until an event whose message contains ``text`` (the run's last); a message
    that never comes fails the test (FoxgloveClient's RECV_S)."""
    got = []
    while True:
        msg = client.messages(1)[0]
        got.append(msg)
        if msg[0] == TOPIC_LOG and text in msg[2]["message"]:
            return got


# The stiffness law's record is staged whole (the live view copies it after the hand-off); the
# inertia law's goes as parts (the loop packs its values for the view, the recorder's way).
@pytest.mark.parametrize("law", [Law.STIFFNESS, Law.INERTIA], ids=["staged", "packed"])
def test_the_running_loop_serves_its_cycles_events_and_state_as_recorded(embedded_cfg, tmp_path, law):
    cfg = _live_cfg(embedded_cfg, law)
    path = tmp_path / "run.mcap"
    with Service(cfg, path) as service:
        live = service.live
        assert isinstance(live, LiveProcess) and service.loop.live is live and live.port > 0
        assert live.url == f"ws://127.0.0.1:{live.port}"
        client = FoxgloveClient(live.url)
        pub = SetpointPublisher(cfg.robot.name, cfg.zenoh.listen)
        try:
            assert pub.wait_for_subscriber(WAIT_S), "publisher never matched the loop's subscriber"
            client.subscribe(TOPIC_CYCLE, TOPIC_LOG, TOPIC_STATE)
            wait_subscribed(live, TOPIC_CYCLE, TOPIC_LOG, TOPIC_STATE)
            # a refused setpoint (K not symmetric): an event while the loop runs. 500 cycles and
            # until its verdict (Zenoh delivers it when this machine lets it; WAIT_S bounds that)
            bound = time.monotonic() + WAIT_S
            service.run(None, hook=lambda loop: (loop.cycles >= 500 and loop.setpoints_rejected >= 1)
                        or time.monotonic() > bound, hook_every=1,
                        ready=lambda: pub.put({"K": [[400.0, 1.0], [0.0, 400.0]]}))
            assert service.loop.setpoints_rejected == 1, f"no verdict on the setpoint in {WAIT_S} s"
            got = _until_event(client, "input_counts")  # (the shut-down's last event)
        finally:
            pub.close()
            client.close()
        stats = live.stats()
    by_cycle = {r["cycle"]: r for r in iter_cycles(path)}
    cycles = [msg for topic, _, msg in got if topic == TOPIC_CYCLE]
    events = [msg for topic, _, msg in got if topic == TOPIC_LOG]
    states = [msg for topic, _, msg in got if topic == TOPIC_STATE]
    assert cycles and states and events, (len(cycles), len(states), len(events))
    cycle_schema = client.schema(TOPIC_CYCLE)
    for msg in cycles:
        jsonschema.validate(msg, cycle_schema)
        assert msg == json.loads(json.dumps(by_cycle[msg["cycle"]])), msg["cycle"]  # (tuples as lists)
    numbers = [msg["cycle"] for msg in cycles]
    assert numbers == sorted(set(numbers))
    # every event the run recorded, in order, as the MCAP has it (the client subscribed first)
    assert events == [m for _, m in iter_messages(path, TOPIC_LOG)]
    assert any("symmetric" in e["message"] for e in events), events
    for msg in states:
        jsonschema.validate(msg, STATE_SCHEMA)
        assert msg["robot"] == cfg.robot.name
    assert stats["bad_records"] == stats["offer_errors"] == stats["thread_errors"] == 0, stats
    assert stats["cycles_offered"] == stats["cycles_sent"] + stats["cycles_dropped"], stats


def test_with_the_live_view_off_no_server_is_made(embedded_cfg, tmp_path):
    assert embedded_cfg.live.foxglove == ""
    with Service(embedded_cfg, None) as service:
        assert service.live is None and type(service.loop.live) is NullLive
        assert service.loop.operator.live is service.loop.live
        service.run(0.05)


def test_the_service_refuses_a_bad_address_with_the_configs_words(embedded_cfg):
    from hil.errors import ConfigError

    cfg = dataclasses.replace(embedded_cfg, live=dataclasses.replace(embedded_cfg.live, foxglove="10.0.0.1:8765"))
    with pytest.raises(ConfigError, match=r"\[live\] foxglove = '10.0.0.1:8765': host 10.0.0.1 is not a loopback"):
        Service(cfg, None)


def test_the_null_live_view_is_never_due_and_takes_everything_silently():
    import time

    null = NullLive()
    for t in (0, time.monotonic_ns(), (1 << 63) - 1, -1):
        assert null.cycle_due(t) is False and null.offer_cycle(b"", t) is False
        assert null.offer_state(lambda: {"never": "built"}, t) is False
    assert null.event({"t_ns": 0}) is None
