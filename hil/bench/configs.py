"""The configs the bench runs: the shipped embedded ones, edited for a free loopback port, a
private in-process channel and the rate and bus of a case."""
from __future__ import annotations

import re

from hil.bench.plan import MODELS
from hil.errors import HilError

_SOURCES = {"2-link": "embedded-sim.toml", "3-link": "planar3-embedded.toml", "7-DOF": "panda-embedded.toml"}


def replace_in_config(text: str, old: str, new: str) -> str:
    """``text`` with ``old`` replaced by ``new``; an error when a shipped config no longer has ``old``."""
    if old not in text:
        raise HilError(f"bench: the shipped config no longer contains {old!r}")
    return text.replace(old, new)


def model_config(model: str, rate_hz: float = 1000.0, fd: bool = False):
    """The shipped embedded config for ``model`` on a free loopback port and a private channel."""
    from importlib import resources

    from hil.config import parse_config
    from hil.zenoh_io import free_tcp_port

    if model not in _SOURCES:
        raise HilError(f"unknown model {model!r}; one of {', '.join(MODELS)}")
    name = _SOURCES[model]
    text = resources.files("hil").joinpath("configs", name).read_text()
    port = free_tcp_port()
    edits = [('listen = ["tcp/127.0.0.1:7447"]', f'listen = ["tcp/127.0.0.1:{port}"]'),
             ("rate_hz = 1000", f"rate_hz = {rate_hz:g}"), ("fd = false", f"fd = {str(fd).lower()}")]
    if rate_hz > 1000.0:  # the reply timeout must fit the period (in-process replies come within the cycle)
        edits.append(("reply_timeout_us = 500", f"reply_timeout_us = {0.5e6 / rate_hz:g}"))
    for old, new in edits:
        text = replace_in_config(text, old, new)
    text, n = re.subn(r'^channel = "[^"]*"', f'channel = "bench-{port}"', text, flags=re.MULTILINE)
    if n != 1:
        raise HilError(f"bench: hil/configs/{name} has {n} [bus] channel lines, expected 1")
    cfg = parse_config(text, f"hil/configs/{name} ({model}, {rate_hz:g} Hz{', CAN FD' if fd else ''}, bench)")
    if rate_hz < 1000.0:
        # The shipped gains are chosen for 1 kHz; slower, the loop renders less (docs/safety.md).
        # K T² and B T kept as they are at 1 kHz: the same closed loop per cycle, the same work.
        import dataclasses

        c, f = cfg.controller, rate_hz / 1000.0
        cfg = dataclasses.replace(cfg, controller=dataclasses.replace(
            c, stiffness_n_m=tuple(tuple(v * f * f for v in row) for row in c.stiffness_n_m),
            damping_n_s_m=tuple(tuple(v * f for v in row) for row in c.damping_n_s_m)))
    return cfg


def loop_cpu(cfg) -> int | None:
    """The CPU the loop will pin itself to (call with this thread's affinity unrestricted)."""
    from hil import rt

    a = cfg.loop.cpu_affinity
    if a == "off":
        return None
    return rt.loop_cpu(None) if a == "auto" else int(a)
