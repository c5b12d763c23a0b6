"""Simulated moteus servos on one CAN FD bus: frames in, frames out, device timing.

What it models (PROTOCOLS.md §3.4), each servo as its firmware behaves on the register protocol:

- frames addressed to it (``dest`` in the low byte); write sub-frames applied, the mode first;
  read sub-frames answered with reply sub-frames in the resolutions asked, padded to the FD
  length with 0x50, only when the ID's reply bit 0x8000 is set, on ``servo << 8 | source``;
  the reply holds the registers after the frame's writes (the mode it now has, the command's
  torque);
- modes: stopped (0, no torque; also clears a fault and the timeout), position (10) with
  ``tau = kp kp_scale (p_cmd - p) + kd kd_scale (v_cmd - v) + ff`` (a position or velocity
  not sent, or NaN: the present one, so its term is zero; kp_scale and kd_scale default to 1
  when not sent, as the firmware's do), saturated at ``max_torque_nm`` and the command's
  maximum torque; fault (1) with a fault code (:meth:`inject_fault`; torque off);
- the watchdog: in position mode, no command for the joint's ``timeout_s``
  (``servo.default_timeout_s``) and the servo latches mode 11 (timeout): it damps the joint
  (``timeout_damping``, within ``timeout_max_torque_nm``) and ignores position commands until a
  stop; a position command in mode 11 leaves it in 11;
- registers it does not know are answered with a read error sub-frame (0x31).

Not modelled: calibration and precharge (2..4), current, voltage-FOC, stay-within, brake
modes, the trajectory limiter, position bounds, diagnostics streams, the bit timing.
"""
from __future__ import annotations

import math
import time
from typing import Callable, Sequence

from drivers import moteus_fd as mf
from drivers.joints import JointSpec
from hil.errors import ProtocolError
from sim_target.twin_arm import TwinArm

TWO_PI = 2.0 * math.pi


class _Servo:
    def __init__(self, joint: JointSpec, index: int):
        self.joint = joint
        self.index = index
        self.mode = mf.Mode.STOPPED
        self.fault = 0
        self.cmd = {}  # register -> value in its unit, of the last position command
        self.last_cmd_t = 0.0


