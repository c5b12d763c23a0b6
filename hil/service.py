"""Assembling the running service from a config: bus, drives (or the embedded sim), Zenoh,
recorder, loop. ``hil demo`` and ``hil run`` both start here.
"""
from __future__ import annotations

import importlib.metadata
import json
import platform
import time
from pathlib import Path

import numpy as np

from drivers.bus import BusSpec, open_bus
from drivers.protocol import Protocol
from hil import __version__
from hil.config import Config
from hil.errors import HilError
from hil.controller import Controller, build_model
from hil.loop import ControlLoop
from hil.loop_stats import LoopSummary
from hil.link_process import LinkProcess
from logs.recorder import Recorder
from sim_target.plant import ForcePulse, WallSpec
from sim_target.target import SimSpec, SimTarget


def sim_spec(cfg: Config) -> SimSpec:
    s = cfg.sim
    pulses = tuple(ForcePulse(p[0], p[1], (p[2], p[3], p[4])) for p in s.pulses)
    return SimSpec(wall=WallSpec(s.wall_x_m, s.wall_stiffness_n_m, s.wall_damping_n_s_m),
                   substeps=s.substeps, watchdog_s=s.watchdog_ms / 1e3, fd=cfg.bus.fd,
                   pulses=pulses, payload_kg=s.payload_kg)


def check_bus_budget(cfg: Config) -> None:
    """Refuse a real bus above 70 % worst-case load (the in-process buses have no wire)."""
    if cfg.bus.interface == "socketcan":
        from drivers.bus_load import check_bus_load, load_for_config
        from drivers.drive_set import loads_for_joints

        if not cfg.joints:
            check_bus_load(load_for_config(cfg))
        for channel, load in loads_for_joints(cfg) if cfg.joints else ():
            try:
                check_bus_load(load)
            except HilError as exc:
                raise type(exc)(f"bus {channel}: {exc}") from None


def _version(distribution: str) -> str:
    """An installed distribution's version (modules like zenoh's do not all carry __version__)."""
    try:
        return importlib.metadata.version(distribution)
    except importlib.metadata.PackageNotFoundError:
        return "not installed"


def run_meta(cfg: Config, model) -> dict:
    import can
    import pinocchio
    return {
        "n_joints": model.nv,
        "task_dim": model.task_dim,
        "config": cfg.as_record(),  # the effective values (a replaced or reloaded config's own)
        "run": {
            "hil": __version__, "python": platform.python_version(), "numpy": np.__version__,
            "pinocchio": pinocchio.__version__, "python-can": can.__version__,
            "mcap": _version("mcap"), "zenoh": _version("eclipse-zenoh"),
            "host": platform.node(), "started_unix_ns": time.time_ns(),
        },
    }


