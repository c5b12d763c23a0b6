"""What ``hil bench`` runs and for how long: the models, the sections ``--only`` chooses from,
and the plan (each part's duration and sample counts) made from ``--quick`` and ``--seconds``.

Imports nothing heavy: ``hil bench --help`` lists SECTIONS from here.
"""
from __future__ import annotations

from dataclasses import dataclass

from hil.errors import HilError

MODELS = ("2-link", "3-link", "7-DOF")
TARGET_MODEL = "7-DOF"
# What ``--only`` selects. recording, scaling and profile are figures of the loop's cases, so
# choosing one of them runs the loop cases too; wake_p99's ratio needs both wake and loop.
SECTIONS = {
    "wake": "wake-up references: cyclictest and the Python sleep / sleep+spin probes",
    "loop": "the loop at 1 kHz, each model, recorder on and off, and CAN FD",
    "recording": "the recorder's cost, the writer against the raw mcap writer, the hand-off",
    "setpoint": "setpoint latency (publish -> first torque frame) and raw Zenoh publish -> subscriber",
    "scaling": "compute against DOF and frames, and the rate sweep",
    "law": "the law against bare Pinocchio",
    "profile": "phase split and cProfile of the 7-DOF cycle",
    "flood": "the operator side's share of a cycle under a flood of setpoints and commands, against a quiet run",
    "vcan": "the loop on a real SocketCAN vcan0 against hil sim in another process, and the bus's round trip "
            "(where vcan0 exists; reported, no target)",
    "live": "the 7-DOF loop with the Foxglove live view off and on with a subscribed client: misses and compute "
            "(reported, no target; needs the websockets package)",
    "drives": "the 7-DOF loop on hil-arm, MIT mode (DaMiao, four buses) and ODrive (three buses) in turn: compute "
              "p99 each against hil-arm's",
}
NEEDS_LOOP = ("recording", "scaling", "profile")


@dataclass(frozen=True)


class Plan:
    """How long each part runs."""

    mode: str  # "quick" or "full"
    seconds: float  # each 1 kHz loop case, cyclictest, each Python probe
    sweep_seconds: float  # each rate of the sweep
    sweep_models: tuple[str, ...]
    fd_models: tuple[str, ...]
    latency_samples: int  # setpoints published (and raw Zenoh samples)
    writer_cycles: int  # hil.bench.recording.bench_writer
    handoff_seconds: float  # hil.bench.recording.bench_handoff (synthetic records, live writer)
    law_repeats: int  # hil.bench.law.bench_laws
    profile_cycles: int  # cycles under cProfile
    compute_rounds: int  # the compute target's rounds (compute_rounds): the 7-DOF loop and its reference
    compute_round_seconds: float  # each half of a round
    setpoint_rounds: int  # the setpoint latency's rounds (setpoint_rounds), latency_samples shared out
    sections: tuple[str, ...] = tuple(SECTIONS)  # what runs (--only), in the order of SECTIONS


def parse_sections(only: str | None) -> tuple[str, ...]:
    """``--only a,b``: those sections, plus ``loop`` when one of NEEDS_LOOP is asked for."""
    if only is None:
        return tuple(SECTIONS)
    asked = [x.strip() for x in only.split(",") if x.strip()]
    unknown = [x for x in asked if x not in SECTIONS]
    if unknown or not asked:
        raise HilError(f"--only {only!r}: unknown section{'s' if len(unknown) > 1 else ''} "
                       f"{', '.join(repr(x) for x in unknown) or '(none given)'}; allowed are "
                       f"{', '.join(SECTIONS)} (comma-separated)")
    want = set(asked) | ({"loop"} if set(asked) & set(NEEDS_LOOP) else set())
    return tuple(x for x in SECTIONS if x in want)


def make_plan(quick: bool, seconds: float | None = None, only: str | None = None) -> Plan:
    s = (3.0 if quick else 10.0) if seconds is None else float(seconds)
    if not s > 0:
        raise HilError(f"--seconds must be > 0, got {seconds}")
    return Plan(
        mode="quick" if quick else "full", seconds=s,
        sweep_seconds=max(0.2, s / 3.0) if quick else max(0.2, 0.3 * s),
        sweep_models=(TARGET_MODEL,) if quick else MODELS,
        fd_models=(TARGET_MODEL,) if quick else MODELS,
        # full: 1500 setpoints (~22 s), so the p99 is the 15th-largest sample, not the 5th
        latency_samples=max(20, int(round((50 if quick else 150) * s))),
        writer_cycles=max(1000, int(1000 * s if quick else 2000 * s)),
        handoff_seconds=min(1.0, s),
        law_repeats=1000 if quick else 5000,
        profile_cycles=max(50, int(100 * s)),
        compute_rounds=3 if quick else 5,
        compute_round_seconds=max(0.2, s / 3.0) if quick else max(0.2, 0.4 * s),
        setpoint_rounds=2 if quick else 3,
        sections=parse_sections(only),
    )
