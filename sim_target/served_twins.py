"""The CiA 402 and moteus drives' twins and the [ft] sensor as
:class:`~sim_target.drive_server.DriveServer` serves them (``hil sim --protocol cia402|moteus``),
and their scripted faults.

They are served as the MIT and ODrive twins are (:class:`ServedTwins`):
CiA 402 drives answer the host's SDO, NMT and SYNC (TPDOs on each SYNC, the RPDO applied, the
heartbeat on its own schedule, the RPDO timeout's EMCY 0x8250), moteus servos their CAN FD
queries (the mode-11 timeout latched); the config's ``[ft]`` Robotous RFT beside them, streaming
at its output rate. Their scripted faults are ``fault_code`` only (:class:`TwinFaults`): a CiA
402 joint sends the EMCY ``code`` and goes to FAULT, a moteus joint goes to mode 1 with fault
``code``, and the sensor (``joints = ["ft"]``) reads past its rated range on the axes whose
overload bits ``code`` sets (Fx 0x20 ... Tz 0x01), so that it flags them overloaded itself.
"""
from __future__ import annotations

from collections import Counter
from typing import Callable, Sequence

import numpy as np

from hil.errors import ConfigError
from sim_target.drive_faults import DriveFaultSpec, fault_targets
from sim_target.drive_twins import DriveTwins

SERVED_PROTOCOLS = ("cia402", "moteus")  # the drives ServedTwins serves (beside an [ft] sensor)
RPDO_TIMEOUT_EMCY = 0x8250  # CiA 402 twin: no RPDO for the joint's timeout_s in operation enabled
OVERLOAD_FACTOR = 1.5  # an overloaded axis reads this many times its rated range (past it: flagged)


