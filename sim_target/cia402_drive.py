"""Simulated CiA 402 drives in CST on one bus: frames in, frames out, device timing.

What it models (PROTOCOLS.md §4), each drive a CANopen slave:

- the object dictionary and the SDO server: canopen's ``LocalNode`` on the drive's EDS
  (``drivers/eds/cia402_cst_minimal.eds`` by default), so the host's ``canopen`` SDO client
  configures it as it would a drive; a mapping entry the drive cannot map (not PDO-mappable in
  its EDS, in :attr:`refused_objects`, or past 64 bits) is refused with SDO abort 0x06040041 or
  0x06040042, as a drive does;
- NMT: boot-up (heartbeat 0x00) then pre-operational; start, stop, enter pre-operational, reset
  node and communication; the heartbeat every 0x1017 ms with each drive's own phase; PDOs only
  in operational;
- SYNC: each drive answers with its TPDOs, packed per the mapping in its object dictionary as
  it was at NMT start (any mappable objects, not only the project's plan), and applies the
  RPDO received before it (CiA 301 synchronous RPDO);
- the CiA 402 state machine (:func:`drivers.cia402.command_state`), the statusword with
  voltage enabled, remote and "follows target torque" (bit 12, operation enabled in CST);
- CST: torque = target (0x6071, clamped by 0x6072) per mille of 0x6076, only operation enabled
  with 0x6060 = 10 (0x6061 follows 0x6060);
- faults: :meth:`inject_fault` (an EMCY code), an RPDO timeout (the joint's ``timeout_s``
  without an RPDO in operation enabled: EMCY 0x8250), a host heartbeat consumer (0x1016:1:
  EMCY 0x8130), a velocity limit (``velocity_limit_rad_s``: EMCY 0x8400); each sends an EMCY
  and goes to FAULT (torque off) until a fault reset, which sends the EMCY reset (0x0000);
- quick stop: in quick stop active the drive brakes the joint (``quick_stop_damping``
  N m s/rad at the motor, within the rated torque) and, with 0x605A in 1..4, goes to switch on
  disabled once the joint is still.

Not modelled: following error (a CSP/CSV check; CST has none), SYNC counter, the bit rate and
arbitration, segmented SDO timing, LSS, the torque ramp of 0x6087, brakes of 0x605C.
"""
from __future__ import annotations

import struct
import time
from pathlib import Path
from typing import Callable, Sequence

import canopen
from canopen import objectdictionary as odict
from canopen.sdo import SdoAbortedError

from drivers import cia402 as c4
from drivers.joints import JointSpec
from sim_target.twin_arm import TwinArm

from drivers.cia402_setup import DEFAULT_EDS  # noqa: E402 - (one definition, in drivers)
ABORT_NOT_MAPPABLE, ABORT_PDO_TOO_LONG = 0x06040041, 0x06040042
# the error register (0x1001) bit of an EMCY code's class (CiA 301 7.5.2.2)
_REGISTER_BITS = ((0xF000, 0x2000, 0x02), (0xF000, 0x3000, 0x04), (0xF000, 0x4000, 0x08), (0xFF00, 0x8100, 0x10))
# the parameters the twin acts on, cached at each write (an SDO read per plant step would be slow)
_PARAMS = ((0x6060, 0), (0x6072, 0), (0x6076, 0), (0x605A, 0), (0x1016, 1), (0x1017, 0))
_FORMATS = {(8, False): "B", (16, False): "H", (32, False): "I", (8, True): "b", (16, True): "h", (32, True): "i"}


class _Outbox:
    """The python-can bus face canopen's Network sends through: it collects the frames."""

    def __init__(self):
        self.frames: list[tuple[int, bytes]] = []

    def send(self, msg, timeout=None) -> None:
        self.frames.append((msg.arbitration_id, bytes(msg.data)))


