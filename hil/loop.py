"""The fixed-rate control loop: SYNC, collect replies, law, safety, torques, record.

Timing: cycle k starts at t0 + k·T on CLOCK_MONOTONIC (absolute deadlines, no drift). The loop
sleeps until ``spin_us`` before the start, then spins. A cycle whose torque frames leave after
its period has ended is an overrun: counted with its size, recorded in that cycle's record, never
absorbed. A cycle that ends more than half a period into the next slot makes the loop skip to
the next period boundary rather than run cycles back to back; skipped slots are counted. (On
this project's VMs the vCPU itself stalls for 1-7 ms a few times a second — measured with a bare
spin loop — and each such stall is one overrun and a few skipped slots.)

Nothing on this thread blocks except the bus: setpoints are polled from Zenoh's own FIFO (no
Python callback thread competes for the GIL) in the wait's spin and once in the cycle, after
its replies (``_spin_polling``); records leave through the non-blocking
:class:`~logs.recorder.Recorder`.

The cycle record is built where its parts are made, in one staged ring record (``_stage``):
the reply collector writes q, dq and F_int into its values, the stiffness law its terms, the
safety stage the limited torque, and every batch of frames sent or received is packed after
them as it goes (one frame group a batch, by a function generated for the batch's ids, lengths
and flags: ``_frame_logger``); the hand-off after the torques packs the header and the timing
and hands the whole record over, one copy into the ring. Another law (inertia shaping), a
failed law, or a cycle with more frames than the stage holds goes as parts (values joined,
frames joined): the same bytes (tests/test_recorder_pack.py).
"""
from __future__ import annotations

import copy
import math
import struct
import sys
import time

import can
import numpy as np

from drivers.bus import BusHealth, BusState, SafeSender, fast_bus, frames_of
from drivers.codec import generate
from drivers.cycle_codec import CycleCodec, TxCounters, check_protocol_versions
from drivers.e2e import E2EStatus
from control.laws import Setpoint
from drivers.protocol import PROTOCOL_VERSION, DriveState, NmtCommand, Protocol, TorqueMode
from hil import rt
from hil.config import Config
from hil.controller import LAWS, Controller
from hil.errors import LogError, StartupError
from hil.loop_stats import LoopStats, LoopSummary
from hil.operator import SOURCE_SAFETY, OperatorMixin
from hil.safety import FAULT_NAMES, Health
from hil.schedule import next_slot
from hil.setpoint import Smoother
from logs.recorder import Recorder
from logs.schema import (
    FRAME_FD,
    Fault,
    CYCLE_FRAMES_HEADER,
    FRAME_REJECTED,
    FRAME_TX,
    HEALTH_BUS_ERROR,
    HEALTH_DRIVE_FAULT,
    HEALTH_FT_FRESH,
    HEALTH_SCHEDULE_SLIP,
    HEALTH_STATE_FRESH,
    KIND_CYCLE_FRAMES,
    RECORD_HEADER,
    STAGE_HEAD_AT,
    STAGE_HEADER_AT,
    STAGE_SIZES,
    STAGE_SIZES_AT,
    STAGE_VALUES_AT,
    CycleBuffer,
    CycleLayout,
    frame_table,
    pack_frames,
)

STATE_DECIMATION = 20  # publish hil/<robot>/state every 20th cycle (50 Hz at 1 kHz)
WARM_UP_ROUNDS = 50  # computations of a cycle run before the drives are enabled (_warm_up)
_TWO_F8 = struct.Struct("<dd")


FRAMES_BYTES = 64 << 10  # room for a cycle's logged frames in the stage (~2900 classic; more spill)
# Frame loggers (_frame_logger) compiled in a run at most: a cycle's batches are a few shapes (SYNC,
# the replies with or without a heartbeat, the torques), while a node sending frames of ever new
# ids or lengths would otherwise have one compiled (~0.2 ms) a batch; past this, new shapes take
# the general packing. And a batch of more frames than this is not compiled (one argument a frame).
LOGGERS_COMPILED = 32
LOGGER_FRAMES_MAX = 64
# Setpoints are polled in the wait's spin every EARLY_POLL_EVERY_NS until this long before the
# deadline (ControlLoop._spin_polling), and once more in the cycle after its replies.
EARLY_POLL_GUARD_US = 60
EARLY_POLL_GUARD_NS = EARLY_POLL_GUARD_US * 1000
EARLY_POLL_EVERY_NS = 20_000


def _frame_logger(received: bool, ids: tuple, flags: tuple, lengths: tuple):
    """A generated function that logs a batch of frames of these ids, flags and payload lengths
    as one frame group (logs.schema FRAME_GROUP) into a staged record: the checks that the batch
    is of this shape (one comparison a field, on locals and constants) and one ``pack_into`` of
    the time, the group's table (packed here, once) and the payloads. Per frame that is a
    fraction of packing each frame's header (~1.4k instructions a ``pack_into``): a batch repeats
    its shape every cycle.

    ``received``: ``log(stage, off, fend, msgs)`` for received messages of one timestamp object
    (what ``_log_received`` sees: one batch as the in-process bus stamps it, one frame on a real
    bus), the time from it; else ``log(stage, off, fend, t, frames)`` for sent ``(id, data)``
    pairs at wall time ``t``. Returns the offset after the group, or 0 (nothing written) when
    the batch is not of this shape or does not fit before ``fend``."""
    n = len(ids)
    table = frame_table(ids, flags, lengths)
    packer = struct.Struct(f"<q{len(table)}s" + "".join(f"{k}s" for k in lengths))
    if received:
        unpack, args = ", ".join(f"m{j}" for j in range(n)), "stage, off, fend, msgs"
        t = "int(ts * 1e9) if ts else time_ns()"
        checks = [f"m{j}.arbitration_id != {fid}" for j, fid in enumerate(ids)]
        checks += [f"{'not ' if fl & FRAME_FD else ''}m{j}.is_fd" for j, fl in enumerate(flags)]
        checks += [f"m{j}.timestamp is not ts" for j in range(1, n)]
        checks += [f"len(d{j} := m{j}.data) != {k}" for j, k in enumerate(lengths)]
        body = ["    try:", f"        {unpack}, = msgs", "    except ValueError:", "        return 0",
                "    ts = m0.timestamp"]
    else:
        unpack, args, t = ", ".join(f"(i{j}, d{j})" for j in range(n)), "stage, off, fend, t, frames", "t"
        checks = [f"i{j} != {fid}" for j, fid in enumerate(ids)] + [f"len(d{j}) != {k}" for j, k in enumerate(lengths)]
        body = ["    try:", f"        {unpack}, = frames", "    except ValueError:", "        return 0"]
    body += [f"    if {' or '.join(checks)}:", "        return 0",
             f"    end = off + {packer.size}", "    if end > fend:", "        return 0",
             f"    pack(stage, off, {t}, table, {', '.join(f'd{j}' for j in range(n))})", "    return end"]
    ns = {"pack": packer.pack_into, "table": table, "time_ns": time.time_ns}
    return generate("log_frames", args, body, ns, f"<frame logger {'rx' if received else 'tx'} {n}>")


