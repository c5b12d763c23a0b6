"""``hil watch ARM``: a live terminal view of one running arm, a few updates a second.

What it shows comes from the arm's own Zenoh keys: its status (hil/<robot>/status, asked each
update: enabled, faults, deadline misses, the torque limits), its state stream (hil/<robot>/state:
X, X0, F_int, torques; the measured rate from the stream's cycle numbers and times) and its events
(hil/<robot>/events, the last few). :func:`render` makes the screen's lines from those messages
alone (tested on canned ones); :func:`run` redraws it until q, Ctrl-C or ``updates`` redraws.
Plain ANSI (the alternate screen, cursor home), no curses: the terminal is put back as it was
however the view ends.
"""
from __future__ import annotations

import math
import time
from collections import deque
from datetime import datetime
from typing import Callable, Iterable

EVENTS_SHOWN = 6
BAR = 20  # characters of a torque bar at the limit
RATE_WINDOW = 16  # state messages the measured rate is taken over

ALT_SCREEN_ON, ALT_SCREEN_OFF = "\x1b[?1049h\x1b[?25l", "\x1b[?25h\x1b[?1049l"
HOME_CLEAR = "\x1b[H\x1b[J"


class WatchState:
    """What the view has seen of one arm: the last status, recent states, the last events."""

    def __init__(self, robot: str):
        self.robot = robot
        self.status: dict | None = None
        self.status_error: str | None = None
        self.states: deque = deque(maxlen=RATE_WINDOW)
        self.events: deque = deque(maxlen=EVENTS_SHOWN)

    def take(self, status: dict | None = None, states: Iterable[dict] = (), events: Iterable[dict] = (),
             status_error: str | None = None) -> None:
        if status is not None or status_error is not None:
            self.status, self.status_error = status, status_error
        self.states.extend(s for s in states if "cycle" in s and "t_ns" in s)
        self.events.extend(events)

    def measured_rate_hz(self) -> float | None:
        """Cycles a second over the states kept: (last cycle - first) / (last t - first t)."""
        if len(self.states) < 2:
            return None
        a, b = self.states[0], self.states[-1]
        dt = (b["t_ns"] - a["t_ns"]) / 1e9
        return (b["cycle"] - a["cycle"]) / dt if dt > 0 else None


def _vec(values, fmt: str = "{:8.4f}") -> str:
    return "[" + " ".join(fmt.format(v) for v in values) + "]" if values else "[]"


def _bar(value: float, limit: float) -> str:
    if not (limit > 0 and math.isfinite(value)):
        return "[" + "?" * BAR + "]"
    filled = min(BAR, round(abs(value) / limit * BAR))
    return "[" + "#" * filled + "." * (BAR - filled) + "]"


def _fault_flag_names(flags: int) -> list[str]:
    from logs.schema import Fault

    return [f.name.lower() for f in Fault if f and flags & f]


