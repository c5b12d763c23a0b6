"""N simulated motor drives and a F/T sensor on one CAN bus: the hardware stand-in.

Each SYNC advances the plant — exactly one period (``mode = "lockstep"``: deterministic, for CI)
or up to the wall clock in whole periods (``"realtime"``: true HIL timing; :meth:`SimTarget.tick`
also advances it between SYNCs, so an arm whose controller stopped still falls and its watchdog
still trips) — under the torques commanded since the last one. Then every drive replies with
its joint state and the sensor with one F/T sample (classic frames, or one packed CAN FD frame
each with ``fd=True``), all carrying the SYNC's counter as their sample counter.

Drives: disabled / enabled / fault state machine driven by NMT commands; torque limits; a
watchdog that latches a fault (code WATCHDOG) and removes torque when no valid torque command
came for ``watchdog_s`` [s] of plant time, until RESET_FAULT; heartbeats with state, fault code
and protocol version every ``heartbeat_period_s`` and after every NMT command.

The watchdog arms on a drive's first command that applies torque after ENABLE (mode TORQUE), as
moteus's does (its timeout runs only in a mode a command selected; stopped has none), and from
then on every valid command feeds it. An enabled drive that has applied no torque yet has none to
remove, so a controller slow between ENABLE and its first cycle (imports finishing, a Zenoh
session starting, a slow machine) does not trip it; DISABLE, a fault and RESET_FAULT disarm it.

Frames from the controller are checked end to end (CRC, counter sequence) and rejected whole.
Replies pass through the scripted :class:`~sim_target.faults.FaultInjector`. With ``wire`` set,
every frame — received or sent — occupies the bus for its worst-case duration at the
configured bit rate(s) (:mod:`drivers.bus_load`), and replies are released only when the
emulated bus has carried them: an overloaded bus shows up as late frames. The bus side (serving a
bus, the emulated wire) is the base :class:`~sim_target.target_bus.TargetBus`; the settings are
:class:`~sim_target.sim_spec.SimSpec`.
"""
from __future__ import annotations

import collections
import operator
import time
from typing import Callable

import can
import numpy as np

from control.model import RobotModel
from drivers.cycle_frames import TxCounters
from drivers.e2e import E2EChecker, E2EStatus
from drivers.frame import Frame, frames_of
from drivers.protocol import (
    ID_FT_FD,
    ID_FT_FORCE,
    ID_FT_TORQUE,
    ID_HEARTBEAT,
    ID_STATE_FD,
    ID_SYNC,
    DriveState,
    FaultCode,
    FrameKind,
    NmtCommand,
    Protocol,
    TorqueMode,
)
from drivers.sender import SafeSender
from hil.errors import ProtocolError
from sim_target.faults import FaultInjector
from sim_target.plant import Plant
from sim_target.sensors import FtSensor, JointSensors
from sim_target.sim_spec import SimSpec
from sim_target.target_bus import TargetBus

FAULT_NONE = int(FaultCode.NONE)
FAULT_WATCHDOG = int(FaultCode.WATCHDOG)
FAULT_POSITION_LIMIT = int(FaultCode.POSITION_LIMIT)
POSITION_RANGE_RAD = 8.388607
VELOCITY_RANGE_RAD_S = 83.88607
_ZERO3 = np.zeros(3)
_ZERO3.setflags(write=False)


class Drive:
    """One joint's drive: state machine, latched fault, last valid command, watchdog."""

    def __init__(self) -> None:
        self.state = DriveState.DISABLED
        self.fault_code = FAULT_NONE
        self.torque_cmd = 0.0
        self.mode = TorqueMode.OFF
        self.last_cmd_t = 0.0
        self.armed = False  # the watchdog runs: a torque-applying command came since ENABLE

    def applied_torque(self, limit: float) -> float:
        if self.state is DriveState.ENABLED and self.mode is TorqueMode.TORQUE:
            t = self.torque_cmd  # np.clip of a float, as comparisons (min and max calls parse arguments)
            return float(-limit if t < -limit else limit if t > limit else t)
        return 0.0

    def trip(self, code: int) -> None:
        """Latch a fault: torque off until RESET_FAULT."""
        self.state, self.fault_code, self.torque_cmd, self.mode = DriveState.FAULT, code, 0.0, TorqueMode.OFF
        self.armed = False


