"""The vcan layer (DESIGN.md §7, layer 3): tests on a real SocketCAN ``vcan0``.

They run through ``tests/vcan/run.py`` (``make test-vcan``), which makes vcan0 on this host or
boots User-Mode Linux where the kernel has no CAN. So that a plain ``pytest`` (``make test``'s
first step, the unit and in-process layers) does not run them, they are deselected - and the
summary says so - unless the run asks for them: the runner sets ``HIL_VCAN_RUNNER``, or the
command line names ``-m`` with ``vcan`` in it or a path under ``tests/vcan``. A run that asks for
them on a machine without vcan0 fails every test at setup, with the way to run them: they never
skip.
"""
from __future__ import annotations

import os
from pathlib import Path

import pytest

from vcanlib import REPORT, VCAN, vcan0_problem

HERE = Path(__file__).resolve().parent


def _in_here(path: Path) -> bool:
    return path == HERE or HERE in path.parents


def _asked_for(config) -> bool:
    if os.environ.get("HIL_VCAN_RUNNER"):
        return True
    if "vcan" in (config.option.markexpr or ""):
        return True  # -m vcan runs them; -m "not vcan" is pytest's own deselection
    base = Path(config.invocation_params.dir)
    return any(_in_here((base / a.split("::")[0]).resolve()) for a in config.args)


def pytest_collection_modifyitems(config, items):
    unmarked = [i.nodeid for i in items if _in_here(Path(i.path)) and i.get_closest_marker("vcan") is None]
    if unmarked:
        raise pytest.UsageError(f"tests under tests/vcan must be marked pytest.mark.vcan: {unmarked}")
    if _asked_for(config):
        return
    vcan = [i for i in items if i.get_closest_marker("vcan") is not None]
    if vcan:
        items[:] = [i for i in items if i.get_closest_marker("vcan") is None]
        config.hook.pytest_deselected(items=vcan)
        config.stash[_DESELECTED] = len(vcan)
        if hasattr(config, "workeroutput"):  # a pytest-xdist worker: tests/conftest.py's controller says it
            config.workeroutput["vcan_deselected"] = len(vcan)


_DESELECTED = pytest.StashKey[int]()


def pytest_terminal_summary(terminalreporter, exitstatus, config):
    if REPORT:
        # Reported, never asserted (DESIGN.md section 7): timing on vcan is hil bench's; the CPU
        # share the loop tests left idle is the figure docs/testing.md quotes for the layer's rate.
        terminalreporter.write_sep("-", "vcan: figures (reported, not asserted)")
        for test, line in REPORT:
            terminalreporter.write_line(f"{test}: {line}")
    n = config.stash.get(_DESELECTED, 0)
    if n:
        terminalreporter.write_line(
            f"vcan: {n} tests on a real SocketCAN vcan0 were deselected here; they run through "
            "tests/vcan/run.py (`make test` runs it next; alone: `make test-vcan`), in User-Mode Linux "
            "where this kernel has no CAN")


@pytest.fixture(scope="session", autouse=True)
def vcan0():
    """Fail (never skip) every test here when vcan0 is not usable."""
    problem = vcan0_problem()
    if problem is not None:
        pytest.fail(f"{problem}. These tests need a real SocketCAN {VCAN}: run them with "
                    "`make test-vcan` or `tests/vcan/run.sh`, which creates vcan0 on this host or "
                    "boots User-Mode Linux with it where the kernel has no CAN.", pytrace=False)
    return VCAN
