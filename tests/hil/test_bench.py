"""``hil bench``: the report's structure, and every figure a finite number or a null with a reason.

No timing is asserted (the machine is shared and noisy; the bench compares figures as ratios
against references measured in the same run). One short run (``--quick --seconds 0.3``) in a
subprocess serves the structural tests.
"""
import argparse
import json
import math
import shutil
import subprocess
import sys

import numpy as np
import pytest

from hil import bench
from hil.bench import flood, floor, plan, references, report, setpoint_latency, targets
from hil.errors import BenchUnavailable, HilError

LOOP_KEYS = {"model", "rate_hz", "deadline_miss_fraction", "wake_p50_us", "wake_p99_us", "wake_max_us",
             "compute_p50_us", "compute_p99_us", "sim_p50_us", "sim_p99_us", "phases", "frames_per_cycle"}
TOP_FIGURES = ("cyclictest_p99_us", "wake_p99_ratio", "record_handoff_p99_us", "setpoint_latency_p99_us",
               "zenoh_raw_p99_us")


def _walk(v, path=""):
    """(path, value) of every leaf."""
    if isinstance(v, dict):
        for k, x in v.items():
            yield from _walk(x, f"{path}.{k}" if path else k)
    elif isinstance(v, list):
        for i, x in enumerate(v):
            yield from _walk(x, f"{path}[{i}]")
    else:
        yield path, v


def _explained(path, errors):
    return any(path == e["figure"] or path.startswith(e["figure"] + ".") or path.startswith(e["figure"] + "[")
               for e in errors)


@pytest.fixture(scope="module")
def ran(tmp_path_factory):
    # A wait, not a pass threshold: on two workers the bench's processes share the cores with the
    # other worker's tests, and on a loaded machine the quick run took more than 180 s (the first
    # test to use this fixture waits for it: see its timeout mark below).
    out = tmp_path_factory.mktemp("bench") / "bench.md"
    p = subprocess.run([sys.executable, "-m", "hil.bench", "--quick", "--seconds", "0.3", "--out", str(out)],
                       capture_output=True, text=True, timeout=600)
    assert out.exists() and out.with_suffix(".json").exists(), p.stderr[-2000:]
    return p, json.loads(out.with_suffix(".json").read_text()), out.read_text()


@pytest.mark.timeout(900)  # it runs first in this module, so it waits for the bench run (``ran``)
def test_report_has_the_issue_figures(ran):
    _, r, _ = ran
    assert r["schema"] == report.SCHEMA and r["plan"]["mode"] == "quick"
    for key in TOP_FIGURES:
        assert key in r
    models = {c["model"] for c in r["loop"]}
    assert models == set(plan.MODELS)
    for c in r["loop"]:
        assert LOOP_KEYS <= set(c), LOOP_KEYS - set(c)
        assert set(c["phases"]) >= set(("commands_sync", "sim", "receive_decode", "setpoints", "law", "safety", "encode_send"))
        if c["record"]:
            assert "record" in c["phases"] and "record_handoff_p99_us" in c
    for key in ("cpu_model", "cores", "kernel", "python", "load_average_start", "load_average_end"):
        assert key in r["machine"]
    assert r["compiled"] == {"record_handoff": True, "frame_codecs": True}  # (the install builds both)
    assert [t["id"] for t in r["targets"]] == list(targets.TARGETS)
    for t in r["targets"]:
        assert {"target", "measured", "limit", "pass", "status"} <= set(t)
        assert t["pass"] in (True, False, None)
        assert t["status"] == {True: "pass", False: "FAIL", None: "not measured"}[t["pass"]]
        if t["pass"] is not None:
            assert t["pass"] == (t["measured"] <= t["limit"])
    assert {"per_model", "writer", "handoff_synthetic"} <= set(r["recording"])
    assert {"by_dof_and_frames", "rate_sweep"} <= set(r["scaling"])
    assert r["profile"]["cprofile"]["top10"]


