"""hil-arm protocol 1 as a :class:`~drivers.drive_protocol.DriveProtocol`: an adapter.

The loop's hil-arm path (:class:`~drivers.cycle_frames.CycleCodec`, its
:class:`~drivers.replies.ReplyCollector` with compiled feeds, E2E counters and CRCs) stays
as it is: this module wraps it, frame for frame, so hil-arm is driven through the same interface
as MIT mode and ODrive. SYNC-driven: :meth:`begin_cycle` is the SYNC, whose counter every reply
must carry; the F/T sensor's sample rides on the same bus and is in :attr:`last` (the wrapped
collector's :class:`~drivers.replies.CycleReplies`), not in the joints' replies.
hil-arm drives report at the joint (``JointSpec`` direction, offset and gear ratio do not apply).
"""
from __future__ import annotations

import math
from typing import Sequence

import numpy as np

from drivers.bus_load import FrameSlot
from drivers.cycle_frames import CycleCodec, TxCounters
from drivers.replies import CycleReplies
from drivers.drive_protocol import DriveFault, DriveReplies, ExchangePattern, FrameVerdict, Step, Until
from drivers.e2e import E2EStatus
from drivers.protocol import ID_STATE_FD, ID_SYNC, DriveState, FaultCode, NmtCommand, Protocol, TorqueMode

_VERDICT = {s: FrameVerdict(s.value) for s in E2EStatus}
_FAULT = {int(FaultCode.NONE): DriveFault.NONE, int(FaultCode.WATCHDOG): DriveFault.COMM_LOSS,
          int(FaultCode.TORQUE_LIMIT): DriveFault.TORQUE_LIMIT,
          int(FaultCode.POSITION_LIMIT): DriveFault.POSITION_LIMIT, int(FaultCode.INTERNAL): DriveFault.INTERNAL}


