"""What every ``hil`` command shares: exit codes, argument types, and the one-line help of each
command (for ``hil --help``, which imports no command's module)."""
from __future__ import annotations

import argparse
import math

# 0 done; 1 a result that is a failure (a reply ok: false, a differing torque, a bus that does not
# fit, a figure not measured); 2 bad input: a usage, config or file error named in the message.
EXIT_OK, EXIT_FAIL, EXIT_USAGE = 0, 1, 2

# (module, its function that registers them, the commands): the groups of commands, in the order
# `hil --help` lists them. tests/hil/test_cli.py holds each command's HELP to the help its module gives.
GROUPS = (
    ("hil.cli.service", "register", ("demo", "run", "send")),
    ("hil.cli.fleet", "register", ("list", "watch")),
    ("hil.cli.logs", "register", ("replay", "logs", "identify")),
    ("sim_target.cli", "register", ("sim",)),
    ("hil.bench", "register", ("bench",)),
    ("hil.cli.analyze", "register_command", ("analyze",)),
    ("hil.cli.drives", "register", ("scan", "drive")),
)
HELP = {
    "demo": "run the whole loop on the embedded default: push against a wall",
    "run": "the daemon (systemd Type=notify)",
    "send": "send a setpoint or a command to a running controller",
    "list": "the arms reachable over Zenoh (liveliness), one line each with their state",
    "watch": "a live terminal view of one running arm (q or Ctrl-C quits)",
    "replay": "replay a run's MCAP file: verify, to a CAN bus, to Zenoh, CSV, plot",
    "logs": "inspect and repair run logs: info, recover",
    "identify": "estimate the rendered K, B, M per axis from a logged perturbation",
    "sim": "the simulated drives and F/T sensor, serving a CAN bus",
    "bench": "performance figures against references measured in the same run",
    "analyze": "the paper's analyses (mobility, stiffness) and the bus budget",
    "scan": "list the MIT-mode and ODrive drives that answer on a bus, moving nothing",
    "drive": "one [[joint]] drive: enable, disable, zero or status (bring-up, calibration)",
}


def positive_int(option: str):
    """argparse type: an integer > 0 for ``option``."""
    def parse(text: str) -> int:
        try:
            v = int(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"{text!r} is not an integer; give a positive integer for {option}")
        if v <= 0:
            raise argparse.ArgumentTypeError(f"{text!r} is not > 0; give a positive integer for {option}")
        return v

    parse.__name__ = option
    return parse


def positive_float(option: str):
    """argparse type: a finite number > 0 for ``option``."""
    def parse(text: str) -> float:
        try:
            v = float(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"{text!r} is not a number; give a positive number for {option}")
        if not v > 0 or v == float("inf"):
            raise argparse.ArgumentTypeError(f"{text!r} is not a positive finite number for {option}")
        return v

    parse.__name__ = option
    return parse


def seconds(text: str) -> float:
    """argparse type of a ``--timeout``: seconds in (0, 3600]."""
    try:
        v = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not a number; give seconds in (0, 3600]") from None
    if not (math.isfinite(v) and 0 < v <= 3600):
        raise argparse.ArgumentTypeError(f"{text!r}: give seconds in (0, 3600]")
    return v


def zenoh_target(args, need_robot: bool = True) -> tuple[str | None, tuple[str, ...], str | None, str]:
    """(robot, endpoints, Zenoh JSON5 file, mode) from ``--config`` (the controller's own: its
    robot, its routers or its listen endpoints, its file and mode) and the options, which win."""
    from hil.client import check_robot
    from hil.errors import HilError

    robot, connect, zenoh_file, mode = None, (), None, "peer"
    if args.config:
        from hil.config import load_config

        cfg = load_config(args.config)
        z = cfg.zenoh
        robot = cfg.robot.name
        connect = tuple(z.connect) or tuple(e.replace("0.0.0.0", "127.0.0.1") for e in z.listen)
        zenoh_file, mode = z.config_file, str(z.mode)
    robot = (args.robot or robot) if need_robot else None
    connect = tuple(args.connect or ()) or connect
    if not connect or (need_robot and not robot):
        raise HilError("give --config FILE, or both --connect ENDPOINT and --robot NAME" if need_robot
                       else "give --connect ENDPOINT (a router or a controller), or --config FILE")
    if robot is not None:
        check_robot(robot)
    return robot, connect, args.zenoh_config or zenoh_file, args.mode or mode


def add_zenoh_options(p, robot: bool = True) -> None:
    """The options that find the controllers: --config, --connect, --mode, --zenoh-config (--robot)."""
    p.add_argument("--config", help="find robot, endpoints and mode in this config")
    p.add_argument("--connect", action="append", metavar="ENDPOINT",
                   help="Zenoh endpoint PROTO/HOST:PORT of a controller or router, e.g. tcp/127.0.0.1:7447 "
                        "(repeat for more)")
    p.add_argument("--mode", choices=("peer", "client"),
                   help="Zenoh session mode: peer, or client through the router(s) in --connect "
                        "[default the config's [zenoh] mode, else peer]")
    if robot:
        p.add_argument("--robot", help="robot name (the <robot> in hil/<robot>/...)")
    p.add_argument("--zenoh-config", help="Zenoh JSON5 file with TLS / user-password settings")