class ServedTwins(DriveTwins):
    """The embedded twins (DriveTwins: the same code runs) of CiA 402 or moteus drives and an
    [ft] RFT, behind real buses: what :class:`DriveServer` asks of them (next_event_s,
    set_fault_code, joint_report) for these kinds, and what left counted (:meth:`note_sent`)."""

    def __init__(self, model, joints, q0, spec, period_s, buses, torque_limits_nm, clock="realtime", ft=None,
                 gravity=(0.0, 0.0, -9.81)):
        from drivers import cia402 as c4

        super().__init__(model, joints, q0, spec, period_s, buses, torque_limits_nm, clock=clock, ft=ft,
                         gravity=gravity)
        self._ft_extra = np.zeros(6)  # added to the sensor's true load while an overload is injected
        self.ft_samples = self.ft_overloaded = 0
        self._ft_channel = None if ft is None else ft.channel
        if self.ft_twin is not None:
            true_load, extra = self.ft_twin.load, self._ft_extra
            self.ft_twin.load = lambda t: true_load(t) + extra
        self.emcy: dict[int, int] = {}  # joint index -> the last EMCY code its drive sent (0: a reset)
        self._emcy_ids = {(j.channel, c4.EMCY_BASE + j.command_id): k for k, j in enumerate(joints)
                          if j.protocol == "cia402"}

    ft_twin_name = "rft"

    def _drive_of(self, k: int):
        for _channel, twin in self.twins:
            for i, d in enumerate(getattr(twin, "drives", None) or getattr(twin, "servos", ())):
                if d.index == k:
                    return twin, i, d
        raise KeyError(f"no drive for joint index {k}")

    def next_event_s(self) -> float | None:
        """The devices' time of the next thing a twin does on its own: a CiA 402 drive's
        heartbeat, or its RPDO or host-heartbeat timeout; a moteus servo's timeout; the
        sensor's next streamed sample. None: nothing until a frame comes."""
        from drivers import cia402 as c4
        from drivers import moteus_fd as mf

        times = []
        for _channel, twin in self.twins:
            if hasattr(twin, "drives"):
                for d in twin.drives:
                    if d.pending:
                        times.append(self.t)
                    if d.params[(0x1017, 0)] > 0:
                        times.append(d.next_hb)
                    if d.state is c4.State.OPERATION_ENABLED:
                        if d.joint.timeout_s > 0:
                            times.append(d.last_rpdo_t + d.joint.timeout_s)
                        consumer = d.params[(0x1016, 1)] & 0xFFFF
                        if consumer:
                            times.append(d.last_host_hb_t + consumer / 1000.0)
            elif hasattr(twin, "servos"):
                times += [s.last_cmd_t + s.joint.timeout_s for s in twin.servos
                          if s.mode == mf.Mode.POSITION and s.joint.timeout_s > 0]
            elif twin.streaming:
                times.append(twin._next)
        return min(times) if times else None

    def in_operation(self, k: int) -> bool:
        """Whether joint ``k``'s drive runs the loop's commands: CiA 402 operation enabled,
        moteus position mode."""
        from drivers import cia402 as c4
        from drivers import moteus_fd as mf

        twin, _i, d = self._drive_of(k)
        return d.state is c4.State.OPERATION_ENABLED if hasattr(twin, "drives") else d.mode == mf.Mode.POSITION

    def set_fault_code(self, k: int, code: int) -> None:
        """Joint ``k``: a CiA 402 drive sends EMCY ``code`` and faults (a fault reset
        clears it); a moteus servo goes to mode 1 with fault ``code`` (a stop clears it);
        0 does nothing (the host clears them). ``k`` = the joints' count: the sensor,
        ``code`` its overload bits (0: its true reading again)."""
        from drivers import rft

        if k == self.arm.n:
            rated = self.ft_twin._rated
            self._ft_extra[:] = [OVERLOAD_FACTOR * r if code & bit else 0.0
                                 for bit, r in zip(rft.OVERLOAD_BITS, rated)]
            return
        if code:
            twin, i, _d = self._drive_of(k)
            twin.inject_fault(i, code)

    def joint_report(self) -> list[dict]:
        """Each joint's drive as it stands, in the arm's order (as DriveTwins'): CiA 402
        the state machine's state and the last EMCY code it sent; moteus the mode and its
        fault code."""
        from drivers import moteus_fd as mf

        out = []
        for k in range(self.arm.n):
            twin, _i, d = self._drive_of(k)
            j = d.joint
            if hasattr(twin, "drives"):
                state, code, last = d.state.name.lower(), self.emcy.get(k, 0), d.last_rpdo_t
            else:
                state, code, last = mf.Mode(d.mode).name.lower(), int(d.fault), d.last_cmd_t
            out.append({"joint": j.name, "protocol": j.protocol, "variant": j.variant, "state": state,
                        "code": code, "last_command_s": last})
        return out

    def note_sent(self, channel: str, frames) -> None:
        """What left on ``channel``: each CiA 402 drive's EMCY code (what crossed the bus)
        and the sensor's samples, counted with those flagged overloaded."""
        from drivers import cia402 as c4
        from drivers import rft

        for fid, data in frames:
            k = self._emcy_ids.get((channel, fid))
            if k is not None and len(data) == 8:
                self.emcy[k] = c4.unpack_emcy(data).code
            elif self.ft_twin is not None and channel == self._ft_channel and len(data) == 8:
                if fid == self.ft_twin.tx_id1 and data[0] == rft.Command.FT_CONT:
                    self.ft_samples += 1
                elif fid == self.ft_twin.tx_id2 and data[5] & 0x3F:  # (byte 13 of the 16: the overload bits)
                    self.ft_overloaded += 1

    def ft_report(self) -> dict:
        """The sensor: streaming, its rate, the samples sent and those flagged overloaded."""
        return {"device": "rft", "streaming": self.ft_twin.streaming, "rate_hz": self.ft_twin.rate_hz,
                "samples": self.ft_samples, "overloaded": self.ft_overloaded,
                "overload_bits_injected": [bool(x) for x in self._ft_extra]}


