"""What every drive protocol implements: the one interface the loop drives (DESIGN.md §10).

A protocol module (``drivers/hil_arm_drive.py``, ``drivers/mit.py``, ``drivers/odrive.py``)
turns the joints of one bus into frames and frames back into joint state. It is pure: it
returns ``(frame_id, data)`` pairs and takes received frames with their receive time; the bus,
the clock and the waiting are the caller's. Every protocol offers:

- **bring-up and shut-down** as :class:`Step` sequences: frames to send and what to wait for
  (:class:`Until`), with a time limit; :class:`SequenceRunner` plays one without I/O;
- **the per-cycle exchange**, one of three :class:`ExchangePattern` s:

  - ``SYNC_DRIVEN`` (hil-arm, CiA 402): :meth:`DriveProtocol.begin_cycle` returns the SYNC;
    the replies to it are this cycle's state;
  - ``COMMAND_REPLY`` (MIT mode, moteus): each command frame makes the drive send one reply,
    which holds the state from *before* that command took effect; :meth:`begin_cycle` returns
    nothing and the replies read in a cycle are those to the previous cycle's commands; a
    joint that was not commanded gives no feedback;
  - ``STREAMED`` (ODrive): feedback comes on the drive's own schedule; the latest sample of
    each joint is used and judged by its age against the joint's ``max_age_s``;

- **the codec**: :meth:`command_frames` (joint torques [N m] to frames, units converted once
  by the joint's :class:`~drivers.joints.JointSpec`), :meth:`feed` (one frame and its receive
  time [s]) and :meth:`finish` (the cycle's :class:`DriveReplies`: q [rad], dq [rad/s], tau
  [N m] at the joint, temperatures [deg C], states, faults, a verdict per joint);
- **keep-alives**: :meth:`keepalive_frames`, what keeps the drives' own timeouts fed while no
  cycle runs (between bring-up and the first cycle);
- **its bus-load model**: :meth:`cycle_slots`, the frames one cycle puts on the bus, for
  :func:`drivers.bus_load.slots_load` (worst-case stuffing, per bus).

Staleness is the protocol's to judge, per pattern: a missing reply to this cycle's SYNC, a
command that got no reply, a streamed sample older than ``max_age_s``. MIT and ODrive frames
carry no counter or CRC beyond CAN's own, so what can be checked is checked: the ID, the
length, the motor id inside the frame, value ranges, presence and age.
"""
from __future__ import annotations

import enum
from dataclasses import dataclass
from typing import Callable, NamedTuple, Protocol as TypingProtocol, Sequence, runtime_checkable

import numpy as np

from drivers.bus_load import FrameSlot
from drivers.protocol import DriveState

__all__ = [
    "DriveFault",
    "DriveProtocol",
    "DriveReplies",
    "DriveState",
    "ExchangePattern",
    "FrameVerdict",
    "SequenceRunner",
    "Step",
    "Until",
    "split_at_enable",
]


class ExchangePattern(enum.Enum):
    """How a protocol's feedback relates to the loop's frames (module doc)."""

    SYNC_DRIVEN = "sync_driven"
    COMMAND_REPLY = "command_reply"
    STREAMED = "streamed"


class FrameVerdict(enum.Enum):
    """The verdict on one received frame, or on one joint's feedback of a cycle. The values
    shared with :class:`drivers.e2e.E2EStatus` are spelt the same."""

    OK = "ok"
    MISSING = "missing"  # expected this cycle (a reply to SYNC or to a command), none came
    STALE = "stale"  # streamed: the latest sample is older than the joint's max_age_s
    BAD_LENGTH = "bad_length"  # not the length the protocol defines for this ID
    BAD_VALUE = "bad_value"  # a field out of its range, NaN, or the wrong motor id inside
    UNSOLICITED = "unsolicited"  # a reply to no command (a second copy, or a late one)
    BAD_CRC = "bad_crc"  # hil-arm's E2E verdicts, through its adapter
    REPEATED = "repeated"
    WRONG_SEQUENCE = "wrong_sequence"

    __hash__ = object.__hash__  # (by identity, in C: counted on every frame)


