"""`hil send` with bad endpoints or options: a clear error and exit 2, never a raw zenoh error."""
import subprocess
import sys

import pytest

from hil.client import HilClient, check_connect, zenoh_message
from hil.errors import HilError

HIL = [sys.executable, "-m", "hil.cli"]


def send(*args):
    return subprocess.run(HIL + ["send", *args], capture_output=True, text=True, timeout=240)


@pytest.mark.parametrize("endpoint, words", [
    ("udp/224.0.0.1:7447", "'udp/224.0.0.1:7447' is a multicast address"),
    ("tcp/[ff02::1]:7447", "is a multicast address"),
    ("foo", "must look like 'tcp/127.0.0.1:7447'"),
    ("tcp/127.0.0.1", "must look like 'tcp/127.0.0.1:7447'"),
    ("http/127.0.0.1:80", "must look like 'tcp/127.0.0.1:7447'"),
])
def test_bad_endpoints_are_refused_up_front(endpoint, words):
    p = send("cmd", "status", "--connect", endpoint, "--robot", "x")
    assert p.returncode == 2, p.stderr
    assert "Traceback" not in p.stderr and "ZError" not in p.stderr, p.stderr
    assert f"--connect: endpoint {endpoint!r}" in p.stderr and words in p.stderr, p.stderr


def test_good_endpoints_pass_the_check():
    for e in ("tcp/127.0.0.1:7447", "tcp/localhost:7447", "tcp/[::1]:7447", "udp/127.0.0.1:7447"):
        assert check_connect(e) == e


def test_bad_robot_name_and_timeout_are_refused():
    with pytest.raises(HilError, match="--robot 'a/b': use letters, digits"):
        HilClient("a/b", ("tcp/127.0.0.1:7447",))
    p = send("cmd", "status", "--connect", "tcp/127.0.0.1:7447", "--robot", "x", "--timeout", "-1")
    assert p.returncode == 2 and "--timeout" in p.stderr and "(0, 3600]" in p.stderr, p.stderr


def test_zenoh_error_text_loses_its_rust_location():
    err = RuntimeError("Forbidden multicast endpoint in connect list! at /root/.cargo/git/x/orchestrator.rs:891.")
    assert zenoh_message(err) == "Forbidden multicast endpoint in connect list!"


def _actions(parser, path=()):
    """(command path, action) for every option of ``parser`` and of its sub-commands."""
    import argparse

    for action in parser._actions:
        if isinstance(action, argparse._SubParsersAction):
            for name, sub in action.choices.items():
                yield from _actions(sub, path + (name,))
        elif action.dest != "help":
            yield path, action


def test_every_option_of_these_commands_has_help():
    from hil.cli import build_parser

    mine = {("demo",), ("send", "setpoint"), ("send", "cmd"), ("replay",), ("identify",),
            ("logs", "info"), ("logs", "recover"), ("analyze", "mobility"), ("analyze", "stiffness")}
    seen = set()
    for path, action in _actions(build_parser()):
        if path in mine:
            seen.add(path)
            assert action.help, (path, action.dest)
    assert seen == mine
    demo = {a.dest: a for path, a in _actions(build_parser()) if path == ("demo",)}
    assert list(demo["scenario"].choices) == ["wall", "perturbation"]
    assert list(demo["law"].choices) == ["stiffness", "inertia"]
