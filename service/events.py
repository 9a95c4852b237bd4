"""Session events: published on ``sofastslam/slam/<id>/events`` and kept (the last few per robot) for status.

An :class:`EventPublisher` is shared by the :class:`~service.manager.SessionManager` and its
sessions. Events are rare (a config rejected, a session restarted, a state restored after it
went non-finite, the recording moved to a new file), so each is a one-shot Zenoh put with DROP
congestion control; a failed put is logged, never raised. See docs/limits.md.
"""

from __future__ import annotations

import logging
import threading
import time
from collections import deque
from typing import Any

from .messages import EventKind, SessionEvent

__all__ = ["EventPublisher", "events_key"]

log = logging.getLogger(__name__)


def events_key(robot_id: str, prefix: str = "sofastslam") -> str:
    """The Zenoh key of a robot's events."""
    return f"{prefix}/slam/{robot_id}/events"


class EventPublisher:
    """Publish :class:`~service.messages.SessionEvent` s and keep the newest ``history`` per robot.

    ``zenoh_session`` None only keeps them (tests, no Zenoh). Thread-safe. The number of robots
    kept is bounded too (``max_robots``; the robot whose newest event is oldest is forgotten).
    """

    def __init__(self, zenoh_session: Any | None, *, history: int = 50, max_robots: int = 4096) -> None:
        if history < 1 or max_robots < 1:
            raise ValueError(f"EventPublisher: expected history and max_robots >= 1, got {history}, {max_robots}")
        self._zs = zenoh_session
        self._history = history
        self._max_robots = max_robots
        self._recent: dict[str, deque[SessionEvent]] = {}
        self._lock = threading.Lock()
        self.published = 0
        self.failed = 0
        #: events not emitted because one of the same robot, kind and reason was emitted within ``throttle_s``
        self.suppressed = 0
        self._last: dict[tuple[str, str, str], float] = {}

    def emit(
        self, robot_id: str, kind: EventKind, message: str, reason: str = "", *, throttle_s: float = 0.0,
        **details: Any,
    ) -> SessionEvent | None:
        """Build, keep and publish one event; returns it.

        With ``throttle_s`` > 0 an event of the same robot, kind and reason emitted less than
        ``throttle_s`` ago suppresses this one (returns None, counted in ``suppressed``): a flood
        of rejected configs costs counters, not a flood of events.
        """
        if throttle_s > 0:
            now = time.monotonic()
            key = (robot_id, kind, reason)
            with self._lock:
                last = self._last.get(key)
                if last is not None and now - last < throttle_s:
                    self.suppressed += 1
                    return None
                if len(self._last) >= 4 * self._max_robots:
                    self._last = {k: t for k, t in self._last.items() if now - t < throttle_s}
                    if len(self._last) >= 4 * self._max_robots:
                        self._last.clear()
                self._last[key] = now
        ev = SessionEvent(
            robot_id=robot_id, time_unix_s=time.time(), kind=kind, reason=reason, message=message, details=details
        )
        self.publish(ev)
        return ev

    def publish(self, event: SessionEvent) -> None:
        with self._lock:
            q = self._recent.pop(event.robot_id, None)  # re-inserted last: dict order is recency
            if q is None:
                q = deque(maxlen=self._history)
                while len(self._recent) >= self._max_robots:
                    self._recent.pop(next(iter(self._recent)))
            q.append(event)
            self._recent[event.robot_id] = q
        zs = self._zs
        if zs is None:
            return
        try:
            import zenoh

            zs.put(events_key(event.robot_id), event.to_json(), congestion_control=zenoh.CongestionControl.DROP)
            self.published += 1
        except Exception as exc:  # noqa: BLE001 - the zenoh session may be closing; events are best effort
            self.failed += 1
            log.debug("event for %s not published: %s", event.robot_id, exc)

    def recent(self, robot_id: str) -> list[SessionEvent]:
        """The robot's newest events, oldest first."""
        with self._lock:
            return list(self._recent.get(robot_id, ()))
