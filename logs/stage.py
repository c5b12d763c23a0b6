"""The cycle record, staged where its parts are made: one ring record built in place a cycle.

:class:`CycleStage` holds the record as the recorder's ring takes it (logs.schema STAGE_*): the
header, then the values (a CycleBuffer, :attr:`CycleStage.values`: the reply collector writes q,
dq and F_int there, the stiffness law its terms, the safety stage the limited torque, and
:meth:`~CycleStage.set_static` the setpoint's values when they change), then the frames logged
as they go (:meth:`~CycleStage.log_tx`, :meth:`~CycleStage.log_rx`: one frame group a batch
sent or received, packed by a function generated for the batch's ids, lengths and flags,
:func:`frame_logger`). :meth:`~CycleStage.hand_off`, after the torques, packs the header and
the timing and hands the whole record over, one copy into the ring. Another law (inertia
shaping), a failed law, or a cycle with more frames than the stage holds goes as parts (values
joined, frames joined): the same bytes (tests/logs/test_recorder_pack.py).

The record's bytes are the contract (logs.schema); the micro-optimisations here each say why:
this runs every cycle, inside the control loop's period.
"""
from __future__ import annotations

import struct
import sys
import time

import numpy as np

from control.laws import Setpoint
from drivers.codec import generate
from hil.errors import LogError
from logs.schema import (
    CYCLE_FRAMES_HEADER,
    FRAME_BUS_SHIFT,
    FRAME_FD,
    FRAME_REJECTED,
    FRAME_TX,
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

FRAMES_BYTES = 64 << 10  # room for a cycle's logged frames in the stage (~2900 classic; more spill)
# Frame loggers (frame_logger) compiled in a run at most: a cycle's batches are a few shapes (SYNC,
# the replies with or without a heartbeat, the torques), while a node sending frames of ever new
# ids or lengths would otherwise have one compiled (~0.2 ms) a batch; past this, new shapes take
# the general packing. And a batch of more frames than this is not compiled (one argument a frame).
LOGGERS_COMPILED = 32
LOGGER_FRAMES_MAX = 64
_TWO_F8 = struct.Struct("<dd")
_NDARRAY = np.ndarray
# The fields set_static writes (the setpoint's, the wrench, the posture target), in its order.
STATIC_FIELDS = ("x0", "v0", "K", "B", "M", "wrench", "posture")
if Setpoint._fields != STATIC_FIELDS[:5]:  # set_static unpacks a Setpoint in this order
    raise ImportError(f"logs.stage: Setpoint fields {Setpoint._fields} are not {STATIC_FIELDS[:5]}")
_UNSET = object()  # in the static cache: nothing written yet (None is a value a setpoint may hold)
NO_STATIC = (_UNSET,) * 13


def frame_logger(received: bool, ids: tuple, flags: tuple, lengths: tuple):
    """A generated function that logs a batch of frames of these ids, flags and payload lengths
    as one frame group (logs.schema FRAME_GROUP) into a staged record: the checks that the batch
    is of this shape (one comparison a field, on locals and constants) and one ``pack_into`` of
    the time, the group's table (packed here, once) and the payloads. Per frame that is a
    fraction of packing each frame's header (~1.4k instructions a ``pack_into``): a batch repeats
    its shape every cycle.

    ``received``: ``log(stage, off, fend, msgs)`` for received messages of one timestamp object
    (what ``log_rx`` sees: one batch as the in-process bus stamps it, one frame on a real bus),
    the time from it; else ``log(stage, off, fend, t, frames)`` for sent ``(id, data)`` pairs at
    wall time ``t``. Returns the offset after the group, or 0 (nothing written) when the batch
    is not of this shape or does not fit before ``fend``."""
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


class CycleStage:
    """The staged cycle record of a loop of this ``layout``, handed to ``recorder`` (a
    logs.recorder.Recorder; None: nothing is handed over, the values are still the buffer the
    collector and the law write into)."""

    def __init__(self, layout: CycleLayout, recorder=None):
        if sys.byteorder != "little":
            raise LogError("the cycle record is packed little-endian; this host is big-endian")
        self.layout, self.recorder = layout, recorder
        self.record_bytes = 8 * layout.size
        # header | values | frames: up to _foff, past the stage's room (_fend) into _spill.
        # The kind byte is written here, the record's sizes when the frames' length changes
        # (_stage_sizes).
        self._stage = bytearray(STAGE_VALUES_AT + self.record_bytes + FRAMES_BYTES)
        self._stage[STAGE_HEADER_AT] = KIND_CYCLE_FRAMES
        self._stagev = memoryview(self._stage)
        self.values = CycleBuffer(layout, self._stage, STAGE_VALUES_AT)
        self._fbase = self._foff = STAGE_VALUES_AT + self.record_bytes
        self._fend = len(self._stage)
        self._spill: list[bytes] = []
        # The frame loggers (frame_logger) in use, sent and received, by a batch's first id and
        # number of frames (the shape such a batch had last: the cycle's batches each start with
        # their own id, and the replies with the drives' heartbeats, every 100 ms, are longer
        # than without: keyed by the id alone, each would evict the other's logger and both be
        # packed the general way, ~70 us on a 7-DOF heartbeat cycle and ~20 us on the next),
        # every one compiled, by shape (received, ids, flags, lengths), and the shapes to compile
        # (_learn, compile_loggers).
        self.tx_loggers: dict[tuple[int, int], object] = {}
        self.rx_loggers: dict[tuple[int, int], object] = {}
        self.compiled: dict[tuple, object] = {}
        self.to_compile: list[tuple] = []
        self.packed_generally = 0  # batches no compiled logger took (each packed frame by frame)
        # the record's length field without the frames (logs.schema CYCLE_FRAMES_HEADER)
        self._len0 = CYCLE_FRAMES_HEADER.size - RECORD_HEADER.size + self.record_bytes
        self._stage_sizes(self._fbase)
        # The header packed and the record copied into the ring in one call (compiled:
        # Recorder.staged_put); returns False when no room is known (the recorder's Python
        # paths take the record then). Public: hil.bench times it by replacing it.
        self.put = None if recorder is None else recorder.staged_put(self._stage, STAGE_HEADER_AT, STAGE_HEAD_AT)
        self._static_views = tuple(self.values.flat[k] for k in (*STATIC_FIELDS, "law", "posture_gains"))
        self._static_cache: tuple = NO_STATIC  # see set_static

    # --- frames ----------------------------------------------------------------------------------
    def log_tx(self, frames, oks, t: int, bus: int = 0) -> None:
        """A batch of ``(frame_id, data)`` frames sent at wall time ``t`` [ns]; ``oks``: None when
        the bus took every frame, else a bool a frame (False: refused, logged as such). ``bus``:
        the arm's bus number (logs.schema FRAME_BUS_SHIFT; 0 on a one-bus arm)."""
        if oks is None and not self._spill:  # every frame handed to the bus: its logger, if it has one
            log = self.tx_loggers.get((frames[0][0] + (bus << 29), len(frames)))
            if log is not None:
                end = log(self._stage, self._foff, self._fend, t, frames)
                if end:
                    self._foff = end
                    return
        ids = tuple(fid for fid, _data in frames)
        payloads = [data for _fid, data in frames]
        bits = bus << FRAME_BUS_SHIFT
        flags = tuple(FRAME_TX | bits | (FRAME_FD if len(data) > 8 else 0) | (0 if ok else FRAME_REJECTED)
                      for data, ok in zip(payloads, oks or (True,) * len(frames)))
        self.packed_generally += 1
        self._log_bytes(pack_frames(t, ids, flags, payloads))
        if oks is None:
            self._learn(self.tx_loggers, False, ids, flags, tuple(map(len, payloads)), bus)

    def log_rx(self, msgs, bus: int = 0) -> None:
        """Received data frames (``can.Message``), none refused: by the logger of the shape a
        batch starting with the same id had last, else the general way (and the logger of
        their shape learnt when they share one timestamp: a batch of the in-process bus, a
        frame of a real one)."""
        if not msgs:
            return
        if not self._spill:
            log = self.rx_loggers.get((msgs[0].arbitration_id + (bus << 29), len(msgs)))
            if log is not None:
                end = log(self._stage, self._foff, self._fend, msgs)
                if end:
                    self._foff = end
                    return
        bits = bus << FRAME_BUS_SHIFT
        rows = [(m.timestamp, m.arbitration_id, (FRAME_FD if m.is_fd else 0) | bits, m.data) for m in msgs]
        self.packed_generally += 1
        self.log_rows(rows)
        ts = rows[0][0]
        if all(r[0] is ts for r in rows):
            ids, flags, payloads = zip(*((fid, fl, data) for _ts, fid, fl, data in rows))
            self._learn(self.rx_loggers, True, ids, flags, tuple(map(len, payloads)), bus)

    def log_rows(self, rows: list) -> None:
        """Received frames ``(timestamp, id, flags, payload)`` (flags logs.schema FRAME_*: a
        refused one FRAME_REJECTED), the general way: a frame group for each run of one
        timestamp object, at its time (the clock now without one)."""
        start = 0
        for i in range(1, len(rows) + 1):
            if i == len(rows) or rows[i][0] is not rows[start][0]:
                ts, part = rows[start][0], rows[start:i]
                self._log_bytes(pack_frames(int(ts * 1e9) if ts else time.time_ns(), [r[1] for r in part],
                                            [r[2] for r in part], [r[3] for r in part]))
                start = i

    def frames(self) -> memoryview:
        """The frame groups logged into the stage since the last hand-off (not those spilled)."""
        return self._stagev[self._fbase:self._foff]

    def discard(self) -> None:
        """Forget the frames logged since the last hand-off (the start-up's, a failed cycle's)."""
        self._foff = self._fbase
        self._spill.clear()

    def set_frame_room(self, nbytes: int | None = None) -> None:
        """Room for ``nbytes`` of frames in the stage (None: all of it); what does not fit spills
        and the record goes as parts. (For the tests of that path.)"""
        room = len(self._stage) - self._fbase
        if nbytes is not None and not 0 <= nbytes <= room:
            raise ValueError(f"CycleStage.set_frame_room: {nbytes} bytes; the stage has room for 0..{room}")
        self._fend = self._fbase + (room if nbytes is None else nbytes)

    def _log_bytes(self, group: bytes) -> None:
        """A packed frame group into the cycle's record: into the stage while it has room, then
        (a cycle of thousands of frames, a babbling node) after it in ``_spill``."""
        off = self._foff
        if not self._spill and off + len(group) <= self._fend:
            self._stage[off:off + len(group)] = group
            self._foff = off + len(group)
        else:
            self._spill.append(group)

    def _learn(self, loggers: dict, received: bool, ids: tuple, flags: tuple, lengths: tuple, bus: int = 0) -> None:
        """A batch of this shape was logged the general way: the logger of its shape for the
        next batch that starts with its first id and has as many frames, at once if it was
        compiled before, else once compiled (compile_loggers, within LOGGERS_COMPILED)."""
        key = (received, ids, flags, lengths)
        log = self.compiled.get(key)
        if log is not None:
            loggers[ids[0] + (bus << 29), len(ids)] = log
        elif len(ids) <= LOGGER_FRAMES_MAX:
            self.to_compile.append((loggers, key, bus))

    def compile_loggers(self) -> None:
        """Compile the loggers of the shapes seen since (~0.2 ms for the replies of a 7-DOF arm):
        the loop calls this where the cycle's torques are out, so a new shape never delays them."""
        for loggers, key, bus in self.to_compile:
            log = self.compiled.get(key)
            if log is None:
                if len(self.compiled) >= LOGGERS_COMPILED:
                    break
                log = self.compiled[key] = frame_logger(*key)
            loggers[key[1][0] + (bus << 29), len(key[1])] = log
        self.to_compile.clear()

    # --- values ----------------------------------------------------------------------------------
    def set_static(self, sp, law, wrench, posture) -> None:
        """Write the values that rarely change into the record buffer: X0, V0, K, B, M, the
        wrench and the posture target (each only when the smoother hands over a new object: it
        never changes an array in place), the law and the posture gains (when they changed).
        Called only when the setpoint, wrench or posture object or the law changes; a moving
        setpoint brings a new one (a new x0) every cycle, so this is on the hand-off's path then:
        the seven tests are written out (a loop over them cost ~2k instructions more).
        _static_cache = (setpoint, law, wrench, posture tuple (the smoother hands out the same
        one while its target and gains stay), the 7 objects last written in STATIC_FIELDS'
        order, the two gains)."""
        c = self._static_cache
        x0, v0, K, B, M = sp  # (a Setpoint's fields are STATIC_FIELDS' first five: checked on import)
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
        """The values of ``a`` into the record's field ``STATIC_FIELDS[i]`` (LogError naming it
        when the sizes differ: nothing half-written is trusted later)."""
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
            raise LogError(f"cycle record: {STATIC_FIELDS[i]} has {np.size(a)} values, the layout "
                           f"{view.size}") from None

    def pack_values(self, late_us, compute_us, state, terms, sp, tau_limited, law, wrench, posture) -> bytes:
        """The cycle record's float64 payload, in the order of logs.schema.cycle_fields, as one
        ``bytes.join`` of the arrays' own buffers (no ``tobytes()`` each) and of the packed
        timing; ``state`` = (q, dq, f_int); the setpoint's values, the law and the posture gains
        from the record buffer (written by set_static when they change). For terms the law did
        not write into the record."""
        c = self._static_cache
        if sp is not c[0] or law != c[1] or wrench is not c[2] or posture is not c[3]:
            self.set_static(sp, law, wrench, posture)
        q, dq, f_int = state
        x0, v0, K, B, M, w, p, lw, pg = self._static_views
        try:
            b = b"".join((_TWO_F8.pack(late_us, compute_us), q, dq, f_int, terms.x, terms.v,
                          x0, v0, K, B, terms.f_elastic, terms.f_viscous, terms.tau_impedance,
                          terms.tau_gravity, terms.tau, tau_limited, lw, M, terms.tau_force,
                          terms.tau_dynamics, w, p, pg, terms.tau_posture))
        except TypeError:  # a non-contiguous array (no plain buffer): convert each
            f = [np.ascontiguousarray(a, dtype="<f8") for a in (
                q, dq, f_int, terms.x, terms.v, terms.f_elastic, terms.f_viscous, terms.tau_impedance,
                terms.tau_gravity, terms.tau, tau_limited, terms.tau_force, terms.tau_dynamics, terms.tau_posture)]
            b = b"".join((_TWO_F8.pack(late_us, compute_us), *f[:5], x0, v0, K, B, *f[5:11], lw,
                          M, *f[11:13], w, p, pg, f[13]))
        if len(b) != self.record_bytes:
            sizes = {name: np.size(a) for name, a in (
                     ("q", q), ("dq", dq), ("f_int", f_int),
                     ("x", terms.x), ("v", terms.v), ("f_elastic", terms.f_elastic), ("f_viscous", terms.f_viscous),
                     ("tau_impedance", terms.tau_impedance), ("tau_gravity", terms.tau_gravity), ("tau_cmd", terms.tau),
                     ("tau_limited", tau_limited), ("tau_force", terms.tau_force), ("tau_dynamics", terms.tau_dynamics),
                     ("tau_posture", terms.tau_posture))}
            slices = self.layout.slices
            bad = [f"{k} has {n} values, the layout {slices[k][0].stop - slices[k][0].start}"
                   for k, n in sizes.items() if n != slices[k][0].stop - slices[k][0].start]
            raise LogError(f"cycle record has {len(b)} bytes, the layout says {self.record_bytes}"
                           + (f" ({'; '.join(bad)})" if bad else ""))
        return b

    # --- the hand-off ----------------------------------------------------------------------------
    def hand_off(self, k, t_mono, t_wall, flags, rejected, missing, overrun, health, commands, category,
                 late_us, compute_us, terms, sp, tau_limited, law, wrench, posture, state) -> None:
        """Cycle ``k``'s record to the recorder: its header (the fields of logs.schema
        CYCLE_HEADER, ``rejected`` and ``missing`` saturated at 65535), the timing [us], the
        law's ``terms``, the setpoint ``sp``, the limited torque, the law, the wrench, the
        posture ``(target, gain_k, gain_d)`` and ``state`` = (q, dq, f_int); then the stage is
        ready for the next cycle's frames.

        The record is staged whole when the law wrote its terms into the record buffer (q, dq
        and F_int are there from the collector) and no frame spilled past the stage: then only
        the setpoint's values, when they changed (set_static), the limited torque (the safety
        stage writes it there when torque is on) and the header are missing. Else (another law,
        a failed one, a spill) the record goes as parts: values joined (pack_values), frames
        joined. The recorder copies the record into its ring at once (no system call, nothing
        kept): the stage is refilled next cycle."""
        if rejected > 65535:
            rejected = 65535
        if missing > 65535:
            missing = 65535
        b, c = self.values, self._static_cache
        if terms.tau is b.tau_cmd and not self._spill:
            if sp is not c[0] or law != c[1] or wrench is not c[2] or posture is not c[3]:
                self.set_static(sp, law, wrench, posture)
            if tau_limited is not b.tau_limited:
                b.tau_limited[...] = tau_limited
            if self._foff != self._record_end:  # (most cycles log frames of the same lengths)
                self._stage_sizes(self._foff)
            if not self.put(self._record_n, self._record_nf, k, t_mono, t_wall, flags, rejected, missing,
                            overrun, health, commands, category, late_us, compute_us):
                self.recorder.cycle(None, self.record, self._record_nf)
        else:
            values = self.pack_values(late_us, compute_us, state, terms, sp, tau_limited, law, wrench, posture)
            frames = self._stagev[self._fbase:self._foff]
            if self._spill:
                frames = b"".join((frames, *self._spill))
                self._spill.clear()
            self.recorder.cycle((k, t_mono, t_wall, flags, rejected, missing, overrun, health, commands, category),
                                values, frames)
        self._foff = self._fbase

    def _stage_sizes(self, end: int) -> None:
        """The staged record now ends at ``end`` (its frames' length changed): its length and
        frame bytes into the header, and ``record``, the view of it that is handed over (kept
        while the length stays: no new view a cycle), ``_record_nf``, its frame bytes."""
        nf = end - self._fbase
        STAGE_SIZES.pack_into(self._stage, STAGE_SIZES_AT, self._len0 + nf, nf)
        self.record, self._record_nf, self._record_end = self._stagev[STAGE_HEADER_AT:end], nf, end
        self._record_n = end - STAGE_HEADER_AT
