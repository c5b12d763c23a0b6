"""The operator's side of the loop: setpoints, commands, events and status.

:class:`Operator` is owned by :class:`hil.loop.ControlLoop` (``loop.operator``) and run on the
loop's thread: streamed setpoints are validated and handed to the smoother (or refused with a
reason, which is recorded and published as an event); command queries are answered;
enable / disable / reset_fault go to the safety stage through
:meth:`~hil.safety.SafetyStage.apply_commands` in one fixed order, with the bits recorded so that
replay re-runs them.

Its collaborators are explicit: an :class:`OperatorIO` (the network: :class:`hil.zenoh_io.ZenohLink`,
or :class:`NullOperatorIO` without one), the safety stage, the smoother (from the loop's
start-up on), the recorder (or None), the loop's way to send an NMT command, and a
:class:`LoopCounters` view of the loop for status.
"""
from __future__ import annotations

import json
import time
from enum import IntEnum, StrEnum
from typing import Callable, NamedTuple, Protocol

from drivers.protocol import DriveState, NmtCommand
from hil.commands import reply_error, reply_ok
from hil.config import Config
from hil.intake import SetpointMessage, verdict_of
from hil.live import NullLive
from hil.payload import RECORD_TEXT_MAX, clip
from hil.safety import FAULT_NAMES, Health
from logs.schema import COMMAND_DISABLE, COMMAND_ENABLE, COMMAND_RESET, Fault, log_message

RESET_TIMEOUT_CYCLES = 200  # a reset_fault waits this long for the drives to leave FAULT
EVENTS_KEPT = 100  # Operator.events: the newest this many
# An event's source: the ``name`` of its /hil/log record (Foxglove: the component that produced
# it). A latched fault (stale_state, drive_fault...) is the safety stage's.
SOURCE_SAFETY, SOURCE_OPERATOR, SOURCE_DAEMON = "hil.safety", "hil.operator", "hil.daemon"


class Level(IntEnum):
    """An event's level: foxglove.Log's numbers, as recorded."""

    INFO = 2
    WARNING = 3
    ERROR = 4


class EventKind(StrEnum):
    """An event's kind: the word for machines that starts its message ("stale_state: ...");
    docs/logs.md's event table."""

    # the latched faults (hil.safety FAULT_NAMES: a Fault's name in lower case), the safety stage's
    STALE_STATE = "stale_state"
    STALE_FT = "stale_ft"
    NON_FINITE = "non_finite"
    DRIVE_FAULT = "drive_fault"
    JOINT_LIMIT = "joint_limit"
    BUS_ERROR = "bus_error"
    SCHEDULE_SLIP = "schedule_slip"
    JOINT_SPEED = "joint_speed"
    OSCILLATION = "oscillation"
    ENDPOINT_SPEED = "endpoint_speed"
    CONTACT_FORCE = "contact_force"
    FT_OVERLOAD = "ft_overload"
    FORCE_OSCILLATION = "force_oscillation"
    FORCE_LOOP_GAIN = "force_loop_gain"
    LOOP_ERROR = "loop_error"  # an exception no part of the cycle expected: the loop stopped
    OPERATOR_LINK_LOST = "operator_link_lost"  # the process that speaks Zenoh is gone: holding
    # the operator's
    SETPOINT_STALE = "setpoint_stale"
    SETPOINT_REFUSED = "setpoint_refused"
    COMMAND_REFUSED = "command_refused"
    COMMAND_FAILED = "command_failed"
    INPUT_COUNTS = "input_counts"
    ENABLE = "enable"  # a command's result: the kind is the command
    DISABLE = "disable"
    RESET_FAULT = "reset_fault"
    # the daemon's
    RELOAD = "reload"

    @classmethod
    def of_fault(cls, fault: Fault) -> "EventKind":
        """The kind of a latched fault's event."""
        return cls(FAULT_NAMES[fault])


class Event(NamedTuple):
    """One event, as kept (``Operator.events``) and published (its JSON, fields in this order)."""

    t_ns: int  # wall clock
    level: Level
    name: str  # the component (SOURCE_*): the /hil/log record's name
    kind: EventKind
    message: str  # "<kind>: <text>" (logs.schema.log_message)
    cycle: int

    def to_json(self) -> bytes:
        return json.dumps(self._asdict()).encode()


