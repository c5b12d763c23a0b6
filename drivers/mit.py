"""MIT mode: the joints of one bus driven as a :class:`~drivers.drive_protocol.DriveProtocol`
(command-reply: each command asks one reply, read in the next cycle), pure torque.

The frames and their conversions are :mod:`drivers.mit_frames` (re-exported here: ``mit.ENABLE``,
``mit.pack_reply``...); this module adds the protocol's state: which replies a cycle awaits, the
drives' states and faults from their replies, bring-up and shut-down, DaMiao's ranges read back,
and the bus-load model. Its compiled command encoder, reply feeds and round, with the Python
each is held to, are its base :class:`drivers.mit_compiled.MitCompiledPaths`. No I/O.
"""
from __future__ import annotations

import math
from bisect import bisect_right
from typing import Sequence

import numpy as np

from drivers.bus_load import FrameSlot
from drivers.drive_protocol import (
    DriveFault,
    DriveReplies,
    DriveState,
    ExchangePattern,
    FrameVerdict,
    Step,
    Until,
)
from drivers.joints import JointSpec
from drivers.mit_compiled import MitCompiledPaths
from drivers import mit_frames as _frames
from drivers.mit_frames import *  # the frames, re-exported (module doc; ruff: F403, F405 off here)
from drivers.mit_frames import _OK, _f32
from drivers.motor_models import MitRanges
from hil.errors import ConfigError, EncodeRangeError, ProtocolError

try:  # finish's round compiled (drivers/_drives.c); its Python reference is in drivers/mit_compiled.py
    from drivers import _drives
except ImportError:  # pragma: no cover - the tests require it built
    _drives = None

_new_tuple = tuple.__new__

__all__ = [*_frames.__all__, "MitProtocol", "mit_slots"]


