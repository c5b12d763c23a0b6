"""``hil bench``: performance figures, each against a reference measured side by side in the same run.

This machine is shared and noisy, so no figure stands alone: wake-up lateness is compared with
``cyclictest`` (Debian ``rt-tests``) and two bare Python probes, the writer with the raw mcap
``Writer``, setpoint latency with raw Zenoh publish → subscriber, and the law with the bare
Pinocchio calls it makes (:mod:`hil.bench.law`). Everything runs in-process on loopback.

What is measured (``--quick``: 3 s a case, under a minute in all; full: 10 s a case, ~3.5 min):

- the loop at 1 kHz (in-process bus, lockstep embedded sim, F/T) for the 2-link, 3-link and 7-DOF
  models, with and without the recorder, and on CAN FD (fewer, packed frames);
- ``deadline_miss_fraction``: (overruns + skipped slots) / (cycles + skipped slots): the share of
  the schedule's slots whose torque frames did not leave within their period; its reference,
  ``deadline_miss_floor``: the misses of a loop with the same schedule and cycle p50 but no jitter
  of its own, on the stalls of the loop's CPU (``cpu_stalls``: every gap in a clock-reading spin
  at the loop's CPU and policy, measured for as long as a case runs); and each case's
  ``steal_ms``, the time the host took the loop's virtual CPU away during it;
- ``compute_p99_us``: the controller's own compute per cycle, i.e. the loop's compute (wake-up to
  the last torque frame) minus the embedded sim's turn (the ``sim`` phase), which a real arm does
  not cost; the sim phase and the whole cycle (``cycle_p99_us``) are given separately; its
  reference, ``paced_work``: fixed work of the same kind (the law, repeated to the 7-DOF compute
  p50) run once a period with the loop's wait, CPU and policy: the machine's p99 / p50 at this rate;
- wake-up lateness p50/p99/max; the references run at the same period, for as many periods, on
  the CPU the loop is pinned to, with the same scheduling policy and ``cpu_dma_latency`` request;
- the record hand-off (the ``record`` phase, after the torques are out); the loop's cost per cycle
  (compute without sim + hand-off) with the recorder and without;
- setpoint latency: a second process with its own Zenoh session publishes X0 steps at random
  times; a bus analyser (one more in-process bus on the loop's channel) stamps the first torque
  frame of the first cycle whose setpoint target took the step; against raw Zenoh: the same
  publisher, script, payloads and key to a session here polled in a spin on the loop's CPU (Zenoh's
  threads off it, as with the loop), half measured just before the loop's run and half just after;
- scaling: compute against DOF and frames per cycle; the highest rate of a short sweep that keeps
  ``deadline_miss_fraction`` <= 0.1 %;
- where the time goes: the per-phase split and a cProfile top-10 of the 7-DOF cycle;
- the operator side under a flood (``flood``): the 2-link loop as ``hil run`` runs it, quiet,
  and while another process (``hil.flood``) sends setpoints (every other one 60 kB) as fast as it
  can, alone and with commands; per cycle, the time in the operator's steps (commands, the
  setpoint polls, their records), inside the cycle and in the wait before it, and the loop's
  misses, skipped periods and longest gap beside the quiet run's;
- the live view's cost (``live``, :mod:`hil.bench.live`): the 7-DOF loop with the Foxglove live
  view off and on with a client in another process subscribed to its three topics; misses and
  compute p50/p99 of both (no target; needs the ``websockets`` package for the client).

Every figure is a finite number, or ``null`` with an entry in ``errors`` saying why: kind
``not measured`` (a reference or a measurement failed, e.g. cyclictest not installed) or ``none
met the limit`` (e.g. no swept rate kept misses <= 0.1 %). ``hil bench`` exits 1 when a figure
could not be measured, 0 otherwise; a missed target is a result (``targets[].pass`` false).

``--only SECTION[,SECTION]`` runs a part (``SECTIONS``: wake, loop, recording, setpoint,
scaling, law, profile, flood, vcan, live; recording, scaling and profile bring the loop cases with
them) and judges only the targets those sections measure. ``vcan`` (:mod:`hil.bench.vcan`)
measures the loop on a real SocketCAN vcan0 where one exists, and says so where none does; it
has no target.

Output: the markdown report on stdout (``--json``: the JSON instead); ``--out FILE.md`` writes
the markdown to FILE.md and the JSON beside it (FILE.json); ``--out FILE.json`` writes the JSON
only. ``docs/bench.md`` and ``docs/bench.json`` are made with ``hil bench --out docs/bench.md``.

The modules: ``plan`` (sections, ``--quick`` / ``--seconds``), ``run`` (the sections in order),
``report`` (the JSON report, a null's reason, shared statistics), ``machine``, ``configs`` (the
shipped configs, edited), ``cases`` (the loop's runs and figures), ``references`` (cyclictest,
the Python probes, paced work, the compute rounds), ``floor`` (the CPU's stalls and a jitter-free
loop on them), ``setpoint_latency`` and ``publisher`` (its Zenoh publisher process), ``scaling``,
``profile``, ``flood``, ``law`` (the laws against bare Pinocchio), ``targets``, ``markdown``,
``vcan`` (the vcan section) and ``instructions`` (``--instructions``, callgrind). This module
holds the command line only, and imports nothing heavy.
"""
from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from hil.bench.plan import SECTIONS, make_plan
from hil.errors import HilError


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--quick", action="store_true", help="a few seconds a case (under a minute in all)")
    p.add_argument("--json", action="store_true", help="print the JSON instead of the markdown report")
    p.add_argument("--out", metavar="FILE", help="FILE.md: write the markdown and FILE.json beside it; "
                   "FILE.json: the JSON only (docs: hil bench --out docs/bench.md)")
    p.add_argument("--seconds", type=float, default=None,
                   help="seconds per 1 kHz case (default 3 with --quick, 10 otherwise); scales the rest")
    p.add_argument("--instructions", action="store_true",
                   help="instead of times: instructions a warm cycle under valgrind's callgrind (7-DOF with "
                        "the recorder on and off, 2-link), each the difference of two runs "
                        "(hil/bench/instructions.py; ~6 min)")
    p.add_argument("--only", metavar="SECTION[,SECTION]", default=None,
                   help="run only these sections: " + ", ".join(SECTIONS) + " (recording, scaling and "
                   "profile run the loop cases too); only their targets are judged")


