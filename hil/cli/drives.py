"""``hil scan`` and ``hil drive``: bring-up tools for the MIT-mode and ODrive drives of a real arm.

    hil scan --channel can0 [--protocol mit|odrive] [--interface socketcan|virtual|inproc]
             [--ids 1-16] [--listen S] [--no-probe] [--no-version] [--json]
    hil drive JOINT enable|disable|zero|status --config FILE [--interface ...] [--watch S]
             [--at-deg Q] [--json]

``hil scan`` lists what answers on one bus without moving anything. It sends, in this order
(docs/drives/calibration.md says the same):

1. nothing, for ``--listen`` seconds (default 0.5): ODrive axes are found by their heartbeats
   (sent every 100 ms by default), with their state and axis error; every other frame heard is
   noted as traffic;
2. ``--protocol mit`` or none, and only when step 1 heard no ODrive heartbeat (on an ODrive's
   bus MIT frames are ODrive commands: id 0x002 is node 0's Estop, 0x00E its Set_Input_Torque,
   0x7FF node 63's Enter_DFU_Mode; so do not scan for MIT motors on a bus whose ODrives have
   their heartbeats off): a DaMiao register read (ID 0x7FF, op 0x33) of CTRL_MODE, MST_ID,
   PMAX, VMAX, TMAX to each id of ``--ids``: a register read changes nothing in the motor;
3. the same, unless ``--no-probe``, and only when step 1 heard no traffic at all: to each id
   that did not answer as a DaMiao motor, one zero-torque MIT command (p = v = kp = kd = t_ff = 0,
   bytes ``7F FF 7F F0 00 00 07 FF``, clamped and packed as the controller does), one id at a
   time. A disabled motor ignores the command and answers it (the Katz firmware replies to every
   frame, before it applies it). An *enabled* motor would apply
   it (zero torque: the joint goes limp), which is why a bus that carries another host's
   commands is never probed;
4. ``--protocol odrive`` or none, unless ``--no-version``: Get_Version (0x00, an RTR frame) to
   each node heard, which fw 0.6 answers with its hardware and firmware versions (on 0.5 the ID
   is reserved for CANopen NMT and nothing answers; node 0's is ID 0x000).

No enable, disable, zero or mode frame is ever sent by ``hil scan``.

``hil drive`` talks to one joint of a config (its ``[[joint]]`` table): ``status`` reads it
with torque off (MIT: a zero-torque command, answered; DaMiao also its registers; ODrive: its
heartbeat and estimates) and prints the position at the joint and the ``zero_offset_rad``
that would make the present pose the joint's zero (or angle ``--at-deg``); ``--watch S``
repeats it for S seconds (turn the joint by hand: the sign says the direction). ``enable`` runs
the protocol's bring-up (MIT: zero-torque command, FC; ODrive: Clear_Errors, torque mode,
Set_Input_Torque(0), closed loop) and leaves the drive enabled at zero torque: nothing holds the
arm, and without commands the drive's own timeout takes it down again (Katz/AK limp, DaMiao
CommLoss, ODrive watchdog). ``disable``: FD / Set_Axis_State(IDLE). ``zero`` (MIT only, and only
here): FE, the present position becomes the motor's zero; AK motors then stay silent for about
a second.
"""
from __future__ import annotations

import json
import math
import sys
import time

from hil.cli.common import EXIT_FAIL, EXIT_OK, HELP
from hil.errors import HilError

DEFAULT_LISTEN_S = 0.5
ANSWER_WAIT_S = 0.05  # per probe: a motor answers within microseconds; the bus is 1 Mbit/s
DAMIAO_RIDS = {7: "MST_ID", 10: "CTRL_MODE", 21: "PMAX", 22: "VMAX", 23: "TMAX"}


def _id_range(text: str) -> list[int]:
    """``--ids``: ``1-16``, ``1,2,5`` or ``0x1-0x10``: MIT motor ids 1..0x7FE."""
    import argparse

    out: list[int] = []
    try:
        for part in text.split(","):
            lo, sep, hi = part.partition("-")
            a = int(lo, 0)
            b = int(hi, 0) if sep else a
            out += range(a, b + 1)
    except ValueError:
        raise argparse.ArgumentTypeError(f"--ids {text!r}: give ids like 1-16 or 1,2,5 (0x hex allowed)") from None
    if not out or not all(1 <= i <= 0x7FE for i in out):
        raise argparse.ArgumentTypeError(f"--ids {text!r}: MIT motor ids are 1..0x7FE")
    return sorted(set(out))