class SimTarget(TargetBus):
    """Reacts to frames from the controller; ``serve(bus)`` drains the bus and replies.

    clock: wall clock [s] for realtime mode and wire-time emulation (monotonic by default).
    """

    def __init__(self, model: RobotModel, protocol: Protocol, period_s: float, q0, spec: SimSpec,
                 clock: Callable[[], float] = time.monotonic):
        if not period_s > 0:
            raise ValueError(f"period_s must be > 0, got {period_s}")
        self.protocol = protocol
        self.period_s = period_s
        self.spec = spec
        n = protocol.n_joints
        self.plant = Plant(model, q0, spec.wall, spec.substeps, spec.friction, spec.payload_kg,
                           spec.pulses, spec.integrator)
        self.drives = [Drive() for _ in range(n)]
        lim = spec.torque_limit_nm
        self.torque_limits = tuple(float(v) for v in lim) if isinstance(lim, (tuple, list)) else (float(lim),) * n
        if len(self.torque_limits) != n:
            raise ValueError(f"torque_limit_nm has {len(self.torque_limits)} values for {n} joints")
        self.e2e = E2EChecker()
        self.rejected_frames = 0
        self.syncs = 0
        self.joint_sensors = JointSensors(spec.sensors, n)
        self.ft_sensor = FtSensor(spec.sensors)
        self.faults = FaultInjector(spec.faults, protocol)
        self.clock = clock
        self.tx_counters = TxCounters()
        self._next_heartbeat_t = 0.0
        self._t0_wall: float | None = None
        self._outbox: collections.deque[tuple[float, can.Message]] = collections.deque()
        self._bus_free_t = 0.0
        self.sender: SafeSender | None = None
        self._polled: can.BusABC | None = None  # the bus serve() last read, and its recv_nowait
        self._poll = None
        # (joint, plant time of its last command [s], plant time the watchdog tripped [s])
        self.watchdog_trips: list[tuple[int, float, float]] = []
        self._state_fd = protocol.codec(ID_STATE_FD)
        names = self._state_fd.payload_names
        self._state_fd_idx = tuple((names.index(f"J{j + 1}_State"), names.index(f"J{j + 1}_Position"),
                                    names.index(f"J{j + 1}_Velocity")) for j in range(n))
        self.last_ft_reading = np.zeros(6)
        # The hot paths of a cycle, from the DBC once: classic replies encoded positionally
        # (the compiled encode_seq; ``order`` puts our values in the DBC's payload order) and
        # torque commands and SYNC decoded without building a dict of signals.
        self._state_enc = tuple((fid, protocol.codec(fid).encode_seq,
                                 self._order(protocol.codec(fid), ("State", "Position", "Velocity")))
                                for fid in protocol.joint_state_ids())
        self._ft_enc = tuple((fid, protocol.codec(fid).encode_seq,
                              self._order(protocol.codec(fid), ("Status",) + axes))
                             for fid, axes in ((ID_FT_FORCE, ("Fx", "Fy", "Fz")), (ID_FT_TORQUE, ("Tx", "Ty", "Tz"))))
        self._torque_rx = {}
        for j, fid in enumerate(protocol.torque_ids()):
            c = protocol.codec(fid)
            self._torque_rx[fid] = (j, c.decode_values, c.index["Torque"], c.index["Mode"], c.counter_index)
        self._sync_rx = protocol.codec(ID_SYNC)

    @staticmethod
    def _order(codec, ours: tuple[str, ...]):
        """values in ``ours`` order -> the same values in the codec's payload order."""
        if sorted(codec.payload_names) != sorted(ours):
            raise ProtocolError(f"{codec.name}: expected signals {sorted(ours)}, has {list(codec.payload_names)}")
        idx = [ours.index(name) for name in codec.payload_names]
        return operator.itemgetter(*idx) if len(idx) > 1 else (lambda v, i=idx[0]: (v[i],))

    # --- frame handling (pure reaction: returns the frames to send) ----------------------------
    @staticmethod
    def _frame(frame_id: int, data: bytes) -> can.Message:
        return Frame(frame_id, data)

    def handle(self, msg: can.Message) -> list[can.Message]:
        """React to one frame from the controller; returns the replies (after fault injection)."""
        if msg.is_error_frame or msg.is_remote_frame:
            return []
        fid = msg.arbitration_id
        rx = self._torque_rx.get(fid)
        if rx is not None:  # a classic torque command: the path below, without a dict of signals
            j, decode, i_torque, i_mode, i_counter = rx
            try:
                v = decode(msg.data)
            except ProtocolError:
                self.rejected_frames += 1
                return []
            if self.e2e.check(fid, v[i_counter]) is not E2EStatus.OK:
                self.rejected_frames += 1
                return []
            self._command(j, v[i_torque], v[i_mode])
            return []
        if fid == ID_SYNC:
            try:
                v = self._sync_rx.decode_values(msg.data)
            except ProtocolError:
                self.rejected_frames += 1
                return []
            return self._on_sync(v[self._sync_rx.counter_index])
        try:
            dec = self.protocol.decode(msg.arbitration_id, msg.data)
        except ProtocolError:
            self.rejected_frames += 1
            return []
        if dec.kind is FrameKind.SYNC:
            return self._on_sync(dec.counter)
        if dec.kind is FrameKind.TORQUE or dec.kind is FrameKind.TORQUE_FD:
            if self.e2e.check(msg.arbitration_id, dec.counter) is not E2EStatus.OK:
                self.rejected_frames += 1
                return []
            s = dec.signals
            if dec.kind is FrameKind.TORQUE:
                if dec.joint < len(self.drives):
                    self._command(dec.joint, s["Torque"], s["Mode"])
            else:
                for j in range(len(self.drives)):
                    self._command(j, s[f"J{j + 1}_Torque"], s[f"J{j + 1}_Mode"])
            return []
        if dec.kind is FrameKind.NMT:
            return self._on_nmt(NmtCommand(dec.signals["Command"]) if dec.signals["Command"] in (1, 2, 3)
                                else None, dec.signals["Node"])
        return []

    def _command(self, j: int, torque: float, mode: int) -> None:
        d = self.drives[j]
        d.torque_cmd = torque
        d.mode = TorqueMode.TORQUE if mode == 1 else TorqueMode.OFF
        d.last_cmd_t = self.plant.t
        if mode == 1 and d.state is DriveState.ENABLED:
            d.armed = True

    def _on_nmt(self, command: NmtCommand | None, node: int) -> list[can.Message]:
        if command is None:
            self.rejected_frames += 1
            return []
        targets = range(len(self.drives)) if node == 0 else [node - 1]
        for j in targets:
            if not 0 <= j < len(self.drives):
                continue
            d = self.drives[j]
            if command is NmtCommand.ENABLE and d.state is DriveState.DISABLED:
                d.state, d.last_cmd_t, d.torque_cmd, d.armed = DriveState.ENABLED, self.plant.t, 0.0, False
                d.mode = TorqueMode.OFF  # a command sent while disabled does not apply at ENABLE
            elif command is NmtCommand.DISABLE and d.state is not DriveState.FAULT:
                d.state, d.mode, d.torque_cmd, d.armed = DriveState.DISABLED, TorqueMode.OFF, 0.0, False
            elif command is NmtCommand.RESET_FAULT and d.state is DriveState.FAULT:
                d.state, d.fault_code, d.armed = DriveState.DISABLED, FAULT_NONE, False
        return self._send_list(self._heartbeats(), cycle_start=False)

    def _heartbeats(self) -> list[tuple[int, bytes]]:
        out = []
        for j, d in enumerate(self.drives):
            fid = ID_HEARTBEAT + j + 1
            c = self.faults.counter(fid, self.tx_counters.next(fid), max(self.syncs - 1, 0), self.plant.t)
            out.append((fid, self.protocol.encode_heartbeat(j, c, d.state, d.fault_code,
                                                             self.spec.protocol_version)))
        return out

    def _send_list(self, frames: list[tuple[int, bytes]], cycle_start: bool,
                   cycle: int | None = None) -> list[can.Message]:
        """Frames through the fault injector. cycle: the SYNC they answer (default: the last)."""
        if self.faults.faults:  # without a script the injector lets every frame out as it is
            cycle = max(self.syncs - 1, 0) if cycle is None else cycle
            frames = self.faults.transform(cycle, self.plant.t, frames, cycle_start)
        return frames_of(frames)  # [Frame(fid, data) ...], compiled when drivers/_frames.c is built

    # --- the plant -----------------------------------------------------------------------------
    def _watchdog(self) -> None:
        t, wd = self.plant.t, self.spec.watchdog_s
        for d in self.drives:
            if d.armed and d.state is DriveState.ENABLED and t - d.last_cmd_t > wd + 1e-12:
                d.trip(FAULT_WATCHDOG)
                self.watchdog_trips.append((self.drives.index(d), d.last_cmd_t, t))
                del self.watchdog_trips[:-100]

    def _step_period(self) -> None:
        self._watchdog()
        tau = np.array([d.applied_torque(lim) for d, lim in zip(self.drives, self.torque_limits)])
        if not self.spec.brakes:
            self.plant.step(tau, self.period_s)
            return
        # Holding brakes: a joint whose drive is not enabled (boot, disabled, fault) is locked,
        # as on a real arm, so a disabled arm does not fall before the controller takes it.
        braked = [d.state is not DriveState.ENABLED for d in self.drives]
        if all(braked):
            q, dq = self.plant.q.copy(), np.zeros_like(self.plant.dq)
            self.plant.dq = dq
            self.plant.step(tau * 0.0, self.period_s)
            self.plant.q, self.plant.dq = q, dq
            return
        if not any(braked):
            self.plant.step(tau, self.period_s)
            return
        braked = np.array(braked)
        q_before = self.plant.q.copy()
        self.plant.step(tau, self.period_s)
        if braked.any():
            self.plant.q = np.where(braked, q_before, self.plant.q)
            self.plant.dq = np.where(braked, 0.0, self.plant.dq)

    def _wall_t(self) -> float:
        now = self.clock()
        if self._t0_wall is None:
            self._t0_wall = now - self.plant.t
        return now - self._t0_wall

    def warm_up(self, periods: int = 50) -> None:
        """Step the plant ``periods`` times and encode replies, then put the plant back exactly
        as it was: the first runs of these paths are slow (pages faulted in, caches filled; in
        User-Mode Linux the first lockstep replies came 1-3 ms late). Run it before serving."""
        plant = self.plant
        saved = (plant.q.copy(), plant.dq.copy(), plant.t, plant.last_contact_force.copy())
        tau = np.zeros(len(self.drives))
        try:
            for _ in range(periods):
                plant.step(tau, self.period_s)
                for fid, encode, order in self._state_enc:
                    encode(0, order((int(DriveState.DISABLED), 0.0, 0.0)))
        finally:
            plant.q, plant.dq, plant.t, plant.last_contact_force = saved

    def _catch_up(self) -> None:
        """Realtime: step whole periods until the plant is at the wall clock (watchdog included)."""
        target = self._wall_t()
        while self.plant.t + self.period_s <= target + 1e-9:
            self._step_period()

    def tick(self) -> list[can.Message]:
        """Realtime mode: advance the plant to the wall clock without a SYNC (watchdog included),
        and return the heartbeats that fell due. Lockstep: nothing happens."""
        if self.spec.mode != "realtime":
            return []
        self._catch_up()
        return self._due_heartbeats()

    def _due_heartbeats(self) -> list[can.Message]:
        if self.plant.t + 1e-12 >= self._next_heartbeat_t:
            self._next_heartbeat_t += self.spec.heartbeat_period_s
            if self._next_heartbeat_t <= self.plant.t:  # long stall: don't send a burst
                self._next_heartbeat_t = self.plant.t + self.spec.heartbeat_period_s
            return self._send_list(self._heartbeats(), cycle_start=False)
        return []

    def _on_sync(self, counter: int) -> list[can.Message]:
        if self.spec.mode == "realtime":
            self._catch_up()
        else:
            self._step_period()
        cycle, t = self.syncs, self.plant.t
        self.syncs += 1
        frames = self._sample(counter, cycle, t)
        out = self._send_list(frames, cycle_start=True, cycle=cycle)
        return out + self._due_heartbeats()

    def _sample(self, counter: int, cycle: int, t: float) -> list[tuple[int, bytes]]:
        """Measure and encode this cycle's replies, each with the SYNC's counter."""
        p, inj = self.protocol, self.faults
        q, dq = self.joint_sensors.measure(self.plant.q, self.plant.dq, self.period_s)
        q, dq = q.tolist(), dq.tolist()
        for j, d in enumerate(self.drives):
            if abs(q[j]) > POSITION_RANGE_RAD and d.state is not DriveState.FAULT:
                d.trip(FAULT_POSITION_LIMIT)
        # np.clip, on floats (NaN stays NaN, as there), as comparisons: min(max(v, -r), r)'s
        # values without two builtin calls a joint (each parses its arguments)
        pr, vr = POSITION_RANGE_RAD, VELOCITY_RANGE_RAD_S
        q = [-pr if v < -pr else pr if v > pr else v for v in q]
        dq = [-vr if v < -vr else vr if v > vr else v for v in dq]
        states = [int(d.state) for d in self.drives]
        scripted = bool(inj.faults)  # without a script: no sensor fault, every counter the SYNC's
        f = self.plant.last_contact_force
        reading, ft_status = self.ft_sensor.measure(f, _ZERO3, inj.ft_fault(cycle, t) if scripted else None)
        self.last_ft_reading = reading
        out = []
        if self.spec.fd:
            values = [0] * len(self._state_fd.payload_names)
            for j, (i_s, i_p, i_v) in enumerate(self._state_fd_idx):
                values[i_s], values[i_p], values[i_v] = states[j], q[j], dq[j]
            out.append((ID_STATE_FD, self._state_fd.encode_seq(inj.counter(ID_STATE_FD, counter, cycle, t), values)))
            out.append((ID_FT_FD, p.encode_ft_fd(inj.counter(ID_FT_FD, counter, cycle, t), reading[:3],
                                                 reading[3:], ft_status)))
            return out
        for (fid, encode, order), s, pos, vel in zip(self._state_enc, states, q, dq):
            c = inj.counter(fid, counter, cycle, t) if scripted else counter
            out.append((fid, encode(c, order((s, pos, vel)))))
        fx, fy, fz, tx, ty, tz = reading.tolist()
        s = int(ft_status)
        for (fid, encode, order), values in zip(self._ft_enc, ((s, fx, fy, fz), (s, tx, ty, tz))):
            c = inj.counter(fid, counter, cycle, t) if scripted else counter
            out.append((fid, encode(c, order(values))))
        return out
