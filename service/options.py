"""Tuning of the live sessions (:class:`SessionOptions`) and a rate-limited logger shared by the live side.

One :class:`SessionOptions` per :class:`~service.manager.SessionManager` configures every session
it runs (queues, reorder buffer, publication periods, history caps; see docs/design.md,
"Service internals").
"""

from __future__ import annotations

import logging
import threading
import time
from collections import Counter
from dataclasses import dataclass
from typing import Any

__all__ = ["SessionOptions", "RateLimitedLog"]


@dataclass(frozen=True)
class SessionOptions:
    """Tuning of every session (one set per :class:`SessionManager`)."""

    queue_size: int = 10_000
    reorder_window_s: float = 0.02
    reorder_max: int = 256
    max_dt_s: float = 1.0
    time_jump_back_s: float = 1.0
    map_period_s: float = 0.5
    foxglove_pose_period_s: float = 0.05
    record: bool = True
    flush_period_s: float = 1.0
    nis_window: int = 20
    lost_after_epochs: int = 25
    stale_after_s: float = 5.0
    publish: bool = True
    mean_history_max: int = 1_000_000
    #: recordings kept per robot (the newest, the live one included); 0 keeps every recording
    keep_recordings: int = 0
    #: observation epochs of the best particle's path kept in memory (M x 32 bytes each; the
    #: oldest half is dropped past it; 0: all). The recording keeps every estimate.
    path_history_max: int = 10_000

    def __post_init__(self) -> None:
        if self.queue_size < 1 or self.reorder_max < 1:
            raise ValueError("queue_size and reorder_max must be >= 1")
        if self.path_history_max < 0 or self.path_history_max == 1:
            raise ValueError(f"path_history_max: expected 0 (all) or at least 2, got {self.path_history_max}")
        if self.keep_recordings < 0:
            raise ValueError(f"keep_recordings: expected a count >= 0 (0 keeps all), got {self.keep_recordings}")
        for name in ("reorder_window_s", "max_dt_s", "time_jump_back_s", "map_period_s", "flush_period_s"):
            if not getattr(self, name) > 0:
                raise ValueError(f"{name} must be > 0, got {getattr(self, name)}")


class RateLimitedLog:
    """Log a warning at most once per ``period_s`` per key (suppressed repeats are counted)."""

    def __init__(self, logger: logging.Logger, period_s: float = 60.0) -> None:
        self._log = logger
        self._period = period_s
        self._last: dict[str, float] = {}
        self._suppressed: Counter[str] = Counter()
        self._lock = threading.Lock()

    def warning(self, key: str, msg: str, *args: Any) -> None:
        now = time.monotonic()
        with self._lock:
            last = self._last.get(key)
            if last is not None and now - last < self._period:
                self._suppressed[key] += 1
                return
            self._last[key] = now
            n = self._suppressed.pop(key, 0)
        if n:
            self._log.warning(msg + " (%d similar suppressed)", *args, n)
        else:
            self._log.warning(msg, *args)
