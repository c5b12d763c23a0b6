"""CiA 402 drives, moteus servos (CAN FD) and a Robotous RFT as separate processes on vcan0 (issue 21).

``hil sim --protocol cia402|moteus --config FILE`` (the simulated drives and, beside them, the
config's [ft] RFT, realtime) and ``hil run --config FILE`` (the controller, from
tests/vcan/configs/{cia402,moteus}-vcan.toml at 100 Hz) on vcan0, with tests/vcan/test_vcan_drives.py's
rig. Bring-up is the product's own: CiA 402 configured over SDO (canopen's client on vcan0, the
sim's LocalNode answering), NMT start and the state machine stepped to operation enabled; moteus
queried in CAN FD frames; the RFT's bias, rate and streaming started.

Asserted is what the product does: every joint reports enabled and the arm holds X0; a drive that
faults mid-run (``--fault kind=fault_code``: the CiA 402 drive sends EMCY 0x2310 over current, the
moteus servo goes to fault mode with code 38 over temperature) latches drive_fault, named with
its vendor code, and the arm takes the stop the config's reactions give an arm without brakes
(drive_fault = 0: hold, category 2, while the joint state is valid); the RFT flagging Fx
overloaded (``joints=ft,code=0x20``) latches ft_overload (reaction 2: hold). Faults start at a
count of the joint's commands in operation (the loop's cycles, not the bring-up's keep-alives:
sim_target/drive_server.py TwinFaults), so each test runs five seconds past the bring-up.
"""
from __future__ import annotations

import pytest
from test_vcan_drives import RATE_HZ, DriveRig, check_held, first_stop

from drivers import cia402 as c4
from drivers import rft
from logs.reader import iter_frames, iter_messages
from logs.schema import TOPIC_LOG, event_kind
from vcanlib import report

pytestmark = pytest.mark.vcan

# the joint's commands in operation, the loop's cycles: 5 s at 100 Hz; the controller's status
# was seen reachable only from cycle ~300 in User-Mode Linux (its Zenoh session's start)
FAULT_AT = 500
HOLD = 2  # drive_fault = 0 on an arm without brakes: hold while the joint state is valid (hil/safety.py)
DRIVE_FAULT = {"cia402": ("elbow", 0x2310, "over_current"), "moteus": ("shoulder", 38, "over_temperature")}


@pytest.fixture
def rig_of(tmp_path):
    made = []

    def make(key):
        r = DriveRig(tmp_path, key)
        made.append(r)
        return r

    yield make
    for r in made:
        r.close()


def events(path, kind: str) -> list[str]:
    return [m["message"] for _t, m in iter_messages(path, TOPIC_LOG) if event_kind(m) == kind]


def started(rig) -> dict:
    """The bring-up's outcome, at the first status (before the scripted fault): every joint
    enabled on its protocol, nothing latched."""
    st = rig.status()
    assert st["cycles"] < FAULT_AT - RATE_HZ / 5, (
        f"the controller's status was reachable only at cycle {st['cycles']}, too close to the fault at the "
        f"joint's command {FAULT_AT}: raise FAULT_AT")
    joints = st["joints"]
    assert st["enabled"] and not st["latched_faults"], st
    assert [(j["name"], j["protocol"], j["state"]) for j in joints] == [
        ("shoulder", rig.protocol, "enabled"), ("elbow", rig.protocol, "enabled")], joints
    return st


@pytest.mark.parametrize("key", ["cia402", "moteus"])
def test_drive_brought_up_then_faulting_mid_run_takes_the_configured_stop(rig_of, key):
    joint, code, fault = DRIVE_FAULT[key]
    rig = rig_of(key)
    rig.start("--fault", f"kind=fault_code,joints={joint},start_cycle={FAULT_AT},code={code}")
    started(rig)
    st = rig.wait_status("drive_fault latched", lambda s: "drive_fault" in s["latched_faults"], 30.0)
    rig.stop_controller()
    summary = rig.stop_sim()
    assert summary["faults_injected"] == {"fault_code": 1}, summary
    if key == "cia402":  # the drive stays in FAULT with its EMCY code until a fault reset
        me = next(r for r in summary["joints"] if r["joint"] == joint)
        assert (me["state"], me["code"]) == ("fault", code), summary["joints"]

    path, recs = rig.records()
    k = first_stop(recs)
    check_held(recs, k)
    assert recs[k]["stop_category"] == HOLD, recs[k]["stop_category"]
    named = [m for m in events(path, "drive_fault") if f"joint {joint} ({key}" in m]
    assert named and named[0].endswith(f"drive fault {fault} (vendor code 0x{code:X})"), named
    if key == "cia402":  # the EMCY frame itself crossed vcan0 and is in the record
        emcy = [c4.unpack_emcy(bytes(f["data"])) for _t, f in iter_frames(path)
                if f["dir"] == "rx" and f["id"] == c4.EMCY_BASE + 2 and len(f["data"]) == 8]
        assert any(e.code == code for e in emcy), emcy
    report(f"{key}: {joint} faulted at its command {FAULT_AT}: {named[0][:100]}; stop category {HOLD} from "
           f"cycle {k}; latched {sorted(st['latched_faults'])}")


def test_rft_overload_beside_cia402_drives_latches_ft_overload_and_holds(rig_of):
    rig = rig_of("cia402")
    rig.start("--fault", f"kind=fault_code,joints=ft,start_cycle={FAULT_AT},cycles=20,code=0x20")  # Fx
    started(rig)
    st = rig.wait_status("ft_overload latched", lambda s: "ft_overload" in s["latched_faults"], 30.0)
    rig.stop_controller()
    summary = rig.stop_sim()
    assert summary["ft"]["samples"] > 0 and summary["ft"]["overloaded"] > 0, summary["ft"]

    path, recs = rig.records()
    k = first_stop(recs)
    check_held(recs, k)
    assert recs[k]["stop_category"] == HOLD, recs[k]["stop_category"]
    ev = events(path, "ft_overload")
    assert ev and ev[0].startswith("ft_overload: the F/T sensor reads at the end of its range"), ev
    # what the sensor sent: the second frame of each sample carries the overload bits (byte 13)
    bits = [f["data"][5] & 0x3F for _t, f in iter_frames(path) if f["dir"] == "rx" and f["id"] == rft.DEFAULT_TX_ID2
            and len(f["data"]) == 8]
    assert 0x20 in bits and bits[0] == 0, sorted(set(bits))
    report(f"rft: Fx overloaded from the arm's cycle {FAULT_AT} for 20; {ev[0][:80]}; stop category {HOLD} from "
           f"cycle {k}; latched {sorted(st['latched_faults'])}; {summary['ft']['overloaded']} of "
           f"{summary['ft']['samples']} samples flagged")