def test_every_figure_is_finite_or_null_with_a_reason(ran):
    p, r, _ = ran
    errors = r["errors"]
    for e in errors:
        assert e["reason"] and e["kind"] in (report.NOT_MEASURED, report.NONE_MET)
    for path, v in _walk(r):
        if path.startswith("errors"):
            continue
        if v is None:
            assert _explained(path, errors), f"{path} is null without a reason"
        elif isinstance(v, float):
            assert math.isfinite(v), f"{path} = {v}"
    assert report.unexplained(r) == []
    # The exit status says whether anything could not be measured (a missed target is a result).
    assert p.returncode == (1 if any(e["kind"] == report.NOT_MEASURED for e in errors) else 0), p.stderr[-2000:]


def test_loop_figures_never_depend_on_an_outside_tool(ran):
    """The loop's own figures are always measured; only references may be missing."""
    _, r, _ = ran
    for c in r["loop"]:
        for k in LOOP_KEYS - {"model", "phases"}:
            assert isinstance(c[k], (int, float)) and not isinstance(c[k], bool), (c["model"], k)
    assert isinstance(r["record_handoff_p99_us"], float)


def test_cyclictest_is_measured_when_installed_else_null_with_the_reason(ran):
    _, r, _ = ran
    if shutil.which("cyclictest"):
        assert isinstance(r["cyclictest_p99_us"], float) and r["cyclictest"]["cycles"] > 0
        assert math.isclose(r["wake_p99_ratio"],
                            max(c["wake_p99_us"] for c in r["loop"] if c["record"] and c["bus"] == "classic")
                            / r["cyclictest_p99_us"])
    else:
        assert r["cyclictest_p99_us"] is None and r["wake_p99_ratio"] is None
        assert any(e["figure"] == "cyclictest" and "rt-tests" in e["reason"] for e in r["errors"])


def test_markdown_names_the_machine_and_every_target(ran):
    _, r, md = ran
    assert r["machine"]["cpu_model"] in md
    for t in r["targets"]:
        assert t["target"] in md
    if any(t["pass"] is False for t in r["targets"]):
        assert "## Where the time goes" in md


def test_missing_cyclictest_is_an_error_that_names_the_package(monkeypatch, tmp_path):
    monkeypatch.setattr(references.shutil, "which", lambda name: None)
    with pytest.raises(BenchUnavailable, match="rt-tests"):
        references.cyclictest(0.01, 1000, None, 0, -1, tmp_path)


def test_unexplained_flags_non_finite_and_unexplained_nulls():
    r = report.Report()
    r.update(a=1.0, b=float("nan"), c=None, d={"e": None}, f=[None])
    r.missing("d", "no reason needed below")
    assert sorted(report.unexplained(r)) == ["b: nan", "c: null without a reason", "f[0]: null without a reason"]


def test_register_wires_the_sub_command():
    p = argparse.ArgumentParser()
    bench.register(p.add_subparsers(dest="command"))
    args = p.parse_args(["bench", "--quick", "--json", "--out", "x.md", "--seconds", "1"])
    assert args.func is bench._cmd and args.quick and args.json and args.seconds == 1.0
    with pytest.raises(Exception, match="seconds"):
        plan.make_plan(True, 0.0)


def test_the_package_imports_nothing_heavy_until_a_bench_runs():
    """hil/bench/__init__.py is the command line only: registering ``hil bench`` and its --help
    load no measurement module and none of numpy, Pinocchio, Zenoh, python-can or MCAP."""
    probe = ("import sys, argparse, hil.bench\np = argparse.ArgumentParser()\n"
             "hil.bench.register(p.add_subparsers())\n"
             "print(sorted(m for m in sys.modules if m.split('.')[0] in ('numpy', 'pinocchio', 'zenoh', 'can', "
             "'mcap') or (m.startswith('hil.bench.') and m != 'hil.bench.plan')))")
    r = subprocess.run([sys.executable, "-c", probe], capture_output=True, text=True, timeout=240)
    assert r.returncode == 0, r.stderr
    assert r.stdout.strip() == "[]", r.stdout


