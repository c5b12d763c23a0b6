"""The per-cycle frames the controller sends: SYNC, the torque frames, NMT, as ``(frame_id, data)``
pairs from :class:`CycleCodec`, numbered by :class:`TxCounters`.

Pure: no bus, no clock. Classic CAN (one torque frame per joint) and CAN FD (one packed frame)
have the same interface; the loop does not know which it runs. The replies to them are
:mod:`drivers.replies`' (:meth:`CycleCodec.collector`).
"""
from __future__ import annotations

from typing import MutableMapping, Sequence

import can
import numpy as np

from drivers.codec import FRAMES_COMPILED, _frames
from drivers.e2e import COUNTER_MODULO
from drivers.frame import Frame
from drivers.protocol import (
    ID_FT_FD,
    ID_FT_FORCE,
    ID_FT_TORQUE,
    ID_NMT,
    ID_STATE_FD,
    ID_SYNC,
    ID_TORQUE_FD,
    NmtCommand,
    Protocol,
    TorqueMode,
)
from drivers.replies import ReplyCollector
from hil.errors import ProtocolError


class TxCounters(dict):
    """The last E2E counter sent, per frame ID (a plain dict: ``{frame_id: 0..15}``)."""

    def next(self, frame_id: int) -> int:
        return _next(self, frame_id)


def _next(counters: MutableMapping[int, int], frame_id: int) -> int:
    c = (counters.get(frame_id, -1) + 1) % COUNTER_MODULO
    counters[frame_id] = c
    return c


