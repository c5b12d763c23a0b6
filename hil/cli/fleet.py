"""``hil list`` and ``hil watch``: the arms a Zenoh network reaches, and a live view of one.

``hil list`` asks Zenoh for every liveliness token hil/*/alive (each controller's link declares
its own while it runs), then each arm's status, one line an arm (``--json``: one array).
``hil watch ARM`` is :mod:`hil.watch` on the terminal.
"""
from __future__ import annotations

import json
import os
import sys
import time

from hil.cli.common import (EXIT_FAIL, EXIT_OK, HELP, add_zenoh_options, positive_float, positive_int, seconds,
                            zenoh_target)


def arm_rows(session, timeout_s: float) -> list[dict]:
    """One dict an arm reachable: ``robot``, and ``status`` (its status reply) or ``error``."""
    from hil.client import query_json, reachable_arms
    from hil.errors import HilError

    rows = []
    for robot in reachable_arms(session, timeout_s):
        try:
            rows.append({"robot": robot, "status": query_json(session, robot, "status", None, timeout_s)})
        except HilError as exc:
            rows.append({"robot": robot, "status": None, "error": str(exc)})
    return rows


def format_rows(rows: list[dict]) -> list[str]:
    """The table of ``hil list``: a header, then one line an arm."""
    out = [f"{'robot':16} {'enabled':8} {'rate [Hz]':>9} {'cycles':>10} {'misses':>7}  faults"]
    for row in rows:
        st = row.get("status")
        if st is None:
            out.append(f"{row['robot']:16} no status reply: {row.get('error', '?')}")
            continue
        faults = ", ".join(st.get("latched_faults") or {}) or "none"
        out.append(f"{row['robot']:16} {'yes' if st.get('enabled') else 'no':8} {st.get('rate_hz', 0):9g} "
                   f"{st.get('cycles', 0):10d} {st.get('deadline_misses', 0):7d}  {faults}")
    return out


def _cmd_list(args) -> int:
    from hil.client import open_session

    _, connect, zenoh_file, mode = zenoh_target(args, need_robot=False)
    session = open_session(connect, zenoh_file, mode)
    try:
        rows = arm_rows(session, args.timeout)
    finally:
        session.close()
    if args.json:
        print(json.dumps(rows))
    elif rows:
        print("\n".join(format_rows(rows)))
    else:
        print(f"no arm reachable through {', '.join(connect)} ({mode}): no hil/*/alive token", file=sys.stderr)
    return EXIT_OK if rows else EXIT_FAIL


def terminal_keys():
    """(key(timeout_s) -> the keys pressed meanwhile, restore()): stdin in cbreak mode when it is
    a terminal (a key arrives without Enter; Ctrl-C still interrupts); else it is read as it is."""
    import select

    fd = sys.stdin.fileno()
    eof = False
    restore = lambda: None  # noqa: E731
    if os.isatty(fd):
        import termios
        import tty

        old = termios.tcgetattr(fd)
        tty.setcbreak(fd)
        restore = lambda: termios.tcsetattr(fd, termios.TCSADRAIN, old)  # noqa: E731

    def key(timeout_s: float) -> str:
        nonlocal eof
        if eof:
            time.sleep(timeout_s)
            return ""
        ready, _, _ = select.select([fd], [], [], timeout_s)
        if not ready:
            return ""
        data = os.read(fd, 64)
        if not data:  # a closed pipe: nothing more will come
            eof = True
        return data.decode(errors="replace")

    return key, restore


def _cmd_watch(args) -> int:
    from hil.client import HilClient
    from hil.watch import Source, WatchState, run

    args.robot = args.arm
    robot, connect, zenoh_file, mode = zenoh_target(args)
    period = 1.0 / args.hz
    with HilClient(robot, connect, zenoh_file, mode=mode) as client:
        source = Source(client, status_timeout_s=min(period, 0.5))
        key, restore = terminal_keys()

        def write(text: str) -> None:
            sys.stdout.write(text)
            sys.stdout.flush()

        try:
            return run(WatchState(robot), source.update, write, key, period, args.updates)
        finally:
            restore()


def register(sub) -> None:
    """Add ``list`` and ``watch`` to ``hil``'s sub-parsers."""
    ls = sub.add_parser("list", help=HELP["list"])
    add_zenoh_options(ls, robot=False)
    ls.add_argument("--timeout", type=seconds, default=2.0, metavar="S",
                    help="seconds to wait for the liveliness tokens and for each status reply [default 2]")
    ls.add_argument("--json", action="store_true", help="print one JSON array: robot and status of each arm")
    ls.set_defaults(func=_cmd_list)

    w = sub.add_parser("watch", help=HELP["watch"])
    w.add_argument("arm", help="the robot name (the <robot> in hil/<robot>/...)")
    add_zenoh_options(w, robot=False)
    w.add_argument("--hz", type=positive_float("--hz"), default=4.0,
                   help="redraws a second [default 4]")
    w.add_argument("--updates", type=positive_int("--updates"), default=None, metavar="N",
                   help="stop after N redraws (for a capture) [default: until q or Ctrl-C]")
    w.set_defaults(func=_cmd_watch)
