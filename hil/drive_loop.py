"""The control loop on drives of the market: MIT mode and ODrive, an arm on several buses.

:class:`DriveLoop` is :class:`~hil.loop.ControlLoop` — the same schedule, operator side,
law, safety stage, record and replay — with the drives' side played through the protocol
lanes of :mod:`drivers.drive_set` (one :class:`~drivers.drive_protocol.DriveProtocol` per bus
and protocol) instead of hil-arm's SYNC. A cycle:

1. each lane's :meth:`begin_cycle` frames (a SYNC-driven protocol's SYNC; none for MIT mode
   and ODrive), then the embedded twins' turn (:class:`sim_target.drive_twins.DriveTwins`);
2. every bus read, each frame fed to the lane that reads its ID, until every lane is
   :attr:`complete` or ``[loop] reply_timeout_us`` has passed: a command–reply lane (MIT)
   waits for the replies to the last cycle's commands, a streamed one (ODrive) for nothing;
3. each lane's :meth:`finish` judges its joints per pattern (a command without its reply is
   MISSING, a streamed sample older than its ``max_age_s`` is STALE) and its q, dq are
   scattered into the arm's joint order, the record's arrays;
4. law and safety stage as for hil-arm; the torques go out as each lane's frames, a batch per
   bus; a disable the safety stage asks for is each protocol's disable.

Every frame sent or received is in the cycle's record with its bus number (``/hil/can``
``bus``; the run's meta lists the channels). An F/T sensor is optional, a device of its own
on one of the buses (``[ft]``, :class:`~drivers.drive_set.FtLane`: a Robotous RFT): its reading,
judged by its age, becomes F_int (:func:`drivers.ft_device.task_wrench`: base frame, the tool's
weight removed); without one F_int is zero and never stale, and the inertia-shaping law is
refused at load.

Start-up and shut-down, the lanes' configuration phase, are :class:`hil.drive_startup.DriveStartup`'s;
the feedback's judgement (step 3) and the joints' status are :class:`hil.drive_feedback.DriveFeedback`'s;
this module is the drives' side of the cycle: the buses opened, frames sent and received.
"""
from __future__ import annotations

import time
from typing import Sequence

import numpy as np

from drivers.bus_health import BusHealth, BusState
from drivers.drive_protocol import DriveFault, FrameVerdict, Until, split_at_enable
from drivers.drive_set import DriveLane, FtLane, channels_of
from drivers.fast_bus import fast_bus
from drivers.frame import frames_of
from drivers.protocol import DriveState, NmtCommand
from drivers.sender import SafeSender
from hil.drive_feedback import ArmReplies, DriveFeedback, _takes_views
from hil.drive_startup import DriveStartup, enable_frames
from hil.errors import StartupError
from hil.loop import ControlLoop
from logs.schema import FRAME_BUS_MAX, FRAME_BUS_SHIFT, FRAME_FD, FRAME_REJECTED

try:  # a bus's received batch fed in one call (drivers/_drives.c take); DriveLoop._take_reference is its reference
    from drivers._drives import take as _take_batch
except ImportError:  # pragma: no cover - the tests require it built
    _take_batch = None

_OK = FrameVerdict.OK
_ERROR_ACTIVE = BusState.ERROR_ACTIVE
WAIT_SLICE_S = 100e-6  # a blocking read on one bus waits at most this long before the others are looked at


class _AnyTripped:
    """The senders of every bus, as the cycle asks one sender: has any stopped sending?"""

    def __init__(self, senders: Sequence[SafeSender]):
        self.senders = tuple(senders)

    @property
    def tripped(self) -> bool:
        return any(s.tripped for s in self.senders)


class _WorstHealth:
    """The buses' error states, as the cycle asks one: active unless any bus is not."""

    def __init__(self, healths: Sequence[BusHealth]):
        self.healths = tuple(healths)

    @property
    def state(self) -> BusState:
        for h in self.healths:
            if h.state is not _ERROR_ACTIVE:
                return h.state
        return _ERROR_ACTIVE


