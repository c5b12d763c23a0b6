"""Property-based fuzzing of every external input (issue 23): whatever arrives, the answer is a
clear refusal (the input's own error class, a reason that says what was wrong) or a defined
reaction, never another exception.

Bounded here (HIL_FUZZ_EXAMPLES examples a property, 40 by default: well under a minute for the
file); ``make fuzz`` runs the same properties with many more.
"""
import json
import math
import os
import random

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from drivers.cycle_frames import CycleCodec
from drivers.protocol import Protocol
from hil.commands import COMMANDS, parse_command
from hil.config import embedded_default, embedded_default_text, parse_config
from hil.errors import CommandError, ConfigError, HilError
from hil.payload import JSON_DEPTH_MAX, json_depth
from hil.zenoh_io import ZenohLink

EXAMPLES = int(os.environ.get("HIL_FUZZ_EXAMPLES", "40"))
# The suite's bounded run draws the same examples every time (derandomize): a failure there is
# the code's, reproducible, never the luck of the draw; make fuzz draws new ones each run.
FUZZ = settings(max_examples=EXAMPLES, deadline=None, derandomize=EXAMPLES <= 100,
                suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large,
                                       HealthCheck.function_scoped_fixture])
CFG = embedded_default()
SERVER = ZenohLink(CFG, 2)
REASON_MAX = 700  # a reason quotes a bounded part of what was sent (hil.payload.ERROR_TEXT_MAX)

numbers = st.one_of(st.floats(allow_nan=True, allow_infinity=True), st.integers(min_value=-(10 ** 400), max_value=10 ** 400),
                    st.sampled_from([0, -0.0, 1e308, -1e308, 5e-324, 2 ** 63, -(2 ** 64)]))
scalars = st.one_of(st.none(), st.booleans(), numbers, st.text(max_size=50))
json_values = st.recursive(scalars, lambda inner: st.one_of(st.lists(inner, max_size=6),
                                                            st.dictionaries(st.text(max_size=8), inner, max_size=6)),
                           max_leaves=40)
KEYS = ["x0", "v0", "K", "B", "M", "wrench", "posture", "posture_stiffness", "posture_damping", "law"]
setpoint_like = st.dictionaries(st.sampled_from(KEYS + ["cmd", "", "x0 "]), json_values, max_size=5)


def _dumps(value) -> bytes:
    try:
        return json.dumps(value).encode()
    except ValueError:  # an integer of more than 4300 digits: as text by hand
        return repr(value).encode()


def _nested(depth: int, opener: str) -> bytes:
    if opener == "[":
        return b'{"x0":' + b"[" * depth + b"0" + b"]" * depth + b"}"
    return b'{"x0":' + b'{"a":' * depth + b"0" + b"}" * depth + b"}"


payloads = st.one_of(
    st.binary(max_size=300),
    st.builds(_dumps, setpoint_like),
    st.builds(_dumps, json_values),
    st.builds(_nested, st.integers(1, 3000), st.sampled_from(["[", "{"])),
    st.builds(lambda n, c: b'{"x0": "' + c.encode() * n + b'"}', st.integers(0, 70_000), st.sampled_from(["a", "\\", '"', "["])),
    st.builds(lambda n: b'{"K": 1' + b"0" * n + b"}", st.integers(0, 6000)),
    st.builds(lambda s, i, b: s[:i] + bytes([b]) + s[i + 1:], st.builds(_dumps, setpoint_like), st.integers(0, 200), st.integers(0, 255)),
    st.sampled_from([b'{"x0": [NaN, 0]}', b'{"x0": [Infinity, 0]}', b'{"K": -Infinity}', b'{"x0": [1e400, 0]}',
                     b"\xef\xbb\xbf{}", b'{"x0": [0.5, 0.35]}', b'{"x0": [0.5, 0.35], "x0": "dup"}', b"\x00" * 8]),
)


