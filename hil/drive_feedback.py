"""DriveLoop's feedback each cycle: each lane's replies judged and scattered into the arm's joint
order (the record's q, dq), the F/T sensor's reading as F_int, and the joints' states, verdicts
and faults, with an event for each drive fault that comes or goes and for an enable that did
not take; the joints' status as the operator's status reports it.

Needs from the loop (a DriveLoop): ``lanes``, ``ft``, ``model``, ``stage``, ``stats``,
``operator``, ``n_joints``, ``foreign_frames``, ``_clock_s``, ``_index``, ``_views``, ``_names``,
``_replies``, ``_states``, ``_fresh``, ``_status``, ``_faults``, ``_drive_state``, ``_joint_fresh``,
``_joint_status``, ``_enable_by``, ``_enable_timeout_s``, ``_enable_failed`` and ``_ft_rejected``
(made by DriveLoop._open_drives).
"""
from __future__ import annotations

import inspect
from typing import NamedTuple

import numpy as np

from drivers.drive_protocol import DriveFault
from drivers.drive_set import DriveLane
from drivers.ft_device import FtStatus as SensorStatus, task_wrench
from drivers.protocol import DriveState, FtStatus
from hil.operator import SOURCE_SAFETY, EventKind, Level

_ENABLED, _FAULT = DriveState.ENABLED, DriveState.FAULT
_FT_SATURATED = FtStatus.SATURATED  # (the hil-arm sensor's status the safety stage reads)
_RFT_SATURATED, _RFT_OVERLOAD = SensorStatus.SATURATED, SensorStatus.OVERLOAD


class ArmReplies(NamedTuple):
    """One cycle's feedback of every lane, in the arm's joint order (the fields the cycle reads
    of hil-arm's :class:`~drivers.replies.CycleReplies`)."""

    q: np.ndarray
    dq: np.ndarray
    f_int: np.ndarray
    drive_state: tuple
    joint_fresh: tuple
    joint_status: tuple
    ft_fresh: bool
    ft_sensor: object
    rejected: int
    missing: int
    heartbeats: tuple = ()


