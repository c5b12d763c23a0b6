"""The log commands of ``hil``: ``replay``, ``logs info|recover`` and ``identify``.

``register(subparsers)`` adds them to the ``hil`` parser; each sets ``func`` returning an exit
code: 0 ok, 1 the check failed (replay --verify found a difference), 2 bad input (a missing
file, not an MCAP file, no /hil/cycle channel, a bad option), with a message that names the
file and what was expected. ``python -m hil.cli.logs ...`` runs them on their own.
"""
from __future__ import annotations

import argparse
import json
import sys

from hil.errors import HilError

from hil.cli.common import EXIT_FAIL, EXIT_OK, EXIT_USAGE, HELP


def _guard(name: str, fn):
    """Run ``fn(args)``; a HilError (LogError, BusError...) becomes a message and exit 2."""

    def run(args) -> int:
        try:
            return fn(args)
        except HilError as exc:
            print(f"hil {name}: error: {exc}", file=sys.stderr)
            return EXIT_USAGE

    return run


def _progress(args) -> bool | None:
    return True if getattr(args, "progress", False) else None


def _emit(args, result: dict, text: str) -> None:
    if args.json:
        print(json.dumps(result))
    else:
        print(text)


# --- replay ------------------------------------------------------------------------------------
def _cmd_replay(args) -> int:
    modes = [m for m in ("verify", "to_can", "to_zenoh", "csv", "plot") if getattr(args, m)]
    if not modes:
        print("hil replay: give at least one of --verify, --to-can CHANNEL, --to-zenoh, --csv FILE, "
              "--plot FILE", file=sys.stderr)
        return EXIT_USAGE
    if args.to_zenoh and not args.connect:
        print("hil replay: --to-zenoh needs --connect ENDPOINT (e.g. tcp/127.0.0.1:7447)", file=sys.stderr)
        return EXIT_USAGE
    if not args.tolerance >= 0:  # also NaN
        raise HilError(f"--tolerance {args.tolerance}: must be a number >= 0 [N m] (0: bit-exact)")
    if args.to_zenoh:
        from hil.client import check_connect

        check_connect(args.connect)
    from logs.info import check_hil_log
    from logs.replay import check_one_run

    for path in args.log:
        check_hil_log(path)
    check_one_run(args.log)  # one run: one file, or the segments of one rotated run, in order
    result: dict = {}
    lines: list[str] = []
    code = EXIT_OK
    prog = _progress(args)
    if args.verify:
        from hil.replay import format_verify, verify

        r = verify(args.log, args.tolerance, progress=prog)
        result.update(r)  # top-level keys kept as before (cycles, max_abs_torque_diff, ok...)
        lines.append(format_verify(r))
        if not r["ok"]:
            code = EXIT_FAIL
    if args.csv:
        from logs.export import to_csv

        r = to_csv(args.log, args.csv, progress=prog, units=args.csv_units)
        result["csv"] = r
        lines.append(f"csv: {r['rows']} rows x {r['columns']} columns -> {r['csv']}")
    if args.plot:
        from logs.export import plot

        r = plot(args.log, args.plot, progress=prog, title=", ".join(args.log))
        result["plot"] = r
        lines.append(f"plot: {r['cycles']} cycles -> {r['plot']}")
    if args.to_can:
        from logs.player import to_can

        r = to_can(args.log, args.to_can, args.interface, args.speed, args.direction, args.fd,
                   args.skip_rejected, progress=prog)
        result["to_can"] = r
        lines.append(f"to-can: {r['frames_sent']} frames to {r['to_can']} in {r['elapsed_s']:.3f} s "
                     f"(recorded {r['recorded_s']:.3f} s at speed {r['speed']:g}); late p99 {r['late_p99_us']:.0f} us")
    if args.to_zenoh:
        import zenoh

        from hil.client import zenoh_message
        from hil.replay import to_zenoh

        try:
            r = to_zenoh(args.log, args.connect, args.robot, args.speed, args.state_every,
                         not args.no_setpoints, args.accepted_only, progress=prog)
        except zenoh.ZError as exc:
            raise HilError(f"--to-zenoh --connect {args.connect}: {zenoh_message(exc)}") from None
        result["to_zenoh"] = r
        lines.append(f"to-zenoh: {r['state']} states to {r['state_key']}, {r['setpoints']} setpoints to "
                     f"{r['setpoint_key']} in {r['elapsed_s']:.3f} s"
                     + ("" if r["matched_subscriber"] else " (no subscriber was listening)"))
    _emit(args, result, "\n".join(lines))
    return code


