"""The JSON report ``hil bench`` builds: its schema, the rule that every figure is a finite number
or a null with a reason in ``errors``, the statistics the figures share, and the progress lines
on stderr while it runs."""
from __future__ import annotations

import math
import sys

import numpy as np

from hil.errors import HilError

SCHEMA = "hil-bench/1"
STALL_US = 200.0  # a wake-up later than this counts as a stall


def p50_p99_max(a, prefix: str = "") -> dict:
    """{prefix}p50_us, {prefix}p99_us and {prefix}max_us of the samples ``a`` [us]."""
    a = np.asarray(a, dtype=float)
    if a.size == 0:
        raise HilError(f"no samples for {prefix or 'a figure'}")
    return {f"{prefix}p50_us": float(np.percentile(a, 50)), f"{prefix}p99_us": float(np.percentile(a, 99)),
            f"{prefix}max_us": float(a.max())}


def medians(rounds: list[dict], keys: tuple[str, ...]) -> dict:
    """{key: the median of the rounds' values of key}: a target's verdict over its rounds."""
    return {k: float(np.median([x[k] for x in rounds])) for k in keys}


NOT_MEASURED = "not measured"  # a measurement or a reference failed: ``hil bench`` exits 1
NONE_MET = "none met the limit"  # measured, and no value qualified (e.g. no swept rate)


class Report(dict):
    """The JSON report. ``missing(path, reason)``: the figure at ``path`` is null, and why."""

    def __init__(self):
        super().__init__(errors=[])

    def missing(self, path: str, reason: str, kind: str = NOT_MEASURED) -> None:
        self["errors"].append({"figure": path, "kind": kind, "reason": reason})

    def not_measured(self) -> list[dict]:
        return [e for e in self["errors"] if e["kind"] == NOT_MEASURED]


def unexplained(report: dict) -> list[str]:
    """Paths of figures that are neither finite numbers nor nulls with a reason in ``errors``."""
    reasons = [e["figure"] for e in report.get("errors", [])]

    def explained(path: str) -> bool:
        return any(path == r or path.startswith(r + ".") or path.startswith(r + "[") for r in reasons)

    bad = []

    def walk(v, path: str) -> None:
        if isinstance(v, dict):
            for k, x in v.items():
                if path == "" and k == "errors":
                    continue
                walk(x, f"{path}.{k}" if path else str(k))
        elif isinstance(v, (list, tuple)):
            for i, x in enumerate(v):
                walk(x, f"{path}[{i}]")
        elif v is None:
            if not explained(path):
                bad.append(f"{path}: null without a reason")
        elif isinstance(v, float) and not math.isfinite(v):
            bad.append(f"{path}: {v}")

    walk(report, "")
    return bad


def progress(msg: str) -> None:
    """One line on stderr saying what the bench is measuring now."""
    print(f"hil bench: {msg}", file=sys.stderr, flush=True)