class DriveFeedback:
    """DriveLoop's judgement of each cycle's feedback and its joints' status (the module doc)."""

    _scatter = None  # (the record's q, dq, and per lane its copies: _scatter_plan)

    def _finish(self) -> ArmReplies:
        """Each lane's feedback judged and scattered into the arm's order (the record's q, dq)."""
        now_s = self._clock_s()
        values = self.stage.values
        q, dq = values.q, values.dq
        rejected = missing = 0
        replies = self._replies
        changed = False
        plan = self._scatter
        if plan is None or plan[0] is not q or plan[1] is not dq:
            plan = self._scatter = _scatter_plan(self.lanes, self._index, self._views, q, dq)
        for i, (lane, idx, views, copy) in enumerate(zip(self.lanes, self._index, self._views, plan[2])):
            rep = lane.protocol.finish(now_s, views=True) if views else lane.protocol.finish(now_s)
            if copy is not None and rep.q is copy[0] and rep.dq is copy[1]:
                # (the lane's own arrays into the record's, as bytes: a third of numpy's slice assignment)
                copy[2][:] = copy[4]
                copy[3][:] = copy[5]
            else:
                q[idx] = rep.q
                dq[idx] = rep.dq
            rejected += rep.rejected
            missing += rep.missing
            self.foreign_frames += rep.foreign
            last = replies[i]
            # (the joints' verdicts, states and faults rarely change: compared whole, gathered
            # joint by joint only when they did)
            if last is None or rep.joint_status != last.joint_status or rep.drive_state != last.drive_state \
                    or rep.vendor_fault != last.vendor_fault or rep.fault != last.fault:
                changed = True
            replies[i] = rep
        if changed:
            self._gather()
        if self._enable_by is not None:
            self._check_enabled()
        ft_fresh, ft_status = True, None
        if self.ft is not None:
            ft_fresh, ft_status = self._read_ft(now_s, q)
            rejected += self._ft_rejected
        return ArmReplies(q, dq, values.f_int, self._drive_state, self._joint_fresh, self._joint_status, ft_fresh,
                          ft_status, rejected, missing)

    def _read_ft(self, now_s: float, q) -> tuple[bool, object]:
        """The sensor's reading, judged by age, as F_int: the environment's wrench on the end-point
        in the base frame, about the flange, the tool's weight removed, at this cycle's pose.
        (fresh, the hil-arm F/T status the safety stage reads: SATURATED for a sample at the end
        of its range or one the sensor flags overloaded, which latches ft_overload; else None)."""
        ft = self.ft
        r = ft.device.finish(now_s)
        self._ft_rejected = r.rejected
        self.foreign_frames += r.foreign
        self.stage.values.f_int[:] = task_wrench(r.wrench, self.model.tip_rotation(q), ft.mount, ft.tool,
                                                 gravity=ft.gravity)
        return r.fresh, _FT_SATURATED if r.status is _RFT_SATURATED or r.status is _RFT_OVERLOAD else None

    def _gather(self) -> None:
        """The joints' verdicts, states and faults from the lanes' last replies, in the arm's order;
        an event for each fault that came or went."""
        states, fresh, status = self._states, self._fresh, self._status
        for lane, rep in zip(self.lanes, self._replies):
            for k, j in enumerate(lane.joints):
                states[j] = rep.drive_state[k]
                fresh[j] = rep.joint_fresh[k]
                status[j] = rep.joint_status[k]
                fault = (rep.fault[k], rep.vendor_fault[k])
                if fault != self._faults[j]:
                    self._fault_changed(j, lane, fault)
        self._joint_fresh, self._joint_status = tuple(fresh), tuple(status)
        drive_state = tuple(states)
        if self._enable_failed:
            drive_state = tuple(_FAULT if self._names[j] in self._enable_failed else s
                                for j, s in enumerate(drive_state))
        self._drive_state = drive_state

    def joint_details(self) -> list[dict]:
        """Each joint's drive as the status reports it: its name, protocol and bus, state, last
        verdict, normalised fault and the vendor's code, and temperatures [deg C] (None: not
        reported)."""
        temps = self.temperatures
        out = []
        for lane, rep in zip(self.lanes, self._replies):
            for k, j in enumerate(lane.joints):
                tm, td = temps[j]
                out.append({"name": self._names[j], "protocol": lane.protocol.name, "bus": lane.channel,
                            "state": self._states[j].name.lower(), "verdict": self._status[j].value,
                            "fault": self._faults[j][0].name.lower(), "vendor_fault": int(self._faults[j][1]),
                            "temperature_motor_c": None if tm != tm else float(tm),
                            "temperature_driver_c": None if td != td else float(td)})
        out.sort(key=lambda d: self._names.index(d["name"]))
        return out

    @property
    def temperatures(self) -> np.ndarray:
        """(motor, driver) temperature of each joint [deg C], the latest reported (NaN: none)."""
        out = np.full((self.n_joints, 2), np.nan)
        for lane, rep in zip(self.lanes, self._replies):
            if rep is not None:
                out[list(lane.joints), 0] = rep.temperature_motor
                out[list(lane.joints), 1] = rep.temperature_driver
        return out

    def _fault_changed(self, j: int, lane: DriveLane, fault) -> None:
        """A joint's drive fault came or went: an event naming it, the vendor's code kept."""
        self._faults[j] = fault
        kind, code = fault
        name = self._names[j]
        if kind is DriveFault.NONE and not code:
            self.operator.event(Level.INFO, EventKind.DRIVE_FAULT, f"joint {name} ({lane.protocol.name} on "
                                f"{lane.channel}): drive fault cleared", SOURCE_SAFETY)
        else:
            self.operator.event(Level.ERROR, EventKind.DRIVE_FAULT, f"joint {name} ({lane.protocol.name} on "
                                f"{lane.channel}): drive fault {kind.name.lower()} (vendor code 0x{code:X})",
                                SOURCE_SAFETY)

    def _check_enabled(self) -> None:
        if all(s is _ENABLED for s in self._states):
            self._enable_by = None
            return
        if self.stats.cycles < self._enable_by:
            return
        late = [self._names[j] for j, s in enumerate(self._states) if s is not _ENABLED]
        self._enable_by = None
        self._enable_failed = late
        self._gather()
        self.operator.event(Level.ERROR, EventKind.DRIVE_FAULT, f"joint(s) {', '.join(late)} did not report "
                            f"enabled within {self._enable_timeout_s:g} s of the enable; treated as a drive fault",
                            SOURCE_SAFETY)


def _scatter_plan(lanes, index, views, q, dq) -> tuple:
    """(q, dq, per lane: None, or where the lane hands its own arrays (views) to a slice of the
    record's, (its q, its dq, the record's q and dq slices, its q and dq) as memoryviews)."""
    out = []
    for lane, idx, own in zip(lanes, index, views):
        src_q, src_dq = getattr(lane.protocol, "q", None), getattr(lane.protocol, "dq", None)
        copy = None
        if own and isinstance(idx, slice) and isinstance(src_q, np.ndarray) and isinstance(src_dq, np.ndarray):
            try:
                mv = (memoryview(q)[idx], memoryview(dq)[idx], memoryview(src_q), memoryview(src_dq))
            except (TypeError, ValueError):  # (an array that is not a plain buffer: numpy's assignment)
                mv = None
            plain = mv is not None and all(m.format == "d" and m.ndim == 1 and m.c_contiguous and not m.readonly
                                           for m in mv)
            if plain and mv[0].shape == mv[2].shape and mv[1].shape == mv[3].shape:
                copy = (src_q, src_dq, *mv)
        out.append(copy)
    return q, dq, out


def _takes_views(protocol) -> bool:
    """Whether ``protocol.finish`` can hand its own arrays (``views=True``) rather than copies."""
    try:
        return "views" in inspect.signature(protocol.finish).parameters
    except (TypeError, ValueError):
        return False
