"""CANopen CiA 402 drives in cyclic synchronous torque (CST, 0x6060 = 10). Pure codec, no I/O.

Facts (PROTOCOLS.md §4) from CiA 301/402 as ``christiansandberg/canopen`` implements them
(``canopen/profiles/p402.py`` ``State402``: the statusword masks and the controlword of each
transition; ``canopen/emcy.py``: the EMCY layout) and the EPOS trace of machinekit #589; the
tests hold the PDO bytes to canopen's own PDO map encoding with ``drivers/eds``'s EDS.

- Communication objects of node n (1..127), pre-defined connection set: NMT ``0x000 [cs, n]``;
  SYNC ``0x080`` (0 bytes); EMCY ``0x080 + n`` (error code u16 LE, error register u8, 5 vendor
  bytes; code 0 = error reset); heartbeat ``0x700 + n`` (1 byte NMT state); SDO ``0x600 + n`` /
  ``0x580 + n`` (bring-up only: :mod:`drivers.cia402_setup`, through ``canopen``).
- The PDO plan this codec reads and writes (mapped and read back at start-up by
  :mod:`drivers.cia402_setup`), every PDO synchronous (transmission type 1), little-endian:

  ==========  ============  ====================================================  ======
  PDO         COB-ID        contents                                               bytes
  ==========  ============  ====================================================  ======
  RPDO1       0x200 + n     controlword 0x6040 u16, target torque 0x6071 i16        4
  TPDO1       0x180 + n     statusword 0x6041 u16, position actual 0x6064 i32       6
  TPDO2       0x280 + n     velocity actual 0x606C i32, torque actual 0x6077 i16    6
  ==========  ============  ====================================================  ======

- The cycle: :meth:`Cia402Protocol.begin_cycle` sends the SYNC; each drive answers it with
  TPDO1 and TPDO2 (this cycle's state), then takes the RPDO1 sent after it and applies it at the
  next SYNC (CiA 301 synchronous RPDO), so a command acts one cycle later.
- Units: target and actual torque in per mille of the rated torque 0x6076 (1000 = rated, not
  peak), limited by 0x6072; position in encoder increments, velocity in the drive's unit: the
  joint's :class:`~drivers.joints.JointSpec` converts once, here.
- The statusword is decoded every cycle: a drive that leaves OPERATION ENABLED when it was not
  told to (fault, quick stop, a power stage that dropped out) is a drive fault, latched until a
  fault reset.

Frames carry no counter or CRC beyond CAN's own (SYNC has no counter here: 0x1019 = 0): they are
checked by ID, length, the NMT state and presence (both TPDOs answer this cycle's SYNC).
"""
from __future__ import annotations

import enum
import math
import struct
from typing import NamedTuple, Sequence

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
from hil.errors import ConfigError, EncodeRangeError, FrameLengthError, ProtocolError

TWO_PI = 2.0 * math.pi

NMT_ID, SYNC_ID = 0x000, 0x080
EMCY_BASE, HEARTBEAT_BASE, SDO_TX_BASE, SDO_RX_BASE = 0x080, 0x700, 0x580, 0x600
RPDO1_BASE, TPDO1_BASE, TPDO2_BASE = 0x200, 0x180, 0x280

# The mapping entries (index << 16 | subindex << 8 | bits) of the PDO plan (module doc)
RPDO1_MAP = (0x60400010, 0x60710010)
TPDO1_MAP = (0x60410010, 0x60640020)
TPDO2_MAP = (0x606C0020, 0x60770010)
PDO_PLAN = {"RPDO1": RPDO1_MAP, "TPDO1": TPDO1_MAP, "TPDO2": TPDO2_MAP}
MODE_CST = 10
SUPPORTED_CST = 0x0200  # 0x6502 bit 9

_RPDO1, _TPDO1, _TPDO2 = struct.Struct("<Hh"), struct.Struct("<Hi"), struct.Struct("<ih")
_EMCY = struct.Struct("<HB5s")


