"""Simulated MIT-mode motors (Katz, AK, DaMiao) on one bus: frames in, frames out, device timing.

What it models (PROTOCOLS.md §1.6), each motor as its firmware behaves:

- one reply per received frame addressed to it, special frames included, and nothing else:
  no command, no feedback; the reply is built **before** the frame is applied, so it holds the
  state from before the command (Katz ``stm32f4xx_it.c``). DaMiao answers a special frame with
  its state after it (its ERR nibble says enabled at once; the vendor does not document the
  order, and DaMiao hosts wait for that answer);
- MIT frames ignored until enabled (FC); FD removes torque; FE makes the present position zero
  (AK motors then stay silent for ``ak_zero_silence_s``, about a second); FB (DaMiao) clears a
  latched fault;
- the control law ``tau = kp (p_des - p) + kd (v_des - v) + t_ff`` of the decoded (quantised,
  clamped) command, evaluated as the arm moves, saturated at ±T_MAX;
- the timeout, per vendor: ``timeout_s`` without a command and Katz and AK zero their gains
  (limp, still enabled); DaMiao latches ERR 0xD (CommLoss), torque off, until FB or FC;
- error codes and temperatures: :meth:`inject_fault` (AK byte 7, DaMiao ERR nibble; torque
  off while set), :attr:`temperature_motor`, :attr:`temperature_driver`;
- DaMiao registers on 0x7FF: CTRL_MODE, PMAX, VMAX, TMAX, TIMEOUT read back.

Not modelled: bus arbitration and lost replies on a shared master id (Katz does not retransmit),
Katz's t_ff low-pass, multi-turn wrap of the reported position beyond ±P_MAX, the AK V3 layout.
"""
from __future__ import annotations

import math
import time
from typing import Callable, Sequence

from drivers import mit
from drivers.joints import JointSpec
from sim_target.twin_arm import TwinArm


class _Motor:
    def __init__(self, joint: JointSpec, index: int):
        self.joint = joint
        self.index = index  # the arm's joint
        self.ranges = joint.ranges
        self.enabled = False
        self.cmd = (0.0, 0.0, 0.0, 0.0, 0.0)  # p_des, v_des, kp, kd, t_ff as the firmware read them
        self.last_cmd_t = 0.0
        self.error = 0  # AK code / DaMiao fault nibble (>= 8), 0 none
        self.latched = False  # DaMiao CommLoss
        self.limp = False  # Katz/AK timeout: gains zeroed
        self.zero_offset = 0.0  # device position made zero by FE [rad]
        self.silent_until = -math.inf
        self.ctrl_mode = mit.CTRL_MODE_MIT


