"""Progress of a run on stderr: a live line on a terminal, a line per 10 % otherwise."""

from __future__ import annotations

import sys
import time
from typing import TextIO


class Progress:
    """Callable ``progress(done, total)`` that redraws at most every ``interval_s``."""

    def __init__(
        self, label: str, dt_s: float, stream: TextIO | None = None, interval_s: float = 0.25
    ) -> None:
        self.label = label
        self.dt_s = dt_s
        self.stream = stream if stream is not None else sys.stderr
        self.interval_s = interval_s
        self.tty = self.stream.isatty()
        self._next = 0.0
        self._last_decile = -1
        self._t0 = time.monotonic()

    def __call__(self, done: int, total: int) -> None:
        now = time.monotonic()
        frac = done / total if total else 1.0
        if self.tty:
            if now < self._next and done < total:
                return
            self._next = now + self.interval_s
            rate = done / max(now - self._t0, 1e-9)
            self.stream.write(
                f"\r{self.label}: cycle {done}/{total} ({frac:4.0%}), "
                f"t = {done * self.dt_s:6.2f} s, {rate:6.0f} cycles/s "
            )
            if done >= total:
                self.stream.write("\n")
            self.stream.flush()
        else:
            decile = int(frac * 10)
            if decile > self._last_decile:
                self._last_decile = decile
                self.stream.write(f"{self.label}: {frac:.0%} ({done}/{total} cycles)\n")
                self.stream.flush()
