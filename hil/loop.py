"""The fixed-rate control loop: SYNC, collect replies, law, safety, torques, record.

Timing: cycle k starts at t0 + k·T on CLOCK_MONOTONIC (absolute deadlines, no drift). The loop
sleeps until ``spin_us`` before the start, then spins. A cycle whose torque frames leave after
its period has ended is an overrun: counted with its size, recorded in that cycle's record, never
absorbed. A cycle that ends more than half a period into the next slot makes the loop skip to
the next period boundary rather than run cycles back to back; skipped slots are counted. (On
this project's VMs the vCPU itself stalls for 1-7 ms a few times a second — measured with a bare
spin loop — and each such stall is one overrun and a few skipped slots.)

Nothing on this thread blocks except the bus: setpoints are polled from Zenoh's own FIFO (no
Python callback thread competes for the GIL) in the wait's spin and once in the cycle, after
its replies (``_spin_polling``); records leave through the non-blocking
:class:`~logs.recorder.Recorder`.

The cycle record is built where its parts are made, in one staged ring record
(:class:`logs.stage.CycleStage`, ``stage``): the reply collector writes q, dq and F_int into
its values, the stiffness law its terms, the safety stage the limited torque, every batch of
frames sent or received is logged into it as it goes, and its hand-off after the torques hands
the whole record over, one copy into the ring.
"""
from __future__ import annotations

import copy
import math
import sys
import time

import can
import numpy as np

from control.laws import Law
from drivers.bus_health import BusState
from drivers.cycle_frames import TxCounters
from drivers.protocol import DriveState, FtStatus, Protocol
from hil import reload, rt
from hil.arm_drives import HilArmDrives
from hil.config import Config
from hil.controller import Controller, check_config_gains, gain_check
from hil.loop_stats import LoopStats, LoopSummary
from hil.operator import SOURCE_SAFETY, EventKind, Level, NullOperatorIO, Operator, OperatorIO, state_message
from hil.safety import Health
from hil.schedule import next_slot
from hil.smoother import Smoother
from logs.recorder import Recorder
from logs.schema import (
    HEALTH_BUS_ERROR,
    HEALTH_DRIVE_FAULT,
    HEALTH_FT_FRESH,
    HEALTH_FT_SATURATED,
    HEALTH_SCHEDULE_SLIP,
    HEALTH_STATE_FRESH,
    CycleLayout,
    Fault,
)
from logs.stage import CycleStage

WARM_UP_ROUNDS = 50  # computations of a cycle run before the drives are enabled (_warm_up)
# Setpoints are polled in the wait's spin every EARLY_POLL_EVERY_NS until this long before the
# deadline (ControlLoop._spin_polling), and once more in the cycle after its replies.
EARLY_POLL_GUARD_US = 60
EARLY_POLL_GUARD_NS = EARLY_POLL_GUARD_US * 1000
EARLY_POLL_EVERY_NS = 20_000


# The 32 Health values, by their record's health bits (logs.schema HEALTH_*, which are Health's
# five flags as the bits 1, 2, 4, 8, 16 in its order): the cycle makes the bits, then takes the Health.
if (HEALTH_STATE_FRESH, HEALTH_FT_FRESH, HEALTH_DRIVE_FAULT, HEALTH_BUS_ERROR) != (1, 2, 4, 8):
    raise ImportError("hil.loop: the health bits (logs.schema HEALTH_*) are no longer 1, 2, 4, 8 in Health's order")
if HEALTH_SCHEDULE_SLIP != 16 or Health._fields[4] != "schedule_slip" or HEALTH_FT_SATURATED != 32 \
        or Health._fields[5] != "ft_saturated":
    raise ImportError("hil.loop: the schedule-slip health bit is no longer 16, Health's fifth flag")
