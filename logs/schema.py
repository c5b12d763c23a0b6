"""What a run's MCAP file holds: topics, JSON Schemas, and the binary hand-off layout.

The loop thread packs each cycle into a fixed binary layout (a small header and one float64
array) and hands the bytes to the writer process, which turns them into JSON messages with JSON
Schemas, so Foxglove plots every field as is (``/hil/cycle.q[0]``, ``/hil/cycle.tau_cmd[1]``...).
JSON rather than protobuf: float64 values round-trip exactly through Python's ``repr``, which
``hil replay --verify`` needs to reproduce torques bit for bit, and the encoding cost is paid in
the writer process, off the loop.
"""
from __future__ import annotations

import enum
import re
import struct
from typing import NamedTuple

import numpy as np

TOPIC_CYCLE = "/hil/cycle"
TOPIC_CAN = "/hil/can"
TOPIC_SETPOINT = "/hil/setpoint"
TOPIC_LOG = "/hil/log"
TOPIC_PERTURBATION = "/hil/perturbation"
TOPIC_CONFIG = "/hil/config"
# Live only (hil.live's Foxglove WebSocket server, not in the MCAP): the loop's status, as
# ``hil send cmd status`` answers it.
TOPIC_STATE = "/hil/state"

# Record kinds on the loop → writer pipe: u8 kind, u32 length, payload.
KIND_META, KIND_CYCLE, KIND_FRAMES, KIND_SETPOINT, KIND_EVENT = 1, 2, 3, 4, 5
# JSON payloads: the recorder's own counts (handed, dropped), sent when drops happen and at
# close; a known external force applied to the end-point (PERTURBATION_SCHEMA below).
KIND_STATS, KIND_PERTURBATION = 6, 7
# JSON payload: the config in force from a cycle on (a reload), CONFIG_SCHEMA below.
KIND_CONFIG = 9
RECORD_HEADER = struct.Struct("<BI")
# In the shared-memory ring (below) only: a single byte KIND_WRAP at the write position means
# "the next record starts at the beginning of the ring" (records never straddle its end).
KIND_WRAP = 0
# Cycle header: cycle index, monotonic ns, wall ns, fault flags, rejected frames this cycle,
# missing frames this cycle, overrun (0/1), health bits (HEALTH_*: the safety stage's inputs),
# command bits (COMMAND_*: commands applied to the safety stage before this cycle's step),
# stop category (-1 none, 0, 1, 2)
CYCLE_HEADER = struct.Struct("<qqqIHHBBBb")
HEALTH_STATE_FRESH, HEALTH_FT_FRESH, HEALTH_DRIVE_FAULT, HEALTH_BUS_ERROR = 1, 2, 4, 8
HEALTH_SCHEDULE_SLIP = 16  # this cycle came after a gap longer than [safety] max_cycle_gap_ms
HEALTH_FT_SATURATED = 32  # this cycle's F/T sample reads at the end of its range
COMMAND_ENABLE, COMMAND_DISABLE, COMMAND_RESET = 1, 2, 4


class Fault(enum.IntFlag):
    """Bits of the per-cycle ``fault_flags`` field: what the safety stage saw or did this cycle.

    Defined with the record they are stored in, so that the readers (``hil logs info``) need not
    import the service; the safety stage (:mod:`hil.safety`) uses this enum as its own."""

    NONE = 0
    TORQUE_LIMITED = 1  # the law asked for more than the per-joint limit; clamped
    STALE_STATE = 2  # joint-state replies missing or rejected for too many cycles
    STALE_FT = 4  # F/T samples missing, rejected or mismatched for too many cycles
    NON_FINITE = 8  # the law produced NaN or inf
    DRIVE_FAULT = 16  # a drive reports FAULT (latched in the drive, e.g. its watchdog)
    JOINT_LIMIT = 32  # a joint is outside its configured range
    RATE_LIMITED = 64  # the torque change was clamped to the rate limit
    BUS_ERROR = 128  # the bus is error-passive / bus-off, or transmit failed
    SCHEDULE_SLIP = 256  # the loop's schedule slipped: no torque command for longer than max_cycle_gap_ms
    JOINT_SPEED = 512  # a joint moved faster than its speed limit
    OSCILLATION = 1024  # a joint's velocity reversed too often: the sampled loop is vibrating
    ENDPOINT_SPEED = 2048  # the end-point moved faster than its speed limit
    CONTACT_FORCE = 4096  # the F/T sensor's force is above the contact-force limit
    FT_OVERLOAD = 8192  # the F/T sensor is saturated: the real load is larger than it can measure
    FORCE_OSCILLATION = 16384  # the F/T force's cycle-to-cycle change reversed too often: the contact chatters
    FORCE_LOOP_GAIN = 32768  # the inertia law's F/T loop gain at the measured pose is outside its margin


