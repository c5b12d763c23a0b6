"""A progress bar on stderr for long files: shown only on a terminal, or when asked for."""
from __future__ import annotations

import sys
import time


class Progress:
    """``update(n)`` adds n units (bytes read) of ``total``; redraws at most 10 times a second.

    enabled: None → only when the stream is a TTY; True / False force it on / off.
    """

    def __init__(self, total: int, label: str, enabled: bool | None = None, stream=None):
        self.stream = sys.stderr if stream is None else stream
        if enabled is None:
            isatty = getattr(self.stream, "isatty", None)
            enabled = bool(isatty and isatty())
        self.enabled, self.total, self.label = enabled, max(int(total), 1), label
        self.done = 0
        self._last = 0.0
        self._t0 = time.monotonic()
        self.drawn = 0

    def update(self, n: int) -> None:
        self.done += n
        if not self.enabled:
            return
        now = time.monotonic()
        if now - self._last >= 0.1:
            self._last = now
            self._draw()

    def _draw(self) -> None:
        frac = min(self.done / self.total, 1.0)
        width = 30
        fill = int(round(frac * width))
        rate = self.done / max(time.monotonic() - self._t0, 1e-9) / 1e6
        self.stream.write(f"\r{self.label} {frac * 100:5.1f}% [{'#' * fill}{'.' * (width - fill)}] "
                          f"{self.done / 1e6:.1f}/{self.total / 1e6:.1f} MB {rate:.1f} MB/s")
        self.stream.flush()
        self.drawn += 1

    def close(self) -> None:
        if self.enabled:
            self.done = max(self.done, self.total)
            self._draw()
            self.stream.write("\n")
            self.stream.flush()

    def __enter__(self) -> "Progress":
        return self

    def __exit__(self, *exc) -> None:
        self.close()
