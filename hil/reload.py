"""A reloaded config applied to a running loop: its [controller], [limits] and [safety] (the
sections that may change live, hil.config.LIVE_SECTIONS) from the next cycle on, recorded with
that cycle so that replay applies it there too. One owner of a live reload: the daemon's SIGHUP
(hil.daemon.reload_config) and the tests call it through :meth:`hil.loop.ControlLoop.apply_live_config`.
"""
from __future__ import annotations

import dataclasses
import time

import numpy as np

from hil.config import LIVE_SECTIONS, SECTIONS, Config
from hil.controller import check_config_gains, gain_check
from hil.errors import ConfigError


def apply_live_config(loop, new: Config) -> Config:
    """Take a reloaded config's [controller], [limits] and [safety] from the next cycle on,
    recorded with that cycle (/hil/config, so replay applies it there too); returns the
    config now running. Anything else that differs cannot change live: ConfigError naming
    each such key, and the running config stays. Call it between cycles (a run's hook)."""
    old = loop.cfg
    fixed = [f"[{name}] {key}" for name in SECTIONS if name not in LIVE_SECTIONS
             for key, value in dataclasses.asdict(getattr(new, name)).items()
             if value != dataclasses.asdict(getattr(old, name))[key]]
    if fixed:
        raise ConfigError(f"{', '.join(fixed)} cannot change while running (only "
                          f"{', '.join(f'[{s}]' for s in LIVE_SECTIONS)} can); restart to change "
                          f"{'it' if len(fixed) == 1 else 'them'}")
    cfg = dataclasses.replace(old, controller=new.controller, limits=new.limits, safety=new.safety,
                              source=new.source)
    check = gain_check(cfg, loop.model)  # (the new gain margin; the same arm and rate)
    check_config_gains(cfg, check)
    if loop.smoother is not None:  # the running posture gains against the new margin
        why = loop.smoother.posture_error(check=check, what="reload refused:")
        if why:
            raise ConfigError(why)
    loop.controller.apply_live_config(cfg)
    loop.gain_check = check
    if loop.smoother is not None:
        loop.smoother.gain_check = check
    loop.operator.cfg = cfg
    loop.operator.io.apply_config(cfg)  # setpoints are validated against the new limits
    if loop.smoother is not None:  # (made at start-up, from loop.cfg)
        # The gains and the law the reloaded file changes, toward which the smoother ramps as
        # for a setpoint; what it leaves as it was stays as the operator's setpoints made it.
        was, now = old.controller, cfg.controller
        loop.smoother.cfg = now
        t = loop.smoother.target
        changed = {name: np.array(getattr(now, key), dtype=float)
                   for name, key in (("K", "stiffness_n_m"), ("B", "damping_n_s_m"), ("M", "inertia_kg"))
                   if getattr(now, key) != getattr(was, key)}
        if changed:
            loop.smoother.target = t._replace(**changed)
        if now.law != was.law:
            loop.smoother.law = now.law
    loop.operator._stale_cycles = int(cfg.controller.setpoint_timeout_s * cfg.loop.rate_hz)
    loop.stats.max_gap_ns = int(round(cfg.safety.max_cycle_gap_ms * 1e6))
    loop.cfg = cfg
    if loop.recorder is not None:
        loop.recorder.config(time.time_ns(), cfg.as_record(from_cycle=loop.cycles))
    return cfg
