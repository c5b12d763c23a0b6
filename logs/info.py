"""``hil logs info FILE``: what a run's file holds, and what is missing from it.

Channels with message counts and time spans, the run's duration, cycle gaps (missing cycle
indices, as ranges), duplicated or out-of-order cycles, overruns, the cycles with each flag of
``fault_flags`` (latching faults apart from the torque and rate limiting the safety stage does
as a matter of course), and
the records the recorder dropped (its counts, recorded at close, and its warnings on /hil/log).
Works on a truncated file (a killed writer) too, and says so.
"""
from __future__ import annotations

import json
import re

import numpy as np

from hil.errors import LogError
from logs.progress import Progress
from logs.reader import LogFile, require_cycles
from logs.schema import (
    EVENT_RECORDS_DROPPED,
    LATCHING,
    META_RECORDER,
    META_SEGMENT,
    TOPIC_CYCLE,
    TOPIC_LOG,
    Fault,
    event_kind,
)

_FAULT_FLAGS = re.compile(rb'"fault_flags": (\d+)')


class CycleTracker:
    """Gaps, duplicates and order of cycle indices seen one by one."""

    def __init__(self):
        self.count = 0
        self.first = self.last = None
        self.max_seen = None
        self.gaps: list[list[int]] = []  # [first missing, last missing], inclusive
        self.duplicates = 0
        self.out_of_order = 0
        self._seen_below: set[int] | None = None

    def add(self, k: int) -> None:
        self.count += 1
        if self.first is None:
            self.first = self.max_seen = k
        elif k == self.max_seen + 1:
            self.max_seen = k
        elif k > self.max_seen + 1:
            self.gaps.append([self.max_seen + 1, k - 1])
            self.max_seen = k
        elif k == self.max_seen:
            self.duplicates += 1
        else:
            # Behind the newest: fills a gap (out of order) or repeats an old one.
            self.out_of_order += 1
            for g in self.gaps:
                if g[0] <= k <= g[1]:
                    self._fill(g, k)
                    break
            else:
                self.duplicates += 1
        self.last = k

    def _fill(self, g: list[int], k: int) -> None:
        i = self.gaps.index(g)
        parts = ([[g[0], k - 1]] if k > g[0] else []) + ([[k + 1, g[1]]] if k < g[1] else [])
        self.gaps[i:i + 1] = parts

    @property
    def missing(self) -> int:
        return sum(b - a + 1 for a, b in self.gaps)


def _flag(data: bytes, key: bytes) -> bool | None:
    """Fast path for the writer's own formatting; None when the record is formatted otherwise."""
    if key + b": true" in data:
        return True
    if key + b": false" in data:
        return False
    return None


