"""``hil demo``, ``hil run`` and ``hil send``: the demo, the daemon, and talking to it."""
from __future__ import annotations

import json
import sys

from hil.cli.common import EXIT_FAIL, EXIT_OK, HELP, add_zenoh_options, seconds, zenoh_target
from hil.errors import HilError


def _cmd_demo(args) -> int:
    from hil.demo import format_report, run_demo

    report = run_demo(args.duration, args.out, make_plot=not args.no_plot, scenario=args.scenario,
                      law=args.law, protocol=args.protocol, ft=args.ft)
    if args.json:
        print(json.dumps(report))
    else:
        print(format_report(report))
    return EXIT_OK


def _cmd_run(args) -> int:
    from hil.daemon import main as daemon_main

    try:
        return daemon_main(args.config, args.check)
    except HilError as exc:
        print(f"hil run: error: {exc}", file=sys.stderr)
        return EXIT_FAIL


def _client(args):
    from hil.client import HilClient

    robot, connect, zenoh_file, mode = zenoh_target(args)
    return HilClient(robot, connect, zenoh_file, mode=mode)


def _floats(text: str, what: str) -> list[float]:
    try:
        return [float(v) for v in text.split(",")]
    except ValueError:
        raise HilError(f"{what} {text!r}: give comma-separated numbers, e.g. 0.55,0.40") from None


def _gain(text: str, what: str):
    vals = _floats(text, what)
    if len(vals) == 1:
        return vals[0]
    if len(vals) == 4:
        return [vals[:2], vals[2:]]
    if len(vals) == 9:
        return [vals[:3], vals[3:6], vals[6:]]
    return vals  # a diagonal


def _cmd_send(args) -> int:
    with _client(args) as client:
        if args.what == "setpoint":
            sp = {}
            if args.x0:
                sp["x0"] = _floats(args.x0, "--x0")
            if args.v0:
                sp["v0"] = _floats(args.v0, "--v0")
            if args.k:
                sp["K"] = _gain(args.k, "--k")
            if args.b:
                sp["B"] = _gain(args.b, "--b")
            if args.m:
                sp["M"] = _gain(args.m, "--m")
            if args.law:
                sp["law"] = args.law
            if not sp:
                raise HilError("hil send setpoint: give at least one of --x0, --v0, --k, --b, --m, --law")
            reply = client.command("setpoint", timeout_s=args.timeout, setpoint=sp)
        else:
            reply = client.command(args.name, timeout_s=args.timeout)
    if args.json:
        print(json.dumps(reply))
    elif reply.get("ok"):
        print("ok: " + json.dumps({k: v for k, v in reply.items() if k != "ok"}))
    else:
        print("refused: " + reply.get("error", "?"))
    return EXIT_OK if reply.get("ok") else EXIT_FAIL


def register(sub) -> None:
    """Add ``demo``, ``run`` and ``send`` to ``hil``'s sub-parsers."""
    from control.laws import Law
    from hil.demo import DURATION_RANGE_S, FT_SENSORS, SCENARIOS

    laws = Law.labels()

    ranges = ", ".join(f"{lo:g}..{hi:g} s for {name}" for name, (lo, hi) in DURATION_RANGE_S.items())
    d = sub.add_parser("demo", help=HELP["demo"])
    d.add_argument("--duration", type=float, default=3.0, metavar="S",
                   help=f"seconds of control [default 3; {ranges}]")
    d.add_argument("--out", default=None, metavar="DIR",
                   help="output folder, new or without a run in it [default runs/demo-<time>]")
    d.add_argument("--json", action="store_true", help="print one JSON object")
    d.add_argument("--no-plot", action="store_true", help="skip the PNG plot")
    d.add_argument("--scenario", default="wall", choices=SCENARIOS,
                   help="wall (press into a wall, change K) or perturbation (known force pulses in free "
                        "space, then hil identify) [default wall]")
    d.add_argument("--law", default="stiffness", choices=laws,
                   help="stiffness (eq. 4, 7) or inertia (eq. 15) [default stiffness]")
    d.add_argument("--protocol", default="hil", choices=("hil", "mit", "odrive", "cia402", "moteus"),
                   help="the drives of the embedded twin: hil (hil-arm protocol 1), mit (AK motors in MIT mode), "
                        "odrive (ODrive CANSimple), cia402 (CiA 402 drives in CST), moteus (mjbots moteus on CAN FD); "
                        "each with an F/T sensor "
                        "[default hil]")
    d.add_argument("--ft", default=None, choices=FT_SENSORS,
                   help="the F/T sensor: hil (the hil-arm drives' own, on their bus; --protocol hil only) or rft "
                        "(a simulated Robotous RFT: on its own bus for mit, odrive and moteus, on the elbow's bus "
                        "for cia402, where each bus budget has room; not with --protocol hil, whose loop reads "
                        "F/T in the hil-arm replies) [default: hil for --protocol hil, rft for the others]")
    d.set_defaults(func=_cmd_demo)

    rn = sub.add_parser("run", help=HELP["run"])
    rn.add_argument("--config", required=True, help="the TOML config file")
    rn.add_argument("--check", action="store_true", help="validate the config and exit 0 or 2")
    rn.set_defaults(func=_cmd_run)

    se = sub.add_parser("send", help=HELP["send"])
    se_sub = se.add_subparsers(dest="what", required=True)
    for name in ("setpoint", "cmd"):
        sp = se_sub.add_parser(name, help={"setpoint": "send a setpoint (x0, v0, K, B) and wait for the verdict",
                                           "cmd": "send a command (status, enable, ...) and wait for the reply"}[name])
        add_zenoh_options(sp)
        sp.add_argument("--timeout", type=seconds, default=3.0, metavar="S",
                        help="seconds to wait for the reply, in (0, 3600] [default 3]")
        sp.add_argument("--json", action="store_true", help="print the reply as one JSON object")
        sp.set_defaults(func=_cmd_send)
        if name == "setpoint":
            sp.add_argument("--x0", help="virtual position [m], e.g. 0.55,0.40")
            sp.add_argument("--v0", help="virtual velocity [m/s]")
            sp.add_argument("--k", help="stiffness [N/m]: one number, a diagonal, or a matrix row-major")
            sp.add_argument("--b", help="damping [N s/m]: same forms as --k")
            sp.add_argument("--m", help="apparent inertia M [kg] for the inertia-shaping law: same forms as --k")
            sp.add_argument("--law", choices=laws, help="the law to switch to")
        else:
            from hil.commands import COMMANDS

            names = [c for c in COMMANDS if c != "setpoint"]
            sp.add_argument("name", choices=names, help="the command: " + ", ".join(names))
