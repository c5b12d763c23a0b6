"""The simulated drives of an arm configured by ``[[joint]]`` tables, behind its buses.

One :class:`~sim_target.twin_arm.TwinArm` holds the plant (the same :class:`Plant`, wall,
pulses and friction as :class:`~sim_target.target.SimTarget`); each (bus, protocol) group of
joints gets its device twin (:class:`~sim_target.mit_drive.MitMotors`,
:class:`~sim_target.odrive_drive.OdriveAxes`) on that bus's far end. :meth:`serve` is the
devices' turn: every frame the controller sent since the last turn goes to its twin, and what
the twins answer or stream goes back on the same bus.

Clock: ``lockstep`` (the embedded default, deterministic): the devices' time is a count of
periods, advanced one period a turn (``serve(advance=True)``, at the start of each of the
loop's cycles), so a turn first steps the plant to the new time under the torques applied so
far, then handles the frames. An MIT motor so answers cycle k's commands with its state at
t_{k+1}, before it applies them: the controller reads that state in cycle k+1 and its
torques act from t_{k+1} on, one period after the state they were computed from (the real
command-reply timing, and the one-cycle delay ``control.rendering`` validates gains for).
``realtime``: the devices' time is the monotonic clock (``hil sim --protocol``).
"""
from __future__ import annotations

import time
from typing import Callable, Sequence

import can
import numpy as np

from control.model import RobotModel
from drivers.fast_bus import fast_bus
from drivers.frame import frames_of
from drivers.joints import JointSpec, by_bus
from sim_target.plant import Plant
from sim_target.target import SimSpec
from sim_target.twin_arm import TwinArm


_KIND_OF = {"MitMotors": "mit", "OdriveAxes": "odrive", "Cia402Drives": "cia402", "MoteusServos": "moteus",
            "RftTwin": "rft"}