class TwinFaults:
    """The scripted faults of CiA 402 or moteus drives and an [ft] sensor (module doc): kind
    ``fault_code`` only, the same window rule as :class:`DriveFaultInjector`'s, in each joint's
    commands or the devices' time. A joint's commands count while ``counting(k)`` (its drive
    in operation: a CiA 402 joint's RPDOs in operation enabled, a moteus servo's command frames
    in position mode), so that they are the loop's cycles and not the bring-up's keep-alives
    (a number that depends on how fast the drives answered); the sensor (``joints = ["ft"]``,
    index ``len(joints)`` in :meth:`codes`) counts the arm's cycles (its first joint's). The
    interface DriveServer calls, as the injector's."""

    SENSOR = "ft"

    def __init__(self, faults: Sequence[DriveFaultSpec], joints, has_ft: bool = False,
                 counting: Callable[[int], bool] = lambda k: True):
        from drivers import cia402 as c4

        self.faults = tuple(faults)
        self.joints = tuple(joints)
        self.counts: Counter = Counter()
        names = {j.name: k for k, j in enumerate(self.joints)}
        if has_ft:
            if self.SENSOR in names:
                raise ConfigError(f"a [[joint]] is named {self.SENSOR!r}, the name faults give the [ft] sensor; "
                                  "rename the joint")
            names[self.SENSOR] = len(self.joints)
        self._targets: list[frozenset[int]] = []
        for f in self.faults:
            if f.kind != "fault_code":
                raise ConfigError(f"fault kind {f.kind!r}: for CiA 402 and moteus drives and the [ft] sensor hil sim "
                                  "injects kind 'fault_code' only (CiA 402: the EMCY code; moteus: the fault code; "
                                  "the sensor: its overload bits)")
            ks = fault_targets(f, names, len(self.joints), " nor the [ft] sensor ('ft')" if has_ft else "")
            for k in ks:
                self._check(f, k)
            self._targets.append(ks)
        self.cycles = [0] * (len(self.joints) + 1)  # commands received, per joint; the sensor: the arm's
        self._commands: dict[tuple[str, int], int] = {}
        for k, j in enumerate(self.joints):
            if j.protocol == "cia402":
                self._commands[(j.channel, c4.RPDO1_BASE + j.command_id)] = k
        self._moteus = {(j.channel, j.command_id): k for k, j in enumerate(self.joints) if j.protocol == "moteus"}
        self._code_on: dict[tuple[int, int], bool] = {}
        self._counting = counting

    def _check(self, f: DriveFaultSpec, k: int) -> None:
        if k == len(self.joints):
            if not 0 < f.code <= 0x3F:
                raise ConfigError(f"fault 'fault_code' on the F/T sensor: code 0x{f.code:X} must be its overload "
                                  "bits, 0x01..0x3F (Fx 0x20, Fy 0x10, Fz 0x08, Tx 0x04, Ty 0x02, Tz 0x01)")
            return
        j = self.joints[k]
        where = f"fault 'fault_code' on joint {j.name} ({j.protocol})"
        if j.protocol == "cia402" and not 0x1000 <= f.code <= 0xFFFF:
            raise ConfigError(f"{where}: code 0x{f.code:X} must be an EMCY error code, 0x1000..0xFFFF "
                              "(e.g. 0x2310 over current)")
        if j.protocol == "moteus" and not 0 < f.code <= 0xFF:
            raise ConfigError(f"{where}: code {f.code} must be a moteus fault code, 1..255 (e.g. 38 over "
                              "temperature)")

    def command(self, channel: str, frame_id: int, data: bytes) -> list[tuple[int, bytes]]:
        """A frame from the controller: a joint's command counts a cycle of it (the first
        joint's, a cycle of the arm's too). Nothing is held: []."""
        k = self._commands.get((channel, frame_id))
        if k is None and frame_id > 0x7FF:
            k = self._moteus.get((channel, frame_id & 0x7F))
        if k is not None and self._counting(k):
            self.cycles[k] += 1
            if k == 0:
                self.cycles[-1] += 1
        return []

    def outgoing(self, channel: str, frames, t: float) -> list[tuple[int, bytes]]:
        """What the twins send, all of it (fault_code acts in the twins), as (id, data)."""
        return [(f[0], f[1]) for f in frames]

    def codes(self, t: float) -> list[tuple[int, int]]:
        """(joint, code) for every fault to set now (a window opening), and (the sensor, 0)
        when its window closes (a drive keeps its fault until the host clears it)."""
        out = []
        for i, (f, ks) in enumerate(zip(self.faults, self._targets)):
            for k in ks:
                on = f.active(self.cycles[k], t)
                if on != self._code_on.get((i, k), False):
                    self._code_on[(i, k)] = on
                    if on:
                        self.counts["fault_code"] += 1
                        out.append((k, f.code))
                    elif k == len(self.joints):
                        out.append((k, 0))
        return out

    @property
    def has_codes(self) -> bool:
        return bool(self.faults)
