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

Start-up plays each lane's bring-up up to its enable (:func:`~drivers.drive_protocol.split_at_enable`:
presence, configuration, DaMiao's ranges read and adopted, a zero-torque command that reads
the arm), then either the enable frames ([loop] enable_on_start) or one zero-torque round, so
that the first cycle has its feedback. The enable is not waited for in start-up: an ODrive
reports closed loop only in its next heartbeat (up to 100 ms), and an arm waiting that long at
zero torque would sag; the cycles hold it from the first one, and a joint that does not
report enabled within the bring-up's own time for it is a drive fault, with an event naming it.
"""
from __future__ import annotations

import time
from typing import NamedTuple, Sequence

import numpy as np

from drivers.bus_health import BusHealth, BusState
from drivers.drive_protocol import DriveFault, FrameVerdict, SequenceRunner, Until, split_at_enable
from drivers.drive_set import DriveLane, FtLane, channels_of
from drivers.ft_device import FtStatus as SensorStatus, task_wrench
from drivers.fast_bus import fast_bus
from drivers.frame import frames_of
from drivers.protocol import DriveState, FtStatus, NmtCommand
from drivers.sender import SafeSender
from hil.errors import StartupError
from hil.loop import ControlLoop
from hil.operator import SOURCE_SAFETY, EventKind, Level
from hil.smoother import Smoother
from logs.schema import FRAME_BUS_MAX, FRAME_BUS_SHIFT, FRAME_FD, FRAME_REJECTED

try:  # a bus's received batch fed in one call (drivers/_drives.c take); DriveLoop._take_reference is its reference
    from drivers._drives import take as _take_batch
except ImportError:  # pragma: no cover - the tests require it built
    _take_batch = None

_OK = FrameVerdict.OK
_ENABLED, _FAULT = DriveState.ENABLED, DriveState.FAULT
_ERROR_ACTIVE = BusState.ERROR_ACTIVE
_FT_SATURATED = FtStatus.SATURATED  # (the hil-arm sensor's status the safety stage reads)
_RFT_SATURATED, _RFT_OVERLOAD = SensorStatus.SATURATED, SensorStatus.OVERLOAD
WAIT_SLICE_S = 100e-6  # a blocking read on one bus waits at most this long before the others are looked at


class ArmReplies(NamedTuple):
    """One cycle's feedback of every lane, in the arm's joint order (the fields the cycle reads
    of hil-arm's :class:`~drivers.replies.CycleReplies`)."""

    q: np.ndarray
    dq: np.ndarray
    f_int: np.ndarray
    drive_state: tuple
    joint_fresh: tuple
    joint_status: tuple
    ft_fresh: bool
    ft_sensor: object
    rejected: int
    missing: int
    heartbeats: tuple = ()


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


class DriveLoop(ControlLoop):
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

    _scatter = None  # (the record's q, dq, and per lane its copies: _scatter_plan)

    def _finish(self) -> ArmReplies:
        """Each lane's feedback judged and scattered into the arm's order (the record's q, dq)."""
        now_s = self._clock_s()
        values = self.stage.values
        q, dq = values.q, values.dq
        rejected = missing = 0
        replies = self._replies
        changed = False
        plan = self._scatter
        if plan is None or plan[0] is not q or plan[1] is not dq:
            plan = self._scatter = _scatter_plan(self.lanes, self._index, self._views, q, dq)
        for i, (lane, idx, views, copy) in enumerate(zip(self.lanes, self._index, self._views, plan[2])):
            rep = lane.protocol.finish(now_s, views=True) if views else lane.protocol.finish(now_s)
            if copy is not None and rep.q is copy[0] and rep.dq is copy[1]:
                # (the lane's own arrays into the record's, as bytes: a third of numpy's slice assignment)
                copy[2][:] = copy[4]
                copy[3][:] = copy[5]
            else:
                q[idx] = rep.q
                dq[idx] = rep.dq
            rejected += rep.rejected
            missing += rep.missing
            self.foreign_frames += rep.foreign
            last = replies[i]
            # (the joints' verdicts, states and faults rarely change: compared whole, gathered
            # joint by joint only when they did)
            if last is None or rep.joint_status != last.joint_status or rep.drive_state != last.drive_state \
                    or rep.vendor_fault != last.vendor_fault or rep.fault != last.fault:
                changed = True
            replies[i] = rep
        if changed:
            self._gather()
        if self._enable_by is not None:
            self._check_enabled()
        ft_fresh, ft_status = True, None
        if self.ft is not None:
            ft_fresh, ft_status = self._read_ft(now_s, q)
            rejected += self._ft_rejected
        return ArmReplies(q, dq, values.f_int, self._drive_state, self._joint_fresh, self._joint_status, ft_fresh,
                          ft_status, rejected, missing)

    def _read_ft(self, now_s: float, q) -> tuple[bool, object]:
        """The sensor's reading, judged by age, as F_int: the environment's wrench on the end-point
        in the base frame, about the flange, the tool's weight removed, at this cycle's pose.
        (fresh, the hil-arm F/T status the safety stage reads: SATURATED for a sample at the end
        of its range or one the sensor flags overloaded, which latches ft_overload; else None)."""
        ft = self.ft
        r = ft.device.finish(now_s)
        self._ft_rejected = r.rejected
        self.foreign_frames += r.foreign
        self.stage.values.f_int[:] = task_wrench(r.wrench, self.model.tip_rotation(q), ft.mount, ft.tool,
                                                 gravity=ft.gravity)
        return r.fresh, _FT_SATURATED if r.status is _RFT_SATURATED or r.status is _RFT_OVERLOAD else None

    def _gather(self) -> None:
        """The joints' verdicts, states and faults from the lanes' last replies, in the arm's order;
        an event for each fault that came or went."""
        states, fresh, status = self._states, self._fresh, self._status
        for lane, rep in zip(self.lanes, self._replies):
            for k, j in enumerate(lane.joints):
                states[j] = rep.drive_state[k]
                fresh[j] = rep.joint_fresh[k]
                status[j] = rep.joint_status[k]
                fault = (rep.fault[k], rep.vendor_fault[k])
                if fault != self._faults[j]:
                    self._fault_changed(j, lane, fault)
        self._joint_fresh, self._joint_status = tuple(fresh), tuple(status)
        drive_state = tuple(states)
        if self._enable_failed:
            drive_state = tuple(_FAULT if self._names[j] in self._enable_failed else s
                                for j, s in enumerate(drive_state))
        self._drive_state = drive_state

    def joint_details(self) -> list[dict]:
        """Each joint's drive as the status reports it: its name, protocol and bus, state, last
        verdict, normalised fault and the vendor's code, and temperatures [deg C] (None: not
        reported)."""
        temps = self.temperatures
        out = []
        for lane, rep in zip(self.lanes, self._replies):
            for k, j in enumerate(lane.joints):
                tm, td = temps[j]
                out.append({"name": self._names[j], "protocol": lane.protocol.name, "bus": lane.channel,
                            "state": self._states[j].name.lower(), "verdict": self._status[j].value,
                            "fault": self._faults[j][0].name.lower(), "vendor_fault": int(self._faults[j][1]),
                            "temperature_motor_c": None if tm != tm else float(tm),
                            "temperature_driver_c": None if td != td else float(td)})
        out.sort(key=lambda d: self._names.index(d["name"]))
        return out

    @property
    def temperatures(self) -> np.ndarray:
        """(motor, driver) temperature of each joint [deg C], the latest reported (NaN: none)."""
        out = np.full((self.n_joints, 2), np.nan)
        for lane, rep in zip(self.lanes, self._replies):
            if rep is not None:
                out[list(lane.joints), 0] = rep.temperature_motor
                out[list(lane.joints), 1] = rep.temperature_driver
        return out

    def _fault_changed(self, j: int, lane: DriveLane, fault) -> None:
        """A joint's drive fault came or went: an event naming it, the vendor's code kept."""
        self._faults[j] = fault
        kind, code = fault
        name = self._names[j]
        if kind is DriveFault.NONE and not code:
            self.operator.event(Level.INFO, EventKind.DRIVE_FAULT, f"joint {name} ({lane.protocol.name} on "
                                f"{lane.channel}): drive fault cleared", SOURCE_SAFETY)
        else:
            self.operator.event(Level.ERROR, EventKind.DRIVE_FAULT, f"joint {name} ({lane.protocol.name} on "
                                f"{lane.channel}): drive fault {kind.name.lower()} (vendor code 0x{code:X})",
                                SOURCE_SAFETY)

    def _check_enabled(self) -> None:
        if all(s is _ENABLED for s in self._states):
            self._enable_by = None
            return
        if self.stats.cycles < self._enable_by:
            return
        late = [self._names[j] for j, s in enumerate(self._states) if s is not _ENABLED]
        self._enable_by = None
        self._enable_failed = late
        self._gather()
        self.operator.event(Level.ERROR, EventKind.DRIVE_FAULT, f"joint(s) {', '.join(late)} did not report "
                            f"enabled within {self._enable_timeout_s:g} s of the enable; treated as a drive fault",
                            SOURCE_SAFETY)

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

    # --- start-up and shut-down ------------------------------------------------------------------
    def _play(self, sequences, what: str, required: bool = True, ft_steps=()) -> list[str]:
        """Play one sequence per lane (bring-up or shut-down steps), and the sensor's
        ``ft_steps``, together: their frames sent, the twins served, every bus read, until each
        is done; StartupError naming the lane and the step that failed (``required``), else its
        text in the notes returned."""
        runners = [SequenceRunner(steps, lane.protocol.waiting_for, lane.protocol.keepalive_frames)
                   for lane, steps in zip(self.lanes, sequences)]
        ft_runner = None if self.ft is None else SequenceRunner(ft_steps, self.ft.device.waiting_for)
        notes: list[str] = []
        while not all(r.done for r in runners) or (ft_runner is not None and not ft_runner.done):
            now = self._clock_s()
            if ft_runner is not None:
                frames = ft_runner.due(now)
                if frames:
                    self._send_on(self.ft.bus, frames)
            self._send_lanes([r.due(now) for r in runners])
            self._serve_embedded()
            self._receive(time.monotonic_ns() + 1_000_000)
            if self.twins is None:
                time.sleep(0.0005)
            now = self._clock_s()
            for r in runners:
                r.poll(now)
            if ft_runner is not None:
                ft_runner.poll(now)
        played = [(f"{lane.protocol.name} on {lane.channel}", r) for lane, r in zip(self.lanes, runners)]
        if ft_runner is not None:
            played.append((f"the F/T sensor ({self.ft.device.name}) on {self.ft.channel}", ft_runner))
        for who, r in played:
            notes += [f"{who}: {n}" for n in r.notes]
            if r.failed is not None:
                text = f"{what}, {who}: {r.failed}"
                if required:
                    raise StartupError(text)
                notes.append(text)
        return notes

    def _configure_over_sdo(self) -> None:
        """CiA 402 lanes: each drive's PDO mapping, mode (CST), SYNC period and heartbeats written
        and read back over SDO (drivers.cia402_setup) before the bring-up. canopen's SDO client
        runs over the lane's bus for this only, with its own reader thread, stopped before the
        loop reads the bus; with the embedded twins, over their in-process network."""
        from drivers.cia402_setup import DEFAULT_EDS, configure_all

        for lane in self.lanes:
            if lane.protocol.name != "cia402":
                continue
            joints = lane.protocol.joints
            if self.twins is not None:
                from sim_target.cia402_drive import host_network

                configure_all(host_network(self.twins.twin_of(lane.channel, "cia402")), joints, str(DEFAULT_EDS),
                              self.cfg.loop.rate_hz, lane.protocol.heartbeat_period_s)
                continue
            import can
            import canopen

            bus = self.buses[lane.bus]
            # A kernel-filtered bus (socketcan: the lanes' rx_ids) lets the drives' SDO answers
            # through while configuring, and only then.
            kept = getattr(bus, "filters", None)
            if kept:
                bus.set_filters([*kept, *({"can_id": i, "can_mask": 0x7FF, "extended": False}
                                          for i in sorted(lane.protocol.setup_ids()))])
            network = canopen.Network(bus)
            network.notifier = can.Notifier(bus, network.listeners, 0.1)
            try:
                configure_all(network, joints, str(DEFAULT_EDS), self.cfg.loop.rate_hz,
                              lane.protocol.heartbeat_period_s)
            finally:
                network.notifier.stop()
                if kept:
                    bus.set_filters(kept)
            self._drains[lane.bus]()  # (the SDO answers the thread did not take)

    def startup(self, timeout_s: float = 1.0) -> None:
        """Each lane's bring-up to torque off, the arm read, then the enable sent (module doc)."""
        self.prepare()
        self._configure_over_sdo()
        notes = self._play([split_at_enable(lane.protocol.bringup())[0] for lane in self.lanes], "bring-up",
                           ft_steps=() if self.ft is None else self.ft.device.bringup())
        for lane in self.lanes:
            adopt = getattr(lane.protocol, "adopt_registers", None)
            if adopt is not None:
                try:
                    notes += adopt()
                except Exception as exc:  # ConfigError: a motor that would misread every frame
                    raise StartupError(f"bring-up, {lane.protocol.name} on {lane.channel}: {exc}") from exc
        self._make_routes()  # (after the ranges a drive reported were adopted: its tables changed)
        for note in notes:
            self.operator.event(Level.WARNING, EventKind.DRIVE_FAULT, note, SOURCE_SAFETY)
        if self.twins is None:
            # A streamed drive's latest sample may be a period or two old when the last step
            # ended: the arm is read from what comes in over the next two feedback periods.
            periods = [j.feedback_period_s for lane in self.lanes if lane.protocol.name == "odrive"
                       for j in lane.protocol.joints]
            if periods:
                time.sleep(2 * max(periods))
            self._receive(time.monotonic_ns())
        r = self._finish()
        if not all(r.joint_fresh):
            bad = [f"joint {self._names[j]}: {st.value}" for j, st in enumerate(r.joint_status) if st is not _OK]
            raise StartupError(f"no valid joint state after the bring-up ({'; '.join(bad)})")
        if not r.ft_fresh:
            raise StartupError(f"no F/T sample from the {self.ft.device.name} sensor on {self.ft.channel} after "
                               "its bring-up (it streams once started: is it on that bus, at these IDs?)")
        self.q, self.dq, self.f_int, self.drive_state = r.q, r.dq, r.f_int, r.drive_state
        self.smoother = self.operator.smoother = Smoother(self.cfg.controller, self.model.endpoint(self.q),
                                                          self.gain_check)
        self._warm_up()
        self.stage.compile_loggers()
        if self.cfg.loop.enable_on_start:
            self._nmt(NmtCommand.ENABLE)
        else:
            # No motion without an operator: torque off until an ``enable`` command. One
            # zero-torque round, so that the first cycle has feedback (MIT answers commands only).
            self.safety.enabled = False
            self._send_lanes([lane.protocol.keepalive_frames(self._clock_s()) for lane in self.lanes])
        self.stage.discard()  # the start-up's frames are not part of any cycle record
        self.stage.compile_loggers()

    def _warm_frames(self, tau, scratch_tx=None) -> None:
        for lane, idx in zip(self.lanes, self._index):
            frames_of(lane.protocol.command_frames(np.asarray(tau)[idx], False))

    def shutdown(self) -> None:
        """Torque off and every drive disabled (each lane's shut-down, its steps' own time limits);
        the refusals not yet counted by an event, and the run's input counts, recorded."""
        self.operator.finish()
        self._play([lane.protocol.shutdown() for lane in self.lanes], "shut-down", required=False,
                   ft_steps=() if self.ft is None else self.ft.device.shutdown())


def _scatter_plan(lanes, index, views, q, dq) -> tuple:
    """(q, dq, per lane: None, or where the lane hands its own arrays (views) to a slice of the
    record's, (its q, its dq, the record's q and dq slices, its q and dq) as memoryviews)."""
    out = []
    for lane, idx, own in zip(lanes, index, views):
        src_q, src_dq = getattr(lane.protocol, "q", None), getattr(lane.protocol, "dq", None)
        copy = None
        if own and isinstance(idx, slice) and isinstance(src_q, np.ndarray) and isinstance(src_dq, np.ndarray):
            try:
                mv = (memoryview(q)[idx], memoryview(dq)[idx], memoryview(src_q), memoryview(src_dq))
            except (TypeError, ValueError):  # (an array that is not a plain buffer: numpy's assignment)
                mv = None
            plain = mv is not None and all(m.format == "d" and m.ndim == 1 and m.c_contiguous and not m.readonly
                                           for m in mv)
            if plain and mv[0].shape == mv[2].shape and mv[1].shape == mv[3].shape:
                copy = (src_q, src_dq, *mv)
        out.append(copy)
    return q, dq, out


def _takes_views(protocol) -> bool:
    """Whether ``protocol.finish`` can hand its own arrays (``views=True``) rather than copies."""
    import inspect

    try:
        return "views" in inspect.signature(protocol.finish).parameters
    except (TypeError, ValueError):
        return False


def enable_frames(protocol) -> list:
    """A protocol's enable: its own ``enable_frames``, else the frames of its bring-up's enabling
    steps (the steps from the first that waits for ENABLED on)."""
    own = getattr(protocol, "enable_frames", None)
    if own is not None:
        return list(own())
    out: list = []
    for step in split_at_enable(protocol.bringup())[1]:
        out += list(step.frames() if callable(step.frames) else step.frames)
    return out


__all__ = ["ArmReplies", "DriveLoop", "enable_frames", "Until"]
