"""The simulated drives of a ``[[joint]]`` config as their own process: ``hil sim --protocol mit|odrive``.

:class:`DriveServer` puts the arm's device twins (:class:`~sim_target.drive_twins.DriveTwins`:
MIT motors, ODrive axes, one plant) on real buses, one per channel the joints name, on the
``realtime`` clock (the devices' time is the monotonic clock since start: no SYNC tells a
command-reply or streamed drive when a cycle begins). Each turn (:meth:`DriveServer.turn`) reads
every bus, hands each frame to its channel's twins and sends what they answer, then brings the
twins to the present: ODrive's heartbeats and estimates go out on their own schedule, and each
drive's own timeout reacts (Katz/AK limp, DaMiao CommLoss latched, ODrive IDLE with
WATCHDOG_TIMER_EXPIRED), each reaction said once on stderr and kept for the summary.

Between turns it waits on the buses (``select`` on the sockets, or a blocking ``recv`` on the
in-process buses), never longer than until the next thing a twin does on its own
(:meth:`DriveTwins.next_event_s`), so it neither spins a core nor lets a stream fall behind.

Scripted faults (:class:`~sim_target.drive_faults.DriveFaultSpec`: drop, delay, silent, corrupt,
fault_code) are applied to what leaves, by joint, counting each joint's commands as its cycles.

``hil sim --protocol cia402|moteus`` serves the CiA 402 and moteus twins and the config's ``[ft]``
Robotous RFT the same way (:class:`~sim_target.served_twins.ServedTwins`; their ``fault_code``
faults :class:`~sim_target.served_twins.TwinFaults`).
"""
from __future__ import annotations

import select
import sys
import threading
from typing import Callable, Mapping, Sequence

import can

from sim_target.drive_twins import DriveTwins
from sim_target.drive_faults import DriveFaultInjector, DriveFaultSpec
from sim_target.served_twins import RPDO_TIMEOUT_EMCY, SERVED_PROTOCOLS, ServedTwins, TwinFaults

MAX_WAIT_S = 0.05  # a turn at least this often (the stop flag, a plant that must follow the clock)
EVENT_SLACK_S = 1e-4  # wake this long after a twin's next event, so that it has fallen due


def twin_spec(s):
    """The twins' plant settings of a config's ``[sim]`` section ``s`` (hil.config.SimConfig;
    as hil.service.sim_spec, which this layer does not import)."""
    from sim_target.plant import ForcePulse, WallSpec
    from sim_target.target import SimSpec

    return SimSpec(wall=WallSpec(s.wall_x_m, s.wall_stiffness_n_m, s.wall_damping_n_s_m), substeps=s.substeps,
                   watchdog_s=s.watchdog_ms / 1e3, pulses=tuple(ForcePulse(p[0], p[1], (p[2], p[3], p[4]))
                                                              for p in s.pulses), payload_kg=s.payload_kg)


def channels_of_joints(joints) -> tuple[str, ...]:
    """The channels the joints name, in the order they first appear."""
    out: list[str] = []
    for j in joints:
        if j.channel not in out:
            out.append(j.channel)
    return tuple(out)


def receive_ids(joints, channel: str, ft=None) -> tuple[int, ...]:
    """Every ID the drives on ``channel`` read (the kernel filters of the device side): MIT
    command ids (and 0x7FF, DaMiao's registers), every CANSimple command of each ODrive node;
    CiA 402: NMT, SYNC, each node's RPDO and SDO request; the ``[ft]`` sensor's command ID.
    A channel with moteus servos has no filter, () (their commands are 29-bit IDs, the filters
    11-bit ones: the twin drops what is not addressed to a servo of its own)."""
    from drivers import cia402 as c4, mit, odrive as od

    ids: set[int] = set()
    for j in joints:
        if j.channel != channel:
            continue
        if j.protocol == "moteus":
            return ()
        if j.protocol == "mit":
            ids.add(j.command_id)
            if j.variant == "damiao":
                ids.add(mit.DAMIAO_REGISTER_ID)
        elif j.protocol == "cia402":
            ids |= {c4.NMT_ID, c4.SYNC_ID, c4.RPDO1_BASE + j.command_id, c4.SDO_RX_BASE + j.command_id}
        else:
            ids |= {od.arbitration_id(j.command_id, c) for c in od.Cmd}
    if _serves_ft(ft) and ft.channel == channel:
        ids.add(ft.rx_id)
    return tuple(sorted(ids))


def _serves_ft(ft) -> bool:
    return ft is not None and str(ft.device) != "none"


