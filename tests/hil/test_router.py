"""Two arms and a client through a real Zenoh router on loopback (issue 22).

The router is the ``eclipse-zenoh`` package's own router mode, in this process, listening on
tcp/127.0.0.1 only, scouting and gossip off. Two ``hil run`` daemons (``left``, ``right``: each
its embedded sim on its own in-process bus) are Zenoh clients of it; so are the test's clients.
Setpoints, commands, state and events reach the arm they name and no other; the router is then
closed and opened again on the same port: the sessions reconnect by themselves, and the loops'
records show cycles all through the time the router was away (the loop never waits on Zenoh).
"""
import json
import os
import re
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
import zenoh

from hil.client import HilClient, open_session, reachable_arms
from hil.config import embedded_default_text
from hil.zenoh_io import free_tcp_port
from logs.reader import iter_cycles

ARMS = ("left", "right")
WAIT_S = 30.0  # the most any step waits for the network (a wait, never a pass threshold)


def router_config(endpoint: str) -> zenoh.Config:
    conf = zenoh.Config()
    conf.insert_json5("mode", '"router"')
    conf.insert_json5("scouting/multicast/enabled", "false")
    conf.insert_json5("scouting/gossip/enabled", "false")
    conf.insert_json5("listen/endpoints", json.dumps([endpoint]))
    conf.insert_json5("connect/endpoints", "[]")
    return conf


def arm_config(name: str, router: str, tmp: Path) -> Path:
    text = embedded_default_text()
    text = text.replace('name = "demo-arm"', f'name = "{name}"')
    text = text.replace('channel = "hil-demo"', f'channel = "router-{name}-{os.getpid()}"')
    text = text.replace('dir = "runs"', f'dir = "{tmp / name}"')
    text = text.replace("rate_hz = 1000", "rate_hz = 250")  # two loops and a router on a shared VM
    text = text.replace('cpu_affinity = "auto"', 'cpu_affinity = "off"')  # (two loops, one last CPU)
    zenoh_section = ('[zenoh]\nmode = "client"\n'
                     f'connect = ["{router}"]\nstate_rate_hz = 25.0\n')
    text = re.sub(r"\[zenoh\]\n(?:[^\[].*\n|\n)*?(?=\[controller\])", zenoh_section + "\n", text)
    path = tmp / f"{name}.toml"
    path.write_text(text)
    return path


def wait_until(what: str, test, timeout_s: float = WAIT_S):
    deadline = time.monotonic() + timeout_s
    while True:
        value = test()
        if value:
            return value
        if time.monotonic() > deadline:
            raise AssertionError(f"{what}: not within {timeout_s} s")
        time.sleep(0.05)


def status_or_none(client: HilClient):
    try:
        return client.status(timeout_s=1.0)
    except Exception:  # noqa: BLE001 - the router may be on its way back
        return None


