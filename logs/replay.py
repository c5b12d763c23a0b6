"""``hil replay``'s input: the files of one run, checked before any replay mode reads them.

A run is one file, or the segments of one rotated run in order (:func:`check_one_run`). The
replay modes themselves: ``--csv`` and ``--plot`` in :mod:`logs.export`, ``--to-can`` in
:mod:`logs.player`; ``--verify`` and ``--to-zenoh`` run the service's own code (its controller,
its Zenoh keys), so they live with the service, in :mod:`hil.replay`.
"""
from __future__ import annotations

from pathlib import Path

from hil.errors import LogError
from logs.reader import LogFile
from logs.schema import META_SEGMENT


def as_paths(paths) -> list[Path]:
    """The file(s) given, one path or several, as a list of Paths."""
    return [Path(paths)] if isinstance(paths, (str, Path)) else [Path(p) for p in paths]


def _run_label(run: dict | None) -> str:
    """'started 2026-12-13 15:50:33 on vm' from a file's ``run`` metadata."""
    if not run:
        return "no 'run' metadata"
    parts = []
    try:
        from datetime import datetime

        start = datetime.fromtimestamp(int(run["started_unix_ns"]) / 1e9)
        parts.append(f"started {start:%Y-%m-%d %H:%M:%S}.{start.microsecond // 1000:03d}")
    except (KeyError, ValueError, OverflowError, OSError):
        pass
    if run.get("host"):
        parts.append(f"on {run['host']}")
    if run.get("synthetic"):
        parts.append(f"synthetic ({run['synthetic']})")
    return " ".join(parts) or "run " + ", ".join(f"{k}={v}" for k, v in sorted(run.items()))


def check_one_run(paths) -> list[Path]:
    """The files, if they are one run: a single file, or segments of one rotated run, in order.

    Every file of a run carries the same ``run`` metadata (versions, host, start time) and, when
    the run was rotated, a ``segment`` record (index from 1, the previous file's name). Refused
    with a :class:`LogError` naming the files: a file given twice, files of different runs, two
    whole (unrotated) files of one run, segments out of order or with segments missing between.
    A run may start at a later segment (verify then starts mid-run, see :func:`verify`).
    """
    paths = as_paths(paths)
    if len(paths) <= 1:
        return paths
    seen: dict[Path, Path] = {}
    for p in paths:
        key = p.resolve()
        if key in seen:
            raise LogError(f"{p}: given twice" + ("" if str(seen[key]) == str(p) else f" (also as {seen[key]})")
                           + "; give each file of the run once, in order")
        seen[key] = p
    metas = [LogFile(p).read_metadata() for p in paths]
    runs = [m.get("run") for m in metas]
    for p, run in zip(paths, runs):
        if not run:
            raise LogError(f"{p}: no 'run' metadata, so it cannot be told whether it belongs to the same run "
                           f"as {paths[0] if p != paths[0] else paths[1]}; replay it on its own")
    for p, run in zip(paths[1:], runs[1:]):
        if run != runs[0]:
            raise LogError(
                f"{paths[0]} ({_run_label(runs[0])}) and {p} ({_run_label(run)}) are from different runs: "
                "replay takes one run, a single file or the files of one rotated run in order "
                "(run-0001.mcap, run-0002.mcap...); replay each run on its own")
    segs = [m.get(META_SEGMENT) for m in metas]
    for p, seg in zip(paths, segs):
        if not seg:
            raise LogError(f"{p} holds a whole run (it has no 'segment' record: the run was not rotated), "
                           f"and {len(paths) - 1} other file(s) of the same run were given; give one file")
    try:
        index = [int(seg["index"]) for seg in segs]
    except (KeyError, ValueError) as exc:
        raise LogError(f"{paths[0]}..{paths[-1]}: a 'segment' record without a valid index ({exc})") from None
    for i in range(1, len(paths)):
        a, b = index[i - 1], index[i]
        if b == a:
            raise LogError(f"{paths[i - 1]} and {paths[i]} are both segment {a} of the run "
                           "(a copy, e.g. a recovered one?); give each segment once")
        if b < a:
            order = [str(p) for _, p in sorted(zip(index, paths))]
            raise LogError(f"segments out of order: {paths[i - 1]} is segment {a} but comes before "
                           f"{paths[i]} (segment {b}); give them in order: {' '.join(order)}")
        if b > a + 1:
            missing = ", ".join(str(k) for k in range(a + 1, b))
            raise LogError(f"segment{'s' if b > a + 2 else ''} {missing} of the run missing between "
                           f"{paths[i - 1]} (segment {a}) and {paths[i]} (segment {b}); "
                           "give every segment, in order")
    return paths
