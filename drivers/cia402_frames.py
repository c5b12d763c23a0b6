"""CANopen CiA 402 frames for cyclic synchronous torque (CST, 0x6060 = 10): the one definition
of their IDs, layouts and codes, and of the CiA 402 state machine's tables. Pure codec, no I/O.

Facts (PROTOCOLS.md §4) from CiA 301/402 as ``christiansandberg/canopen`` implements them
(``canopen/profiles/p402.py`` ``State402``: the statusword masks and the controlword of each
transition; ``canopen/emcy.py``: the EMCY layout) and the EPOS trace of machinekit #589; the
tests hold the PDO bytes to canopen's own PDO map encoding with ``drivers/eds``'s EDS.

- Communication objects of node n (1..127), pre-defined connection set: NMT ``0x000 [cs, n]``;
  SYNC ``0x080`` (0 bytes); EMCY ``0x080 + n`` (error code u16 LE, error register u8, 5 vendor
  bytes; code 0 = error reset); heartbeat ``0x700 + n`` (1 byte NMT state); SDO ``0x600 + n`` /
  ``0x580 + n`` (bring-up only: :mod:`drivers.cia402_setup`, through ``canopen``).
- The PDO plan these frames carry (mapped and read back at start-up by
  :mod:`drivers.cia402_setup`), every PDO synchronous (transmission type 1), little-endian:

  ==========  ============  ====================================================  ======
  PDO         COB-ID        contents                                               bytes
  ==========  ============  ====================================================  ======
  RPDO1       0x200 + n     controlword 0x6040 u16, target torque 0x6071 i16        4
  TPDO1       0x180 + n     statusword 0x6041 u16, position actual 0x6064 i32       6
  TPDO2       0x280 + n     velocity actual 0x606C i32, torque actual 0x6077 i16    6
  ==========  ============  ====================================================  ======

- Units: target and actual torque in per mille of the rated torque 0x6076 (1000 = rated, not
  peak), limited by 0x6072; position in encoder increments, velocity in the drive's unit.

Frames carry no counter or CRC beyond CAN's own (SYNC has no counter here: 0x1019 = 0).
The protocol that sends and judges them is :mod:`drivers.cia402`.
"""
from __future__ import annotations

import enum
import math
import struct
from typing import NamedTuple

from drivers.drive_protocol import DriveFault
from hil.errors import EncodeRangeError, FrameLengthError, ProtocolError

__all__ = ["TWO_PI", "NMT_ID", "SYNC_ID", "EMCY_BASE", "HEARTBEAT_BASE", "SDO_TX_BASE", "SDO_RX_BASE",
           "RPDO1_BASE", "TPDO1_BASE", "TPDO2_BASE", "RPDO1_MAP", "TPDO1_MAP", "TPDO2_MAP", "PDO_PLAN",
           "MODE_CST", "SUPPORTED_CST", "NmtCommand", "NmtState", "State", "STATUSWORD_STATES",
           "STATE_STATUSWORD", "SW_VOLTAGE_ENABLED", "SW_WARNING", "SW_REMOTE", "SW_INTERNAL_LIMIT",
           "SW_FOLLOWS_TARGET", "Controlword", "TRANSITIONS", "state_of", "command_state", "nmt_frame",
           "sync_frame", "pack_rpdo1", "unpack_rpdo1", "pack_tpdo1", "unpack_tpdo1", "pack_tpdo2",
           "unpack_tpdo2", "Emcy", "pack_emcy", "unpack_emcy", "EMCY_FAULTS", "fault_of_emcy"]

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
