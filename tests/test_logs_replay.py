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

LOGS = [sys.executable, "-m", "hil.logs_cli"]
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
                       timeout=60)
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
    p = subprocess.run(LOGS + ["replay", str(log), "--plot", str(out)], capture_output=True, text=True, timeout=60)
    assert p.returncode == 0, p.stderr
    data = out.read_bytes()
    assert data[:8] == b"\x89PNG\r\n\x1a\n" and len(data) > 20_000
    w, h = int.from_bytes(data[16:20], "big"), int.from_bytes(data[20:24], "big")
    assert (w, h) == (900, 990)  # 10 x 11 in at 90 dpi: four panels


def test_to_can_keeps_order_and_timing(log):
    from drivers.inproc import InProcessBus
    from logs.player import to_can

    channel = f"replay-test-{time.monotonic_ns()}"
    rx = InProcessBus(channel=channel)
    try:
        r = to_can(log, channel, interface="inproc", speed=1.0)
        got = []
        while (m := rx.recv(timeout=0)) is not None:
            got.append(m)
    finally:
        rx.shutdown()
    frames = [f for _t, f in iter_frames(log)]
    assert r["frames_sent"] == len(frames) == len(got) == 400 * len(FRAME_PLAN)
    assert [(m.arbitration_id, list(m.data)) for m in got] == [(f["id"], f["data"]) for f in frames]
    rec_t = (np.array([f["t_ns"] for f in frames]) - frames[0]["t_ns"]) / 1e9
    got_t = np.array([m.timestamp for m in got]) - got[0].timestamp
    err = np.abs(got_t - rec_t)
    assert np.median(err) < 200e-6, np.median(err)  # sleep to ~1 ms before, then spin to the frame's time
    assert got_t[-1] == pytest.approx(rec_t[-1], rel=0.03)


def test_to_can_scaled_speed_and_direction(log):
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
    assert {m.arbitration_id for m in got} == {fid for fid, flags, _ in FRAME_PLAN if flags}
    span = got[-1].timestamp - got[0].timestamp
    assert span == pytest.approx(r["recorded_s"] / 2.0, rel=0.05)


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
        time.sleep(0.3)
        got_states = []
        while (s := states.try_recv()) is not None:
            got_states.append(json.loads(s.payload.to_bytes()))
        got_sps = []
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
    assert r["elapsed_s"] == pytest.approx(0.4, abs=0.05) and elapsed < 5.0


def test_progress_bar_only_when_asked_or_on_a_tty(log, tmp_path):
    p = subprocess.run(LOGS + ["logs", "info", str(log), "--progress"], capture_output=True, text=True, timeout=60)
    assert p.returncode == 0 and "100.0%" in p.stderr and "info run.mcap" in p.stderr
    p = subprocess.run(LOGS + ["logs", "info", str(log)], capture_output=True, text=True, timeout=60)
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
                       capture_output=True, text=True, timeout=60)
    assert p.returncode == 0, p.stderr
    units = json.loads(p.stdout)["csv"]["units"]
    assert units["q_0"] == "rad" and units["f_int_0"] == "N" and units["f_int_5"] == "N m"
    assert units["K_0_1"] == "N/m" and units["t_s"] == "s" and "cycle" not in units
    header = with_units.read_text().splitlines()[0].split(",")
    assert header[:3] == ["cycle", "t_s [s]", "t_mono_ns [ns]"] and "q_0 [rad]" in header
    assert "posture_gains_0 [N m/rad]" in header and "posture_gains_1 [N m s/rad]" in header
    p = subprocess.run(LOGS + ["replay", str(log), "--csv", str(plain)], capture_output=True, text=True,
                       timeout=60)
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
