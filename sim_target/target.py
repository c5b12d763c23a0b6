"""N simulated motor drives and a F/T sensor on one CAN bus, in lockstep with SYNC.

Each SYNC advances the plant exactly one period under the torques commanded since the last one,
then every drive replies with its joint state and the sensor with one F/T sample. Drives have a
disabled / enabled / fault state machine and a watchdog that latches a fault and removes torque
when no valid command came for ``watchdog_s`` of simulated time.
"""
from __future__ import annotations

from dataclasses import dataclass, field

import can
import numpy as np

from control.model import RobotModel
from drivers.e2e import E2EChecker, E2EStatus
from drivers.protocol import (
    ID_FT_FORCE,
    ID_FT_TORQUE,
    ID_HEARTBEAT,
    ID_JOINT_STATE,
    PROTOCOL_VERSION,
    DriveState,
    FrameKind,
    NmtCommand,
    Protocol,
    TorqueMode,
)
from hil.errors import ProtocolError
from sim_target.plant import Plant, WallSpec

FAULT_NONE = 0
FAULT_WATCHDOG = 1


@dataclass(frozen=True)
class SimSpec:
    """Simulated target settings. torque_limit_nm: per-drive saturation [N m]."""

    wall: WallSpec = field(default_factory=WallSpec)
    substeps: int = 4
    watchdog_s: float = 0.020
    heartbeat_period_s: float = 0.100
    torque_limit_nm: float = 100.0
    protocol_version: int = PROTOCOL_VERSION


class Drive:
    """One joint's drive: state machine, latched fault, last valid command, watchdog."""

    def __init__(self) -> None:
        self.state = DriveState.DISABLED
        self.fault_code = FAULT_NONE
        self.torque_cmd = 0.0
        self.mode = TorqueMode.OFF
        self.last_cmd_t = 0.0

    def applied_torque(self, limit: float) -> float:
        if self.state is DriveState.ENABLED and self.mode is TorqueMode.TORQUE:
            return float(np.clip(self.torque_cmd, -limit, limit))
        return 0.0


class SimTarget:
    """Reacts to frames from the controller; ``serve(bus)`` drains the bus and replies."""

    def __init__(self, model: RobotModel, protocol: Protocol, period_s: float, q0, spec: SimSpec):
        self.protocol = protocol
        self.period_s = period_s
        self.spec = spec
        self.plant = Plant(model, q0, spec.wall, spec.substeps)
        self.drives = [Drive() for _ in range(protocol.n_joints)]
        self.e2e = E2EChecker()
        self.rejected_frames = 0
        self.syncs = 0
        self._tx_counter: dict[int, int] = {}
        self._next_heartbeat_t = 0.0

    # --- frame handling (pure reaction: returns the frames to send) ----------------------------
    def _frame(self, frame_id: int, data: bytes) -> can.Message:
        return can.Message(arbitration_id=frame_id, data=data, is_extended_id=False)

    def _next_counter(self, frame_id: int) -> int:
        c = (self._tx_counter.get(frame_id, -1) + 1) % 16
        self._tx_counter[frame_id] = c
        return c

    def handle(self, msg: can.Message) -> list[can.Message]:
        try:
            dec = self.protocol.decode(msg.arbitration_id, msg.data)
        except ProtocolError:
            self.rejected_frames += 1
            return []
        if dec.kind is FrameKind.SYNC:
            return self._on_sync()
        if dec.kind is FrameKind.TORQUE:
            if self.e2e.check(msg.arbitration_id, dec.counter) is E2EStatus.OK:
                d = self.drives[dec.joint]
                d.torque_cmd = dec.signals["Torque"]
                d.mode = TorqueMode(dec.signals["Mode"])
                d.last_cmd_t = self.plant.t
            else:
                self.rejected_frames += 1
            return []
        if dec.kind is FrameKind.NMT:
            return self._on_nmt(NmtCommand(dec.signals["Command"]), dec.signals["Node"])
        return []

    def _on_nmt(self, command: NmtCommand, node: int) -> list[can.Message]:
        targets = range(len(self.drives)) if node == 0 else [node - 1]
        for j in targets:
            if not 0 <= j < len(self.drives):
                continue
            d = self.drives[j]
            if command is NmtCommand.ENABLE and d.state is DriveState.DISABLED:
                d.state, d.last_cmd_t, d.torque_cmd = DriveState.ENABLED, self.plant.t, 0.0
            elif command is NmtCommand.DISABLE and d.state is not DriveState.FAULT:
                d.state = DriveState.DISABLED
            elif command is NmtCommand.RESET_FAULT and d.state is DriveState.FAULT:
                d.state, d.fault_code = DriveState.DISABLED, FAULT_NONE
        return self._heartbeats()

    def _heartbeats(self) -> list[can.Message]:
        out = []
        for j, d in enumerate(self.drives):
            fid = ID_HEARTBEAT + j + 1
            data = self.protocol.encode_heartbeat(j, self._next_counter(fid), d.state, d.fault_code,
                                                  self.spec.protocol_version)
            out.append(self._frame(fid, data))
        return out

    def _on_sync(self) -> list[can.Message]:
        spec, t = self.spec, self.plant.t
        for d in self.drives:
            if d.state is DriveState.ENABLED and t - d.last_cmd_t > spec.watchdog_s + 1e-12:
                d.state, d.fault_code, d.torque_cmd = DriveState.FAULT, FAULT_WATCHDOG, 0.0
        tau = np.array([d.applied_torque(spec.torque_limit_nm) for d in self.drives])
        self.plant.step(tau, self.period_s)
        self.syncs += 1
        out = []
        for j, d in enumerate(self.drives):
            fid = ID_JOINT_STATE + j + 1
            data = self.protocol.encode_joint_state(j, self._next_counter(fid), self.plant.q[j],
                                                    self.plant.dq[j], d.state)
            out.append(self._frame(fid, data))
        f = self.plant.last_contact_force
        sample = self._next_counter(ID_FT_FORCE)
        self._tx_counter[ID_FT_TORQUE] = sample
        ff, ft = self.protocol.encode_ft(sample, f, (0.0, 0.0, 0.0))
        out += [self._frame(ID_FT_FORCE, ff), self._frame(ID_FT_TORQUE, ft)]
        if self.plant.t + 1e-12 >= self._next_heartbeat_t:
            out += self._heartbeats()
            self._next_heartbeat_t += spec.heartbeat_period_s
        return out

    def serve(self, bus: can.BusABC) -> int:
        """Handle every frame waiting on ``bus`` and send the replies. Returns frames handled."""
        n = 0
        while True:
            msg = bus.recv(timeout=0.0)
            if msg is None:
                return n
            n += 1
            for reply in self.handle(msg):
                bus.send(reply)
