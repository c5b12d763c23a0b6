"""Reading a run's MCAP file: its config, its cycle records, its setpoints and frames.

Every read goes through :class:`LogFile`, one streaming pass in file order with mcap's
:class:`~mcap.stream_reader.StreamReader`. It never needs the summary at the end of the file,
so the same code reads a complete file and one whose writer was killed (no footer, a torn last
chunk): before reading, the file's top-level records are walked by their length fields and the
stream is cut after the last complete one. Whatever follows (the chunk that was being written)
is reported as lost (``LogFile.truncated``, ``lost_bytes``), never half-decoded.

Errors are :class:`~hil.errors.LogError` and name the file and what was expected.
"""
from __future__ import annotations

import io
import json
import struct
from pathlib import Path
from typing import Callable, Iterable, Iterator, NamedTuple

from mcap.exceptions import EndOfFile, McapError
from mcap.records import Channel, Message, Metadata, Schema
from mcap.stream_reader import StreamReader

from hil.errors import LogError
from logs.schema import CONFIG_RECORD_FORMAT, TOPIC_CAN, TOPIC_CONFIG, TOPIC_CYCLE, frames_of

try:
    from zstandard import ZstdError
except ImportError:  # pragma: no cover - mcap's zstd support needs it
    ZstdError = McapError

_DECODE_ERRORS = (McapError, ValueError, struct.error, EOFError, ZstdError)
MCAP_MAGIC = b"\x89MCAP0\r\n"
OP_FOOTER = 0x02
_RECORD_PREFIX = struct.Struct("<BQ")


class _Limited(io.RawIOBase):
    """A read-only view of the first ``limit`` bytes of a file, counting what was read."""

    def __init__(self, f, limit: int, on_read: Callable[[int], None] | None = None):
        self.f, self.remaining, self.on_read = f, limit, on_read

    def readable(self) -> bool:
        return True

    def read(self, size: int = -1) -> bytes:
        """At most ``size`` bytes, never more than are left. (RawIOBase.read would first make a
        buffer of ``size`` bytes: a damaged record length of 2^31 asked the reader for 2 GB, a
        MemoryError where memory was short, the fuzz test found, instead of a LogError.)"""
        n = self.remaining if size is None or size < 0 else min(size, self.remaining)
        if n <= 0:
            return b""
        data = self.f.read(n)
        self.remaining -= len(data)
        if self.on_read is not None:
            self.on_read(len(data))
        return data

    def readinto(self, b) -> int:
        n = min(len(b), self.remaining)
        if n <= 0:
            return 0
        data = self.f.read(n)
        b[:len(data)] = data
        self.remaining -= len(data)
        if self.on_read is not None:
            self.on_read(len(data))
        return len(data)


def complete_prefix(f, size: int) -> tuple[int, bool]:
    """(end of the last complete top-level record, whether a footer was reached)."""
    f.seek(len(MCAP_MAGIC))
    off = len(MCAP_MAGIC)
    while off + _RECORD_PREFIX.size <= size:
        f.seek(off)
        opcode, length = _RECORD_PREFIX.unpack(f.read(_RECORD_PREFIX.size))
        end = off + _RECORD_PREFIX.size + length
        if end > size:
            break
        off = end
        if opcode == OP_FOOTER:
            if size - off >= len(MCAP_MAGIC):
                f.seek(off)
                if f.read(len(MCAP_MAGIC)) == MCAP_MAGIC:
                    return off + len(MCAP_MAGIC), True
            break
    return off, False


def check_file(path: str | Path) -> Path:
    """The path, if it is a readable file that starts with the MCAP magic."""
    p = Path(path)
    if not p.exists():
        raise LogError(f"{p}: no such file")
    if not p.is_file():
        raise LogError(f"{p}: not a file (expected an .mcap log written by hil)")
    try:
        with p.open("rb") as f:
            head = f.read(len(MCAP_MAGIC))
    except OSError as exc:
        raise LogError(f"{p}: cannot read ({exc.strerror})") from exc
    if head != MCAP_MAGIC:
        raise LogError(f"{p}: not an MCAP file (expected the MCAP magic bytes at the start, "
                       f"found {head[:8]!r})")
    return p


