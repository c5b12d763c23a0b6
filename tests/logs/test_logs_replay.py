"""Replay modes: CSV, PNG plot, re-send to an in-process CAN bus, re-publish to Zenoh on loopback."""
import csv
import json
import subprocess
import sys
import time

import numpy as np
import pytest

from logs.reader import iter_cycles, iter_frames
from logs.recorder import Recorder
from logs.synthetic import FRAME_PLAN, SyntheticSpec, feed, run_meta

LOGS = [sys.executable, "-m", "hil.cli.logs"]
SPEC = SyntheticSpec(duration_s=0.4)
SETPOINTS = [{"x0": [0.5, 0.35], "K": 400.0}, {"K": [[1.0, 2.0], [0.0, 1.0]]}]


@pytest.fixture(scope="module")
def log(tmp_path_factory):
    path = tmp_path_factory.mktemp("replay") / "run.mcap"
    rec = Recorder(path, run_meta(SPEC))
    verdicts = {100: {"accepted": True, "error": None, "source": "hil/demo-arm/setpoint", "setpoint": SETPOINTS[0]},
                250: {"accepted": False, "error": "K must be symmetric", "source": "hil/demo-arm/setpoint",
                      "setpoint": SETPOINTS[1]}}

    def setpoints(k, t_ns):
        if k in verdicts:
            rec.setpoint(t_ns - 200_000, verdicts[k])  # received just before that cycle

    feed(rec, SPEC, before_cycle=setpoints)
    rec.close()
    return path


def test_csv_has_one_exact_row_per_cycle(log, tmp_path):
    out = tmp_path / "cycles.csv"
    p = subprocess.run(LOGS + ["replay", str(log), "--csv", str(out), "--json"], capture_output=True, text=True,
                       timeout=240)
    assert p.returncode == 0, p.stderr
    assert json.loads(p.stdout)["csv"]["rows"] == 400
    with out.open() as f:
        rows = list(csv.DictReader(f))
    recs = list(iter_cycles(log))
    assert len(rows) == len(recs) == 400
    cols = rows[0].keys()
    for c in ("cycle", "t_s", "q_0", "q_1", "x_0", "K_0_0", "K_0_1", "K_1_1", "B_1_0", "f_int_5", "tau_limited_1",
              "overrun"):
        assert c in cols, c
    for row, rec in zip(rows[::37], recs[::37]):
        assert int(row["cycle"]) == rec["cycle"]
        assert float(row["x_1"]) == rec["x"][1] and float(row["K_0_1"]) == rec["K"][0][1]  # exact
        assert float(row["v_0"]) == rec["v"][0]
    assert float(rows[1]["t_s"]) == pytest.approx(0.001)


def test_plot_writes_a_png(log, tmp_path):
    out = tmp_path / "run.png"
    p = subprocess.run(LOGS + ["replay", str(log), "--plot", str(out)], capture_output=True, text=True, timeout=240)
    assert p.returncode == 0, p.stderr
    data = out.read_bytes()
    assert data[:8] == b"\x89PNG\r\n\x1a\n" and len(data) > 20_000
    w, h = int.from_bytes(data[16:20], "big"), int.from_bytes(data[20:24], "big")
    assert (w, h) == (900, 990)  # 10 x 11 in at 90 dpi: four panels


READS_S = 5e-6  # a few of SimulatedClock's reads: the schedule's own slack on it


class SimulatedClock:
    """A clock for the player's schedule: each read advances it 1 us, a sleep advances it by what
    was asked; ``jump_at`` (a read count) adds a stall there, as a machine that took the CPU away."""

    def __init__(self, jump_at: int | None = None, jump_s: float = 0.0):
        self.t, self.reads, self.jump_at, self.jump_s = 100.0, 0, jump_at, jump_s

    def now(self) -> float:
        self.reads += 1
        self.t += 1e-6
        if self.reads == self.jump_at:
            self.t += self.jump_s
        return self.t

    def sleep(self, s: float) -> None:
        assert s >= 0
        self.t += s


class StampingBus:
    """Takes frames and stamps each with the simulated clock at its send."""

    def __init__(self, clock: SimulatedClock):
        self.clock, self.sent = clock, []

    def send(self, msg, timeout=None):
        self.sent.append((self.clock.t, msg))


def _replay_on(log, sim: SimulatedClock, speed: float = 1.0, **kw):
    from logs.player import Clock, to_can

    bus = StampingBus(sim)
    r = to_can(log, "sim", interface="inproc", speed=speed, bus=bus,
               clock=Clock(speed, now=sim.now, sleep=sim.sleep), **kw)
    return r, bus.sent