@FUZZ
@given(payloads)
def test_a_setpoint_payload_is_accepted_or_refused_with_a_reason(raw):
    m = SERVER.verdict("fuzz", raw)
    if m.request is None:
        assert isinstance(m.error, str) and 0 < len(m.error) <= REASON_MAX, m.error
    else:
        assert m.error is None and isinstance(m.msg, dict)
        for a in (m.request.x0, m.request.K, m.request.B):
            assert a is None or all(math.isfinite(v) for v in a.ravel().tolist())
    json.dumps({"setpoint": m.msg, "raw": m.raw[:100]})  # what the operator records is JSON


@FUZZ
@given(st.one_of(payloads, st.builds(lambda sp: _dumps({"cmd": "setpoint", "setpoint": sp}), setpoint_like),
                 st.builds(lambda c, v: _dumps({"cmd": c, "x": v}), st.sampled_from(list(COMMANDS)), json_values),
                 st.builds(lambda c: _dumps({"cmd": c}), json_values)))
def test_a_command_payload_parses_or_is_refused_with_a_reason(raw):
    try:
        cmd = parse_command(raw, CFG.zenoh.max_payload_bytes)
    except CommandError as exc:
        assert 0 < len(str(exc)) <= REASON_MAX
        return
    assert cmd.name in COMMANDS
    if cmd.name == "setpoint":  # then validated as a streamed one
        m = SERVER.verdict_of("cmd", cmd.args["setpoint"])
        assert (m.request is None) == (m.error is not None)


@FUZZ
@given(st.binary(max_size=2000))
def test_json_depth_bounds_the_parsers_recursion(raw):
    """The depth hil.payload measures is never below what a parser would recurse."""
    try:
        value = json.loads(raw)
    except (ValueError, RecursionError):
        return

    def depth(v):
        stack, deepest = [(v, 1 if isinstance(v, (list, dict)) else 0)], 0
        while stack:
            x, d = stack.pop()
            deepest = max(deepest, d)
            children = x.values() if isinstance(x, dict) else x if isinstance(x, list) else ()
            stack.extend((c, d + 1) for c in children if isinstance(c, (list, dict)))
        return deepest

    assert json_depth(raw) >= depth(value)
    assert JSON_DEPTH_MAX >= 3  # a matrix gain needs 3


# --- CAN frames into the reply collector -----------------------------------------------------
PROTOCOL = Protocol(CFG.robot.n_joints)
KNOWN_IDS = sorted(m.frame_id for m in PROTOCOL.db.messages)
frame = st.tuples(st.one_of(st.sampled_from(KNOWN_IDS), st.integers(0, 0x7FF), st.integers(0, 0x1FFFFFFF)),
                  st.binary(max_size=64))


@FUZZ
@given(st.lists(st.lists(frame, max_size=12), min_size=1, max_size=6), st.booleans())
def test_any_can_frames_in_any_order_are_applied_or_rejected_never_raise(cycles, fd):
    codec = CycleCodec(PROTOCOL, fd=fd)
    col = codec.collector()
    for frames in cycles:
        col.start_cycle(random.randrange(256))
        for fid, data in frames:
            col.feed(fid, data)
        r = col.finish()
        assert len(r.q) == PROTOCOL.n_joints and r.rejected >= 0 and r.missing >= 0


# --- config TOML -------------------------------------------------------------------------------
BASE_TOML = embedded_default_text()
toml_text = st.one_of(
    st.text(max_size=400),
    st.builds(lambda i, s: BASE_TOML[:i] + s + BASE_TOML[i:], st.integers(0, len(BASE_TOML)), st.text(max_size=40)),
    st.builds(lambda i, n: BASE_TOML[:i] + BASE_TOML[i + n:], st.integers(0, len(BASE_TOML)), st.integers(1, 80)),
    st.builds(lambda k, v: BASE_TOML.replace(k, f"{k.split('=')[0]}= {v}", 1),
              st.sampled_from([line.split("#")[0].strip() for line in BASE_TOML.splitlines() if "=" in line.split("#")[0]]),
              st.sampled_from(["nan", "inf", "-inf", "1e309", "-1", "0", "true", '"x"', "[]", "[1, [2]]", "{a = 1}",
                               "99999999999999999999", "1979-05-27", '"' + "a" * 3000 + '"'])),
)


