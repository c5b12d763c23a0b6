"""CiA 402 start-up configuration over SDO, through the ``canopen`` package (it does I/O).

Run before the loop's bring-up (:meth:`drivers.cia402.Cia402Protocol.bringup`), with the drives
in pre-operational, one ``canopen.RemoteNode`` a drive (its object dictionary from the drive's
EDS or DCF). For each drive (PROTOCOLS.md §4.4):

1. NMT enter pre-operational; check the device type (0x1000: profile 402) and that it supports
   CST (0x6502 bit 9);
2. the PDO plan of :mod:`drivers.cia402` (RPDO1, TPDO1, TPDO2; every SYNC), written as CiA 301
   asks (COB-ID invalid, count 0, entries, count, COB-ID valid), every other PDO of the EDS
   disabled; then read back with canopen's own ``PdoMap.read`` and compared: an SDO abort (the
   drive refuses an entry) or a read-back that differs is a :class:`~hil.errors.StartupError`
   naming the drive, the PDO, the object and the abort code;
3. modes of operation 0x6060 = 10 (CST), checked in 0x6061; the interpolation period 0x60C2 and
   the SYNC period 0x1006 from the loop rate; the producer heartbeat 0x1017; the consumer
   heartbeat 0x1016:1 of the host's heartbeat if the host sends one; max torque 0x6072;
4. the rated torque 0x6076 read and checked against the joint's ``rated_torque_nm`` (every
   per-mille torque is scaled by it: a difference is refused, not guessed).

canopen's SDO client blocks for each transfer (tens of ms on a real bus): this is start-up only.
"""
from __future__ import annotations

import math
from pathlib import Path
from typing import NamedTuple, Sequence

import canopen
from canopen.sdo import SdoAbortedError, SdoCommunicationError

from drivers import cia402 as c4
from drivers.joints import JointSpec
from hil.errors import StartupError

# The generic CST drive's EDS shipped with the project (its default mapping is the PDO plan)
DEFAULT_EDS = Path(c4.__file__).parent / "eds" / "cia402_cst_minimal.eds"

# (name, communication index, mapping index, COB-ID base, entries)
_PLAN = (("RPDO1", 0x1400, 0x1600, c4.RPDO1_BASE, c4.RPDO1_MAP),
         ("TPDO1", 0x1800, 0x1A00, c4.TPDO1_BASE, c4.TPDO1_MAP),
         ("TPDO2", 0x1801, 0x1A01, c4.TPDO2_BASE, c4.TPDO2_MAP))
COB_INVALID = 0x80000000
PROFILE_402 = 402


class Cia402Setup(NamedTuple):
    """What one drive was configured to and read back. mapping: PDO name -> its entries as read
    back (``index << 16 | subindex << 8 | bits``); cob_ids: PDO name -> COB-ID."""

    node_id: int
    mapping: dict[str, tuple[int, ...]]
    cob_ids: dict[str, int]
    mode_display: int
    rated_torque_nm: float
    sync_period_us: int
    heartbeat_ms: int


def _abort_text(exc: Exception) -> str:
    if isinstance(exc, SdoAbortedError):
        return f"SDO abort 0x{exc.code:08X} ({exc})"
    return f"no SDO answer ({exc})"


class _Sdo:
    """SDO reads and writes of one drive that fail with a StartupError naming what was asked."""

    def __init__(self, node: canopen.RemoteNode, joint: JointSpec):
        self.node, self.joint = node, joint

    def _var(self, index: int, sub: int | None):
        v = self.node.sdo[index]
        return v[sub] if sub is not None else v

    def _where(self, index: int, sub: int | None) -> str:
        return f"joint {self.joint.name} (node {self.node.id}): 0x{index:04X}" + (f":{sub}" if sub is not None else "")

    def read(self, index: int, sub: int | None = None) -> int:
        try:
            return self._var(index, sub).raw
        except KeyError:
            raise StartupError(f"{self._where(index, sub)} is not in the drive's EDS") from None
        except (SdoAbortedError, SdoCommunicationError) as exc:
            raise StartupError(f"{self._where(index, sub)} could not be read: {_abort_text(exc)}") from exc

    def write(self, index: int, sub: int | None, value: int, what: str = "") -> None:
        try:
            self._var(index, sub).raw = value
        except KeyError:
            raise StartupError(f"{self._where(index, sub)} is not in the drive's EDS") from None
        except (SdoAbortedError, SdoCommunicationError) as exc:
            raise StartupError(f"{self._where(index, sub)} = 0x{value:X}{' (' + what + ')' if what else ''} was "
                               f"refused: {_abort_text(exc)}") from exc


def interpolation_period(rate_hz: float) -> tuple[int, int]:
    """0x60C2 (value, exponent): the cycle as value * 10^exponent s, value 0..255."""
    period = 1.0 / rate_hz
    for exp in (-3, -4, -5, -6):
        value = period / 10.0 ** exp
        if abs(value - round(value)) < 1e-6 and 1 <= round(value) <= 255:
            return round(value), exp
    raise StartupError(f"a {rate_hz:g} Hz cycle has no 0x60C2 interpolation period (value 1..255 x 10^-3..-6 s)")