class _Tally:
    """What ``info`` counts while it reads a log, message by message."""

    def __init__(self):
        self.per_topic: dict[int, dict] = {}
        self.cycles = CycleTracker()
        self.overruns = 0
        self.flag_bits: dict[int, int] = {}  # fault_flags value -> cycles with it
        self.recorder_warnings: list[str] = []
        self.input_counts = None  # the run's last input_counts event (hil.operator): what the network sent
        self.cycle_times: list[int] = []
        self.t_first = self.t_last = None

    def add(self, ch, msg) -> None:
        t = msg.log_time
        c = self.per_topic.get(ch.id)
        if c is None:
            c = self.per_topic[ch.id] = {"count": 0, "first_ns": t, "last_ns": t}
        c["count"] += 1
        c["first_ns"], c["last_ns"] = min(c["first_ns"], t), max(c["last_ns"], t)
        self.t_first = t if self.t_first is None else min(self.t_first, t)
        self.t_last = t if self.t_last is None else max(self.t_last, t)
        if ch.topic == TOPIC_CYCLE:
            self._cycle(msg)
        elif ch.topic == TOPIC_LOG:
            self._event(json.loads(msg.data))

    def _cycle(self, msg) -> None:
        """A cycle's number, overrun and fault flags, read without parsing the JSON when the
        writer's own layout allows (the flags' usual value, the overrun's literal)."""
        self.cycle_times.append(msg.log_time)
        over = _flag(msg.data, b'"overrun"')
        flags = 0 if b'"fault_flags": 0,' in msg.data else None
        if over is None:
            rec = json.loads(msg.data)
            over, flags = bool(rec.get("overrun")), int(rec.get("fault_flags") or 0)
            k = int(rec["cycle"])
        else:
            k = msg.sequence
            if flags is None:
                m = _FAULT_FLAGS.search(msg.data)
                flags = int(m.group(1)) if m else int(json.loads(msg.data).get("fault_flags") or 0)
        self.cycles.add(k)
        self.overruns += bool(over)
        if flags:
            self.flag_bits[flags] = self.flag_bits.get(flags, 0) + 1

    def _event(self, rec: dict) -> None:
        kind = event_kind(rec)
        if kind == EVENT_RECORDS_DROPPED:
            self.recorder_warnings.append(rec.get("message", ""))
        elif kind == "input_counts":
            try:
                self.input_counts = json.loads(rec.get("message", "").split(": ", 1)[1])
            except (IndexError, ValueError):
                self.input_counts = None  # (a damaged record: the counts are not shown)

    def channels(self, log) -> list[dict]:
        out = []
        for cid, ch in sorted(log.channels.items()):
            c = self.per_topic.get(cid, {"count": 0, "first_ns": None, "last_ns": None})
            schema = log.schemas.get(ch.schema_id)
            out.append({"topic": ch.topic, "id": cid, "schema": schema.name if schema else None,
                        "encoding": ch.message_encoding, "messages": c["count"],
                        "first_ns": c["first_ns"], "last_ns": c["last_ns"]})
        return out


def info(path, progress: bool | None = None) -> dict:
    log = LogFile(path)
    tally = _Tally()
    bar = Progress(log.size, f"info {log.path.name}", progress)
    try:
        for ch, msg in log.messages(progress=bar.update):
            tally.add(ch, msg)
    finally:
        bar.close()
    cycles, flag_bits, t_first, t_last = tally.cycles, tally.flag_bits, tally.t_first, tally.t_last
    require_cycles(log, cycles.count > 0)
    channels = tally.channels(log)
    period_ns, slips, skipped = _schedule(tally.cycle_times)
    rec_meta = log.metadata.get(META_RECORDER)
    duration = 0.0 if t_first is None else (t_last - t_first) / 1e9
    return {
        "path": str(log.path),
        "size_bytes": log.size,
        "complete": not log.truncated,
        "truncated": log.truncated,
        "lost_bytes": log.lost_bytes,
        "duration_s": duration,
        "start_ns": t_first,
        "end_ns": t_last,
        "channels": channels,
        "messages": sum(c["messages"] for c in channels),
        "cycles": cycles.count,
        "first_cycle": cycles.first,
        "last_cycle": cycles.max_seen,
        "cycle_rate_hz": (cycles.count - 1) / duration if duration > 0 and cycles.count > 1 else None,
        "cycle_gaps": cycles.gaps,
        "missing_cycles": cycles.missing,
        "duplicate_cycles": cycles.duplicates,
        "out_of_order_cycles": cycles.out_of_order,
        "overruns": tally.overruns,
        "period_ns": period_ns,
        "schedule_slips": slips,
        "skipped_periods": skipped,
        "longest_gap_ms": _longest_gap_ms(tally.cycle_times),
        # cycles with a latching fault's bit; per flag, the cycles with it (limiting included)
        "fault_cycles": sum(n for v, n in flag_bits.items() if any(v & f for f in LATCHING)),
        "flag_cycles": {f.name.lower(): sum(n for v, n in flag_bits.items() if v & f)
                        for f in Fault if f and any(v & f for v in flag_bits)},
        "dropped_records": None if rec_meta is None else int(rec_meta.get("dropped", 0)),
        "handed_records": None if rec_meta is None else int(rec_meta.get("handed", 0)),
        "recorder_warnings": tally.recorder_warnings,
        "input_counts": tally.input_counts if isinstance(tally.input_counts, dict) else None,
        "metadata": sorted({name for name, _ in log.metadata_records}),
        "segment": log.metadata.get(META_SEGMENT),
        "run": log.metadata.get("run"),
    }


