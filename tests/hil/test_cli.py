"""The ``hil`` command line's own logic (hil/cli): one help table, only the invoked command's
module imported."""
from __future__ import annotations

import argparse
import subprocess
import sys

import pytest

from hil.cli import build_parser
from hil.cli.common import GROUPS, HELP

HEAVY = ("numpy", "pinocchio", "zenoh", "can", "mcap", "cantools")


def _subcommands(parser: argparse.ArgumentParser) -> dict[str, str]:
    action = next(a for a in parser._actions if isinstance(a, argparse._SubParsersAction))
    return {c.dest: c.help for c in action._choices_actions}


def test_help_lists_every_command_and_imports_nothing_heavy():
    probe = ("import sys\nfrom hil.cli import main\ntry:\n    main(['--help'])\nexcept SystemExit as e:\n"
             "    code = e.code\nprint(code, sorted(m for m in %r if m in sys.modules))" % (HEAVY,))
    r = subprocess.run([sys.executable, "-c", probe], capture_output=True, text=True, timeout=240)
    assert r.returncode == 0, r.stderr
    assert r.stdout.strip().splitlines()[-1] == "0 []", r.stdout
    for name in HELP:
        assert name in r.stdout


def test_each_commands_own_help_is_the_one_the_listing_shows():
    """The full parser (every module registered) gives each command the help of HELP, in the
    order of GROUPS: the listing of `hil --help` cannot drift from the commands."""
    full = _subcommands(build_parser())
    assert list(full) == [name for _module, _register, names in GROUPS for name in names]
    assert full == HELP


@pytest.mark.parametrize("argv, module", [(["logs", "info", "x.mcap"], "hil.cli.logs"),
                                          (["analyze", "bus-load", "--joints", "2"], "hil.cli.bus_load"),
                                          (["demo", "--help"], "hil.cli.service")])
def test_only_the_invoked_commands_module_is_imported(argv, module):
    probe = ("import sys\nfrom hil.cli.main import build_parser\nbuild_parser(%r)\n"
             "print(sorted(m for m in ('hil.cli.logs', 'hil.cli.service', 'hil.cli.analyze', 'hil.cli.bus_load', "
             "'sim_target.cli', 'hil.bench') if m in sys.modules))" % (argv,))
    r = subprocess.run([sys.executable, "-c", probe], capture_output=True, text=True, timeout=240)
    assert r.returncode == 0, r.stderr
    loaded = eval(r.stdout.strip().splitlines()[-1])  # noqa: S307 - our own probe's list
    assert module in loaded
    others = {"hil.cli.logs", "hil.cli.service", "hil.cli.analyze", "sim_target.cli", "hil.bench"} - {module}
    if module == "hil.cli.bus_load":
        others -= {"hil.cli.analyze"}  # analyze registers bus-load
    assert not others & set(loaded), loaded


def test_an_unknown_command_is_refused_naming_the_allowed_ones():
    r = subprocess.run([sys.executable, "-m", "hil.cli", "nope"], capture_output=True, text=True, timeout=240)
    assert r.returncode == 2
    assert "invalid choice: 'nope'" in r.stderr and "demo" in r.stderr and "analyze" in r.stderr