# --- --only -------------------------------------------------------------------------------------
def test_only_selects_sections_and_brings_the_loop_when_needed():
    assert plan.parse_sections(None) == tuple(plan.SECTIONS)
    assert plan.parse_sections("setpoint") == ("setpoint",)
    assert plan.parse_sections("profile, wake") == ("wake", "loop", "profile")  # in SECTIONS order
    assert plan.make_plan(True, 1.0, "law").sections == ("law",)


@pytest.mark.parametrize("only", ["nope", "setpoint,latency", ""])
def test_only_refuses_an_unknown_section_naming_the_allowed_ones(only):
    with pytest.raises(HilError, match="allowed are wake, loop, recording, setpoint, scaling, law, profile, flood, vcan"):
        plan.make_plan(True, 1.0, only)
    p = subprocess.run([sys.executable, "-m", "hil.bench", "--only", only], capture_output=True, text=True,
                       timeout=240)
    assert p.returncode == 2 and "allowed are wake, loop" in p.stderr, p.stderr


def test_only_setpoint_measures_and_judges_that_section_alone(tmp_path):
    out = tmp_path / "sp.md"
    p = subprocess.run([sys.executable, "-m", "hil.bench", "--quick", "--seconds", "0.3", "--only", "setpoint",
                        "--out", str(out)], capture_output=True, text=True, timeout=240)
    r = json.loads(out.with_suffix(".json").read_text())
    assert r["plan"]["sections"] == ["setpoint"] and "--only setpoint" in r["command"]
    assert not {"loop", "cyclictest", "recording", "scaling", "profile", "law_vs_pinocchio"} & set(r)
    assert [t["id"] for t in r["targets"]] == ["setpoint_latency"]
    assert report.unexplained(r) == []
    assert p.returncode == (1 if r["errors"] else 0), p.stderr[-2000:]
    md = out.read_text()
    assert "## Setpoint latency" in md and "## The loop at 1 kHz" not in md and "Sections run (`--only`): setpoint" in md
    sl = r["setpoint_latency"]
    if sl:  # where the time goes: the taking cycle's setpoints phase, samples that waited through a stall
        assert {"setpoints_phase_p50_us", "setpoints_phase_p99_us", "after_stall", "tail_after_stall"} <= set(sl)
        assert 0 <= sl["tail_after_stall"] <= min(sl["tail"], sl["after_stall"])
    if r["zenoh_raw"]:  # the reference: the probe's own payloads, key and publisher
        assert r["zenoh_raw"]["samples"] == r["setpoint_latency"]["published"]
        spr = r["setpoint_rounds"]  # judged on rounds, each with its own reference around it
        assert len(spr["rounds"]) == r["plan"]["setpoint_rounds"] == r["setpoint_latency"]["runs"] == 2
        assert sum(x["samples"] for x in spr["rounds"]) == sl["samples"]
        for x in spr["rounds"]:
            assert x["limit_us"] == x["raw_p99_us"] + sl["period_us"] and x["p99_us"] >= x["p50_us"] > 0
        (t,) = r["targets"]
        assert t["measured"] == spr["p99_us"] == float(np.median([x["p99_us"] for x in spr["rounds"]]))
        assert t["limit"] == spr["limit_us"] and "median of 2 rounds' p99" in t["case"]
        assert "The target in rounds" in md


def test_targets_judge_only_what_ran():
    r = report.Report()
    r.update(setpoint_latency={"period_us": 1000.0, "p99_us": 1400.0}, setpoint_latency_p99_us=1400.0,
             zenoh_raw_p99_us=500.0)
    (t,) = targets.targets(r)
    assert t["id"] == "setpoint_latency" and t["limit"] == 1500.0 and t["pass"] is True
    assert targets.targets(report.Report()) == []