class DriveFault(enum.IntEnum):
    """A drive's fault, normalised across vendors; the vendor's own code is kept beside it."""

    NONE = 0
    COMM_LOSS = 1  # the drive's own command timeout or watchdog expired
    OVER_TEMPERATURE = 2
    OVER_CURRENT = 3
    OVER_VOLTAGE = 4
    UNDER_VOLTAGE = 5
    ENCODER = 6
    OVERLOAD = 7
    POSITION_LIMIT = 8
    VELOCITY_LIMIT = 9
    TORQUE_LIMIT = 10
    ESTOP = 11
    INTERNAL = 12  # any other vendor fault (the vendor code says which)


class Until(enum.Enum):
    """What a bring-up or shut-down :class:`Step` waits for after sending its frames."""

    NOTHING = "nothing"  # go on at once
    ANSWERED = "answered"  # every joint answered a frame of this step
    PRESENT = "present"  # every joint has been heard from (any valid frame, e.g. a heartbeat)
    ENABLED = "enabled"  # every joint reports it applies torque (MIT: answered the enable)
    DISABLED = "disabled"  # every joint reports it does not
    RANGES_READ = "ranges_read"  # DaMiao: PMAX, VMAX, TMAX and the control mode read back


@dataclass(frozen=True)
class Step:
    """One step of a bring-up or shut-down: send ``frames``, then wait ``until`` holds, at most
    ``timeout_s`` [s]. ``frames``: the frames, or a function making them when the step is
    played (a protocol that tracks what it sent, or numbers its frames, needs them made then).
    ``keepalive``: while waiting, send the protocol's keep-alive frames every poll (a drive
    whose watchdog runs from this step on, as ODrive's in closed loop). ``required``: a step
    that times out fails the sequence (else it is noted and the sequence goes on, as a
    disable at shut-down must)."""

    what: str
    frames: tuple[tuple[int, bytes], ...] | Callable[[], Sequence[tuple[int, bytes]]] = ()
    until: Until = Until.NOTHING
    timeout_s: float = 0.5
    required: bool = True
    keepalive: bool = False


def split_at_enable(steps: Sequence[Step]) -> tuple[tuple[Step, ...], tuple[Step, ...]]:
    """A bring-up cut before its first step that waits for ENABLED: (the steps that find the
    drives and read the arm with torque off, the steps that enable them). The loop plays the
    first part, reads the arm, warms up, then plays the second (as it does today)."""
    steps = tuple(steps)
    for k, s in enumerate(steps):
        if s.until is Until.ENABLED:
            return steps[:k], steps[k:]
    return steps, ()


class DriveReplies(NamedTuple):
    """One cycle's feedback of a protocol's joints, in the joints' order. Arrays are copies.

    q [rad], dq [rad/s], tau [N m, NaN where the drive does not report it] at the joint: the
    latest accepted sample (held where ``joint_fresh`` is False). temperature_motor,
    temperature_driver [deg C, NaN unknown]. drive_state: BOOT, DISABLED, ENABLED or FAULT.
    fault: the normalised fault; vendor_fault: the vendor's own code (0 none). joint_status:
    OK or why the joint has no fresh sample. age_s: the age of each joint's sample at
    :meth:`DriveProtocol.finish` [s] (inf: never). rejected, missing, foreign: frames rejected
    this cycle, joints without fresh feedback, frames of IDs this protocol does not read.
    """

    q: np.ndarray
    dq: np.ndarray
    tau: np.ndarray
    temperature_motor: np.ndarray
    temperature_driver: np.ndarray
    drive_state: tuple[DriveState, ...]
    fault: tuple[DriveFault, ...]
    vendor_fault: tuple[int, ...]
    joint_fresh: tuple[bool, ...]
    joint_status: tuple[FrameVerdict, ...]
    age_s: tuple[float, ...]
    rejected: int
    missing: int
    foreign: int

    @property
    def all_fresh(self) -> bool:
        return all(self.joint_fresh)

    @property
    def any_fault(self) -> bool:
        return DriveState.FAULT in self.drive_state