def _pdo_struct(node: canopen.LocalNode, map_index: int) -> tuple[struct.Struct, tuple[int, ...]] | None:
    """(packer, mapped indices) of the PDO mapping ``map_index`` in the node's dictionary now."""
    sdo = node.sdo
    count = sdo[map_index][0].raw
    fmt, keys = "<", []
    for s in range(1, count + 1):
        entry = sdo[map_index][s].raw
        index, sub, bits = entry >> 16, (entry >> 8) & 0xFF, entry & 0xFF
        var = node.object_dictionary[index]
        if not isinstance(var, odict.ODVariable):
            var = var[sub]
        fmt += _FORMATS[(bits, var.data_type in odict.SIGNED_TYPES)]
        keys.append(index)
    return (struct.Struct(fmt), tuple(keys)) if keys else None


class _Drive:
    def __init__(self, joint: JointSpec, index: int, node: canopen.LocalNode, phase_s: float):
        self.joint = joint
        self.index = index
        self.node = node
        self.nmt = c4.NmtState.BOOT_UP
        self.state = c4.State.SWITCH_ON_DISABLED
        self.cw = 0  # the controlword last applied (at a SYNC)
        self.rx: tuple[int, int] | None = None  # the RPDO1 received since the last SYNC: (cw, torque)
        self.target = 0  # per mille, applied
        self.last_rpdo_t = 0.0
        self.last_host_hb_t = 0.0
        self.next_hb = phase_s
        self.pending: list[tuple[int, bytes, float]] = []  # frames it sent outside SYNC (EMCY, boot-up)
        self.params: dict[tuple[int, int], int] = {}  # the parameters the twin reads, as written
        self.tpdos: list[tuple[int, struct.Struct, tuple[int, ...]]] = []
        self.rpdo: tuple[int, struct.Struct, tuple[int, ...]] | None = None


