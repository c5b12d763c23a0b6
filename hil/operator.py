"""The operator's side of the loop: setpoints, commands, events and status over Zenoh.

A mixin of :class:`hil.loop.ControlLoop`, run on the loop's thread at the start of each cycle:
streamed setpoints are validated and handed to the smoother (or refused with a reason, which is
recorded and published on ``hil/<robot>/events``); command queries on ``hil/<robot>/cmd`` are
answered; enable / disable / reset_fault go to the safety stage through
:meth:`~hil.safety.SafetyStage.apply_commands` in one fixed order, with the bits recorded so that
replay re-runs them.
"""
from __future__ import annotations

import json
import time

from drivers.protocol import DriveState, NmtCommand
from hil.commands import parse_command, reply_error, reply_ok
from hil.errors import CommandError
from hil.payload import RECORD_TEXT_MAX, clip
from hil.safety import FAULT_NAMES
from logs.schema import COMMAND_DISABLE, COMMAND_ENABLE, COMMAND_RESET, log_message

RESET_TIMEOUT_CYCLES = 200  # a reset_fault waits this long for the drives to leave FAULT
# An event's source: the ``name`` of its /hil/log record (Foxglove: the component that produced
# it). A latched fault (stale_state, drive_fault...) is the safety stage's.
SOURCE_SAFETY, SOURCE_OPERATOR, SOURCE_DAEMON = "hil.safety", "hil.operator", "hil.daemon"