# The faults that latch (the others, torque and rate limiting, the stage does as a matter of course).
LATCHING = (Fault.STALE_STATE, Fault.STALE_FT, Fault.NON_FINITE, Fault.DRIVE_FAULT,
            Fault.JOINT_LIMIT, Fault.BUS_ERROR, Fault.SCHEDULE_SLIP, Fault.JOINT_SPEED, Fault.OSCILLATION,
            Fault.ENDPOINT_SPEED, Fault.CONTACT_FORCE, Fault.FT_OVERLOAD, Fault.FORCE_OSCILLATION,
            Fault.FORCE_LOOP_GAIN)
# CAN frames, in groups of frames that share one time (a batch sent or received at once): the
# group's wall ns and frame count n (FRAME_GROUP), then its table, n arbitration ids (u32), n flags
# (u8: FRAME_*), n payload lengths (u8), then the n payloads back to back. A group and not a header
# a frame: a cycle's batches (SYNC, replies, torques) repeat their ids, lengths and flags, so the
# loop packs a batch as its time, a table made once and the payloads, in one call (logs.stage's
# frame_logger), where a header a frame cost a pack of its own.
FRAME_GROUP = struct.Struct("<qI")
FRAME_TX, FRAME_FD, FRAME_REJECTED = 1, 2, 4
# The arm's bus a frame was on (an arm on several buses: drivers.drive_set channels, in the
# run's meta as "buses"), in the flags' upper five bits; 0 for a one-bus arm and older logs.
FRAME_BUS_SHIFT = 3
FRAME_BUS_MAX = 31


def frame_table(ids, flags, lengths) -> bytes:
    """The frame count, ids, flags and payload lengths of a frame group (FRAME_GROUP's n and
    table: the group's bytes after its time)."""
    n = len(ids)
    return struct.pack(f"<I{n}I{n}B{n}B", n, *ids, *flags, *lengths)


def pack_frames(t_ns: int, ids, flags, payloads) -> bytes:
    """One frame group: the frames ``ids[i]``, ``flags[i]``, ``payloads[i]`` at ``t_ns``."""
    return struct.pack("<q", t_ns) + frame_table(ids, flags, [len(p) for p in payloads]) + b"".join(
        bytes(p) for p in payloads)


def unpack_frames(buf) -> list[tuple[int, int, int, bytes]]:
    """(t_ns, id, flags, payload) of every frame in ``buf``, frame groups back to back (a
    KIND_FRAMES payload); ValueError (or struct.error) for bytes that are not whole groups."""
    mv = memoryview(buf).cast("B")
    off, end = 0, len(mv)
    out = []
    while off < end:
        start = off
        t, n = FRAME_GROUP.unpack_from(mv, off)
        off += FRAME_GROUP.size
        ids = struct.unpack_from(f"<{n}I", mv, off)
        off += 4 * n
        flags, lengths = mv[off:off + n], mv[off + n:off + 2 * n]
        off += 2 * n
        for fid, fl, length in zip(ids, flags, lengths):
            out.append((t, fid, fl, bytes(mv[off:off + length])))
            off += length
        if off > end:
            raise ValueError(f"frame group at byte {start} runs past the {end} frame bytes")
    return out
