"""CANopen CiA 402 drives in cyclic synchronous torque (CST): the drives of one bus driven as a
SYNC-driven :class:`~drivers.drive_protocol.DriveProtocol`. No I/O.

The frames, their codes and the state machine's tables are :mod:`drivers.cia402_frames`
(re-exported here: ``cia402.pack_rpdo1``, ``cia402.State``...); this module adds the protocol's
state: which TPDOs a cycle awaits, each drive's statusword and latched faults, bring-up and
shut-down, and the bus-load model.

- The cycle: :meth:`Cia402Protocol.begin_cycle` sends the SYNC; each drive answers it with
  TPDO1 and TPDO2 (this cycle's state), then takes the RPDO1 sent after it and applies it at the
  next SYNC (CiA 301 synchronous RPDO), so a command acts one cycle later.
- Units: the joint's :class:`~drivers.joints.JointSpec` converts once, here, between per mille
  of the rated torque, encoder increments, the drive's velocity unit and the joint's SI units.
- The statusword is decoded every cycle: a drive that leaves OPERATION ENABLED when it was not
  told to (fault, quick stop, a power stage that dropped out) is a drive fault, latched until a
  fault reset.

Frames are checked by ID, length, the NMT state and presence (both TPDOs answer this cycle's SYNC).
"""
from __future__ import annotations

import math
from typing import Sequence

import numpy as np

from drivers.bus_load import FrameSlot
from drivers.cia402_frames import *  # the frames, re-exported (module doc; ruff: F403, F405 off here)
from drivers.cia402_frames import _EMCY, _RPDO1, _TPDO1, _TPDO2
from drivers import cia402_frames as _frames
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
from hil.errors import ConfigError, EncodeRangeError, ProtocolError

__all__ = [*_frames.__all__, "Cia402Protocol", "cia402_slots"]


# --- the protocol -------------------------------------------------------------------------------
class _Node:
    __slots__ = ("sw", "state", "sw_t", "pdo2_t", "hb", "hb_t", "emcy", "emcy_t", "cw", "enabled_seen",
                 "left", "got1", "got2", "bad", "expect")

    def __init__(self):
        self.sw: int | None = None
        self.state: State | None = None
        self.sw_t = self.pdo2_t = self.hb_t = self.emcy_t = -math.inf
        self.hb: int | None = None
        self.emcy: Emcy | None = None  # the active one (cleared by an EMCY reset)
        self.cw = int(Controlword.DISABLE_VOLTAGE)  # the controlword this host sends
        self.enabled_seen = False  # OPERATION ENABLED seen since the host enabled it
        self.left: State | None = None  # the state it went to when it left operation enabled unasked
        self.got1 = self.got2 = False
        self.bad: FrameVerdict | None = None
        self.expect: frozenset[State] | None = None  # ANSWERED: the states the last step commands