class _Link:
    """One bus, frames in and out, every received frame kept with its time. ``now()`` is the
    clock the drive sequences and freshness are judged on (CLOCK_REALTIME, as the frames' own
    timestamps; a test's link to drives on a simulated clock gives theirs)."""

    def __init__(self, interface: str, channel: str):
        from drivers.bus import BusSpec, open_bus

        self.bus = open_bus(BusSpec(interface, channel))
        self.heard: list = []

    def send(self, frames, remote: bool = False) -> None:
        import can

        for fid, data in frames:
            msg = can.Message(arbitration_id=fid, data=data, is_extended_id=False, is_remote_frame=remote,
                              dlc=8 if remote else len(data))
            self.bus.send(msg)

    def now(self) -> float:
        return time.time()

    def collect(self, seconds: float, done=None) -> list:
        """Frames received for ``seconds`` (sooner once ``done(frames)`` holds)."""
        got = []
        t_end = time.monotonic() + seconds
        while True:
            left = t_end - time.monotonic()
            if left <= 0 or (done is not None and done(got)):
                break
            msg = self.bus.recv(timeout=min(left, 0.01))
            if msg is not None and not msg.is_error_frame:
                got.append(msg)
        self.heard += got
        return got

    def close(self) -> None:
        self.bus.shutdown()


# --- hil scan ------------------------------------------------------------------------------------
def _odrive_heard(frames) -> dict[int, dict]:
    """ODrive nodes by their heartbeats: {node: what the latest says}."""
    from drivers import odrive as od

    out: dict[int, dict] = {}
    for m in frames:
        node, cmd = od.split_id(m.arbitration_id)
        if cmd == od.Cmd.HEARTBEAT and len(m.data) == 8 and not m.is_remote_frame:
            hb = od.decode_heartbeat(bytes(m.data), "0.6")
            try:
                state = od.AxisState(hb.axis_state).name
            except ValueError:
                state = f"state {hb.axis_state}"
            out[node] = {"protocol": "odrive", "id": node, "state": state, "axis_error": hb.axis_error,
                         "firmware": None}
    return out


def _is_odrive_stream(m) -> bool:
    from drivers import odrive as od

    _node, cmd = od.split_id(m.arbitration_id)
    return len(m.data) == 8 and cmd in (od.Cmd.HEARTBEAT, od.Cmd.GET_ENCODER_ESTIMATES, od.Cmd.GET_TORQUES,
                                        od.Cmd.GET_IQ, od.Cmd.GET_TEMPERATURE, od.Cmd.GET_BUS_VOLTAGE_CURRENT)


