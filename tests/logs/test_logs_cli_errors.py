"""Bad input to the log commands: a clear message naming the file and what was expected, exit 2."""
import argparse
import subprocess
import sys

import pytest
from mcap.writer import Writer

from hil.cli.logs import register
from logs.synthetic import SyntheticSpec, write_synthetic

LOGS = [sys.executable, "-m", "hil.cli.logs"]


@pytest.fixture(scope="module")
def files(tmp_path_factory):
    d = tmp_path_factory.mktemp("bad")
    (d / "notes.mcap").write_text("not a log\n")
    with open(d / "other.mcap", "wb") as f:  # a valid MCAP, but not a hil run
        w = Writer(f)
        w.start()
        sid = w.register_schema("x", "jsonschema", b"{}")
        ch = w.register_channel("/camera/info", "json", sid)
        w.add_message(ch, 1, b"{}", 1)
        w.finish()
    write_synthetic(d / "good.mcap", SyntheticSpec(duration_s=0.2, pulses=()))
    return d


def run(*args):
    return subprocess.run(LOGS + [str(a) for a in args], capture_output=True, text=True, timeout=240)


def argv(cmd, path, out):
    return {"info": ["logs", "info", path], "verify": ["replay", path, "--verify"],
            "csv": ["replay", path, "--csv", out / "o.csv"], "identify": ["identify", path],
            "recover": ["logs", "recover", path, "-o", out / "o.mcap"]}[cmd]


@pytest.mark.parametrize("cmd", ["info", "verify", "csv", "identify", "recover"])
def test_missing_file(cmd, files, tmp_path):
    p = run(*argv(cmd, files / "nope.mcap", tmp_path))
    assert p.returncode == 2, p.stderr
    assert f"{files / 'nope.mcap'}: no such file" in p.stderr


@pytest.mark.parametrize("cmd", ["info", "verify", "csv", "identify", "recover"])
def test_not_an_mcap_file(cmd, files, tmp_path):
    p = run(*argv(cmd, files / "notes.mcap", tmp_path))
    assert p.returncode == 2, p.stderr
    assert f"{files / 'notes.mcap'}: not an MCAP file (expected the MCAP magic bytes" in p.stderr


@pytest.mark.parametrize("cmd", ["info", "verify", "csv", "identify", "recover"])
def test_mcap_without_a_cycle_channel(cmd, files, tmp_path):
    p = run(*argv(cmd, files / "other.mcap", tmp_path))
    assert p.returncode == 2, p.stderr
    assert f"{files / 'other.mcap'}: no /hil/cycle channel (expected a run log written by hil; " \
           "channels found: /camera/info)" in p.stderr
    assert not (tmp_path / "o.mcap").exists() and not (tmp_path / "o.mcap.part").exists()


def test_replay_needs_a_mode_and_to_zenoh_an_endpoint(files):
    p = run("replay", files / "good.mcap")
    assert p.returncode == 2 and "give at least one of --verify" in p.stderr
    p = run("replay", files / "good.mcap", "--to-zenoh")
    assert p.returncode == 2 and "--to-zenoh needs --connect" in p.stderr
    p = run("replay", files / "good.mcap", "--to-zenoh", "--connect", "127.0.0.1")
    assert p.returncode == 2 and "must look like 'tcp/127.0.0.1:7447'" in p.stderr
    p = run("replay", files / "good.mcap", "--to-can", "x", "--interface", "inproc", "--speed", "0")
    assert p.returncode == 2 and "--speed 0.0: must be a positive number" in p.stderr


def test_recover_refuses_to_overwrite_its_input(files):
    p = run("logs", "recover", files / "good.mcap", "-o", files / "good.mcap")
    assert p.returncode == 2 and "must not be the input" in p.stderr


def test_register_adds_the_commands_to_a_parser():
    p = argparse.ArgumentParser(prog="hil")
    register(p.add_subparsers(dest="command", required=True))
    args = p.parse_args(["logs", "info", "a.mcap", "--json"])
    assert args.func is not None and args.file == ["a.mcap"] and args.json
    args = p.parse_args(["replay", "a.mcap", "--to-can", "vcan0", "--interface", "virtual", "--speed", "2"])
    assert (args.to_can, args.interface, args.speed) == ("vcan0", "virtual", 2.0)
    args = p.parse_args(["identify", "a.mcap", "--force", "f_int"])
    assert args.force == "f_int"
    args = p.parse_args(["logs", "info", "/nonexistent.mcap"])
    assert args.func(args) == 2  # a LogError becomes exit 2, in-process too