class Cia402Drives:
    """The CiA 402 drives of one bus, driving ``arm``'s joints ``indices`` (one per joint spec).

    clock: the device time [s]. eds: the drives' EDS. velocity_limit_rad_s: at the joint, 0 for
    none. refused_objects: objects (index) no drive accepts in a PDO mapping (a drive whose PDOs
    cannot carry what the host asks, for the start-up error)."""

    def __init__(self, joints: Sequence[JointSpec], arm: TwinArm, indices: Sequence[int],
                 clock: Callable[[], float] = time.monotonic, eds: str | Path = DEFAULT_EDS,
                 velocity_limit_rad_s: float = 0.0, quick_stop_damping: float = 2.0,
                 refused_objects: Sequence[int] = (), phases_s: Sequence[float] | None = None):
        self.arm = arm
        self.clock = clock
        self.velocity_limit_rad_s = velocity_limit_rad_s
        self.quick_stop_damping = quick_stop_damping
        self.refused_objects = frozenset(refused_objects)
        self._outbox = _Outbox()
        self.network = canopen.Network(self._outbox)
        phases = list(phases_s) if phases_s is not None else [0.0] * len(joints)
        start = clock()
        self.drives: list[_Drive] = []
        for j, k, ph in zip(joints, indices, phases, strict=True):
            node = canopen.LocalNode(j.command_id, canopen.import_od(str(eds), j.command_id))
            # the heartbeat is produced on the twin's clock, not by canopen's periodic task
            node._write_callbacks.remove(node.nmt.on_write)
            self.network.add_node(node)
            d = _Drive(j, k, node, start + ph)
            for idx, sub in _PARAMS:
                d.params[(idx, sub)] = (node.sdo[idx][sub] if sub else node.sdo[idx]).raw
            node.add_write_callback(lambda index, subindex, od, data, d=d: self._on_write(d, index, subindex, od, data))
            node.add_read_callback(lambda index, subindex, od, d=d: self._live_value(d, index))
            node.sdo[0x6076].raw = round(j.rated_torque_nm * 1000)  # mN m
            d.last_rpdo_t = d.last_host_hb_t = start
            self.drives.append(d)
        self._by_sdo = {0x600 + d.joint.command_id: d for d in self.drives}
        self._by_rpdo: dict[int, _Drive] = {}
        self._by_index = {d.index: d for d in self.drives}
        self.silent: set[int] = set()
        for d in self.drives:
            self._boot(d, start)
        arm.attach(self, list(indices))

    # --- the object dictionary --------------------------------------------------------------------
    def _live_value(self, d: _Drive, index: int):
        """Reads of the live objects over SDO (statusword, actual values, mode display)."""
        if index in (0x6041, 0x6061, 0x6064, 0x606C, 0x6077):
            return self._values(d)[index]
        return None

    def _on_write(self, d: _Drive, index: int, subindex: int, var, data: bytes) -> None:
        """An SDO write: mapping entries checked as a drive checks them (refused with an SDO
        abort), then the parameter cache."""
        is_map = 0x1600 <= index <= 0x17FF or 0x1A00 <= index <= 0x1BFF
        if is_map and subindex == 0:
            bits = sum(d.node.sdo[index][s].raw & 0xFF for s in range(1, data[0] + 1))
            if bits > 64:
                raise SdoAbortedError(ABORT_PDO_TOO_LONG)
        elif is_map:
            entry = struct.unpack("<I", data)[0]
            if entry:
                obj, sub = entry >> 16, (entry >> 8) & 0xFF
                try:
                    target = d.node.object_dictionary[obj]
                    if not isinstance(target, odict.ODVariable):
                        target = target[sub]
                except KeyError:
                    raise SdoAbortedError(ABORT_NOT_MAPPABLE) from None
                if obj in self.refused_objects or not target.pdo_mappable or (entry & 0xFF) != len(target):
                    raise SdoAbortedError(ABORT_NOT_MAPPABLE)
        if (index, subindex) in d.params:
            d.params[(index, subindex)] = var.decode_raw(data)

    def _values(self, d: _Drive) -> dict[int, int]:
        j, q, dq = d.joint, self.arm.q[d.index], self.arm.dq[d.index]
        sw = c4.STATE_STATUSWORD[d.state] | c4.SW_REMOTE
        if d.state in (c4.State.READY_TO_SWITCH_ON, c4.State.SWITCHED_ON, c4.State.OPERATION_ENABLED,
                       c4.State.QUICK_STOP_ACTIVE):
            sw |= c4.SW_VOLTAGE_ENABLED
        mode = d.params[(0x6060, 0)]
        if d.state is c4.State.OPERATION_ENABLED and mode == c4.MODE_CST:
            sw |= c4.SW_FOLLOWS_TARGET
        rated = d.params[(0x6076, 0)] / 1000.0
        return {0x6041: sw, 0x6061: mode,
                0x6064: round(j.position_to_device(q) / c4.TWO_PI * j.encoder_increments_per_rev),
                0x606C: round(j.velocity_to_device(dq) / c4.TWO_PI * j.velocity_units_per_rev_s),
                0x6077: round(self._device_torque(d, self.arm.q, self.arm.dq) / rated * 1000.0),
                0x6040: d.cw, 0x6071: d.target}

    # --- the arm's side -------------------------------------------------------------------------
    def _device_torque(self, d: _Drive, q, dq) -> float:
        rated = d.params[(0x6076, 0)] / 1000.0
        if d.state is c4.State.QUICK_STOP_ACTIVE:
            t = -self.quick_stop_damping * d.joint.velocity_to_device(dq[d.index])
            return min(max(t, -rated), rated)
        if d.state is not c4.State.OPERATION_ENABLED or d.params[(0x6060, 0)] != c4.MODE_CST:
            return 0.0
        lim = d.params[(0x6072, 0)]
        return min(max(d.target, -lim), lim) * rated / 1000.0

    def joint_torques(self, q, dq, out) -> None:
        for d in self.drives:
            out[d.index] += d.joint.torque_to_joint(self._device_torque(d, q, dq))

    def held(self, k: int) -> bool:
        return self._by_index[k].state not in (c4.State.OPERATION_ENABLED, c4.State.QUICK_STOP_ACTIVE)

    # --- NMT, heartbeat, faults -----------------------------------------------------------------
    def _boot(self, d: _Drive, t: float) -> None:
        d.nmt, d.state, d.cw, d.target, d.rx = c4.NmtState.PRE_OPERATIONAL, c4.State.SWITCH_ON_DISABLED, 0, 0, None
        d.pending.append((c4.HEARTBEAT_BASE + d.joint.command_id, bytes((c4.NmtState.BOOT_UP,)), t))

    def _start_pdos(self, d: _Drive) -> None:
        """The PDOs as mapped now (CiA 301: the mapping is fixed while operational)."""
        d.tpdos = []
        for k in range(4):
            com, mapping = 0x1800 + k, 0x1A00 + k
            if com not in d.node.object_dictionary:
                continue
            cob = d.node.sdo[com][1].raw
            packer = _pdo_struct(d.node, mapping)
            if not cob & 0x80000000 and packer is not None:
                d.tpdos.append((cob & 0x7FF, *packer))
        for fid in [f for f, dd in self._by_rpdo.items() if dd is d]:
            del self._by_rpdo[fid]
        d.rpdo = None
        cob = d.node.sdo[0x1400][1].raw
        packer = _pdo_struct(d.node, 0x1600)
        if not cob & 0x80000000 and packer is not None:
            d.rpdo = (cob & 0x7FF, *packer)
            self._by_rpdo[cob & 0x7FF] = d

    def _fault(self, d: _Drive, code: int, t: float) -> None:
        if d.state in (c4.State.FAULT, c4.State.FAULT_REACTION_ACTIVE):
            return
        d.state, d.target = c4.State.FAULT, 0
        reg = 0x01
        for mask, value, bit in _REGISTER_BITS:
            if code & mask == value:
                reg |= bit
        d.node.sdo[0x1001].raw = reg
        d.pending.append((c4.EMCY_BASE + d.joint.command_id, c4.pack_emcy(code, reg), t))

    def inject_fault(self, k: int, code: int) -> None:
        """Drive ``k`` (0-based on this bus) faults with EMCY ``code`` (e.g. 0x2310 over current)."""
        self._fault(self.drives[k], code, self.clock())

    def _to(self, t: float) -> None:
        self.arm.advance_to(t)
        for d in self.drives:
            if d.state is c4.State.OPERATION_ENABLED:
                tmo = d.joint.timeout_s
                if tmo > 0 and t - d.last_rpdo_t > tmo:
                    self._fault(d, 0x8250, t)
                consumer = d.params[(0x1016, 1)]
                if consumer & 0xFFFF and t - d.last_host_hb_t > (consumer & 0xFFFF) / 1000.0:
                    self._fault(d, 0x8130, t)
                if self.velocity_limit_rad_s and abs(self.arm.dq[d.index]) > self.velocity_limit_rad_s:
                    self._fault(d, 0x8400, t)
            elif d.state is c4.State.QUICK_STOP_ACTIVE and abs(self.arm.dq[d.index]) < 1e-3:
                if 1 <= d.params[(0x605A, 0)] <= 4:
                    d.state = c4.State.SWITCH_ON_DISABLED

    def tick(self) -> list[tuple[int, bytes, float]]:
        """Every frame that fell due up to the clock (heartbeats, EMCY), in time order."""
        now = self.clock()
        self._to(now)
        out = []
        for k, d in enumerate(self.drives):
            period = d.params[(0x1017, 0)] / 1000.0
            while period > 0 and d.next_hb <= now + 1e-12:
                if d.nmt is not c4.NmtState.BOOT_UP:
                    d.pending.append((c4.HEARTBEAT_BASE + d.joint.command_id, bytes((d.nmt,)), d.next_hb))
                d.next_hb += period
            if k not in self.silent:
                out += d.pending
            d.pending = []
        out.sort(key=lambda f: f[2])
        return out

    # --- frames from the host -------------------------------------------------------------------
    def handle(self, frame_id: int, data: bytes) -> list[tuple[int, bytes, float]]:
        """One frame from the host; what the drives send in answer (SDO responses, TPDOs on
        SYNC), after what fell due meanwhile (:meth:`tick`), each with its time."""
        out = self.tick()
        now = self.clock()
        if frame_id == c4.NMT_ID:
            if len(data) == 2:
                for d in self.drives:
                    if data[1] in (0, d.joint.command_id):
                        self._nmt(d, data[0], now)
        elif frame_id == c4.SYNC_ID:
            for k, d in enumerate(self.drives):
                frames = self._sync(d, now)
                if k not in self.silent:
                    out += [(fid, b, now) for fid, b in frames]
        elif frame_id in self._by_sdo:
            d = self._by_sdo[frame_id]
            if len(data) == 8:
                d.node.sdo.on_request(frame_id, data, now)
                if self.drives.index(d) not in self.silent:
                    out += [(fid, b, now) for fid, b in self._outbox.frames]
                self._outbox.frames.clear()
        elif frame_id in self._by_rpdo:
            d = self._by_rpdo[frame_id]
            _, packer, _ = d.rpdo
            if d.nmt is c4.NmtState.OPERATIONAL and len(data) == packer.size:
                d.rx = packer.unpack(data)
                d.last_rpdo_t = now
        elif frame_id & 0x780 == c4.HEARTBEAT_BASE and len(data) == 1:
            for d in self.drives:
                consumer = d.params[(0x1016, 1)]
                if (consumer >> 16) & 0x7F == frame_id & 0x7F:
                    d.last_host_hb_t = now
        for d in self.drives:
            out += [f for f in d.pending if self.drives.index(d) not in self.silent]
            d.pending = []
        return out

    def _nmt(self, d: _Drive, cs: int, now: float) -> None:
        if cs == c4.NmtCommand.START:
            if d.nmt is not c4.NmtState.OPERATIONAL:
                self._start_pdos(d)
                d.last_rpdo_t = now
            d.nmt = c4.NmtState.OPERATIONAL
        elif cs == c4.NmtCommand.STOP:
            d.nmt = c4.NmtState.STOPPED
        elif cs == c4.NmtCommand.ENTER_PRE_OPERATIONAL:
            d.nmt = c4.NmtState.PRE_OPERATIONAL
        elif cs in (c4.NmtCommand.RESET_NODE, c4.NmtCommand.RESET_COMMUNICATION):
            self._boot(d, now)
        if d.nmt is not c4.NmtState.OPERATIONAL and d.state is c4.State.OPERATION_ENABLED:
            self._fault(d, 0x8100, now)  # the drive loses its PDOs while enabled (0x6007 = 1)

    def _sync(self, d: _Drive, now: float) -> list[tuple[int, bytes]]:
        if d.nmt is not c4.NmtState.OPERATIONAL:
            return []
        # the TPDOs hold the state at the SYNC; then the RPDO received before it is applied
        values = self._values(d)
        out = [(cob, packer.pack(*(values[i] for i in keys))) for cob, packer, keys in d.tpdos]
        if d.rx is not None:
            rx = dict(zip(d.rpdo[2], d.rx))
            cw = rx.get(0x6040, d.cw)
            if 0x6071 in rx:
                d.target = rx[0x6071]
            edge = cw & 0x80 and not d.cw & 0x80
            before = d.state
            if d.state is c4.State.FAULT:
                if edge:
                    d.state = c4.State.SWITCH_ON_DISABLED
                    d.node.sdo[0x1001].raw = 0
                    d.pending.append((c4.EMCY_BASE + d.joint.command_id, c4.pack_emcy(0), now))
            else:
                d.state = c4.command_state(d.state, cw)
            if before is not c4.State.OPERATION_ENABLED and d.state is c4.State.OPERATION_ENABLED:
                d.last_rpdo_t = now
            d.cw = cw
            d.rx = None
        return out


def host_network(drives: Cia402Drives, clock: Callable[[], float] | None = None) -> canopen.Network:
    """A ``canopen.Network`` wired to ``drives`` in-process, synchronously: every frame the host
    sends is handled at once and the drives' answers are fed back before ``send`` returns, so
    canopen's SDO client (which waits on a queue) gets its response without a thread."""
    clock = clock or drives.clock

    class _Wire:
        def __init__(self):
            self.network: canopen.Network | None = None
            self.sent: list[tuple[int, bytes]] = []

        def send(self, msg, timeout=None) -> None:
            self.sent.append((msg.arbitration_id, bytes(msg.data)))
            for fid, data, t in drives.handle(msg.arbitration_id, bytes(msg.data)):
                self.network.notify(fid, bytearray(data), t)

    wire = _Wire()
    net = canopen.Network(wire)
    wire.network = net
    return net