# --- the deadline-miss floor: the loop's schedule on the CPU's measured stalls -----------------
def _gaps(*pairs_us):
    return np.array([[int(s * 1e3), int(g * 1e3)] for s, g in pairs_us], dtype=np.int64).reshape(-1, 2)


def test_ideal_loop_misses_nothing_without_stalls():
    assert floor.ideal_loop_misses(_gaps(), 0, 10_000_000, 1_000_000, 200_000) == (0, 10)


def test_ideal_loop_overruns_only_when_work_and_stall_exceed_the_period():
    # A stall in the middle of the work: 100 µs done, away, the other 100 µs after it.
    assert floor.ideal_loop_misses(_gaps((100, 800)), 0, 5_000_000, 1_000_000, 200_000) == (0, 5)  # done at 1000
    assert floor.ideal_loop_misses(_gaps((100, 801)), 0, 5_000_000, 1_000_000, 200_000) == (1, 5)  # 1 µs late


def test_ideal_loop_skips_slots_after_a_long_stall_as_the_loop_does():
    # Slot 3 (wake at 3000 µs) falls in a stall 2300-5800 µs: it runs at 5800, done at 6000, two
    # periods late, so (ControlLoop.run's rule: more than half a period late) slots 4-6 are
    # skipped and the loop goes on at 7000: 7 cycles, 1 overrun + 3 skipped of 10 slots.
    assert floor.ideal_loop_misses(_gaps((2300, 3500)), 0, 10_000_000, 1_000_000, 200_000) == (4, 10)
    # Two stalls in one cycle's work, and a wake-up inside a stall.
    assert floor.ideal_loop_misses(_gaps((50, 100), (400, 500), (2000, 100)), 0, 3_000_000, 1_000_000,
                                   200_000) == (0, 3)


def test_cpu_stalls_reports_the_gaps_it_saw():
    fig, gaps = floor.cpu_stalls(0.05, None, 0, -1)
    assert gaps.ndim == 2 and gaps.shape[1] == 2 and fig["gaps"] == gaps.shape[0]
    assert 0 < fig["watched_fraction"] <= 1 and fig["t_end_ns"] > fig["t0_ns"]
    assert (gaps[:, 1] > floor.STALL_GAP_US * 1e3).all() and (np.diff(gaps[:, 0]) > 0).all()
    assert fig["steal_ms"] is None  # no CPU given: whose steal time would it be


def test_the_deadline_target_is_read_against_the_machine_floor(ran):
    _, r, md = ran
    assert 0.0 <= r["deadline_miss_floor"] <= 1.0 and r["cpu_stalls"]["seconds"] > 0
    (t,) = [t for t in r["targets"] if t["id"] == "rate_7dof"]
    assert t["reference"].startswith("machine floor") and "The loop's CPU taken away" in md
    assert all(isinstance(x["reference"], str) for x in r["targets"])
    assert all("steal_ms" in c for c in r["loop"])
    pw = r["paced_work"]  # the compute target's reference: fixed work of the loop's kind, paced like it
    assert pw["law_calls"] >= 1 and pw["p99_us"] >= pw["p50_us"] > 0 and pw["cycles"] > 0
    (cp,) = [t for t in r["targets"] if t["id"] == "compute_7dof"]
    assert cp["reference"].startswith("fixed work of the loop's kind")
    if r["zenoh_raw"]:  # the setpoint latency's floor needs raw Zenoh's delivery
        assert r["setpoint_latency_floor"]["p99_us"] > 0
        (sp,) = [t for t in r["targets"] if t["id"] == "setpoint_latency"]
        assert "machine floor p99" in sp["reference"]


