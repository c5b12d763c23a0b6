"""Reading a run's MCAP file: its config, its cycle records, its setpoints and frames."""
from __future__ import annotations

import json
from pathlib import Path
from typing import Iterator

from mcap.exceptions import McapError
from mcap.reader import make_reader

from hil.errors import LogError
from logs.schema import TOPIC_CYCLE


def _open(path: str | Path):
    p = Path(path)
    if not p.is_file():
        raise LogError(f"{p}: no such file")
    return p.open("rb")


def read_metadata(path: str | Path) -> dict[str, dict]:
    with _open(path) as f:
        try:
            return {m.name: dict(m.metadata) for m in make_reader(f).iter_metadata()}
        except (McapError, ValueError, EOFError) as exc:
            raise LogError(f"{path}: not a readable MCAP file ({exc})") from exc


def config_text(path: str | Path) -> str:
    meta = read_metadata(path)
    if "config" not in meta or "toml" not in meta["config"]:
        raise LogError(f"{path}: no 'config' metadata; was it written by hil?")
    return meta["config"]["toml"]


def iter_messages(path: str | Path, topic: str) -> Iterator[tuple[int, dict]]:
    """(log_time ns, decoded JSON) for each message on ``topic``, in log-time order."""
    with _open(path) as f:
        try:
            reader = make_reader(f)
            for _schema, _channel, message in reader.iter_messages(topics=[topic]):
                yield message.log_time, json.loads(message.data)
        except (McapError, ValueError, EOFError) as exc:
            raise LogError(f"{path}: cannot read {topic} ({exc})") from exc


def iter_cycles(path: str | Path) -> Iterator[dict]:
    for _t, rec in iter_messages(path, TOPIC_CYCLE):
        yield rec