def scan(link: _Link, protocol: str | None, ids, listen_s: float = DEFAULT_LISTEN_S, probe: bool = True,
         version: bool = True) -> dict:
    """What answers on ``link`` (module doc: what is sent, in order). Returns {"devices": [...],
    "sent": [what was sent, in words], "notes": [...]}."""
    from drivers import mit, odrive as od

    sent: list[str] = []
    notes: list[str] = []
    heard = link.collect(listen_s)
    devices: list[dict] = []
    odrives = _odrive_heard(heard) if protocol in (None, "odrive") else {}
    traffic = sorted({m.arbitration_id for m in heard if not _is_odrive_stream(m)})
    heard_odrive = _odrive_heard(heard)
    if protocol in (None, "mit") and heard_odrive:
        notes.append(f"ODrive nodes {sorted(heard_odrive)} are on this bus: MIT frames would be ODrive commands "
                     "here (id 0x002 is node 0's Estop, 0x00E its Set_Input_Torque, 0x7FF node 63's "
                     "Enter_DFU_Mode), so none was sent; MIT motors are scanned on a bus of their own")
    elif protocol in (None, "mit"):
        reads = [mit.register_read(i, rid) for i in ids for rid in DAMIAO_RIDS]
        sent.append(f"DaMiao register reads (0x7FF, op 0x33, RIDs {sorted(DAMIAO_RIDS)}) to ids "
                    f"{_ids_text(ids)}")
        damiao: dict[int, dict] = {}
        for i in ids:
            link.send([f for f in reads if f[1][0] | (f[1][1] << 8) == i])
            want = set(DAMIAO_RIDS)
            got = link.collect(ANSWER_WAIT_S, lambda fs: want <= {f.data[3] for f in fs
                                                                  if _register_of(f, i) is not None})
            regs = {}
            for f in got:
                r = _register_of(f, i)
                if r is not None:
                    regs[r[0]] = r[1]
                    regs.setdefault("reply_id", f.arbitration_id)
            if regs:
                damiao[i] = regs
        for i, regs in damiao.items():
            devices.append({"protocol": "mit", "variant": "damiao", "id": i, "reply_id": regs.get("reply_id"),
                            "state": None,
                            "registers": {DAMIAO_RIDS[k]: v for k, v in regs.items() if k in DAMIAO_RIDS},
                            "firmware": None})
        rest = [i for i in ids if i not in damiao]
        if not probe:
            notes.append("--no-probe: no MIT command sent (Katz and AK motors answer only to frames)")
        elif traffic:
            notes.append(f"the bus carries traffic on {[hex(t) for t in traffic[:8]]}: another host may be "
                         "commanding motors, so no zero-torque MIT command was sent (an enabled motor would "
                         "apply it); stop that host, or rely on the DaMiao register reads")
        elif rest:
            sent.append(f"one zero-torque MIT command (7F FF 7F F0 00 00 07 FF) to each of ids {_ids_text(rest)}, "
                        "one at a time")
            for i in rest:
                link.send([(i, _zero_command())])
                got = link.collect(ANSWER_WAIT_S, lambda fs: any(f.data and f.data[0] == (i & 0xFF) for f in fs))
                reply = next((f for f in got if f.data and f.data[0] == (i & 0xFF) and len(f.data) in (6, 8)), None)
                if reply is None:
                    continue
                n = len(reply.data)
                dev = {"protocol": "mit", "variant": "katz or ak" if n == 6 else "ak", "id": i,
                       "reply_id": reply.arbitration_id, "reply_bytes": n, "state": None, "firmware": None}
                if n == 8:
                    dev |= {"temperature_c": reply.data[6], "error": reply.data[7],
                            "error_text": _AK_ERROR.get(reply.data[7], "unknown")}
                devices.append(dev)
    if odrives and version and protocol in (None, "odrive"):
        nodes = sorted(odrives)
        sent.append(f"Get_Version (0x00, RTR) to ODrive nodes {nodes}")
        link.send([(od.arbitration_id(n, od.Cmd.GET_VERSION), b"") for n in nodes], remote=True)
        got = link.collect(ANSWER_WAIT_S * 2)
        for f in got:
            node, cmd = od.split_id(f.arbitration_id)
            if cmd == od.Cmd.GET_VERSION and node in odrives and len(f.data) == 8 and not f.is_remote_frame:
                d = bytes(f.data)
                odrives[node]["firmware"] = f"{d[4]}.{d[5]}.{d[6]}" + (" (unreleased)" if d[7] else "")
                odrives[node]["hardware"] = f"{d[1]}.{d[2]}.{d[3]}"
    devices += [odrives[n] for n in sorted(odrives)]
    if protocol in (None, "odrive") and not odrives:
        notes.append(f"no ODrive heartbeat in {listen_s:g} s (heartbeat_msg_rate_ms 0 turns them off)")
    return {"devices": devices, "sent": sent, "notes": notes}


_AK_ERROR = {0: "none", 1: "over-temperature", 2: "over-current", 3: "over-voltage", 4: "under-voltage",
             5: "encoder fault", 6: "phase-current unbalance"}


def _zero_command() -> bytes:
    """p = v = kp = kd = 0 and t_ff = 0 on the Katz ranges (any motor's ranges give these raw
    mid-points for the symmetric fields: 0x7FFF, 0x7FF, 0, 0, 0x7FF)."""
    return bytes((0x7F, 0xFF, 0x7F, 0xF0, 0x00, 0x00, 0x07, 0xFF))


