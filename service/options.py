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

__all__ = ["SessionOptions", "RateLimitedLog", "ByteBudget"]


@dataclass(frozen=True)
class SessionOptions:
    """Tuning of every session (one set per :class:`SessionManager`)."""

    queue_size: int = 10_000
    reorder_window_s: float = 0.02
    reorder_max: int = 256
    max_dt_s: float = 1.0
    time_jump_back_s: float = 1.0
    map_period_s: float = 0.5
    #: path poses a second a session records at most on ``/slam/path`` (amortised: a map recorded P /
    #: this seconds after a path of P poses carries its path again; the last map's path is always
    #: recorded); 0 records the path with every map. Bounds a long session's recording cost
    #: (docs/recording.md)
    path_poses_per_s: float = 500.0
    foxglove_pose_period_s: float = 0.05
    record: bool = True
    flush_period_s: float = 1.0
    #: the recordings' chunk compression (docs/recording.md, "Compression"): zstd (smallest), lz4 (about 15 % less
    #: writer CPU, files about 1.45x larger) or none
    record_compression: str = "zstd"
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

    # -- resource limits (docs/limits.md); every one is a `serve` flag and an environment variable.
    # A config or message over a limit is rejected with a reason and counted, never clamped silently.
    #: bytes of queued, not yet processed payloads per session (messages over it: dropped ``queue_bytes``)
    queue_bytes: int = 64 * 1024 * 1024
    #: bytes of queued payloads over all sessions of a manager (dropped ``total_queue_bytes``)
    total_queue_bytes: int = 512 * 1024 * 1024
    #: particles a config may ask for (RunConfig's schema allows up to 100,000)
    max_particles: int = 5_000
    #: sessions alive at once (a new robot id beyond it is rejected ``max_sessions``)
    max_sessions: int = 256
    #: session starts and restarts per robot in any 60 s (a config beyond it is rejected ``restart_rate``)
    max_starts_per_minute: int = 6
    #: largest payload on a data or config key, checked before it is copied out of Zenoh (``too_large``)
    max_payload_bytes: int = 1024 * 1024
    #: largest payload on ``.../truth/map`` (a TrueMap of up to 100,000 landmarks)
    max_map_payload_bytes: int = 16 * 1024 * 1024
    #: a data stamp more than this many seconds ahead of the session's last processed stamp is rejected
    #: (``stamp_horizon``); applies once the session has processed an input since its start or reset
    stamp_horizon_s: float = 3600.0
    #: memory bound of the best particle's path history: the session keeps at most
    #: ``max_path_history_bytes // (32 * particles)`` epochs (and at most ``path_history_max``)
    max_path_history_bytes: int = 256 * 1024 * 1024
    #: messages waiting for the ingest's admin thread (configs, messages of robots without a session);
    #: beyond it, or beyond ``admin_queue_bytes`` of payloads, a message is dropped ``admin_queue_full``
    admin_queue_size: int = 10_000
    admin_queue_bytes: int = 64 * 1024 * 1024
    #: wall seconds between checkpoints of a finite estimator state (restored when the state goes non-finite)
    checkpoint_period_s: float = 1.0
    #: the live GTSAM cross-check (docs/crosscheck-live.md): stream seconds between periodic batch checks
    #: of every session; 0 turns the cross-check off (no reference, no checks). ``serve`` defaults to 60.
    crosscheck_every_s: float = 0.0
    #: CPU of the check worker, a fraction of one core (its duty cycle; it also runs at low OS priority)
    crosscheck_cpu: float = 0.5
    #: threads that run the workers of a manager's sessions (service/session_pool.py); 0: a thread per session
    worker_threads: int = 2

    def __post_init__(self) -> None:
        if self.queue_size < 1 or self.reorder_max < 1:
            raise ValueError("queue_size and reorder_max must be >= 1")
        for name in (
            "queue_bytes", "total_queue_bytes", "max_particles", "max_sessions", "max_starts_per_minute",
            "max_payload_bytes", "max_map_payload_bytes", "max_path_history_bytes", "admin_queue_size",
            "admin_queue_bytes",
        ):
            if getattr(self, name) < 1:
                raise ValueError(f"{name}: expected a positive limit, got {getattr(self, name)}")
        for name in ("stamp_horizon_s", "checkpoint_period_s"):
            if not getattr(self, name) > 0:
                raise ValueError(f"{name}: expected a positive number of seconds, got {getattr(self, name)}")
        if self.path_history_max < 0 or self.path_history_max == 1:
            raise ValueError(f"path_history_max: expected 0 (all) or at least 2, got {self.path_history_max}")
        if self.worker_threads < 0:
            raise ValueError(
                f"worker_threads: expected a count >= 0 (0: a thread per session), got {self.worker_threads}"
            )
        if self.keep_recordings < 0:
            raise ValueError(f"keep_recordings: expected a count >= 0 (0 keeps all), got {self.keep_recordings}")
        if not (self.crosscheck_every_s >= 0 and self.crosscheck_every_s < float("inf")):
            raise ValueError(f"crosscheck_every_s: expected seconds >= 0 (0 turns the cross-check off), "
                             f"got {self.crosscheck_every_s}")
        if not 0 < self.crosscheck_cpu <= 1:
            raise ValueError(f"crosscheck_cpu: expected a fraction of one core in (0, 1], got {self.crosscheck_cpu}")
        if not (self.path_poses_per_s >= 0 and self.path_poses_per_s < float("inf")):
            raise ValueError(f"path_poses_per_s: expected poses a second >= 0 (0: a path with every map), "
                             f"got {self.path_poses_per_s}")
        if self.record_compression not in ("zstd", "lz4", "none"):
            raise ValueError(f"record_compression: expected one of zstd, lz4, none, got {self.record_compression!r}")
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


class ByteBudget:
    """A thread-safe budget of bytes shared by producers (e.g. every session's input queue).

    :meth:`try_acquire` takes ``n`` bytes if they fit and says whether they did; :meth:`release`
    gives them back. ``used`` and ``peak`` are for status and benchmarks.
    """

    def __init__(self, limit: int) -> None:
        if limit < 1:
            raise ValueError(f"ByteBudget: expected a positive limit in bytes, got {limit}")
        self.limit = int(limit)
        self._used = 0
        self._peak = 0
        self._lock = threading.Lock()

    def try_acquire(self, n: int) -> bool:
        with self._lock:
            if self._used + n > self.limit:
                return False
            self._used += n
            if self._used > self._peak:
                self._peak = self._used
            return True

    def release(self, n: int) -> None:
        with self._lock:
            self._used -= n
            if self._used < 0:  # a caller released more than it took: a bug, never negative
                self._used = 0

    @property
    def used(self) -> int:
        return self._used

    @property
    def peak(self) -> int:
        return self._peak
