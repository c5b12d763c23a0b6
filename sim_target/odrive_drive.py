"""Simulated ODrive axes (CANSimple, fw 0.6 or 0.5) on one bus: frames in, frames out, device timing.

What it models (PROTOCOLS.md §2.3):

- feedback streamed on the axis's own schedule, never as an answer: a Heartbeat every
  ``heartbeat_period_s`` and Get_Encoder_Estimates every joint's ``feedback_period_s`` (and
  Get_Torques every ``torques_period_s`` if set, fw 0.6), each axis with its own phase;
  :meth:`tick` returns every frame that fell due since the last call, each with its time;
- the axis state machine: IDLE at power-on; Set_Axis_State(CLOSED_LOOP_CONTROL) enters closed
  loop unless an error is active (then it stays IDLE, procedure result INVALID_STATE); IDLE on
  request, on Estop (ESTOP_REQUESTED) and on the watchdog;
- torque only in closed loop with control mode TORQUE_CONTROL: Set_Input_Torque [N m at the
  motor] applied as it is (PASSTHROUGH), saturated at ``torque_limit_nm``;
- the watchdog, if the joint's ``timeout_s`` > 0: no Set_Input_Torque for that long in closed
  loop and the axis goes IDLE with WATCHDOG_TIMER_EXPIRED (0.6: 0x1000000; 0.5: 0x800), latched
  until Clear_Errors;
- frames shorter than their payload are ignored (longer are accepted, as the firmware does);
- :meth:`inject_error` sets error bits (the axis goes IDLE), :attr:`silent` axes send nothing.

Not modelled: calibration, the velocity limit that torque mode applies by default
(``enable_torque_mode_vel_limit``), RTR requests, SDO parameter access, the bit rate.
"""
from __future__ import annotations

import math
import time
from typing import Callable, Sequence

from drivers import odrive as od
from drivers.joints import JointSpec
from sim_target.twin_arm import TwinArm

_WATCHDOG = {"0.6": int(od.OdriveError.WATCHDOG_TIMER_EXPIRED), "0.5": int(od.AxisError05.WATCHDOG_TIMER_EXPIRED)}
_ESTOP = {"0.6": int(od.OdriveError.ESTOP_REQUESTED), "0.5": int(od.AxisError05.ESTOP_REQUESTED)}


class _Axis:
    def __init__(self, joint: JointSpec, index: int, phase_s: float):
        self.joint = joint
        self.index = index
        self.state = od.AxisState.IDLE
        self.control_mode = od.ControlMode.VOLTAGE_CONTROL  # until Set_Controller_Mode
        self.input_mode = od.InputMode.INACTIVE
        self.input_torque = 0.0
        self.axis_error = 0
        self.procedure_result = od.ProcedureResult.SUCCESS
        self.last_feed_t = 0.0
        self.next_hb = phase_s
        self.next_est = phase_s
        self.next_torques = phase_s


