"""ODrive CANSimple (fw 0.6; 0.5 where it differs), pure torque: the axes of one bus driven as a
streamed :class:`~drivers.drive_protocol.DriveProtocol`. No I/O.

The frames, enums and error bits are :mod:`drivers.odrive_frames` (re-exported here:
``odrive.Cmd``, ``odrive.decode_heartbeat``...); this module adds the protocol's state: each
axis's latest estimates and heartbeat judged by their age, the states and faults the heartbeats
say, bring-up and shut-down, and the bus-load model.

- Bring-up: Clear_Errors, Set_Controller_Mode(TORQUE_CONTROL=1, PASSTHROUGH=1) while IDLE,
  Set_Input_Torque(0), Set_Axis_State(CLOSED_LOOP_CONTROL=8), then wait for a Heartbeat
  whose Axis_State is 8. Each cycle: Set_Input_Torque [N m at the motor], which also feeds the
  drive's watchdog.
- Feedback is streamed on the drive's own schedule, not answered: the loop uses each joint's
  latest sample, judged by its age.
- Positions are turns and torque is motor-side (the ODrive has no gear ratio): the joint's
  :class:`~drivers.joints.JointSpec` (``reports = "motor"``) converts once, here.

No counter or CRC beyond CAN's own: frames are checked by ID, length, finite values and age.
"""
from __future__ import annotations

import math
from typing import Sequence

import numpy as np

from drivers.bus_load import FrameSlot
from drivers.drive_protocol import (
    DriveReplies,
    DriveState,
    ExchangePattern,
    FrameVerdict,
    Step,
    Until,
)
from drivers.joints import JointSpec
from drivers import odrive_frames as _frames
from drivers.odrive_frames import *  # the frames, re-exported (module doc; ruff: F403, F405 off here)
from drivers.odrive_frames import _F, _FF
from drivers.odrive_frames import _I, _II  # noqa: F401 - sim_target/odrive_drive.py reads them through this module
from hil.errors import ConfigError, EncodeRangeError, FrameLengthError, ProtocolError

try:  # the commands and estimates of a cycle compiled (drivers/_drives.c); the Python here is its reference
    from drivers import _drives
except ImportError:  # pragma: no cover - the tests require it built
    _drives = None

__all__ = [*_frames.__all__, "OdriveProtocol", "odrive_slots"]

_new_tuple = tuple.__new__


def _same(a):
    return a


# --- the protocol -------------------------------------------------------------------------------
class _Axis:
    __slots__ = ("hb", "hb_t", "est_t")

    def __init__(self):
        self.hb: Heartbeat | None = None
        self.hb_t = -math.inf
        self.est_t = -math.inf


