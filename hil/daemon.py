"""``hil run --config FILE``: the service under systemd (``Type=notify``).

- READY=1 once the bus, the drives, Zenoh and the recorder are up; STATUS= with rate and faults;
  WATCHDOG=1 from the loop itself at half of ``$WATCHDOG_USEC`` (a stalled loop stops pinging,
  and systemd restarts the service); STOPPING=1 on the way out.
- SIGTERM / SIGINT: controlled stop — torque off, drives disabled, MCAP finished, Zenoh closed,
  exit 0.
- SIGHUP: reload gains and limits from the same file (RELOADING=1, then READY=1). An invalid
  file (unreadable, not UTF-8, not TOML, out of range), or one that changes what cannot change
  live, is refused and the running config stays.
- Exit codes: 0 after a controlled stop; 2 the config was refused at start (nothing opened);
  1 start-up failed (bus, drives, Zenoh or recorder: the error is logged); 3 the loop stopped on
  an unexpected exception: a ``loop_error`` fault, torque off and drives disabled, the event and
  the log finished (under ``Restart=on-failure`` systemd restarts it; the journal says why).

Logs go to stderr, one line per event, for journald.
"""
from __future__ import annotations

import logging
import signal
import sys
import time
from datetime import datetime
from pathlib import Path

from hil.config import load_config
from hil.errors import BusLoadError, ConfigError, HilError
from hil.operator import SOURCE_DAEMON, EventKind, Level
from hil.sdnotify import Notifier
from hil.service import Service, check_bus_budget

log = logging.getLogger("hil")
HOOK_EVERY = 50  # the daemon's per-cycle hook runs every 50th cycle (20 Hz at 1 kHz)
EXIT_START_FAILED, EXIT_CONFIG, EXIT_LOOP_ERROR = 1, 2, 3


def setup_logging() -> None:
    logging.basicConfig(stream=sys.stderr, level=logging.INFO,
                        format="%(levelname)s %(name)s: %(message)s")


def reload_config(service: Service, path: Path) -> tuple[bool, str]:
    """Apply gains and limits from ``path`` (:meth:`hil.loop.ControlLoop.apply_live_config`):
    anything else must be unchanged. (ok, what happened)."""
    try:
        new = load_config(path)
        service.cfg = service.loop.apply_live_config(new)
    except ConfigError as exc:
        return False, f"reload refused, old config stays: {exc}"
    except (UnicodeDecodeError, ValueError) as exc:  # (load_config refuses what it knows as ConfigError)
        return False, f"reload refused, old config stays: {path}: {exc}"
    return True, "reloaded gains and limits"


class Daemon:
    def __init__(self, config_path: Path):
        self.path = Path(config_path)
        self.cfg = load_config(self.path)
        self.notifier = Notifier()
        self.stop_requested = False
        self.reload_requested = False
        self._t0 = 0.0

    def _on_term(self, signum, _frame) -> None:
        self.stop_requested = True

    def _on_hup(self, _signum, _frame) -> None:
        self.reload_requested = True

    def status_line(self, loop) -> str:
        elapsed = max(time.monotonic() - self._t0, 1e-9)
        faults = ", ".join(f"{k}" for k in loop.operator.status()["latched_faults"]) or "none"
        return (f"{loop.cycles / elapsed:.1f} Hz, {loop.deadline_misses} deadline misses, "
                f"faults: {faults}")

    def hook(self, loop) -> bool:
        """Every HOOK_EVERY cycles, on the loop thread: watchdog, status, reload. True = stop."""
        now = time.monotonic()
        if self.notifier.watchdog_due(now):
            self.notifier.notify("WATCHDOG=1", f"STATUS={self.status_line(loop)}")
        if self.reload_requested:
            self.reload_requested = False
            self.notifier.reloading()
            try:
                ok, message = reload_config(self.service, self.path)
            except Exception as exc:  # noqa: BLE001 - a reload file must not stop the loop
                ok, message = False, (f"reload refused, old config stays: applying it failed "
                                      f"({type(exc).__name__}: {exc})")
            (log.info if ok else log.error)("SIGHUP: %s", message)
            loop.operator.event(Level.INFO if ok else Level.ERROR, EventKind.RELOAD, message, SOURCE_DAEMON)
            self.notifier.ready(self.status_line(loop))
        return self.stop_requested

    def run(self) -> int:
        cfg = self.cfg
        out = Path(cfg.record.dir) / f"{cfg.robot.name}-{datetime.now():%Y%m%d-%H%M%S}.mcap"
        signal.signal(signal.SIGTERM, self._on_term)
        signal.signal(signal.SIGINT, self._on_term)
        signal.signal(signal.SIGHUP, self._on_hup)
        self.service = service = Service(cfg, out)

        def up() -> None:
            log.info("up: robot %s, %s bus %s, %g Hz, zenoh %s, recording %s", cfg.robot.name,
                     cfg.bus.interface, cfg.bus.channel, cfg.loop.rate_hz, ",".join(cfg.zenoh.listen), out)
            if service.live is not None:
                log.info("live view (Foxglove WebSocket): %s", service.live.url)
            self._t0 = time.monotonic()
            self.notifier.ready(f"running, recording {out}")

        try:
            with service:
                summary = service.run(None, hook=self.hook, hook_every=HOOK_EVERY, ready=up,
                                      stopping=self.notifier.stopping)
                loop = service.loop
                for line in (loop.rt_report.applied if loop.rt_report else []):
                    log.info("rt: %s", line)
                log.info("stopped: %d cycles, %.1f Hz, %d deadline misses, %d periods skipped (%d schedule "
                         "slips, longest gap %.1f ms), %d records dropped", summary.cycles, summary.rate_hz,
                         summary.deadline_misses, summary.skipped_periods, summary.schedule_slips,
                         summary.schedule_gap_max_ms, summary.dropped_records)
                if summary.loop_error:
                    log.error("loop_error: %s; torque off, drives disabled (exit 3)", summary.loop_error)
        finally:
            self.notifier.close()
        log.info("log finished: %s (%s cycles)", out, (service.writer_counts or {}).get("cycles"))
        return EXIT_LOOP_ERROR if summary.loop_error else 0


def main(config: str, check: bool) -> int:
    """``hil run``; ``check``: validate the config as ``hil run`` would start it (parsing, limits,
    the bus's worst-case load), print OK and exit, without opening anything."""
    setup_logging()
    try:
        daemon = Daemon(Path(config))
        if check:
            check_bus_budget(daemon.cfg)
            from hil.controller import build_model, check_config_gains, gain_check

            check_config_gains(daemon.cfg, gain_check(daemon.cfg, build_model(daemon.cfg)))
    except (ConfigError, BusLoadError) as exc:
        if check:  # a command-line check: the CLI's form, as every other subcommand's errors
            print(f"hil run: error: {exc}", file=sys.stderr)
        else:
            log.error("%s", exc)
        return EXIT_CONFIG
    if check:
        print(f"{config}: OK")
        return 0
    try:
        return daemon.run()
    except HilError as exc:  # start-up: the bus, the drives, Zenoh or the recorder
        log.error("start-up failed: %s", exc)
        return EXIT_START_FAILED