@FUZZ
@given(toml_text)
def test_a_config_text_loads_or_is_refused_with_a_config_error(text):
    try:
        parse_config(text, "fuzz.toml")
    except ConfigError as exc:
        assert str(exc)


# --- MCAP files into hil logs info / recover / replay / identify -------------------------------
@pytest.fixture(scope="module")
def recorded(tmp_path_factory):
    """A real run's log (0.3 s of the embedded sim, with a setpoint and a refused one)."""
    import dataclasses

    from hil.service import Service
    from hil.zenoh_io import free_tcp_port

    port = free_tcp_port()
    cfg = dataclasses.replace(CFG, zenoh=dataclasses.replace(CFG.zenoh, listen=(f"tcp/127.0.0.1:{port}",)),
                              bus=dataclasses.replace(CFG.bus, channel=f"fuzz-{port}"),
                              loop=dataclasses.replace(CFG.loop, cpu_affinity="off"))
    path = tmp_path_factory.mktemp("fuzzlog") / "run.mcap"
    service = Service(cfg, path)
    try:
        service.loop.startup()
        for raw in (b'{"x0": [0.5, 0.35]}', b'{"K": -1}'):
            service.loop.operator._take_setpoint(service.zenoh.verdict("fuzz", raw))
        service.loop.run(0.3)
        service.loop.shutdown()
    finally:
        service.close()
    return path.read_bytes()


def _mutate(data: bytes, how: str, a: int, b: int) -> bytes:
    n = len(data)
    if how == "truncate":
        return data[:a % (n + 1)]
    if how == "flip":
        i = a % n
        return data[:i] + bytes([data[i] ^ (1 << (b % 8))]) + data[i + 1:]
    if how == "smash":
        i = a % n
        return data[:i] + random.Random(b).randbytes(64) + data[i + 64:]
    if how == "random":
        return random.Random(a).randbytes(b % 4096)
    return data[:a % (n + 1)] + data  # "splice": a truncated copy in front of the whole


@FUZZ
@given(st.sampled_from(["truncate", "flip", "smash", "random", "splice"]), st.integers(0, 2 ** 31), st.integers(0, 2 ** 31))
def test_a_damaged_log_gives_results_or_a_log_error_in_every_reader(recorded, tmp_path, how, a, b):
    from hil.replay import verify
    from logs.identify import identify
    from logs.info import info
    from logs.recover import recover

    path = tmp_path / f"{how}-{a}-{b}.mcap"
    path.write_bytes(_mutate(recorded, how, a, b))
    for name, run in (("info", lambda: info(path)), ("verify", lambda: verify(path)),
                      ("identify", lambda: identify(path)),
                      ("recover", lambda: recover(path, tmp_path / f"rec-{how}-{a}-{b}.mcap", overwrite=True))):
        try:
            run()
        except HilError as exc:
            assert str(exc), name


def test_a_huge_record_length_is_not_read_into_memory(tmp_path):
    """A record length damaged to 2^31 - 1 makes the mcap library ask the reader's stream for
    that many bytes: the stream hands over what the file has, without first making a buffer of
    that size (which was a MemoryError where memory was short, not a LogError)."""
    import tracemalloc

    from logs.reader import _Limited

    src = tmp_path / "f.bin"
    src.write_bytes(b"x" * 1000)
    with src.open("rb") as f:
        lim = _Limited(f, 1000)
        tracemalloc.start()
        data = lim.read((1 << 31) - 1)
        peak = tracemalloc.get_traced_memory()[1]
        tracemalloc.stop()
    assert data == b"x" * 1000 and peak < 1 << 20, peak