def render(view: WatchState, now: datetime | None = None) -> list[str]:
    """The screen's lines for what ``view`` holds (no colour, no escape codes)."""
    now = now or datetime.now()
    st, s = view.status, (view.states[-1] if view.states else None)
    lines = [f"hil watch {view.robot}    {now:%H:%M:%S}    (q or Ctrl-C quits)", ""]
    if st is None:
        lines.append(f"status    no reply from hil/{view.robot}/status"
                     + (f": {view.status_error}" if view.status_error else ""))
    else:
        rate = view.measured_rate_hz()
        rate_text = f"{rate:7.1f} Hz" if rate is not None else "   -- Hz"
        lines.append(f"rate      {rate_text} (configured {st.get('rate_hz', 0):g})   deadline misses "
                     f"{st.get('deadline_misses', 0)}   skipped periods {st.get('skipped_periods', 0)}   "
                     f"cycle {st.get('cycles', 0)}")
        enabled = "yes" if st.get("enabled") else "NO"
        category = st.get("stop_category", -1)  # (-1: no stop)
        lines.append(f"enabled   {enabled}   stop {'none' if category < 0 else f'category {category}'}   drives "
                     + ", ".join(st.get("drives", [])))
        faults = st.get("latched_faults") or {}
        lines.append("faults    " + ("none" if not faults else
                                     "; ".join(f"{name}: {why}" for name, why in faults.items())))
    lines.append("")
    if s is None:
        lines.append(f"state     no message on hil/{view.robot}/state yet")
    else:
        x, x0 = s.get("x", []), s.get("x0", [])
        err = math.sqrt(sum((a - b) ** 2 for a, b in zip(x0, x))) if x and x0 else float("nan")
        lines.append(f"X         {_vec(x)} m")
        lines.append(f"X0        {_vec(x0)} m    |X0 - X| {err:.4f} m")
        lines.append(f"F_int     {_vec(s.get('f_int', []), '{:8.2f}')} N")
        limits = (st or {}).get("torque_limit_nm") or []
        for j, tau in enumerate(s.get("tau", [])):
            lim = limits[j] if j < len(limits) else float("nan")
            pct = f"{abs(tau) / lim * 100:5.1f} %" if lim > 0 else "    ? %"
            lines.append(f"{'torques' if j == 0 else '':10}joint {j + 1}  {tau:8.2f} / {lim:g} N m  "
                         f"{_bar(tau, lim)} {pct}")
        flags = _fault_flag_names(int(s.get("fault_flags", 0)))
        lines.append("this cycle " + (", ".join(flags) if flags else "no fault flags"))
    if st is not None:
        lines.append(f"inputs    setpoints {st.get('setpoints_accepted', 0)} accepted, "
                     f"{st.get('setpoints_rejected', 0)} refused, {st.get('setpoints_superseded', 0)} "
                     f"superseded; commands {st.get('commands_run', 0)} run, {st.get('commands_refused', 0)} "
                     "refused")
    lines += ["", f"events    (the last {EVENTS_SHOWN} since this view started)"]
    if not view.events:
        lines.append("  none")
    for e in view.events:
        t = datetime.fromtimestamp(e.get("t_ns", 0) / 1e9)
        level = {2: "INFO", 3: "WARNING", 4: "ERROR"}.get(e.get("level"), str(e.get("level")))
        lines.append(f"  {t:%H:%M:%S}  {level:7} {e.get('message', e)}")
    return lines


class Source:
    """Where a view's messages come from: a :class:`hil.client.HilClient`'s status query and its
    state and event subscriptions."""

    def __init__(self, client, status_timeout_s: float):
        self.client, self.timeout_s = client, status_timeout_s
        self.states, self.events = client.subscribe_state(), client.subscribe_events()

    def update(self, view: WatchState) -> None:
        from hil.errors import HilError

        try:
            view.take(status=self.client.status(timeout_s=self.timeout_s))
        except HilError as exc:
            view.take(status_error=str(exc))
        view.take(states=self.states.drain(), events=self.events.drain())


def run(view: WatchState, update: Callable[[WatchState], None], write: Callable[[str], None],
        key: Callable[[float], str], period_s: float = 0.25, updates: int | None = None) -> int:
    """Redraw every ``period_s`` until ``key(timeout_s)`` (the keys pressed meanwhile, "" for
    none) returns a q, Ctrl-C is pressed (KeyboardInterrupt), or ``updates`` redraws are done.
    The screen is the terminal's alternate one, left however the view ends. Returns 0."""
    write(ALT_SCREEN_ON)
    try:
        n = 0
        while updates is None or n < updates:
            t0 = time.monotonic()
            update(view)
            write(HOME_CLEAR + "\r\n".join(render(view)) + "\r\n")
            n += 1
            if "q" in key(max(0.0, period_s - (time.monotonic() - t0))).lower():
                break
    except KeyboardInterrupt:
        pass
    finally:
        write(ALT_SCREEN_OFF)
    return 0