class MitMotors:
    """The MIT motors of one bus, driving ``arm``'s joints ``indices`` (one per joint spec).

    clock: the device time [s] (monotonic by default; tests pass a simulated one).
    """

    def __init__(self, joints: Sequence[JointSpec], arm: TwinArm, indices: Sequence[int],
                 clock: Callable[[], float] = time.monotonic, ak_zero_silence_s: float = 1.2,
                 temperature_motor: float = 30.0, temperature_driver: float = 35.0):
        self.motors = [_Motor(j, k) for j, k in zip(joints, indices, strict=True)]
        self.arm = arm
        self.clock = clock
        self.ak_zero_silence_s = ak_zero_silence_s
        self.temperature_motor = [temperature_motor] * len(self.motors)
        self.temperature_driver = [temperature_driver] * len(self.motors)
        self._by_cmd_id = {m.joint.command_id: m for m in self.motors}
        self._by_index = {m.index: m for m in self.motors}
        self.frames_in = self.frames_out = 0
        self.silent: set[int] = set()  # motor positions (0-based in this bus) that never answer
        self._ticked_at = None
        arm.attach(self, list(indices))

    # --- the arm's side -------------------------------------------------------------------------
    def _device_state(self, m: _Motor, q, dq) -> tuple[float, float]:
        j = m.joint
        return j.position_to_device(q[m.index]) - m.zero_offset, j.velocity_to_device(dq[m.index])

    def _device_torque(self, m: _Motor, q, dq) -> float:
        if not m.enabled or m.latched or m.error:
            return 0.0
        p_des, v_des, kp, kd, t_ff = m.cmd
        if m.limp:
            kp = kd = t_ff = 0.0
        p, v = self._device_state(m, q, dq)
        t = kp * (p_des - p) + kd * (v_des - v) + t_ff
        return min(max(t, -m.ranges.t_max), m.ranges.t_max)

    def joint_torques(self, q, dq, out) -> None:
        for m in self.motors:
            out[m.index] += m.joint.torque_to_joint(self._device_torque(m, q, dq))

    def held(self, k: int) -> bool:
        m = self._by_index[k]
        return not m.enabled or m.latched

    # --- frames ---------------------------------------------------------------------------------
    def tick(self) -> list[tuple[int, bytes]]:
        """Advance to the clock and run the timeouts. An MIT motor never sends on its own: []."""
        now = self.clock()
        if now == self._ticked_at:  # (a cycle's frames come at one lockstep time: once is enough)
            return []
        self._ticked_at = now
        self.arm.advance_to(now)
        for m in self.motors:
            tmo = m.joint.timeout_s
            if m.enabled and tmo > 0 and not m.latched and now - m.last_cmd_t > tmo:
                if m.joint.variant == "damiao":
                    m.latched = True
                else:
                    m.limp = True
        return []

    def handle(self, frame_id: int, data: bytes) -> list[tuple[int, bytes]]:
        """One frame from the host; the replies (at most one per motor addressed)."""
        self.tick()
        self.frames_in += 1
        if frame_id == mit.DAMIAO_REGISTER_ID:
            return self._register(data)
        m = self._by_cmd_id.get(frame_id)
        if m is None or len(data) != 8:
            return []
        now = self.clock()
        special = mit.SPECIAL_FRAMES.get(bytes(data))
        damiao = m.joint.variant == "damiao"
        if not damiao:  # reply first: the state before this frame takes effect
            reply = self._reply(m)
            self._apply(m, data, special, now)
        else:
            if special is None:
                reply = self._reply(m)
                self._apply(m, data, special, now)
            else:
                self._apply(m, data, special, now)
                reply = self._reply(m)
        if reply is None or self.motors.index(m) in self.silent or now < m.silent_until:
            return []
        if special == "set_zero" and m.joint.variant == "ak":
            m.silent_until = now + self.ak_zero_silence_s
        self.frames_out += 1
        return [reply]

    def _apply(self, m: _Motor, data: bytes, special: str | None, now: float) -> None:
        if special == "enable":
            m.enabled, m.limp, m.latched, m.last_cmd_t = True, False, False, now
        elif special == "disable":
            m.enabled, m.limp = False, False
        elif special == "set_zero":
            p, _ = self._device_state(m, self.arm.q, self.arm.dq)
            m.zero_offset += p
        elif special == "clear_error":
            if m.joint.variant == "damiao":
                m.latched, m.error, m.enabled = False, 0, False
        elif m.enabled and not m.latched:
            m.cmd = mit.unpack_command(m.ranges, data)
            m.last_cmd_t, m.limp = now, False

    def _reply(self, m: _Motor) -> tuple[int, bytes]:
        j, k = m.joint, self.motors.index(m)
        p, v = self._device_state(m, self.arm.q, self.arm.dq)
        t = self._device_torque(m, self.arm.q, self.arm.dq)
        if j.variant == "damiao":
            idle = mit.DAMIAO_ENABLED if m.enabled else mit.DAMIAO_DISABLED
            err = 0xD if m.latched else m.error if m.error else idle
            data = mit.pack_reply("damiao", m.ranges, j.command_id, p, v, t, self.temperature_motor[k],
                                  self.temperature_driver[k], err)
        else:
            data = mit.pack_reply(j.variant, m.ranges, j.command_id, p, v, t, self.temperature_motor[k], 0, m.error)
        return j.reply_id, data

    def _register(self, data: bytes) -> list[tuple[int, bytes]]:
        if len(data) != 8:
            return []
        can_id = data[0] | (data[1] << 8)
        m = self._by_cmd_id.get(can_id)
        if m is None or m.joint.variant != "damiao" or data[2] != mit.REG_READ:
            return []
        values = {mit.RID_CTRL_MODE: m.ctrl_mode, mit.RID_PMAX: m.ranges.p_max, mit.RID_VMAX: m.ranges.v_max,
                  mit.RID_TMAX: m.ranges.t_max, mit.RID_TIMEOUT: round(m.joint.timeout_s / 50e-6)}
        rid = data[3]
        if rid not in values:
            return []
        self.frames_out += 1
        return [(m.joint.reply_id, mit.register_reply(can_id, rid, values[rid]))]

    # --- fault injection ------------------------------------------------------------------------
    def inject_fault(self, k: int, code: int) -> None:
        """Motor ``k`` (0-based on this bus) reports ``code`` (AK: 1..6; DaMiao: 0x8..0xE) and
        applies no torque until it is cleared (0)."""
        self.motors[k].error = code