@runtime_checkable
class DriveProtocol(TypingProtocol):
    """The interface (module doc). One instance drives the joints of one protocol on one bus."""

    name: str
    pattern: ExchangePattern
    n_joints: int

    def tx_ids(self) -> frozenset[int]:
        """Every ID this protocol sends (the bus sender's allow-list)."""

    def rx_ids(self) -> frozenset[int]:
        """Every ID it reads (the bus's kernel filters)."""

    def bringup(self) -> tuple[Step, ...]:
        """From power-on to applying torque: presence, configuration, enable."""

    def shutdown(self) -> tuple[Step, ...]:
        """Torque off and disable."""

    def begin_cycle(self, now_s: float) -> list[tuple[int, bytes]]:
        """Open a cycle; the frames that must go out first (SYNC-driven: the SYNC)."""

    def feed(self, frame_id: int, data: bytes, t_s: float) -> FrameVerdict | None:
        """One received frame and its receive time [s]; its verdict, or None for an ID this
        protocol does not read. Never raises for bad frame content."""

    @property
    def complete(self) -> bool:
        """Everything this cycle waits for is in (the loop stops waiting)."""

    def finish(self, now_s: float) -> DriveReplies:
        """Close the cycle: judge every joint (presence, age), return the feedback."""

    def command_frames(self, torques_nm: Sequence[float], torque_on: bool) -> list[tuple[int, bytes]]:
        """This cycle's torque commands, joint torques [N m] in the joints' order. torque_on
        False: frames that apply no torque but keep the exchange (and the drives' timeouts)
        going. Raises EncodeRangeError for a torque that is not a finite number."""

    def disable_frames(self) -> list[tuple[int, bytes]]:
        """The frames that stop torque at once (the safety stage's disable)."""

    def keepalive_frames(self, now_s: float) -> list[tuple[int, bytes]]:
        """What keeps the drives' timeouts fed while no cycle runs (no torque applied)."""

    def waiting_for(self, until: Until, since_s: float) -> list[str]:
        """The joints (by name) for which ``until`` does not hold yet, judged on the frames
        received since ``since_s`` [s] where that matters (ANSWERED): empty when it holds."""

    def cycle_slots(self, rate_hz: float) -> tuple[FrameSlot, ...]:
        """The frames one cycle at ``rate_hz`` puts on this bus (bus-load model)."""


class SequenceRunner:
    """Plays a bring-up or shut-down (:class:`Step` s) without I/O.

    The caller loops: send :meth:`due` (the next step's frames, once; then, while a
    ``keepalive`` step waits, the protocol's keep-alives), feed every received frame to the
    protocol, and call :meth:`poll` with the time; when :attr:`done`, the
    sequence is over, :attr:`failed` says why it did not succeed (None: it did), :attr:`notes`
    lists the optional steps that timed out. ``waiting_for(until, since_s)`` is the protocol's
    :meth:`DriveProtocol.waiting_for`: the joints a wait condition still waits for.
    """

    def __init__(self, steps: Sequence[Step], waiting_for, keepalive=None):
        self.steps = tuple(steps)
        self._waiting_for = waiting_for
        self._keepalive = keepalive
        self.index = 0
        self.failed: str | None = None
        self.notes: list[str] = []
        self._sent_at: float | None = None

    @property
    def done(self) -> bool:
        return self.failed is not None or self.index >= len(self.steps)

    def due(self, now_s: float) -> list[tuple[int, bytes]]:
        """The frames to send now: the current step's, the first time it is asked; its
        protocol's keep-alives after that, if the step asks for them."""
        if self.done:
            return []
        step = self.steps[self.index]
        if self._sent_at is not None:
            if step.keepalive and self._keepalive is not None:
                return list(self._keepalive(now_s))
            return []
        self._sent_at = now_s
        return list(step.frames() if callable(step.frames) else step.frames)

    def poll(self, now_s: float) -> None:
        """Move on past every step whose condition holds; fail or note one that timed out."""
        while not self.done and self._sent_at is not None:
            step = self.steps[self.index]
            pending = [] if step.until is Until.NOTHING else self._waiting_for(step.until, self._sent_at)
            if not pending:
                self._next()
                continue
            if now_s - self._sent_at >= step.timeout_s:
                text = (f"{step.what}: {', '.join(pending)} not {step.until.value} within "
                        f"{step.timeout_s:g} s")
                if step.required:
                    self.failed = text
                    return
                self.notes.append(text)
                self._next()
                continue
            return

    def _next(self) -> None:
        self.index += 1
        self._sent_at = None