class LogFile:
    """One streaming pass over an MCAP file; ``messages()`` may be called once per instance.

    After (or during) the pass: ``schemas``, ``channels`` (id → record), ``metadata``
    (name → dict; a name recorded twice keeps the first, all are in ``metadata_records``),
    ``truncated`` (no footer: the writer did not finish), ``lost_bytes`` (after the last
    complete record), ``size``.
    """

    def __init__(self, path: str | Path, validate_crcs: bool = True):
        self.path = check_file(path)
        self.size = self.path.stat().st_size
        self.validate_crcs = validate_crcs
        self.schemas: dict[int, Schema] = {}
        self.channels: dict[int, Channel] = {}
        self.metadata: dict[str, dict] = {}
        self.metadata_records: list[tuple[str, dict]] = []
        self.truncated = False
        self.lost_bytes = 0
        self.complete_bytes = 0
        self._spent = False

    def messages(self, topics: Iterable[str] | None = None,
                 progress: Callable[[int], None] | None = None) -> Iterator[tuple[Channel, Message]]:
        """(channel, message) in file order; ``topics`` filters; ``progress(bytes)`` as it reads."""
        if self._spent:
            raise LogError(f"{self.path}: a LogFile reads once; open it again")
        self._spent = True
        wanted = None if topics is None else set(topics)
        with self.path.open("rb") as f:
            end, footer = complete_prefix(f, self.size)
            self.complete_bytes, self.truncated = end, not footer
            self.lost_bytes = self.size - end
            f.seek(0)
            reader = StreamReader(_Limited(f, end, progress), validate_crcs=self.validate_crcs)
            try:
                for record in self._records(reader, footer):
                    if isinstance(record, Message):
                        ch = self.channels.get(record.channel_id)
                        if ch is None:
                            raise LogError(f"{self.path}: message on unknown channel id "
                                           f"{record.channel_id} (corrupt file)")
                        if wanted is None or ch.topic in wanted:
                            yield ch, record
                    elif isinstance(record, Channel):
                        self.channels.setdefault(record.id, record)
                    elif isinstance(record, Schema):
                        self.schemas.setdefault(record.id, record)
                    elif isinstance(record, Metadata):
                        data = dict(record.metadata)
                        self.metadata_records.append((record.name, data))
                        self.metadata.setdefault(record.name, data)
            except LogError:
                raise
            except _DECODE_ERRORS as exc:
                raise LogError(f"{self.path}: not a readable MCAP file ({type(exc).__name__}: {exc})") from exc

    def read_metadata(self) -> dict[str, dict]:
        """Only the metadata records (top-level; chunks are skipped, not decompressed)."""
        with self.path.open("rb") as f:
            end, footer = complete_prefix(f, self.size)
            f.seek(0)
            reader = StreamReader(_Limited(f, end), emit_chunks=True)
            try:
                for record in self._records(reader, footer):
                    if isinstance(record, Metadata):
                        data = dict(record.metadata)
                        self.metadata_records.append((record.name, data))
                        self.metadata.setdefault(record.name, data)
            except _DECODE_ERRORS as exc:
                raise LogError(f"{self.path}: not a readable MCAP file ({type(exc).__name__}: {exc})") from exc
        return self.metadata

    def _records(self, reader: StreamReader, footer: bool):
        it = reader.records
        while True:
            try:
                record = next(it)
            except StopIteration:
                return
            except EndOfFile:
                # Without a footer the stream ends exactly after the last complete record:
                # running out of bytes there is the expected end.
                if not footer:
                    return
                raise
            yield record

    def topics(self) -> dict[str, Channel]:
        return {c.topic: c for c in self.channels.values()}


def open_log(path: str | Path) -> LogFile:
    return LogFile(path)


def require_cycles(log: LogFile, seen_cycle: bool) -> None:
    """Raise the standard error when a file has no /hil/cycle channel."""
    if not seen_cycle and TOPIC_CYCLE not in log.topics():
        found = sorted(log.topics()) or ["none"]
        raise LogError(f"{log.path}: no {TOPIC_CYCLE} channel (expected a run log written by hil; "
                       f"channels found: {', '.join(found)})")


def read_metadata(path: str | Path) -> dict[str, dict]:
    return LogFile(path).read_metadata()


class RecordedConfig(NamedTuple):
    """A config a log recorded: its TOML (what hil.config.parse_config reads back) and the facts
    its readers need without the parser. ``effective``: the TOML is the config the loop ran
    (hil.config.Config.to_toml); False for a log recorded before that, whose TOML is the config
    file's original text (the same config unless the service changed it in memory, which the
    controller's replay never depended on: the demo's sim settings)."""

    toml: str
    robot: str | None
    rate_hz: float | None
    embedded: bool
    from_cycle: int = 0
    effective: bool = True