# The 32 Health values, by their record's health bits (logs.schema HEALTH_*, which are Health's
# five flags as the bits 1, 2, 4, 8, 16 in its order): the cycle makes the bits, then takes the Health.
if (HEALTH_STATE_FRESH, HEALTH_FT_FRESH, HEALTH_DRIVE_FAULT, HEALTH_BUS_ERROR) != (1, 2, 4, 8):
    raise ImportError("hil.loop: the health bits (logs.schema HEALTH_*) are no longer 1, 2, 4, 8 in Health's order")
if HEALTH_SCHEDULE_SLIP != 16 or Health._fields[4] != "schedule_slip":
    raise ImportError("hil.loop: the schedule-slip health bit is no longer 16, Health's fifth flag")
_HEALTHS = tuple(Health(*(bool(bits & (1 << i)) for i in range(5))) for bits in range(32))
# Enum members the cycle tests, as module constants: a member looked up on its Enum class
# (``TorqueMode.TORQUE``) costs ~850 instructions a time, a module constant ~50.
_ERROR_ACTIVE, _DRIVE_FAULT = BusState.ERROR_ACTIVE, DriveState.FAULT
_TORQUE, _TORQUE_OFF = TorqueMode.TORQUE, TorqueMode.OFF
_SCHEDULE_SLIP = Fault.SCHEDULE_SLIP
_NDARRAY = np.ndarray
# The fields _static writes (the setpoint's, the wrench, the posture target), in its order.
_STATIC = ("x0", "v0", "K", "B", "M", "wrench", "posture")
if Setpoint._fields != _STATIC[:5]:  # _static unpacks a Setpoint in _STATIC's order
    raise ImportError(f"hil.loop: Setpoint fields {Setpoint._fields} are not {_STATIC[:5]}")
_UNSET = object()  # in _static_cache: nothing written yet (None is a value a setpoint may hold)
NO_STATIC = (_UNSET,) * 13