class OperatorIO(Protocol):
    """The operator's network: what :class:`Operator` polls, answers and publishes, all from the
    loop thread. Every query a poll returns must get one ``reply()``."""

    superseded: int  # setpoints poll() skipped for a newer one of the same poll (never decoded)
    busy: int  # queries refused because the loop already had too many waiting (answered "busy")
    failure: str | None  # why the network can no longer be reached (its process died), else None
    pid: int | None  # the process that speaks to the network, when it is not the loop's (hil.rt)

    def poll(self, limit: int, max_bytes: int | None = None, first_may_exceed: bool = True) -> list[SetpointMessage]:
        """The newest setpoints waiting, validated: at most ``limit``, together at most
        ``max_bytes`` long (the newest always when ``first_may_exceed``)."""

    def poll_commands(self, limit: int) -> list:
        """At most ``limit`` command queries waiting, oldest first (each has ``.payload``)."""

    def poll_status(self, limit: int) -> list:
        """At most ``limit`` status reads waiting."""

    def command(self, query, limit: int) -> tuple:
        """A command query as (the Command, None, its setpoint's verdict or None: the caller
        makes it then), or (None, the refusal's reason, None): hil.commands.read_command's rules
        on a payload of at most ``limit`` bytes (a longer one is never copied)."""

    def reply(self, query, payload: bytes) -> None:
        """Answer ``query`` (once)."""

    def publish_state(self, state: dict) -> None:
        """The telemetry, [zenoh] state_rate_hz a second (:func:`state_message`)."""

    def publish_event(self, event: Event) -> None:
        """An event, as it is kept."""

    def apply_config(self, cfg) -> None:
        """A live reload's config: setpoints are validated against its limits from now on."""


class NullOperatorIO:
    """No network: nothing to poll, nowhere to publish (tests, and a loop without Zenoh)."""

    superseded = busy = 0
    failure = pid = None

    def poll(self, limit: int, max_bytes: int | None = None, first_may_exceed: bool = True) -> list:
        return []

    def poll_commands(self, limit: int) -> list:
        return []

    def poll_status(self, limit: int) -> list:
        return []

    def command(self, query, limit: int) -> tuple:
        raise ValueError("NullOperatorIO.command: it polls no queries, so there is none to read")

    def reply(self, query, payload: bytes) -> None:
        raise ValueError("NullOperatorIO.reply: it polls no queries, so there is none to answer")

    def publish_state(self, state: dict) -> None:
        pass

    def publish_event(self, event: Event) -> None:
        pass

    def apply_config(self, cfg) -> None:
        pass


class LoopCounters(Protocol):
    """What the operator reads of the loop (the loop itself is one): its figures for status,
    the drives' states, the last finite end-point and health."""

    cycles: int
    deadline_misses: int
    skipped_periods: int
    gap_max_ns: int
    rejected_frames: int
    missing_frames: int
    drive_state: tuple
    last_x: list
    last_health: Health


def state_message(cycle: int, t_ns: int, q, dq, x: list, x0, f_int, tau, stop_category: int,
                  fault_flags: int, replayed: bool = False) -> dict:
    """The hil/<robot>/state telemetry message (the loop's every Operator.state_every cycles, and
    hil replay --to-zenoh's from a record, with ``replayed``). Arrays as numpy arrays or lists."""
    msg = {"cycle": cycle, "t_ns": t_ns, "q": _as_list(q), "dq": _as_list(dq), "x": _as_list(x),
           "x0": _as_list(x0), "f_int": _as_list(f_int), "tau": _as_list(tau),
           "stop_category": stop_category, "fault_flags": fault_flags}
    if replayed:
        msg["replayed"] = True
    return msg


def _as_list(a) -> list:
    return a if a.__class__ is list else a.tolist()


