"""DriveLoop's start-up and shut-down: the drive lanes' configuration phase, before the cycles
and after them (hil.drive_loop: the cycles).

Start-up configures the CiA 402 drives over SDO (drivers.cia402_setup), then plays each lane's
bring-up up to its enable (:func:`~drivers.drive_protocol.split_at_enable`: presence,
configuration, DaMiao's ranges read and adopted, a zero-torque command that reads the arm), then
either the enable frames ([loop] enable_on_start) or one zero-torque round, so that the first
cycle has its feedback. The enable is not waited for in start-up: an ODrive reports closed loop
only in its next heartbeat (up to 100 ms), and an arm waiting that long at zero torque would sag;
the cycles hold it from the first one, and a joint that does not report enabled within the
bring-up's own time for it is a drive fault, with an event naming it (DriveFeedback._check_enabled).
Shut-down plays each lane's shut-down steps.

Needs from the loop (a DriveLoop): ``lanes``, ``ft``, ``buses``, ``twins``, ``cfg``, ``model``,
``operator``, ``safety``, ``stage``, ``gain_check``, ``_names``, ``_index``, ``_drains``,
``_clock_s``, and its ``_send_on``, ``_send_lanes``, ``_serve_embedded``, ``_receive``,
``_finish``, ``_make_routes``, ``_nmt``, ``_warm_up``, ``prepare``.
"""
from __future__ import annotations

import time

import numpy as np

from drivers.drive_protocol import FrameVerdict, SequenceRunner, split_at_enable
from drivers.frame import frames_of
from drivers.protocol import NmtCommand
from hil.errors import StartupError
from hil.operator import SOURCE_SAFETY, EventKind, Level
from hil.smoother import Smoother

_OK = FrameVerdict.OK