@pytest.fixture(scope="module")
def fleet(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("router")
    endpoint = f"tcp/127.0.0.1:{free_tcp_port()}"
    router = {"session": zenoh.open(router_config(endpoint))}
    procs = {}
    try:
        for name in ARMS:
            procs[name] = subprocess.Popen([sys.executable, "-m", "hil.cli", "run", "--config",
                                            str(arm_config(name, endpoint, tmp))],
                                           stderr=subprocess.PIPE, text=True)
        session = open_session((endpoint,), mode="client")
        try:
            wait_until("both arms' liveliness through the router",
                       lambda: reachable_arms(session, 1.0) == sorted(ARMS), 60.0)
        finally:
            session.close()
        yield endpoint, router, procs, tmp
    finally:
        for proc in procs.values():
            if proc.poll() is None:
                proc.kill()
                proc.wait()
        if router["session"] is not None:
            router["session"].close()


def test_setpoints_commands_state_and_events_reach_the_arm_named(fleet):
    endpoint, _, procs, _ = fleet
    with HilClient("left", (endpoint,), mode="client") as left, \
            HilClient("right", (endpoint,), mode="client") as right:
        right_events = right.subscribe_events()
        left_events = left.subscribe_events()
        left_state, right_state = left.subscribe_state(), right.subscribe_state()
        x0 = [0.45, 0.55]  # the shipped config's, where both arms' active X0 moves from their start
        for client in (left, right):
            wait_until(f"{client.robot} at the config's X0", lambda: client.status(timeout_s=WAIT_S)["setpoint"]["x0"] == x0)
        before = {"left": x0, "right": x0}
        settled = right.status(timeout_s=WAIT_S)["cycles"]  # right's states from here on carry that X0
        # A setpoint to left only
        reply = left.command("setpoint", timeout_s=WAIT_S, setpoint={"x0": [0.50, 0.50]})
        assert reply == {"ok": True, "accepted": True}, reply
        wait_until("left's X0 at the new target", lambda: left.status(timeout_s=WAIT_S)["setpoint"]["x0"] == [0.50, 0.50])
        assert right.status(timeout_s=WAIT_S)["setpoint"]["x0"] == before["right"]
        # State: left's stream carries left's X0 once it is there, right's the old one
        wait_until("a left state at the new X0", lambda: any(m["x0"] == [0.50, 0.50] for m in left_state.drain()))
        states = wait_until("right states after the setpoint to left",
                            lambda: [m for m in right_state.drain() if m["cycle"] > settled])
        assert all(m["x0"] == before["right"] for m in states), states[-1]
        # A command to right only: right disabled, left still enabled; right's event, not left's
        assert right.command("disable", timeout_s=WAIT_S)["ok"]
        wait_until("right disabled", lambda: right.status(timeout_s=WAIT_S)["enabled"] is False)
        assert left.status(timeout_s=WAIT_S)["enabled"] is True
        events = wait_until("right's disable event",
                            lambda: [e for e in right_events.drain() if e["kind"] == "disable"])
        assert events[0]["name"] and "disable" in events[0]["message"]
        assert right.command("enable", timeout_s=WAIT_S)["ok"]
        wait_until("right enabled again", lambda: right.status(timeout_s=WAIT_S)["enabled"] is True)
        assert not [e for e in left_events.drain() if e["kind"] in ("disable", "enable")]
        # A refused setpoint on left's stream: left's event
        left.stream({"K": [[1.0, 2.0], [3.0, 4.0]]})  # not symmetric
        wait_until("left's refusal event",
                   lambda: [e for e in left_events.drain() if e["kind"] == "setpoint_refused"])
        assert right.status(timeout_s=WAIT_S)["setpoints_rejected"] == 0
    assert all(p.poll() is None for p in procs.values())


def test_hil_list_and_send_through_the_router(fleet):
    endpoint = fleet[0]
    p = subprocess.run([sys.executable, "-m", "hil.cli", "list", "--connect", endpoint, "--mode", "client",
                        "--json"], capture_output=True, text=True, timeout=240)
    assert p.returncode == 0, p.stderr
    arms = json.loads(p.stdout)
    assert [a["robot"] for a in arms] == sorted(ARMS)
    for arm in arms:
        assert arm["status"]["robot"] == arm["robot"] and arm["status"]["rate_hz"] == 250.0
    p = subprocess.run([sys.executable, "-m", "hil.cli", "list", "--connect", endpoint, "--mode", "client"],
                       capture_output=True, text=True, timeout=240)
    assert p.returncode == 0, p.stderr
    lines = p.stdout.splitlines()
    assert [line.split()[0] for line in lines[1:]] == sorted(ARMS), p.stdout
    for name in ARMS:
        p = subprocess.run([sys.executable, "-m", "hil.cli", "send", "cmd", "status", "--robot", name,
                            "--connect", endpoint, "--mode", "client", "--json"],
                           capture_output=True, text=True, timeout=240)
        assert p.returncode == 0, p.stderr
        assert json.loads(p.stdout)["robot"] == name


def test_a_router_restart_is_survived(fleet):
    """Runs last in this module: the daemons are stopped at its end and their records read."""
    endpoint, router, procs, tmp = fleet
    with HilClient("left", (endpoint,), mode="client") as left, \
            HilClient("right", (endpoint,), mode="client") as right:
        left_state = left.subscribe_state()
        last_before = wait_until("left's state before", lambda: left_state.drain())[-1]["cycle"]
        t_down = time.monotonic_ns()
        router["session"].close()
        router["session"] = None
        assert status_or_none(left) is None  # nothing answers without the router
        time.sleep(1.0)  # the router stays away a while (the loops' records must cover it)
        router["session"] = zenoh.open(router_config(endpoint))
        t_up = time.monotonic_ns()
        # every session reconnects by itself: the daemons' and this test's
        for client in (left, right):
            wait_until(f"{client.robot}'s status after the restart", lambda: status_or_none(client))
        wait_until("left's state after the restart",
                   lambda: any(m["cycle"] > last_before for m in left_state.drain()))
        assert left.command("setpoint", timeout_s=WAIT_S, setpoint={"x0": [0.48, 0.52]})["ok"]
        wait_until("left's X0 after the restart", lambda: left.status(timeout_s=WAIT_S)["setpoint"]["x0"] == [0.48, 0.52])
        assert right.command("status", timeout_s=WAIT_S)["ok"]
        for client in (left, right):
            status = client.status(timeout_s=WAIT_S)
            assert status["enabled"] is True
            assert set(status["latched_faults"]) <= {"schedule_slip"}  # (a stall of this machine)
        session = open_session((endpoint,), mode="client")
        try:
            wait_until("both arms' liveliness after the restart",
                       lambda: reachable_arms(session, 1.0) == sorted(ARMS))
        finally:
            session.close()
    for name, proc in procs.items():
        proc.send_signal(signal.SIGTERM)
        assert proc.wait(timeout=30.0) == 0, proc.stderr.read()
        (log,) = (tmp / name).glob("*.mcap")
        # the loop ran on while the router was gone: cycles were recorded in that window
        during = [c["cycle"] for c in iter_cycles(log) if t_down <= c["t_mono_ns"] <= t_up]
        assert during, f"{name}: no cycle between the router's close and its reopening"