class OdriveAxes:
    """The ODrive axes of one bus, driving ``arm``'s joints ``indices``."""

    def __init__(self, joints: Sequence[JointSpec], arm: TwinArm, indices: Sequence[int],
                 clock: Callable[[], float] = time.monotonic, heartbeat_period_s: float = 0.1,
                 torques_period_s: float | None = None, torque_limit_nm: float = 10.0,
                 phases_s: Sequence[float] | None = None):
        phases = list(phases_s) if phases_s is not None else [0.0] * len(joints)
        self.axes = [_Axis(j, k, ph) for j, k, ph in zip(joints, indices, phases, strict=True)]
        self.arm = arm
        self.clock = clock
        self.heartbeat_period_s = heartbeat_period_s
        self.torques_period_s = torques_period_s
        self.torque_limit_nm = torque_limit_nm
        self.silent: set[int] = set()
        self._by_id = {}
        for a in self.axes:
            for cmd in od.Cmd:
                self._by_id[od.arbitration_id(a.joint.command_id, cmd)] = (a, cmd)
        self._by_index = {a.index: a for a in self.axes}
        start = clock()
        for a in self.axes:
            a.last_feed_t = start
            a.next_hb += start
            a.next_est += start
            a.next_torques += start
        arm.attach(self, list(indices))

    # --- the arm's side -------------------------------------------------------------------------
    def _motor_torque(self, a: _Axis) -> float:
        if a.state != od.AxisState.CLOSED_LOOP_CONTROL or a.control_mode != od.ControlMode.TORQUE_CONTROL:
            return 0.0
        return min(max(a.input_torque, -self.torque_limit_nm), self.torque_limit_nm)

    def joint_torques(self, q, dq, out) -> None:
        for a in self.axes:
            out[a.index] += a.joint.torque_to_joint(self._motor_torque(a))

    def held(self, k: int) -> bool:
        return self._by_index[k].state != od.AxisState.CLOSED_LOOP_CONTROL

    # --- time -----------------------------------------------------------------------------------
    def _to(self, a: _Axis, t: float) -> None:
        """The watchdog up to time t, and the arm."""
        self.arm.advance_to(t)
        tmo = a.joint.timeout_s
        if tmo > 0 and a.state == od.AxisState.CLOSED_LOOP_CONTROL and t - a.last_feed_t > tmo:
            a.axis_error |= _WATCHDOG[a.joint.variant]
            a.state = od.AxisState.IDLE

    def tick(self) -> list[tuple[int, bytes, float]]:
        """Every frame that fell due up to the clock, in time order: (id, data, time [s])."""
        now = self.clock()
        due = []
        for a in self.axes:
            periods = [("hb", self.heartbeat_period_s), ("est", a.joint.feedback_period_s)]
            if self.torques_period_s and a.joint.variant == "0.6":
                periods.append(("torques", self.torques_period_s))
            for what, period in periods:
                attr = f"next_{what}"
                while getattr(a, attr) <= now + 1e-12:
                    due.append((getattr(a, attr), what, a))
                    setattr(a, attr, getattr(a, attr) + period)
        due.sort(key=lambda d: d[0])
        out = []
        for t, what, a in due:
            self._to(a, t)
            if self.axes.index(a) in self.silent:
                continue
            out.append((*self._frame(a, what), t))
        self.arm.advance_to(now)
        for a in self.axes:
            self._to(a, now)
        return out

    def _frame(self, a: _Axis, what: str) -> tuple[int, bytes]:
        j, node = a.joint, a.joint.command_id
        if what == "hb":
            hb = od.Heartbeat(a.axis_error, int(a.state), int(a.procedure_result) if j.variant == "0.6" else 0,
                              False)
            return od.arbitration_id(node, od.Cmd.HEARTBEAT), od.encode_heartbeat(hb, j.variant)
        if what == "est":
            p = j.position_to_device(self.arm.q[a.index]) / od.TWO_PI
            v = j.velocity_to_device(self.arm.dq[a.index]) / od.TWO_PI
            return od.arbitration_id(node, od.Cmd.GET_ENCODER_ESTIMATES), od.encode_pair(p, v)
        t = self._motor_torque(a)
        return od.arbitration_id(node, od.Cmd.GET_TORQUES), od.encode_pair(a.input_torque, t)

    # --- frames from the host -------------------------------------------------------------------
    def handle(self, frame_id: int, data: bytes) -> list[tuple[int, bytes, float]]:
        """One frame from the host. An ODrive does not answer these: what returns is what fell
        due meanwhile (:meth:`tick`)."""
        out = self.tick()
        hit = self._by_id.get(frame_id)
        if hit is None:
            return out
        a, cmd = hit
        now = self.clock()
        v = a.joint.variant
        if cmd == od.Cmd.SET_INPUT_TORQUE and len(data) >= 4:
            t = od._F.unpack_from(data)[0]
            if math.isfinite(t):
                a.input_torque = t
                a.last_feed_t = now
        elif cmd == od.Cmd.SET_CONTROLLER_MODE and len(data) >= 8:
            a.control_mode, a.input_mode = od._II.unpack_from(data)
        elif cmd == od.Cmd.SET_AXIS_STATE and len(data) >= 4:
            requested = od._I.unpack_from(data)[0]
            if requested == od.AxisState.CLOSED_LOOP_CONTROL:
                if a.axis_error:
                    a.procedure_result = od.ProcedureResult.INVALID_STATE
                else:
                    a.state, a.last_feed_t = od.AxisState.CLOSED_LOOP_CONTROL, now
                    a.procedure_result = od.ProcedureResult.SUCCESS
            elif requested == od.AxisState.IDLE:
                a.state = od.AxisState.IDLE
        elif cmd == od.Cmd.CLEAR_ERRORS and len(data) >= (1 if v == "0.6" else 0):
            a.axis_error = 0
            a.procedure_result = od.ProcedureResult.SUCCESS
        elif cmd == od.Cmd.ESTOP:
            a.axis_error |= _ESTOP[v]
            a.state = od.AxisState.IDLE
        return out

    def inject_error(self, k: int, bits: int) -> None:
        """Axis ``k`` (0-based on this bus) reports ``bits`` and drops to IDLE."""
        a = self.axes[k]
        a.axis_error |= bits
        a.state = od.AxisState.IDLE