class DriveStartup:
    """DriveLoop's bring-up to the first cycle and its shut-down after the last (the module doc)."""

    def _play(self, sequences, what: str, required: bool = True, ft_steps=()) -> list[str]:
        """Play one sequence per lane (bring-up or shut-down steps), and the sensor's
        ``ft_steps``, together: their frames sent, the twins served, every bus read, until each
        is done; StartupError naming the lane and the step that failed (``required``), else its
        text in the notes returned."""
        runners = [SequenceRunner(steps, lane.protocol.waiting_for, lane.protocol.keepalive_frames)
                   for lane, steps in zip(self.lanes, sequences)]
        ft_runner = None if self.ft is None else SequenceRunner(ft_steps, self.ft.device.waiting_for)
        notes: list[str] = []
        while not all(r.done for r in runners) or (ft_runner is not None and not ft_runner.done):
            now = self._clock_s()
            if ft_runner is not None:
                frames = ft_runner.due(now)
                if frames:
                    self._send_on(self.ft.bus, frames)
            self._send_lanes([r.due(now) for r in runners])
            self._serve_embedded()
            self._receive(time.monotonic_ns() + 1_000_000)
            if self.twins is None:
                time.sleep(0.0005)
            now = self._clock_s()
            for r in runners:
                r.poll(now)
            if ft_runner is not None:
                ft_runner.poll(now)
        played = [(f"{lane.protocol.name} on {lane.channel}", r) for lane, r in zip(self.lanes, runners)]
        if ft_runner is not None:
            played.append((f"the F/T sensor ({self.ft.device.name}) on {self.ft.channel}", ft_runner))
        for who, r in played:
            notes += [f"{who}: {n}" for n in r.notes]
            if r.failed is not None:
                text = f"{what}, {who}: {r.failed}"
                if required:
                    raise StartupError(text)
                notes.append(text)
        return notes

    def _configure_over_sdo(self) -> None:
        """CiA 402 lanes: each drive's PDO mapping, mode (CST), SYNC period and heartbeats written
        and read back over SDO (drivers.cia402_setup) before the bring-up. canopen's SDO client
        runs over the lane's bus for this only, with its own reader thread, stopped before the
        loop reads the bus; with the embedded twins, over their in-process network."""
        from drivers.cia402_setup import DEFAULT_EDS, configure_all

        for lane in self.lanes:
            if lane.protocol.name != "cia402":
                continue
            joints = lane.protocol.joints
            if self.twins is not None:
                from sim_target.cia402_drive import host_network

                configure_all(host_network(self.twins.twin_of(lane.channel, "cia402")), joints, str(DEFAULT_EDS),
                              self.cfg.loop.rate_hz, lane.protocol.heartbeat_period_s)
                continue
            import can
            import canopen

            bus = self.buses[lane.bus]
            # A kernel-filtered bus (socketcan: the lanes' rx_ids) lets the drives' SDO answers
            # through while configuring, and only then.
            kept = getattr(bus, "filters", None)
            if kept:
                bus.set_filters([*kept, *({"can_id": i, "can_mask": 0x7FF, "extended": False}
                                          for i in sorted(lane.protocol.setup_ids()))])
            network = canopen.Network(bus)
            network.notifier = can.Notifier(bus, network.listeners, 0.1)
            try:
                configure_all(network, joints, str(DEFAULT_EDS), self.cfg.loop.rate_hz,
                              lane.protocol.heartbeat_period_s)
            finally:
                network.notifier.stop()
                if kept:
                    bus.set_filters(kept)
            self._drains[lane.bus]()  # (the SDO answers the thread did not take)

    def startup(self, timeout_s: float = 1.0) -> None:
        """Each lane's bring-up to torque off, the arm read, then the enable sent (module doc)."""
        self.prepare()
        self._configure_over_sdo()
        notes = self._play([split_at_enable(lane.protocol.bringup())[0] for lane in self.lanes], "bring-up",
                           ft_steps=() if self.ft is None else self.ft.device.bringup())
        for lane in self.lanes:
            adopt = getattr(lane.protocol, "adopt_registers", None)
            if adopt is not None:
                try:
                    notes += adopt()
                except Exception as exc:  # ConfigError: a motor that would misread every frame
                    raise StartupError(f"bring-up, {lane.protocol.name} on {lane.channel}: {exc}") from exc
        self._make_routes()  # (after the ranges a drive reported were adopted: its tables changed)
        for note in notes:
            self.operator.event(Level.WARNING, EventKind.DRIVE_FAULT, note, SOURCE_SAFETY)
        if self.twins is None:
            # A streamed drive's latest sample may be a period or two old when the last step
            # ended: the arm is read from what comes in over the next two feedback periods.
            periods = [j.feedback_period_s for lane in self.lanes if lane.protocol.name == "odrive"
                       for j in lane.protocol.joints]
            if periods:
                time.sleep(2 * max(periods))
            self._receive(time.monotonic_ns())
        r = self._finish()
        if not all(r.joint_fresh):
            bad = [f"joint {self._names[j]}: {st.value}" for j, st in enumerate(r.joint_status) if st is not _OK]
            raise StartupError(f"no valid joint state after the bring-up ({'; '.join(bad)})")
        if not r.ft_fresh:
            raise StartupError(f"no F/T sample from the {self.ft.device.name} sensor on {self.ft.channel} after "
                               "its bring-up (it streams once started: is it on that bus, at these IDs?)")
        self.q, self.dq, self.f_int, self.drive_state = r.q, r.dq, r.f_int, r.drive_state
        self.smoother = self.operator.smoother = Smoother(self.cfg.controller, self.model.endpoint(self.q),
                                                          self.gain_check)
        self._warm_up()
        self.stage.compile_loggers()
        if self.cfg.loop.enable_on_start:
            self._nmt(NmtCommand.ENABLE)
        else:
            # No motion without an operator: torque off until an ``enable`` command. One
            # zero-torque round, so that the first cycle has feedback (MIT answers commands only).
            self.safety.enabled = False
            self._send_lanes([lane.protocol.keepalive_frames(self._clock_s()) for lane in self.lanes])
        self.stage.discard()  # the start-up's frames are not part of any cycle record
        self.stage.compile_loggers()

    def _warm_frames(self, tau, scratch_tx=None) -> None:
        for lane, idx in zip(self.lanes, self._index):
            frames_of(lane.protocol.command_frames(np.asarray(tau)[idx], False))

    def shutdown(self) -> None:
        """Torque off and every drive disabled (each lane's shut-down, its steps' own time limits);
        the refusals not yet counted by an event, and the run's input counts, recorded."""
        self.operator.finish()
        self._play([lane.protocol.shutdown() for lane in self.lanes], "shut-down", required=False,
                   ft_steps=() if self.ft is None else self.ft.device.shutdown())



def enable_frames(protocol) -> list:
    """A protocol's enable: its own ``enable_frames``, else the frames of its bring-up's enabling
    steps (the steps from the first that waits for ENABLED on)."""
    own = getattr(protocol, "enable_frames", None)
    if own is not None:
        return list(own())
    out: list = []
    for step in split_at_enable(protocol.bringup())[1]:
        out += list(step.frames() if callable(step.frames) else step.frames)
    return out
