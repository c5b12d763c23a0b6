"""Codecs for the frames in ``hil_arm.dbc``. Pure functions of values and bytes: no I/O.

Encoding fills the E2E counter and CRC; decoding checks the CRC before anything else and raises
a typed :class:`~hil.errors.ProtocolError`, so a bad frame is rejected whole. The counter is
returned to the caller, whose :class:`~drivers.e2e.E2EChecker` supervises the sequence.
"""
from __future__ import annotations

import enum
from pathlib import Path
from typing import NamedTuple

import cantools

from drivers.e2e import COUNTER_MODULO, frame_crc
from hil.errors import CrcError, EncodeRangeError, FrameLengthError, UnknownFrameError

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


class FrameKind(enum.Enum):
    NMT = "nmt"
    SYNC = "sync"
    JOINT_STATE = "joint_state"
    TORQUE = "torque"
    HEARTBEAT = "heartbeat"
    FT_FORCE = "ft_force"
    FT_TORQUE = "ft_torque"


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


class Decoded(NamedTuple):
    """A decoded frame. joint: 0-based joint index for per-joint frames, else None."""

    kind: FrameKind
    joint: int | None
    counter: int
    signals: dict


def _kind_of(frame_id: int) -> tuple[FrameKind, int | None]:
    if frame_id == ID_NMT:
        return FrameKind.NMT, None
    if frame_id == ID_SYNC:
        return FrameKind.SYNC, None
    if frame_id == ID_FT_FORCE:
        return FrameKind.FT_FORCE, None
    if frame_id == ID_FT_TORQUE:
        return FrameKind.FT_TORQUE, None
    for base, kind in ((ID_JOINT_STATE, FrameKind.JOINT_STATE), (ID_TORQUE, FrameKind.TORQUE),
                       (ID_HEARTBEAT, FrameKind.HEARTBEAT)):
        if base < frame_id <= base + MAX_JOINTS:
            return kind, frame_id - base - 1
    raise UnknownFrameError(f"frame ID 0x{frame_id:03X} is not defined in {DEFAULT_DBC.name}")


class Protocol:
    """The DBC's messages, cached by ID, with E2E-protected encode and decode."""

    def __init__(self, n_joints: int, dbc_path: Path | str = DEFAULT_DBC):
        if not 1 <= n_joints <= MAX_JOINTS:
            raise ValueError(f"n_joints must be in 1..{MAX_JOINTS} (the DBC's joints), got {n_joints}")
        self.n_joints = n_joints
        self.db = cantools.database.load_file(str(dbc_path))
        self._msgs = {m.frame_id: m for m in self.db.messages}
        self._kinds = {fid: _kind_of(fid) for fid in self._msgs}
        # Physical range of every signal, checked here: cantools' own strict check costs ~4 us
        # a frame (measured: 6.2 us strict vs 2.3 us not), a third of the loop's codec budget.
        self._ranges = {
            fid: {s.name: (s.minimum, s.maximum) for s in m.signals} for fid, m in self._msgs.items()
        }
        for fid in self.cyclic_ids():
            if fid not in self._msgs:
                raise ValueError(f"{dbc_path} lacks frame 0x{fid:03X} needed for {n_joints} joints")

    # --- IDs -----------------------------------------------------------------------------------
    def joint_state_ids(self) -> list[int]:
        return [ID_JOINT_STATE + j + 1 for j in range(self.n_joints)]

    def torque_ids(self) -> list[int]:
        return [ID_TORQUE + j + 1 for j in range(self.n_joints)]

    def heartbeat_ids(self) -> list[int]:
        return [ID_HEARTBEAT + j + 1 for j in range(self.n_joints)]

    def cyclic_ids(self) -> list[int]:
        return [ID_SYNC, *self.joint_state_ids(), *self.torque_ids(), ID_FT_FORCE, ID_FT_TORQUE]

    def message(self, frame_id: int):
        try:
            return self._msgs[frame_id]
        except KeyError:
            raise UnknownFrameError(
                f"frame ID 0x{frame_id:03X} is not defined in the DBC; defined IDs are "
                + ", ".join(f"0x{i:03X}" for i in sorted(self._msgs))
            ) from None

    # --- encode --------------------------------------------------------------------------------
    def encode(self, frame_id: int, counter: int, signals: dict) -> bytes:
        """Encode ``signals`` (physical units) with the E2E counter and CRC filled in."""
        msg = self.message(frame_id)
        ranges = self._ranges[frame_id]
        for name, value in signals.items():
            lo_hi = ranges.get(name)
            if lo_hi is None:
                raise EncodeRangeError(f"{msg.name} has no signal {name!r}; it has {sorted(ranges)}")
            if not lo_hi[0] <= value <= lo_hi[1]:  # also false for NaN
                raise EncodeRangeError(
                    f"{msg.name}.{name} = {value!r} is outside the DBC range [{lo_hi[0]}, {lo_hi[1]}]"
                )
        values = dict(signals)
        values["CRC"] = 0
        values["Counter"] = counter % COUNTER_MODULO
        try:
            data = bytearray(msg.encode(values, scaling=True, padding=False, strict=False))
        except (cantools.database.EncodeError, KeyError) as exc:
            raise EncodeRangeError(f"{msg.name}: {exc}") from exc
        data[0] = frame_crc(frame_id, data)
        return bytes(data)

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
                           {"State": int(state), "FaultCode": fault_code, "ProtocolVersion": version})

    def encode_nmt(self, counter: int, command: NmtCommand, node: int = 0) -> bytes:
        return self.encode(ID_NMT, counter, {"Command": int(command), "Node": node})

    def encode_ft(self, counter: int, force_n, torque_nm, status: int = 0) -> tuple[bytes, bytes]:
        """The two halves of one F/T sample, sharing ``counter`` as the sample counter."""
        f = self.encode(ID_FT_FORCE, counter,
                        {"Fx": force_n[0], "Fy": force_n[1], "Fz": force_n[2], "Status": status})
        t = self.encode(ID_FT_TORQUE, counter,
                        {"Tx": torque_nm[0], "Ty": torque_nm[1], "Tz": torque_nm[2], "Status": status})
        return f, t

    # --- decode --------------------------------------------------------------------------------
    def decode(self, frame_id: int, data: bytes | bytearray) -> Decoded:
        """Check length and CRC, then decode. Raises a ProtocolError subclass on any fault."""
        msg = self._msgs.get(frame_id)
        if msg is None:
            self.message(frame_id)  # raises UnknownFrameError with the list of IDs
        if len(data) != msg.length:
            raise FrameLengthError(
                f"{msg.name} (0x{frame_id:03X}) has {len(data)} data bytes, the DBC says {msg.length}"
            )
        crc = frame_crc(frame_id, data)
        if crc != data[0]:
            raise CrcError(f"{msg.name} (0x{frame_id:03X}): CRC 0x{data[0]:02X}, expected 0x{crc:02X}")
        signals = msg.decode(data, decode_choices=False, scaling=True)
        kind, joint = self._kinds[frame_id]
        return Decoded(kind, joint, signals["Counter"], signals)