# --- logs info / recover -----------------------------------------------------------------------
def _cmd_info(args) -> int:
    from logs.info import format_info, info

    results = [info(p, progress=_progress(args)) for p in args.file]
    if args.json:
        print(json.dumps(results[0] if len(results) == 1 else results))
    else:
        print("\n".join(format_info(r) for r in results))
    return EXIT_OK


def _cmd_recover(args) -> int:
    from logs.recover import format_recover, recover

    r = recover(args.input, args.output, progress=_progress(args), overwrite=args.force)
    _emit(args, r, format_recover(r))
    return EXIT_OK


# --- identify ----------------------------------------------------------------------------------
def _cmd_identify(args) -> int:
    from hil.controller import recorded_model
    from logs.identify import format_identify, identify

    if args.max_lag < 0:
        raise HilError(f"--max-lag {args.max_lag}: max-lag must be >= 0 (cycles of force timing offset "
                       "to search either way)")
    if args.delay != "auto" and not (args.delay.isdigit()):
        raise HilError(f"--delay {args.delay}: the law delay is auto (from the record) or a whole number of "
                       "cycles >= 0")
    r = identify(args.log, force_source=args.force, start_s=args.start, end_s=args.end,
                 cutoff_hz=args.cutoff_hz, max_lag=args.max_lag, timebase=args.timebase,
                 arm_model=recorded_model, delay=args.delay if args.delay == "auto" else int(args.delay))
    _emit(args, r, format_identify(r))
    return EXIT_OK