def configure(node: canopen.RemoteNode, joint: JointSpec, rate_hz: float, heartbeat_period_s: float = 0.1,
              host_node_id: int | None = None, host_heartbeat_timeout_s: float | None = None) -> Cia402Setup:
    """Configure one drive (module doc) and return what it read back."""
    if not rate_hz > 0 or not math.isfinite(rate_hz):
        raise StartupError(f"rate_hz = {rate_hz!r}: must be a finite number > 0")
    sdo = _Sdo(node, joint)
    n = node.id
    node.nmt.send_command(c4.NmtCommand.ENTER_PRE_OPERATIONAL)
    device_type = sdo.read(0x1000)
    if device_type & 0xFFFF != PROFILE_402:
        raise StartupError(f"joint {joint.name} (node {n}): device type 0x{device_type:08X} is not a CiA 402 drive "
                           f"(profile {device_type & 0xFFFF}, want 402)")
    modes = sdo.read(0x6502)
    if not modes & c4.SUPPORTED_CST:
        raise StartupError(f"joint {joint.name} (node {n}): supported drive modes 0x6502 = 0x{modes:08X} has no "
                           "cyclic synchronous torque (bit 9)")
    od = node.object_dictionary
    planned = {com for _, com, _, _, _ in _PLAN}
    for com in [*range(0x1400, 0x1600), *range(0x1800, 0x1A00)]:
        if com in od and com not in planned:  # another PDO of the EDS: off, so nothing unplanned streams
            cob = sdo.read(com, 1)
            if not cob & COB_INVALID:
                sdo.write(com, 1, cob | COB_INVALID, "disable an unplanned PDO")
    for name, com, mapping, base, entries in _PLAN:
        cob = base + n
        sdo.write(com, 1, cob | COB_INVALID, f"{name} off while mapped")
        sdo.write(com, 2, 1, f"{name} transmission type 1, every SYNC")
        sdo.write(mapping, 0, 0, f"{name} mapping cleared")
        for k, entry in enumerate(entries, start=1):
            obj = f"0x{entry >> 16:04X}:{(entry >> 8) & 0xFF} ({entry & 0xFF} bits)"
            sdo.write(mapping, k, entry, f"{name} entry {k}: object {obj}")
        sdo.write(mapping, 0, len(entries), f"{name} with {len(entries)} entries")
        sdo.write(com, 1, cob, f"{name} on")
    read_back, cob_ids = {}, {}
    for name, pdo in (("RPDO1", node.rpdo[1]), ("TPDO1", node.tpdo[1]), ("TPDO2", node.tpdo[2])):
        try:
            pdo.read()  # canopen's own upload of the communication and mapping records
        except (SdoAbortedError, SdoCommunicationError) as exc:
            raise StartupError(f"joint {joint.name} (node {n}): {name} could not be read back: "
                               f"{_abort_text(exc)}") from exc
        got = tuple(v.index << 16 | v.subindex << 8 | v.length for v in pdo.map)
        read_back[name], cob_ids[name] = got, pdo.cob_id
        want = c4.PDO_PLAN[name]
        if got != want or not pdo.enabled or pdo.trans_type != 1:
            raise StartupError(
                f"joint {joint.name} (node {n}): {name} reads back as {[f'0x{e:08X}' for e in got]}, "
                f"{'enabled' if pdo.enabled else 'disabled'}, transmission type {pdo.trans_type}; "
                f"written {[f'0x{e:08X}' for e in want]}, enabled, type 1")
    sdo.write(0x6060, None, c4.MODE_CST, "cyclic synchronous torque")
    mode = sdo.read(0x6061)
    if mode != c4.MODE_CST:
        raise StartupError(f"joint {joint.name} (node {n}): modes of operation display 0x6061 = {mode} after "
                           f"0x6060 = {c4.MODE_CST} (CST)")
    if 0x60C2 in od:
        value, exp = interpolation_period(rate_hz)
        sdo.write(0x60C2, 1, value, "interpolation period value")
        sdo.write(0x60C2, 2, exp, "interpolation period exponent")
    sync_us = round(1e6 / rate_hz)
    sdo.write(0x1006, None, sync_us, "SYNC period [us]")
    hb_ms = round(heartbeat_period_s * 1000)
    sdo.write(0x1017, None, hb_ms, "producer heartbeat [ms]")
    if host_node_id is not None and host_heartbeat_timeout_s:
        sdo.write(0x1016, 1, (host_node_id << 16) | round(host_heartbeat_timeout_s * 1000),
                  "consumer heartbeat of the host")
    sdo.write(0x6072, None, joint.max_torque_permille, "max torque [per mille]")
    rated = sdo.read(0x6076) / 1000.0
    if not math.isclose(rated, joint.rated_torque_nm, rel_tol=1e-3):
        raise StartupError(f"joint {joint.name} (node {n}): the drive's rated torque 0x6076 is {rated:g} N m, the "
                           f"config's rated_torque_nm {joint.rated_torque_nm:g}: every per-mille torque would be "
                           "scaled wrong; set rated_torque_nm to the drive's")
    return Cia402Setup(n, read_back, cob_ids, mode, rated, sync_us, hb_ms)


def configure_all(network: canopen.Network, joints: Sequence[JointSpec], eds: str, rate_hz: float,
                  heartbeat_period_s: float = 0.1, host_node_id: int | None = None,
                  host_heartbeat_timeout_s: float | None = None) -> list[Cia402Setup]:
    """Every drive of one bus, each a RemoteNode on ``network`` with the EDS (or DCF) ``eds``."""
    out = []
    for j in joints:
        node = network[j.command_id] if j.command_id in network else network.add_node(j.command_id, eds)
        out.append(configure(node, j, rate_hz, heartbeat_period_s, host_node_id, host_heartbeat_timeout_s))
    return out