class NmtCommand(enum.IntEnum):
    START = 0x01
    STOP = 0x02
    ENTER_PRE_OPERATIONAL = 0x80
    RESET_NODE = 0x81
    RESET_COMMUNICATION = 0x82


class NmtState(enum.IntEnum):
    """The heartbeat's byte (bit 7, node guarding's toggle, masked off)."""

    BOOT_UP = 0x00
    STOPPED = 0x04
    OPERATIONAL = 0x05
    PRE_OPERATIONAL = 0x7F


class State(enum.Enum):
    NOT_READY_TO_SWITCH_ON = "not ready to switch on"
    SWITCH_ON_DISABLED = "switch on disabled"
    READY_TO_SWITCH_ON = "ready to switch on"
    SWITCHED_ON = "switched on"
    OPERATION_ENABLED = "operation enabled"
    QUICK_STOP_ACTIVE = "quick stop active"
    FAULT_REACTION_ACTIVE = "fault reaction active"
    FAULT = "fault"


# statusword & mask == value (canopen State402.SW_MASK; CiA 402 table 30)
STATUSWORD_STATES = (
    (State.NOT_READY_TO_SWITCH_ON, 0x4F, 0x00),
    (State.SWITCH_ON_DISABLED, 0x4F, 0x40),
    (State.READY_TO_SWITCH_ON, 0x6F, 0x21),
    (State.SWITCHED_ON, 0x6F, 0x23),
    (State.OPERATION_ENABLED, 0x6F, 0x27),
    (State.QUICK_STOP_ACTIVE, 0x6F, 0x07),
    (State.FAULT_REACTION_ACTIVE, 0x4F, 0x0F),
    (State.FAULT, 0x4F, 0x08),
)
# the statusword each state shows (bits 0-6; the twin's side), with bit 4 voltage enabled where on
STATE_STATUSWORD = {State.NOT_READY_TO_SWITCH_ON: 0x00, State.SWITCH_ON_DISABLED: 0x40,
                    State.READY_TO_SWITCH_ON: 0x21, State.SWITCHED_ON: 0x23,
                    State.OPERATION_ENABLED: 0x27, State.QUICK_STOP_ACTIVE: 0x07,
                    State.FAULT_REACTION_ACTIVE: 0x0F, State.FAULT: 0x08}
SW_VOLTAGE_ENABLED, SW_WARNING, SW_REMOTE, SW_INTERNAL_LIMIT, SW_FOLLOWS_TARGET = 0x10, 0x80, 0x200, 0x800, 0x1000


class Controlword(enum.IntEnum):
    """The commands (bits 0-3, 7) of 0x6040 (canopen State402; CiA 402 table 29)."""

    DISABLE_VOLTAGE = 0x0000
    QUICK_STOP = 0x0002
    SHUTDOWN = 0x0006
    SWITCH_ON = 0x0007
    ENABLE_OPERATION = 0x000F
    FAULT_RESET = 0x0080  # on its rising edge


# (from, to) -> the controlword of the transition (CiA 402 transitions 2-16; 0, 1, 14 automatic)
TRANSITIONS = {
    (State.SWITCH_ON_DISABLED, State.READY_TO_SWITCH_ON): Controlword.SHUTDOWN,  # 2
    (State.READY_TO_SWITCH_ON, State.SWITCHED_ON): Controlword.SWITCH_ON,  # 3
    (State.SWITCHED_ON, State.OPERATION_ENABLED): Controlword.ENABLE_OPERATION,  # 4
    (State.OPERATION_ENABLED, State.SWITCHED_ON): Controlword.SWITCH_ON,  # 5
    (State.SWITCHED_ON, State.READY_TO_SWITCH_ON): Controlword.SHUTDOWN,  # 6
    (State.READY_TO_SWITCH_ON, State.SWITCH_ON_DISABLED): Controlword.DISABLE_VOLTAGE,  # 7
    (State.OPERATION_ENABLED, State.READY_TO_SWITCH_ON): Controlword.SHUTDOWN,  # 8
    (State.OPERATION_ENABLED, State.SWITCH_ON_DISABLED): Controlword.DISABLE_VOLTAGE,  # 9
    (State.SWITCHED_ON, State.SWITCH_ON_DISABLED): Controlword.DISABLE_VOLTAGE,  # 10
    (State.OPERATION_ENABLED, State.QUICK_STOP_ACTIVE): Controlword.QUICK_STOP,  # 11
    (State.QUICK_STOP_ACTIVE, State.SWITCH_ON_DISABLED): Controlword.DISABLE_VOLTAGE,  # 12
    (State.FAULT, State.SWITCH_ON_DISABLED): Controlword.FAULT_RESET,  # 15
    (State.QUICK_STOP_ACTIVE, State.OPERATION_ENABLED): Controlword.ENABLE_OPERATION,  # 16
}


