"""The loop's drives side for hil-arm (protocol 1) on one bus: SYNC out, the replies in, the
torque commands, NMT, and the drives' start-up and shut-down.

:class:`~hil.loop.ControlLoop` is this side plus the schedule, the cycle and the record;
:class:`~hil.drive_loop.DriveLoop` replaces it with the drive lanes' (drives of the market, an
arm on several buses). A drives side provides to the loop:

- ``_open_drives()``: the codec, the sender (``sender.tripped``) and ``bus_health.state``;
- ``_exchange(timeout_ns) -> (replies, t_sync, t_served)``: one cycle's input, its q, dq, F_int
  and drive states also set on the loop;
- ``_send_commands(res) -> t_ns``, ``_send_stop()``, ``_nmt(command)``: frames out, the clock after;
- ``_serve_embedded()``, ``_warm_frames(tau, scratch_tx)``, ``startup(timeout_s)``, ``shutdown()``.

Needs from the loop: ``cfg``, ``protocol``, ``bus``, ``embedded``, ``recorder``, ``stage``,
``n_joints``, ``wall_offset_ns``, ``phase_timing``, ``operator``, ``safety``, ``model``,
``gain_check``, ``smoother``, ``_foreign_version``, ``prepare()`` and ``_warm_up()``.
"""
from __future__ import annotations

import time

import numpy as np

from drivers.bus_health import BusHealth
from drivers.cycle_frames import CycleCodec, TxCounters
from drivers.e2e import E2EStatus
from drivers.fast_bus import fast_bus
from drivers.frame import frames_of
from drivers.protocol import PROTOCOL_VERSION, DriveState, NmtCommand, TorqueMode
from drivers.replies import check_protocol_versions
from drivers.sender import SafeSender
from hil.errors import ConfigError, StartupError
from hil.operator import SOURCE_SAFETY, EventKind, Level
from hil.smoother import Smoother
from logs.schema import FRAME_FD, FRAME_REJECTED

# Enum members the cycle sends with, as module constants (as hil.loop's): a member looked up on
# its Enum class each cycle (``TorqueMode.TORQUE``) costs far more than a global read.
_TORQUE, _TORQUE_OFF = TorqueMode.TORQUE, TorqueMode.OFF