class OdriveProtocol:
    """The ODrive axes of one bus (one node id each). Streamed (:mod:`drivers.drive_protocol`).

    heartbeat_timeout_s: a joint without a heartbeat for this long [s] is STALE (the heartbeat
    is the only way to see its state; ODrive's default period is 100 ms). Not thread-safe."""

    name = "odrive"
    pattern = ExchangePattern.STREAMED

    def __init__(self, joints: Sequence[JointSpec], heartbeat_period_s: float = 0.1,
                 heartbeat_timeout_s: float = 0.35):
        joints = tuple(joints)
        if not joints:
            raise ConfigError("OdriveProtocol: no joints")
        for j in joints:
            if j.protocol != "odrive":
                raise ConfigError(f"joint {j.name}: protocol {j.protocol!r} is not 'odrive'")
        if len({j.command_id for j in joints}) != len(joints):
            raise ConfigError("OdriveProtocol: two joints share a node id")
        self.joints = joints
        self.n_joints = n = len(joints)
        self.heartbeat_period_s = heartbeat_period_s
        self.heartbeat_timeout_s = heartbeat_timeout_s
        self._by_id: dict[int, tuple[int, int]] = {}
        for i, j in enumerate(joints):
            for cmd in (Cmd.HEARTBEAT, Cmd.GET_ENCODER_ESTIMATES, Cmd.GET_TORQUES, Cmd.GET_IQ, Cmd.GET_TEMPERATURE):
                self._by_id[arbitration_id(j.command_id, cmd)] = (i, cmd)
        self._torque_ids = [arbitration_id(j.command_id, Cmd.SET_INPUT_TORQUE) for j in joints]
        self.axes = [_Axis() for _ in range(n)]
        self.q, self.dq, self.tau = np.zeros(n), np.zeros(n), np.full(n, math.nan)
        self.t_motor, self.t_driver = np.full(n, math.nan), np.full(n, math.nan)
        self._rejected = self._foreign = 0
        self._bad = [None] * n
        self._max_ages = [j.max_age_s for j in joints]
        self._good = ((True,) * n, (FrameVerdict.OK,) * n)  # the verdicts of a cycle with every axis in time
        self._hb_seen: list | None = None  # the heartbeats finish last judged, and what they said:
        self._hb_said: tuple = ()  # (states, faults, vendor codes)
        self._encoder = None if _drives is None else _drives.OdriveEncoder(tuple(
            (fid, float(j.direction), j.gear_ratio if j.reports == "motor" else 1.0)
            for fid, j in zip(self._torque_ids, joints)))

    def tx_ids(self) -> frozenset[int]:
        return frozenset(arbitration_id(j.command_id, c) for j in self.joints
                         for c in (Cmd.SET_CONTROLLER_MODE, Cmd.SET_AXIS_STATE, Cmd.SET_INPUT_TORQUE,
                                   Cmd.CLEAR_ERRORS, Cmd.ESTOP))

    def rx_ids(self) -> frozenset[int]:
        return frozenset(self._by_id)

    # --- commands -------------------------------------------------------------------------------
    def command_frames(self, torques_nm: Sequence[float], torque_on: bool) -> list[tuple[int, bytes]]:
        tau = torques_nm.tolist() if isinstance(torques_nm, np.ndarray) else list(torques_nm)
        if len(tau) != self.n_joints:
            raise ProtocolError(f"command_frames: {len(tau)} torques for {self.n_joints} joints")
        out = None if self._encoder is None else self._encoder.frames(tau, torque_on)
        # (not built, or a torque the compiled encoder does not take: the reference raises)
        return self._command_frames_reference(tau, torque_on) if out is None else out

    def _command_frames_reference(self, tau: list, torque_on: bool) -> list[tuple[int, bytes]]:
        """command_frames' frames in Python: what the compiled encoder (OdriveEncoder) is held to."""
        out = []
        pack = _F.pack
        for fid, j, t in zip(self._torque_ids, self.joints, tau):
            if not math.isfinite(t):
                raise EncodeRangeError(f"joint {j.name}: torque {t!r} is not finite")
            out.append((fid, pack(j.torque_to_device(t) if torque_on else 0.0)))
        return out

    def keepalive_frames(self, now_s: float) -> list[tuple[int, bytes]]:
        """Set_Input_Torque(0) to every axis: feeds the watchdog, applies nothing."""
        return self.command_frames([0.0] * self.n_joints, False)

    def disable_frames(self) -> list[tuple[int, bytes]]:
        return [set_axis_state(j.command_id, AxisState.IDLE) for j in self.joints]

    def clear_fault_frames(self) -> list[tuple[int, bytes]]:
        return [clear_errors(j.command_id, j.variant) for j in self.joints]

    def bringup(self) -> tuple[Step, ...]:
        nodes = [j.command_id for j in self.joints]
        return (
            Step("heartbeat and encoder estimates from every axis", (), Until.PRESENT,
                 max(0.5, 3 * self.heartbeat_period_s)),
            Step("Clear_Errors", tuple(clear_errors(n, j.variant) for n, j in zip(nodes, self.joints))),
            Step("Set_Controller_Mode(TORQUE_CONTROL, PASSTHROUGH)", tuple(set_controller_mode(n) for n in nodes)),
            Step("Set_Input_Torque(0)", tuple(self.keepalive_frames(0.0))),
            # the watchdog runs from closed loop on: zero torque keeps it fed until the heartbeat says 8
            Step("Set_Axis_State(CLOSED_LOOP_CONTROL)",
                 tuple(set_axis_state(n, AxisState.CLOSED_LOOP_CONTROL) for n in nodes), Until.ENABLED,
                 max(1.0, 3 * self.heartbeat_period_s), keepalive=True),
        )

    def shutdown(self) -> tuple[Step, ...]:
        return (Step("Set_Input_Torque(0)", tuple(self.keepalive_frames(0.0))),
                Step("Set_Axis_State(IDLE)", tuple(self.disable_frames()), Until.DISABLED,
                     max(0.3, 3 * self.heartbeat_period_s), required=False, keepalive=True))

    # --- feedback -------------------------------------------------------------------------------
    def _state(self, i: int) -> DriveState:
        hb = self.axes[i].hb
        if hb is None:
            return DriveState.BOOT
        if hb.axis_error:
            return DriveState.FAULT
        return DriveState.ENABLED if hb.axis_state == AxisState.CLOSED_LOOP_CONTROL else DriveState.DISABLED

    def waiting_for(self, until: Until, since_s: float) -> list[str]:
        out = []
        for i, (j, a) in enumerate(zip(self.joints, self.axes)):
            if until is Until.PRESENT:
                # heard since the step began: frames queued on the socket before the bring-up (a
                # full receive buffer keeps the oldest, drops the newest) are no proof of presence
                ok = a.hb is not None and a.hb_t >= since_s and a.est_t >= since_s
            elif until is Until.ANSWERED:
                ok = a.hb_t >= since_s
            elif until is Until.ENABLED:
                ok = a.hb_t >= since_s and self._state(i) is DriveState.ENABLED
            elif until is Until.DISABLED:
                ok = a.hb_t >= since_s and self._state(i) is not DriveState.ENABLED
            else:
                ok = True
            if not ok:
                out.append(j.name)
        return out

    def begin_cycle(self, now_s: float) -> list[tuple[int, bytes]]:
        """Nothing to send: feedback streams in on the drives' schedule."""
        return []

    @property
    def complete(self) -> bool:
        """Nothing is waited for: the latest samples are used as they are."""
        return True

    def _reject(self, i: int, verdict: FrameVerdict) -> FrameVerdict:
        self._rejected += 1
        self._bad[i] = verdict
        return verdict

    def feed(self, frame_id: int, data: bytes, t_s: float) -> FrameVerdict | None:
        hit = self._by_id.get(frame_id)
        if hit is None:
            self._foreign += 1
            return None
        i, cmd = hit
        j, a = self.joints[i], self.axes[i]
        try:
            if cmd == Cmd.HEARTBEAT:
                a.hb, a.hb_t = decode_heartbeat(data, j.variant), t_s
                return FrameVerdict.OK
            x, y = decode_pair(data, cmd.name)
        except FrameLengthError:
            return self._reject(i, FrameVerdict.BAD_LENGTH)
        if not (math.isfinite(x) and math.isfinite(y)):
            return self._reject(i, FrameVerdict.BAD_VALUE)
        if cmd == Cmd.GET_ENCODER_ESTIMATES:
            self.q[i] = j.position_to_joint(x * TWO_PI)
            self.dq[i] = j.velocity_to_joint(y * TWO_PI)
            a.est_t = t_s
        elif cmd == Cmd.GET_TORQUES:  # (0.6; in 0.5 this ID is Get_ADC_Voltage: not read)
            if j.variant == "0.6":
                self.tau[i] = j.torque_to_joint(y)
        elif cmd == Cmd.GET_IQ:
            if j.variant == "0.5" and j.torque_constant_nm_per_a is not None:
                self.tau[i] = j.torque_to_joint(y * j.torque_constant_nm_per_a)
        elif cmd == Cmd.GET_TEMPERATURE and j.variant == "0.6":
            self.t_driver[i], self.t_motor[i] = x, y
        return FrameVerdict.OK

    def feeds(self) -> dict:
        """{ID: fn(data, t_s) -> FrameVerdict}: :meth:`feed` for each ID it reads, the encoder
        estimates (the frame of every cycle) made for their common case (8 bytes, finite values)
        with every constant bound; any other frame it hands to :meth:`feed`."""
        out = {}
        for fid, (i, cmd) in self._by_id.items():
            if cmd == Cmd.GET_ENCODER_ESTIMATES:
                out[fid] = self._estimates_feed(fid, i)
            else:
                out[fid] = (lambda fid: lambda data, t_s: self.feed(fid, data, t_s))(fid)
        return out

    def _estimates_feed(self, fid: int, i: int):
        """Axis ``i``'s estimates feed (feeds): compiled (drivers/_drives.c OdriveFeed) where built,
        else the Python feed_estimates it is held to (_estimates_feed_reference)."""
        if _drives is None:
            return self._estimates_feed_reference(fid, i)
        j = self.joints[i]
        return _drives.OdriveFeed(self.feed, i, fid, self.q, self.dq, self.axes[i],
                                  (j.direction, j.gear_ratio if j.reports == "motor" else 1.0, j.zero_offset_rad),
                                  TWO_PI, FrameVerdict.OK)

    def _estimates_feed_reference(self, fid: int, i: int):
        j, axis, slow = self.joints[i], self.axes[i], self.feed
        unpack, q, dq, two_pi, ok, inf = _FF.unpack, self.q, self.dq, TWO_PI, FrameVerdict.OK, math.inf
        d, g, z = j.direction, j.gear_ratio if j.reports == "motor" else 1.0, j.zero_offset_rad

        def feed_estimates(data, t_s):
            if len(data) != 8:
                return slow(fid, data, t_s)
            x, y = unpack(data)
            if not (-inf < x < inf and -inf < y < inf):
                return slow(fid, data, t_s)
            q[i] = d * (x * two_pi / g - z)  # (JointSpec's conversions written out: the same floats)
            dq[i] = d * (y * two_pi) / g
            axis.est_t = t_s
            return ok
        return feed_estimates

    def finish(self, now_s: float, views: bool = False) -> DriveReplies:
        """Judge each joint by age: its latest estimate within ``max_age_s`` and its latest
        heartbeat within ``heartbeat_timeout_s`` is fresh; else STALE (MISSING: never).
        ``views``: the arrays are this protocol's own, rewritten by the next frames (for a caller
        that copies them out at once, as the loop does)."""
        axes, timeout = self.axes, self.heartbeat_timeout_s
        ages = tuple([now_s - a.est_t for a in axes])
        # The common cycle: every axis in time, the verdicts of a good cycle (made once); else each
        # judged (_verdicts, the reference)
        fresh_t, status_t = self._good
        missing = 0
        for a, age, max_age in zip(axes, ages, self._max_ages):
            if a.est_t == -math.inf or a.hb is None or age > max_age or now_s - a.hb_t > timeout:
                fresh_t, status_t = self._verdicts(now_s)
                missing = fresh_t.count(False)
                break
        # The states and faults follow the heartbeats (a few a second): worked out when one changed
        hbs = [a.hb for a in axes]
        if hbs != self._hb_seen:
            self._hb_seen = hbs
            self._hb_said = self._heartbeats_say()
        states_t, faults_t, vendor_t = self._hb_said
        c = _same if views else np.copy
        # (tuple.__new__: a NamedTuple's own __new__ is a Python function, ~1 us a call)
        out = _new_tuple(DriveReplies, (c(self.q), c(self.dq), c(self.tau), c(self.t_motor), c(self.t_driver),
                                        states_t, faults_t, vendor_t, fresh_t, status_t, ages, self._rejected,
                                        missing, self._foreign))
        self._rejected = self._foreign = 0  # (counts since the last finish)
        self._bad = [None] * self.n_joints
        return out

    def _heartbeats_say(self) -> tuple[tuple, tuple, tuple]:
        """(states, faults, vendor codes) of the joints, from their latest heartbeats."""
        states, faults, vendor = [], [], []
        for i, (j, a) in enumerate(zip(self.joints, self.axes)):
            states.append(self._state(i))
            err = a.hb.axis_error if a.hb is not None else 0
            vendor.append(err)
            faults.append(fault_of(err, j.variant))
        return tuple(states), tuple(faults), tuple(vendor)

    def _verdicts(self, now_s: float) -> tuple[tuple, tuple]:
        """(fresh, status) of each joint, judged by age (finish)."""
        fresh, status = [], []
        for i, (j, a) in enumerate(zip(self.joints, self.axes)):
            age = now_s - a.est_t
            if a.est_t == -math.inf or a.hb is None:
                v = FrameVerdict.MISSING
            elif age > j.max_age_s or now_s - a.hb_t > self.heartbeat_timeout_s:
                v = FrameVerdict.STALE
            else:
                v = FrameVerdict.OK
            if v is not FrameVerdict.OK and self._bad[i] is not None and a.est_t == -math.inf:
                v = self._bad[i]
            fresh.append(v is FrameVerdict.OK)
            status.append(v)
        return tuple(fresh), tuple(status)

    # --- bus load -------------------------------------------------------------------------------
    def cycle_slots(self, rate_hz: float, torques_period_s: float | None = None) -> tuple[FrameSlot, ...]:
        """Per axis: Set_Input_Torque (4 B) every cycle, encoder estimates (8 B) every
        ``feedback_period_s``, a heartbeat (8 B) every ``heartbeat_period_s``; Get_Torques
        (8 B) every ``torques_period_s`` if given."""
        out = []
        for j in self.joints:
            n = j.command_id
            out.append(FrameSlot(arbitration_id(n, Cmd.SET_INPUT_TORQUE), f"{j.name} Set_Input_Torque", 4, 1.0))
            out.append(FrameSlot(arbitration_id(n, Cmd.GET_ENCODER_ESTIMATES), f"{j.name} Get_Encoder_Estimates",
                                 8, 1.0 / (rate_hz * j.feedback_period_s)))
            if torques_period_s:
                out.append(FrameSlot(arbitration_id(n, Cmd.GET_TORQUES), f"{j.name} Get_Torques", 8,
                                     1.0 / (rate_hz * torques_period_s)))
            out.append(FrameSlot(arbitration_id(n, Cmd.HEARTBEAT), f"{j.name} Heartbeat", 8,
                                 1.0 / (rate_hz * self.heartbeat_period_s), cyclic=False))
        return tuple(out)


def odrive_slots(n_joints: int, rate_hz: float, feedback_period_s: float = 0.001,
                 heartbeat_period_s: float = 0.1, torques_period_s: float | None = None) -> tuple[FrameSlot, ...]:
    """The cycle of ``n_joints`` ODrive axes (node ids 0..n-1) on one bus, without a config."""
    joints = [JointSpec(f"J{k + 1}", "can", "odrive", "0.6", k, reports="motor",
                        feedback_period_s=feedback_period_s) for k in range(n_joints)]
    return OdriveProtocol(joints, heartbeat_period_s).cycle_slots(rate_hz, torques_period_s)