def test_the_compute_target_is_judged_on_the_median_of_rounds_beside_their_reference(ran):
    _, r, md = ran
    cr = r["compute_rounds"]
    assert cr["model"] == plan.TARGET_MODEL and len(cr["rounds"]) == r["plan"]["compute_rounds"] == 3
    for x in cr["rounds"]:
        assert x["compute_p99_us"] >= x["compute_p50_us"] > 0 and x["reference_p99_us"] >= x["reference_p50_us"] > 0
    assert cr["compute_p99_us"] == float(np.median([x["compute_p99_us"] for x in cr["rounds"]]))
    (cp,) = [t for t in r["targets"] if t["id"] == "compute_7dof"]
    assert cp["measured"] == cr["compute_p99_us"] and "median of 3 rounds' p99" in cp["case"]
    assert "in each round, after the loop: median p99" in cp["reference"]
    assert "The compute target in rounds" in md


def test_ideal_setpoint_latency_without_stalls_is_delivery_wait_and_the_rest_of_the_cycle():
    # Delivered after 50 µs, polled 100 µs into each cycle, torques out at 300 µs: the wait for the
    # next poll is uniform over a period, so the latency is uniform in [250, 1250) µs.
    cycles = floor.ideal_loop(_gaps(), 0, 2_000_000_000, 1_000_000, 300_000, 100_000)
    assert cycles["skipped"] == 0 and (cycles["poll"] - cycles["slot"] == 100_000).all()
    lat = floor.ideal_setpoint_latency(cycles, np.array([50.0]), samples=20000)
    assert lat.min() >= 250.0 and lat.max() < 1250.0
    assert abs(np.mean(lat) - 750.0) < 10.0


def test_a_stall_makes_setpoints_wait_for_the_cpu():
    quiet = floor.ideal_loop(_gaps(), 0, 100_000_000, 1_000_000, 300_000, 100_000)
    stalled = floor.ideal_loop(_gaps(*[(t * 1000 + 500, 5000) for t in range(0, 100, 10)]), 0, 100_000_000,
                               1_000_000, 300_000, 100_000)
    d = np.array([50.0])
    assert np.percentile(floor.ideal_setpoint_latency(stalled, d), 99) > np.percentile(
        floor.ideal_setpoint_latency(quiet, d), 99) + 2000


def test_setpoint_latency_refuses_a_run_whose_loop_did_not_poll():
    """A starved loop takes most setpoints in one poll: no figure, a reason instead."""
    setpoint_latency.check_superseded(10, 1500)  # a few stalls: the figure stands
    with pytest.raises(BenchUnavailable, match="599 of 600 setpoints were overtaken"):
        setpoint_latency.check_superseded(599, 600)


def test_periods_skipped_under_a_flood_are_figured_against_the_quiet_runs():
    quiet = {"skipped_periods": 3, "cycles": 5000}
    assert flood.skipped_over_quiet(quiet, {"skipped_periods": 3, "cycles": 5000},
                                    {"skipped_periods": 60, "cycles": 5000}, None) == [1.0, pytest.approx(20.0), None]
    # a quiet run without a skip counts as one: no division by zero, and a flood's single skip is 1
    assert flood.skipped_over_quiet({"skipped_periods": 0, "cycles": 1000}, {"skipped_periods": 1, "cycles": 1000}) == [1.0]
    assert flood.skipped_over_quiet(None, {"skipped_periods": 1, "cycles": 1000}) == [None]