class CycleCodec:
    """Frames of one cycle for ``protocol.n_joints`` joints, classic (``fd=False``) or CAN FD.

    ft: whether a F/T sensor is on the bus (its replies are then expected every cycle).
    """

    def __init__(self, protocol: Protocol, fd: bool, ft: bool = True):
        self.protocol = protocol
        self.fd = bool(fd)
        self.ft = bool(ft)
        self.n_joints = n = protocol.n_joints
        self._sync = protocol.codec(ID_SYNC)
        self._nmt = protocol.codec(ID_NMT)
        if self.fd:
            c = protocol.codec(ID_TORQUE_FD)
            names = c.payload_names
            self._tq_fd = c
            self._tq_fd_len = len(names)
            self._tq_fd_mode_idx = tuple(names.index(f"J{j + 1}_Mode") for j in range(n))
            self._tq_fd_torque_idx = tuple(names.index(f"J{j + 1}_Torque") for j in range(n))
            expected = [ID_STATE_FD] + ([ID_FT_FD] if ft else [])
        else:
            self._tq = []
            for fid in protocol.torque_ids():
                c = protocol.codec(fid)
                names = c.payload_names
                if sorted(names) != ["Mode", "Torque"]:
                    raise ProtocolError(f"{c.name}: expected signals Mode and Torque, has {list(names)}")
                self._tq.append((fid, c.encode_seq, names.index("Mode") == 0))
            expected = protocol.joint_state_ids() + ([ID_FT_FORCE, ID_FT_TORQUE] if ft else [])
        self._expected = frozenset(expected)
        self._read = tuple(sorted(self._expected | set(protocol.heartbeat_ids())))
        # command_frames' fast path for one mode: drivers/_frames.c's batch of the joints' compiled
        # encoders when built; else None, and command_frames encodes frame by frame
        self._batch = None
        if not self.fd and FRAMES_COMPILED:
            encoders = [protocol.codec(fid).c_encoder for fid, _e, _m in self._tq]
            if all(e is not None for e in encoders):
                try:
                    self._batch = _frames.Batch(tuple(
                        (fid, e, mode_first) for (fid, _e, mode_first), e in zip(self._tq, encoders))).encode
                except ValueError:  # past the compiled batch's limits: frame by frame
                    pass

    # --- what the loop sends -------------------------------------------------------------------
    def sync_frame(self, counters: MutableMapping[int, int]) -> tuple[int, bytes]:
        """The cycle's SYNC; its counter (``counters[ID_SYNC]`` after the call) is the sample
        counter the replies must carry: pass it to :meth:`ReplyCollector.start_cycle`."""
        return ID_SYNC, self._sync.encode_seq(_next(counters, ID_SYNC), ())

    def command_frames(self, torques_nm: Sequence[float], mode: TorqueMode | Sequence[TorqueMode],
                       counters: MutableMapping[int, int]) -> list[tuple[int, bytes]]:
        """The torque command(s) of this cycle: one frame per joint (classic) or one (FD).

        torques_nm: (n,) [N m]; mode: one TorqueMode for all joints, or one per joint.
        counters: the loop's last counter per frame ID, advanced here (a :class:`TxCounters`).
        Raises :class:`~hil.errors.EncodeRangeError` for a non-finite or out-of-range torque.
        """
        tau = torques_nm.tolist() if isinstance(torques_nm, np.ndarray) else list(torques_nm)
        n = self.n_joints
        if len(tau) != n:
            raise ProtocolError(f"command_frames: {len(tau)} torques for {n} joints")
        one_mode = isinstance(mode, (int, TorqueMode))
        if one_mode and self._batch is not None:
            out = self._batch(tau, int(mode), counters)
            if out is not None:
                return out  # (else a value the encoders refuse: the path below raises for it)
        modes = [int(mode)] * n if one_mode else [int(m) for m in mode]
        if len(modes) != n:
            raise ProtocolError(f"command_frames: {len(modes)} modes for {n} joints")
        if self.fd:
            values = [0] * self._tq_fd_len
            for j in range(n):
                values[self._tq_fd_mode_idx[j]] = modes[j]
                values[self._tq_fd_torque_idx[j]] = tau[j]
            return [(ID_TORQUE_FD, self._tq_fd.encode_seq(_next(counters, ID_TORQUE_FD), values))]
        out = []
        last = counters.get
        for (fid, encode, mode_first), t, m in zip(self._tq, tau, modes):
            c = counters[fid] = (last(fid, -1) + 1) % COUNTER_MODULO  # _next, inlined
            out.append((fid, encode(c, (m, t) if mode_first else (t, m))))
        return out

    def nmt_frame(self, command: NmtCommand, node: int, counters: MutableMapping[int, int]) -> tuple[int, bytes]:
        """An NMT-like command; node 0 addresses every drive, n the drive of joint n."""
        return ID_NMT, self.protocol.encode(ID_NMT, _next(counters, ID_NMT),
                                            {"Command": int(command), "Node": node})

    def to_message(self, frame_id: int, data: bytes) -> can.Message:
        """A python-can message for ``(frame_id, data)``: CAN FD with bit-rate switch where the
        DBC says the frame is FD (a :class:`~drivers.frame.Frame`, a ``can.Message`` built in a
        third of the time). Constructing a message is not I/O; sending it is the bus's."""
        return Frame(frame_id, data)

    # --- what the loop reads -------------------------------------------------------------------
    def tx_ids(self) -> frozenset[int]:
        """Every ID the controller sends: SYNC, its torque commands (one per joint, or the packed
        FD frame) and NMT. The controller's :class:`~drivers.sender.SafeSender` allow-list."""
        torque = {ID_TORQUE_FD} if self.fd else {fid for fid, _e, _m in self._tq}
        return frozenset({ID_SYNC, ID_NMT, *torque})

    def expected_reply_ids(self) -> frozenset[int]:
        """The frames that must arrive every cycle after SYNC."""
        return self._expected

    def read_ids(self) -> tuple[int, ...]:
        """Every ID the controller reads (replies and heartbeats): the bus's kernel filters."""
        return self._read

    def collector(self, max_delta: int = 2, out: tuple | None = None) -> "ReplyCollector":
        return ReplyCollector(self, max_delta, out)