def test_to_can_sends_every_frame_in_order_on_its_recorded_schedule(log):
    """Each frame leaves at its recorded offset from the first (divided by the speed), never
    before it; on a clock that is never late, within the schedule's few reads of it."""
    frames = [f for _t, f in iter_frames(log)]
    for speed in (1.0, 2.0):
        sim = SimulatedClock()
        r, sent = _replay_on(log, sim, speed)
        assert r["frames_sent"] == len(frames) == len(sent) == 400 * len(FRAME_PLAN)
        assert [(m.arbitration_id, list(m.data)) for _t, m in sent] == [(f["id"], f["data"]) for f in frames]
        target = (np.array([f["t_ns"] for f in frames]) - frames[0]["t_ns"]) / 1e9 / speed
        # Offsets from the first frame's send, which came a few simulated reads (1 us each) after
        # the schedule's start: never early by more than those, and on time when nothing delays it.
        at = np.array([t for t, _m in sent]) - sent[0][0]
        assert np.all(at >= target - READS_S)
        assert np.all(at - target < READS_S)
        assert r["late_max_us"] < READS_S * 1e6


def test_to_can_sends_late_frames_at_once_and_then_keeps_the_schedule(log):
    """A 50 ms stall: the frames due meanwhile go out at once, in order; the ones after it are on
    their absolute schedule again (the waits do not add up the stall)."""
    frames = [f for _t, f in iter_frames(log)]
    target = (np.array([f["t_ns"] for f in frames]) - frames[0]["t_ns"]) / 1e9
    sim = SimulatedClock(jump_at=2000, jump_s=0.050)
    r, sent = _replay_on(log, sim)
    at = np.array([t for t, _m in sent]) - sent[0][0]
    assert [m.arbitration_id for _t, m in sent] == [f["id"] for f in frames]
    late = at - target
    assert np.all(late >= -READS_S)
    i_stall = int(np.argmax(late > 1e-3))  # the first frame due during the stall
    assert late[i_stall] == pytest.approx(0.050, abs=2e-3)
    i_back = i_stall + int(np.argmax(late[i_stall:] < READS_S))  # the first on time again
    assert i_back > i_stall + 1, "no frame was due during the stall"
    assert np.all(np.diff(late[i_stall:i_back]) < 0), "frames due during the stall did not go out at once"
    assert np.all(late[i_back:] < READS_S), "the schedule did not recover after the stall"
    assert r["late_max_us"] == pytest.approx(late.max() * 1e6, rel=0.05)


def test_to_can_direction_filter_and_a_real_bus(log):
    """On a real in-process bus and this machine's clock: only the tx frames with
    ``direction="tx"``, in order, and never sooner than their schedule (how much later is the
    machine's, not asserted)."""
    from drivers.inproc import InProcessBus
    from logs.player import to_can

    channel = f"replay-test2-{time.monotonic_ns()}"
    rx = InProcessBus(channel=channel)
    try:
        r = to_can(log, channel, interface="inproc", speed=2.0, direction="tx")
        got = []
        while (m := rx.recv(timeout=0)) is not None:
            got.append(m)
    finally:
        rx.shutdown()
    n_tx = sum(1 for _id, flags, _off in FRAME_PLAN if flags)
    assert len(got) == r["frames_sent"] == 400 * n_tx and r["frames_skipped"] == 400 * (len(FRAME_PLAN) - n_tx)
    tx = [f for _t, f in iter_frames(log) if f["dir"] == "tx"]
    assert [(m.arbitration_id, list(m.data)) for m in got] == [(f["id"], f["data"]) for f in tx]
    span = got[-1].timestamp - got[0].timestamp
    assert span >= r["recorded_s"] / 2.0 - 1e-3  # never early (1 ms: the bus stamps with another clock)


def test_to_zenoh_republishes_state_and_setpoints(log):
    import zenoh

    from hil.replay import to_zenoh
    from hil.zenoh_io import free_tcp_port, session_config

    endpoint = f"tcp/127.0.0.1:{free_tcp_port()}"
    sub_session = zenoh.open(session_config(listen=(endpoint,)))
    try:
        states = sub_session.declare_subscriber("hil/demo-arm/state", zenoh.handlers.FifoChannel(10000))
        sps = sub_session.declare_subscriber("hil/demo-arm/setpoint", zenoh.handlers.FifoChannel(100))
        t = time.monotonic()
        r = to_zenoh(log, endpoint, speed=1.0, state_every=4)
        elapsed = time.monotonic() - t
        # Everything is published; what has not arrived yet is on its way (Zenoh's threads on
        # this machine): waited for, up to 60 s (a bound on a failure only).
        got_states, got_sps = [], []
        deadline = time.monotonic() + 60.0
        while len(got_states) < r["state"] or len(got_sps) < r["setpoints"]:
            assert time.monotonic() < deadline, f"{len(got_states)} states, {len(got_sps)} setpoints in 60 s: {r}"
            time.sleep(0.01)
            while (s := states.try_recv()) is not None:
                got_states.append(json.loads(s.payload.to_bytes()))
            while (s := sps.try_recv()) is not None:
                got_sps.append(json.loads(s.payload.to_bytes()))
    finally:
        sub_session.close()
    assert r["matched_subscriber"] and r["robot"] == "demo-arm"  # the name in the recorded config
    assert r["state"] == 100 and [s["cycle"] for s in got_states] == list(range(0, 400, 4))
    first = next(iter_cycles(log))
    assert got_states[0]["x"] == first["x"] and got_states[0]["tau"] == first["tau_limited"]
    assert all(s["replayed"] for s in got_states)
    assert got_sps == SETPOINTS and r["setpoints"] == 2  # as received, the refused one too
    # Paced, never early: at least the last published cycle's offset (cycle 396 of 400 at 1 kHz,
    # state_every=4) after the first; how much longer is the machine's.
    assert r["elapsed_s"] >= 0.396 - 1e-6 and elapsed >= r["elapsed_s"]