class MoteusServos:
    """The moteus servos of one bus, driving ``arm``'s joints ``indices`` (one per joint spec).

    kp, kd: ``servo.pid_position`` gains [N m/rev, N m s/rev] (the scales multiply them)."""

    def __init__(self, joints: Sequence[JointSpec], arm: TwinArm, indices: Sequence[int],
                 clock: Callable[[], float] = time.monotonic, max_torque_nm: float = 5.0, kp: float = 0.0,
                 kd: float = 0.0, timeout_damping: float = 0.5, timeout_max_torque_nm: float = 0.5,
                 voltage_v: float = 24.0, temperature_c: float = 30.0):
        self.servos = [_Servo(j, k) for j, k in zip(joints, indices, strict=True)]
        self.arm = arm
        self.clock = clock
        self.max_torque_nm, self.kp, self.kd = max_torque_nm, kp, kd
        self.timeout_damping, self.timeout_max_torque_nm = timeout_damping, timeout_max_torque_nm
        self.voltage_v, self.temperature_c = voltage_v, temperature_c
        self._by_id = {s.joint.command_id: s for s in self.servos}
        self._by_index = {s.index: s for s in self.servos}
        self.silent: set[int] = set()
        start = clock()
        for s in self.servos:
            s.last_cmd_t = start
        arm.attach(self, list(indices))

    # --- the arm's side -------------------------------------------------------------------------
    def _output(self, s: _Servo, q, dq) -> tuple[float, float]:
        """Position [rev], velocity [rev/s] at the output."""
        j = s.joint
        return j.position_to_device(q[s.index]) / TWO_PI, j.velocity_to_device(dq[s.index]) / TWO_PI

    def _torque(self, s: _Servo, q, dq) -> float:
        p, v = self._output(s, q, dq)
        if s.mode == mf.Mode.TIMEOUT:
            t = -self.timeout_damping * v
            return min(max(t, -self.timeout_max_torque_nm), self.timeout_max_torque_nm)
        if s.mode != mf.Mode.POSITION:
            return 0.0
        c = s.cmd
        p_cmd, v_cmd = c.get(mf.Register.COMMAND_POSITION, math.nan), c.get(mf.Register.COMMAND_VELOCITY, 0.0)
        kp_s, kd_s = c.get(mf.Register.COMMAND_KP_SCALE, 1.0), c.get(mf.Register.COMMAND_KD_SCALE, 1.0)
        ff = c.get(mf.Register.COMMAND_FEEDFORWARD_TORQUE, 0.0)
        p_cmd = p if not math.isfinite(p_cmd) else p_cmd
        v_cmd = v if not math.isfinite(v_cmd) else v_cmd
        t = self.kp * kp_s * (p_cmd - p) + self.kd * kd_s * (v_cmd - v) + (ff if math.isfinite(ff) else 0.0)
        lim = self.max_torque_nm
        mt = c.get(mf.Register.COMMAND_MAXIMUM_TORQUE, math.nan)
        if math.isfinite(mt):
            lim = min(lim, abs(mt))
        return min(max(t, -lim), lim)

    def joint_torques(self, q, dq, out) -> None:
        for s in self.servos:
            out[s.index] += s.joint.torque_to_joint(self._torque(s, q, dq))

    def held(self, k: int) -> bool:
        return self._by_index[k].mode not in (mf.Mode.POSITION, mf.Mode.TIMEOUT)

    # --- time -----------------------------------------------------------------------------------
    def tick(self) -> list[tuple[int, bytes]]:
        """Advance to the clock and run the watchdogs. moteus never sends on its own: []."""
        now = self.clock()
        self.arm.advance_to(now)
        for s in self.servos:
            tmo = s.joint.timeout_s
            if s.mode == mf.Mode.POSITION and tmo > 0 and now - s.last_cmd_t > tmo:
                s.mode = mf.Mode.TIMEOUT
        return []

    def inject_fault(self, k: int, code: int) -> None:
        """Servo ``k`` (0-based on this bus) faults (mode 1) with fault ``code`` (e.g. 38)."""
        s = self.servos[k]
        s.mode, s.fault = mf.Mode.FAULT, code

    # --- frames ---------------------------------------------------------------------------------
    def handle(self, frame_id: int, data: bytes) -> list[tuple[int, bytes]]:
        """One frame from the host; its reply if it asked one."""
        self.tick()
        s = self._by_id.get(frame_id & 0x7F)
        if s is None or frame_id > 0x1FFFFFFF:
            return []
        try:
            writes, _, reads, _ = mf.parse_subframes(bytes(data))
        except ProtocolError:
            return []  # the firmware drops a frame it cannot parse
        now = self.clock()
        self._apply(s, writes, now)
        if not frame_id & mf.REPLY_REQUESTED or not reads or self.servos.index(s) in self.silent:
            return []
        return [(mf.reply_id(s.joint.command_id, (frame_id >> 8) & 0x7F), self._reply(s, reads))]

    def _apply(self, s: _Servo, writes: dict, now: float) -> None:
        if mf.Register.MODE not in writes:
            return
        mode = int(writes[mf.Register.MODE][1])
        if mode == mf.Mode.STOPPED:
            s.mode, s.fault, s.cmd = mf.Mode.STOPPED, 0, {}
        elif mode == mf.Mode.POSITION:
            if s.mode in (mf.Mode.FAULT, mf.Mode.TIMEOUT):
                return  # only a stop leaves them
            s.mode = mf.Mode.POSITION
            s.cmd = {r: mf.scaled(r, typ, raw) for r, (typ, raw) in writes.items() if r != mf.Register.MODE}
            s.last_cmd_t = now

    def _reply(self, s: _Servo, reads: list[tuple[int, int]]) -> bytes:
        p, v = self._output(s, self.arm.q, self.arm.dq)
        values = {mf.Register.MODE: float(s.mode), mf.Register.POSITION: p, mf.Register.VELOCITY: v,
                  mf.Register.TORQUE: self._torque(s, self.arm.q, self.arm.dq), mf.Register.VOLTAGE: self.voltage_v,
                  mf.Register.TEMPERATURE: self.temperature_c, mf.Register.FAULT: float(s.fault)}
        out = bytearray()
        k = 0
        while k < len(reads):  # consecutive registers of one resolution: one reply sub-frame
            reg, typ = reads[k]
            n = 1
            while k + n < len(reads) and reads[k + n] == (reg + n, typ) and reg + n in values:
                n += 1
            if reg not in values:
                out += bytes((0x31,)) + mf.varuint(reg) + mf.varuint(1)
                k += 1
                continue
            out += bytes((0x20 | typ << 2 | n,)) if n <= 3 else bytes((0x20 | typ << 2, n))
            out += mf.varuint(reg)
            for r in range(reg, reg + n):
                out += mf.encode_value(r, typ, values[r])
            k += n
        return mf.pad(bytes(out))
