"""``hil logs recover IN -o OUT``: a complete, indexed copy of whatever a killed run left.

The input is read with the streaming reader (:class:`logs.reader.LogFile`), which stops after
the last complete record, so a file whose writer was SIGKILLed mid-chunk gives back everything
up to its last closed chunk (the writer closes one at least every 0.5 s). Schemas, channels,
metadata and messages are copied in file order; a ``recovery`` metadata record says what the
source was and what was lost. On a complete input the output is an equivalent copy.
"""
from __future__ import annotations

import os
from pathlib import Path

from mcap.writer import CompressionType, Writer

from hil.errors import LogError
from logs.info import CycleTracker
from logs.progress import Progress
from logs.reader import LogFile, require_cycles
from logs.schema import META_RECOVERY, TOPIC_CYCLE
from logs.writer import CHUNK_SIZE


def check_output(dst: Path, src: Path, overwrite: bool = False) -> None:
    """Refuse an output that cannot be written, or whose writing would lose a recorded file."""
    if dst.exists():
        if dst.resolve() == src.resolve():
            raise LogError(f"{dst}: the output must not be the input file")
        if dst.is_dir():
            raise LogError(f"{dst}: is a folder; give the path of the .mcap file to write, e.g. "
                           f"{dst / (src.stem + '-recovered.mcap')}")
        if not overwrite:
            raise LogError(f"{dst}: already exists (nothing was written); give a new path, or --force "
                           "to replace it")
    parent = dst.parent
    if not parent.exists():
        raise LogError(f"{dst}: cannot write the output: the folder {parent} does not exist")
    if not parent.is_dir():
        raise LogError(f"{dst}: cannot write the output: {parent} is not a folder")
    if not os.access(parent, os.W_OK | os.X_OK):
        raise LogError(f"{dst}: cannot write the output: the folder {parent} is not writable")


class _Copy:
    """The output's writer and its ids for the input's schemas and channels (registered the
    first time each is needed, so the copy keeps the input's order)."""

    def __init__(self, w: Writer, log: LogFile):
        self.w, self.log = w, log
        self.schema_ids: dict[int, int] = {}
        self.channel_ids: dict[int, int] = {}

    def channel(self, cid: int, ch) -> int:
        out = self.channel_ids.get(cid)
        if out is None:
            sid = 0
            if ch.schema_id and ch.schema_id in self.log.schemas:
                if ch.schema_id not in self.schema_ids:
                    s = self.log.schemas[ch.schema_id]
                    self.schema_ids[ch.schema_id] = self.w.register_schema(s.name, s.encoding, s.data)
                sid = self.schema_ids[ch.schema_id]
            out = self.channel_ids[cid] = self.w.register_channel(ch.topic, ch.message_encoding, sid,
                                                                  dict(ch.metadata))
        return out


def recover(src, dst, progress: bool | None = None, overwrite: bool = False) -> dict:
    """Copy what ``src`` holds to ``dst`` (written as ``dst.part``, renamed when complete).
    An existing ``dst`` is refused unless ``overwrite``; the input is never the output."""
    src, dst = Path(src), Path(dst)
    log = LogFile(src)
    check_output(dst, log.path, overwrite)
    tmp = dst.with_name(dst.name + ".part")
    cycles = CycleTracker()
    counts: dict[str, int] = {}
    first_t = last_t = last_cycle_t = None
    bar = Progress(log.size, f"recover {src.name}", progress)
    try:
        with open(tmp, "wb") as f:
            w = Writer(f, chunk_size=CHUNK_SIZE, compression=CompressionType.ZSTD)
            w.start(profile="", library="hil-impedance (recovered)")
            copy = _Copy(w, log)
            meta_done = 0
            for ch, msg in log.messages(progress=bar.update):
                # Metadata and schemas seen so far go out before the messages that follow them.
                for name, data in log.metadata_records[meta_done:]:
                    w.add_metadata(name, data)
                meta_done = len(log.metadata_records)
                w.add_message(copy.channel(ch.id, ch), msg.log_time, msg.data, msg.publish_time, msg.sequence)
                counts[ch.topic] = counts.get(ch.topic, 0) + 1
                first_t = msg.log_time if first_t is None else min(first_t, msg.log_time)
                last_t = msg.log_time if last_t is None else max(last_t, msg.log_time)
                if ch.topic == TOPIC_CYCLE:
                    cycles.add(msg.sequence)
                    last_cycle_t = msg.log_time
            for name, data in log.metadata_records[meta_done:]:
                w.add_metadata(name, data)
            for cid, ch in sorted(log.channels.items()):  # (channels with no message left are kept too)
                copy.channel(cid, ch)
            require_cycles(log, cycles.count > 0)
            report = {
                "source": str(src),
                "output": str(dst),
                "source_complete": not log.truncated,
                "source_bytes": log.size,
                "complete_bytes": log.complete_bytes,
                "lost_bytes": log.lost_bytes,
                "recovered_cycles": cycles.count,
                "first_cycle": cycles.first,
                "last_cycle": cycles.max_seen,
                "cycle_gaps": cycles.gaps,
                "missing_cycles": cycles.missing,
                "recovered_messages": sum(counts.values()),
                "messages": counts,
                "duration_s": 0.0 if first_t is None else (last_t - first_t) / 1e9,
                "last_cycle_log_time_ns": last_cycle_t,
            }
            w.add_metadata(META_RECOVERY, {k: str(report[k]) for k in (
                "source", "source_complete", "source_bytes", "complete_bytes", "lost_bytes",
                "recovered_cycles", "first_cycle", "last_cycle", "missing_cycles")})
            w.finish()
        os.replace(tmp, dst)
    except OSError as exc:  # e.g. the disk filled up: the input is untouched
        tmp.unlink(missing_ok=True)
        where = f" ({exc.filename})" if exc.filename else ""
        raise LogError(f"{dst}: cannot write the output: {exc.strerror or exc}{where}; the input "
                       f"{src} is untouched") from None
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise
    finally:
        bar.close()
    return report


def format_recover(r: dict) -> str:
    src = "complete" if r["source_complete"] else f"truncated, {r['lost_bytes']} bytes unreadable at the end"
    return (f"{r['source']} ({src}) -> {r['output']}\n"
            f"  recovered {r['recovered_cycles']} cycles ({r['first_cycle']}..{r['last_cycle']}), "
            f"{r['missing_cycles']} missing in between, {r['recovered_messages']} messages, "
            f"{r['duration_s']:.3f} s")