class HilArmDrives:
    """hil-arm's drives on the loop's one bus (the module doc: what a drives side provides)."""

    def _open_drives(self) -> None:
        """The drives' side: hil-arm protocol 1 on one bus (an arm on several buses, in other
        protocols, is hil.drive_loop.DriveLoop's). The per-cycle codec is the one place that
        knows the frames (classic or CAN FD packed); the collector decodes, supervises end to
        end and applies only valid frames, into the record's q, dq and F_int."""
        protocol, bus = self.protocol, self.bus
        if protocol.n_joints != self.n_joints:
            raise ConfigError(f"the arm has {self.n_joints} joints and the drives' protocol {protocol.n_joints}")
        self.codec = CycleCodec(protocol, fd=self.cfg.bus.fd)
        values = self.stage.values
        self.collector = self.codec.collector(out=(values.q, values.dq, values.f_int))
        self.tx = TxCounters()
        # Only the frames the codec makes for the controller go on the bus (drivers.sender.SafeSender).
        self.sender = SafeSender(bus, allowed_ids=self.codec.tx_ids())
        # The bus's ways to read what is waiting, looked up once (_receive).
        fast = fast_bus(bus)
        self._drain, self._recv_nowait = fast.drain, fast.recv_nowait
        self.bus_health = BusHealth()

    # --- bus helpers ---------------------------------------------------------------------------
    def _send_all(self, frames) -> int:
        """Send ``(frame_id, data)`` frames (CAN FD with bit-rate switch when longer than 8
        bytes, as ``CycleCodec.to_message``), as one batch; returns the clock after the last one
        [ns], which is also the time the recorder gets for them (one clock read per batch: in
        User-Mode Linux, where the vcan tests run, every clock read is a system call of 10-35 us)."""
        oks = self.sender.send_many(frames_of(frames))
        t_ns = time.monotonic_ns()
        if self.recorder is None or not frames:
            return t_ns
        self.stage.log_tx(frames, oks, t_ns + self.wall_offset_ns)
        return t_ns

    def _nmt(self, command: NmtCommand) -> None:
        self._send_all((self.codec.nmt_frame(command, 0, self.tx),))

    def _serve_embedded(self) -> None:
        if self.embedded is not None:
            target, target_bus = self.embedded
            target.serve(target_bus)

    def _take_all(self, msgs) -> None:
        """Received frames: an error frame updates the bus state; a data frame goes to the
        collector (decoded, checked end to end, applied if valid) and to the record. A frame
        with a generated feed (the collector's ``feeds``: every reply of a classic bus) is
        handed to it directly, any other to ``feed``."""
        feed, fast, observe = self.collector.feed, self.collector.feeds.get, self.bus_health.observe
        if self.recorder is None:
            for msg in msgs:
                if not (msg.is_error_frame and observe(msg)):
                    fid = msg.arbitration_id
                    f = fast(fid)
                    if f is not None:
                        f(msg.data)
                    else:
                        feed(fid, msg.data)
            return
        # The batch is logged as a whole when every frame was a data frame the end-to-end check
        # did not refuse (the loop stops at the first that is not); else frame by frame.
        ok = E2EStatus.OK
        it = iter(msgs)
        for msg in it:
            if msg.is_error_frame and observe(msg):
                break
            fid, data = msg.arbitration_id, msg.data
            f = fast(fid)
            status = f(data) if f is not None else feed(fid, data)
            if status is not ok and status is not None:
                break
        else:
            self.stage.log_rx(msgs)
            return
        # The frames before this one as they were; this one refused, or an error frame (not
        # logged); the rest frame by frame.
        rest = list(it)
        rows = [(m.timestamp, m.arbitration_id, FRAME_FD if m.is_fd else 0, m.data)
                for m in msgs[:len(msgs) - len(rest) - 1]]
        if not msg.is_error_frame:
            rows.append((msg.timestamp, fid, (FRAME_FD if msg.is_fd else 0) | FRAME_REJECTED, data))
        for msg in rest:
            if msg.is_error_frame and observe(msg):
                continue
            status = feed(msg.arbitration_id, msg.data)
            rows.append((msg.timestamp, msg.arbitration_id, (FRAME_FD if msg.is_fd else 0)
                         | (FRAME_REJECTED if status is not ok and status is not None else 0), msg.data))
        self.stage.log_rows(rows)

    def _receive(self, deadline_ns: int) -> None:
        """Feed replies to the collector: with the embedded target, what it sent in its turn;
        on a real bus, until every reply is in or ``deadline_ns``."""
        bus, take_all = self.bus, self._take_all
        if self.embedded is not None:  # the target has had its turn: every reply is in
            take_all(self._drain())
            return
        nowait = self._recv_nowait
        col = self.collector
        while not col.complete:
            # What has arrived costs one read a frame; the clock is read only to wait.
            msg = nowait()
            if msg is None:
                remaining = deadline_ns - time.monotonic_ns()
                if remaining <= 0:
                    return
                msg = bus.recv(timeout=remaining / 1e9)
                if msg is None:
                    return
            take_all((msg,))

    def _exchange(self, timeout_ns: int):
        """SYNC, the embedded target's turn, the replies: one cycle's input. Returns
        (CycleReplies, t_sync, t_served): the clock after SYNC left and after the embedded
        target's turn (t_sync without one, or when ``phase_timing`` is off)."""
        sync = self.codec.sync_frame(self.tx)
        t_sync = self._send_all((sync,))
        self.collector.start_cycle(self.tx[sync[0]])
        if self.embedded is not None:
            self._serve_embedded()
            t_served = time.monotonic_ns() if self.phase_timing else t_sync
        else:
            t_served = t_sync
        self._receive(t_sync + timeout_ns)
        # q, dq and F_int as the collector's arrays (the record's, see __init__): the cycle is done
        # with them before the next one feeds the collector
        r = self.collector.finish(views=True)
        self.q, self.dq, self.f_int, self.drive_state = r.q, r.dq, r.f_int, r.drive_state
        for hb in r.heartbeats:
            # At start-up check_protocol_versions refuses such drives; a drive swapped while
            # running is a drive fault for the safety stage (latched), not an exception.
            if hb.protocol_version != PROTOCOL_VERSION and not self._foreign_version:
                self._foreign_version = True
                self.operator.event(Level.ERROR, EventKind.DRIVE_FAULT, f"joint {hb.joint + 1} drive now speaks "
                                    f"protocol version {hb.protocol_version}; this controller speaks "
                                    f"{PROTOCOL_VERSION}", SOURCE_SAFETY)
        return r, t_sync, t_served

    def _send_commands(self, res) -> int:
        """The cycle's torque commands (and the disable the safety stage asks for) sent; the
        clock after the last [ns]."""
        out = self.codec.command_frames(res.tau, _TORQUE if res.torque_on else _TORQUE_OFF, self.tx)
        if res.disable:
            out = [*out, self.codec.nmt_frame(NmtCommand.DISABLE, 0, self.tx)]
        return self._send_all(out)

    def _send_stop(self) -> None:
        """Zero torque and the drives disabled, at once."""
        self._send_all([*self.codec.command_frames(np.zeros(self.n_joints), _TORQUE_OFF, self.tx),
                        self.codec.nmt_frame(NmtCommand.DISABLE, 0, self.tx)])

    # --- start-up and shut-down ----------------------------------------------------------------
    def startup(self, timeout_s: float = 1.0) -> None:
        """Read the arm's position with the drives disabled, check every drive's protocol
        version in its heartbeat, then enable the drives ([loop] enable_on_start; else they stay
        disabled until an operator's ``enable``)."""
        self.prepare()
        r, _, _ = self._exchange(int(timeout_s * 1e9))
        if not all(r.joint_fresh):
            bad = [f"joint {j + 1}: {st.value}" for j, st in enumerate(r.joint_status) if st is not E2EStatus.OK]
            raise StartupError(f"no valid joint state within {timeout_s} s of SYNC ({'; '.join(bad)})")
        self.smoother = self.operator.smoother = Smoother(self.cfg.controller, self.model.endpoint(self.q),
                                                          self.gain_check)
        self._warm_up()
        self.stage.compile_loggers()  # (of the SYNC and the replies: compiling waits for nobody yet)
        if not self.cfg.loop.enable_on_start:
            # No motion without an operator: the drives stay disabled, torque off, until an
            # ``enable`` command (Operator.safety_commands enables them, bumpless).
            self.safety.enabled = False
            check_protocol_versions(r.heartbeats, self.protocol.n_joints)
            self.drive_state = tuple(self.collector.drive_state)
            self.stage.discard()
            return
        self._nmt(NmtCommand.ENABLE)
        heartbeats = list(r.heartbeats)
        n = self.protocol.n_joints
        deadline = time.monotonic_ns() + int(timeout_s * 1e9)
        while time.monotonic_ns() < deadline:
            # Zero-torque commands keep the drives' watchdog fed until the first cycle.
            self._send_all(self.codec.command_frames(np.zeros(n), TorqueMode.OFF, self.tx))
            self._serve_embedded()
            self.collector.start_cycle(None)
            self._receive(time.monotonic_ns() + 2_000_000)
            heartbeats += self.collector.finish().heartbeats
            if all(s is DriveState.ENABLED for s in self.collector.drive_state):
                break
        check_protocol_versions(heartbeats, self.protocol.n_joints)
        self.drive_state = tuple(self.collector.drive_state)
        not_enabled = [f"joint {j + 1}: {s.name.lower()}" for j, s in enumerate(self.drive_state)
                       if s is not DriveState.ENABLED]
        if not_enabled:
            raise StartupError("drives did not enable: " + "; ".join(not_enabled))
        self.stage.discard()  # the start-up's frames are not part of any cycle record
        self.stage.compile_loggers()  # (of the commands sent while enabling)

    def _warm_frames(self, tau, scratch_tx) -> None:
        """The torque frames encoded as the cycle does, sent nowhere (_warm_up)."""
        frames_of(self.codec.command_frames(tau, TorqueMode.OFF, scratch_tx))

    def shutdown(self) -> None:
        """Torque off, drives disabled; the refusals not yet counted by an event, and the run's
        input counts, recorded."""
        self.operator.finish()
        n = self.protocol.n_joints
        self._send_all([*self.codec.command_frames(np.zeros(n), TorqueMode.OFF, self.tx),
                        self.codec.nmt_frame(NmtCommand.DISABLE, 0, self.tx)])
        self._serve_embedded()
        self.collector.start_cycle(None)
        self._receive(time.monotonic_ns() + 2_000_000)
        self.collector.finish()
