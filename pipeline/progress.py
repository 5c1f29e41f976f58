"""A one-line progress bar on stderr (only when it is a terminal, else a line every 10 %)."""
from __future__ import annotations

import sys
import time


class Progress:
    def __init__(self, label: str, total: int | None) -> None:
        self.label = label
        self.total = total
        self.done = 0
        self.t0 = time.monotonic()
        self.tty = sys.stderr.isatty()
        self._last_decile = -1
        self._last_draw = 0.0

    def update(self, done: int) -> None:
        self.done = done
        now = time.monotonic()
        if self.tty:
            if now - self._last_draw >= 0.1 or done == self.total:
                self._last_draw = now
                sys.stderr.write("\r" + self._line(now))
                sys.stderr.flush()
        elif self.total:
            decile = 10 * done // self.total
            if decile != self._last_decile:
                self._last_decile = decile
                print(self._line(now), file=sys.stderr, flush=True)

    def _line(self, now: float) -> str:
        rate = self.done / max(now - self.t0, 1e-6)
        if self.total:
            frac = min(1.0, self.done / self.total)
            bar = "#" * int(30 * frac) + "-" * (30 - int(30 * frac))
            return f"{self.label} [{bar}] {self.done}/{self.total} frames {rate:6.1f} fps"
        return f"{self.label} {self.done} frames {rate:6.1f} fps"

    def say(self, text: str) -> None:
        """A line of its own (a restart, a warning), above the bar."""
        if self.tty:
            sys.stderr.write("\r\033[K")
        print(text, file=sys.stderr, flush=True)
        if self.tty:
            sys.stderr.write(self._line(time.monotonic()))
            sys.stderr.flush()

    def close(self) -> None:
        if self.tty:
            sys.stderr.write("\n")
            sys.stderr.flush()
