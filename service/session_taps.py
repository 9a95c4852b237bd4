"""Session taps: observers fed every live session's inputs, estimates and maps, like a second recorder.

A tap has the recorder's write interface (:class:`SessionTap`); a *tap factory* registered with
:func:`register_tap_factory` is asked for one tap per new session (``factory(robot_id, config)``,
None to skip that robot). The live Foxglove server (docs/foxglove-live.md), the live GTSAM
cross-check and the ROS 2 outputs are taps. A session calls its taps on its worker thread, in
order, after the recorder: a tap must be cheap (hand work to its own thread or process) and must
not raise; one that raises is logged, counted in the session's ``internal_errors`` and skipped
for that call, never retried and never allowed to stop the estimate.
"""

from __future__ import annotations

import logging
import threading
from collections.abc import Callable
from typing import Any, Protocol

log = logging.getLogger(__name__)

__all__ = ["SessionTap", "TapFactory", "register_tap_factory", "taps_for"]


class SessionTap(Protocol):
    """What a session calls (the same methods, with the same arguments, as :class:`service.recorder.Recorder`)."""

    def write_input(self, msg: Any, raw: bytes | None = None) -> None:
        """An accepted input (the config first, at the session's start), ``raw`` its JSON as received."""

    def write_estimate(self, stamp_ns: int, data: bytes, x: float, y: float, theta: float, *,
                       foxglove_pose: bool = True) -> None:
        """A pose estimate without an input (after a reset); ``data`` is the PoseEstimate JSON."""

    def write_update(self, topic: str, stamp_ns: int, raw: bytes, data: bytes, x: float, y: float, theta: float,
                     foxglove_pose: bool = True) -> None:
        """One processed input (its recording topic and JSON ``raw``) and the pose estimate after it."""

    def write_map(self, m: Any, path_poses: Any | None = None, *, data: bytes | None = None) -> None:
        """A MapEstimate (``data`` its JSON) and the best particle's path (N, 3)."""

    def close(self) -> None:
        """The session ended; no call follows."""


TapFactory = Callable[[str, Any], "SessionTap | None"]

_lock = threading.Lock()
_factories: list[TapFactory] = []


def register_tap_factory(factory: TapFactory) -> Callable[[], None]:
    """Ask ``factory(robot_id, config)`` for a tap for every session created from now on; returns the
    function that unregisters it (sessions already running keep their taps until they close)."""
    with _lock:
        _factories.append(factory)

    def unregister() -> None:
        with _lock:
            if factory in _factories:
                _factories.remove(factory)

    return unregister


def taps_for(robot_id: str, config: Any) -> tuple[SessionTap, ...]:
    """The taps of a new session of ``robot_id`` (a factory that raises is logged and skipped)."""
    with _lock:
        factories = list(_factories)
    taps: list[SessionTap] = []
    for f in factories:
        try:
            tap = f(robot_id, config)
        except Exception:  # noqa: BLE001 - a tap factory never stops a session from starting
            log.exception("robot %s: tap factory %r failed; the session runs without that tap", robot_id, f)
            continue
        if tap is not None:
            taps.append(tap)
    return tuple(taps)