# --- the protocol -------------------------------------------------------------------------------
class MitProtocol(MitCompiledPaths):
    """The MIT-mode joints of one bus (one variant per bus is not required: each joint has its
    own). Command-reply (:mod:`drivers.drive_protocol`): every command frame asks one reply,
    read in the next cycle. Not thread-safe."""

    name = "mit"
    pattern = ExchangePattern.COMMAND_REPLY

    def __init__(self, joints: Sequence[JointSpec]):
        joints = tuple(joints)
        if not joints:
            raise ConfigError("MitProtocol: no joints")
        for j in joints:
            if j.protocol != "mit" or j.ranges is None:
                raise ConfigError(f"joint {j.name}: protocol {j.protocol!r} is not 'mit'")
        self.joints = joints
        self.n_joints = n = len(joints)
        self._ranges = [j.ranges for j in joints]
        self._zero = [self._zero_fields(r) for r in self._ranges]
        self._t_enc = [self._torque_constants(r) for r in self._ranges]
        # Replies: DaMiao by its own master id; Katz and AK share a master id, told by byte 0
        self._route: dict[int, dict[int, int] | int] = {}
        for i, j in enumerate(joints):
            if j.variant == "damiao":
                if j.reply_id in self._route:
                    raise ConfigError(f"joint {j.name}: reply_id 0x{j.reply_id:X} is another joint's")
                self._route[j.reply_id] = i
            else:
                shared = self._route.setdefault(j.reply_id, {})
                if not isinstance(shared, dict):
                    raise ConfigError(f"joint {j.name}: reply_id 0x{j.reply_id:X} is a DaMiao motor's master id")
                if (j.command_id & 0xFF) in shared:
                    raise ConfigError(f"joint {j.name}: two motors answer with id {j.command_id} on "
                                      f"master id 0x{j.reply_id:X}")
                shared[j.command_id & 0xFF] = i
        self.q, self.dq, self.tau = np.zeros(n), np.zeros(n), np.full(n, math.nan)
        self.t_motor, self.t_driver = np.full(n, math.nan), np.full(n, math.nan)
        # (a float stored through a memoryview costs half numpy's item assignment)
        self._qv, self._dqv, self._tauv = memoryview(self.q), memoryview(self.dq), memoryview(self.tau)
        self._tmv, self._tdv = memoryview(self.t_motor), memoryview(self.t_driver)
        self.state = [DriveState.BOOT] * n
        self.fault = [DriveFault.NONE] * n
        self.vendor_fault = [0] * n
        self.last_rx_s = [-math.inf] * n
        self.registers: list[dict[int, float | int]] = [{} for _ in range(n)]
        self._awaiting = [False] * n  # a command went out, its reply has not come
        self._fresh = [False] * n
        self._status = [FrameVerdict.MISSING] * n
        self._pending_special = [None] * n  # the special frame whose reply settles the state
        self._reading_registers = False
        self._rejected = self._foreign = 0
        self._all_true, self._all_false, self._all_missing = [True] * n, [False] * n, [FrameVerdict.MISSING] * n
        self._good = ((True,) * n, (FrameVerdict.OK,) * n, 0)
        self._last_error = [-1] * n  # the error code of each joint's last reply (-1: none yet)
        self._steady: list = [None] * n  # the state _state_from left (None: call it again)
        self._dec = [self._tables(r) for r in self._ranges]
        self._frame_heads = [self._head(i) for i in range(n)]
        self._to_device = [(j.direction, j.gear_ratio if j.reports == "motor" else 1.0) for j in joints]
        self._units = [self._unit_constants(j) for j in joints]
        self._encoder = self._compiled_encoder()

    @staticmethod
    def _torque_constants(r: MitRanges) -> tuple[float, list[float]]:
        """(t_max, the steps of the torque field's conversion: torque_steps)."""
        return r.t_max, torque_steps(r.t_max)

    def _head(self, i: int) -> tuple[int, bytes, int]:
        """(ID, the first six bytes, byte 6's high nibble) of joint i's pure-torque command: p = v =
        kp = kd = 0, only the 12-bit torque changes (pack_fields' layout)."""
        p, v, kp, kd = self._zero[i]
        return (self.joints[i].command_id, bytes((p >> 8, p & 0xFF, v >> 4, ((v & 0xF) << 4) | (kp >> 8),
                                                  kp & 0xFF, kd >> 4)), (kd & 0xF) << 4)

    @staticmethod
    def _tables(r: MitRanges) -> tuple:
        """The decode tables of a reply's p, v and t (unpack_reply's: reply_table)."""
        return (reply_table(-r.p_max, r.p_max, 16), reply_table(-r.v_max, r.v_max, 12),
                reply_table(-r.t_max, r.t_max, 12))

    @staticmethod
    def _unit_constants(j: JointSpec) -> tuple[int, float, float]:
        """(direction, the gear ratio on the device's side (1 at the output), zero offset)."""
        return j.direction, j.gear_ratio if j.reports == "motor" else 1.0, j.zero_offset_rad

    @staticmethod
    def _zero_fields(r: MitRanges) -> tuple[int, int, int, int]:
        """Raw p, v, kp, kd of a pure-torque command: p = v = 0, kp = kd = 0."""
        return (clamped_uint(0.0, -r.p_max, r.p_max, 16), clamped_uint(0.0, -r.v_max, r.v_max, 12),
                clamped_uint(0.0, 0.0, r.kp_max, 12), clamped_uint(0.0, 0.0, r.kd_max, 12))

    # --- ids ------------------------------------------------------------------------------------
    def tx_ids(self) -> frozenset[int]:
        ids = {j.command_id for j in self.joints}
        if any(j.variant == "damiao" for j in self.joints):
            ids.add(DAMIAO_REGISTER_ID)
        return frozenset(ids)

    def rx_ids(self) -> frozenset[int]:
        return frozenset(self._route)

    # --- codec: commands ------------------------------------------------------------------------
    def torque_frame(self, i: int, tau_nm: float) -> tuple[int, bytes]:
        """Joint ``i``'s pure-torque command for ``tau_nm`` [N m] at the joint (clamped to ±T_MAX
        at the device)."""
        if not math.isfinite(tau_nm):
            raise EncodeRangeError(f"joint {self.joints[i].name}: torque {tau_nm!r} is not finite")
        (t_max, steps), (ident, head, last) = self._t_enc[i], self._frame_heads[i]
        t = self.joints[i].torque_to_device(tau_nm)
        t = -t_max if t < -t_max else t_max if t > t_max else t
        u = bisect_right(steps, _f32(t))  # float_to_uint of the clamped value (torque_steps)
        return ident, head + bytes((last | (u >> 8), u & 0xFF))

    def command_frames(self, torques_nm: Sequence[float], torque_on: bool) -> list[tuple[int, bytes]]:
        tau = torques_nm.tolist() if isinstance(torques_nm, np.ndarray) else list(torques_nm)
        if len(tau) != self.n_joints:
            raise ProtocolError(f"command_frames: {len(tau)} torques for {self.n_joints} joints")
        out = None if self._encoder is None else self._encoder.frames(tau, torque_on)
        if out is None:  # (not built, or a torque that is not a finite float: the reference raises)
            out = self._command_frames_reference(tau, torque_on)
        # a new round: each joint waits for its one reply (_new_round, in place)
        self._awaiting[:] = self._all_true
        self._fresh[:] = self._all_false
        self._status[:] = self._all_missing
        return out

    def _new_round(self) -> None:
        """Commands went out: each joint now waits for its one reply."""
        # (in place: the fast feeds hold these lists)
        self._awaiting[:] = self._all_true
        self._fresh[:] = self._all_false
        self._status[:] = self._all_missing

    def _special(self, frame: bytes) -> list[tuple[int, bytes]]:
        self._new_round()
        for i in range(self.n_joints):
            self._pending_special[i] = frame
        return [(j.command_id, frame) for j in self.joints]

    def enable_frames(self) -> list[tuple[int, bytes]]:
        return self._special(ENABLE)

    def disable_frames(self) -> list[tuple[int, bytes]]:
        return self._special(DISABLE)

    def clear_fault_frames(self) -> list[tuple[int, bytes]]:
        """DaMiao: FB; Katz and AK have no clear: disable, then enable again."""
        out = []
        for i, j in enumerate(self.joints):
            frames = [CLEAR_ERROR] if j.variant == "damiao" else [DISABLE, ENABLE]
            out += [(j.command_id, f) for f in frames]
            self._pending_special[i] = frames[-1]
            self._awaiting[i] = True
        return out

    def zero_frames(self, i: int) -> list[tuple[int, bytes]]:
        """Set joint ``i``'s present position as the motor's zero (``hil drive ... zero`` only:
        it moves the joint's calibration; AK motors then stay silent for about a second)."""
        self._pending_special[i] = SET_ZERO
        self._awaiting[i] = True
        return [(self.joints[i].command_id, SET_ZERO)]

    def keepalive_frames(self, now_s: float) -> list[tuple[int, bytes]]:
        """A zero-torque command to every joint: it feeds the drives' timeouts and asks a reply."""
        return self.command_frames([0.0] * self.n_joints, False)

    def register_reads(self) -> list[tuple[int, bytes]]:
        """DaMiao: read CTRL_MODE, PMAX, VMAX, TMAX of every DaMiao joint."""
        self._reading_registers = True
        return [register_read(j.command_id, rid) for j in self.joints if j.variant == "damiao"
                for rid in (RID_CTRL_MODE, RID_PMAX, RID_VMAX, RID_TMAX)]

    # --- bring-up and shut-down -----------------------------------------------------------------
    def bringup(self) -> tuple[Step, ...]:
        steps = []
        if any(j.variant == "damiao" for j in self.joints):
            steps.append(Step("read the DaMiao ranges and control mode (registers 10, 21-23)",
                              self.register_reads, Until.RANGES_READ, 0.5))
        # A zero command first: it reads each motor's position with torque off and overwrites any
        # command the motor kept (else it would act at enable: a kick)
        steps.append(Step("zero-torque command (presence, position)", lambda: self.keepalive_frames(0.0),
                          Until.ANSWERED, 0.5))
        steps.append(Step("enable (FF x7 FC)", self.enable_frames, Until.ENABLED, 0.5))
        return tuple(steps)

    def shutdown(self) -> tuple[Step, ...]:
        return (Step("zero-torque command", lambda: self.keepalive_frames(0.0), Until.ANSWERED, 0.1,
                     required=False),
                Step("disable (FF x7 FD)", self.disable_frames, Until.DISABLED, 0.2, required=False))

    def waiting_for(self, until: Until, since_s: float) -> list[str]:
        names = [j.name for j in self.joints]
        if until is Until.ANSWERED or until is Until.PRESENT:
            return [names[i] for i in range(self.n_joints) if self.last_rx_s[i] < since_s]
        if until is Until.ENABLED:
            return [names[i] for i in range(self.n_joints) if self.state[i] is not DriveState.ENABLED]
        if until is Until.DISABLED:
            return [names[i] for i in range(self.n_joints) if self.state[i] is DriveState.ENABLED]
        if until is Until.RANGES_READ:
            need = {RID_CTRL_MODE, RID_PMAX, RID_VMAX, RID_TMAX}
            return [names[i] for i, j in enumerate(self.joints)
                    if j.variant == "damiao" and not need <= set(self.registers[i])]
        return []

    def adopt_registers(self) -> list[str]:
        """After the DaMiao register reads: use each motor's own PMAX, VMAX, TMAX for scaling.
        Returns a note per joint whose ranges differ from its config; raises StartupError-worthy
        ConfigError for a motor not in MIT mode (it would misread every frame)."""
        notes = []
        for i, j in enumerate(self.joints):
            reg = self.registers[i]
            if j.variant != "damiao" or not reg:
                continue
            if reg.get(RID_CTRL_MODE) != CTRL_MODE_MIT:
                raise ConfigError(f"joint {j.name}: DaMiao CTRL_MODE is {reg.get(RID_CTRL_MODE)}, not 1 (MIT); "
                                  "set it (register 10) before running")
            got = (float(reg[RID_PMAX]), float(reg[RID_VMAX]), float(reg[RID_TMAX]))
            if not all(math.isfinite(x) and x > 0 for x in got):
                raise ConfigError(f"joint {j.name}: DaMiao PMAX, VMAX, TMAX read as {got}")
            r = self._ranges[i]
            if got != (r.p_max, r.v_max, r.t_max):
                notes.append(f"joint {j.name}: the motor's PMAX, VMAX, TMAX are {got}; the config said "
                             f"{(r.p_max, r.v_max, r.t_max)}; using the motor's")
                self._ranges[i] = r._replace(p_max=got[0], v_max=got[1], t_max=got[2])
                self._zero[i] = self._zero_fields(self._ranges[i])
                self._t_enc[i] = self._torque_constants(self._ranges[i])
                self._dec[i] = self._tables(self._ranges[i])
                self._frame_heads[i] = self._head(i)
        self._encoder = self._compiled_encoder()
        self._reading_registers = False
        return notes

    @property
    def ranges(self) -> tuple[MitRanges, ...]:
        return tuple(self._ranges)

    # --- codec: replies -------------------------------------------------------------------------
    def begin_cycle(self, now_s: float) -> list[tuple[int, bytes]]:
        """Nothing to send: the replies read this cycle answer the last cycle's commands (a
        round opens at :meth:`command_frames`, so replies fed before this call count too)."""
        return []

    @property
    def complete(self) -> bool:
        return not any(self._awaiting)

    def _reject(self, i: int | None, verdict: FrameVerdict) -> FrameVerdict:
        self._rejected += 1
        if i is not None and not self._fresh[i]:
            self._status[i] = verdict
        return verdict

    def feed(self, frame_id: int, data: bytes, t_s: float) -> FrameVerdict | None:
        route = self._route.get(frame_id)
        if route is None:
            self._foreign += 1
            return None
        if isinstance(route, dict):
            if not data:
                return self._reject(None, FrameVerdict.BAD_LENGTH)
            i = route.get(data[0])
            if i is None:  # a motor id this bus does not drive
                return self._reject(None, FrameVerdict.BAD_VALUE)
        else:
            i = route
        j = self.joints[i]
        if self._reading_registers and j.variant == "damiao":
            reg = parse_register_reply(data, j.command_id)
            if reg is not None:
                self.registers[i][reg[0]] = reg[1]
                self.last_rx_s[i] = t_s
                return FrameVerdict.OK
        if len(data) not in REPLY_LENGTHS[j.variant]:
            return self._reject(i, FrameVerdict.BAD_LENGTH)
        damiao = j.variant == "damiao"
        if damiao and data[0] & 0xF != j.command_id & 0xF:
            return self._reject(i, FrameVerdict.BAD_VALUE)
        if not self._awaiting[i]:
            return self._reject(i, FrameVerdict.UNSOLICITED)
        self._awaiting[i] = False
        # unpack_reply's values, by its tables (self._dec), in the joint's units: JointSpec's
        # conversions written out, in their order of operations (the same floats)
        ptab, vtab, ttab = self._dec[i]
        d, g, z = self._units[i]
        self._qv[i] = d * (ptab[(data[1] << 8) | data[2]] / g - z)
        self._dqv[i] = d * vtab[(data[3] << 4) | (data[4] >> 4)] / g
        self._tauv[i] = d * ttab[((data[4] & 0xF) << 8) | data[5]] * g
        if damiao:
            self._tmv[i], self._tdv[i] = float(data[7]), float(data[6])
            error = data[0] >> 4
        elif len(data) == 8:
            self._tmv[i] = float(data[6])
            error = data[7]
        else:
            error = 0
        self.last_rx_s[i] = t_s
        if error != self._last_error[i] or self._pending_special[i] is not None or self.state[i] is not \
                self._steady[i]:
            self._state_from(i, j, error)
            self._last_error[i] = error
        self._fresh[i] = True
        self._status[i] = _OK
        return _OK

    def _state_from(self, i: int, j: JointSpec, error: int) -> None:
        """The drive's state from a reply's error code (AK byte 7, DaMiao's ERR nibble; 0 none):
        DaMiao says it (ERR nibble); Katz and AK do not, so it follows the special frame this
        reply answers (the reply is sent before the frame is applied, so the frame has taken
        effect once it is answered), and AK's error code faults it. ``_steady`` is the state a
        reply with the same error and no special frame leaves (feed skips this call then)."""
        special, self._pending_special[i] = self._pending_special[i], None
        self._steady[i] = None
        if j.variant == "damiao":
            err = error
            self.vendor_fault[i] = err if err >= 0x8 else 0
            if err == DAMIAO_ENABLED:
                self.state[i], self.fault[i] = DriveState.ENABLED, DriveFault.NONE
            elif err == DAMIAO_DISABLED:
                self.state[i], self.fault[i] = DriveState.DISABLED, DriveFault.NONE
            else:
                self.state[i] = DriveState.FAULT
                self.fault[i] = DAMIAO_ERRORS.get(err, DriveFault.INTERNAL)
            self._steady[i] = self.state[i]
            return
        if error:
            self.state[i], self.vendor_fault[i] = DriveState.FAULT, error
            self.fault[i] = AK_ERRORS.get(error, DriveFault.INTERNAL)
            self._steady[i] = self.state[i]
            return
        self.vendor_fault[i], self.fault[i] = 0, DriveFault.NONE
        if special == ENABLE:
            self.state[i] = DriveState.ENABLED
        elif special == DISABLE:
            self.state[i] = DriveState.DISABLED
        elif self.state[i] is DriveState.BOOT or self.state[i] is DriveState.FAULT:
            self.state[i] = DriveState.DISABLED
        self._steady[i] = self.state[i]

    def finish(self, now_s: float, views: bool = False) -> DriveReplies:
        """Close the cycle: a joint whose last command got no reply is MISSING. Counts of
        rejected and foreign frames are those since the last finish. ``views``: the arrays are
        this protocol's own, rewritten by the next replies (for a caller that copies them out
        at once, as the loop does)."""
        if _drives is None:
            state_t, fault_t, vendor_t, fresh_t, status_t, ages_t, missing = self._round_reference(now_s)
        else:  # (the same tuples in one call)
            state_t, fault_t, vendor_t, fresh_t, status_t, ages_t, missing = _drives.mit_round(
                self.state, self.fault, self.vendor_fault, self._fresh, self._status, self.last_rx_s, now_s,
                self._good)
        if views:  # (the arrays as they are)
            arrays = (self.q, self.dq, self.tau, self.t_motor, self.t_driver)
        else:
            arrays = (self.q.copy(), self.dq.copy(), self.tau.copy(), self.t_motor.copy(), self.t_driver.copy())
        # (tuple.__new__: a NamedTuple's own __new__ is a Python function, ~1 us a call)
        out = _new_tuple(DriveReplies, (*arrays, state_t, fault_t, vendor_t, fresh_t, status_t, ages_t,
                                        self._rejected, missing, self._foreign))
        # the round is judged: a reply still to come is late (UNSOLICITED), a second finish
        # without a command in between has nothing fresh
        self._awaiting[:] = self._all_false
        self._fresh[:] = self._all_false
        self._status[:] = self._all_missing
        self._rejected = self._foreign = 0
        return out

    # --- bus load -------------------------------------------------------------------------------
    def cycle_slots(self, rate_hz: float) -> tuple[FrameSlot, ...]:
        """Per joint and cycle: its 8-byte command and its reply (6 or 8 bytes)."""
        out = []
        for j in self.joints:
            n_reply = 6 if j.variant == "katz" else 8
            out.append(FrameSlot(j.command_id, f"{j.name} command", 8, 1.0))
            out.append(FrameSlot(j.reply_id, f"{j.name} reply", n_reply, 1.0))
        return tuple(out)


def mit_slots(n_joints: int, reply_bytes: int = 8) -> tuple[FrameSlot, ...]:
    """The cycle of ``n_joints`` MIT joints on one bus, without a config (``hil analyze
    bus-load``): an 8-byte command and a ``reply_bytes`` (6 Katz, 8 AK/DaMiao) reply each."""
    out = []
    for k in range(n_joints):
        out += [FrameSlot(k + 1, f"J{k + 1} command", 8, 1.0), FrameSlot(0x11 + k, f"J{k + 1} reply", reply_bytes, 1.0)]
    return tuple(out)
