"""Codecs for the frames in ``hil_arm.dbc``. Pure functions of values and bytes: no I/O.

Encoding fills the E2E counter and CRC; decoding checks length and CRC before anything else and
raises a typed :class:`~hil.errors.ProtocolError`, so a bad frame is rejected whole. The counter
is returned to the caller, who supervises the sequence (:class:`~drivers.e2e.E2EChecker`, or the
per-cycle :class:`~drivers.replies.ReplyCollector`).

The DBC is the single definition: frame IDs, lengths, signal layouts, scaling, ranges, which
frames are CAN FD, and the protocol version (its ``VERSION "hil-arm protocol N"`` line, checked
against :data:`PROTOCOL_VERSION` at load). Frames are encoded and decoded by
:class:`~drivers.codec.FrameCodec`, compiled from the cantools messages (cantools itself costs
3-6 us a frame; the tests check both give the same bytes and values).
"""
from __future__ import annotations

import enum
import re
from pathlib import Path
from typing import NamedTuple, Sequence

import cantools

from drivers.codec import FrameCodec
from hil.errors import EncodeRangeError, ProtocolError, UnknownFrameError

DEFAULT_DBC = Path(__file__).with_name("hil_arm.dbc")
PROTOCOL_VERSION = 1
MAX_JOINTS = 7

ID_NMT = 0x000
ID_SYNC = 0x080
ID_JOINT_STATE = 0x180  # + joint number (1-based)
ID_TORQUE = 0x200  # + joint number
ID_HEARTBEAT = 0x700  # + joint number
ID_FT_FORCE = 0x190
ID_FT_TORQUE = 0x191
# CAN FD packed frames
ID_STATE_FD = 0x188  # every joint's state
ID_FT_FD = 0x192  # one whole F/T sample
ID_TORQUE_FD = 0x208  # every joint's torque command


class FrameKind(enum.Enum):
    NMT = "nmt"
    SYNC = "sync"
    JOINT_STATE = "joint_state"
    TORQUE = "torque"
    HEARTBEAT = "heartbeat"
    FT_FORCE = "ft_force"
    FT_TORQUE = "ft_torque"
    STATE_FD = "state_fd"
    TORQUE_FD = "torque_fd"
    FT_FD = "ft_fd"


class NmtCommand(enum.IntEnum):
    ENABLE = 1
    DISABLE = 2
    RESET_FAULT = 3


class DriveState(enum.IntEnum):
    BOOT = 0
    DISABLED = 1
    ENABLED = 2
    FAULT = 3


class TorqueMode(enum.IntEnum):
    OFF = 0
    TORQUE = 1


class FaultCode(enum.IntEnum):
    """A drive's latched fault (heartbeat ``FaultCode``)."""

    NONE = 0
    WATCHDOG = 1
    TORQUE_LIMIT = 2
    POSITION_LIMIT = 3
    INTERNAL = 4


class FtStatus(enum.IntEnum):
    """The F/T sensor's own verdict on a sample (``Status`` of FT_FORCE, FT_TORQUE, FT_FD)."""

    OK = 0
    SATURATED = 1  # a value is at the end of its range: the real load is larger
    FAULT = 2  # the sensor could not measure (e.g. NaN from its ADC): values are meaningless


class Decoded(NamedTuple):
    """A decoded frame. joint: 0-based joint index for per-joint frames, else None."""

    kind: FrameKind
    joint: int | None
    counter: int
    signals: dict


_SINGLE = {ID_NMT: FrameKind.NMT, ID_SYNC: FrameKind.SYNC, ID_FT_FORCE: FrameKind.FT_FORCE,
           ID_FT_TORQUE: FrameKind.FT_TORQUE, ID_STATE_FD: FrameKind.STATE_FD,
           ID_TORQUE_FD: FrameKind.TORQUE_FD, ID_FT_FD: FrameKind.FT_FD}


