"""The pieces of a dashboard frame (split out of ``service/dashboard_feed.py``, which re-exports
:class:`Track` and :func:`ellipse_2sigma`): 2-sigma ellipses of 2x2 covariances, tracks thinned to
points ``min_step`` apart and sent to each browser as deltas, the truth a robot streamed, and the
pose and counters of a frame. Pure data, no threads or I/O; see docs/dashboard.md.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any

import numpy as np

__all__ = ["ellipse_2sigma", "Track", "TruthBuffer", "track_delta", "pose_frame", "status_counters"]


def ellipse_2sigma(cov2: list[float] | np.ndarray) -> tuple[float, float, float]:
    """The 2-sigma ellipse of a row-major 2x2 covariance: semi-axes (major, minor) in metres and the
    major axis' angle in radians (counter-clockwise from +x)."""
    c = np.asarray(cov2, dtype=float).reshape(2, 2)
    c = 0.5 * (c + c.T)
    vals, vecs = np.linalg.eigh(c)  # ascending
    vals = np.clip(vals, 0.0, None)
    major = vecs[:, 1]
    return 2.0 * math.sqrt(vals[1]), 2.0 * math.sqrt(vals[0]), math.atan2(major[1], major[0])


@dataclass
class Track:
    """Points at least ``min_step`` apart, at most ``max_points`` (then halved: ``generation`` + 1)."""

    min_step: float
    max_points: int
    points: list[tuple[float, float]] = field(default_factory=list)
    generation: int = 0

    def add(self, x: float, y: float) -> None:
        """Append ``(x, y)`` (rounded to mm) unless it is within ``min_step`` of the last point."""
        if self.points:
            px, py = self.points[-1]
            if math.hypot(x - px, y - py) < self.min_step:
                return
        self.points.append((round(x, 3), round(y, 3)))
        if len(self.points) > self.max_points:
            self.points = self.points[::2]
            self.generation += 1

    def clear(self) -> None:
        """Drop every point (a new generation: clients drop theirs too)."""
        self.points = []
        self.generation += 1


@dataclass
class TruthBuffer:
    """A robot's truth kept for the dashboard: poses by stamp until the estimate passes them, the true map."""

    stamps: list[int] = field(default_factory=list)  # ascending, not yet compared with the estimate
    xy: dict[int, tuple[float, float]] = field(default_factory=dict)
    last_stamp: int | None = None
    true_map: list[tuple[int, float, float]] = field(default_factory=list)


def track_delta(track: Track, gen: int, sent: int) -> dict[str, Any]:
    """The points of ``track`` after the ``sent`` a client holds of generation ``gen`` (``reset``: drop yours first)."""
    reset = gen != track.generation
    start = 0 if reset else min(sent, len(track.points))
    return {"reset": reset, "points": track.points[start:]}


def pose_frame(p: Any) -> dict[str, Any]:
    """A ``PoseEstimate`` as the frame's pose, with the 2-sigma ellipse of its position covariance when it has one."""
    out: dict[str, Any] = {"x": p.x, "y": p.y, "theta": p.theta, "stamp_ns": p.stamp_ns, "update_index": p.update_index}
    if p.covariance is not None:
        c = p.covariance
        a, b, ang = ellipse_2sigma([c[0], c[1], c[3], c[4]])
        out["ellipse"] = {"a": a, "b": b, "angle": ang}
    return out


def status_counters(st: Any) -> dict[str, Any]:
    """A ``SessionStatus`` as the frame's counters (rejected, dropped and late summed over their reasons)."""
    return {
        "state": st.state,
        "state_reason": st.state_reason,
        "estimator": st.estimator,
        "particles": st.particles,
        "controls": st.controls_processed,
        "observations": st.observations_processed,
        "truth": st.truth_received,
        "received": st.received,
        "pending": st.pending,
        "rejected": sum(st.rejected.values()),
        "dropped": sum(st.dropped.values()),
        "late": sum(st.late.values()),
        "diverged": st.diverged,
        "default_config": st.default_config,
        "recording": st.recording,
        "closed": st.closed,
    }
