import dataclasses
import time

import pytest

from hil.config import embedded_default
from hil.zenoh_io import free_tcp_port


def _embedded_cfg():
    """The embedded default on a free loopback port and a private in-process channel."""
    base = embedded_default()
    port = free_tcp_port()
    return dataclasses.replace(
        base,
        zenoh=dataclasses.replace(base.zenoh, listen=(f"tcp/127.0.0.1:{port}",), connect=()),
        bus=dataclasses.replace(base.bus, channel=f"test-{port}"),
        loop=dataclasses.replace(base.loop, cpu_affinity="off"),
    )


# The longest a test waits for something the machine must do (a thread, a process, the network):
# it bounds a failure only, never a pass criterion (a loaded machine is slow, not wrong).
WAIT_S = 60.0


def steady(cfg):
    """``cfg`` with the longest allowed [safety] max_cycle_gap_ms: the embedded target is
    lockstep (its physics never sees a wall-clock gap) and a loaded machine stalls the loop for
    tens of ms now and then, so schedule_slip is not what a test of the loop's behaviour is about
    (tests/hil/test_hostile_input.py and tests/hil/test_daemon.py test it, with their own limits)."""
    return dataclasses.replace(cfg, safety=dataclasses.replace(cfg.safety, max_cycle_gap_ms=10_000.0))


def run_cycles(loop, cycles: int, until=None, hook=None, bound_s: float = WAIT_S):
    """``loop.run`` for ``cycles`` more cycles, counted, not timed (with the lockstep embedded target
    they are the same cycles on a loaded machine), and on until ``until(loop)`` holds (something
    another thread or process does: a reply, a message); ``hook(loop)`` after every cycle. Fails,
    saying what it waited for, if that takes longer than ``bound_s`` of the wall clock."""
    t_bound = time.monotonic() + bound_s
    end = loop.cycles + cycles
    late = []

    def every(lp):
        if hook is not None:
            hook(lp)
        if lp.cycles >= end and (until is None or until(lp)):
            return True
        if time.monotonic() > t_bound:
            late.append(lp.cycles)
            return True
        return False

    summary = loop.run(None, hook=every, hook_every=1)
    assert not late, (f"after {late[0]} cycles and {bound_s} s the loop had not run {cycles} cycles"
                      + ("" if until is None else f" with {getattr(until, '__doc__', None) or until} done"))
    return summary


@pytest.fixture
def embedded_cfg():
    """The embedded default on a free loopback port and a private in-process channel."""
    return _embedded_cfg()


@pytest.fixture(scope="module")
def module_embedded_cfg():
    """``embedded_cfg`` for a module-scoped fixture: one run that several tests read."""
    return _embedded_cfg()


# Under pytest-xdist the controller collects nothing and never loads tests/vcan/conftest.py: its
# workers deselect the vcan tests there and hand the count over (workeroutput), and the
# controller's summary says it as a one-process run does.
_VCAN_DESELECTED = pytest.StashKey[int]()


@pytest.hookimpl(optionalhook=True)
def pytest_testnodedown(node, error):
    n = getattr(node, "workeroutput", {}).get("vcan_deselected", 0)  # (every worker collects them all)
    node.config.stash[_VCAN_DESELECTED] = max(n, node.config.stash.get(_VCAN_DESELECTED, 0))


def pytest_terminal_summary(terminalreporter, exitstatus, config):
    n = config.stash.get(_VCAN_DESELECTED, 0)
    if n:
        terminalreporter.write_line(
            f"vcan: {n} tests on a real SocketCAN vcan0 were deselected here; they run through "
            "tests/vcan/run.py (`make test` runs it next; alone: `make test-vcan`), in User-Mode Linux "
            "where this kernel has no CAN")
