"""/hil/log records: ``name`` is the component that produced the event (foxglove.Log's meaning),
the message starts with the event's kind, ``"<kind>: <text>"``, and ``event_kind`` reads it back,
from new files and from files recorded when the kind was the name (review fix)."""
import json

import pytest

from hil.config import embedded_default
from hil.operator import EventKind, Level, NullOperatorIO, Operator
from hil.safety import FAULT_NAMES
from logs.info import info
from logs.reader import iter_messages
from logs.recorder import Recorder
from logs.schema import EVENT_BAD_RECORD, EVENT_RECORDS_DROPPED, LATCHING, TOPIC_LOG, event_kind, log_message
from logs.synthetic import SyntheticSpec, run_meta, synthetic_cycles


def test_the_message_starts_with_the_kind_once():
    assert log_message("stale_state", "no valid joint state for 5 cycles") == \
        "stale_state: no valid joint state for 5 cycles"
    assert log_message("reset_fault", "reset_fault: cleared stale_state") == "reset_fault: cleared stale_state"
    assert log_message("reload", "reload refused, old config stays") == "reload: reload refused, old config stays"


@pytest.mark.parametrize("kind", ["", "Stale", "stale state", "stale:", "1st", None, 3])
def test_a_kind_that_is_not_a_word_is_refused(kind):
    with pytest.raises(ValueError, match="lower-case letters, digits and '_'"):
        log_message(kind, "text")


def test_event_kind_reads_new_records_old_records_and_foreign_ones():
    assert event_kind({"name": "hil.safety", "message": "stale_ft: no F/T sample; stop category 2"}) == "stale_ft"
    assert event_kind({"name": "logs.writer", "message": log_message(EVENT_BAD_RECORD, "x")}) == EVENT_BAD_RECORD
    # Recorded before: the kind was the name (no dot), the writer's records named recorder / writer.
    assert event_kind({"name": "setpoint_stale", "message": "no setpoint for 0.2 s: holding"}) == "setpoint_stale"
    assert event_kind({"name": "recorder", "message": "recorder dropped 3 record(s)"}) == EVENT_RECORDS_DROPPED
    assert event_kind({"name": "writer", "message": "malformed hand-off record"}) == EVENT_BAD_RECORD
    # Another producer's record, with a free message: no kind rather than a guess.
    assert event_kind({"name": "/other_node", "message": "Hello: world"}) is None
    assert event_kind({"name": "other.node", "message": "a free text"}) is None
    assert event_kind({"name": "hil.loop", "message": ""}) is None
    assert event_kind({}) is None


class _Recorder:
    def __init__(self):
        self.events = []

    def event(self, t_ns, level, name, message):
        self.events.append((level, name, message))


class _Publisher(NullOperatorIO):
    def __init__(self):
        self.published = []

    def publish_event(self, ev):
        self.published.append(ev)


class _Loop:  # the loop as the operator sees it (LoopCounters): only its cycle counter is read here
    cycles = 7


def test_an_event_names_its_component_and_carries_its_kind():
    op = Operator(embedded_default(), _Publisher(), None, _Recorder(), lambda _cmd: None, _Loop(), 2)
    op.event(Level.ERROR, EventKind.STALE_STATE, "no valid joint state for 5 cycles; stop category 1", "hil.safety")
    op.event(Level.WARNING, EventKind.SETPOINT_REFUSED, "K must be symmetric", "hil.operator")
    op.event(Level.INFO, EventKind.ENABLE, "drives enabled", "hil.operator")
    op.event(Level.WARNING, "overrun_burst", "10 overruns in a row", "hil.loop")  # (a kind not of this module)
    assert op.recorder.events == [
        (4, "hil.safety", "stale_state: no valid joint state for 5 cycles; stop category 1"),
        (3, "hil.operator", "setpoint_refused: K must be symmetric"),
        (2, "hil.operator", "enable: drives enabled"),
        (3, "hil.loop", "overrun_burst: 10 overruns in a row"),
    ]
    # Published (hil/<robot>/events) and kept: the same event, with its kind and cycle; its JSON
    # as the dict it was before Event (byte for byte: the IntEnum and StrEnum write their values).
    ev = op.io.published[1]
    assert ev == op.events[1]
    assert ev.to_json() == json.dumps({"t_ns": ev.t_ns, "level": 3, "name": "hil.operator", "kind": "setpoint_refused",
                                       "message": "setpoint_refused: K must be symmetric", "cycle": 7}).encode()
    assert json.dumps([Level.ERROR, EventKind.ENABLE]) == '[4, "enable"]'


def test_every_latched_fault_has_its_event_kind():
    assert [EventKind.of_fault(f) for f in LATCHING] == [FAULT_NAMES[f] for f in LATCHING]


def _run_with_events(path, events):
    spec = SyntheticSpec(duration_s=0.02, pulses=())
    rec = Recorder(path, run_meta(spec))
    try:
        for c in synthetic_cycles(spec):
            rec.cycle(c.header, c.values, c.frames)
        for t, level, name, message in events:
            rec.event(t, level, name, message)
    finally:
        rec.close()


def test_logs_info_finds_the_recorders_warnings_in_new_and_old_files(tmp_path):
    text = "recorder dropped 3 record(s) (3 in all): the writer fell behind"
    _run_with_events(tmp_path / "new.mcap", [(1, 3, "logs.recorder", log_message(EVENT_RECORDS_DROPPED, text)),
                                            (2, 4, "hil.safety", "stale_state: no valid joint state")])
    _run_with_events(tmp_path / "old.mcap", [(1, 3, "recorder", text), (2, 4, "stale_state", "no valid joint state")])
    assert info(tmp_path / "new.mcap")["recorder_warnings"] == [f"records_dropped: {text}"]
    assert info(tmp_path / "old.mcap")["recorder_warnings"] == [text]
    kinds = [event_kind(m) for _t, m in iter_messages(tmp_path / "old.mcap", TOPIC_LOG)]
    assert kinds == [EVENT_RECORDS_DROPPED, "stale_state"]


def test_the_writers_own_records_name_it_and_carry_a_kind(tmp_path):
    """A malformed hand-off record: logged by logs.writer as bad_record."""
    from logs.writer import McapSink, Policy

    path = tmp_path / "bad.mcap"
    sink = McapSink(path, Policy())
    sink.handle(1, json.dumps(run_meta(SyntheticSpec(duration_s=0.01, pulses=()))).encode())
    sink.handle(2, b"\x00" * 3)  # a cycle record too short for its header
    sink.finish()
    (rec,) = [m for _t, m in iter_messages(path, TOPIC_LOG)]
    assert rec["name"] == "logs.writer" and rec["level"] == 4 and event_kind(rec) == EVENT_BAD_RECORD
    assert rec["message"].startswith("bad_record: malformed hand-off record (kind 2)")