class Operator:
    """Setpoint intake, commands, events and status, for one loop (see the module's doc)."""

    def __init__(self, cfg: Config, io: OperatorIO, safety, recorder, nmt: Callable[[NmtCommand], None],
                 loop: LoopCounters, task_dim: int):
        self.cfg, self.io, self.safety, self.recorder, self.loop = cfg, io, safety, recorder, loop
        self.task_dim = task_dim
        self._nmt = nmt
        self.smoother = None  # the loop's, from its start-up on (ControlLoop.startup)
        # The live view (hil.live.LiveServer, set as ControlLoop.live), or one that does nothing
        self.live = NullLive()
        self.events: list[Event] = []  # faults and command results, newest last (EVENTS_KEPT)
        self.setpoints_accepted = 0
        self.setpoints_rejected = 0
        self.setpoints_superseded = 0  # not validated: a newer one came in the same cycle
        self.commands_run = 0
        self.commands_refused = 0
        self.link_lost = False  # the operator link's process died (_link_lost)
        self._pending: dict[str, list] = {"enable": [], "disable": [], "reset_fault": []}
        self._reset_deadline = 0
        self._last_setpoint_cycle = 0
        self._stale_cycles = int(cfg.controller.setpoint_timeout_s * cfg.loop.rate_hz)
        self._setpoint_budget = cfg.zenoh.setpoints_per_cycle  # verdicts left for this cycle
        self._setpoint_bytes = cfg.zenoh.max_payload_bytes  # and their payloads' bytes
        self._refusal_windows: dict[str, list] = {}  # kind -> [cycle of the next event, counted since]
        self._refusal_window_cycles = max(1, int(round(cfg.loop.rate_hz)))  # one second
        self._to_log: list[SetpointMessage] = []  # taken, not yet recorded (_log_setpoints)
        # The operator's work on the loop thread, counted between two end_cycle()s (a cycle and
        # the wait before it): queries taken (commands, status reads) and setpoint verdicts. The
        # budgets bound it whatever the network sends: at most work_bound; work_max is the most
        # a cycle has had.
        self.work_bound = cfg.zenoh.setpoints_per_cycle + cfg.zenoh.commands_per_cycle + 1
        self.work_max = 0
        self._work = 0
        # hil/<robot>/state goes out on every state_every-th cycle: [zenoh] state_rate_hz as a
        # cycle count, computed once (the loop's one test a cycle is then k % state_every)
        self.state_every = cfg.zenoh.state_every(cfg.loop.rate_hz)

    # --- setpoints ------------------------------------------------------------------------------
    def drain_setpoints(self) -> None:
        """Take the setpoints waiting, within this cycle's budget (the loop calls it in the wait's
        spin and once in the cycle, after the replies)."""
        # At most [zenoh] setpoints_per_cycle validated a cycle (the wait's polls count for the
        # cycle that follows): whatever a peer sends, the verdicts' cost a cycle is bounded. The
        # link keeps a stream's newest and counts the older ones it skips as superseded.
        # Bytes too: at most [zenoh] max_payload_bytes of them a cycle (one message of the
        # largest size, or many small ones), since a verdict's cost grows with its payload.
        budget, room = self._setpoint_budget, self._setpoint_bytes
        if budget <= 0 or room <= 0:
            return
        got = False
        msgs = self.io.poll(budget, room, budget == self.cfg.zenoh.setpoints_per_cycle)
        if len(msgs) > budget:  # (a poll that ignores the limit: the newest are kept)
            self.setpoints_superseded += len(msgs) - budget
            msgs = msgs[-budget:]
        self._setpoint_budget = budget - len(msgs)
        self._work += len(msgs)
        for m in msgs:
            room -= m.size
        self._setpoint_bytes = room
        for m in msgs:
            self._take_setpoint(m)
            got = got or m.request is not None
        now = self.loop.cycles
        if got:
            self._last_setpoint_cycle = now
        elif (now - self._last_setpoint_cycle > self._stale_cycles
              and any(self.smoother.target.v0.tolist())):  # (cheapest first; any() of a list: 0.6 us less)
            # A moving stream went silent: stop following V0, hold the pose where X0 is now.
            self.smoother.hold()
            self.event(Level.WARNING, EventKind.SETPOINT_STALE, f"no setpoint for "
                       f"{self.cfg.controller.setpoint_timeout_s} s while V0 != 0: holding the last pose",
                       SOURCE_OPERATOR)

    def end_cycle(self) -> None:
        """Once a cycle's torques are out: the records of its setpoints, and the next cycle's
        budget (from its wait on)."""
        if self._to_log:
            self._log_setpoints()
        if self._work:
            if self._work > self.work_max:
                self.work_max = self._work
            self._work = 0
        self._setpoint_budget = self.cfg.zenoh.setpoints_per_cycle
        self._setpoint_bytes = self.cfg.zenoh.max_payload_bytes

    def _take_setpoint(self, m: SetpointMessage) -> None:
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
        # (end_cycle): their JSON work (~20-40 us cold) is not between the poll and the torques.
        self._to_log.append(m)

    def _log_setpoints(self) -> None:
        """The records (and refusal events) of the setpoints taken since the last call. A
        record holds the parsed setpoint, or (not JSON, or longer than RECORD_TEXT_MAX bytes)
        the start of its text and its size: at most [zenoh] setpoints_per_cycle records a cycle,
        each of bounded size."""
        for m in self._to_log:
            if m.request is None:
                self._refused(EventKind.SETPOINT_REFUSED, m.error)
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
        self._to_log.clear()

    # --- refusals, events, the run's end --------------------------------------------------------
    def input_counts(self) -> dict:
        """What the network sent and what became of it (status, the run's last event)."""
        return {"setpoints_accepted": self.setpoints_accepted, "setpoints_rejected": self.setpoints_rejected,
                "setpoints_superseded": self.setpoints_superseded + self.io.superseded,
                "commands_run": self.commands_run, "commands_refused": self.commands_refused}

    def _refused(self, kind: EventKind, text: str) -> None:
        """A refusal's event, at most one a second of each kind (a flood of bad input must not
        become a flood of events): the first at once, those within the next second counted and
        their number carried by the next one (or by the run's last events, finish)."""
        w = self._refusal_windows.get(kind)
        now = self.loop.cycles
        if w is not None and now < w[0]:
            w[1] += 1
            return
        more = f" (and {w[1]} more refused since the last {kind} event)" if w is not None and w[1] else ""
        self.event(Level.WARNING, kind, text + more, SOURCE_OPERATOR)
        self._refusal_windows[kind] = [now + self._refusal_window_cycles, 0]

    def finish(self) -> None:
        """At the end of a run: the setpoints not yet recorded, the refusals no event has counted
        yet, and the input counts."""
        self._log_setpoints()
        for kind, w in self._refusal_windows.items():
            if w[1]:
                self.event(Level.WARNING, kind, f"{w[1]} more refused since the last {kind} event", SOURCE_OPERATOR)
                w[1] = 0
        self.event(Level.INFO, EventKind.INPUT_COUNTS, json.dumps(self.input_counts()), SOURCE_OPERATOR)

    def event(self, level: Level, kind: EventKind, text: str, source: str) -> Event:
        """Record (/hil/log), keep (``events``) and publish (the io's ``publish_event``) an event.

        source: the component, the record's ``name`` (SOURCE_SAFETY, SOURCE_OPERATOR,
        SOURCE_DAEMON); the message is ``"<kind>: <text>"``."""
        t = time.time_ns()
        ev = Event(t, level, source, kind, log_message(kind, text), self.loop.cycles)
        self.events.append(ev)
        del self.events[:-EVENTS_KEPT]
        if self.recorder is not None:
            self.recorder.event(t, level, source, ev.message)
        self.io.publish_event(ev)
        self.live.event(ev)
        return ev

    def publish_state(self, state: dict) -> None:
        self.io.publish_state(state)

    # --- commands and status --------------------------------------------------------------------
    def status(self) -> dict:
        loop, safety = self.loop, self.safety
        sp = self.smoother.active if self.smoother is not None else None
        return {
            "robot": self.cfg.robot.name, "cycles": loop.cycles, "rate_hz": self.cfg.loop.rate_hz,
            "deadline_misses": loop.deadline_misses, "enabled": safety.enabled and not safety.latched,
            "stop_category": safety.category,
            "latched_faults": {FAULT_NAMES[f]: r for f, r in safety.latched.items()},
            "drives": [s.name.lower() for s in loop.drive_state],
            "skipped_periods": loop.skipped_periods, "schedule_gap_max_ms": loop.gap_max_ns / 1e6,
            "rejected_frames": loop.rejected_frames, "missing_frames": loop.missing_frames,
            **self.input_counts(),
            "commands_busy": self.io.busy, "operator_link_lost": self.link_lost,
            "x": list(loop.last_x),
            "torque_limit_nm": list(self.cfg.limits.torque_nm),  # (what hil watch draws the torques against)
            "setpoint": None if sp is None else {"x0": sp.x0.tolist(), "K": sp.K.tolist(), "B": sp.B.tolist(),
                                                 "M": sp.M.tolist(), "law": self.smoother.law.label},
            # drives of the market ([[joint]] tables): each joint's protocol, bus, fault, temperatures
            **({"joints": loop.joint_details()} if hasattr(loop, "joint_details") else {}),
        }

    def handle_commands(self) -> None:
        """At the start of a cycle: at most [zenoh] commands_per_cycle commands run, one status
        read answered."""
        io = self.io
        if io.failure is not None and not self.link_lost:
            self._link_lost(io.failure)
        queries = io.poll_commands(self.cfg.zenoh.commands_per_cycle)
        if queries:
            self._work += len(queries)
        for query in queries:
            try:
                reply = self._command(query)
            except Exception as exc:  # noqa: BLE001 - a command must never stop the loop
                # A bug a command found: that command refused (ERROR event), the loop goes on.
                self.commands_refused += 1
                text = f"command failed inside the controller ({type(exc).__name__}: {clip(str(exc))}); not run"
                self.event(Level.ERROR, EventKind.COMMAND_FAILED, text, SOURCE_OPERATOR)
                reply = reply_error(text)
            if reply is not None:
                io.reply(query, reply)
        for query in io.poll_status(1):
            self._work += 1
            io.reply(query, reply_ok(**self.status()))

    def _command(self, query) -> bytes | None:
        """Run one command; returns the reply, or None when it is answered later."""
        # (parsed where it was received: in the operator link's process, off the loop's CPU)
        cmd, why, sp = self.io.command(query, self.cfg.zenoh.max_payload_bytes)
        if cmd is None:
            self.commands_refused += 1
            self._refused(EventKind.COMMAND_REFUSED, why)
            return reply_error(why)
        self.commands_run += 1
        if cmd.name == "status":
            return reply_ok(**self.status())
        if cmd.name == "setpoint":
            if self._setpoint_budget <= 0:
                self.setpoints_superseded += 1
                return reply_error(f"setpoint not taken: already {self.cfg.zenoh.setpoints_per_cycle} this "
                                   "cycle ([zenoh] setpoints_per_cycle); send it again")
            self._setpoint_budget -= 1
            msg = sp if sp is not None else verdict_of(self.cfg, self.task_dim, "cmd", cmd.args["setpoint"])
            self._take_setpoint(msg)
            return reply_ok(accepted=True) if msg.request is not None else reply_error(msg.error)
        if cmd.name == "reset_fault" and not self._pending["reset_fault"]:
            self._nmt(NmtCommand.RESET_FAULT)  # the drives first; our latches once they are clear
            self._reset_deadline = self.loop.cycles + RESET_TIMEOUT_CYCLES
        self._pending[cmd.name].append(query)
        return None

    def _link_lost(self, why: str) -> None:
        """The operator link's process is gone: no setpoint, command or status can arrive any
        more, so no one on the network could stop the arm. The defined reaction: hold the pose
        where X0 is now (as a stale setpoint stream does) and an ERROR event; the safety stage
        and the drives go on as they are (a disable from here is still a local stop)."""
        self.link_lost = True
        if self.smoother is not None:
            self.smoother.hold()
        self.event(Level.ERROR, EventKind.OPERATOR_LINK_LOST, f"{why}; no setpoint or command can arrive: "
                   "holding the pose where X0 is now", SOURCE_OPERATOR)

    def safety_commands(self) -> int:
        """Apply pending enable / disable / reset_fault to the safety stage; returns the bits."""
        p = self._pending
        bits = (COMMAND_DISABLE if p["disable"] else 0) | (COMMAND_ENABLE if p["enable"] else 0)
        if p["reset_fault"]:
            if not self.loop.last_health.drive_fault:
                bits |= COMMAND_RESET
            elif self.loop.cycles >= self._reset_deadline:
                for q in p["reset_fault"]:
                    self.io.reply(q, reply_error("reset_fault: the drives still report FAULT "
                                                 f"after {RESET_TIMEOUT_CYCLES} cycles"))
                p["reset_fault"] = []
        if not bits:
            return 0
        for name, (ok, why) in self.safety.apply_commands(bits).items():
            if name == "enable" and ok:
                self.smoother.rebase(self.loop.last_x)
                if any(s is not DriveState.ENABLED for s in self.loop.drive_state):
                    self._nmt(NmtCommand.ENABLE)
            self.event(Level.INFO if ok else Level.WARNING, EventKind(name), why, SOURCE_OPERATOR)
            reply = reply_ok(message=why) if ok else reply_error(f"{name} refused: {why}")
            for q in p[name]:
                self.io.reply(q, reply)
            p[name] = []
        return bits