def _register_of(f, can_id: int):
    from drivers import mit

    return mit.parse_register_reply(bytes(f.data), can_id)


def _ids_text(ids) -> str:
    ids = list(ids)
    if ids == list(range(ids[0], ids[-1] + 1)) and len(ids) > 2:
        return f"{ids[0]}-{ids[-1]}"
    return ",".join(str(i) for i in ids)


def format_scan(channel: str, result: dict) -> str:
    lines = [f"hil scan on {channel}: {len(result['devices'])} device(s)"]
    for d in result["devices"]:
        if d["protocol"] == "odrive":
            fw = d["firmware"] or "not answered (fw 0.5, or Get_Version not sent)"
            lines.append(f"  odrive node {d['id']}: {d['state']}, axis error 0x{d['axis_error']:X}, firmware {fw}")
        elif d["variant"] == "damiao":
            r = d["registers"]
            mode = r.get("CTRL_MODE")
            lines.append(f"  mit damiao id 0x{d['id']:X}: replies on 0x{d['reply_id']:X}, CTRL_MODE {mode}"
                         f"{' (MIT)' if mode == 1 else ' (not MIT: set register 10 to 1)'}, PMAX {r.get('PMAX')}, "
                         f"VMAX {r.get('VMAX')}, TMAX {r.get('TMAX')}")
        else:
            extra = (f", {d['temperature_c']} degC, error {d['error']} ({d['error_text']})" if "error" in d else "")
            lines.append(f"  mit {d['variant']} id 0x{d['id']:X}: replies on 0x{d['reply_id']:X} with "
                         f"{d['reply_bytes']} bytes{extra} (state: Katz/AK replies do not say)")
    lines += [f"  sent: {s}" for s in result["sent"]] or ["  sent: nothing (listened only)"]
    lines += [f"  note: {n}" for n in result["notes"]]
    return "\n".join(lines)


def _cmd_scan(args) -> int:
    link = _Link(args.interface, args.channel)
    try:
        result = scan(link, args.protocol, args.ids, args.listen, probe=not args.no_probe,
                      version=not args.no_version)
    finally:
        link.close()
    if args.json:
        print(json.dumps({"channel": args.channel, **result}))
    else:
        print(format_scan(args.channel, result))
    return EXIT_OK if result["devices"] else EXIT_FAIL


# --- hil drive -----------------------------------------------------------------------------------
def _joint(cfg, name: str):
    names = [j.name for j in cfg.joints]
    if not cfg.joints:
        raise HilError("the config has no [[joint]] tables (hil-arm drives): hil drive talks to MIT and ODrive joints")
    if name not in names:
        raise HilError(f"joint {name!r} is not in the config; its joints are {names}")
    return cfg.joints[names.index(name)]


def _play(link: _Link, proto, steps, what: str) -> list[str]:
    """A bring-up or shut-down sequence on one bus (as the loop plays it, without a cycle)."""
    from drivers.drive_protocol import SequenceRunner

    run = SequenceRunner(steps, proto.waiting_for, proto.keepalive_frames)
    while not run.done:
        link.send(run.due(link.now()))
        for m in link.collect(0.002):
            proto.feed(m.arbitration_id, bytes(m.data), m.timestamp or link.now())
        run.poll(link.now())
    if run.failed is not None:
        raise HilError(f"{what}: {run.failed}")
    return run.notes