def register(sub) -> None:
    """Add ``replay``, ``logs`` (info, recover) and ``identify`` to ``hil``'s subparsers."""
    r = sub.add_parser("replay", help=HELP["replay"],
                       description="Replay one run (several files of a rotated run, in order).")
    r.add_argument("log", nargs="+", help="the run's .mcap file, or the files of one rotated run in order "
                   "(run-0001.mcap run-0002.mcap ...); files of different runs are refused")
    r.add_argument("--verify", action="store_true", help="re-run the controller over the recorded inputs "
                   "and compare torques; exit 1 and name the first differing cycle if not equal")
    r.add_argument("--tolerance", type=float, default=0.0, metavar="NM",
                   help="allowed |difference| for --verify, >= 0 [N m, default 0: bit-exact]")
    r.add_argument("--to-can", metavar="CHANNEL", help="re-send the recorded CAN frames with their timing")
    r.add_argument("--interface", choices=("socketcan", "virtual", "inproc"), default="socketcan",
                   help="bus interface for --to-can [default socketcan]")
    r.add_argument("--fd", action="store_true", help="open the --to-can bus in CAN FD mode")
    r.add_argument("--direction", choices=("rx", "tx", "both"), default="both",
                   help="which recorded frames --to-can sends [default both]")
    r.add_argument("--skip-rejected", action="store_true", help="--to-can: leave out frames that failed E2E")
    r.add_argument("--to-zenoh", action="store_true",
                   help="re-publish state to hil/<robot>/state and setpoints to hil/<robot>/setpoint")
    r.add_argument("--connect", metavar="ENDPOINT", help="Zenoh endpoint for --to-zenoh, e.g. tcp/127.0.0.1:7447")
    r.add_argument("--robot", help="robot name in the Zenoh keys [default: the recorded config's]")
    r.add_argument("--state-every", type=int, default=1, help="--to-zenoh: publish every Nth cycle [default 1]")
    r.add_argument("--no-setpoints", action="store_true", help="--to-zenoh: state only")
    r.add_argument("--accepted-only", action="store_true", help="--to-zenoh: leave out refused setpoints")
    r.add_argument("--speed", type=float, default=1.0, help="playback speed for --to-can/--to-zenoh [default 1]")
    r.add_argument("--csv", metavar="FILE", help="write one row per cycle, fields flattened (q_0, K_0_1...)")
    r.add_argument("--csv-units", action="store_true",
                   help="--csv: put each column's unit in the header, e.g. 'q_0 [rad]' (default: plain names)")
    r.add_argument("--plot", metavar="FILE", help="write a PNG: tracking, force, torques, timing")
    r.add_argument("--progress", action="store_true", help="progress bar on stderr even when not a terminal")
    r.add_argument("--json", action="store_true", help="print one JSON object")
    r.set_defaults(func=_guard("replay", _cmd_replay))

    lg = sub.add_parser("logs", help=HELP["logs"])
    lsub = lg.add_subparsers(dest="logs_command", required=True)
    i = lsub.add_parser("info", help="channels, counts, duration, cycle gaps, overruns, dropped records")
    i.add_argument("file", nargs="+", help=".mcap file(s)")
    i.add_argument("--progress", action="store_true", help="progress bar on stderr even when not a terminal")
    i.add_argument("--json", action="store_true", help="print JSON (one object per file)")
    i.set_defaults(func=_guard("logs info", _cmd_info))
    rc = lsub.add_parser("recover", help="a complete copy of what a killed run left in its file")
    rc.add_argument("input", help="the (truncated) .mcap file")
    rc.add_argument("-o", "--output", required=True, help="the complete .mcap file to write")
    rc.add_argument("--force", action="store_true", help="replace the output file if it exists")
    rc.add_argument("--progress", action="store_true", help="progress bar on stderr even when not a terminal")
    rc.add_argument("--json", action="store_true", help="print JSON: recovered_cycles, first_cycle, last_cycle...")
    rc.set_defaults(func=_guard("logs recover", _cmd_recover))

    from logs.identify import DEFAULT_CUTOFF_HZ

    d = sub.add_parser("identify", help=HELP["identify"])
    d.add_argument("log", help="the run's .mcap file")
    d.add_argument("--force", choices=("auto", "perturbation", "f_int"), default="auto",
                   help="external force: the recorded pulses (/hil/perturbation) or the F/T sample "
                        "[default: pulses when recorded]")
    d.add_argument("--start", type=float, default=None, help="window start, from the first cycle [s]")
    d.add_argument("--end", type=float, default=None, help="window end, from the first cycle [s]")
    d.add_argument("--cutoff-hz", type=float, default=DEFAULT_CUTOFF_HZ,
                   help=f"low-pass on every signal [Hz, default {DEFAULT_CUTOFF_HZ:g}]")
    d.add_argument("--delay", default="auto", metavar="N",
                   help="cycles from the law's sample to its torques acting: auto (from the record: 0 for "
                        "hil-arm drives, 1 for [[joint]] drives) or N >= 0 [default auto]")
    d.add_argument("--max-lag", type=int, default=2, metavar="N",
                   help="search force timing offsets of -N..N cycles, N >= 0 [default 2]")
    d.add_argument("--timebase", choices=("auto", "cycles", "clock"), default="auto",
                   help="cycles: cycle k at k periods (lockstep sim); clock: recorded start times "
                        "[default: cycles for an embedded sim]")
    d.add_argument("--json", action="store_true", help='print {"axes": [{"axis", "k_cmd", "k_est", ...}]}')
    d.set_defaults(func=_guard("identify", _cmd_identify))


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="hil", description="hil log commands: replay, logs, identify")
    register(p.add_subparsers(dest="command", required=True))
    return p


def main(argv=None) -> int:
    args = build_parser().parse_args(argv)
    try:
        return args.func(args)
    except KeyboardInterrupt:
        return 130


if __name__ == "__main__":
    raise SystemExit(main())
