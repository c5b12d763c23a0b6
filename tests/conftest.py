import dataclasses

import pytest

from hil.config import embedded_default
from hil.zenoh_io import free_tcp_port


@pytest.fixture
def embedded_cfg():
    """The embedded default on a free loopback port and a private in-process channel."""
    base = embedded_default()
    port = free_tcp_port()
    return dataclasses.replace(
        base,
        zenoh=dataclasses.replace(base.zenoh, listen=(f"tcp/127.0.0.1:{port}",), connect=()),
        bus=dataclasses.replace(base.bus, channel=f"test-{port}"),
        loop=dataclasses.replace(base.loop, cpu_affinity="off"),
    )