def drive_status(link: _Link, proto, joint) -> dict:
    """The joint read with torque off (module doc): position at the joint and at the device,
    state, fault, temperatures, and the zero offset of the present pose."""
    from drivers.drive_protocol import Until

    t0 = link.now()
    notes: list[str] = []
    if joint.protocol == "mit":
        if joint.variant == "damiao":
            link.send(proto.register_reads())
            for m in link.collect(ANSWER_WAIT_S * 2, lambda _f: not proto.waiting_for(Until.RANGES_READ, t0)):
                proto.feed(m.arbitration_id, bytes(m.data), link.now())
            try:  # (the motor's own ranges decode its reply)
                notes = proto.adopt_registers()
            except HilError as exc:  # not in MIT mode: said, and its reply is not trusted
                notes = [str(exc)]
        link.send(proto.keepalive_frames(t0))
        for m in link.collect(ANSWER_WAIT_S * 2, lambda _f: proto.complete):
            proto.feed(m.arbitration_id, bytes(m.data), link.now())
    else:
        for m in link.collect(0.35, lambda _f: not proto.waiting_for(Until.ANSWERED, t0)
                              and not proto.waiting_for(Until.PRESENT, t0)):
            proto.feed(m.arbitration_id, bytes(m.data), link.now())
    rep = proto.finish(link.now())
    answered = rep.joint_fresh[0] or (joint.protocol == "odrive" and rep.age_s[0] < 0.35)
    q = float(rep.q[0])
    g = joint.gear_ratio if joint.reports == "motor" else 1.0
    p_dev = joint.position_to_device(q) if answered else math.nan
    out = {"joint": joint.name, "protocol": joint.protocol, "variant": joint.variant, "answered": bool(answered),
           "state": rep.drive_state[0].name.lower(), "fault": rep.fault[0].name.lower(),
           "vendor_fault": rep.vendor_fault[0], "q_rad": q if answered else None,
           "q_deg": math.degrees(q) if answered else None, "device_position_rad": p_dev if answered else None,
           "temperature_motor_c": _num(rep.temperature_motor[0]),
           "temperature_driver_c": _num(rep.temperature_driver[0]),
           "zero_offset_rad_for_this_pose": (p_dev / g) if answered else None, "notes": notes}
    if joint.protocol == "mit" and joint.variant == "damiao" and proto.registers[0]:
        out["registers"] = {DAMIAO_RIDS.get(k, str(k)): v for k, v in proto.registers[0].items()}
    return out


def _num(x) -> float | None:
    return None if x != x else float(x)


def format_status(s: dict, at_deg: float | None, joint) -> str:
    if not s["answered"]:
        return (f"{s['joint']} ({s['protocol']} {s['variant']}): no answer (check the bus, ids "
                f"0x{joint.command_id:X}, bitrate; AK motors are silent ~1 s after a zero)")
    line = "".join(f"note: {n}\n" for n in s["notes"])
    line += (f"{s['joint']} ({s['protocol']} {s['variant']}): {s['state']}, fault {s['fault']} "
            f"(0x{s['vendor_fault']:X}); q = {s['q_deg']:+.3f} deg ({s['q_rad']:+.5f} rad) at the joint, "
            f"device {s['device_position_rad']:+.5f} rad")
    if s["temperature_motor_c"] is not None:
        line += f", motor {s['temperature_motor_c']:.0f} degC"
    z = s["zero_offset_rad_for_this_pose"]
    if at_deg is not None:
        z = z - joint.direction * math.radians(at_deg)
        line += f"\n  zero_offset_rad = {z:.6f} makes this pose {at_deg:g} deg (direction {joint.direction:+d})"
    else:
        line += f"\n  zero_offset_rad = {z:.6f} makes this pose the joint's zero"
    return line


def _cmd_drive(args) -> int:
    from drivers.drive_set import make_protocol
    from hil.config import load_config

    cfg = load_config(args.config)
    joint = _joint(cfg, args.joint)
    if args.action != "status" and (args.watch is not None or args.at_deg is not None):
        raise HilError("--watch and --at-deg go with status")
    if args.action == "zero" and joint.protocol != "mit":
        raise HilError(f"joint {joint.name}: zero writes an MIT motor's zero (FF x7 FE); an ODrive keeps its "
                       "calibration: set zero_offset_rad in the config (hil drive JOINT status prints it)")
    link = _Link(args.interface or cfg.bus.interface, joint.channel)
    proto = make_protocol([joint])
    try:
        if args.action == "status":
            t_end = time.monotonic() + (args.watch or 0.0)
            while True:
                s = drive_status(link, proto, joint)
                print(json.dumps(s) if args.json else format_status(s, args.at_deg, joint), flush=True)
                if time.monotonic() >= t_end:
                    return EXIT_OK if s["answered"] else EXIT_FAIL
                time.sleep(0.1)
        result = drive_action(link, proto, joint, args.action)
    finally:
        link.close()
    print(json.dumps(result) if args.json else result["text"])
    return EXIT_OK if result["ok"] else EXIT_FAIL


