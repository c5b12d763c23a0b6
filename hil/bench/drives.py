"""The 7-DOF loop on each drive protocol in one run: hil-arm (one bus, SYNC-driven, the Panda of
``panda-embedded.toml``), MIT mode (DaMiao motors over four buses, ``damiao-7dof-embedded.toml``)
and ODrive (three buses, ``odrive-7dof-embedded.toml``), the same arm, law and gains. Each is run
``rounds`` times, the protocols in turn and their order turned each round (so that a change of
the machine's load falls on every protocol alike); the figure of each is the median over its
rounds of the cycle's compute p99 without the embedded twins' share (their turn is the ``sim``
phase, as the hil-arm sim target's is), and the target reads MIT's and ODrive's against
hil-arm's from the same run: at most 1.3 times."""
from __future__ import annotations

import dataclasses
import statistics
from pathlib import Path

from hil.bench.cases import run_case
from hil.errors import HilError

DRIVE_CASES = {"hil-arm": "panda-embedded.toml", "mit": "damiao-7dof-embedded.toml",
               "odrive": "odrive-7dof-embedded.toml"}
RATIO_LIMIT = 1.3


def drive_config(protocol: str):
    """The shipped 7-DOF config of ``protocol`` on a free loopback port and private channels."""
    from hil.config import shipped_config
    from hil.zenoh_io import free_tcp_port

    if protocol not in DRIVE_CASES:
        raise HilError(f"unknown drive protocol {protocol!r}; one of {', '.join(DRIVE_CASES)}")
    cfg = shipped_config(DRIVE_CASES[protocol])
    port = free_tcp_port()
    return dataclasses.replace(
        cfg, zenoh=dataclasses.replace(cfg.zenoh, listen=(f"tcp/127.0.0.1:{port}",)),
        bus=dataclasses.replace(cfg.bus, channel=f"bench-{port}"),
        joints=tuple(dataclasses.replace(j, channel=f"bench-{port}-{j.channel}") for j in cfg.joints))


def drives_section(rounds: int, seconds: float, tmp: Path, progress=lambda text: None) -> dict:
    """Every protocol's 7-DOF case ``rounds`` times (module doc): per protocol its rounds'
    figures, the median compute p99 and its ratio to hil-arm's."""
    order = list(DRIVE_CASES)
    runs: dict[str, list[dict]] = {p: [] for p in order}
    for r in range(rounds):
        turn = order[r % len(order):] + order[:r % len(order)]
        for protocol in turn:
            progress(f"drives: round {r + 1} of {rounds}, 7-DOF on {protocol} ({seconds:g} s)")
            fig = run_case(f"7-DOF {protocol}", drive_config(protocol), seconds, tmp, record=True)
            runs[protocol].append(fig)
    out = {"rounds": rounds, "seconds": seconds, "limit_ratio": RATIO_LIMIT, "protocols": {}}
    for protocol, figs in runs.items():
        p99 = statistics.median(f["compute_p99_us"] for f in figs)
        out["protocols"][protocol] = {
            "config": DRIVE_CASES[protocol], "buses": figs[0]["buses"],
            "compute_p99_us": p99, "compute_p50_us": statistics.median(f["compute_p50_us"] for f in figs),
            "sim_p50_us": statistics.median(f["sim_p50_us"] for f in figs),
            "deadline_miss_fraction": statistics.median(f["deadline_miss_fraction"] for f in figs),
            "frames_per_cycle": figs[0]["frames_per_cycle"],
            "rounds_compute_p99_us": [f["compute_p99_us"] for f in figs],
        }
    ref = out["protocols"]["hil-arm"]["compute_p99_us"]
    for protocol, row in out["protocols"].items():
        row["ratio_to_hil_arm"] = row["compute_p99_us"] / ref if ref > 0 else None
    others = [row["ratio_to_hil_arm"] for p, row in out["protocols"].items() if p != "hil-arm"]
    out["worst_ratio"] = max(others) if None not in others else None
    return out
