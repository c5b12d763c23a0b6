"""The ``hil`` command line: one entry point, a sub-command per job."""
from __future__ import annotations

import argparse
import json
import sys

from hil.errors import HilError

EXIT_OK, EXIT_FAIL, EXIT_USAGE = 0, 1, 2


def _cmd_demo(args) -> int:
    from hil.demo import format_report, run_demo

    report = run_demo(args.duration, args.out, make_plot=not args.no_plot)
    if args.json:
        print(json.dumps(report))
    else:
        print(format_report(report))
    return EXIT_OK


def _cmd_replay(args) -> int:
    from logs.replay import verify

    if not args.verify:
        print("hil replay: give --verify (other replay modes are not built yet)", file=sys.stderr)
        return EXIT_USAGE
    result = verify(args.log, args.tolerance)
    if args.json:
        print(json.dumps(result))
    else:
        print(f"{result['cycles']} cycles replayed; max |torque difference| "
              f"{result['max_abs_torque_diff']:.3g} N m (law), {result['max_abs_limited_torque_diff']:.3g} N m "
              f"(after safety); " + ("bit-exact" if result["bit_exact"] else
                                     f"first differing cycle {result['first_differing_cycle']}"))
    return EXIT_OK if result["ok"] else EXIT_FAIL


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="hil", description="HIL CAN impedance controller (Hogan 1985).")
    sub = p.add_subparsers(dest="command", required=True)

    d = sub.add_parser("demo", help="run the whole loop on the embedded default: push against a wall")
    d.add_argument("--duration", type=float, default=3.0, help="seconds of control [default 3]")
    d.add_argument("--out", default=None, help="output folder [default runs/demo-<time>]")
    d.add_argument("--json", action="store_true", help="print one JSON object")
    d.add_argument("--no-plot", action="store_true", help="skip the PNG plot")
    d.set_defaults(func=_cmd_demo)

    r = sub.add_parser("replay", help="replay a run's MCAP file")
    r.add_argument("log", help="the run's .mcap file")
    r.add_argument("--verify", action="store_true", help="recompute torques and compare")
    r.add_argument("--tolerance", type=float, default=0.0, help="allowed |difference| [N m]")
    r.add_argument("--json", action="store_true")
    r.set_defaults(func=_cmd_replay)

    from hil.analyze_cli import register

    a = sub.add_parser("analyze", help="the paper's analyses: mobility, stiffness")
    asub = a.add_subparsers(dest="analysis", required=True)
    register(asub)
    return p


def main(argv=None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        return args.func(args)
    except HilError as exc:
        print(f"hil {args.command}: error: {exc}", file=sys.stderr)
        return EXIT_USAGE
    except ValueError as exc:
        print(f"hil {args.command}: error: {exc}", file=sys.stderr)
        return EXIT_USAGE
    except KeyboardInterrupt:
        return 130


if __name__ == "__main__":
    raise SystemExit(main())
