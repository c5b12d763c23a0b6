"""The replies the controller collects each cycle, supervised end to end.

Pure: no bus, no clock. The loop sends the frames of :class:`drivers.cycle_frames.CycleCodec`
and feeds every received frame to a :class:`ReplyCollector`, which decodes it, supervises it end
to end and applies it only if it is valid. Classic CAN (one state frame per joint, F/T in two
halves) and CAN FD (one packed frame each) have the same interface; the loop does not know which
it runs.

Sample counters. Every reply to SYNC (joint state, both F/T halves, the FD frames) carries the
counter of the SYNC it answers. Given that counter (:meth:`ReplyCollector.start_cycle`), each
received frame is classified:

- ``BAD_CRC``: the length or the CRC check failed (the frame is corrupt);
- ``REPEATED``: the same counter as the last accepted frame of that ID (a duplicate, or a drive
  whose counter froze);
- ``WRONG_SEQUENCE``: any other counter than this cycle's (a late, reordered or stale frame);
- ``OK``: this cycle's counter, first copy.

A frame that is not OK is rejected whole: it is decoded into locals and nothing is applied. An
expected frame with no OK copy by :meth:`ReplyCollector.finish` is ``MISSING``. Without a SYNC
counter (``start_cycle(None)``) the step rule alone is used (a step of 1..max_delta). Heartbeats
have their own counters and always use that rule. The rule is :func:`drivers.e2e.classify`.

The F/T sample of a cycle is applied only when both halves of the same sample counter are OK
(never mixed across samples) and the sensor did not flag it as a fault.
"""
from __future__ import annotations

from collections import Counter
from typing import TYPE_CHECKING, Iterable, NamedTuple, Sequence

import numpy as np

from drivers.e2e import COUNTER_MODULO, E2EStatus, check_max_delta, classify
from drivers.protocol import (
    ID_FT_FD,
    ID_FT_FORCE,
    ID_FT_TORQUE,
    ID_JOINT_STATE,
    ID_STATE_FD,
    PROTOCOL_VERSION,
    DriveState,
    FtStatus,
)
from drivers.reply_feeds import (
    _DRIVE_STATES,
    _FT,
    _FT_STATUSES,
    _HEARTBEAT,
    _STATE,
    _STATE_FD,
    BAD_CRC,
    MISSING,
    OK,
    ft_feed,
    heartbeat_feed,
    state_feed,
)
from hil.errors import ProtocolError, StartupError

if TYPE_CHECKING:
    from drivers.cycle_frames import CycleCodec


_new_tuple = tuple.__new__
_FT_OK = FtStatus.OK  # (an Enum member looked up on its class costs ~850 instructions a time)


class Heartbeat(NamedTuple):
    """One accepted heartbeat. joint: 0-based."""

    joint: int
    state: DriveState
    fault_code: int
    protocol_version: int


class CycleReplies(NamedTuple):
    """What one cycle's replies gave. Arrays are copies (the collector's own with
    ``finish(views=True)``); shapes (n,) or (6,).

    q [rad], dq [rad/s]: the latest accepted joint sample (held from an earlier cycle where
    ``joint_fresh`` is False). joint_status: the cycle's verdict per joint — OK if a valid sample
    was applied, else why not (the rejection reason of the last bad frame, or MISSING).
    f_int: (Fx, Fy, Fz [N], Tx, Ty, Tz [N m]), the latest applied F/T sample; ft_status its
    verdict like joint_status; ft_sensor: the sensor's own status of the sample received this
    cycle (a FAULT sample is not applied; a SATURATED one is, and is flagged). rejected: frames
    rejected this cycle; missing: expected frames without a valid copy; foreign: frames with IDs
    this codec does not read (another node, a babbling one). heartbeats: accepted this cycle.
    """

    q: np.ndarray
    dq: np.ndarray
    drive_state: tuple[DriveState, ...]
    joint_fresh: tuple[bool, ...]
    joint_status: tuple[E2EStatus, ...]
    f_int: np.ndarray
    ft_fresh: bool
    ft_status: E2EStatus
    ft_sensor: FtStatus
    heartbeats: tuple[Heartbeat, ...]
    rejected: int
    missing: int
    foreign: int

    @property
    def all_fresh(self) -> bool:
        return all(self.joint_fresh) and self.ft_fresh


