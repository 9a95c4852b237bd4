"""Admission limits of a :class:`~service.manager.SessionManager`: :class:`ConfigRejected` and :class:`StartLimiter`.

A config (or a robot's first message, which starts a default-config session) over a limit is
rejected with a reason and a message naming the limit and the ``serve`` flag that sets it,
never clamped. Every limit, its default, flag and environment variable: docs/limits.md.
"""

from __future__ import annotations

import threading
import time
from collections import deque
from collections.abc import Callable

from .messages import RunConfig
from .options import SessionOptions

__all__ = ["ConfigRejected", "StartLimiter", "check_particles", "LIMIT_FLAGS"]

#: option name -> (``serve`` flag, environment variable) (docs/limits.md)
LIMIT_FLAGS: dict[str, tuple[str, str]] = {
    "max_particles": ("--max-particles", "SOFASTSLAM_MAX_PARTICLES"),
    "max_sessions": ("--max-sessions", "SOFASTSLAM_MAX_SESSIONS"),
    "max_starts_per_minute": ("--max-starts-per-minute", "SOFASTSLAM_MAX_STARTS_PER_MINUTE"),
    "queue_bytes": ("--queue-mb", "SOFASTSLAM_QUEUE_MB"),
    "total_queue_bytes": ("--total-queue-mb", "SOFASTSLAM_TOTAL_QUEUE_MB"),
    "max_payload_bytes": ("--max-payload-kb", "SOFASTSLAM_MAX_PAYLOAD_KB"),
    "max_map_payload_bytes": ("--max-map-payload-kb", "SOFASTSLAM_MAX_MAP_PAYLOAD_KB"),
    "stamp_horizon_s": ("--stamp-horizon-s", "SOFASTSLAM_STAMP_HORIZON_S"),
    "max_path_history_bytes": ("--path-history-mb", "SOFASTSLAM_PATH_HISTORY_MB"),
}


def flag_text(option: str) -> str:
    """``serve --flag, ENV_VAR`` of a limit, for error messages."""
    flag, env = LIMIT_FLAGS[option]
    return f"serve {flag}, {env}"


class ConfigRejected(ValueError):
    """A config (or a new session) refused before or while it was built; the running session is untouched.

    ``reason`` is the counter key (``max_particles``, ``max_sessions``, ``restart_rate``,
    ``config_error``, ...), ``message`` says what was expected.
    """

    def __init__(self, reason: str, message: str) -> None:
        super().__init__(message)
        self.reason = reason
        self.message = message


def check_particles(config: RunConfig, options: SessionOptions) -> None:
    """Raise :class:`ConfigRejected` (``max_particles``) for a config asking for more particles than allowed."""
    if config.particles > options.max_particles:
        raise ConfigRejected(
            "max_particles",
            f"robot {config.robot_id}: config asks for {config.particles} particles; expected at most "
            f"{options.max_particles} per session ({flag_text('max_particles')})",
        )


class StartLimiter:
    """Session starts and restarts per robot in any ``window_s`` (sliding window), bounded memory.

    :meth:`check` raises :class:`ConfigRejected` (``restart_rate``) when ``limit`` starts of the
    robot fall in the last ``window_s``; :meth:`record` counts one. Robots whose newest start is
    older than the window are forgotten once more than ``max_robots`` are tracked. Thread-safe.
    """

    def __init__(
        self, limit: int, window_s: float = 60.0, *, max_robots: int = 4096,
        clock: Callable[[], float] = time.monotonic,
    ) -> None:
        if limit < 1 or not window_s > 0:
            raise ValueError(f"StartLimiter: expected limit >= 1 and window_s > 0, got {limit}, {window_s}")
        self.limit = int(limit)
        self.window_s = float(window_s)
        self._max_robots = max_robots
        self._clock = clock
        self._starts: dict[str, deque[float]] = {}
        self._lock = threading.Lock()

    def _recent(self, robot_id: str, now: float) -> deque[float]:
        q = self._starts.get(robot_id)
        if q is None:
            return deque()
        while q and now - q[0] >= self.window_s:
            q.popleft()
        return q

    def check(self, robot_id: str) -> None:
        now = self._clock()
        with self._lock:
            n = len(self._recent(robot_id, now))
        if n >= self.limit:
            raise ConfigRejected(
                "restart_rate",
                f"robot {robot_id}: {n} session starts in the last {self.window_s:.0f} s; expected at most "
                f"{self.limit} per minute ({flag_text('max_starts_per_minute')}); try again later",
            )

    def record(self, robot_id: str) -> None:
        now = self._clock()
        with self._lock:
            q = self._recent(robot_id, now)
            q.append(now)
            self._starts[robot_id] = q
            if len(self._starts) > self._max_robots:
                for rid in [r for r, d in self._starts.items() if not d or now - d[-1] >= self.window_s]:
                    del self._starts[rid]

    def starts(self, robot_id: str) -> int:
        """Starts of ``robot_id`` in the current window."""
        with self._lock:
            return len(self._recent(robot_id, self._clock()))
