"""``hil analyze bus-load``: the worst-case CAN bus budget of a configuration (drivers/bus_load.py).

:func:`register` adds the subcommand to the sub-parsers of ``hil analyze``. Either a config file
(``--config FILE``: joints from ``[robot] links_m``, rate from ``[loop] rate_hz``, bus from
``[bus]``; the F/T sensor is always on a configured arm) or flags (``--joints N --rate HZ
[--ft] --bitrate B [--fd --data-bitrate D]``). ``--protocol mit|mit-katz|odrive`` costs a real
drive protocol's cycle instead of hil-arm's (classic CAN; ``--buses N`` spreads the joints over N
buses as evenly as it can, the busiest one is reported, and ``buses_needed`` says how many it
takes to fit). Exit code 0 if the load fits the limit, 1 if not, 2 for bad input. ``--json``
prints one object with ``frames_per_cycle``, ``bits_per_cycle``, ``load_percent``, ``fits`` and
the cost of every frame.
"""
from __future__ import annotations

import argparse
import json
import sys

from drivers.bus_load import DEFAULT_DATA_BITRATE, load_for_config
from hil.cli.common import EXIT_FAIL, EXIT_OK, EXIT_USAGE, positive_float, positive_int
from hil.errors import HilError

EXIT_FITS, EXIT_DOES_NOT_FIT, EXIT_BAD_INPUT = EXIT_OK, EXIT_FAIL, EXIT_USAGE


def _fail(message: str) -> int:
    print(f"hil analyze bus-load: error: {message}", file=sys.stderr)
    return EXIT_BAD_INPUT


PROTOCOLS = ("hil", "mit", "mit-katz", "odrive")


def _protocol_slots(protocol: str, n: int, rate_hz: float):
    if protocol == "odrive":
        from drivers.odrive import odrive_slots

        return odrive_slots(n, rate_hz)
    from drivers.mit import mit_slots

    return mit_slots(n, reply_bytes=6 if protocol == "mit-katz" else 8)