class OperatorMixin:
    """Needs from the loop: cfg, setpoints, smoother, safety, recorder, drive_state, cycles,
    counters (setpoints_accepted / _rejected, deadline_misses, rejected / missing frames),
    _pending, _reset_deadline, _last_health, _last_x, _last_setpoint_cycle, _stale_cycles,
    _setpoints_to_log (a list; the loop calls _log_setpoints() once its torques are out),
    events, and _nmt()."""

    def _drain_setpoints(self) -> None:
        # At most [zenoh] setpoints_per_cycle validated a cycle (the wait's polls count for the
        # cycle that follows): whatever a peer sends, the verdicts' cost a cycle is bounded. The
        # server keeps a stream's newest and counts the older ones it skips as superseded.
        # Bytes too: at most [zenoh] max_payload_bytes of them a cycle (one message of the
        # largest size, or many small ones), since a verdict's cost grows with its payload.
        budget, room = self._setpoint_budget, self._setpoint_bytes
        if budget <= 0 or room <= 0:
            return
        got = False
        msgs = self.setpoints.poll(budget, room, budget == self.cfg.zenoh.setpoints_per_cycle)
        if len(msgs) > budget:  # (a poll that ignores the limit: the newest are kept)
            self.setpoints_superseded += len(msgs) - budget
            msgs = msgs[-budget:]
        self._setpoint_budget = budget - len(msgs)
        for m in msgs:
            room -= m.size
        self._setpoint_bytes = room
        for m in msgs:
            self._take_setpoint(m)
            got = got or m.request is not None
        now = self.cycles
        if got:
            self._last_setpoint_cycle = now
        elif (now - self._last_setpoint_cycle > self._stale_cycles
              and any(self.smoother.target.v0.tolist())):  # (cheapest test first; any() of the list: 0.6 us less than ndarray.any())
            # A moving stream went silent: stop following V0, hold the pose where X0 is now.
            self.smoother.hold()
            self._event(3, "setpoint_stale", f"no setpoint for {self.cfg.controller.setpoint_timeout_s} s "
                        "while V0 != 0: holding the last pose", SOURCE_OPERATOR)

    def _input_counts(self) -> dict:
        """What the network sent and what became of it (status, the run's last event)."""
        server = self.setpoints
        return {"setpoints_accepted": self.setpoints_accepted, "setpoints_rejected": self.setpoints_rejected,
                "setpoints_superseded": self.setpoints_superseded + getattr(server, "superseded", 0),
                "commands_run": self.commands_run, "commands_refused": self.commands_refused}

    def _refused(self, kind: str, text: str) -> None:
        """A refusal's event, at most one a second of each kind (a flood of bad input must not
        become a flood of events): the first at once, those within the next second counted and
        their number carried by the next one (or by the run's last events, _report_refusals)."""
        w = self._refusal_windows.get(kind)
        if w is not None and self.cycles < w[0]:
            w[1] += 1
            return
        more = f" (and {w[1]} more refused since the last {kind} event)" if w is not None and w[1] else ""
        self._event(3, kind, text + more, SOURCE_OPERATOR)
        self._refusal_windows[kind] = [self.cycles + self._refusal_window_cycles, 0]

    def _report_refusals(self) -> None:
        """At the end of a run: the refusals no event has counted yet, and the input counts."""
        for kind, w in self._refusal_windows.items():
            if w[1]:
                self._event(3, kind, f"{w[1]} more refused since the last {kind} event", SOURCE_OPERATOR)
                w[1] = 0
        self._event(2, "input_counts", json.dumps(self._input_counts()), SOURCE_OPERATOR)

    # --- commands and events ------------------------------------------------------------------
    def event(self, level: int, kind: str, text: str, source: str) -> None:
        """Record, keep and publish an event from outside the loop (the daemon's reloads), on
        the loop's thread: see _event."""
        self._event(level, kind, text, source)

    def _event(self, level: int, kind: str, text: str, source: str) -> None:
        """Record (/hil/log), keep (``events``) and publish (``hil/<robot>/events``) an event.

        level: foxglove.Log's (2 INFO, 3 WARNING, 4 ERROR); kind: a word for machines, the
        message's prefix ("stale_state: ..."); source: the component, the record's ``name``
        (SOURCE_SAFETY, SOURCE_OPERATOR, SOURCE_DAEMON)."""
        t = time.time_ns()
        message = log_message(kind, text)
        ev = {"t_ns": t, "level": level, "name": source, "kind": kind, "message": message, "cycle": self.cycles}
        self.events.append(ev)
        del self.events[:-100]
        if self.recorder is not None:
            self.recorder.event(t, level, source, message)
        publish = getattr(self.setpoints, "publish_event", None)
        if publish is not None:
            publish(ev)

    def status(self) -> dict:
        sp = self.smoother.active if self.smoother is not None else None
        return {
            "robot": self.cfg.robot.name, "cycles": self.cycles, "rate_hz": self.cfg.loop.rate_hz,
            "deadline_misses": self.deadline_misses, "enabled": self.safety.enabled and not self.safety.latched,
            "stop_category": self.safety.category,
            "latched_faults": {FAULT_NAMES[f]: r for f, r in self.safety.latched.items()},
            "drives": [s.name.lower() for s in self.drive_state],
            "skipped_periods": self.skipped_periods, "schedule_gap_max_ms": self.gap_max_ns / 1e6,
            "rejected_frames": self.rejected_frames, "missing_frames": self.missing_frames,
            **self._input_counts(),
            "x": list(self._last_x),
            "setpoint": None if sp is None else {"x0": sp.x0.tolist(), "K": sp.K.tolist(), "B": sp.B.tolist(),
                                                 "M": sp.M.tolist(), "law": self.smoother.law.label},
        }

    def _handle_commands(self) -> None:
        poll = getattr(self.setpoints, "poll_commands", None)
        if poll is None:
            return
        for query in poll(self.cfg.zenoh.commands_per_cycle):
            try:
                reply = self._command(query)
            except Exception as exc:  # noqa: BLE001 - a command must never stop the loop
                # A bug a command found: that command refused (ERROR event), the loop goes on.
                self.commands_refused += 1
                text = f"command failed inside the controller ({type(exc).__name__}: {clip(str(exc))}); not run"
                self._event(4, "command_failed", text, SOURCE_OPERATOR)
                reply = reply_error(text)
            if reply is not None:
                self.setpoints.reply(query, reply)
        poll_status = getattr(self.setpoints, "poll_status", None)
        if poll_status is not None:
            for query in poll_status(1):
                self.setpoints.reply(query, reply_ok(**self.status()))

    def _command(self, query) -> bytes | None:
        """Run one command; returns the reply, or None when it is answered later."""
        limit = self.cfg.zenoh.max_payload_bytes
        payload = query.payload
        try:
            if payload is not None and len(payload) > limit:  # (refused before it is copied out of Zenoh)
                raise CommandError(f"command is {len(payload)} bytes; at most {limit} are allowed "
                                   "([zenoh] max_payload_bytes)")
            cmd = parse_command(payload.to_bytes() if payload is not None else b"", limit)
        except CommandError as exc:
            self.commands_refused += 1
            self._refused("command_refused", clip(str(exc)))
            return reply_error(clip(str(exc)))
        self.commands_run += 1
        if cmd.name == "status":
            return reply_ok(**self.status())
        if cmd.name == "setpoint":
            if self._setpoint_budget <= 0:
                self.setpoints_superseded += 1
                return reply_error(f"setpoint not taken: already {self.cfg.zenoh.setpoints_per_cycle} this "
                                   "cycle ([zenoh] setpoints_per_cycle); send it again")
            self._setpoint_budget -= 1
            msg = self.setpoints.verdict_of("cmd", cmd.args["setpoint"])
            self._take_setpoint(msg)
            return reply_ok(accepted=True) if msg.request is not None else reply_error(msg.error)
        if cmd.name == "reset_fault" and not self._pending["reset_fault"]:
            self._nmt(NmtCommand.RESET_FAULT)  # the drives first; our latches once they are clear
            self._reset_deadline = self.cycles + RESET_TIMEOUT_CYCLES
        self._pending[cmd.name].append(query)
        return None

    def _safety_commands(self) -> int:
        """Apply pending enable / disable / reset_fault to the safety stage; returns the bits."""
        p = self._pending
        bits = (COMMAND_DISABLE if p["disable"] else 0) | (COMMAND_ENABLE if p["enable"] else 0)
        if p["reset_fault"]:
            if not self._last_health.drive_fault:
                bits |= COMMAND_RESET
            elif self.cycles >= self._reset_deadline:
                for q in p["reset_fault"]:
                    self.setpoints.reply(q, reply_error("reset_fault: the drives still report FAULT "
                                                        f"after {RESET_TIMEOUT_CYCLES} cycles"))
                p["reset_fault"] = []
        if not bits:
            return 0
        for name, (ok, why) in self.safety.apply_commands(bits).items():
            if name == "enable" and ok:
                self.smoother.rebase(self._last_x)
                if any(s is not DriveState.ENABLED for s in self.drive_state):
                    self._nmt(NmtCommand.ENABLE)
            self._event(2 if ok else 3, name, why, SOURCE_OPERATOR)  # kind: the command
            reply = reply_ok(message=why) if ok else reply_error(f"{name} refused: {why}")
            for q in p[name]:
                self.setpoints.reply(q, reply)
            p[name] = []
        return bits

    def _take_setpoint(self, m) -> None:
        if m.request is not None:
            why = self.smoother.step_error(m.request, self.cfg.limits.max_x0_step_m)
            if why is not None:
                m = m._replace(request=None, error=why)
        if m.request is not None:
            self.smoother.apply(m.request)
            self.setpoints_accepted += 1
        else:
            self.setpoints_rejected += 1
        # Its record and, for a refusal, its event are made once the cycle's torques are out
        # (_log_setpoints): their JSON work (~20-40 us cold) is not between the poll and the torques.
        self._setpoints_to_log.append(m)

    def _log_setpoints(self) -> None:
        """The records (and refusal events) of the setpoints taken since the last call. A
        record holds the parsed setpoint, or (not JSON, or longer than RECORD_TEXT_MAX bytes)
        the start of its text and its size: at most [zenoh] setpoints_per_cycle records a cycle,
        each of bounded size."""
        for m in self._setpoints_to_log:
            if m.request is None:
                self._refused("setpoint_refused", m.error)
            if self.recorder is not None:
                if m.msg is not None and m.size <= RECORD_TEXT_MAX:
                    sp = m.msg
                else:
                    sp = {"raw": m.raw} if m.size <= RECORD_TEXT_MAX else {"raw": m.raw, "bytes": m.size}
                rec = {"accepted": m.request is not None, "error": m.error, "source": m.source, "setpoint": sp}
                try:
                    self.recorder.setpoint(m.t_ns, rec)
                except (ValueError, TypeError, RecursionError):  # not writable as JSON: its text
                    self.recorder.setpoint(m.t_ns, {**rec, "setpoint": {"raw": m.raw[:RECORD_TEXT_MAX]}})
        self._setpoints_to_log.clear()
