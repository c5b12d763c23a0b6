"""``hil bench --only live``: what the Foxglove live view ([live] foxglove, hil.live) costs the
loop. The 7-DOF loop at 1 kHz with the recorder, as ``hil run`` runs it, twice in the same bench
run: the live view off, then on with a client subscribed to /hil/cycle, /hil/log and /hil/state
(a Foxglove-protocol client in another process, ``python -m hil.bench.live client URL``, as the
Foxglove app is another process; it reads and counts every message). For both: the deadline
misses and skipped periods, the compute time (without the sim) p50/p99 and the whole cycle's;
for the live run also the server's counts (LiveServer.stats) and the client's.

The client needs the ``websockets`` package (a test dependency); without it the section is
refused (BenchUnavailable naming the package), never run without a client.
"""
from __future__ import annotations

import dataclasses
import importlib.util
import json
import os
import subprocess
import sys
import time
from pathlib import Path

from hil.bench.configs import model_config
from hil.bench.plan import TARGET_MODEL
from hil.errors import BenchUnavailable, HilError

SUBPROTOCOLS = ["foxglove.sdk.v1", "foxglove.websocket.v1"]  # what the Foxglove app offers
TOPICS = ("/hil/cycle", "/hil/log", "/hil/state")
SUBSCRIBE_TIMEOUT_S = 20.0  # the client process's start, its handshake and its subscriptions
FIGURES = ("cycles", "deadline_misses", "skipped_periods", "deadline_miss_fraction", "compute_p50_us",
           "compute_p99_us", "cycle_p50_us", "cycle_p99_us", "record_handoff_p50_us", "record_handoff_p99_us")


def require_client() -> None:
    if importlib.util.find_spec("websockets") is None:
        raise BenchUnavailable("the live section's Foxglove client needs the Python package websockets (a test "
                               "dependency: pip install -e '.[test]'); not installed here")


def live_section(seconds: float, tmp: Path, model: str = TARGET_MODEL) -> dict:
    """The loop of ``model`` for ``seconds``, the live view off and then on with a subscribed
    client: {"model", "off": figures, "on": figures + "server" and "client" counts}."""
    require_client()
    base = model_config(model)
    off = _run(model, base, seconds, tmp)
    on_cfg = dataclasses.replace(base, live=dataclasses.replace(base.live, foxglove="127.0.0.1:0"))
    on = _run(model, on_cfg, seconds, tmp)
    return {"model": model, "seconds": seconds, "rate_hz": base.loop.rate_hz,
            "cycle_rate_hz": on_cfg.live.cycle_rate_hz, "state_rate_hz": on_cfg.live.state_rate_hz,
            "off": off, "on": on}


def _run(model: str, cfg, seconds: float, tmp: Path) -> dict:
    from hil.bench.cases import loop_figures
    from hil.service import Service

    path = tmp / f"live-{model}-{'on' if cfg.live.foxglove else 'off'}.mcap"
    cpus = os.sched_getaffinity(0)
    client = None
    service = Service(cfg, path)
    try:
        if service.live is not None:
            # the client connects and subscribes before the drives are enabled (their watchdog
            # would not wait for a process to start)
            client = subprocess.Popen([sys.executable, "-m", "hil.bench.live", "client", service.live.url],
                                      stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
            _wait_watched(service.live, client)
        service.loop.startup()
        summary = service.loop.run(seconds)
        service.loop.shutdown()
    finally:
        os.sched_setaffinity(0, cpus)  # the loop pinned this thread; rt.restore() leaves that
        service.close()  # (the live server stops: the client sees its connection close)
        if client is not None and client.poll() is None:
            try:
                client.wait(timeout=SUBSCRIBE_TIMEOUT_S)
            except subprocess.TimeoutExpired:
                client.kill()
    for f in service.writer_counts.get("files", [path]):
        Path(f).unlink(missing_ok=True)
    fig = loop_figures(model, cfg, service.loop, summary, True, service.writer_counts)
    out = {k: fig[k] for k in FIGURES}
    if service.live is not None:
        out["server"] = {k: v for k, v in service.live.stats().items() if isinstance(v, (int, float))}
        out["client"] = _client_counts(client)
    return out


def _wait_watched(live, client: subprocess.Popen) -> None:
    end = time.monotonic() + SUBSCRIBE_TIMEOUT_S
    while not all(live.watched().values()):
        if client.poll() is not None:
            raise BenchUnavailable(f"the live section's client exited {client.returncode} before it subscribed: "
                                   f"{client.stderr.read().strip()[-300:]}")
        if time.monotonic() > end:
            client.kill()
            raise BenchUnavailable(f"the live section's client did not subscribe within {SUBSCRIBE_TIMEOUT_S:g} s")
        time.sleep(0.01)


def _client_counts(client: subprocess.Popen) -> dict:
    out, err = client.communicate()
    if client.returncode != 0:
        raise HilError(f"the live section's client exited {client.returncode}: {err.strip()[-300:]}")
    return json.loads(out)


def client(url: str) -> int:
    """The other side: connect to ``url`` as the Foxglove app does, subscribe to TOPICS, read
    every message until the server closes; print {topic: messages} as JSON."""
    from websockets.exceptions import ConnectionClosed
    from websockets.sync.client import connect

    counts = dict.fromkeys(TOPICS, 0)
    with connect(url, subprotocols=SUBPROTOCOLS, open_timeout=SUBSCRIBE_TIMEOUT_S, close_timeout=0.5,
                 max_size=None) as ws:
        channels: dict[str, int] = {}
        while len(channels) < len(TOPICS):
            msg = ws.recv(timeout=SUBSCRIBE_TIMEOUT_S)
            if isinstance(msg, str):
                m = json.loads(msg)
                if m.get("op") == "advertise":
                    channels.update({c["topic"]: c["id"] for c in m["channels"] if c["topic"] in TOPICS})
        subs = {i + 1: topic for i, topic in enumerate(TOPICS)}
        ws.send(json.dumps({"op": "subscribe", "subscriptions": [{"id": sid, "channelId": channels[topic]}
                                                                 for sid, topic in subs.items()]}))
        try:
            while True:
                msg = ws.recv()
                if isinstance(msg, bytes) and msg[:1] == b"\x01":  # messageData: opcode, subscription id
                    counts[subs[int.from_bytes(msg[1:5], "little")]] += 1
        except ConnectionClosed:
            pass
    print(json.dumps(counts))
    return 0


if __name__ == "__main__":
    if len(sys.argv) == 3 and sys.argv[1] == "client":
        sys.exit(client(sys.argv[2]))
    sys.exit("usage: python -m hil.bench.live client ws://HOST:PORT")