class ControlLoop(OperatorMixin):
    def __init__(self, cfg: Config, controller: Controller, protocol: Protocol, bus: can.BusABC,
                 recorder: Recorder | None, setpoints, embedded=None):
        """setpoints: has ``poll() -> list[SetpointMessage]`` (a SetpointServer, or a fake).
        embedded: optional (SimTarget, its bus), served from this thread right after SYNC."""
        self.cfg, self.controller, self.protocol, self.bus = cfg, controller, protocol, bus
        self.recorder, self.setpoints, self.embedded = recorder, setpoints, embedded
        self.model = controller.model
        n, m = protocol.n_joints, self.model.task_dim
        self.layout = CycleLayout(n, m)
        self._record_bytes = 8 * self.layout.size
        self._static_cache: tuple = NO_STATIC  # see _static
        if sys.byteorder != "little":
            raise LogError("the cycle record is packed little-endian; this host is big-endian")
        # The cycle's ring record, staged where its parts are made (logs.schema STAGE_*): the
        # header, then the values (a CycleBuffer: the collector writes q, dq and F_int there,
        # the stiffness law its terms, _static the setpoint's values when they change), then
        # the logged frames (a frame group a batch sent or received, logs.schema FRAME_GROUP,
        # packed as it goes by a logger generated for the batch's shape, _frame_logger; up to
        # _foff, past the stage's room into _spill). The hand-off packs the cycle header and
        # the timing (the kind byte is written here, the record's sizes when the frames' length
        # changes: _stage_sizes), copies the limited torque and hands the whole record over: one
        # copy.
        self._stage = bytearray(STAGE_VALUES_AT + self._record_bytes + FRAMES_BYTES)
        self._stage[STAGE_HEADER_AT] = KIND_CYCLE_FRAMES
        self._stagev = memoryview(self._stage)
        self._buf = CycleBuffer(self.layout, self._stage, STAGE_VALUES_AT)
        self._fbase = self._foff = STAGE_VALUES_AT + self._record_bytes
        self._fend = len(self._stage)
        self._spill: list[bytes] = []
        # The frame loggers (_frame_logger) in use, sent and received, by a batch's first id and
        # number of frames (the shape such a batch had last: the cycle's batches each start with
        # their own id, and the replies with the drives' heartbeats, every 100 ms, are longer
        # than without: keyed by the id alone, each would evict the other's logger and both be
        # packed the general way, ~70 us on a 7-DOF heartbeat cycle and ~20 us on the next),
        # every one compiled, by shape, and the shapes to compile (_learn, _compile_loggers).
        self._tx_loggers: dict[tuple[int, int], object] = {}
        self._rx_loggers: dict[tuple[int, int], object] = {}
        self._loggers: dict[tuple, object] = {}
        self._to_compile: list[tuple] = []
        # the record's length field without the frames (logs.schema CYCLE_FRAMES_HEADER)
        self._len0 = CYCLE_FRAMES_HEADER.size - RECORD_HEADER.size + self._record_bytes
        self._stage_sizes(self._fbase)  # (the record as handed over: _record, see _stage_sizes)
        self._put = None if recorder is None else recorder.staged_put(self._stage, STAGE_HEADER_AT, STAGE_HEAD_AT)
        self._static_views = tuple(self._buf.flat[k] for k in (*_STATIC, "law", "posture_gains"))
        # The per-cycle codec is the one place that knows the frames (classic or CAN FD packed);
        # the collector decodes, supervises end to end and applies only valid frames.
        self.codec = CycleCodec(protocol, fd=cfg.bus.fd)
        self.collector = self.codec.collector(out=(self._buf.q, self._buf.dq, self._buf.f_int))
        self.tx = TxCounters()
        # Only the frames the codec makes for the controller go on the bus (drivers.bus.SafeSender).
        self.sender = SafeSender(bus, allowed_ids=self.codec.tx_ids())
        # The bus's ways to read what is waiting, looked up once (_receive).
        fast = fast_bus(bus)
        self._drain, self._recv_nowait = fast.drain, fast.recv_nowait
        self.bus_health = BusHealth()
        self.q = np.zeros(n)
        self.dq = np.zeros(n)
        self.f_int = np.zeros(6)
        self.drive_state: tuple = (DriveState.BOOT,) * n
        self._pulses = None
        if embedded is not None and getattr(embedded[0].plant, "pulses", ()):
            self._pulses = embedded[0].plant.pulses
        self._last_pulse = None
        self.smoother: Smoother | None = None
        self.period_ns = cfg.loop.period_ns
        self.phase_timing = cfg.loop.phase_timing
        self.dt_s = self.period_ns / 1e9
        self.spin_ns = int(cfg.loop.spin_us * 1e3)
        # Setpoints taken in the wait's spin, up to EARLY_POLL_GUARD_US before the deadline (none
        # when the spin is shorter than that): see _spin_polling.
        self.early_poll_ns = EARLY_POLL_GUARD_NS if self.spin_ns > EARLY_POLL_GUARD_NS else 0
        self.reply_timeout_ns = int(cfg.loop.reply_timeout_us * 1e3)
        self.wall_offset_ns = time.time_ns() - time.monotonic_ns()
        self.safety = controller.safety
        self._pending: dict[str, list] = {"enable": [], "disable": [], "reset_fault": []}
        self._reset_deadline = 0
        self._last_health = Health(True, True, False, False)
        self._foreign_version = False  # a heartbeat with another protocol version was seen
        self._last_setpoint_cycle = 0
        self._stale_cycles = int(cfg.controller.setpoint_timeout_s * cfg.loop.rate_hz)
        self._last_x: list[float] = [0.0] * self.model.task_dim  # the last finite x (a list: see cycle)
        self.events: list[dict] = []  # faults and command results, newest last (bounded)
        self.rt_report: rt.RtReport | None = None
        self._prepared = False
        # A gap between two cycles' torque commands longer than [safety] max_cycle_gap_ms latches
        # schedule_slip (the drives' watchdog would cut torque): known at the wake-up after it,
        # before that cycle's torques, or (a stall inside a cycle) once that cycle's torques are out.
        self.stats = LoopStats(self.period_ns, cfg.loop.rate_hz, int(round(cfg.safety.max_cycle_gap_ms * 1e6)))
        self._gap_text = ""
        self.rejected_frames = 0
        self.missing_frames = 0
        self.setpoints_accepted = 0
        self.setpoints_rejected = 0
        self.setpoints_superseded = 0  # not validated: a newer one came in the same cycle
        self.commands_run = 0
        self.commands_refused = 0
        self._setpoint_budget = cfg.zenoh.setpoints_per_cycle  # verdicts left for this cycle
        self._setpoint_bytes = cfg.zenoh.max_payload_bytes  # and their payloads' bytes
        self._refusal_windows: dict[str, list] = {}  # kind -> [cycle of the next event, counted since]
        self._refusal_window_cycles = max(1, int(round(cfg.loop.rate_hz)))  # one second
        self.loop_error: str | None = None  # set when an unexpected exception stopped the loop
        self._setpoints_to_log: list = []  # taken, not yet recorded (OperatorMixin._log_setpoints)

    # --- bus helpers ---------------------------------------------------------------------------
    def _send_all(self, frames) -> int:
        """Send ``(frame_id, data)`` frames (CAN FD with bit-rate switch when longer than 8
        bytes, as ``CycleCodec.to_message``), as one batch; returns the clock after the last one
        [ns], which is also the time the recorder gets for them (one clock read per batch: in
        User-Mode Linux, where the vcan tests run, every clock read is a system call of 10-35 us)."""
        oks = self.sender.send_many(frames_of(frames))
        t_ns = time.monotonic_ns()
        if self.recorder is None or not frames:
            return t_ns
        t = t_ns + self.wall_offset_ns
        if oks is None and not self._spill:  # every frame handed to the bus: its logger, if it has one
            log = self._tx_loggers.get((frames[0][0], len(frames)))
            if log is not None:
                end = log(self._stage, self._foff, self._fend, t, frames)
                if end:
                    self._foff = end
                    return t_ns
        ids = tuple(fid for fid, _data in frames)
        payloads = [data for _fid, data in frames]
        flags = tuple(FRAME_TX | (FRAME_FD if len(data) > 8 else 0) | (0 if ok else FRAME_REJECTED)
                      for data, ok in zip(payloads, oks or (True,) * len(frames)))
        self._log_bytes(pack_frames(t, ids, flags, payloads))
        if oks is None:
            self._learn(self._tx_loggers, False, ids, flags, tuple(map(len, payloads)))
        return t_ns

    def _learn(self, loggers: dict, received: bool, ids: tuple, flags: tuple, lengths: tuple) -> None:
        """A batch of this shape was logged the general way: the logger of its shape for the
        next batch that starts with its first id and has as many frames, at once if it was
        compiled before, else once compiled (_compile_loggers, within LOGGERS_COMPILED)."""
        key = (received, ids, flags, lengths)
        log = self._loggers.get(key)
        if log is not None:
            loggers[ids[0], len(ids)] = log
        elif len(ids) <= LOGGER_FRAMES_MAX:
            self._to_compile.append((loggers, key))

    def _compile_loggers(self) -> None:
        """Compile the loggers of the shapes _learn saw (~0.2 ms for the replies of a 7-DOF arm):
        called where the cycle's torques are out, so a new shape never delays them."""
        for loggers, key in self._to_compile:
            log = self._loggers.get(key)
            if log is None:
                if len(self._loggers) >= LOGGERS_COMPILED:
                    break
                log = self._loggers[key] = _frame_logger(*key)
            loggers[key[1][0], len(key[1])] = log
        self._to_compile.clear()

    def _log_bytes(self, group: bytes) -> None:
        """A packed frame group into the cycle's record: into the stage while it has room, then
        (a cycle of thousands of frames, a babbling node) after it in ``_spill``."""
        off = self._foff
        if not self._spill and off + len(group) <= self._fend:
            self._stage[off:off + len(group)] = group
            self._foff = off + len(group)
        else:
            self._spill.append(group)

    def _nmt(self, command: NmtCommand) -> None:
        self._send_all((self.codec.nmt_frame(command, 0, self.tx),))

    def _serve_embedded(self) -> None:
        if self.embedded is not None:
            target, target_bus = self.embedded
            target.serve(target_bus)

    def _take_all(self, msgs) -> None:
        """Received frames: an error frame updates the bus state; a data frame goes to the
        collector (decoded, checked end to end, applied if valid) and to the record. A frame
        with a generated feed (the collector's ``feeds``: every reply of a classic bus) is
        handed to it directly, any other to ``feed``."""
        feed, fast, observe = self.collector.feed, self.collector.feeds.get, self.bus_health.observe
        if self.recorder is None:
            for msg in msgs:
                if not (msg.is_error_frame and observe(msg)):
                    fid = msg.arbitration_id
                    f = fast(fid)
                    if f is not None:
                        f(msg.data)
                    else:
                        feed(fid, msg.data)
            return
        # The batch is logged as a whole when every frame was a data frame the end-to-end check
        # did not refuse (the loop stops at the first that is not); else frame by frame.
        ok = E2EStatus.OK
        it = iter(msgs)
        for msg in it:
            if msg.is_error_frame and observe(msg):
                break
            fid, data = msg.arbitration_id, msg.data
            f = fast(fid)
            status = f(data) if f is not None else feed(fid, data)
            if status is not ok and status is not None:
                break
        else:
            # By the logger of the shape a batch starting with the same id had last (here, not
            # in _log_received: on a real bus this runs for every frame, one at a time)
            if msgs and not self._spill:
                log = self._rx_loggers.get((msgs[0].arbitration_id, len(msgs)))
                if log is not None:
                    end = log(self._stage, self._foff, self._fend, msgs)
                    if end:
                        self._foff = end
                        return
            if msgs:
                self._log_received(msgs)
            return
        # The frames before this one as they were; this one refused, or an error frame (not
        # logged); the rest frame by frame.
        rest = list(it)
        rows = [(m.timestamp, m.arbitration_id, FRAME_FD if m.is_fd else 0, m.data)
                for m in msgs[:len(msgs) - len(rest) - 1]]
        if not msg.is_error_frame:
            rows.append((msg.timestamp, fid, (FRAME_FD if msg.is_fd else 0) | FRAME_REJECTED, data))
        for msg in rest:
            if msg.is_error_frame and observe(msg):
                continue
            status = feed(msg.arbitration_id, msg.data)
            rows.append((msg.timestamp, msg.arbitration_id, (FRAME_FD if msg.is_fd else 0)
                         | (FRAME_REJECTED if status is not ok and status is not None else 0), msg.data))
        self._log_rows(rows)

    def _log_received(self, msgs) -> None:
        """Received data frames, none refused, that their logger (if any) did not take: the
        general way, and the logger of their shape learnt when they share one timestamp (a batch
        of the in-process bus, a frame of a real one)."""
        rows = [(m.timestamp, m.arbitration_id, FRAME_FD if m.is_fd else 0, m.data) for m in msgs]
        self._log_rows(rows)
        ts = rows[0][0]
        if all(r[0] is ts for r in rows):
            ids, flags, payloads = zip(*((fid, fl, data) for _ts, fid, fl, data in rows))
            self._learn(self._rx_loggers, True, ids, flags, tuple(map(len, payloads)))

    def _log_rows(self, rows: list) -> None:
        """Received frames ``(timestamp, id, flags, payload)``, the general way: a frame group
        for each run of one timestamp object, at its time (the clock now without one)."""
        start = 0
        for i in range(1, len(rows) + 1):
            if i == len(rows) or rows[i][0] is not rows[start][0]:
                ts, part = rows[start][0], rows[start:i]
                self._log_bytes(pack_frames(int(ts * 1e9) if ts else time.time_ns(), [r[1] for r in part],
                                            [r[2] for r in part], [r[3] for r in part]))
                start = i

    def _receive(self, deadline_ns: int) -> None:
        """Feed replies to the collector: with the embedded target, what it sent in its turn;
        on a real bus, until every reply is in or ``deadline_ns``."""
        bus, take_all = self.bus, self._take_all
        if self.embedded is not None:  # the target has had its turn: every reply is in
            take_all(self._drain())
            return
        nowait = self._recv_nowait
        col = self.collector
        while not col.complete:
            # What has arrived costs one read a frame; the clock is read only to wait.
            msg = nowait()
            if msg is None:
                remaining = deadline_ns - time.monotonic_ns()
                if remaining <= 0:
                    return
                msg = bus.recv(timeout=remaining / 1e9)
                if msg is None:
                    return
            take_all((msg,))

    def _exchange(self, timeout_ns: int):
        """SYNC, the embedded target's turn, the replies: one cycle's input. Returns
        (CycleReplies, t_sync, t_served): the clock after SYNC left and after the embedded
        target's turn (t_sync without one, or when ``phase_timing`` is off)."""
        sync = self.codec.sync_frame(self.tx)
        t_sync = self._send_all((sync,))
        self.collector.start_cycle(self.tx[sync[0]])
        if self.embedded is not None:
            self._serve_embedded()
            t_served = time.monotonic_ns() if self.phase_timing else t_sync
        else:
            t_served = t_sync
        self._receive(t_sync + timeout_ns)
        # q, dq and F_int as the collector's arrays (the record's, see __init__): the cycle is done
        # with them before the next one feeds the collector
        r = self.collector.finish(views=True)
        self.q, self.dq, self.f_int, self.drive_state = r.q, r.dq, r.f_int, r.drive_state
        for hb in r.heartbeats:
            # At start-up check_protocol_versions refuses such drives; a drive swapped while
            # running is a drive fault for the safety stage (latched), not an exception.
            if hb.protocol_version != PROTOCOL_VERSION and not self._foreign_version:
                self._foreign_version = True
                self._event(4, "drive_fault", f"joint {hb.joint + 1} drive now speaks protocol version "
                            f"{hb.protocol_version}; this controller speaks {PROTOCOL_VERSION}", SOURCE_SAFETY)
        return r, t_sync, t_served

    # --- start-up and shut-down ----------------------------------------------------------------
    def startup(self, timeout_s: float = 1.0) -> None:
        """Read the arm's position with the drives disabled, check every drive's protocol
        version in its heartbeat, then enable the drives."""
        self.prepare()
        r, _, _ = self._exchange(int(timeout_s * 1e9))
        if not all(r.joint_fresh):
            bad = [f"joint {j + 1}: {st.value}" for j, st in enumerate(r.joint_status) if st is not E2EStatus.OK]
            raise StartupError(f"no valid joint state within {timeout_s} s of SYNC ({'; '.join(bad)})")
        self.smoother = Smoother(self.cfg.controller, self.model.endpoint(self.q))
        self._warm_up()
        self._compile_loggers()  # (of the SYNC and the replies: compiling waits for nobody yet)
        self._nmt(NmtCommand.ENABLE)
        heartbeats = list(r.heartbeats)
        n = self.protocol.n_joints
        deadline = time.monotonic_ns() + int(timeout_s * 1e9)
        while time.monotonic_ns() < deadline:
            # Zero-torque commands keep the drives' watchdog fed until the first cycle.
            self._send_all(self.codec.command_frames(np.zeros(n), TorqueMode.OFF, self.tx))
            self._serve_embedded()
            self.collector.start_cycle(None)
            self._receive(time.monotonic_ns() + 2_000_000)
            heartbeats += self.collector.finish().heartbeats
            if all(s is DriveState.ENABLED for s in self.collector.drive_state):
                break
        check_protocol_versions(heartbeats, self.protocol.n_joints)
        self.drive_state = tuple(self.collector.drive_state)
        not_enabled = [f"joint {j + 1}: {s.name.lower()}" for j, s in enumerate(self.drive_state)
                       if s is not DriveState.ENABLED]
        if not_enabled:
            raise StartupError("drives did not enable: " + "; ".join(not_enabled))
        self._foff = self._fbase  # the start-up's frames are not part of any cycle record
        self._spill.clear()
        self._compile_loggers()  # (of the commands sent while enabling)

    def _warm_up(self, rounds: int = WARM_UP_ROUNDS) -> None:
        """Run the cycle's computations on the state just read, nothing sent and nothing kept,
        before the drives are enabled. The first runs of a code path are slow (its pages faulted
        in, the interpreter's caches filled, numpy's and Pinocchio's first calls): in User-Mode
        Linux the first cycles took 3-16 ms, and with the drives' 20 ms watchdog running from
        ENABLE the first torque command came too late. Every law is run (a setpoint may switch)."""
        smoother, safety = copy.deepcopy(self.smoother), copy.deepcopy(self.safety)
        scratch_tx = TxCounters()
        health = Health(True, True, False, False)
        q, dq, f_int = self.q, self.dq, self.f_int
        for i in range(rounds):
            sp = smoother.step(self.dt_s)
            law = tuple(LAWS.values())[i % len(LAWS)]
            wrench, posture = smoother.wrench, smoother.posture_args(q)
            terms = self.controller.law(q, dq, f_int, sp, law, wrench, posture, out=self._buf)
            res = safety.step(terms.tau, q, dq, terms.tau_gravity, health)
            frames_of(self.codec.command_frames(res.tau, TorqueMode.OFF, scratch_tx))
            if self.recorder is not None:  # the hand-off's Python steps (cycle), nothing handed over
                self._static(sp, law, wrench, posture)
                self._pack_values(0.0, 0.0, terms, sp, res.tau, law, wrench, posture)

    def shutdown(self) -> None:
        """Torque off, drives disabled; the refusals not yet counted by an event, and the run's
        input counts, recorded."""
        self._log_setpoints()
        self._report_refusals()
        n = self.protocol.n_joints
        self._send_all([*self.codec.command_frames(np.zeros(n), TorqueMode.OFF, self.tx),
                        self.codec.nmt_frame(NmtCommand.DISABLE, 0, self.tx)])
        self._serve_embedded()
        self.collector.start_cycle(None)
        self._receive(time.monotonic_ns() + 2_000_000)
        self.collector.finish()

    # --- the cycle -----------------------------------------------------------------------------
    def cycle(self, k: int, t_start_ns: int) -> None:
        t_wake = time.monotonic_ns()
        stats = self.stats
        gap = stats.wake(t_wake)  # (0 unless longer than the watchdog allows)
        slip = gap > 0
        if slip:
            self._gap_text = (f"{gap / 1e6:.1f} ms without a torque command (cycle {k}), longer than "
                              f"[safety] max_cycle_gap_ms = {self.cfg.safety.max_cycle_gap_ms:g} ms")
        self._handle_commands()
        cmd_bits = self._safety_commands()
        r, t_sync, t_served = self._exchange(self.reply_timeout_ns)
        timed = self.phase_timing
        t_decoded = time.monotonic_ns() if timed else 0
        # Setpoints are taken as late as they can be: one that arrived during SYNC, the target's
        # turn or the replies is in this cycle's torques.
        self._drain_setpoints()
        rejected, missing = r.rejected, r.missing
        self.rejected_frames += rejected
        self.missing_frames += missing
        bus_error = self.sender.tripped or self.bus_health.state is not _ERROR_ACTIVE
        drive_fault = self._foreign_version or _DRIVE_FAULT in r.drive_state
        # The record's health bits (logs.schema HEALTH_*: 1, 2, 4, 8 in Health's order, checked on
        # import), and the Health of those bits from a table (no named tuple made, no look-up of
        # its bits: ~1k instructions less than either)
        health_bits = all(r.joint_fresh) + 2 * r.ft_fresh + 4 * drive_fault + 8 * bus_error + 16 * slip
        health = _HEALTHS[health_bits]
        sp = self.smoother.step(self.dt_s)
        law = LAWS[self.smoother.law]
        t_setpoints = time.monotonic_ns() if timed else 0
        wrench = self.smoother.wrench
        posture = self.smoother.posture_args(self.q)
        # Controller.compute is these two steps; the loop times them apart (replay uses compute,
        # and its bit-exact tests hold the two paths together).
        terms = self.controller.law(self.q, self.dq, self.f_int, sp, law, wrench, posture, out=self._buf)
        t_law = time.monotonic_ns() if timed else 0
        res = self.safety.step(terms.tau, self.q, self.dq, terms.tau_gravity, health, out=self._buf.tau_limited)
        t_safety = time.monotonic_ns() if timed else 0
        flags = res.flags
        for fault, reason in res.new_faults:
            if fault is _SCHEDULE_SLIP:
                reason = self._gap_text
            self._event(4, FAULT_NAMES[fault], f"{reason}; stop category {self.safety.spec.reactions[fault]}",
                        SOURCE_SAFETY)
        mode = _TORQUE if res.torque_on else _TORQUE_OFF
        out = self.codec.command_frames(res.tau, mode, self.tx)
        if res.disable:
            out = [*out, self.codec.nmt_frame(NmtCommand.DISABLE, 0, self.tx)]
        t_end = self._send_all(out)
        if self._setpoints_to_log:
            self._log_setpoints()
        self._setpoint_budget = self.cfg.zenoh.setpoints_per_cycle  # (for the next cycle's, from its wait on)
        self._setpoint_bytes = self.cfg.zenoh.max_payload_bytes
        overrun, late_us, compute_us = stats.cycle(k, t_start_ns, t_wake, t_end, slip)
        # The last finite end-point, as floats (x may be the record's, rewritten next cycle): one
        # tolist serves the test and the copy (~4k instructions less than x.dot(x) and x.copy()).
        x = terms.x.tolist()
        if math.isfinite(sum(x)) or all(map(math.isfinite, x)):  # a finite sum: every x is (cheap test first)
            self._last_x = x
        self._last_health = health
        if timed:
            stats.phases(t_wake, t_sync, t_served, t_decoded, t_setpoints, t_law, t_safety, t_end)
        if self.recorder is not None:
            t_record = time.monotonic_ns() if timed else 0
            if rejected > 65535:
                rejected = 65535
            if missing > 65535:
                missing = 65535
            # The record is staged whole when the law wrote its terms into the record buffer (q,
            # dq and F_int are there from the collector) and no frame spilled past the stage: then
            # only the setpoint's values, when they changed (_static), the limited torque (the
            # safety stage writes it there when torque is on) and the header are missing. Else
            # (another law, a failed one, a spill) the record goes as parts: _hand_off_parts. The
            # recorder copies the record into its ring at once (no system call, nothing kept):
            # the stage is refilled next cycle. (Written out here, not in a method: a call with
            # these arguments costs ~0.5k instructions a cycle.)
            b, c = self._buf, self._static_cache
            if terms.tau is b.tau_cmd and not self._spill:
                if sp is not c[0] or law != c[1] or wrench is not c[2] or posture is not c[3]:
                    self._static(sp, law, wrench, posture)
                if res.tau is not b.tau_limited:
                    b.tau_limited[...] = res.tau
                if self._foff != self._record_end:  # (most cycles log frames of the same lengths)
                    self._stage_sizes(self._foff)
                # The header packed and the record copied into the ring in one call (compiled:
                # Recorder.staged_put); False: no room known, the recorder's Python paths take it.
                if not self._put(self._record_n, self._record_nf, k, t_start_ns, t_start_ns + self.wall_offset_ns,
                                 flags, rejected, missing, overrun, health_bits, cmd_bits, res.category,
                                 late_us, compute_us):
                    self.recorder.cycle(None, self._record, self._record_nf)
            else:
                self._hand_off_parts((k, t_start_ns, t_start_ns + self.wall_offset_ns, flags, rejected, missing,
                                      overrun, health_bits, cmd_bits, res.category),
                                     late_us, compute_us, terms, sp, res.tau, law, wrench, posture)
            self._foff = self._fbase
            if timed:  # the hand-off alone: completing the record, copying it out
                stats.record_ns.append(time.monotonic_ns() - t_record)
        if self._pulses is not None:
            self._record_perturbation(k, t_start_ns)
        if k % STATE_DECIMATION == 0:
            publish = getattr(self.setpoints, "publish_state", None)
            if publish is not None:
                publish({"cycle": k, "t_ns": t_start_ns + self.wall_offset_ns, "q": self.q.tolist(),
                         "dq": self.dq.tolist(), "x": x, "x0": sp.x0.tolist(),
                         "f_int": self.f_int.tolist(), "tau": res.tau.tolist(),
                         "stop_category": res.category, "fault_flags": int(flags)})
        if self._to_compile:  # frame loggers for shapes seen this cycle, now that its torques are out
            self._compile_loggers()

    def _record_perturbation(self, k: int, t_start_ns: int) -> None:
        """The embedded sim's scripted push, recorded when it changes (``/hil/perturbation``):
        the force that acts from this cycle's state sample on (the plant's time is that sample's)."""
        plant = self.embedded[0].plant
        f = plant.pulse_force(plant.t)
        if self._last_pulse is None or np.any(f != self._last_pulse):
            self._last_pulse = f.copy()
            m = self.model.task_dim
            task = [f[0], f[1]] if m == 2 else [f[0], f[1], 0.0] if m == 3 else list(f[:3]) + [0.0] * 3
            if self.recorder is not None:
                self.recorder.perturbation(t_start_ns + self.wall_offset_ns, task, cycle=k)

    def prepare(self) -> None:
        """Real-time settings and a frozen heap, before the drives are enabled (slow steps such
        as gc.collect must not fall between enabling and the first torque command, or the
        drives' watchdog trips). Idempotent; undone by :meth:`unprepare`."""
        if self._prepared:
            return
        self._old_switch = sys.getswitchinterval()
        sys.setswitchinterval(0.0005)
        lc = self.cfg.loop
        cpu = None if lc.cpu_affinity == "off" else rt.loop_cpu(None if lc.cpu_affinity == "auto" else lc.cpu_affinity)
        writer_pid = None if self.recorder is None else self.recorder.proc.pid
        self.rt_report = rt.apply(cpu, lc.sched_fifo_priority, lc.lock_memory, writer_pid,
                                  lc.cpu_dma_latency_us)
        self._prepared = True

    def unprepare(self) -> None:
        if self._prepared:
            sys.setswitchinterval(self._old_switch)
            rt.restore()
            self._prepared = False

    def run(self, duration_s: float | None = None, stop=None, hook=None, hook_every: int = 50) -> LoopSummary:
        """Run cycles for ``duration_s`` (or until ``stop`` is set, or ``hook(self)`` returns
        True; the hook runs on this thread every ``hook_every`` cycles). Returns statistics."""
        self.prepare()
        period, spin, stats = self.period_ns, self.spin_ns, self.stats
        t_first = time.monotonic_ns()  # at once: the drives were just enabled, their watchdog runs
        t_end = None if duration_s is None else t_first + int(round(duration_s * 1e9))
        t_next = t_first
        k = 0
        try:
            while (t_end is None or t_next < t_end) and not (stop is not None and stop.is_set()):
                rem = t_next - time.monotonic_ns() - spin
                if rem > 0:
                    time.sleep(rem / 1e9)  # clock_nanosleep to an absolute time: never early
                if spin:
                    if self.early_poll_ns:
                        self._spin_polling(t_next)
                    else:
                        while time.monotonic_ns() < t_next:
                            pass
                try:
                    self.cycle(k, t_next)
                    k += 1
                    if hook is not None and k % hook_every == 0 and hook(self):
                        break
                except Exception as exc:  # noqa: BLE001 - an unexpected exception is a fault, not a traceback
                    self._loop_failed(exc, k)
                    break
                # The next slot from the torques' time (no clock read); a late cycle skips slots
                t_next, skipped = next_slot(t_next, stats.t_torques, period, t_end)
                if skipped:
                    stats.skipped_periods += skipped
        finally:
            self.unprepare()
        elapsed = (time.monotonic_ns() - t_first) / 1e9
        return self.summary(elapsed)

    def _loop_failed(self, exc: Exception, k: int) -> None:
        """An exception no part of the cycle expected: a fault with a stop. Torque off and the
        drives disabled at once (stop category 0: nothing about the cycle's state can be
        trusted), an ERROR event naming the exception and where it came from, ``loop_error``
        set (the daemon's exit code 3). The loop then ends; shutdown() follows as after any run."""
        import traceback

        where = traceback.extract_tb(exc.__traceback__)[-1] if exc.__traceback__ else None
        at = f" at {where.filename.rsplit('/', 1)[-1]}:{where.lineno} ({where.name})" if where else ""
        self.loop_error = f"cycle {k}: {type(exc).__name__}: {exc}{at}"
        n = self.protocol.n_joints
        try:
            self._foff = self._fbase  # (the failed cycle's half-made record is not handed over)
            self._spill.clear()
            self._send_all([*self.codec.command_frames(np.zeros(n), _TORQUE_OFF, self.tx),
                            self.codec.nmt_frame(NmtCommand.DISABLE, 0, self.tx)])
        except Exception as send_exc:  # noqa: BLE001 - the event says so; shutdown() sends again
            self.loop_error += f"; the stop's frames failed too ({type(send_exc).__name__}: {send_exc})"
        try:
            self._event(4, "loop_error", f"{self.loop_error}; stop category 0, the loop stopped", SOURCE_SAFETY)
        except Exception as event_exc:  # noqa: BLE001 - (a dead recorder): loop_error still says it
            self.loop_error += f"; its event was not recorded ({type(event_exc).__name__}: {event_exc})"

    def _spin_polling(self, t_next: int) -> None:
        """The wait's spin, taking setpoints as it goes (every EARLY_POLL_EVERY_NS, until
        ``early_poll_ns`` before the deadline): one that arrived while the loop slept is then
        validated and taken before the cycle starts, not inside it (the cycle still polls after
        its replies, for one that arrives later). Validating a setpoint in the cycle, where its
        code runs cold, took ~55 us at p50 between the replies and the law; in the spin the
        cycle's setpoints phase is ~13 us, and publish -> first torque frame 40-70 us less at
        p50 (hil.bench.setpoint_rounds, alternating runs). The guard keeps a verdict (~40 us,
        ~100 at p99) from delaying the wake-up."""
        clock, poll, every = time.monotonic_ns, self._drain_setpoints, EARLY_POLL_EVERY_NS
        stop = t_next - self.early_poll_ns
        t = clock()
        t_poll = t
        while t < t_next:
            if t < stop and t >= t_poll:
                poll()
                t_poll = clock() + every
            t = clock()

    def _static(self, sp, law, wrench, posture) -> None:
        """Write the values that rarely change into the record buffer: X0, V0, K, B, M, the
        wrench and the posture target (each only when the smoother hands over a new object: it
        never changes an array in place), the law and the posture gains (when they changed).
        Called only when the setpoint, wrench or posture object or the law changes; a moving
        setpoint brings a new one (a new x0) every cycle, so this is on the hand-off's path then:
        the seven tests are written out (a loop over them cost ~2k instructions more).
        _static_cache = (setpoint, law, wrench, posture tuple (the smoother hands out the same
        one while its target and gains stay), the 7 objects last written in _STATIC's order, the
        two gains)."""
        c = self._static_cache
        x0, v0, K, B, M = sp  # (a Setpoint's fields are _STATIC's first five: checked on import)
        p, gain_k, gain_d = posture
        if x0 is not c[4]:
            self._write_static(0, x0)
        if v0 is not c[5]:
            self._write_static(1, v0)
        if K is not c[6]:
            self._write_static(2, K)
        if B is not c[7]:
            self._write_static(3, B)
        if M is not c[8]:
            self._write_static(4, M)
        if wrench is not c[9]:
            self._write_static(5, wrench)
        if p is not c[10]:
            self._write_static(6, p)
        views = self._static_views
        if law != c[1]:
            views[7][0] = law
        if gain_k != c[11] or gain_d != c[12]:
            pg = views[8]
            pg[0] = gain_k
            pg[1] = gain_d
        self._static_cache = (sp, law, wrench, posture, x0, v0, K, B, M, wrench, p, gain_k, gain_d)

    def _write_static(self, i: int, a) -> None:
        """The values of ``a`` into the record's field ``_STATIC[i]`` (LogError naming it when
        the sizes differ: nothing half-written is trusted later)."""
        view = self._static_views[i]
        # An array of the field's size: copied with ndarray methods and [...] (np.size and
        # np.ravel are Python functions, ~1 us each; [:] costs a slice object more).
        if a.__class__ is _NDARRAY and a.size == view.size:
            view[...] = a.ravel()
            return
        try:
            if np.size(a) != view.size:
                raise ValueError
            view[...] = np.ravel(a)
        except (ValueError, TypeError):
            self._static_cache = NO_STATIC
            raise LogError(f"cycle record: {_STATIC[i]} has {np.size(a)} values, the layout "
                           f"{view.size}") from None

    def _stage_sizes(self, end: int) -> None:
        """The staged record now ends at ``end`` (its frames' length changed): its length and
        frame bytes into the header, and ``_record``, the view of it that is handed over (kept
        while the length stays: no new view a cycle), ``_record_nf``, its frame bytes."""
        nf = end - self._fbase
        STAGE_SIZES.pack_into(self._stage, STAGE_SIZES_AT, self._len0 + nf, nf)
        self._record, self._record_nf, self._record_end = self._stagev[STAGE_HEADER_AT:end], nf, end
        self._record_n = end - STAGE_HEADER_AT

    def _hand_off_parts(self, header: tuple, late_us, compute_us, terms, sp, tau_limited, law, wrench,
                        posture) -> None:
        """The hand-off of a record that is not staged whole: its values joined (_pack_values),
        its frames those in the stage and in _spill."""
        values = self._pack_values(late_us, compute_us, terms, sp, tau_limited, law, wrench, posture)
        frames = self._stagev[self._fbase:self._foff]
        if self._spill:
            frames = b"".join((frames, *self._spill))
            self._spill.clear()
        self.recorder.cycle(header, values, frames)

    def _pack_values(self, late_us, compute_us, terms, sp, tau_limited, law, wrench, posture) -> bytes:
        """The cycle record's float64 payload, in the order of logs.schema.cycle_fields, as one
        ``bytes.join`` of the arrays' own buffers (no ``tobytes()`` each) and of the packed
        timing; the setpoint's values, the law and the posture gains from the record buffer
        (written by _static when they change). For terms the law did not write into the record."""
        c = self._static_cache
        if sp is not c[0] or law != c[1] or wrench is not c[2] or posture is not c[3]:
            self._static(sp, law, wrench, posture)
        x0, v0, K, B, M, w, p, lw, pg = self._static_views
        try:
            b = b"".join((_TWO_F8.pack(late_us, compute_us), self.q, self.dq, self.f_int, terms.x, terms.v,
                          x0, v0, K, B, terms.f_elastic, terms.f_viscous, terms.tau_impedance,
                          terms.tau_gravity, terms.tau, tau_limited, lw, M, terms.tau_force,
                          terms.tau_dynamics, w, p, pg, terms.tau_posture))
        except TypeError:  # a non-contiguous array (no plain buffer): convert each
            f = [np.ascontiguousarray(a, dtype="<f8") for a in (
                self.q, self.dq, self.f_int, terms.x, terms.v, terms.f_elastic, terms.f_viscous, terms.tau_impedance,
                terms.tau_gravity, terms.tau, tau_limited, terms.tau_force, terms.tau_dynamics, terms.tau_posture)]
            b = b"".join((_TWO_F8.pack(late_us, compute_us), *f[:5], x0, v0, K, B, *f[5:11], lw,
                          M, *f[11:13], w, p, pg, f[13]))
        if len(b) != self._record_bytes:
            sizes = {name: np.size(a) for name, a in (
                     ("q", self.q), ("dq", self.dq), ("f_int", self.f_int),
                     ("x", terms.x), ("v", terms.v), ("f_elastic", terms.f_elastic), ("f_viscous", terms.f_viscous),
                     ("tau_impedance", terms.tau_impedance), ("tau_gravity", terms.tau_gravity), ("tau_cmd", terms.tau),
                     ("tau_limited", tau_limited), ("tau_force", terms.tau_force), ("tau_dynamics", terms.tau_dynamics),
                     ("tau_posture", terms.tau_posture))}
            bad = [f"{k} has {n} values, the layout {self.layout.slices[k][0].stop - self.layout.slices[k][0].start}"
                   for k, n in sizes.items() if n != self.layout.slices[k][0].stop - self.layout.slices[k][0].start]
            raise LogError(f"cycle record has {len(b)} bytes, the layout says {self._record_bytes}"
                           + (f" ({'; '.join(bad)})" if bad else ""))
        return b

    def summary(self, elapsed_s: float) -> LoopSummary:
        rec = self.recorder
        return self.stats.summary(
            elapsed_s, records=0 if rec is None else rec.handed, dropped_records=0 if rec is None else rec.dropped,
            rejected_frames=self.rejected_frames, missing_frames=self.missing_frames,
            setpoints_accepted=self.setpoints_accepted, setpoints_rejected=self.setpoints_rejected,
            setpoints_superseded=self._input_counts()["setpoints_superseded"], loop_error=self.loop_error)

    # The stats as the operator's status, the daemon's status line and hil.bench read them (on
    # the loop until they read loop.stats).
    PHASES = LoopStats.PHASES
    cycles = property(lambda self: self.stats.cycles)
    deadline_misses = property(lambda self: self.stats.deadline_misses)
    skipped_periods = property(lambda self: self.stats.skipped_periods)
    gap_max_ns = property(lambda self: self.stats.gap_max_ns)
    late_us = property(lambda self: self.stats.late_us)
    compute_us = property(lambda self: self.stats.compute_us)
    phase_ns = property(lambda self: self.stats.phase_ns)
    record_ns = property(lambda self: self.stats.record_ns)
