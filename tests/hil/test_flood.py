"""A flood of setpoints and commands on a running loop (issue 23): the loop takes a bounded
number a cycle, counts the rest, answers every status query, and no fault comes of it.

The peer is another process (hil.flood) publishing as fast as it can for 3 s, every other
setpoint 60 kB; the loop runs on the lockstep embedded sim."""
import dataclasses
import json
import subprocess
import sys
import threading
import time

from hil.client import HilClient
from hil.errors import HilError
from hil.service import Service
from logs.reader import iter_messages
from logs.schema import TOPIC_LOG, TOPIC_SETPOINT, event_kind

FLOOD_S = 3.0


def test_a_flood_is_bounded_a_cycle_counted_and_status_answers_throughout(embedded_cfg, tmp_path):
    # As hil run runs (the shipped config's cpu_affinity = "auto"): the loop alone on its CPU, every
    # other thread of the process, the peers' threads and the flooding process on the others.
    cfg = dataclasses.replace(embedded_cfg, loop=dataclasses.replace(embedded_cfg.loop, cpu_affinity="auto"))
    path = tmp_path / "flood.mcap"
    service = Service(cfg, path)
    loop = service.loop
    operator = loop.operator
    done, started = threading.Event(), threading.Event()
    result = {"statuses": [], "failures": []}

    def peers():
        try:
            started.wait(30.0)
            flood = subprocess.Popen([sys.executable, "-m", "hil.flood", "--connect", cfg.zenoh.listen[0],
                                      "--robot", cfg.robot.name, "--seconds", str(FLOOD_S)],
                                     stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
            with HilClient(cfg.robot.name, cfg.zenoh.listen) as client:
                while flood.poll() is None:
                    try:
                        result["statuses"].append(client.status(timeout_s=30.0))
                    except HilError as exc:
                        result["failures"].append(str(exc))
                    time.sleep(0.1)
                result["statuses"].append(client.status(timeout_s=30.0))
            out, err = flood.communicate(timeout=30)
            assert flood.returncode == 0, err
            result["sent"] = json.loads(out)
        finally:
            done.set()

    t = threading.Thread(target=peers)  # (made before the loop's CPU is taken: it is moved off it)
    t.start()
    try:
        loop.startup()
        started.set()
        summary = loop.run(None, stop=done)
        t.join()
        loop.shutdown()
    finally:
        started.set()
        service.close()
    sent, statuses = result["sent"], result["statuses"]
    print(f"\nflood: sent {sent}; loop: {summary.cycles} cycles, {summary.skipped_periods} periods skipped, "
          f"{summary.deadline_misses} deadline misses, longest gap {summary.schedule_gap_max_ms:.1f} ms; "
          f"setpoints {summary.setpoints_accepted} accepted, {summary.setpoints_rejected} refused, "
          f"{summary.setpoints_superseded} superseded; {len(statuses)} status replies")
    assert result["failures"] == [] and len(statuses) >= 5
    assert all(s["ok"] for s in statuses)
    last = statuses[-1]
    # Bounded work a cycle, whatever arrived: the operator's own count of what it did on the loop
    # thread between two cycles' ends (queries taken, setpoints validated), at most its budgets'
    # sum ([zenoh] setpoints_per_cycle + commands_per_cycle + one status read).
    assert operator.work_bound == cfg.zenoh.setpoints_per_cycle + cfg.zenoh.commands_per_cycle + 1
    assert 0 < operator.work_max <= operator.work_bound
    # Counted: every setpoint the loop looked at (streamed, or a command's) is accepted, refused
    # or superseded; the large ones (half of those streamed) are refused.
    taken = summary.setpoints_accepted + summary.setpoints_rejected
    assert summary.setpoints_rejected > 0 and summary.setpoints_accepted > 0
    assert taken + summary.setpoints_superseded <= sent["setpoints"] + sent["commands"]
    assert len(list(iter_messages(path, TOPIC_SETPOINT))) == taken
    assert last["commands_refused"] > 0
    # Refusal events: one a second of each kind (and the run's last ones), each with its count.
    refused = [m["message"] for _t, m in iter_messages(path, TOPIC_LOG) if event_kind(m) == "setpoint_refused"]
    assert len(refused) <= summary.cycles / cfg.loop.rate_hz + 2
    assert any("more refused since the last setpoint_refused event" in r for r in refused)
    # No fault came of it, and the loop did not stop. (schedule_slip is the one left out: a gap
    # past 80 ms is this machine's scheduling, seen once in a full suite run at load average ~3.6
    # (214 ms); what the flood costs the schedule is measured by hil bench --only flood, where
    # the longest gap under it was 1.3-2.4 ms, not asserted here.)
    assert set(last["latched_faults"]) <= {"schedule_slip"} and summary.loop_error is None
    assert summary.dropped_records == 0
