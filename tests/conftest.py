import dataclasses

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
