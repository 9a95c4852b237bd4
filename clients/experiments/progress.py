"""A text progress bar for long sweeps: elapsed time and an ETA from the weighted work done so far."""

from __future__ import annotations

import math
import sys
import time
from collections.abc import Callable
from typing import TextIO

__all__ = ["Progress"]


def _hms(seconds: float) -> str:
    if not math.isfinite(seconds):
        return "--:--"
    s = int(round(seconds))
    h, rem = divmod(s, 3600)
    m, s = divmod(rem, 60)
    return f"{h}:{m:02d}:{s:02d}" if h else f"{m:02d}:{s:02d}"


class Progress:
    """A text progress bar with elapsed time and an ETA from the weighted work done so far.

    On a terminal it redraws one line (at most every ``min_interval_s``); otherwise (a log file
    under nohup) it writes a full line every ``log_interval_s`` seconds and at the end.
    Work items carry weights (e.g. particle count) so the ETA is not skewed by cheap items first.
    """

    def __init__(
        self,
        total_weight: float,
        total_items: int,
        label: str = "",
        stream: TextIO | None = None,
        width: int = 30,
        min_interval_s: float = 0.2,
        log_interval_s: float = 30.0,
        clock: Callable[[], float] = time.monotonic,
    ) -> None:
        self.total_weight = max(float(total_weight), 1e-12)
        self.total_items = int(total_items)
        self.label = label
        self.stream = stream if stream is not None else sys.stderr
        self.width = width
        self.clock = clock
        self.tty = bool(getattr(self.stream, "isatty", lambda: False)())
        self.interval = min_interval_s if self.tty else log_interval_s
        self.start = clock()
        self.done_weight = 0.0
        self.done_items = 0
        self.failed = 0
        self._last = -math.inf

    def eta_s(self) -> float:
        """Seconds left at the rate so far (inf before any work is done)."""
        if self.done_weight <= 0:
            return math.inf
        elapsed = self.clock() - self.start
        return elapsed * (self.total_weight - self.done_weight) / self.done_weight

    def line(self) -> str:
        frac = min(self.done_weight / self.total_weight, 1.0)
        filled = int(round(frac * self.width))
        bar = "#" * filled + "." * (self.width - filled)
        fails = f" failed/diverged {self.failed}" if self.failed else ""
        return (
            f"{self.label} [{bar}] {self.done_items}/{self.total_items} {100 * frac:5.1f}% "
            f"elapsed {_hms(self.clock() - self.start)} ETA {_hms(self.eta_s())}{fails}"
        )

    def update(self, weight: float = 1.0, items: int = 1, failed: bool = False) -> None:
        self.done_weight += weight
        self.done_items += items
        self.failed += int(failed)
        now = self.clock()
        if now - self._last >= self.interval or self.done_items >= self.total_items:
            self._last = now
            self._draw()

    def _draw(self) -> None:
        if self.tty:
            self.stream.write("\r" + self.line())
        else:
            self.stream.write(self.line() + "\n")
        self.stream.flush()

    def close(self) -> None:
        if self.tty:
            self.stream.write("\n")
            self.stream.flush()