class DriveLoop(DriveStartup, DriveFeedback, ControlLoop):
    """The loop on ``lanes`` (drivers.drive_set.lanes_for) over ``buses`` (the arm's buses, by
    number: channels_of(lanes)'s order). ``twins``: the embedded device twins
    (sim_target.drive_twins.DriveTwins), served from this thread at each cycle's start."""

    def __init__(self, cfg, controller, lanes: Sequence[DriveLane], buses: Sequence, recorder, io=None,
                 twins=None, ft: FtLane | None = None):
        self.lanes = tuple(lanes)
        self.ft = ft
        self.channels = channels_of(self.lanes, ft)
        if len(buses) != len(self.channels):
            raise ValueError(f"{len(buses)} buses for the {len(self.channels)} channels {list(self.channels)}")
        if len(self.channels) - 1 > FRAME_BUS_MAX:
            raise StartupError(f"{len(self.channels)} buses: a record tells at most {FRAME_BUS_MAX + 1} apart")
        self.buses = tuple(buses)
        self.twins = twins
        # The protocols' clock [s], which their frames' receive times and ages are on: the wall
        # clock of the kernel's (or the in-process bus's) receive stamps; with the embedded twins,
        # their lockstep time, so that every verdict (a streamed sample's age, a step's time
        # limit) is the same however the machine schedules the loop.
        self._clock_s = time.time if twins is None else (lambda: twins.t)
        self._stamped = twins is None
        super().__init__(cfg, controller, None, None, recorder, io, None if twins is None else (twins, None))

    # --- the drives' side ------------------------------------------------------------------------
    def _open_drives(self) -> None:
        n = self.n_joints
        covered = sorted(j for lane in self.lanes for j in lane.joints)
        if covered != list(range(n)):
            raise StartupError(f"the drive lanes drive joints {covered}; the arm has joints 0..{n - 1}")
        nb = len(self.buses)
        tx = [frozenset().union(*(lane.protocol.tx_ids() for lane in self.lanes if lane.bus == b)) for b in range(nb)]
        if self.ft is not None:
            tx[self.ft.bus] = tx[self.ft.bus] | self.ft.device.tx_ids()
        # Only the frames the lanes' protocols send go on each bus (drivers.sender.SafeSender).
        self._senders = [SafeSender(bus, allowed_ids=ids) for bus, ids in zip(self.buses, tx)]
        self._extended = [any(i > 0x7FF for i in ids) for ids in tx]
        self.sender = _AnyTripped(self._senders)
        self._healths = [BusHealth() for _ in range(nb)]
        self.bus_health = _WorstHealth(self._healths)
        fast = [fast_bus(bus) for bus in self.buses]
        self._drains = [f.drain for f in fast]
        self._nowaits = [f.recv_nowait for f in fast]
        self._make_routes()
        # Each lane's joints in the arm: a slice where they are consecutive (the shipped configs'),
        # else an index array; and each bus's lanes, for the commands (one batch a bus).
        self._index = [slice(lane.joints[0], lane.joints[-1] + 1) if list(lane.joints) == list(
            range(lane.joints[0], lane.joints[-1] + 1)) else np.array(lane.joints, dtype=np.intp)
            for lane in self.lanes]
        self._picks = [ix if isinstance(ix, slice) else lane.joints for ix, lane in zip(self._index, self.lanes)]
        self._bus_lanes = [[(lane.protocol, pick) for lane, pick in zip(self.lanes, self._picks) if lane.bus == b]
                           for b in range(nb)]
        self._views = [_takes_views(lane.protocol) for lane in self.lanes]
        self.foreign_frames = 0  # frames of IDs no lane reads
        self._states: list = [DriveState.BOOT] * n
        self._fresh: list = [False] * n
        self._status: list = [FrameVerdict.MISSING] * n
        self._faults: list = [(DriveFault.NONE, 0)] * n
        self._names = [""] * n
        for lane in self.lanes:
            for k, j in enumerate(lane.joints):
                self._names[j] = lane.protocol.joints[k].name if hasattr(lane.protocol, "joints") else f"J{j + 1}"
        self.stage.values.f_int[:] = 0.0  # (stays zero without an F/T sensor)
        self._ft_rejected = 0
        self._replies: list = [None] * len(self.lanes)  # each lane's last DriveReplies
        self._drive_state, self._joint_fresh, self._joint_status = tuple(self._states), (False,) * n, \
            tuple(self._status)
        self._enable_by = None  # the cycle by which every joint must report enabled (after an enable)
        # how long an enable may take: the longest of the bring-ups' enabling steps' own limits
        self._enable_timeout_s = max((step.timeout_s for lane in self.lanes
                                      for step in split_at_enable(lane.protocol.bringup())[1]), default=0.5)
        self._enable_failed: list[str] = []

    def _make_routes(self) -> None:
        """Each received ID to ``fn(data, t_s)``, the feed of the lane that reads it, per bus:
        the protocol's own fast feeds where it has them (``feeds()``: MIT mode), else its feed."""
        self._route = [{} for _ in self.buses]
        for lane in self.lanes:
            fast = lane.protocol.feeds() if hasattr(lane.protocol, "feeds") else {}
            for fid in lane.protocol.rx_ids():
                f = fast.get(fid)
                if f is None:
                    f = (lambda feed, fid: lambda data, t_s: feed(fid, data, t_s))(lane.protocol.feed, fid)
                self._route[lane.bus][fid] = f
        if self.ft is not None:
            for fid in self.ft.device.rx_ids():
                self._route[self.ft.bus][fid] = (lambda feed, fid: lambda data, t_s: feed(fid, data, t_s))(
                    self.ft.device.feed, fid)

    def _send_on(self, bus: int, frames) -> int:
        """Frames on one bus, as one batch, logged with its bus number; the clock after [ns]. An ID
        past 11 bits goes as an extended (29-bit) frame (moteus's commands)."""
        msgs = frames_of(frames)
        if self._extended[bus]:
            for m in msgs:
                if m.arbitration_id > 0x7FF:
                    m.is_extended_id = True
        oks = self._senders[bus].send_many(msgs)
        t_ns = time.monotonic_ns()
        if self.recorder is not None and frames:
            self.stage.log_tx(frames, oks, t_ns + self.wall_offset_ns, bus)
        return t_ns

    def _send_lanes(self, per_lane) -> int:
        """``per_lane``: each lane's frames (in self.lanes' order), sent a batch per bus."""
        out: list[list] = [[] for _ in self.buses]
        for lane, frames in zip(self.lanes, per_lane):
            out[lane.bus] += frames
        t_ns = time.monotonic_ns()
        for b, frames in enumerate(out):
            if frames:
                t_ns = self._send_on(b, frames)
        return t_ns

    def _send_all(self, frames) -> int:
        raise NotImplementedError("DriveLoop sends per lane (_send_lanes): frames belong to a bus")

    def _serve_embedded(self, advance: bool = True) -> None:
        if self.twins is not None:
            self.twins.serve(advance)

    def _take(self, b: int, msgs) -> None:
        """Received frames of bus ``b``: error frames to its health, data frames to the lane that
        reads their ID (the verdict logged with them), every data frame to the record."""
        if _take_batch is None:
            return self._take_reference(b, msgs)
        t_twins = None if self._stamped else self._clock_s()
        # The common batch in one call (the reference's loop below): None when every frame was taken
        stop = _take_batch(self._route[b], msgs, t_twins, _OK)
        if stop is None:
            if self.recorder is not None:
                self.stage.log_rx(msgs, b)
            return
        self._take_rest(b, msgs, stop[0], stop[1], t_twins)

    def _take_reference(self, b: int, msgs) -> None:
        """_take in Python: what the compiled batch (drivers/_drives.c take) is held to."""
        route = self._route[b]
        t_twins = None if self._stamped else self._clock_s()
        # The common batch first: data frames, all of IDs read, all taken (no list of verdicts)
        for i, msg in enumerate(msgs):
            feed = None if msg.is_error_frame else route.get(msg.arbitration_id)
            if feed is None:
                v = None
                break
            v = feed(msg.data, msg.timestamp if t_twins is None else t_twins)
            if v is not _OK:
                break
        else:
            if self.recorder is not None:
                self.stage.log_rx(msgs, b)
            return
        self._take_rest(b, msgs, i, v, t_twins)

    def _take_rest(self, b: int, msgs, i: int, v, t_twins) -> None:
        """_take from frame ``i`` on, which was not taken as it came: an error frame, a frame of an
        ID no lane reads (``v`` None), or one refused (its verdict ``v``); the frames before it
        were. Each frame logged with its verdict."""
        route, health = self._route[b], self._healths[b]
        verdicts = [_OK] * i
        for k in range(i, len(msgs)):
            msg = msgs[k]
            if msg.is_error_frame:
                health.observe(msg)
                verdicts.append(None)
                continue
            if k > i:
                feed = route.get(msg.arbitration_id)
                v = None if feed is None else feed(msg.data, msg.timestamp if t_twins is None else t_twins)
            if v is None:
                self.foreign_frames += 1
            verdicts.append(v)
        if self.recorder is None:
            return
        bits = b << FRAME_BUS_SHIFT
        self.stage.log_rows([(m.timestamp, m.arbitration_id, bits | (FRAME_FD if m.is_fd else 0)
                              | (FRAME_REJECTED if v is not None and v is not _OK else 0), m.data)
                             for m, v in zip(msgs, verdicts) if not m.is_error_frame])

    def _receive(self, deadline_ns: int) -> None:
        """Every bus read; on real buses, until every lane is complete or ``deadline_ns``."""
        for b, drain in enumerate(self._drains):
            msgs = drain()
            if msgs:
                self._take(b, msgs)
        if self.twins is not None:  # the twins have had their turn: everything is in
            return
        lanes = self.lanes
        while not all(lane.protocol.complete for lane in lanes):
            got = False
            for b, nowait in enumerate(self._nowaits):
                msg = nowait()
                while msg is not None:
                    got = True
                    self._take(b, (msg,))
                    msg = nowait()
            if got:
                continue
            remaining = deadline_ns - time.monotonic_ns()
            if remaining <= 0:
                return
            waiting = next(lane for lane in lanes if not lane.protocol.complete)
            msg = self.buses[waiting.bus].recv(timeout=min(remaining / 1e9, WAIT_SLICE_S))
            if msg is not None:
                self._take(waiting.bus, (msg,))

    def _exchange(self, timeout_ns: int):
        now_s = self._clock_s()
        begin = [lane.protocol.begin_cycle(now_s) for lane in self.lanes]
        t_sync = self._send_lanes(begin) if any(begin) else time.monotonic_ns()
        if self.twins is not None:
            self.twins.serve()
            t_served = time.monotonic_ns() if self.phase_timing else t_sync
        else:
            t_served = t_sync
        self._receive(t_sync + timeout_ns)
        r = self._finish()
        self.q, self.dq, self.f_int, self.drive_state = r.q, r.dq, r.f_int, r.drive_state
        return r, t_sync, t_served

    def _send_commands(self, res) -> int:
        if res.disable:  # (each protocol's disable removes torque by itself)
            return self._send_lanes([lane.protocol.disable_frames() for lane in self.lanes])
        tau, on = res.tau.tolist(), res.torque_on
        t_ns = 0
        for b, lanes in enumerate(self._bus_lanes):
            if len(lanes) == 1:
                protocol, pick = lanes[0]
                frames = protocol.command_frames(tau[pick] if type(pick) is slice else [tau[j] for j in pick], on)
            else:
                frames = []
                for protocol, pick in lanes:
                    frames += protocol.command_frames(tau[pick] if type(pick) is slice else [tau[j] for j in pick], on)
            t_ns = self._send_on(b, frames)
        return t_ns

    def _send_stop(self) -> None:
        self._send_lanes([[*lane.protocol.command_frames(np.zeros(len(lane.joints)), False),
                           *lane.protocol.disable_frames()] for lane in self.lanes])

    def _nmt(self, command: NmtCommand) -> None:
        """The operator's enable, disable and fault reset, as each protocol's frames."""
        if command is NmtCommand.ENABLE:
            self._send_lanes([enable_frames(lane.protocol) for lane in self.lanes])
            self._enable_by = self.stats.cycles + max(1, int(self._enable_timeout_s * self.cfg.loop.rate_hz))
        elif command is NmtCommand.DISABLE:
            self._send_lanes([lane.protocol.disable_frames() for lane in self.lanes])
        else:
            if self._enable_failed:
                self._enable_failed = []
                self._gather()
            self._send_lanes([lane.protocol.clear_fault_frames() for lane in self.lanes])

__all__ = ["ArmReplies", "DriveLoop", "enable_frames", "Until"]