class HilArmDrive:
    """Every hil-arm joint of one bus, through :class:`CycleCodec` (module doc)."""

    name = "hil-arm"
    pattern = ExchangePattern.SYNC_DRIVEN

    def __init__(self, protocol: Protocol, fd: bool = False, ft: bool = True,
                 names: Sequence[str] | None = None, max_delta: int = 2, heartbeat_period_s: float = 0.1):
        self.protocol = protocol
        self.codec = CycleCodec(protocol, fd=fd, ft=ft)
        self.collector = self.codec.collector(max_delta)
        self.tx = TxCounters()
        self.n_joints = n = protocol.n_joints
        self.names = tuple(names) if names is not None else tuple(f"J{k + 1}" for k in range(n))
        if len(self.names) != n:
            raise ValueError(f"{len(self.names)} joint names for {n} joints")
        self.heartbeat_period_s = heartbeat_period_s
        self.last: CycleReplies | None = None
        self.heartbeats: list = []
        self._state_ids = {fid: j for j, fid in enumerate(protocol.joint_state_ids())}
        self._last_rx = [-math.inf] * n
        self._heard = [False] * n

    def tx_ids(self) -> frozenset[int]:
        return self.codec.tx_ids()

    def rx_ids(self) -> frozenset[int]:
        return frozenset(self.codec.read_ids())

    # --- sequences ------------------------------------------------------------------------------
    def bringup(self) -> tuple[Step, ...]:
        """Read the arm with the drives disabled (SYNC answered by every joint), then enable."""
        return (Step("SYNC, the arm read with the drives disabled", lambda: [self._sync()], Until.ANSWERED, 1.0),
                Step("NMT ENABLE", lambda: [self.codec.nmt_frame(NmtCommand.ENABLE, 0, self.tx)], Until.ENABLED,
                     1.0, keepalive=True))

    def shutdown(self) -> tuple[Step, ...]:
        return (Step("torque off, NMT DISABLE", lambda: [*self.keepalive_frames(0.0), *self.disable_frames()],
                     Until.DISABLED, 0.2, required=False),)

    def waiting_for(self, until: Until, since_s: float) -> list[str]:
        ds = self.collector.drive_state
        if until is Until.ANSWERED:
            bad = [j for j in range(self.n_joints) if self._last_rx[j] < since_s]
        elif until is Until.PRESENT:
            bad = [j for j in range(self.n_joints) if not self._heard[j]]
        elif until is Until.ENABLED:
            bad = [j for j in range(self.n_joints) if ds[j] is not DriveState.ENABLED]
        elif until is Until.DISABLED:
            bad = [j for j in range(self.n_joints) if ds[j] is DriveState.ENABLED]
        else:
            bad = []
        return [self.names[j] for j in bad]

    # --- the cycle ------------------------------------------------------------------------------
    def _sync(self) -> tuple[int, bytes]:
        sync = self.codec.sync_frame(self.tx)
        self.collector.start_cycle(self.tx[ID_SYNC])
        return sync

    def begin_cycle(self, now_s: float) -> list[tuple[int, bytes]]:
        """The SYNC: the replies to it are this cycle's state."""
        return [self._sync()]

    def feed(self, frame_id: int, data: bytes, t_s: float) -> FrameVerdict | None:
        status = self.collector.feed(frame_id, data)
        if status is None:
            return None
        if status is E2EStatus.OK:
            j = self._state_ids.get(frame_id)
            if j is not None:
                self._last_rx[j] = t_s
                self._heard[j] = True
            elif frame_id == ID_STATE_FD:
                self._last_rx = [t_s] * self.n_joints
                self._heard = [True] * self.n_joints
        return _VERDICT[status]

    @property
    def complete(self) -> bool:
        return self.collector.complete

    def finish(self, now_s: float) -> DriveReplies:
        r = self.last = self.collector.finish()
        self.heartbeats += r.heartbeats
        for hb in r.heartbeats:
            self._heard[hb.joint] = True
        nan = np.full(self.n_joints, math.nan)
        faults = tuple(_FAULT.get(c, DriveFault.INTERNAL) for c in self.collector.fault_code)
        return DriveReplies(r.q, r.dq, nan, nan.copy(), nan.copy(), r.drive_state, faults,
                            tuple(self.collector.fault_code), r.joint_fresh,
                            tuple(_VERDICT[s] for s in r.joint_status),
                            tuple(now_s - t for t in self._last_rx), r.rejected,
                            r.joint_fresh.count(False), r.foreign)

    def command_frames(self, torques_nm: Sequence[float], torque_on: bool) -> list[tuple[int, bytes]]:
        return self.codec.command_frames(torques_nm, TorqueMode.TORQUE if torque_on else TorqueMode.OFF, self.tx)

    def disable_frames(self) -> list[tuple[int, bytes]]:
        return [self.codec.nmt_frame(NmtCommand.DISABLE, 0, self.tx)]

    def keepalive_frames(self, now_s: float) -> list[tuple[int, bytes]]:
        """Zero-torque commands, mode OFF (they feed the drives' watchdogs)."""
        return self.command_frames([0.0] * self.n_joints, False)

    def cycle_slots(self, rate_hz: float) -> tuple[FrameSlot, ...]:
        """SYNC, every expected reply, the torque frame(s), heartbeats averaged: the frames of
        :func:`drivers.bus_load.bus_load`."""
        p, c = self.protocol, self.codec
        cyclic = [ID_SYNC, *sorted(c.expected_reply_ids()), *sorted(c.tx_ids() - {ID_SYNC, 0})]
        out = [FrameSlot(fid, p.codec(fid).name, p.codec(fid).length, 1.0, fd=p.codec(fid).is_fd) for fid in cyclic]
        hb = 1.0 / (self.heartbeat_period_s * rate_hz)
        out += [FrameSlot(fid, p.codec(fid).name, p.codec(fid).length, hb, cyclic=False) for fid in p.heartbeat_ids()]
        return tuple(out)