def drive_action(link: _Link, proto, joint, action: str) -> dict:
    """enable, disable or zero one joint (module doc); {"action", "state", "notes", "text"}."""
    from drivers.drive_protocol import split_at_enable

    notes: list[str] = []
    if action == "enable":
        notes += _play(link, proto, split_at_enable(proto.bringup())[0], "bring-up")
        if hasattr(proto, "adopt_registers"):
            notes += proto.adopt_registers()
        notes += _play(link, proto, split_at_enable(proto.bringup())[1], "enable")
        text = (f"{joint.name}: enabled at zero torque; nothing holds the arm, and without commands the drive's "
                f"own timeout ({joint.timeout_s:g} s) takes it down again")
    elif action == "disable":
        notes += _play(link, proto, proto.shutdown(), "disable")
        text = f"{joint.name}: disabled"
    else:
        from drivers.drive_protocol import Step, Until

        notes += _play(link, proto, (Step("set zero (FF x7 FE)", lambda: proto.zero_frames(0), Until.ANSWERED, 0.5),),
                       "zero")
        text = (f"{joint.name}: the present position is now the motor's zero; set zero_offset_rad = 0 for it in "
                "the config if this pose is the joint's zero")
        if joint.variant == "ak":
            text += "; AK motors stay silent for about 1 s after a zero: wait before the next command"
    rep = proto.finish(link.now())
    state = rep.drive_state[0].name.lower()
    failed = [n for n in notes if " within " in n]  # an optional step that timed out (shut-down)
    if failed:
        text = f"{joint.name}: {action} not confirmed: {'; '.join(failed)}"
    return {"joint": joint.name, "action": action, "state": state, "ok": not failed, "notes": notes, "text": text}


def register(sub) -> None:
    """Add ``scan`` and ``drive`` to ``hil``'s sub-parsers."""
    from hil.cli.common import positive_float

    sc = sub.add_parser("scan", help=HELP["scan"], description=__doc__.split("\n\n")[0])
    sc.add_argument("--channel", required=True, help="the bus, e.g. can0")
    sc.add_argument("--protocol", choices=("mit", "odrive"), help="look for one protocol only [default both]")
    sc.add_argument("--interface", choices=("socketcan", "virtual", "inproc"), default="socketcan")
    sc.add_argument("--ids", type=_id_range, default=list(range(1, 17)), metavar="IDS",
                    help="MIT motor ids to ask, e.g. 1-16 or 1,2,5 [default 1-16]")
    sc.add_argument("--listen", type=positive_float("--listen"), default=DEFAULT_LISTEN_S, metavar="S",
                    help=f"seconds to listen first (ODrive heartbeats, other traffic) [default {DEFAULT_LISTEN_S:g}]")
    sc.add_argument("--no-probe", action="store_true",
                    help="send no zero-torque MIT command (Katz and AK motors then stay unseen)")
    sc.add_argument("--no-version", action="store_true", help="send no ODrive Get_Version request")
    sc.add_argument("--json", action="store_true", help="print one JSON object")
    sc.set_defaults(func=_cmd_scan)

    dr = sub.add_parser("drive", help=HELP["drive"], description=__doc__.split("\n\n")[0])
    dr.add_argument("joint", metavar="JOINT", help="the joint's name in the config's [[joint]] tables")
    dr.add_argument("action", choices=("enable", "disable", "zero", "status"))
    dr.add_argument("--config", required=True, help="the TOML config with the [[joint]] tables")
    dr.add_argument("--interface", choices=("socketcan", "virtual", "inproc"),
                    help="default: the config's [bus] interface")
    dr.add_argument("--watch", type=positive_float("--watch"), metavar="S",
                    help="status: repeat for S seconds, 10 a second (turn the joint by hand)")
    dr.add_argument("--at-deg", type=float, metavar="Q",
                    help="status: the joint's true angle at this pose [deg]; prints the zero_offset_rad for it")
    dr.add_argument("--json", action="store_true", help="print JSON")
    dr.set_defaults(func=_cmd_drive)


def main(argv=None) -> int:  # pragma: no cover - through hil.cli
    from hil.cli.main import main as hil_main

    return hil_main(["scan", *(argv or sys.argv[1:])])