def test_progress_bar_only_when_asked_or_on_a_tty(log, tmp_path):
    p = subprocess.run(LOGS + ["logs", "info", str(log), "--progress"], capture_output=True, text=True, timeout=240)
    assert p.returncode == 0 and "100.0%" in p.stderr and "info run.mcap" in p.stderr
    p = subprocess.run(LOGS + ["logs", "info", str(log)], capture_output=True, text=True, timeout=240)
    assert p.returncode == 0 and p.stderr == ""
    from io import StringIO

    from logs.progress import Progress

    class Tty(StringIO):
        def isatty(self):
            return True

    s = Tty()
    with Progress(1000, "x", stream=s) as bar:
        bar.update(500)
    assert "50.0%" in s.getvalue() and s.getvalue().endswith("\n")


def test_csv_units_in_the_header_on_request(log, tmp_path):
    plain, with_units = tmp_path / "plain.csv", tmp_path / "units.csv"
    p = subprocess.run(LOGS + ["replay", str(log), "--csv", str(with_units), "--csv-units", "--json"],
                       capture_output=True, text=True, timeout=240)
    assert p.returncode == 0, p.stderr
    units = json.loads(p.stdout)["csv"]["units"]
    assert units["q_0"] == "rad" and units["f_int_0"] == "N" and units["f_int_5"] == "N m"
    assert units["K_0_1"] == "N/m" and units["t_s"] == "s" and "cycle" not in units
    header = with_units.read_text().splitlines()[0].split(",")
    assert header[:3] == ["cycle", "t_s [s]", "t_mono_ns [ns]"] and "q_0 [rad]" in header
    assert "posture_gains_0 [N m/rad]" in header and "posture_gains_1 [N m s/rad]" in header
    p = subprocess.run(LOGS + ["replay", str(log), "--csv", str(plain)], capture_output=True, text=True,
                       timeout=240)
    assert p.returncode == 0, p.stderr
    assert "q_0" in plain.read_text().splitlines()[0].split(",")  # the default header is unchanged


def test_plot_draws_the_ft_force_with_the_sign_of_the_spring(log, tmp_path, monkeypatch):
    """Both curves of the force panel are the arm's push: -F/T against K(X0-X)+B(V0-V), as in hil demo."""
    from matplotlib.axes import Axes

    from logs.export import plot

    drawn = {}
    real = Axes.plot

    def spy(self, *args, **kw):
        drawn[kw.get("label")] = np.asarray(args[1])
        return real(self, *args, **kw)

    monkeypatch.setattr(Axes, "plot", spy)
    plot(log, tmp_path / "p.png")
    recs = list(iter_cycles(log))
    f_int = np.array([r["f_int"][0] for r in recs])
    assert np.array_equal(drawn["-F/T x (sign flipped)"], -f_int)
    assert "K(X0-X)+B(V0-V) x" in drawn


def test_to_can_on_a_channel_that_cannot_be_opened_says_what_to_do(tmp_path):
    from hil.errors import LogError
    from logs.player import to_can
    from logs.synthetic import SyntheticSpec, write_synthetic

    path = tmp_path / "run.mcap"
    write_synthetic(path, SyntheticSpec(duration_s=0.05, pulses=()))
    with pytest.raises(LogError, match=r"--to-can hil-no-such0: cannot open socketcan bus .*--interface virtual"):
        to_can([path], "hil-no-such0", interface="socketcan")


def test_torque_difference_treats_a_failed_laws_nan_on_both_sides_as_agreeing():
    import math

    import numpy as np

    from hil.replay import _floats, _torque_diff

    nan = np.nan
    assert _torque_diff(np.array([1.0, 2.0]), np.array([1.0, 2.5])) == 0.5
    assert _torque_diff(np.array([nan, nan]), _floats([None, None])) == 0.0  # recorded as null
    assert _torque_diff(np.array([nan, 2.0]), _floats([None, 2.25])) == 0.25
    assert _torque_diff(np.array([nan, 2.0]), np.array([1.0, 2.0])) == math.inf
    assert _torque_diff(np.array([1.0, 2.0]), _floats([None, 2.0])) == math.inf