_HEALTHS = tuple(Health(*(bool(bits & (1 << i)) for i in range(6))) for bits in range(64))
# Enum members the cycle tests, as module constants: a member looked up on its Enum class
# (``BusState.ERROR_ACTIVE``) costs ~850 instructions a time, a module constant ~50.
_ERROR_ACTIVE, _DRIVE_FAULT = BusState.ERROR_ACTIVE, DriveState.FAULT
_FT_SATURATED = FtStatus.SATURATED
_SCHEDULE_SLIP = Fault.SCHEDULE_SLIP


class ControlLoop(HilArmDrives):
    """The schedule (run), the cycle, the record and the operator side, over hil-arm's drives on
    one bus (hil.arm_drives.HilArmDrives; hil.drive_loop.DriveLoop: over the drive lanes)."""

    def __init__(self, cfg: Config, controller: Controller, protocol: Protocol, bus: can.BusABC,
                 recorder: Recorder | None, io: OperatorIO | None = None, embedded=None):
        """io: the operator's network (a hil.zenoh_io.ZenohLink; None: no network, NullOperatorIO).
        embedded: optional (SimTarget, its bus), served from this thread right after SYNC."""
        self.cfg, self.controller, self.protocol, self.bus = cfg, controller, protocol, bus
        self.recorder, self.embedded = recorder, embedded
        self.model = controller.model
        # What gains the loop renders at its rate on this arm: the config's own (refused at
        # construction, ConfigError), every setpoint's and every reload's (control/rendering.py)
        self.gain_check = gain_check(cfg, self.model)
        check_config_gains(cfg, self.gain_check)
        n, m = self.model.nv, self.model.task_dim
        self.n_joints = n
        self.layout = CycleLayout(n, m)
        # The cycle's record, staged where its parts are made (logs.stage.CycleStage)
        self.stage = CycleStage(self.layout, recorder)
        self._open_drives()
        self.q = np.zeros(n)
        self.dq = np.zeros(n)
        self.f_int = np.zeros(6)
        self.drive_state: tuple = (DriveState.BOOT,) * n
        self._pulses = None
        if embedded is not None and getattr(embedded[0], "plant", None) is not None and embedded[0].plant.pulses:
            self._pulses = embedded[0].plant.pulses
        self._last_pulse = None
        self.smoother: Smoother | None = None
        self.period_ns = cfg.loop.period_ns
        self.phase_timing = cfg.loop.phase_timing
        self.dt_s = self.period_ns / 1e9
        self.spin_ns = int(cfg.loop.spin_us * 1e3)
        # Setpoints taken in the wait's spin, up to EARLY_POLL_GUARD_US before the deadline (none
        # when the spin is shorter than that): see _spin_polling.
        self.early_poll_ns = EARLY_POLL_GUARD_NS if self.spin_ns > EARLY_POLL_GUARD_NS else 0
        self.reply_timeout_ns = int(cfg.loop.reply_timeout_us * 1e3)
        self.wall_offset_ns = time.time_ns() - time.monotonic_ns()
        self.safety = controller.safety
        self.last_health = Health(True, True, False, False)
        self._foreign_version = False  # a heartbeat with another protocol version was seen
        self.last_x: list[float] = [0.0] * self.model.task_dim  # the last finite x (a list: see cycle)
        self.rt_report: rt.RtReport | None = None
        self._prepared = False
        # A gap between two cycles' torque commands longer than [safety] max_cycle_gap_ms latches
        # schedule_slip (the drives' watchdog would cut torque): known at the wake-up after it,
        # before that cycle's torques, or (a stall inside a cycle) once that cycle's torques are out.
        self.stats = LoopStats(self.period_ns, cfg.loop.rate_hz, int(round(cfg.safety.max_cycle_gap_ms * 1e6)))
        self.rejected_frames = 0
        self.missing_frames = 0
        self._gap_text = ""  # the last slip's description, for its event
        self.loop_error: str | None = None  # set when an unexpected exception stopped the loop
        # Setpoints, commands, events and status (the loop is its LoopCounters view)
        self.operator = Operator(cfg, NullOperatorIO() if io is None else io, self.safety, recorder, self._nmt,
                                 self, self.model.task_dim)
        self.live = self.operator.live  # (a NullLive until the service sets its LiveServer: see live)

    @property
    def live(self):
        """The live view (hil.live.LiveProcess; a NullLive when off): set it before prepare(),
        so the real-time settings move its threads off the loop's CPU. The operator holds it
        (its events go there too); the cycle offers its record and status."""
        return self.operator.live

    @live.setter
    def live(self, live) -> None:
        self.operator.live = live
        self._live_cycle_due = live.cycle_due  # (looked up once: the cycle calls it every cycle)

    # The operator's input counts, as the summary reports them
    @property
    def setpoints_accepted(self) -> int:
        return self.operator.setpoints_accepted

    @property
    def setpoints_rejected(self) -> int:
        return self.operator.setpoints_rejected

    def _input_counts(self) -> dict:
        return self.operator.input_counts()

    # --- start-up: the warm-up, which each drives side's startup runs before the enable ------------
    def _warm_up(self, rounds: int = WARM_UP_ROUNDS) -> None:
        """Run the cycle's computations on the state just read, nothing sent and nothing kept,
        before the drives are enabled. The first runs of a code path are slow (its pages faulted
        in, the interpreter's caches filled, numpy's and Pinocchio's first calls): in User-Mode
        Linux the first cycles took 3-16 ms, and with the drives' 20 ms watchdog running from
        ENABLE the first torque command came too late. Every law is run (a setpoint may switch)."""
        smoother, safety = copy.deepcopy(self.smoother), copy.deepcopy(self.safety)
        scratch_tx = TxCounters()
        health = Health(True, True, False, False)
        q, dq, f_int = self.q, self.dq, self.f_int
        for i in range(rounds):
            sp = smoother.step(self.dt_s)
            law = tuple(Law)[i % len(Law)]
            wrench, posture = smoother.wrench, smoother.posture_args(q)
            terms = self.controller.law(q, dq, f_int, sp, law, wrench, posture, out=self.stage.values)
            res = safety.step(terms.tau, q, dq, terms.tau_gravity, health, v_task=terms.v, f_int=f_int)
            self._warm_frames(res.tau, scratch_tx)
            if self.recorder is not None:  # the hand-off's Python steps (cycle), nothing handed over
                self.stage.set_static(sp, law, wrench, posture)
                self.stage.pack_values(0.0, 0.0, (q, dq, f_int), terms, sp, res.tau, law, wrench, posture)

    # --- the cycle -----------------------------------------------------------------------------
    def cycle(self, k: int, t_start_ns: int) -> None:
        t_wake = time.monotonic_ns()
        stats = self.stats
        gap = stats.wake(t_wake)  # (0 unless longer than the watchdog allows)
        slip = gap > 0
        if slip:
            self._gap_text = (f"{gap / 1e6:.1f} ms without a torque command (cycle {k}), longer than "
                              f"[safety] max_cycle_gap_ms = {self.cfg.safety.max_cycle_gap_ms:g} ms")
        operator = self.operator
        operator.handle_commands()
        cmd_bits = operator.safety_commands()
        r, t_sync, t_served = self._exchange(self.reply_timeout_ns)
        timed = self.phase_timing
        t_decoded = time.monotonic_ns() if timed else 0
        # Setpoints are taken as late as they can be: one that arrived during SYNC, the target's
        # turn or the replies is in this cycle's torques.
        operator.drain_setpoints()
        rejected, missing = r.rejected, r.missing
        self.rejected_frames += rejected
        self.missing_frames += missing
        bus_error = self.sender.tripped or self.bus_health.state is not _ERROR_ACTIVE
        drive_fault = self._foreign_version or _DRIVE_FAULT in r.drive_state
        # The record's health bits (logs.schema HEALTH_*, in Health's order, checked on import) and
        # the Health of those bits from a table (no named tuple made, no look-up of its bits)
        health_bits = (all(r.joint_fresh) + 2 * r.ft_fresh + 4 * drive_fault + 8 * bus_error + 16 * slip
                       + 32 * (r.ft_sensor is _FT_SATURATED))
        health = _HEALTHS[health_bits]
        sp = self.smoother.step(self.dt_s)
        law = self.smoother.law
        t_setpoints = time.monotonic_ns() if timed else 0
        wrench = self.smoother.wrench
        posture = self.smoother.posture_args(self.q)
        # Controller.compute is these two steps; the loop times them apart (replay uses compute,
        # and its bit-exact tests hold the two paths together).
        stage = self.stage
        terms = self.controller.law(self.q, self.dq, self.f_int, sp, law, wrench, posture, out=stage.values)
        t_law = time.monotonic_ns() if timed else 0
        res = self.safety.step(terms.tau, self.q, self.dq, terms.tau_gravity, health, out=stage.values.tau_limited,
                               v_task=terms.v, f_int=self.f_int, law=law, inertia=sp.M)
        t_safety = time.monotonic_ns() if timed else 0
        flags = res.flags
        for fault, reason in res.new_faults:
            if fault is _SCHEDULE_SLIP:
                reason = self._gap_text
            operator.event(Level.ERROR, EventKind.of_fault(fault),
                           f"{reason}; stop category {self.safety.spec.reactions[fault]}", SOURCE_SAFETY)
        t_end = self._send_commands(res)
        operator.end_cycle()
        overrun, late_us, compute_us = stats.cycle(k, t_start_ns, t_wake, t_end, slip)
        # The last finite end-point, as floats (x may be the record's, rewritten next cycle): one tolist, two uses
        x = terms.x.tolist()
        if math.isfinite(sum(x)) or all(map(math.isfinite, x)):  # a finite sum: every x is (cheap test first)
            self.last_x = x
        self.last_health = health
        if timed:
            stats.phases(t_wake, t_sync, t_served, t_decoded, t_setpoints, t_law, t_safety, t_end)
        live_due = self._live_cycle_due(t_start_ns)  # (False with the live view off: NullLive)
        staged = False
        if self.recorder is not None:
            # Whether the hand-off sends the record staged whole (its header packed in place),
            # which the live view then copies; else it is packed for the view (_offer_live).
            staged = live_due and terms.tau is stage.values.tau_cmd and not stage._spill
            t_record = time.monotonic_ns() if timed else 0
            stage.hand_off(k, t_start_ns, t_start_ns + self.wall_offset_ns, flags, rejected, missing, overrun,
                           health_bits, cmd_bits, res.category, late_us, compute_us, terms, sp, res.tau, law, wrench,
                           posture, (self.q, self.dq, self.f_int))
            if timed:  # the hand-off alone: completing the record, copying it out
                stats.record_ns.append(time.monotonic_ns() - t_record)
        if live_due:
            self._offer_live(staged, (k, t_start_ns, t_start_ns + self.wall_offset_ns, flags, rejected, missing,
                                      overrun, health_bits, cmd_bits, res.category),
                             late_us, compute_us, terms, sp, res.tau, law, wrench, posture)
        if self._pulses is not None:
            self._record_perturbation(k, t_start_ns)
        if k % operator.state_every == 0:  # ([zenoh] state_rate_hz, as cycles)
            operator.publish_state(state_message(k, t_start_ns + self.wall_offset_ns, self.q, self.dq, x, sp.x0,
                                                 self.f_int, res.tau, res.category, int(flags)))
            operator.live.offer_state(operator.status, t_start_ns)
        if stage.to_compile:  # frame loggers for shapes seen this cycle, now that its torques are out
            stage.compile_loggers()

    def _offer_live(self, staged: bool, header: tuple, late_us, compute_us, terms, sp, tau_limited, law, wrench,
                    posture) -> None:
        """A /hil/cycle sample is due: the record the recorder just took, staged whole, or (no
        recorder, another law, frames spilled past the stage) this cycle's values packed as
        the recorder packs them (CycleStage.pack_values: the same bytes), with its header."""
        live = self.operator.live
        if staged:
            live.offer_cycle(self.stage.record, header[1])
            return
        k, t_mono, t_wall, flags, rejected, missing, overrun, health, commands, category = header
        values = self.stage.pack_values(late_us, compute_us, (self.q, self.dq, self.f_int), terms, sp, tau_limited,
                                        law, wrench, posture)
        live.offer_cycle(values, t_mono, (k, t_mono, t_wall, int(flags), min(rejected, 65535), min(missing, 65535),
                                          overrun, health, commands, int(category)))

    def _record_perturbation(self, k: int, t_start_ns: int) -> None:
        """The embedded sim's scripted push, recorded when it changes (``/hil/perturbation``):
        the force that acts from this cycle's state sample on (the plant's time is that sample's)."""
        plant = self.embedded[0].plant
        f = plant.pulse_force(plant.t)
        if self._last_pulse is None or np.any(f != self._last_pulse):
            self._last_pulse = f.copy()
            m = self.model.task_dim
            task = [f[0], f[1]] if m == 2 else [f[0], f[1], 0.0] if m == 3 else list(f[:3]) + [0.0] * 3
            if self.recorder is not None:
                self.recorder.perturbation(t_start_ns + self.wall_offset_ns, task, cycle=k)

    def prepare(self) -> None:
        """Real-time settings and a frozen heap, before the drives are enabled (slow steps such
        as gc.collect must not fall between enabling and the first torque command, or the
        drives' watchdog trips). Idempotent; undone by :meth:`unprepare`."""
        if self._prepared:
            return
        self._old_switch = sys.getswitchinterval()
        sys.setswitchinterval(0.0005)
        lc = self.cfg.loop
        cpu = None if lc.cpu_affinity == "off" else rt.loop_cpu(None if lc.cpu_affinity == "auto" else lc.cpu_affinity)
        helpers = {"MCAP writer": None if self.recorder is None else self.recorder.proc.pid,
                   "live view": self.operator.live.pid, "operator link": self.operator.io.pid}
        self.rt_report = rt.apply(cpu, lc.sched_fifo_priority, lc.lock_memory, helpers,
                                  lc.cpu_dma_latency_us, owner=self.cfg.robot.name)
        self._prepared = True

    def unprepare(self) -> None:
        if self._prepared:
            sys.setswitchinterval(self._old_switch)
            rt.restore()
            self._prepared = False

    def apply_live_config(self, new: Config) -> Config:
        """Take a reloaded config's [controller], [limits] and [safety] from the next cycle on,
        recorded with that cycle; returns the config now running (hil.reload.apply_live_config).
        Call it between cycles (a run's hook)."""
        return reload.apply_live_config(self, new)

    def run(self, duration_s: float | None = None, stop=None, hook=None, hook_every: int = 50) -> LoopSummary:
        """Run cycles for ``duration_s`` (or until ``stop`` is set, or ``hook(self)`` returns
        True; the hook runs on this thread every ``hook_every`` cycles). Returns statistics."""
        self.prepare()
        period, spin, stats = self.period_ns, self.spin_ns, self.stats
        t_first = time.monotonic_ns()  # at once: the drives were just enabled, their watchdog runs
        t_end = None if duration_s is None else t_first + int(round(duration_s * 1e9))
        t_next = t_first
        k = 0
        try:
            while (t_end is None or t_next < t_end) and not (stop is not None and stop.is_set()):
                rem = t_next - time.monotonic_ns() - spin
                if rem > 0:
                    time.sleep(rem / 1e9)  # clock_nanosleep to an absolute time: never early
                if spin:
                    if self.early_poll_ns:
                        self._spin_polling(t_next)
                    else:
                        while time.monotonic_ns() < t_next:
                            pass
                try:
                    self.cycle(k, t_next)
                    k += 1
                    if hook is not None and k % hook_every == 0 and hook(self):
                        break
                except Exception as exc:  # noqa: BLE001 - an unexpected exception is a fault, not a traceback
                    self._loop_failed(exc, k)
                    break
                # The next slot from the torques' time (no clock read); a late cycle skips slots
                t_next, skipped = next_slot(t_next, stats.t_torques, period, t_end)
                if skipped:
                    stats.skipped_periods += skipped
        finally:
            self.unprepare()
        elapsed = (time.monotonic_ns() - t_first) / 1e9
        return self.summary(elapsed)

    def _loop_failed(self, exc: Exception, k: int) -> None:
        """An exception no part of the cycle expected: a fault with a stop. Torque off and the
        drives disabled at once (stop category 0: nothing about the cycle's state can be
        trusted), an ERROR event naming the exception and where it came from, ``loop_error``
        set (the daemon's exit code 3). The loop then ends; shutdown() follows as after any run."""
        import traceback

        where = traceback.extract_tb(exc.__traceback__)[-1] if exc.__traceback__ else None
        at = f" at {where.filename.rsplit('/', 1)[-1]}:{where.lineno} ({where.name})" if where else ""
        self.loop_error = f"cycle {k}: {type(exc).__name__}: {exc}{at}"
        try:
            self.stage.discard()  # (the failed cycle's half-made record is not handed over)
            self._send_stop()
        except Exception as send_exc:  # noqa: BLE001 - the event says so; shutdown() sends again
            self.loop_error += f"; the stop's frames failed too ({type(send_exc).__name__}: {send_exc})"
        try:
            self.operator.event(Level.ERROR, EventKind.LOOP_ERROR, f"{self.loop_error}; stop category 0, the loop "
                                "stopped", SOURCE_SAFETY)
        except Exception as event_exc:  # noqa: BLE001 - (a dead recorder): loop_error still says it
            self.loop_error += f"; its event was not recorded ({type(event_exc).__name__}: {event_exc})"

    def _spin_polling(self, t_next: int) -> None:
        """The wait's spin, taking setpoints as it goes (every EARLY_POLL_EVERY_NS, until
        ``early_poll_ns`` before the deadline): one that arrived while the loop slept is then
        validated and taken before the cycle starts, not inside it (the cycle still polls after
        its replies, for one that arrives later). Validating a setpoint in the cycle, where its
        code runs cold, took ~55 us at p50 between the replies and the law; in the spin the
        cycle's setpoints phase is ~13 us, and publish -> first torque frame 40-70 us less at
        p50 (hil.bench.setpoint_rounds, alternating runs). The guard keeps a verdict (~40 us,
        ~100 at p99) from delaying the wake-up."""
        clock, poll, every = time.monotonic_ns, self.operator.drain_setpoints, EARLY_POLL_EVERY_NS
        stop = t_next - self.early_poll_ns
        t = clock()
        t_poll = t
        while t < t_next:
            if t < stop and t >= t_poll:
                poll()
                t_poll = clock() + every
            t = clock()

    def summary(self, elapsed_s: float) -> LoopSummary:
        rec = self.recorder
        return self.stats.summary(
            elapsed_s, records=0 if rec is None else rec.handed, dropped_records=0 if rec is None else rec.dropped,
            rejected_frames=self.rejected_frames, missing_frames=self.missing_frames,
            setpoints_accepted=self.setpoints_accepted, setpoints_rejected=self.setpoints_rejected,
            setpoints_superseded=self._input_counts()["setpoints_superseded"], loop_error=self.loop_error)

    # The stats as the operator's status, the daemon's status line and hil.bench read them (on
    # the loop until they read loop.stats).
    PHASES = LoopStats.PHASES
    cycles = property(lambda self: self.stats.cycles)
    deadline_misses = property(lambda self: self.stats.deadline_misses)
    skipped_periods = property(lambda self: self.stats.skipped_periods)
    gap_max_ns = property(lambda self: self.stats.gap_max_ns)
    late_us = property(lambda self: self.stats.late_us)
    compute_us = property(lambda self: self.stats.compute_us)
    phase_ns = property(lambda self: self.stats.phase_ns)
    record_ns = property(lambda self: self.stats.record_ns)
    # hil.bench times the staged put by replacing it here (until it does so on loop.stage)
    _put = property(lambda self: self.stage.put, lambda self, put: setattr(self.stage, "put", put))