def state_of(statusword: int) -> State:
    """The CiA 402 state a statusword shows (every 16-bit word shows one: the masks cover all)."""
    for state, mask, value in STATUSWORD_STATES:
        if statusword & mask == value:
            return state
    # bits 0-3, 5, 6 in a combination the table has no row for (e.g. 0x01): not ready
    return State.NOT_READY_TO_SWITCH_ON


def command_state(state: State, cw: int) -> State:
    """The state a drive in ``state`` goes to on controlword ``cw`` (the slave's side; the
    twin's state machine). Fault reset acts on its rising edge: the caller passes it only then."""
    quick = not cw & 0x4  # bit 2 = 0: quick stop
    if state is State.FAULT:
        return State.SWITCH_ON_DISABLED if cw & 0x80 else state
    if state in (State.NOT_READY_TO_SWITCH_ON, State.FAULT_REACTION_ACTIVE):
        return state
    if not cw & 0x2:  # bit 1 enable voltage off: disable voltage (7, 9, 10, 12)
        return State.SWITCH_ON_DISABLED
    if state is State.QUICK_STOP_ACTIVE:
        return State.OPERATION_ENABLED if (cw & 0xF) == 0xF else state  # 16 (else stays)
    if quick:
        # quick stop (2): 11 from operation enabled, 7 and 10 elsewhere
        return State.QUICK_STOP_ACTIVE if state is State.OPERATION_ENABLED else State.SWITCH_ON_DISABLED
    low = cw & 0xF
    if low in (0x6, 0xE):  # shutdown (xxxx x110): 2, 6, 8
        return State.READY_TO_SWITCH_ON
    if low == 0x7:  # switch on (3) / disable operation (5)
        return State.SWITCHED_ON if state is not State.SWITCH_ON_DISABLED else state
    if low == 0xF:  # enable operation (4)
        return State.OPERATION_ENABLED if state in (State.SWITCHED_ON, State.OPERATION_ENABLED) else state
    return state


# --- frames -------------------------------------------------------------------------------------
def nmt_frame(command: NmtCommand, node: int = 0) -> tuple[int, bytes]:
    """NMT ``[cs, node]`` (node 0: every node)."""
    if not 0 <= node <= 127:
        raise ProtocolError(f"CANopen node id {node} is out of range (1..127, 0 for all)")
    return NMT_ID, bytes((int(command), node))


def sync_frame() -> tuple[int, bytes]:
    return SYNC_ID, b""


def pack_rpdo1(controlword: int, target_torque_permille: int) -> bytes:
    """RPDO1: controlword u16, target torque i16 [per mille of 0x6076]."""
    if not 0 <= controlword <= 0xFFFF or not -0x8000 <= target_torque_permille <= 0x7FFF:
        raise EncodeRangeError(f"RPDO1: controlword {controlword} (0..65535) or target torque "
                               f"{target_torque_permille} per mille (-32768..32767) out of range")
    return _RPDO1.pack(controlword, target_torque_permille)


def unpack_rpdo1(data: bytes) -> tuple[int, int]:
    if len(data) != 4:
        raise FrameLengthError(f"CiA 402 RPDO1 has {len(data)} data bytes, must be 4")
    return _RPDO1.unpack(data)