def _longest_gap_ms(times: list[int]) -> float | None:
    """The longest time between two recorded cycles' starts [ms] (None: fewer than two)."""
    if len(times) < 2:
        return None
    return float(np.diff(np.asarray(times, dtype=np.int64)).max()) / 1e6


def _schedule(times: list[int]) -> tuple[int | None, int, int]:
    """(median cycle period [ns], places where the schedule jumped, periods skipped in all)."""
    if len(times) < 2:
        return None, 0, 0
    d = np.diff(np.asarray(times, dtype=np.int64))
    period = int(np.median(d))
    if period <= 0:
        return period, 0, 0
    jumps = d[d > 1.5 * period]
    return period, int(len(jumps)), int(np.round(jumps / period).sum() - len(jumps))


def format_info(r: dict) -> str:
    state = "complete" if r["complete"] else (f"TRUNCATED: the writer did not finish; {r['lost_bytes']} "
                                              "bytes after the last complete chunk are lost; "
                                              "`hil logs recover` writes a complete copy")
    lines = [f"{r['path']}: {r['size_bytes'] / 1e6:.2f} MB, {state}",
             f"  duration  {r['duration_s']:.3f} s, {r['messages']} messages"]
    gaps = r["cycle_gaps"]
    gap_text = "none" if not gaps else ", ".join(f"{a}" if a == b else f"{a}-{b}" for a, b in gaps[:10]) + \
        (f" (+{len(gaps) - 10} more)" if len(gaps) > 10 else "")
    rate = f"{r['cycle_rate_hz']:.1f} Hz" if r["cycle_rate_hz"] else "-"
    lines += [
        f"  cycles    {r['cycles']} ({r['first_cycle']}..{r['last_cycle']}), {rate}" if r["cycles"] else
        "  cycles    none recorded (the /hil/cycle channel has no messages)",
        f"  gaps      {gap_text} ({r['missing_cycles']} missing), {r['duplicate_cycles']} duplicated, "
        f"{r['out_of_order_cycles']} out of order",
        f"  overruns  {r['overruns']}; schedule slipped {r['schedule_slips']} times ({r['skipped_periods']} "
        "periods skipped" + ("" if r.get("longest_gap_ms") is None else f", longest gap {r['longest_gap_ms']:.1f} ms")
        + (f", {r['flag_cycles']['schedule_slip']} cycles with the schedule_slip fault"
           if r["flag_cycles"].get("schedule_slip") else "") + ")",
        f"  faults    {r['fault_cycles']} cycles with a latching fault; flags: "
        + (", ".join(f"{k} {v}" for k, v in r["flag_cycles"].items()) or "none"),
        "  dropped   " + ("not recorded (the run did not close its recorder)" if r["dropped_records"] is None
                          else f"{r['dropped_records']} of {r['handed_records'] + r['dropped_records']} records"),
    ]
    ic = r.get("input_counts")
    if ic:
        lines.append("  input     setpoints " + ", ".join(f"{ic.get('setpoints_' + k, 0)} {k}" for k in
                                                         ("accepted", "rejected", "superseded"))
                     + f"; commands {ic.get('commands_run', 0)} run, {ic.get('commands_refused', 0)} refused")
    for w in r["recorder_warnings"][:5]:
        lines.append(f"            {w}")
    if r["segment"]:
        s = r["segment"]
        lines.append(f"  segment   {s.get('index')} (previous: {s.get('previous') or '-'})")
    lines.append(f"  {'channel':<20}{'schema':<22}{'messages':>10}")
    for c in r["channels"]:
        lines.append(f"  {c['topic']:<20}{str(c['schema']):<22}{c['messages']:>10}")
    lines.append("  metadata  " + ", ".join(r["metadata"]))
    return "\n".join(lines)


def check_hil_log(path) -> None:
    """Raise LogError unless ``path`` is an MCAP file with a /hil/cycle channel (cheap check)."""
    log = LogFile(path)
    for ch, _msg in log.messages(topics=[TOPIC_CYCLE]):
        return
    require_cycles(log, False)
    raise LogError(f"{log.path}: the {TOPIC_CYCLE} channel has no messages")