def _cmd(args) -> int:
    out = Path(args.out) if args.out else None
    if out is not None and out.suffix not in (".md", ".json"):
        raise HilError(f"--out {args.out}: give a .md file (markdown + JSON beside it) or a .json file")
    if args.instructions:
        if args.quick or args.seconds is not None or args.only is not None:
            raise HilError("--instructions counts instructions, not time: it takes no --quick, --seconds or --only")
        from hil.bench.instructions import main_instructions

        return main_instructions(out, args.json)
    plan = make_plan(args.quick, args.seconds, args.only)  # a bad --seconds or --only fails before any work
    command = " ".join(["hil bench"] + (["--quick"] if args.quick else [])
                       + ([f"--seconds {args.seconds:g}"] if args.seconds is not None else [])
                       + ([f"--only {','.join(plan.sections)}"] if args.only is not None else [])
                       + ([f"--out {args.out}"] if args.out else []))
    from hil.bench.markdown import markdown
    from hil.bench.run import run_bench

    report = run_bench(plan, command)
    text = json.dumps(report, indent=2, allow_nan=False) + "\n"
    if out is not None:
        out.parent.mkdir(parents=True, exist_ok=True)
        out.with_suffix(".json").write_text(text)
        if out.suffix == ".md":
            out.write_text(markdown(report) + "\n")
    print(text if args.json else markdown(report))
    return 1 if report.not_measured() else 0


def register(subparsers) -> None:
    """Add ``bench`` to ``hil``'s sub-parsers."""
    p = subparsers.add_parser("bench", help="performance figures against references measured in the same run",
                              description=__doc__.split("\n\n")[0])
    add_arguments(p)
    p.set_defaults(func=_cmd)


def main(argv=None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    p = argparse.ArgumentParser(prog="hil bench", description=__doc__.split("\n\n")[0])
    add_arguments(p)
    args = p.parse_args(argv)
    try:
        return _cmd(args)
    except HilError as exc:
        print(f"hil bench: error: {exc}", file=sys.stderr)
        return 2