class DriveServer:
    """The device twins of an arm's ``[[joint]]`` drives behind ``buses`` ({channel: the device
    end of that bus}), served on the realtime clock (module doc). ``model``, ``joints`` (the
    JointSpecs in the arm's order), ``q0`` [rad], ``spec`` (:func:`twin_spec`), ``period_s`` (the
    controller's) and ``torque_limits_nm`` as for :class:`DriveTwins`. ``faults``: a script;
    ``say``: where the reactions and the injected faults are told (stderr by default).
    ``clock``: ``realtime`` (hil sim); ``lockstep`` for tests that step the devices' time by
    hand (``server.twins.advance(n)``) between turns. ``ft``: the config's ``[ft]``
    (hil.config.FtConfig), its sensor served beside CiA 402 or moteus drives, reading the plant
    as mounted, with the tool's weight under ``gravity`` [m/s^2]."""

    def __init__(self, model, joints, q0, spec, period_s: float, torque_limits_nm, buses: Mapping[str, can.BusABC],
                 faults: Sequence[DriveFaultSpec] = (), say: Callable[[str], None] | None = None,
                 clock: str = "realtime", ft=None, gravity=(0.0, 0.0, -9.81)):
        from drivers.fast_bus import fast_bus

        if not joints:
            raise ValueError("no [[joint]] drives to serve (a hil-arm arm is hil sim --protocol hil's)")
        self.joints = tuple(joints)
        kinds = {j.protocol for j in self.joints}
        served = bool(kinds & set(SERVED_PROTOCOLS)) or _serves_ft(ft)
        if served and kinds - set(SERVED_PROTOCOLS):
            raise ValueError(f"joints of {sorted(kinds)}: hil sim serves CiA 402 and moteus drives (and an [ft] "
                             "sensor beside them) apart from MIT-mode and ODrive ones; one protocol an arm")
        self.channels = channels_of_joints(self.joints)
        if _serves_ft(ft) and ft.channel not in self.channels:
            self.channels += (ft.channel,)
        self.buses = {c: fast_bus(buses[c]) for c in self.channels}
        if served:
            self.twins = ServedTwins(model, self.joints, q0, spec, period_s, dict(self.buses), torque_limits_nm,
                                     clock=clock, ft=ft if _serves_ft(ft) else None, gravity=gravity)
            self.faults = TwinFaults(faults, self.joints, has_ft=_serves_ft(ft), counting=self.twins.in_operation)
        else:
            self.twins = DriveTwins(model, self.joints, q0, spec, period_s, dict(self.buses), torque_limits_nm,
                                    clock=clock)
            self.faults = DriveFaultInjector(faults, self.joints)
        self._served = served
        self.say = say or (lambda text: print(f"hil sim: {text}", file=sys.stderr, flush=True))
        self.turns = self.frames_in = self.frames_out = self.send_failures = 0
        self.reactions: list[dict] = []  # each drive's timeout reaction, as it happened
        self._last_state = {r["joint"]: r["state"] for r in self.twins.joint_report()}
        self._filenos = None
        try:
            self._filenos = [b.fileno() for b in self.buses.values()]
        except (NotImplementedError, AttributeError, OSError):
            self._filenos = None

    # --- one turn --------------------------------------------------------------------------------
    def turn(self) -> int:
        """Every bus read; each frame to its twins, the answers sent; the twins brought to the
        present (streams, timeouts); fault codes set or cleared; reactions noted. Returns the
        frames sent."""
        twins, faults = self.twins, self.faults
        sent = 0
        for channel, bus in self.buses.items():
            out: list[tuple[int, bytes]] = []
            for msg in bus.drain():
                out += self._answer(channel, msg)
            out += faults.outgoing(channel, twins.tick(channel), twins.t)
            if out:
                sent += self._send(channel, out)
        if faults.has_codes:
            self._apply_codes()
        self._note_reactions()
        self.turns += 1
        self.frames_out += sent
        return sent

    def _answer(self, channel: str, msg) -> list[tuple[int, bytes]]:
        """One received frame to the faults (a command counted, delayed frames due) and the twins:
        what to send for it."""
        if msg.is_error_frame or msg.is_remote_frame:
            return []
        self.frames_in += 1
        faults = self.faults
        fid, data = msg.arbitration_id, bytes(msg.data)
        out = faults.command(channel, fid, data)
        if faults.has_codes:
            self._apply_codes()
        return out + faults.outgoing(channel, self.twins.handle(channel, fid, data), self.twins.t)

    def _send(self, channel: str, frames: list[tuple[int, bytes]]) -> int:
        from drivers.frame import frames_of

        errors = self.buses[channel].send_many(frames_of(frames))
        failed = 0 if errors is None else sum(e is not None for e in errors)
        self.send_failures += failed
        if self._served:
            self.twins.note_sent(channel, frames)
        return len(frames) - failed

    def _apply_codes(self) -> None:
        for k, code in self.faults.codes(self.twins.t):
            self.twins.set_fault_code(k, code)
            if k == len(self.joints):  # (TwinFaults: the F/T sensor)
                self.say(f"fault injected: the F/T sensor ({self.twins.ft_twin_name}) "
                         + (f"overloaded (bits 0x{code:02X})" if code else "overload cleared"))
                continue
            j = self.joints[k]
            self.say(f"fault injected: joint {j.name} ({j.protocol} {j.variant}) "
                     + (f"reports code 0x{code:X}" if code else "fault code cleared"))

    def _note_reactions(self) -> None:
        """A drive whose state changed on its own (its timeout): told once, kept."""
        for r in self.twins.joint_report():
            before = self._last_state.get(r["joint"])
            if r["state"] == before:
                continue
            self._last_state[r["joint"]] = r["state"]
            reaction = None
            if r["state"] == "limp":
                reaction = "limp (gains zeroed: no torque)"
            elif r["state"] == "commloss":
                reaction = "CommLoss latched (ERR 0xD, torque off until FB or enable)"
            elif r["state"] == "idle" and before == "closed_loop_control" and r["code"] & _watchdog_bit(r):
                reaction = "IDLE with WATCHDOG_TIMER_EXPIRED"
            elif r["state"] == "fault" and r["protocol"] == "cia402" and r["code"] == RPDO_TIMEOUT_EMCY:
                reaction = "FAULT, EMCY 0x8250 (RPDO timeout: torque off until a fault reset)"
            elif r["state"] == "timeout" and r["protocol"] == "moteus":
                reaction = "mode 11 (timeout) latched (damped, position commands ignored until a stop)"
            if reaction is None:
                continue
            t = self.twins.t
            self.reactions.append({"joint": r["joint"], "reaction": r["state"], "code": r["code"],
                                   "last_command_s": round(r["last_command_s"], 6), "detected_s": round(t, 6)})
            self.say(f"joint {r['joint']} ({r['protocol']} {r['variant']}): no command for "
                     f"{1e3 * (t - r['last_command_s']):.1f} ms: {reaction}")

    # --- serving --------------------------------------------------------------------------------
    def wait(self, max_s: float = MAX_WAIT_S) -> None:
        """Block until a frame is waiting on a bus or the next twin event falls due (at most
        ``max_s``). On in-process buses without file descriptors, a frame that arrives is read
        at the next turn (it is left waiting here)."""
        timeout = max_s
        nxt = self.twins.next_event_s()
        if nxt is not None:
            timeout = min(timeout, max(0.0, nxt - self.twins.t) + EVENT_SLACK_S)
        if self._filenos is not None:
            select.select(self._filenos, [], [], timeout)
            return
        first = next(iter(self.buses.values()))
        msg = first.recv(timeout=timeout if len(self.buses) == 1 else min(timeout, 1e-3))
        if msg is not None:  # (read here to block: handed on at once)
            self._pending(first, msg)

    def _pending(self, bus, msg) -> None:
        channel = next(c for c, b in self.buses.items() if b is bus)
        out = self._answer(channel, msg)
        if out:
            self.frames_out += self._send(channel, out)

    def serve(self, stop: threading.Event, duration_s: float | None = None) -> None:
        """Turns until ``stop`` is set (or ``duration_s`` of the devices' time has passed)."""
        while not stop.is_set():
            if duration_s is not None and self.twins.t >= duration_s:
                break
            self.turn()
            self.wait()

    def summary(self) -> dict:
        """What the drives did (``hil sim --json``); with an [ft] sensor served, ``ft`` too
        (streaming, the samples sent, and how many were flagged overloaded)."""
        out = {"protocols": sorted({j.protocol for j in self.joints}), "channels": list(self.channels),
               "devices_time_s": round(self.twins.t, 6), "plant_time_s": round(self.twins.plant.t, 6),
               "turns": self.turns, "frames_in": self.frames_in, "frames_out": self.frames_out,
               "send_failures": self.send_failures, "joints": self.twins.joint_report(),
               "reactions": list(self.reactions), "faults_injected": dict(self.faults.counts)}
        if isinstance(self.twins, ServedTwins) and self.twins.ft_twin is not None:
            out["ft"] = self.twins.ft_report()
        return out


def _watchdog_bit(report: dict) -> int:
    from drivers import odrive as od

    return int(od.OdriveError.WATCHDOG_TIMER_EXPIRED if report["variant"] == "0.6"
               else od.AxisError05.WATCHDOG_TIMER_EXPIRED)


def open_device_buses(joints, interface: str, bitrate: int = 1_000_000, fd: bool = False,
                      ft=None, data_bitrate: int = 5_000_000) -> dict[str, can.BusABC]:
    """The device end of every channel the joints (and the served ``[ft]`` sensor) name, on
    ``interface``, filtered to the IDs the devices read; ``fd``: CAN FD (``[bus] fd``: moteus)."""
    from drivers.bus import BusSpec, open_bus

    channels = channels_of_joints(joints)
    if _serves_ft(ft) and ft.channel not in channels:
        channels += (ft.channel,)
    out = {}
    try:
        for channel in channels:
            out[channel] = open_bus(BusSpec(interface, channel, fd, bitrate, data_bitrate,
                                            receive_ids=receive_ids(joints, channel, ft), receive_timestamps=False))
    except BaseException:
        for bus in out.values():
            bus.shutdown()
        raise
    return out