def test_only_flood_measures_the_operator_side_quiet_and_flooded(tmp_path):
    out = tmp_path / "flood.md"
    p = subprocess.run([sys.executable, "-m", "hil.bench", "--quick", "--seconds", "1", "--only", "flood",
                        "--out", str(out)], capture_output=True, text=True, timeout=180)
    r = json.loads(out.with_suffix(".json").read_text())
    assert p.returncode == 0 and r["errors"] == [], p.stderr[-2000:]
    quiet, alone, flooded = r["flood"]["quiet"], r["flood"]["setpoints_only"], r["flood"]["flooded"]
    assert alone["sent"]["setpoints"] > 0 and alone["sent"]["commands"] == 0 and alone["commands_run"] == 0
    assert quiet["sent"]["setpoints"] == 0 and quiet["setpoints_accepted"] == quiet["setpoints_rejected"] == 0
    sent = flooded["sent"]
    assert sent["setpoints"] > 0 and sent["big_setpoints"] > 0 and sent["commands"] > 0
    looked_at = flooded["setpoints_accepted"] + flooded["setpoints_rejected"] + flooded["setpoints_superseded"]
    assert 0 < looked_at <= sent["setpoints"] + sent["commands"] and flooded["setpoints_rejected"] > 0
    assert len(r["flood"]["skipped_over_quiet"]) == 2 and all(x >= 0 for x in r["flood"]["skipped_over_quiet"])
    for c in (quiet, alone, flooded):
        assert 0 <= c["operator_work_max"] <= c["operator_work_bound"]
        assert c["operator_in_cycle_max_us"] >= c["operator_in_cycle_p99_us"] >= c["operator_in_cycle_p50_us"] >= 0
        assert c["cycles"] > 0 and set(c["latched_faults"]) <= {"schedule_slip"}  # (see tests/hil/test_flood.py)
        # the run's record, read as `hil logs info` reads it: every cycle there, its schedule figured
        li = c["log_info"]
        assert li["cycles"] == c["cycles"] and li["dropped_records"] == 0 and li["skipped_periods"] >= 0
        st = c["status"]  # a third process asked for status throughout
        assert st["asked"] >= 1 and 0 <= st["answered"] <= st["asked"]
    assert quiet["status"]["answered"] >= 1  # (answered on a quiet loop; how many in time is the bench's figure)
    assert [t["id"] for t in r["targets"]] == [] and report.unexplained(r) == []
    text = out.read_text()
    assert "## The operator side under a flood" in text and "hil logs info: slips / skipped / gap" in text


# --- the vcan section (hil/bench/vcan.py) -------------------------------------------------------
def test_vcan_section_says_why_it_measured_nothing_where_there_is_no_vcan0(monkeypatch):
    from hil.bench import vcan as bench_vcan

    monkeypatch.setattr(bench_vcan, "socketcan_problem", lambda channel: f"{channel} does not exist (No such device)")
    v = bench_vcan.vcan_section(1.0, 10)
    assert v == {"available": False, "reason": "vcan0 does not exist (No such device); where the kernel has no "
                                                "CAN, `tests/vcan/run.py --bench` runs this section inside "
                                                "User-Mode Linux"}
    md = "\n".join(bench_vcan.markdown(v))
    assert "**Not measured here**: vcan0 does not exist" in md and "reported, no target" in md


def test_vcan_section_cases_are_configs_the_loop_accepts(tmp_path):
    """Each case's config parses and its bus load is allowed: the layer's rate on classic frames,
    1 kHz on CAN FD (classic CAN at 1 kHz is refused by the loop's bus-load check)."""
    from drivers.bus_load import check_bus_load
    from hil.bench import vcan as bench_vcan
    from drivers.bus_load import load_for_config

    for rate, fd in bench_vcan.CASES:
        cfg = bench_vcan.vcan_config(rate, fd, tmp_path)
        assert cfg.loop.rate_hz == rate and cfg.bus.fd is fd and cfg.bus.interface == "socketcan"
        check_bus_load(load_for_config(cfg))  # raises (BusLoadError) where the loop would refuse it
        assert cfg.loop.reply_timeout_us < 1e6 / rate and cfg.loop.phase_timing is True
        argv = bench_vcan.sim_argv(rate, fd)
        assert ("--fd" in argv) is fd and argv[argv.index("--rate") + 1] == f"{rate:g}"


# --- the instruction-count harness (hil/bench/instructions.py) ----------------------------------
def test_instructions_a_cycle_are_the_difference_of_two_runs():
    from hil.bench import instructions as bi

    assert bi.per_cycle(1_000_000, 1_300_000, 100, 300) == 1500.0
    with pytest.raises(ValueError, match="high .* must be more cycles than low"):
        bi.per_cycle(1, 2, 300, 100)
    with pytest.raises(HilError, match="300 cycles counted 5 instructions, not more than 100 cycles' 7"):
        bi.per_cycle(7, 5, 100, 300)