class Cia402Protocol:
    """The CiA 402 drives of one bus, in CST. SYNC-driven (:mod:`drivers.drive_protocol`).

    heartbeat_period_s: the drives' producer heartbeat (0x1017, set by
    :mod:`drivers.cia402_setup`); a drive silent for ``heartbeat_timeout_s`` [s] is STALE
    (None: the heartbeat is not judged, for drives that produce none).
    host_node_id, host_heartbeat_period_s: if set, this host produces a heartbeat
    (``0x700 + host_node_id``, operational) every period from :meth:`begin_cycle` and the
    keep-alives, for drives configured to consume it (0x1016). Not thread-safe."""

    name = "cia402"
    pattern = ExchangePattern.SYNC_DRIVEN

    def __init__(self, joints: Sequence[JointSpec], heartbeat_period_s: float = 0.1,
                 heartbeat_timeout_s: float | None = 0.35, host_node_id: int | None = None,
                 host_heartbeat_period_s: float | None = None):
        joints = tuple(joints)
        if not joints:
            raise ConfigError("Cia402Protocol: no joints")
        for j in joints:
            if j.protocol != "cia402" or j.rated_torque_nm is None or j.encoder_increments_per_rev is None:
                raise ConfigError(f"joint {j.name}: protocol {j.protocol!r} is not 'cia402'")
        nodes = [j.command_id for j in joints]
        if len(set(nodes)) != len(nodes):
            raise ConfigError("Cia402Protocol: two joints share a node id")
        if host_node_id is not None and (not 1 <= host_node_id <= 127 or host_node_id in nodes):
            raise ConfigError(f"Cia402Protocol: host_node_id {host_node_id} must be 1..127 and no drive's")
        self.joints = joints
        self.n_joints = n = len(joints)
        self.heartbeat_period_s = heartbeat_period_s
        self.heartbeat_timeout_s = heartbeat_timeout_s
        self.host_node_id = host_node_id
        self.host_heartbeat_period_s = host_heartbeat_period_s if host_node_id is not None else None
        self._host_hb_next = -math.inf
        self._by_id: dict[int, tuple[int, int]] = {}
        for i, node in enumerate(nodes):
            for base in (TPDO1_BASE, TPDO2_BASE, EMCY_BASE, HEARTBEAT_BASE):
                self._by_id[base + node] = (i, base)
        self._rpdo_ids = [RPDO1_BASE + node for node in nodes]
        # per joint: (2 pi / increments per rev, 2 pi / velocity units per rev/s, rated / 1000 [N m],
        # 1000 / rated [1/N m], max per mille)
        self._scale = [(TWO_PI / j.encoder_increments_per_rev, TWO_PI / j.velocity_units_per_rev_s,
                        j.rated_torque_nm / 1000.0, 1000.0 / j.rated_torque_nm, j.max_torque_permille)
                       for j in joints]
        self.nodes = [_Node() for _ in range(n)]
        self.q, self.dq, self.tau = np.zeros(n), np.zeros(n), np.full(n, math.nan)
        self._rejected = self._foreign = 0
        self._open = False  # a SYNC went out since the last finish: its TPDOs are due

    # --- ids ------------------------------------------------------------------------------------
    def tx_ids(self) -> frozenset[int]:
        ids = {NMT_ID, SYNC_ID, *self._rpdo_ids}
        if self.host_node_id is not None:
            ids.add(HEARTBEAT_BASE + self.host_node_id)
        return frozenset(ids)

    def rx_ids(self) -> frozenset[int]:
        return frozenset(self._by_id)

    def setup_ids(self) -> frozenset[int]:
        """The SDO IDs the bring-up's configuration uses (:mod:`drivers.cia402_setup`, through
        ``canopen``): client -> drive and drive -> client."""
        return frozenset(b + j.command_id for j in self.joints for b in (SDO_RX_BASE, SDO_TX_BASE))

    # --- commands -------------------------------------------------------------------------------
    def permille(self, i: int, tau_nm: float) -> int:
        """Joint ``i``'s torque [N m at the joint] as 0x6071 per mille, clamped to ±0x6072."""
        if not math.isfinite(tau_nm):
            raise EncodeRangeError(f"joint {self.joints[i].name}: torque {tau_nm!r} is not finite")
        _, _, _, k, lim = self._scale[i]
        x = self.joints[i].torque_to_device(tau_nm) * k
        x = -lim if x < -lim else lim if x > lim else x
        return int(round(x))

    def _rpdos(self, torques: Sequence[int] | None = None) -> list[tuple[int, bytes]]:
        pack = _RPDO1.pack
        if torques is None:
            return [(fid, pack(nd.cw, 0)) for fid, nd in zip(self._rpdo_ids, self.nodes)]
        return [(fid, pack(nd.cw, t)) for fid, nd, t in zip(self._rpdo_ids, self.nodes, torques)]

    def command_frames(self, torques_nm: Sequence[float], torque_on: bool) -> list[tuple[int, bytes]]:
        """RPDO1 of every drive: the controlword it is held at (enable operation once enabled)
        and the target torque (0 with ``torque_on`` False). Applied at the next SYNC."""
        tau = torques_nm.tolist() if isinstance(torques_nm, np.ndarray) else list(torques_nm)
        if len(tau) != self.n_joints:
            raise ProtocolError(f"command_frames: {len(tau)} torques for {self.n_joints} joints")
        per_mille = [self.permille(i, t) for i, t in enumerate(tau)]
        return self._rpdos(per_mille if torque_on else [0] * self.n_joints)

    def _host_heartbeat(self, now_s: float) -> list[tuple[int, bytes]]:
        if self.host_heartbeat_period_s is None or now_s < self._host_hb_next:
            return []
        self._host_hb_next = now_s + self.host_heartbeat_period_s
        return [(HEARTBEAT_BASE + self.host_node_id, bytes((NmtState.OPERATIONAL,)))]

    def _sync(self) -> tuple[int, bytes]:
        self._open = True
        return SYNC_ID, b""

    def _command(self, cw: int, expect: frozenset[State] | None, expected_leave: bool) -> list[tuple[int, bytes]]:
        """Every drive's controlword set to ``cw``, sent in RPDO1 with zero torque, then a SYNC
        (it is applied at a SYNC). expected_leave: the host itself takes the drives out of
        operation enabled (not a fault)."""
        for nd in self.nodes:
            nd.cw, nd.expect = int(cw), expect
            if expected_leave:
                nd.enabled_seen = False
        return self._rpdos() + [self._sync()]

    def keepalive_frames(self, now_s: float) -> list[tuple[int, bytes]]:
        """RPDO1 (the held controlword, zero torque) and a SYNC: the drives' SYNC and RPDO
        supervision stays fed and their statuswords keep coming; the host heartbeat if due."""
        return self._host_heartbeat(now_s) + self._rpdos() + [self._sync()]

    def disable_frames(self) -> list[tuple[int, bytes]]:
        """Disable operation (0x07: switched on, no torque; the brake per 0x605C), zero torque,
        and the SYNC that applies it."""
        return self._command(Controlword.SWITCH_ON, None, True)

    def quick_stop_frames(self) -> list[tuple[int, bytes]]:
        """Quick stop (0x02: the drive's own stop ramp per 0x605A), and its SYNC."""
        return self._command(Controlword.QUICK_STOP, None, True)

    def clear_fault_frames(self) -> list[tuple[int, bytes]]:
        """Fault reset: controlword 0x00, SYNC, then 0x80, SYNC (the rising edge of bit 7);
        clears the latched "left operation enabled"."""
        out = self._command(Controlword.DISABLE_VOLTAGE, None, True)
        out += self._command(Controlword.FAULT_RESET, frozenset({State.SWITCH_ON_DISABLED}), True)
        for nd in self.nodes:
            nd.left = None
        return out

    def nmt_frames(self, command: NmtCommand) -> list[tuple[int, bytes]]:
        return [nmt_frame(command, j.command_id) for j in self.joints]

    # --- bring-up and shut-down -----------------------------------------------------------------
    def bringup(self) -> tuple[Step, ...]:
        """After :func:`drivers.cia402_setup.configure` (PDO mapping, CST, SYNC period,
        heartbeats, over SDO in pre-operational): heartbeat, NMT start, then the state machine
        one transition a step (each waits for the statusword of its target state), ending in
        operation enabled with zero torque. The steps up to switched on apply no torque."""
        wait = max(0.5, 3 * self.heartbeat_period_s)
        to = lambda cw, *states: lambda: self._command(cw, frozenset(states), True)  # noqa: E731
        return (
            Step("heartbeat from every drive", (), Until.PRESENT, wait),
            Step("NMT start, controlword 0x00 (disable voltage), SYNC: statusword and position",
                 lambda: self.nmt_frames(NmtCommand.START) + self._command(Controlword.DISABLE_VOLTAGE, None, True),
                 Until.ANSWERED, 0.5, keepalive=True),
            Step("fault reset (controlword 0x80): switch on disabled",
                 to(Controlword.FAULT_RESET, State.SWITCH_ON_DISABLED), Until.ANSWERED, 0.5, keepalive=True),
            Step("shutdown (controlword 0x06): ready to switch on",
                 to(Controlword.SHUTDOWN, State.READY_TO_SWITCH_ON), Until.ANSWERED, 0.5, keepalive=True),
            Step("switch on (controlword 0x07): switched on",
                 to(Controlword.SWITCH_ON, State.SWITCHED_ON), Until.ANSWERED, 0.5, keepalive=True),
            Step("enable operation (controlword 0x0F): operation enabled, zero torque",
                 lambda: self._command(Controlword.ENABLE_OPERATION, frozenset({State.OPERATION_ENABLED}), False),
                 Until.ENABLED, 0.5, keepalive=True),
        )

    def shutdown(self) -> tuple[Step, ...]:
        return (
            Step("disable operation (controlword 0x07), zero torque", self.disable_frames, Until.DISABLED, 0.2,
                 required=False, keepalive=True),
            Step("shutdown (controlword 0x06)", lambda: self._command(Controlword.SHUTDOWN, None, True)),
            Step("NMT enter pre-operational (PDOs off)", lambda: self.nmt_frames(NmtCommand.ENTER_PRE_OPERATIONAL)),
        )

    def waiting_for(self, until: Until, since_s: float) -> list[str]:
        out = []
        for j, nd in zip(self.joints, self.nodes):
            if until is Until.PRESENT:
                ok = nd.hb is not None or nd.sw_t > -math.inf
            elif until is Until.ANSWERED:
                ok = nd.sw_t >= since_s and (nd.expect is None or nd.state in nd.expect)
            elif until is Until.ENABLED:
                ok = nd.sw_t >= since_s and nd.state is State.OPERATION_ENABLED
            elif until is Until.DISABLED:
                ok = nd.sw_t >= since_s and nd.state is not State.OPERATION_ENABLED
            else:
                ok = True
            if not ok:
                out.append(j.name)
        return out

    # --- feedback -------------------------------------------------------------------------------
    def begin_cycle(self, now_s: float) -> list[tuple[int, bytes]]:
        """The SYNC (and the host heartbeat when due): each drive answers with TPDO1, TPDO2."""
        for nd in self.nodes:
            nd.got1 = nd.got2 = False
            nd.bad = None
        return self._host_heartbeat(now_s) + [self._sync()]

    @property
    def complete(self) -> bool:
        return all(nd.got1 and nd.got2 for nd in self.nodes)

    def _reject(self, nd: _Node, verdict: FrameVerdict) -> FrameVerdict:
        self._rejected += 1
        nd.bad = verdict
        return verdict

    def feed(self, frame_id: int, data: bytes, t_s: float) -> FrameVerdict | None:
        hit = self._by_id.get(frame_id)
        if hit is None:
            self._foreign += 1
            return None
        i, base = hit
        nd = self.nodes[i]
        n = len(data)
        if base == TPDO1_BASE:
            if n != 6:
                return self._reject(nd, FrameVerdict.BAD_LENGTH)
            if not self._open:
                return self._reject(nd, FrameVerdict.UNSOLICITED)
            sw, pos = _TPDO1.unpack(data)
            self._statusword(nd, sw, t_s)
            self.q[i] = self.joints[i].position_to_joint(pos * self._scale[i][0])
            nd.got1 = True
            return FrameVerdict.OK
        if base == TPDO2_BASE:
            if n != 6:
                return self._reject(nd, FrameVerdict.BAD_LENGTH)
            if not self._open:
                return self._reject(nd, FrameVerdict.UNSOLICITED)
            vel, tq = _TPDO2.unpack(data)
            j, s = self.joints[i], self._scale[i]
            self.dq[i] = j.velocity_to_joint(vel * s[1])
            self.tau[i] = j.torque_to_joint(tq * s[2])
            nd.pdo2_t, nd.got2 = t_s, True
            return FrameVerdict.OK
        if base == EMCY_BASE:
            if n != 8:
                return self._reject(nd, FrameVerdict.BAD_LENGTH)
            e = Emcy(*_EMCY.unpack(data))
            nd.emcy = None if e.code & 0xFF00 == 0 else e
            nd.emcy_t = t_s
            return FrameVerdict.OK
        # heartbeat
        if n != 1:
            return self._reject(nd, FrameVerdict.BAD_LENGTH)
        st = data[0] & 0x7F
        if st not in (0x00, 0x04, 0x05, 0x7F):
            return self._reject(nd, FrameVerdict.BAD_VALUE)
        nd.hb, nd.hb_t = st, t_s
        return FrameVerdict.OK

    def _statusword(self, nd: _Node, sw: int, t_s: float) -> None:
        state = state_of(sw)
        nd.sw, nd.state, nd.sw_t = sw, state, t_s
        if state is State.OPERATION_ENABLED:
            if nd.cw == Controlword.ENABLE_OPERATION:
                nd.enabled_seen = True
        elif nd.enabled_seen and nd.left is None:
            nd.left = state  # left operation enabled unasked: latched until a fault reset

    def drive_state(self, i: int) -> DriveState:
        nd = self.nodes[i]
        if nd.state is None:
            return DriveState.BOOT
        if nd.left is not None or nd.state in (State.FAULT, State.FAULT_REACTION_ACTIVE):
            return DriveState.FAULT
        return DriveState.ENABLED if nd.state is State.OPERATION_ENABLED else DriveState.DISABLED

    def _fault(self, i: int) -> tuple[DriveFault, int]:
        nd = self.nodes[i]
        code = nd.emcy.code if nd.emcy is not None else 0
        if self.drive_state(i) is not DriveState.FAULT:
            return DriveFault.NONE, code
        if code:
            return fault_of_emcy(code), code
        if nd.left is State.QUICK_STOP_ACTIVE:
            return DriveFault.ESTOP, 0
        return DriveFault.INTERNAL, 0

    def finish(self, now_s: float) -> DriveReplies:
        """Close the cycle: a drive that did not answer this cycle's SYNC with both TPDOs is
        MISSING (or the verdict of its rejected frame); one whose heartbeat is older than
        ``heartbeat_timeout_s`` is STALE."""
        fresh, status, ages, states, faults, vendor = [], [], [], [], [], []
        for i, nd in enumerate(self.nodes):
            if nd.got1 and nd.got2:
                hb_ok = self.heartbeat_timeout_s is None or now_s - nd.hb_t <= self.heartbeat_timeout_s
                v = FrameVerdict.OK if hb_ok else FrameVerdict.STALE
            else:
                v = nd.bad or FrameVerdict.MISSING
            fresh.append(v is FrameVerdict.OK)
            status.append(v)
            ages.append(now_s - min(nd.sw_t, nd.pdo2_t))
            states.append(self.drive_state(i))
            f, code = self._fault(i)
            faults.append(f)
            vendor.append(code)
        n = self.n_joints
        out = DriveReplies(self.q.copy(), self.dq.copy(), self.tau.copy(), np.full(n, math.nan),
                           np.full(n, math.nan), tuple(states), tuple(faults), tuple(vendor), tuple(fresh),
                           tuple(status), tuple(ages), self._rejected, fresh.count(False), self._foreign)
        self._rejected = self._foreign = 0
        self._open = False
        for nd in self.nodes:
            nd.got1 = nd.got2 = False
            nd.bad = None
        return out

    # --- bus load -------------------------------------------------------------------------------
    def cycle_slots(self, rate_hz: float) -> tuple[FrameSlot, ...]:
        """One SYNC a cycle; per drive RPDO1 (4 B), TPDO1 (6 B), TPDO2 (6 B) every cycle and its
        heartbeat (1 B) every ``heartbeat_period_s``; the host's heartbeat if it sends one."""
        out = [FrameSlot(SYNC_ID, "SYNC", 0, 1.0)]
        for j in self.joints:
            n = j.command_id
            out += [FrameSlot(RPDO1_BASE + n, f"{j.name} RPDO1", 4, 1.0),
                    FrameSlot(TPDO1_BASE + n, f"{j.name} TPDO1", 6, 1.0),
                    FrameSlot(TPDO2_BASE + n, f"{j.name} TPDO2", 6, 1.0),
                    FrameSlot(HEARTBEAT_BASE + n, f"{j.name} heartbeat", 1,
                              1.0 / (rate_hz * self.heartbeat_period_s), cyclic=False)]
        if self.host_heartbeat_period_s:
            out.append(FrameSlot(HEARTBEAT_BASE + self.host_node_id, "host heartbeat", 1,
                                 1.0 / (rate_hz * self.host_heartbeat_period_s), cyclic=False))
        return tuple(out)


def cia402_slots(n_joints: int, rate_hz: float, heartbeat_period_s: float = 0.1) -> tuple[FrameSlot, ...]:
    """The cycle of ``n_joints`` CiA 402 drives (node ids 1..n) on one bus, without a config."""
    joints = [JointSpec(f"J{k + 1}", "can", "cia402", "cst", k + 1, reports="motor", encoder_increments_per_rev=4096,
                        velocity_units_per_rev_s=4096, rated_torque_nm=1.0, max_torque_permille=1000)
              for k in range(n_joints)]
    return Cia402Protocol(joints, heartbeat_period_s).cycle_slots(rate_hz)
