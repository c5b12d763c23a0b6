"""A simulated Robotous RFT force/torque sensor on one bus: frames in, frames out, device timing.

What it models (PROTOCOLS.md §5.4):

- commands on its receive id; answers (16 bytes, two frames on its two transmit ids) to set
  and F/T-once commands; FT_CONT_STOP is not answered;
- streaming after 0x0B: one sample (two frames) every output period from the time streaming
  started, each with its time (:meth:`tick`), of the wrench ``load()`` returns [N, N m, in the
  sensor frame], through the configured first-order low-pass, minus the bias, as int16 counts
  (force x 50, torque x 2000 by default) saturated to int16, with the overload bits of every
  axis past ``rated_force_n`` / ``rated_torque_nm``;
- settings refused while streaming (answered with error 1), the bias excepted (manual §3.3);
  the bias: on, the present reading becomes the zero; off, cleared;
- :attr:`silent`: it sends nothing (a cable off).

Not modelled: noise and temperature drift (``sim_target.sensors.FtSensor`` has noise), the
SET_ID and baud commands' effects, GET answers' contents, the bit rate.
"""
from __future__ import annotations

import math
import time
from typing import Callable

import numpy as np

from drivers import rft

_RATES = {code: hz for hz, code in rft.OUTPUT_RATES.items()} | {0: 200}
_CUTOFFS = {code: hz for hz, code in rft.FILTER_CUTOFFS.items()}


class RftTwin:
    """The sensor. load: the true wrench (6,) in the sensor frame at the time asked [s]."""

    def __init__(self, load: Callable[[float], np.ndarray], clock: Callable[[], float] = time.monotonic,
                 rx_id: int = rft.DEFAULT_RX_ID, tx_id1: int = rft.DEFAULT_TX_ID1, tx_id2: int = rft.DEFAULT_TX_ID2,
                 force_divider: float = rft.FORCE_DIVIDER, torque_divider: float = rft.TORQUE_DIVIDER,
                 rated_force_n: float = 200.0, rated_torque_nm: float = 4.0):
        self.load = load
        self.clock = clock
        self.rx_id, self.tx_id1, self.tx_id2 = rx_id, tx_id1, tx_id2
        self._scale = np.array([force_divider] * 3 + [torque_divider] * 3)
        self._rated = np.array([rated_force_n] * 3 + [rated_torque_nm] * 3)
        self.rate_hz = 200.0
        self.cutoff_hz: float | None = None
        self.streaming = False
        self.silent = False
        self.bias = np.zeros(6)
        self._filtered: np.ndarray | None = None
        self._next = math.inf

    def _reading(self, t: float, dt: float) -> np.ndarray:
        x = np.asarray(self.load(t), dtype=float)
        if self.cutoff_hz is None or self._filtered is None:
            self._filtered = x
        else:
            alpha = dt / (dt + 1.0 / (2.0 * math.pi * self.cutoff_hz))
            self._filtered = self._filtered + alpha * (x - self._filtered)
        return self._filtered

    def _sample(self, t: float, answer: int) -> list[tuple[int, bytes, float]]:
        w = self._reading(t, 1.0 / self.rate_hz) - self.bias
        counts = np.clip(np.trunc(w * self._scale), -32768, 32767).astype(int)
        over = sum(bit for bit, v, r in zip(rft.OVERLOAD_BITS, w, self._rated) if abs(v) > r)
        f1, f2 = rft.encode_ft(tuple(int(c) for c in counts), over, answer)
        return [(self.tx_id1, f1, t), (self.tx_id2, f2, t)]

    def _answer(self, cmd: int, result: int, error: int, t: float) -> list[tuple[int, bytes, float]]:
        data = bytes((cmd, result, error)) + bytes(13)
        return [(self.tx_id1, data[:8], t), (self.tx_id2, data[8:], t)]

    def tick(self) -> list[tuple[int, bytes, float]]:
        """Every streamed frame that fell due up to the clock, with its time."""
        now = self.clock()
        out = []
        while self.streaming and self._next <= now + 1e-12:
            out += self._sample(self._next, rft.Command.FT_CONT)
            self._next += 1.0 / self.rate_hz
        return [] if self.silent else out

    def handle(self, frame_id: int, data: bytes) -> list[tuple[int, bytes, float]]:
        """One frame from the host: what fell due meanwhile, then its answer (if any)."""
        out = self.tick()
        if frame_id != self.rx_id or len(data) != 8:
            return out
        now = self.clock()
        cmd, p1, p2 = data[0], data[1], data[2]
        if cmd == rft.Command.FT_CONT:
            if not self.streaming:
                self.streaming, self._next = True, now + 1.0 / self.rate_hz
        elif cmd == rft.Command.FT_CONT_STOP:
            self.streaming = False
        elif cmd == rft.Command.FT_ONCE:
            out += self._sample(now, rft.Command.FT_ONCE)
        elif cmd == rft.Command.SET_BIAS:
            self.bias = self._reading(now, 0.0).copy() if p1 else np.zeros(6)
            out += self._answer(cmd, 1, 0, now)
        elif cmd in (rft.Command.SET_OUTPUT_RATE, rft.Command.SET_FILTER):
            if self.streaming:
                out += self._answer(cmd, 0, 1, now)
            elif cmd == rft.Command.SET_OUTPUT_RATE:
                ok = p1 in _RATES
                if ok:
                    self.rate_hz = float(_RATES[p1])
                out += self._answer(cmd, int(ok), 0 if ok else 2, now)
            else:
                ok = p1 == 0 or (p1 == 1 and p2 in _CUTOFFS)
                if ok:
                    self.cutoff_hz = None if p1 == 0 else float(_CUTOFFS[p2])
                out += self._answer(cmd, int(ok), 0 if ok else 2, now)
        return [] if self.silent else out