def pack_tpdo1(statusword: int, position_inc: int) -> bytes:
    """TPDO1: statusword u16, position actual i32 [increments] (the twin's side). The position
    wraps as the drive's 32-bit counter does."""
    return _TPDO1.pack(statusword & 0xFFFF, ((position_inc + 0x80000000) & 0xFFFFFFFF) - 0x80000000)


def unpack_tpdo1(data: bytes) -> tuple[int, int]:
    if len(data) != 6:
        raise FrameLengthError(f"CiA 402 TPDO1 has {len(data)} data bytes, must be 6")
    return _TPDO1.unpack(data)


def pack_tpdo2(velocity: int, torque_permille: int) -> bytes:
    """TPDO2: velocity actual i32 [drive units], torque actual i16 [per mille], both saturated
    to their types (the twin's side)."""
    v = min(max(int(velocity), -0x80000000), 0x7FFFFFFF)
    t = min(max(int(torque_permille), -0x8000), 0x7FFF)
    return _TPDO2.pack(v, t)


def unpack_tpdo2(data: bytes) -> tuple[int, int]:
    if len(data) != 6:
        raise FrameLengthError(f"CiA 402 TPDO2 has {len(data)} data bytes, must be 6")
    return _TPDO2.unpack(data)


class Emcy(NamedTuple):
    """An EMCY frame: error code (CiA 301 / 402; 0 = error reset), error register 0x1001, the
    five manufacturer-specific bytes."""

    code: int
    register: int
    vendor: bytes


def pack_emcy(code: int, register: int = 0, vendor: bytes = b"") -> bytes:
    return _EMCY.pack(code, register, vendor)


def unpack_emcy(data: bytes) -> Emcy:
    if len(data) != 8:
        raise FrameLengthError(f"CANopen EMCY has {len(data)} data bytes, must be 8")
    return Emcy(*_EMCY.unpack(data))


# EMCY code -> drive fault: (code, mask), the first that matches, most specific first (CiA 301
# table 21 classes; CiA 402's drive codes: 0x2310 over current, 0x3210/0x3220 DC link over/under
# voltage, 0x73xx sensor, 0x8400 velocity, 0x8611 following error, 0x8130 heartbeat or life guard)
EMCY_FAULTS = (
    (0x8130, 0xFFFF, DriveFault.COMM_LOSS),  # heartbeat (consumer) or life guard error
    (0x8250, 0xFFFF, DriveFault.COMM_LOSS),  # RPDO timeout
    (0x8100, 0xFF00, DriveFault.COMM_LOSS),  # communication
    (0x8611, 0xFFFF, DriveFault.POSITION_LIMIT),  # following error
    (0x8612, 0xFFFF, DriveFault.POSITION_LIMIT),  # reference limit
    (0x8400, 0xFF00, DriveFault.VELOCITY_LIMIT),
    (0x8300, 0xFF00, DriveFault.TORQUE_LIMIT),
    (0x7300, 0xFF00, DriveFault.ENCODER),  # sensor
    (0x3210, 0xFFF0, DriveFault.OVER_VOLTAGE),
    (0x3220, 0xFFF0, DriveFault.UNDER_VOLTAGE),
    (0x3100, 0xFF00, DriveFault.UNDER_VOLTAGE),  # mains voltage
    (0x2000, 0xF000, DriveFault.OVER_CURRENT),
    (0x4000, 0xF000, DriveFault.OVER_TEMPERATURE),
    (0x9000, 0xFF00, DriveFault.ESTOP),  # external error (an STO or e-stop input, as drives use it)
)


def fault_of_emcy(code: int) -> DriveFault:
    """The drive fault an EMCY error code stands for (NONE for a reset, INTERNAL if unmapped)."""
    if code & 0xFF00 == 0:
        return DriveFault.NONE
    for value, mask, fault in EMCY_FAULTS:
        if code & mask == value:
            return fault
    return DriveFault.INTERNAL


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