def _config_of_text(text: str) -> RecordedConfig:
    """The facts of a log recorded before the effective config: read from its original TOML
    text, the one place in ``logs`` that reads a config's TOML."""
    import tomllib

    try:
        raw = tomllib.loads(text)
    except tomllib.TOMLDecodeError:
        raw = {}
    section = lambda name: raw.get(name) if isinstance(raw.get(name), dict) else {}  # noqa: E731
    name = section("robot").get("name")
    rate = section("loop").get("rate_hz")
    return RecordedConfig(text, name if isinstance(name, str) else None,
                          float(rate) if isinstance(rate, (int, float)) and not isinstance(rate, bool)
                          and rate > 0 else None,
                          section("sim").get("embedded") is True, 0, False)


def _config_of_record(rec: dict, where: str) -> RecordedConfig:
    """A config record (logs.schema.CONFIG_SCHEMA): a /hil/config message's JSON, or the "config"
    metadata, whose values are JSON text (logs.writer.config_metadata)."""
    try:
        if rec.get("format") is None:
            return _config_of_text(rec["toml"])
        if rec["format"] != CONFIG_RECORD_FORMAT:
            raise LogError(f"{where}: config record format {rec['format']!r}; this version reads "
                           f"{CONFIG_RECORD_FORMAT!r} (and the original TOML of older logs)")
        value = lambda key: rec[key] if not isinstance(rec[key], str) else json.loads(rec[key])  # noqa: E731
        robot, rate, embedded, from_cycle = rec["robot"], value("rate_hz"), value("embedded"), value("from_cycle")
        if not (isinstance(robot, str) and isinstance(rate, (int, float)) and isinstance(embedded, bool)
                and isinstance(from_cycle, int)):
            raise ValueError("a field of the wrong type")
        return RecordedConfig(rec["toml"], robot, float(rate), embedded, from_cycle, True)
    except (KeyError, ValueError, TypeError) as exc:
        raise LogError(f"{where}: the recorded config is malformed ({type(exc).__name__}: {exc})") from None


def config_of_metadata(meta: dict[str, dict], where: str = "log") -> RecordedConfig:
    """The config in force at a file's first cycle, from its metadata (``LogFile.metadata``)."""
    if "config" not in meta or "toml" not in meta["config"]:
        raise LogError(f"{where}: no 'config' metadata (expected a run log written by hil)")
    return _config_of_record(meta["config"], where)


def recorded_config(path: str | Path) -> RecordedConfig:
    """The config in force at the file's first cycle (its "config" metadata)."""
    return config_of_metadata(read_metadata(path), str(path))


def config_changes(path: str | Path) -> list[RecordedConfig]:
    """The configs a reload put in force during the file (/hil/config), in order."""
    return [_config_of_record(json.loads(msg.data), f"{path} ({TOPIC_CONFIG})")
            for _ch, msg in LogFile(path).messages(topics=[TOPIC_CONFIG])]


def iter_messages(path: str | Path, topic: str) -> Iterator[tuple[int, dict]]:
    """(log_time ns, decoded JSON) for each message on ``topic``, in file (= recording) order."""
    log = LogFile(path)
    for _ch, msg in log.messages(topics=[topic]):
        yield msg.log_time, json.loads(msg.data)


def iter_frames(path: str | Path) -> Iterator[tuple[int, dict]]:
    """(t_ns, frame) for every CAN frame on /hil/can, in recording order (the frames of a cycle
    are one message; see logs.schema.frames_of)."""
    for _t, rec in iter_messages(path, TOPIC_CAN):
        for f in frames_of(rec):
            yield f["t_ns"], f


def iter_cycles(path: str | Path, progress: Callable[[int], None] | None = None) -> Iterator[dict]:
    """Every /hil/cycle record; LogError if the file has none of that channel."""
    log = LogFile(path)
    seen = False
    for _ch, msg in log.messages(topics=[TOPIC_CYCLE], progress=progress):
        seen = True
        yield json.loads(msg.data)
    require_cycles(log, seen)


def iter_cycles_and_configs(path: str | Path, progress: Callable[[int], None] | None = None
                            ) -> Iterator[dict | RecordedConfig]:
    """Every /hil/cycle record (a dict) and every config a reload put in force (a
    :class:`RecordedConfig`, before the first cycle it applies to), in file order; LogError if
    the file has no /hil/cycle channel."""
    log = LogFile(path)
    seen = False
    for ch, msg in log.messages(topics=[TOPIC_CYCLE, TOPIC_CONFIG], progress=progress):
        if ch.topic == TOPIC_CYCLE:
            seen = True
            yield json.loads(msg.data)
        else:
            yield _config_of_record(json.loads(msg.data), f"{path} ({TOPIC_CONFIG})")
    require_cycles(log, seen)