class ReplyCollector:
    """Decodes, supervises and applies one cycle's replies (module doc). Not thread-safe.

    counts: {(frame_id, E2EStatus): n} since creation; joint_counts[j]: {E2EStatus: n} per joint;
    ft_counts: {E2EStatus: n} for the F/T sample; foreign_frames: frames of IDs not read.
    (Accepted frames are counted per ID in a plain list on the hot path and folded into
    ``counts`` and ``joint_counts`` when those are read.)
    """

    def __init__(self, codec: CycleCodec, max_delta: int = 2, out: tuple | None = None):
        """out: optional (q, dq, f_int) float64 arrays of shapes (n,), (n,), (6,) to hold the
        latest accepted sample (``self.q``...) in place of arrays of its own: the loop passes
        views into its cycle record, which then holds the sample that finish() returned (a
        copy) until the next frame is fed. Their contents at the call are the held sample.
        Accepted values are stored through memoryviews of them (``_qv``...): a float stored
        into a memoryview costs half what numpy's item assignment does."""
        self.codec = codec
        self.max_delta = check_max_delta(max_delta)
        p = codec.protocol
        n = self.n = codec.n_joints
        if out is None:
            self.q, self.dq, self.f_int = np.zeros(n), np.zeros(n), np.zeros(6)
        else:
            self.q, self.dq, self.f_int = out
            for name, a, size in (("q", self.q, n), ("dq", self.dq, n), ("f_int", self.f_int, 6)):
                if not (isinstance(a, np.ndarray) and a.shape == (size,) and a.dtype == np.float64):
                    raise ValueError(f"collector out: {name} must be a float64 array of shape ({size},)")
        self._qv, self._dqv, self._fv = memoryview(self.q), memoryview(self.dq), memoryview(self.f_int)
        self.drive_state = [DriveState.BOOT] * n
        self.fault_code = [0] * n
        self.protocol_version: list[int | None] = [None] * n
        self._counts: Counter = Counter()
        self._joint_counts = [Counter() for _ in range(n)]
        self.ft_counts: Counter = Counter()
        self.ft_sensor_counts: Counter = Counter()
        self.foreign_frames = 0
        self._expected_ids = codec.expected_reply_ids()
        self._handlers: dict = {}
        if codec.fd:
            c = p.codec(ID_STATE_FD)
            idx = [(c.index[f"J{j + 1}_State"], c.index[f"J{j + 1}_Position"], c.index[f"J{j + 1}_Velocity"])
                   for j in range(n)]
            self._handlers[ID_STATE_FD] = (self._on_state_fd, c, tuple(idx), _STATE_FD)
            if codec.ft:
                c = p.codec(ID_FT_FD)
                self._handlers[ID_FT_FD] = (self._on_ft_fd, c, self._ft_layout(c, "FxFyFzTxTyTz"), _FT)
        else:
            for j, fid in enumerate(p.joint_state_ids()):
                c = p.codec(fid)
                self._handlers[fid] = (self._on_state, c, (j, c.index["State"], c.index["Position"],
                                                          c.index["Velocity"]), _STATE)
            if codec.ft:
                for half, fid, axes in ((0, ID_FT_FORCE, "FxFyFz"), (1, ID_FT_TORQUE, "TxTyTz")):
                    c = p.codec(fid)
                    self._handlers[fid] = (self._on_ft_half, c, (half,) + self._ft_layout(c, axes), _FT)
        for j, fid in enumerate(p.heartbeat_ids()):
            c = p.codec(fid)
            self._handlers[fid] = (self._on_heartbeat, c, (j, c.index["State"], c.index["FaultCode"],
                                                          c.index["ProtocolVersion"]), _HEARTBEAT)
        # Per ID read, a slot (the last item of its handler): its last accepted counter (None:
        # none yet) and its accepted frames not yet in counts, in lists (the generated feeds
        # index them by constant, at a fraction of a dict look-up's cost).
        self._handlers = {fid: (*h, slot) for slot, (fid, h) in enumerate(self._handlers.items())}
        self._last: list[int | None] = [None] * len(self._handlers)
        self._ok = [0] * len(self._handlers)
        self._fresh, self._status, self._got = [False] * n, [MISSING] * n, set()  # reset in place
        self._ft_halves: list = [None, None]  # (counter, values, status) per accepted half; in place
        # The frames of every cycle (classic joint states, both F/T halves, the heartbeats): one
        # generated function each, the steps of feed() below with its dispatch and look-ups
        # folded into constants, because they are most of the collector's time a cycle.
        self._fast: dict = {}
        if not codec.fd:
            for j, fid in enumerate(p.joint_state_ids()):
                self._fast[fid] = state_feed(self, fid, j, p.codec(fid))
            if codec.ft:
                for fid in (ID_FT_FORCE, ID_FT_TORQUE):
                    self._fast[fid] = ft_feed(self, fid, self._handlers[fid][2], p.codec(fid))
        for fid in p.heartbeat_ids():
            self._fast[fid] = heartbeat_feed(self, fid, self._handlers[fid][2], p.codec(fid), Heartbeat)
        # per slot: the ID and the joints whose counts an accepted frame adds to
        self._ok_ids = tuple((fid, (layout[0],) if kind is _STATE else tuple(range(n)) if kind is _STATE_FD else ())
                             for fid, (_h, _c, layout, kind, _slot) in self._handlers.items())
        self._none_fresh, self._all_missing = (False,) * n, (MISSING,) * n  # what start_cycle resets to
        self.start_cycle(None)

    # --- counts ----------------------------------------------------------------------------------
    def _fold(self) -> None:
        ok = self._ok
        for slot, (fid, joints) in enumerate(self._ok_ids):
            k = ok[slot]
            if k:
                self._counts[(fid, OK)] += k
                for j in joints:
                    self._joint_counts[j][OK] += k
                ok[slot] = 0

    @property
    def counts(self) -> Counter:
        self._fold()
        return self._counts

    @property
    def joint_counts(self) -> list[Counter]:
        self._fold()
        return self._joint_counts

    @staticmethod
    def _ft_layout(c, axes: str) -> tuple:
        names = [axes[i:i + 2] for i in range(0, len(axes), 2)]
        idx = tuple(c.index[a] for a in names)
        # Saturated: within half a step of the end of the signal's range.
        limits = tuple((lo + scale / 2, hi - scale / 2) for lo, hi, scale in (c.ranges[a] for a in names))
        return c.index["Status"], idx, limits

    # --- the cycle -------------------------------------------------------------------------------
    def start_cycle(self, sync_counter: int | None) -> None:
        """Begin a cycle whose replies must carry ``sync_counter`` (None: sequence rule only)."""
        self._expect = None if sync_counter is None else sync_counter % COUNTER_MODULO
        self._fresh[:] = self._none_fresh  # in place: the generated feeds hold these objects
        self._status[:] = self._all_missing
        self._got.clear()
        self._ft_halves[:] = (None, None)
        self._ft_fresh = False
        self._ft_status = MISSING
        self._ft_sensor = _FT_OK
        self._heartbeats: list[Heartbeat] = []
        self._rejected = 0
        self._foreign = 0

    @property
    def complete(self) -> bool:
        """Every expected reply of this cycle is in (valid)."""
        return self._got >= self._expected_ids

    def _classify(self, slot: int, counter: int, sample: bool) -> E2EStatus:
        """drivers.e2e.classify for the ID at ``slot``; a heartbeat (``sample`` False) has its own
        counter, never the SYNC's."""
        return classify(self._last[slot], counter, self._expect if sample else None, self.max_delta)

    @property
    def feeds(self) -> dict:
        """{frame_id: its generated feed}: ``feeds[frame_id](data)`` is ``feed(frame_id, data)``
        for these IDs without feed()'s dispatch (a caller that feeds many frames looks them up
        itself, ~0.1 us a frame less; any other ID goes to feed())."""
        return self._fast

    def feed(self, frame_id: int, data: bytes | bytearray) -> E2EStatus | None:
        """Handle one received frame. Returns its verdict, or None for an ID this codec does not
        read (counted in ``foreign_frames``). Never raises for bad frame content."""
        fast = self._fast.get(frame_id)
        if fast is not None:
            return fast(data)
        h = self._handlers.get(frame_id)
        if h is None:
            self.foreign_frames += 1
            self._foreign += 1
            return None
        handler, codec, layout, kind, slot = h
        try:
            values = codec.decode_values(data)
        except ProtocolError:
            self._reject(frame_id, BAD_CRC, kind)
            return BAD_CRC
        counter = values[codec.counter_index]
        status = self._classify(slot, counter, kind is not _HEARTBEAT)
        if status is not OK:
            self._reject(frame_id, status, kind)
            return status
        self._last[slot] = counter
        self._ok[slot] += 1
        handler(frame_id, values, layout, counter)
        return OK

    def _reject(self, frame_id: int, status: E2EStatus, kind: str) -> None:
        self._counts[(frame_id, status)] += 1
        self._rejected += 1
        if kind is _STATE:
            j = frame_id - ID_JOINT_STATE - 1
            self._joint_counts[j][status] += 1
            if not self._fresh[j]:
                self._status[j] = status
        elif kind is _STATE_FD:
            for j in range(self.n):
                self._joint_counts[j][status] += 1
                if not self._fresh[j]:
                    self._status[j] = status
        elif kind is _FT:
            self.ft_counts[status] += 1
            if self._ft_status is not OK:
                self._ft_status = status

    # --- handlers: called with fully decoded, accepted frames only ------------------------------
    def _on_state(self, frame_id: int, v: list, layout: tuple, counter: int) -> None:
        j, i_state, i_pos, i_vel = layout  # (counts are folded from _ok)
        self._qv[j] = v[i_pos]
        self._dqv[j] = v[i_vel]
        self.drive_state[j] = _DRIVE_STATES[v[i_state] & 3]
        self._fresh[j] = True
        self._status[j] = OK
        self._got.add(frame_id)

    def _on_state_fd(self, frame_id: int, v: list, layout: tuple, counter: int) -> None:
        q, dq, ds = self._qv, self._dqv, self.drive_state
        for j, (i_state, i_pos, i_vel) in enumerate(layout):
            q[j] = v[i_pos]
            dq[j] = v[i_vel]
            ds[j] = _DRIVE_STATES[v[i_state] & 3]
            self._fresh[j] = True
            self._status[j] = OK
        self._got.add(frame_id)

    @staticmethod
    def _sensor_status(v: list, i_status: int, idx: tuple, limits: tuple) -> FtStatus:
        s = v[i_status]
        status = _FT_STATUSES[s] if 0 <= s <= 2 else FtStatus.FAULT
        if status is FtStatus.OK:
            for i, (lo, hi) in zip(idx, limits):
                if v[i] <= lo or v[i] >= hi:  # at the end of the range: saturated, whatever it says
                    return FtStatus.SATURATED
        return status

    def _apply_ft(self, values: Sequence[float], sensor: FtStatus) -> None:
        """A whole, valid sample: applied unless the sensor says it could not measure."""
        self._ft_sensor = sensor
        self._ft_status = OK
        self.ft_counts[OK] += 1
        self.ft_sensor_counts[sensor] += 1
        if sensor is not FtStatus.FAULT:
            fv = self._fv  # (Fx, Fy, Fz, Tx, Ty, Tz): through the memoryview, at half numpy's cost
            fv[0], fv[1], fv[2], fv[3], fv[4], fv[5] = values
            self._ft_fresh = True

    def _on_ft_fd(self, frame_id: int, v: list, layout: tuple, counter: int) -> None:
        i_status, idx, limits = layout
        self._got.add(frame_id)
        self._apply_ft([v[i] for i in idx], self._sensor_status(v, i_status, idx, limits))

    def _on_ft_half(self, frame_id: int, v: list, layout: tuple, counter: int) -> None:
        half, i_status, idx, limits = layout
        self._got.add(frame_id)
        self._ft_halves[half] = (counter, tuple(v[i] for i in idx), self._sensor_status(v, i_status, idx, limits))
        a, b = self._ft_halves
        if a is not None and b is not None and a[0] == b[0]:  # both halves of one sample
            self._apply_ft(a[1] + b[1], max(a[2], b[2]))
            self._ft_halves[:] = (None, None)

    def _on_heartbeat(self, frame_id: int, v: list, layout: tuple, counter: int) -> None:
        j, i_state, i_fault, i_version = layout
        if j >= self.n:
            return
        state = _DRIVE_STATES[v[i_state] & 3]
        self.drive_state[j] = state
        self.fault_code[j] = v[i_fault]
        self.protocol_version[j] = v[i_version]
        self._heartbeats.append(Heartbeat(j, state, v[i_fault], v[i_version]))

    # --- end of cycle ----------------------------------------------------------------------------
    def finish(self, views: bool = False) -> CycleReplies:
        """Close the cycle: count every expected frame without a valid copy as MISSING.

        views: q, dq and f_int are the collector's own arrays (``self.q``...: the ``out`` given
        at creation, which the next frames fed rewrite), not copies: for a caller that is done
        with them before it feeds the next cycle (the loop: three copies, ~6k instructions, less)."""
        missing = 0
        if len(self._got) != len(self._expected_ids):  # (_got only ever holds expected IDs)
            for fid in self._expected_ids - self._got:
                self._counts[(fid, MISSING)] += 1
                missing += 1
            for j in range(self.n):
                if not self._fresh[j]:
                    self._joint_counts[j][MISSING] += 1
        if self.codec.ft and self._ft_status is not OK:
            self.ft_counts[MISSING] += 1
        # (made as a tuple is: a named tuple's own __new__ is Python code, ~1 us for 13 fields)
        q, dq, f_int = (self.q, self.dq, self.f_int) if views else (self.q.copy(), self.dq.copy(), self.f_int.copy())
        return _new_tuple(CycleReplies, (
            q, dq, tuple(self.drive_state), tuple(self._fresh),
            tuple(self._status), f_int, self._ft_fresh,
            self._ft_status if self.codec.ft else OK, self._ft_sensor, tuple(self._heartbeats),
            self._rejected, missing, self._foreign))

    def reset(self, frame_id: int | None = None) -> None:
        """Forget the counter reference (after a drive reset), for one ID or all."""
        if frame_id is None:
            self._last[:] = [None] * len(self._last)  # in place: the generated feeds hold the list
        elif frame_id in self._handlers:
            self._last[self._handlers[frame_id][4]] = None

    def rejected_total(self) -> int:
        return sum(n for (_, s), n in self.counts.items() if s is not OK and s is not MISSING)


def check_protocol_versions(heartbeats: Iterable[Heartbeat], n_joints: int,
                            expected: int = PROTOCOL_VERSION) -> None:
    """Refuse to start unless every joint's drive said, in a heartbeat, that it speaks ``expected``.

    Pure: give it the heartbeats collected at start-up. Raises :class:`~hil.errors.StartupError`
    naming every joint with another version or without a heartbeat.
    """
    seen: dict[int, int] = {}
    for hb in heartbeats:
        seen[hb.joint] = hb.protocol_version
    problems = []
    for j in range(n_joints):
        v = seen.get(j)
        if v is None:
            problems.append(f"joint {j + 1}: no heartbeat")
        elif v != expected:
            problems.append(f"joint {j + 1}: protocol version {v}")
    if problems:
        raise StartupError("drives refused: " + "; ".join(problems)
                           + f" (this controller speaks protocol version {expected})")