def _spread(n_joints: int, buses: int) -> list[int]:
    """Joints per bus, as even as it goes (the first buses take the extra ones)."""
    return [n_joints // buses + (1 if k < n_joints % buses else 0) for k in range(buses)]


def _drive_protocol_load(args: argparse.Namespace):
    """(the busiest bus's load, joints per bus, the fewest buses that fit) for --protocol P."""
    from drivers.bus_load import slots_load

    def busiest(buses: int):
        per_bus = _spread(args.joints, buses)
        loads = [slots_load(_protocol_slots(args.protocol, k, args.rate), k, args.rate, args.bitrate,
                            args.protocol, limit_percent=args.limit) for k in per_bus if k]
        return max(loads, key=lambda b: b.load_percent), per_bus

    load, per_bus = busiest(args.buses)
    needed = next((b for b in range(1, args.joints + 1) if busiest(b)[0].fits), None)
    return load, per_bus, needed


def run_bus_load(args: argparse.Namespace) -> int:
    from drivers.bus_load import bus_load

    if args.protocol != "hil" or args.buses != 1:
        return _run_drive_protocol(args)

    if args.config is not None:
        given = [o for o, v in (("--joints", args.joints), ("--rate", args.rate), ("--bitrate", args.bitrate))
                 if v is not None] + (["--fd"] if args.fd else []) + (["--ft"] if args.ft else [])
        if given:
            return _fail(f"--config FILE takes the arm and bus from the file; drop {', '.join(given)}")
        from hil.config import load_config

        try:
            cfg = load_config(args.config)
            if cfg.joints:
                return _report_joint_buses(cfg, args)
            load = load_for_config(cfg, args.data_bitrate, args.limit)
        except HilError as exc:
            return _fail(str(exc))
        source = args.config
    else:
        missing = [o for o, v in (("--joints", args.joints), ("--rate", args.rate), ("--bitrate", args.bitrate))
                   if v is None]
        if missing:
            return _fail(f"give --config FILE, or {', '.join(missing)} (with --joints N --rate HZ "
                         "--bitrate B [--ft] [--fd --data-bitrate D])")
        if args.data_bitrate is not None and not args.fd:
            return _fail("--data-bitrate is for CAN FD: add --fd")
        if not 1 <= args.joints <= 7:
            return _fail(f"--joints {args.joints}: the DBC defines 1..7 joints")
        try:
            load = bus_load(args.joints, args.rate, ft=args.ft, bitrate=args.bitrate, fd=args.fd,
                            data_bitrate=(args.data_bitrate or DEFAULT_DATA_BITRATE) if args.fd else None,
                            limit_percent=args.limit)
        except ValueError as exc:
            return _fail(str(exc))
        source = None
    if args.json:
        out = load.to_dict()
        out["config"] = source
        print(json.dumps(out))
    else:
        kind = (f"CAN FD {load.bitrate / 1e6:g}/{load.data_bitrate / 1e6:g} Mbit/s" if load.fd
                else f"classic CAN {load.bitrate / 1e6:g} Mbit/s")
        print(f"{load.n_joints} joints{' + F/T' if load.ft else ''} at {load.rate_hz:g} Hz on {kind}")
        print(f"{'frame':14s} {'id':>6s} {'bytes':>5s} {'per cycle':>9s} {'bits':>9s} {'us':>8s}")
        for f in load.frames:
            bits = f"{f.nominal_bits}+{f.data_bits}" if f.fd else f"{f.nominal_bits}"
            print(f"{f.name:14s} 0x{f.frame_id:03X} {f.length:5d} {f.per_cycle:9.3g} {bits:>9s} {f.time_us:8.1f}")
        print(f"frames a cycle  {load.frames_per_cycle} (+ {load.heartbeat_frames_per_cycle:.3g} heartbeats)")
        print(f"bits a cycle    {load.bits_per_cycle:.0f} worst case ({load.bus_time_per_cycle_us:.0f} us "
              f"of {load.period_us:.0f} us)")
        print(f"load            {load.load_percent:.1f} % (limit {load.limit_percent:g} %): "
              + ("fits" if load.fits else "DOES NOT FIT"))
    return EXIT_FITS if load.fits else EXIT_DOES_NOT_FIT


def _report_joint_buses(cfg, args: argparse.Namespace) -> int:
    """A config of [[joint]] drives: every bus's own budget (each must fit)."""
    from drivers.drive_set import loads_for_joints

    if args.data_bitrate is not None:
        return _fail("--data-bitrate: [[joint]] drives speak classic CAN")
    loads = loads_for_joints(cfg, args.limit)
    fits = all(load.fits for _c, load in loads)
    if args.json:
        print(json.dumps({"config": args.config, "fits": fits,
                          "buses": [{"channel": c, **load.to_dict()} for c, load in loads]}))
    else:
        kind = (f"CAN FD {cfg.bus.bitrate / 1e6:g}/{cfg.bus.data_bitrate / 1e6:g} Mbit/s" if cfg.bus.fd
                else f"classic {cfg.bus.bitrate / 1e6:g} Mbit/s")
        print(f"{cfg.robot.n_joints} joints on {len(loads)} bus(es) at {cfg.loop.rate_hz:g} Hz, {kind} each "
              f"({args.config})")
        for channel, load in loads:
            print(f"  {channel:16s} {load.protocol:8s} {load.n_joints} joints  {load.load_percent:5.1f} % "
                  f"(limit {load.limit_percent:g} %): " + ("fits" if load.fits else "DOES NOT FIT"))
    return EXIT_FITS if fits else EXIT_DOES_NOT_FIT


def _run_drive_protocol(args: argparse.Namespace) -> int:
    if args.protocol == "hil":
        return _fail(f"--buses {args.buses}: the hil-arm protocol runs on one bus (one SYNC, one F/T sensor); "
                     "give --protocol mit|mit-katz|odrive for an arm on several buses")
    wrong = [o for o, v in (("--config", args.config), ("--data-bitrate", args.data_bitrate)) if v is not None] + \
        (["--fd"] if args.fd else []) + (["--ft"] if args.ft else [])
    if wrong:
        return _fail(f"--protocol {args.protocol} is costed from flags on classic CAN, without a F/T sensor "
                     f"(a device of its own); drop {', '.join(wrong)}")
    missing = [o for o, v in (("--joints", args.joints), ("--rate", args.rate), ("--bitrate", args.bitrate))
               if v is None]
    if missing:
        return _fail(f"--protocol {args.protocol} needs {', '.join(missing)}")
    if args.buses > args.joints:
        return _fail(f"--buses {args.buses} is more than --joints {args.joints}")
    load, per_bus, needed = _drive_protocol_load(args)
    if args.json:
        out = load.to_dict()
        out.update(protocol=args.protocol, buses=args.buses, joints_per_bus=per_bus, buses_needed=needed,
                   n_joints_total=args.joints)
        print(json.dumps(out))
    else:
        print(f"{args.joints} joints ({args.protocol}) at {args.rate:g} Hz on {args.buses} classic "
              f"{args.bitrate / 1e6:g} Mbit/s bus(es), joints per bus {per_bus}; the busiest bus:")
        print(f"{'frame':20s} {'bytes':>5s} {'per cycle':>9s} {'bits':>6s} {'us':>8s}")
        for f in load.frames:
            print(f"{f.name:20s} {f.length:5d} {f.per_cycle:9.3g} {f.nominal_bits:6d} {f.time_us:8.1f}")
        print(f"load            {load.load_percent:.1f} % (limit {load.limit_percent:g} %): "
              + ("fits" if load.fits else "DOES NOT FIT"))
        print("buses needed    " + (f"{needed}" if needed
                                     else f"more than {args.joints} (one joint alone does not fit)"))
    return EXIT_FITS if load.fits else EXIT_DOES_NOT_FIT


def register(subparsers) -> None:
    """Add ``bus-load`` to the sub-parsers of ``hil analyze``."""
    p = subparsers.add_parser(
        "bus-load", help="worst-case CAN bus load of a configuration (bit stuffing, 70 %% limit)",
        description="Frames, worst-case bits (bit stuffing) and load of one control cycle on "
                    "classic CAN or CAN FD, from the DBC. Exit 0 if it fits the limit, 1 if not.")
    p.add_argument("--config", metavar="FILE", help="a hil TOML config (arm, loop rate, bus)")
    p.add_argument("--joints", type=positive_int("--joints"), metavar="N", help="number of joints (1..7)")
    p.add_argument("--rate", type=positive_float("--rate"), metavar="HZ", help="loop rate [Hz]")
    p.add_argument("--ft", action="store_true", help="a F/T sensor on the bus")
    p.add_argument("--bitrate", type=positive_int("--bitrate"), metavar="B",
                   help="(nominal) bit rate [bit/s], e.g. 1000000")
    p.add_argument("--fd", action="store_true", help="CAN FD with bit-rate switch and packed frames")
    p.add_argument("--data-bitrate", type=positive_int("--data-bitrate"), metavar="D",
                   help=f"CAN FD data-phase bit rate [bit/s] (default {DEFAULT_DATA_BITRATE})")
    p.add_argument("--limit", type=positive_float("--limit"), default=70.0, metavar="PERCENT",
                   help="the highest acceptable load [%%] (default 70)")
    p.add_argument("--protocol", choices=PROTOCOLS, default="hil",
                   help="the drives' protocol: hil (hil-arm, the DBC), mit (AK, DaMiao: 8-byte replies), "
                        "mit-katz (6-byte replies), odrive (CANSimple) [default hil]")
    p.add_argument("--buses", type=positive_int("--buses"), default=1, metavar="N",
                   help="spread the joints over N buses (mit, odrive) [default 1]")
    p.add_argument("--json", action="store_true", help="print the result as one JSON object")
    p.set_defaults(func=run_bus_load)