# In the ring, a cycle and its CAN frames travel as one record (one header to pack, two copies):
# payload = u32 frame bytes, the cycle header, the float64 values, the frames (as KIND_FRAMES:
# frame groups).
# The writer handles it as the KIND_CYCLE record followed by the KIND_FRAMES record.
KIND_CYCLE_FRAMES = 8
CYCLE_FRAMES_HEADER = struct.Struct("<BII" + CYCLE_HEADER.format[1:])  # record header + u32 + cycle header
# A staged KIND_CYCLE_FRAMES record (built in place by the loop, copied into the ring whole): the
# header at STAGE_HEADER_AT, so that the float64 values start 8-byte aligned at STAGE_VALUES_AT,
# then the frames. Each part of the header is written when it changes: the kind byte once, the
# record's length and its frame bytes (STAGE_SIZES, at STAGE_SIZES_AT) when the frames' length
# changes, and every cycle the cycle header and the first two values, the timing (STAGE_HEAD,
# at STAGE_HEAD_AT): together, CYCLE_FRAMES_HEADER's fields.
STAGE_VALUES_AT = -(-CYCLE_FRAMES_HEADER.size // 8) * 8
STAGE_HEADER_AT = STAGE_VALUES_AT - CYCLE_FRAMES_HEADER.size
STAGE_SIZES = struct.Struct("<II")
STAGE_SIZES_AT = STAGE_HEADER_AT + 1
STAGE_HEAD = struct.Struct(CYCLE_HEADER.format + "dd")
STAGE_HEAD_AT = STAGE_SIZES_AT + STAGE_SIZES.size

# The loop → writer hand-off ring: one shared file (a memfd, or an unlinked file in /dev/shm),
# mapped by both processes. A control page of u64 words, then RING data bytes holding the records
# above back to back (u8 kind, u32 length, payload), each one contiguous; KIND_WRAP pads the end.
# Positions are byte counts since the start of the run (they only grow); the offset in the data
# is the position modulo the capacity. Single producer (the loop thread), single consumer (the
# writer process): each side writes only its own word.
RING_MAGIC = int.from_bytes(b"HILRING1", "little")
RING_CONTROL_BYTES = 4096  # the data starts one page in
RING_W_MAGIC, RING_W_CAPACITY = 0, 1  # word indices (u64): set once by the loop
RING_W_WRITE = 8  # loop: position after the last complete record (published after the bytes)
RING_W_READ = 16  # writer: position up to which it has taken records (space the loop may reuse)


class Field(NamedTuple):
    name: str
    shape: tuple[int, ...]
    description: str


def cycle_fields(n_joints: int, task_dim: int) -> list[Field]:
    n, m = n_joints, task_dim
    return [
        Field("wake_late_us", (), "how late the loop woke after the cycle's start time [us]"),
        Field("compute_us", (), "from cycle start to the torque frames sent [us]"),
        Field("q", (n,), "joint positions theta [rad]"),
        Field("dq", (n,), "joint velocities omega [rad/s]"),
        Field("f_int", (6,), "F/T sample: force on the end-point [N] then torque [N m]"),
        Field("x", (m,), "end-point X = L(theta) [m]"),
        Field("v", (m,), "end-point velocity V = J omega [m/s]"),
        Field("x0", (m,), "active virtual position X0, after smoothing [m]"),
        Field("v0", (m,), "active virtual velocity V0 [m/s]"),
        Field("K", (m, m), "active stiffness [N/m]"),
        Field("B", (m, m), "active damping [N s/m]"),
        Field("f_elastic", (m,), "K (X0 - X), plus the feed-forward wrench when one is set [N]"),
        Field("f_viscous", (m,), "B (V0 - V) [N]"),
        Field("tau_impedance", (n,), "torque of the spring and damper: J' (f_elastic + f_viscous), "
              "or I J^-1 M^-1 (f_elastic + f_viscous) in inertia shaping [N m]"),
        Field("tau_gravity", (n,), "gravity compensation S(theta) [N m]"),
        Field("tau_cmd", (n,), "law output T_act, before the safety stage [N m]"),
        Field("tau_limited", (n,), "torque sent, after the safety stage [N m]"),
        Field("law", (), "law of this cycle: 0 stiffness + damping (eq. 4, 7), 1 inertia shaping (eq. 15)"),
        Field("M", (m, m), "active apparent inertia [kg] (used by the inertia-shaping law)"),
        Field("tau_force", (n,), "inertia shaping: I J^-1 M^-1 F_int - J' F_int [N m]; 0 otherwise"),
        Field("tau_dynamics", (n,), "inertia shaping: -I J^-1 G + C + null-space terms [N m]; 0 otherwise"),
        Field("wrench", (m,), "feed-forward end-point force added to the spring and damper [N]"),
        Field("posture", (n,), "null-space posture target q_d [rad] (redundant arms)"),
        Field("posture_gains", (2,), "null-space stiffness [N m/rad] and damping [N m s/rad]; 0 = off"),
        Field("tau_posture", (n,), "null-space posture torque N' (k (q_d - q) - d omega) [N m]"),
    ]


class CycleLayout:
    """Offsets of each field in the float64 array of a cycle record."""

    def __init__(self, n_joints: int, task_dim: int):
        self.n_joints, self.task_dim = n_joints, task_dim
        self.fields = cycle_fields(n_joints, task_dim)
        self.slices: dict[str, tuple[slice, tuple[int, ...]]] = {}
        off = 0
        for f in self.fields:
            size = int(np.prod(f.shape)) if f.shape else 1
            self.slices[f.name] = (slice(off, off + size), f.shape)
            off += size
        self.size = off

    def unpack(self, values: np.ndarray) -> dict:
        out = {}
        for name, (sl, shape) in self.slices.items():
            a = values[sl]
            out[name] = float(a[0]) if not shape else a.reshape(shape).tolist()
        return out


class CycleBuffer:
    """One cycle record held as the layout's float64 array (``values``, little-endian,
    C-contiguous, zeros at first), with a writable view of it per field, named as the field:
    ``buf.q`` (n,), ``buf.K`` (m, m), ``buf.law`` (1,)... and ``flat[name]`` (the field as a
    1-D view). Code that produces a field can write it in place (the loop's reply collector
    writes q, dq and F_int there; the law its terms, see ``hil.controller.Controller.law``), so
    the record is complete without packing: handing it over is one copy of ``values``.

    ``posture_zero``: whether ``tau_posture`` holds zeros (writers of a non-zero posture torque
    clear it; the law zeroes the field again when the posture term is off)."""

    def __init__(self, layout: CycleLayout, buffer=None, offset: int = 0):
        """buffer: a writable bytes-like object to hold ``values`` at byte ``offset`` (aligned
        to 8; e.g. a staged ring record, :data:`STAGE_VALUES_AT`), else an array of its own."""
        self.layout = layout
        if buffer is None:
            self.values = np.zeros(layout.size, dtype="<f8")
        else:
            if offset % 8:
                raise ValueError(f"CycleBuffer: offset {offset} is not a multiple of 8")
            self.values = np.frombuffer(buffer, dtype="<f8", count=layout.size, offset=offset)
            if not (self.values.flags.writeable and self.values.flags.aligned):
                raise ValueError("CycleBuffer: the buffer must be writable and 8-byte aligned")
            self.values[:] = 0.0
        self.flat: dict[str, np.ndarray] = {}
        for name, (sl, shape) in layout.slices.items():
            view = self.values[sl]
            self.flat[name] = view
            setattr(self, name, view.reshape(shape) if len(shape) > 1 else view)
        self.posture_zero = True


# A cycle's float: a number, or null where it was not finite (a failed law's NaN terms: JSON has
# no NaN or infinity, and a standard parser, Foxglove's among them, refuses those tokens).
_FLOAT = ["number", "null"]


def _array_schema(shape: tuple[int, ...], description: str) -> dict:
    if not shape:
        return {"type": _FLOAT, "description": description}
    inner: dict = {"type": _FLOAT}
    for dim in reversed(shape):
        inner = {"type": "array", "items": inner, "minItems": dim, "maxItems": dim}
    inner["description"] = description
    return inner


# Fault's bits, in words (tests/logs/test_logs_writer.py checks that the two agree)
FAULT_FLAGS_DESCRIPTION = ("what the safety stage saw or did this cycle, a bit set: 1 torque limited, 2 stale "
                           "state, 4 stale F/T, 8 non-finite torque, 16 drive fault, 32 joint limit, 64 rate "
                           "limited, 128 bus error, 256 schedule slip, 512 joint speed, 1024 oscillation, "
                           "2048 end-point speed, 4096 contact force, 8192 F/T overload, 16384 force oscillation, "
                           "32768 F/T loop gain at the pose (1 and 64 are limiting, "
                           "the others latching faults)")


def cycle_json_schema(layout: CycleLayout) -> dict:
    props = {
        "cycle": {"type": "integer", "description": "cycle index from 0"},
        "t_mono_ns": {"type": "integer", "description": "cycle start, CLOCK_MONOTONIC [ns]"},
        "fault_flags": {"type": "integer", "description": FAULT_FLAGS_DESCRIPTION},
        "rejected_frames": {"type": "integer", "description": "frames rejected by E2E this cycle"},
        "missing_frames": {"type": "integer", "description": "replies missing at the deadline"},
        "overrun": {"type": "boolean", "description": "the cycle ended after its deadline"},
        "health": {"type": "integer", "description": "safety inputs: 1 state fresh, 2 F/T fresh, "
                   "4 drive fault, 8 bus error, 16 schedule slipped (a gap past max_cycle_gap_ms)"},
        "commands": {"type": "integer", "description": "applied before this cycle: 1 enable, "
                     "2 disable, 4 reset_fault"},
        "stop_category": {"type": "integer", "description": "-1 none, 0 torque off, 1 ramp down, 2 hold"},
    }
    for f in layout.fields:
        props[f.name] = _array_schema(f.shape, f.description)
    return {"title": "hil.Cycle", "type": "object", "properties": props,
            "required": list(props)}


def cycle_message(header: tuple, values: np.ndarray, layout: CycleLayout) -> dict:
    """The /hil/cycle JSON message of one cycle record: ``header``, CYCLE_HEADER's fields
    unpacked, and ``values``, the record's float64 array (``layout.size`` of them). The MCAP
    writer and the live view (hil.live) both make their message here, so the two are the same."""
    (cycle, t_mono, _t_wall, faults, rejected, missing, overrun, health, commands, category) = header
    rec = {"cycle": cycle, "t_mono_ns": t_mono, "fault_flags": faults,
           "rejected_frames": rejected, "missing_frames": missing, "overrun": bool(overrun),
           "health": health, "commands": commands, "stop_category": category}
    rec.update(layout.unpack(values))
    return rec


CAN_FRAME_SCHEMA = {
    "title": "hil.CanFrame",
    "type": "object",
    "properties": {
        "t_ns": {"type": "integer", "description": "wall-clock time [ns]"},
        "id": {"type": "integer", "description": "11-bit arbitration ID"},
        "dir": {"type": "string", "enum": ["rx", "tx"]},
        "fd": {"type": "boolean"},
        "rejected": {"type": "boolean", "description": "rejected by the protocol's checks (E2E CRC and counter; "
                     "ID, length, range, motor id)"},
        "bus": {"type": "integer", "description": "the arm's bus number (the run's meta lists the channels)"},
        "dlc": {"type": "integer"},
        "data": {"type": "array", "items": {"type": "integer"}},
    },
    "required": ["t_ns", "id", "dir", "dlc", "data"],
}

# /hil/can: one message a cycle with the frames of that cycle, received and sent, in bus order.
# (One MCAP message per frame cost the writer ~3/4 of its time at 7-DOF, 17 frames a cycle: the
# mcap Writer's per-message work.) In Foxglove: /hil/can.frames[:]{id==0x181}.data[0].
CAN_FRAMES_SCHEMA = {
    "title": "hil.CanFrames",
    "type": "object",
    "properties": {
        "cycle": {"type": ["integer", "null"], "description": "the cycle these frames were received and sent in"},
        "frames": {"type": "array", "items": CAN_FRAME_SCHEMA},
    },
    "required": ["cycle", "frames"],
}


def frames_of(message: dict) -> list[dict]:
    """The frames of one /hil/can message: its ``frames``; a file recorded before frames were
    grouped a cycle a message has one frame a message, the message itself."""
    return message["frames"] if "frames" in message else [message]

SETPOINT_SCHEMA = {
    "title": "hil.SetpointVerdict",
    "type": "object",
    "properties": {
        "accepted": {"type": "boolean"},
        "error": {"type": ["string", "null"], "description": "why it was refused"},
        "source": {"type": "string", "description": "zenoh key or 'cmd'"},
        "setpoint": {"type": ["object", "null"], "description": "the setpoint as received"},
    },
    "required": ["accepted", "setpoint"],
}

# /hil/state (live only): the loop's status, the dict ``hil send cmd status`` answers with
# (hil.operator's status()). Its keys are required; more may come (no additionalProperties).
_COUNT = {"type": "integer", "minimum": 0}
_MATRIX = {"type": "array", "items": {"type": "array", "items": {"type": "number"}}}
STATE_SCHEMA = {
    "title": "hil.State",
    "type": "object",
    "properties": {
        "robot": {"type": "string", "description": "[robot] name"},
        "cycles": dict(_COUNT, description="cycles run"),
        "rate_hz": {"type": "number", "description": "[loop] rate_hz"},
        "deadline_misses": dict(_COUNT, description="cycles whose torques went out after their deadline"),
        "enabled": {"type": "boolean", "description": "torque enabled and no fault latched"},
        "stop_category": {"type": "integer", "description": "-1 none, 0 torque off, 1 ramp down, 2 hold"},
        "latched_faults": {"type": "object", "additionalProperties": {"type": "string"},
                           "description": "latched fault name -> why it latched"},
        "drives": {"type": "array", "items": {"type": "string"}, "description": "each drive's state"},
        "skipped_periods": dict(_COUNT, description="periods skipped after a late cycle"),
        "schedule_gap_max_ms": {"type": "number", "description": "longest gap between torque commands [ms]"},
        "rejected_frames": dict(_COUNT, description="frames rejected by E2E checks"),
        "missing_frames": dict(_COUNT, description="replies missing at their deadline"),
        "setpoints_accepted": _COUNT, "setpoints_rejected": _COUNT, "setpoints_superseded": _COUNT,
        "commands_run": _COUNT, "commands_refused": _COUNT,
        "x": {"type": "array", "items": {"type": "number"}, "description": "last finite end-point X [m]"},
        "setpoint": {"type": ["object", "null"], "description": "the active setpoint (null before the first)",
                     "properties": {"x0": {"type": "array", "items": {"type": "number"}},
                                    "K": _MATRIX, "B": _MATRIX, "M": _MATRIX,
                                    "law": {"type": "string", "enum": ["stiffness", "inertia"]}},
                     "required": ["x0", "K", "B", "M", "law"]},
    },
}
STATE_SCHEMA["required"] = list(STATE_SCHEMA["properties"])

# Foxglove's Log schema, so the Log panel shows faults and events. ``name`` is, as Foxglove defines
# it, the component (node, logger) that produced the record: the module that decided the event,
# e.g. hil.safety (a latched fault), hil.operator (a refused setpoint, a command's result),
# hil.daemon (SIGHUP), logs.recorder / logs.writer (the writer process's own warnings).
# ``message`` starts with the event's kind, a word for machines: "<kind>: <text>" (log_message;
# event_kind reads it back).
FOXGLOVE_LOG_SCHEMA = {
    "title": "foxglove.Log",
    "type": "object",
    "properties": {
        "timestamp": {"type": "object", "properties": {"sec": {"type": "integer"},
                                                       "nsec": {"type": "integer"}}},
        "level": {"type": "integer", "description": "1 DEBUG, 2 INFO, 3 WARNING, 4 ERROR, 5 FATAL"},
        "message": {"type": "string"},
        "name": {"type": "string"},
        "file": {"type": "string"},
        "line": {"type": "integer"},
    },
}


# The kinds of the /hil/log records the writer process makes itself (name logs.recorder, logs.writer).
EVENT_RECORDS_DROPPED, EVENT_BAD_RECORD = "records_dropped", "bad_record"
_EVENT_KIND = re.compile(r"[a-z][a-z0-9_]*")
_MESSAGE_KIND = re.compile(r"([a-z][a-z0-9_]*): ")
# Files recorded before the kind moved into the message carry it as ``name`` (a bare word, where a
# component's name has a dot); the writer's own records were named after their component then.
_LEGACY_KINDS = {"recorder": EVENT_RECORDS_DROPPED, "writer": EVENT_BAD_RECORD}


def log_message(kind: str, text: str) -> str:
    """The ``message`` of a /hil/log record: ``"<kind>: <text>"``; a text that already starts
    with ``"<kind>: "`` is not prefixed twice. ``kind``: lower-case letters, digits and ``_``."""
    if not (isinstance(kind, str) and _EVENT_KIND.fullmatch(kind)):
        raise ValueError(f"event kind {kind!r}: use lower-case letters, digits and '_', e.g. 'stale_state'")
    return text if text.startswith(kind + ": ") else f"{kind}: {text}"


def event_kind(rec: dict) -> str | None:
    """The kind of a /hil/log record (its JSON, as read): the word before ``": "`` that starts
    its message, or None when the message starts with none. For a file recorded before the
    kind moved into the message (``name`` a bare word such as ``stale_state``, not a component
    such as ``hil.safety``), the kind is ``name``, with the writer's old names ``recorder`` and
    ``writer`` read as ``records_dropped`` and ``bad_record``."""
    name = rec.get("name")
    if isinstance(name, str) and _EVENT_KIND.fullmatch(name):
        return _LEGACY_KINDS.get(name, name)
    m = _MESSAGE_KIND.match(rec.get("message") or "")
    return m.group(1) if m else None


# A known external force applied to the end-point (the sim's scripted pulses, or a test rig),
# recorded so ``hil identify`` can regress on it. Zero-order hold: ``force`` acts from the state
# sample of ``cycle`` (or, without ``cycle``, from wall time ``t_ns``) until the next message, so
# a pulse is two messages: its force at its start, zeros at its end.
PERTURBATION_SCHEMA = {
    "title": "hil.Perturbation",
    "type": "object",
    "properties": {
        "t_ns": {"type": "integer", "description": "wall-clock time the force starts to act [ns]"},
        "cycle": {"type": ["integer", "null"],
                  "description": "first cycle whose state sample precedes the force (exact alignment)"},
        "force": {"type": "array", "items": {"type": "number"},
                  "description": "force on the end-point in task coordinates [N] (then torque [N m] "
                                 "for orientation axes); task_dim or 6 entries"},
        "source": {"type": "string", "description": "who applied it, e.g. 'sim'"},
    },
    "required": ["t_ns", "force"],
}

# The effective config: the "config" metadata of each file holds the one in force at the file's
# first cycle, and a reload adds a /hil/config message (from its next cycle on). Its TOML is
# hil.config.Config.to_toml(); the facts beside it are what readers need without the parser.
# A log recorded before this carries only {"toml": the original text of the config file}.
CONFIG_RECORD_FORMAT = "effective-toml"
CONFIG_SCHEMA = {
    "title": "hil.Config",
    "type": "object",
    "properties": {
        "format": {"const": CONFIG_RECORD_FORMAT},
        "toml": {"type": "string", "description": "the effective config, as TOML hil.config parses"},
        "robot": {"type": "string", "description": "[robot] name"},
        "rate_hz": {"type": "number", "description": "[loop] rate_hz"},
        "embedded": {"type": "boolean", "description": "[sim] embedded: the lockstep sim ran in the process"},
        "from_cycle": {"type": "integer", "description": "the first cycle this config applies to"},
        "t_ns": {"type": "integer", "description": "wall-clock time it was applied [ns]"},
    },
    "required": ["format", "toml", "robot", "rate_hz", "embedded", "from_cycle"],
}

# Metadata names (MCAP metadata records) beside "config" and "run".
META_SEGMENT = "segment"  # this file's place in a rotated run: index, first cycle, previous file
META_RECORDER = "recorder"  # the recorder's counts at close: handed, dropped
META_RECOVERY = "recovery"  # written by ``hil logs recover``: source, what was lost


def segment_path(base, index: int):
    """File ``index`` (1-based) of a rotated run: ``run.mcap`` → ``run-0001.mcap``."""
    from pathlib import Path

    base = Path(base)
    return base.with_name(f"{base.stem}-{index:04d}{base.suffix or '.mcap'}")