class DriveTwins:
    """The arm's device twins (module doc). ``buses``: the device end of each channel, by
    channel name. ``torque_limits_nm``: each joint's torque the drive applies at most, at the
    joint [N m] (ODrive's current limit; MIT motors saturate at their T_MAX)."""

    def __init__(self, model: RobotModel, joints: Sequence[JointSpec], q0, spec: SimSpec, period_s: float,
                 buses: dict[str, can.BusABC], torque_limits_nm: Sequence[float], clock: str = "lockstep",
                 ft=None, gravity=(0.0, 0.0, -9.81)):
        """ft: the arm's ``[ft]`` (hil.config.FtConfig) with a sensor: its twin
        (sim_target.rft_sensor.RftTwin) on its channel, reading the plant's contact force at the
        flange in its own axes (and the tool's weight), as mounted."""
        from sim_target.mit_drive import MitMotors
        from sim_target.odrive_drive import OdriveAxes

        if clock not in ("lockstep", "realtime"):
            raise ValueError(f"clock must be 'lockstep' or 'realtime', got {clock!r}")
        self.period_s = period_s
        self.plant = Plant(model, q0, spec.wall, spec.substeps, spec.friction, spec.payload_kg, spec.pulses,
                           spec.integrator)
        self._periods = 0
        self._t0 = time.monotonic()
        self._clock: Callable[[], float] = self._lockstep_t if clock == "lockstep" else self._realtime_t
        self.arm = TwinArm(self.plant, dt_s=period_s if clock == "lockstep" else period_s / 2, brakes=spec.brakes)
        index = {id(j): k for k, j in enumerate(joints)}
        self.twins: list[tuple[str, object]] = []
        for (channel, kind), specs in by_bus(joints).items():
            ks = [index[id(j)] for j in specs]
            if kind == "mit":
                twin = MitMotors(specs, self.arm, ks, clock=self._clock)
            elif kind == "moteus":
                from sim_target.moteus_drive import MoteusServos

                twin = MoteusServos(specs, self.arm, ks, clock=self._clock,
                                    max_torque_nm=max(torque_limits_nm[k] for k in ks))
            elif kind == "cia402":
                from sim_target.cia402_drive import Cia402Drives

                twin = Cia402Drives(specs, self.arm, ks, clock=self._clock)
            elif kind == "odrive":
                g = [j.gear_ratio if j.reports == "motor" else 1.0 for j in specs]
                limit = max(torque_limits_nm[k] / gk for k, gk in zip(ks, g))
                twin = OdriveAxes(specs, self.arm, ks, clock=self._clock, torque_limit_nm=limit)
            else:
                raise ValueError(f"no simulated {kind} drive")
            self.twins.append((channel, twin))
        self.ft_twin = None
        if ft is not None and str(ft.device) != "none":
            self.ft_twin = self._ft_twin(ft, gravity)
            self.twins.append((ft.channel, self.ft_twin))
        self.buses = dict(buses)
        missing = sorted({c for c, _ in self.twins} - set(self.buses))
        if missing:
            raise ValueError(f"no device-side bus for channel(s) {missing}")
        self._drain = {c: fast_bus(b).drain for c, b in self.buses.items()}
        self._by_channel: dict[str, list] = {}
        for channel, twin in self.twins:
            self._by_channel.setdefault(channel, []).append(twin)
        self.frames_in = self.frames_out = 0

    def _ft_twin(self, ft, gravity):
        """The sensor's twin: the wall's (and the pulses') force on the end-point, which is the
        flange, in the sensor's axes, with the moment it has about the sensor's origin, plus the
        tool's weight as the sensor feels it (drivers.ft_device.tool_gravity)."""
        from drivers.ft_device import mounting, tool_gravity, tool_load
        from sim_target.rft_sensor import RftTwin

        mount, tool = mounting(ft.mount_rotation, ft.mount_offset_m), tool_load(ft.tool_mass_kg, ft.tool_com_m)
        plant, arm_model = self.plant, self.plant.arm

        def load(_t: float) -> np.ndarray:
            r_bf = arm_model.tip_rotation(plant.q)
            r_bs = r_bf @ mount.rotation
            f = np.asarray(plant.last_contact_force, dtype=float)
            moment = np.cross(-(r_bf @ mount.offset_m), f)  # about the sensor's origin
            return np.concatenate((r_bs.T @ f, r_bs.T @ moment)) + tool_gravity(r_bf, mount, tool, gravity)
        return RftTwin(load, clock=self._clock, rx_id=ft.rx_id, tx_id1=ft.tx_id1, tx_id2=ft.tx_id2)

    def _lockstep_t(self) -> float:
        return self._periods * self.period_s

    def _realtime_t(self) -> float:
        return time.monotonic() - self._t0

    @property
    def t(self) -> float:
        """The devices' time [s]."""
        return self._clock()

    def serve(self, advance: bool = True) -> int:
        """The devices' turn (module doc): lockstep, one period on first (``advance``); every
        frame waiting on each bus to its twin; the answers and what fell due sent back, a batch
        per bus. Returns the frames sent."""
        if advance:
            self._periods += 1
        sent = 0
        for channel, twins in self._by_channel.items():
            out: list = []
            for msg in self._drain[channel]():
                if msg.is_error_frame:
                    continue
                self.frames_in += 1
                for twin in twins:
                    out += twin.handle(msg.arbitration_id, bytes(msg.data))
            for twin in twins:
                out += twin.tick()
            if out:
                frames = [(f[0], f[1]) for f in out]
                self.buses[channel].send_many(frames_of(frames))
                sent += len(frames)
        self.frames_out += sent
        return sent

    def twin_of(self, channel: str, kind: str):
        """The twin of the ``kind`` ("mit", "odrive", "cia402", "rft") device(s) on ``channel``."""
        for c, twin in self.twins:
            if c == channel and _KIND_OF.get(type(twin).__name__) == kind:
                return twin
        raise KeyError(f"no {kind} twin on {channel}")

    @property
    def q(self) -> np.ndarray:
        return self.plant.q

    # --- served behind real buses (sim_target.drive_server: hil sim --protocol mit|odrive) ------
    def handle(self, channel: str, frame_id: int, data: bytes) -> list[tuple[int, bytes]]:
        """One frame from the controller on ``channel`` to its twins: what they answer, and
        what fell due meanwhile (ODrive's streams), as (id, data)."""
        self.frames_in += 1
        out: list = []
        for twin in self._by_channel.get(channel, ()):
            out += twin.handle(frame_id, data)
        return [(f[0], f[1]) for f in out]

    def tick(self, channel: str) -> list[tuple[int, bytes]]:
        """The twins of ``channel`` brought to the devices' time: their timeouts, and what fell
        due (ODrive's heartbeats and estimates), as (id, data)."""
        out: list = []
        for twin in self._by_channel.get(channel, ()):
            out += twin.tick()
        return [(f[0], f[1]) for f in out]

    def next_event_s(self) -> float | None:
        """The devices' time [s] of the next thing a twin does on its own: an ODrive frame due, or
        a drive's command timeout expiring (MIT limp or CommLoss, the ODrive watchdog); None
        when nothing is due until a frame comes."""
        from sim_target.mit_drive import MitMotors

        times = []
        for _channel, twin in self.twins:
            if isinstance(twin, MitMotors):
                times += [m.last_cmd_t + m.joint.timeout_s for m in twin.motors
                          if m.enabled and not m.limp and not m.latched and m.joint.timeout_s > 0]
                continue
            for a in twin.axes:
                times += [a.next_hb, a.next_est]
                if twin.torques_period_s and a.joint.variant == "0.6":
                    times.append(a.next_torques)
                if a.joint.timeout_s > 0 and int(a.state) == 8:  # CLOSED_LOOP_CONTROL: the watchdog runs
                    times.append(a.last_feed_t + a.joint.timeout_s)
        return min(times) if times else None

    def _drive_of(self, k: int):
        """(twin, its drive object) of the arm's joint ``k``."""
        from sim_target.mit_drive import MitMotors

        for _channel, twin in self.twins:
            for i, d in enumerate(twin.motors if isinstance(twin, MitMotors) else twin.axes):
                if d.index == k:
                    return twin, i, d
        raise KeyError(f"no drive for joint index {k}")

    def set_fault_code(self, k: int, code: int) -> None:
        """The arm's joint ``k`` reports ``code`` (MIT: AK error byte or DaMiao ERR nibble, 0
        clears it; ODrive: axis error bits, latched, the axis IDLE)."""
        from sim_target.mit_drive import MitMotors

        twin, i, _d = self._drive_of(k)
        if isinstance(twin, MitMotors):
            twin.inject_fault(i, code)
        elif code:
            twin.inject_error(i, code)

    def joint_report(self) -> list[dict]:
        """Each joint's drive as it stands, in the arm's order: name, protocol, variant, state
        (MIT: disabled, enabled, limp (Katz/AK timeout), commloss (DaMiao latched), error;
        ODrive: the axis state, lower case), code (AK/DaMiao error, ODrive axis error bits) and
        the devices' time of its last command [s]."""
        from drivers import odrive as od
        from sim_target.mit_drive import MitMotors

        out = []
        for k in range(self.arm.n):
            twin, _i, d = self._drive_of(k)
            j = d.joint
            if isinstance(twin, MitMotors):
                state = ("commloss" if d.latched else "error" if d.error else "limp" if d.limp and d.enabled
                         else "enabled" if d.enabled else "disabled")
                code, last = (0xD if d.latched else d.error), d.last_cmd_t
            else:
                state, code, last = od.AxisState(d.state).name.lower(), d.axis_error, d.last_feed_t
            out.append({"joint": j.name, "protocol": j.protocol, "variant": j.variant, "state": state,
                        "code": code, "last_command_s": last})
        return out

    def advance(self, periods: int = 1) -> None:
        """Lockstep: the devices' time moves on ``periods`` periods, nothing served (a test, or a
        server stepping the devices by hand); the twins catch up at their next turn."""
        if self._clock != self._lockstep_t:
            raise ValueError("advance() moves the lockstep clock; this DriveTwins runs realtime")
        self._periods += periods