class Service:
    """Everything one run needs, opened in order and closed in reverse. A context manager:
    ``with Service(cfg, path) as service: summary = service.run(...)`` closes it (the recorder
    finished, Zenoh and the buses closed) however the block ends; :meth:`run` shuts the drives
    down (torque off, disabled) however the loop ends."""

    def __init__(self, cfg: Config, mcap_path: Path | None):
        self.cfg = cfg
        self.model = build_model(cfg)
        self.protocol = Protocol(cfg.robot.n_joints)
        self.controller = Controller(cfg, self.model)
        self._closers: list = []
        self.recorder = None
        self.live = None  # the live view's hil.live.LiveProcess, with [live] foxglove set
        self.mcap_path = mcap_path
        self.writer_counts: dict | None = None
        try:
            check_bus_budget(cfg)
            if cfg.joints:
                self._open_drive_lanes(cfg)
            else:
                spec = BusSpec(cfg.bus.interface, cfg.bus.channel, cfg.bus.fd, cfg.bus.bitrate)
                self.bus = open_bus(spec)
                self._closers.append(self.bus.shutdown)
                embedded = None
                if cfg.sim.embedded:
                    target_bus = open_bus(spec)
                    self._closers.append(target_bus.shutdown)
                    target = SimTarget(build_model(cfg), self.protocol, 1.0 / cfg.loop.rate_hz,
                                       cfg.robot.q_init_rad, sim_spec(cfg))
                    embedded = (target, target_bus)
                self.embedded = embedded
            if mcap_path is not None:
                meta = run_meta(cfg, self.model)
                if cfg.joints:
                    meta["buses"] = list(self.channels)
                self.recorder = Recorder(mcap_path, meta)
            # Zenoh in a process of its own (hil.link_process: the loop never waits on it)
            self.zenoh = LinkProcess(cfg, self.model.task_dim)
            self.zenoh.open()
            self._closers.append(self.zenoh.close)
            if cfg.joints:
                from hil.drive_loop import DriveLoop

                self.loop = DriveLoop(cfg, self.controller, self.lanes, self.buses, self.recorder, self.zenoh,
                                      self.embedded, self.ft)
            else:
                self.loop = ControlLoop(cfg, self.controller, self.protocol, self.bus, self.recorder,
                                        self.zenoh, self.embedded)
            # The live view, when asked for: given to the loop before its prepare() (the real-time
            # settings then move its process off the loop's CPU); closed after the loop.
            if cfg.live.foxglove:
                from hil.live import LiveProcess

                lc = cfg.live
                self.live = LiveProcess(lc.foxglove, self.loop.layout, cycle_rate_hz=lc.cycle_rate_hz,
                                       state_rate_hz=lc.state_rate_hz, events_max=lc.events_max,
                                       allow_remote=lc.allow_remote, name=f"hil {cfg.robot.name}")
                self._closers.append(self.live.close)
                self.loop.live = self.live
        except BaseException:
            self.close()
            raise

    def _open_drive_lanes(self, cfg: Config) -> None:
        """An arm on [[joint]] drives: a protocol lane per bus and protocol, a bus per channel
        (and, embedded, the device twins on each channel's far end)."""
        from drivers.drive_set import channels_of, ft_lane_for, lanes_for

        self.lanes = lanes_for(cfg.joints)
        self.ft = ft_lane_for(cfg.ft, cfg.robot.gravity_m_s2, self.lanes)
        self.channels = channels_of(self.lanes, self.ft)
        self.buses = []
        for channel in self.channels:
            ids = frozenset().union(*(lane.protocol.rx_ids() for lane in self.lanes if lane.channel == channel))
            if self.ft is not None and self.ft.channel == channel:
                ids = ids | self.ft.device.rx_ids()
            # (kernel filters on a real bus, which may carry other traffic; in-process, every frame
            # is looked at: one of an ID no lane reads is counted as foreign)
            keep = tuple(sorted(ids)) if cfg.bus.interface == "socketcan" else ()
            bus = open_bus(BusSpec(cfg.bus.interface, channel, cfg.bus.fd, cfg.bus.bitrate, receive_ids=keep))
            self._closers.append(bus.shutdown)
            self.buses.append(bus)
        self.bus = self.buses[0]
        self.embedded = None
        if cfg.sim.embedded:
            from sim_target.drive_twins import DriveTwins

            far = {}
            for channel in self.channels:
                far[channel] = open_bus(BusSpec(cfg.bus.interface, channel, cfg.bus.fd, cfg.bus.bitrate))
                self._closers.append(far[channel].shutdown)
            self.embedded = DriveTwins(build_model(cfg), cfg.joints, cfg.robot.q_init_rad, sim_spec(cfg),
                                       1.0 / cfg.loop.rate_hz, far, cfg.limits.torque_nm, ft=cfg.ft,
                                       gravity=cfg.robot.gravity_m_s2)

    def __enter__(self) -> Service:
        return self

    def __exit__(self, exc_type, exc, tb) -> None:
        self.close()

    def run(self, duration_s: float | None = None, hook=None, hook_every: int = 50, ready=None,
            stopping=None) -> LoopSummary:
        """Start-up (the arm's position read, the drives enabled), the loop for ``duration_s``
        (None: until ``hook(loop)``, run every ``hook_every`` cycles on the loop's thread, returns
        True), then the shut-down (torque off, the drives disabled), after the loop however it
        ended and after a start-up that failed (the drives may have been enabled). ``ready()``:
        called once the drives are enabled, before the first cycle; ``stopping()``: once the
        loop has ended, before the shut-down. Returns the loop's summary."""
        loop = self.loop
        try:
            loop.startup()
        except BaseException as exc:
            try:
                loop.shutdown()
            except Exception as shut_exc:  # noqa: BLE001 - the start-up's error is the one to report
                exc.add_note(f"the shut-down after it failed too ({type(shut_exc).__name__}: {shut_exc})")
            raise
        try:
            if ready is not None:
                ready()
            return loop.run(duration_s, hook=hook, hook_every=hook_every)
        finally:
            try:
                if stopping is not None:
                    stopping()
            finally:
                loop.shutdown()

    def close(self) -> None:
        """Undo the loop's real-time settings (a start-up that failed, or one never followed by
        run(), leaves them on), close Zenoh and the buses even if finishing the log fails; then
        re-raise that."""
        loop = getattr(self, "loop", None)
        if loop is not None:
            loop.unprepare()
        try:
            if self.recorder is not None and not self.recorder.closed:
                self.writer_counts = self.recorder.close()
        finally:
            for close in reversed(self._closers):
                try:
                    close()
                except Exception:  # noqa: BLE001 - keep closing the rest
                    pass
            self._closers.clear()


def write_json(path: Path, obj) -> None:
    path.write_text(json.dumps(obj, indent=2) + "\n")