def _kind_of(frame_id: int) -> tuple[FrameKind, int | None]:
    kind = _SINGLE.get(frame_id)
    if kind is not None:
        return kind, None
    for base, kind in ((ID_JOINT_STATE, FrameKind.JOINT_STATE), (ID_TORQUE, FrameKind.TORQUE),
                       (ID_HEARTBEAT, FrameKind.HEARTBEAT)):
        if base < frame_id <= base + MAX_JOINTS:
            return kind, frame_id - base - 1
    raise UnknownFrameError(f"frame ID 0x{frame_id:03X} is not defined in {DEFAULT_DBC.name}")


def dbc_protocol_version(db) -> int:
    """The version in the DBC's ``VERSION "hil-arm protocol N"`` line."""
    m = re.fullmatch(r"hil-arm protocol (\d+)", (db.version or "").strip())
    if m is None:
        raise ProtocolError(f"the DBC's VERSION is {db.version!r}; expected 'hil-arm protocol N'")
    return int(m.group(1))


class Protocol:
    """The DBC's messages, cached by ID, with E2E-protected encode and decode."""

    def __init__(self, n_joints: int, dbc_path: Path | str = DEFAULT_DBC):
        if not 1 <= n_joints <= MAX_JOINTS:
            raise ValueError(f"n_joints must be in 1..{MAX_JOINTS} (the DBC's joints), got {n_joints}")
        self.n_joints = n_joints
        self.dbc_path = Path(dbc_path)
        self.db = cantools.database.load_file(str(dbc_path))
        version = dbc_protocol_version(self.db)
        if version != PROTOCOL_VERSION:
            raise ProtocolError(f"{dbc_path} defines protocol version {version}; this code speaks "
                                f"version {PROTOCOL_VERSION}")
        self._msgs = {m.frame_id: m for m in self.db.messages}
        self._kinds = {fid: _kind_of(fid) for fid in self._msgs}
        self.codecs: dict[int, FrameCodec] = {fid: FrameCodec(m) for fid, m in self._msgs.items()}
        for fid in self.cyclic_ids() + self.cyclic_ids(fd=True) + self.heartbeat_ids() + [ID_NMT]:
            if fid not in self._msgs:
                raise ValueError(f"{dbc_path} lacks frame 0x{fid:03X} needed for {n_joints} joints")

    # --- IDs -----------------------------------------------------------------------------------
    def joint_state_ids(self) -> list[int]:
        return [ID_JOINT_STATE + j + 1 for j in range(self.n_joints)]

    def torque_ids(self) -> list[int]:
        return [ID_TORQUE + j + 1 for j in range(self.n_joints)]

    def heartbeat_ids(self) -> list[int]:
        return [ID_HEARTBEAT + j + 1 for j in range(self.n_joints)]

    def cyclic_ids(self, fd: bool = False) -> list[int]:
        """Every frame sent once per cycle: SYNC, replies, torque commands (classic or CAN FD)."""
        if fd:
            return [ID_SYNC, ID_STATE_FD, ID_FT_FD, ID_TORQUE_FD]
        return [ID_SYNC, *self.joint_state_ids(), *self.torque_ids(), ID_FT_FORCE, ID_FT_TORQUE]

    def message(self, frame_id: int):
        """The cantools message of ``frame_id``."""
        try:
            return self._msgs[frame_id]
        except KeyError:
            raise UnknownFrameError(
                f"frame ID 0x{frame_id:03X} is not defined in the DBC; defined IDs are "
                + ", ".join(f"0x{i:03X}" for i in sorted(self._msgs))
            ) from None

    def codec(self, frame_id: int) -> FrameCodec:
        c = self.codecs.get(frame_id)
        if c is None:
            self.message(frame_id)  # raises UnknownFrameError with the list of IDs
        return c

    def is_fd(self, frame_id: int) -> bool:
        """Whether the DBC makes ``frame_id`` a CAN FD frame."""
        return self.codec(frame_id).is_fd

    # --- encode --------------------------------------------------------------------------------
    def encode(self, frame_id: int, counter: int, signals: dict) -> bytes:
        """Encode ``signals`` (physical units) with the E2E counter and CRC filled in."""
        return self.codec(frame_id).encode(counter, signals)

    def encode_sync(self, counter: int) -> bytes:
        return self.encode(ID_SYNC, counter, {})

    def encode_torque(self, joint: int, counter: int, torque_nm: float, mode: TorqueMode) -> bytes:
        return self.encode(ID_TORQUE + joint + 1, counter, {"Torque": torque_nm, "Mode": int(mode)})

    def encode_joint_state(self, joint: int, counter: int, position_rad: float,
                           velocity_rad_s: float, state: DriveState) -> bytes:
        return self.encode(ID_JOINT_STATE + joint + 1, counter,
                           {"Position": position_rad, "Velocity": velocity_rad_s, "State": int(state)})

    def encode_heartbeat(self, joint: int, counter: int, state: DriveState, fault_code: int,
                         version: int = PROTOCOL_VERSION) -> bytes:
        return self.encode(ID_HEARTBEAT + joint + 1, counter,
                           {"State": int(state), "FaultCode": int(fault_code), "ProtocolVersion": version})

    def encode_nmt(self, counter: int, command: NmtCommand, node: int = 0) -> bytes:
        return self.encode(ID_NMT, counter, {"Command": int(command), "Node": node})

    def encode_ft(self, counter: int, force_n, torque_nm, status: int = 0) -> tuple[bytes, bytes]:
        """The two halves of one F/T sample, sharing ``counter`` as the sample counter."""
        f = self.encode(ID_FT_FORCE, counter,
                        {"Fx": force_n[0], "Fy": force_n[1], "Fz": force_n[2], "Status": int(status)})
        t = self.encode(ID_FT_TORQUE, counter,
                        {"Tx": torque_nm[0], "Ty": torque_nm[1], "Tz": torque_nm[2], "Status": int(status)})
        return f, t

    def _check_joint_count(self, what: str, values: Sequence) -> None:
        if len(values) != self.n_joints:
            raise EncodeRangeError(f"{what}: {len(values)} values for {self.n_joints} joints")

    def encode_state_fd(self, counter: int, positions_rad: Sequence[float],
                        velocities_rad_s: Sequence[float], states: Sequence[DriveState]) -> bytes:
        """STATE_FD: every joint's sample; slots beyond ``n_joints`` are zero."""
        for what, v in (("positions", positions_rad), ("velocities", velocities_rad_s), ("states", states)):
            self._check_joint_count(f"STATE_FD {what}", v)
        sig = {}
        for j in range(self.n_joints):
            n = j + 1
            sig[f"J{n}_State"] = int(states[j])
            sig[f"J{n}_Position"] = positions_rad[j]
            sig[f"J{n}_Velocity"] = velocities_rad_s[j]
        return self.encode(ID_STATE_FD, counter, sig)

    def encode_torque_fd(self, counter: int, torques_nm: Sequence[float], modes: Sequence[TorqueMode]) -> bytes:
        """TORQUE_FD: every joint's torque command; slots beyond ``n_joints`` are zero (off)."""
        self._check_joint_count("TORQUE_FD torques", torques_nm)
        self._check_joint_count("TORQUE_FD modes", modes)
        sig = {}
        for j in range(self.n_joints):
            sig[f"J{j + 1}_Mode"] = int(modes[j])
            sig[f"J{j + 1}_Torque"] = torques_nm[j]
        return self.encode(ID_TORQUE_FD, counter, sig)

    def encode_ft_fd(self, counter: int, force_n, torque_nm, status: int = 0) -> bytes:
        """FT_FD: one whole F/T sample."""
        return self.encode(ID_FT_FD, counter, {
            "Status": int(status), "Fx": force_n[0], "Fy": force_n[1], "Fz": force_n[2],
            "Tx": torque_nm[0], "Ty": torque_nm[1], "Tz": torque_nm[2]})

    # --- decode --------------------------------------------------------------------------------
    def decode(self, frame_id: int, data: bytes | bytearray) -> Decoded:
        """Check length and CRC, then decode. Raises a ProtocolError subclass on any fault."""
        signals = self.codec(frame_id).decode(data)
        kind, joint = self._kinds[frame_id]
        return Decoded(kind, joint, signals["Counter"], signals)