def test_instructions_are_read_from_callgrinds_per_thread_files(tmp_path):
    from hil.bench import instructions as bi

    (tmp_path / "cg.out-01").write_text("events: Ir\nfn=main\n1 5\nsummary: 123456\ntotals: 123456\n")
    (tmp_path / "cg.out-02").write_text("events: Ir\ntotals: 99\n")
    (tmp_path / "valgrind.log").write_text("==1== Collected : 123555\n")
    assert bi._thread_totals(tmp_path) == {1: 123456, 2: 99}
    (tmp_path / "cg.out-03").write_text("events: Ir\n")
    with pytest.raises(HilError, match="cg.out-03 has no summary line"):
        bi._thread_totals(tmp_path)
    with pytest.raises(HilError, match="wrote no per-thread files"):
        bi._thread_totals(tmp_path / "nothing-here")


def test_the_measured_child_runs_its_cycles_without_valgrind():
    """What callgrind runs: the embedded 7-DOF service, recorder on, a few cycles (exit 0)."""
    r = subprocess.run([sys.executable, "-m", "hil.bench.instructions", "child", "7-DOF", "on", "5"],
                       capture_output=True, text=True, timeout=240)
    assert r.returncode == 0, r.stderr[-2000:]


def test_instructions_take_no_time_options():
    p = subprocess.run([sys.executable, "-m", "hil.bench", "--instructions", "--quick"], capture_output=True,
                       text=True, timeout=240)
    assert p.returncode == 2 and "--instructions counts instructions, not time" in p.stderr, p.stderr


# --- the live view's section (hil/bench/live.py) -------------------------------------------------
def test_only_live_runs_the_loop_with_the_live_view_off_and_on(tmp_path):
    out = tmp_path / "live.md"
    p = subprocess.run([sys.executable, "-m", "hil.bench", "--quick", "--seconds", "0.3", "--only", "live",
                        "--out", str(out)], capture_output=True, text=True, timeout=300)
    assert out.with_suffix(".json").exists(), p.stderr[-2000:]
    r = json.loads(out.with_suffix(".json").read_text())
    assert r["plan"]["sections"] == ["live"] and "loop" not in r and r["errors"] == [], r["errors"]
    lv = r["live"]
    assert lv["model"] == "7-DOF" and lv["cycle_rate_hz"] == 50.0
    for key in ("off", "on"):
        c = lv[key]
        assert set(c) >= {"cycles", "deadline_misses", "skipped_periods", "compute_p50_us", "compute_p99_us",
                          "cycle_p50_us", "cycle_p99_us"}
        assert c["cycles"] > 0 and c["compute_p99_us"] >= c["compute_p50_us"] > 0
    assert "server" not in lv["off"] and "client" not in lv["off"]
    server, client = lv["on"]["server"], lv["on"]["client"]
    # every sample the loop offered reached the subscribed client (or was superseded, counted)
    assert server["cycles_offered"] > 0 and server["cycles_unwatched"] == 0 and server["bad_records"] == 0
    assert client["/hil/cycle"] == server["cycles_sent"] > 0 and client["/hil/state"] == server["states_sent"] > 0
    assert client["/hil/log"] == server["events_sent"] >= 1  # (at least the shut-down's input counts)
    assert not report.unexplained(r)
    md = out.read_text()
    assert "## The live view's cost" in md and "| on, a client subscribed |" in md and "## The loop at 1 kHz" not in md


def test_the_live_section_is_refused_without_its_clients_package(monkeypatch, tmp_path):
    import importlib.util

    from hil.bench import live as bench_live

    real = importlib.util.find_spec
    monkeypatch.setattr(importlib.util, "find_spec", lambda name, *a: None if name == "websockets" else real(name, *a))
    with pytest.raises(BenchUnavailable, match="needs the Python package websockets"):
        bench_live.live_section(0.1, tmp_path)
