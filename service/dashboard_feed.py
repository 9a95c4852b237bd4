"""What the live dashboard shows, computed once for every browser: :class:`DashboardFeed`.

A thread samples every robot session's published snapshot (``RobotSession.pose()``, ``.status()``,
``.map()``: reads that never wait for the filter) every ``period_s``, and its causal mean trajectory
(``.trajectory()``) every ``trajectory_period_s``, and builds one JSON-ready frame per robot: counters,
the pose with its 2-sigma ellipse, the landmarks with theirs, the estimated track (the mean poses), the
true track and landmarks when the robot streams truth, and the position RMSE against truth over every
mean pose whose stamp has a truth pose. Truth is not kept by the sessions, so the feed subscribes to the robots' truth keys
itself (``sofastslam/robots/<id>/truth`` and ``.../truth/map``, validated as the session does).

The sessions are sampled only while at least one stream is open (:meth:`DashboardFeed.attach`); the
RMSE then catches up from the session's mean trajectory, against the truth kept meanwhile (the newest
``MAX_TRUTH_STAMPS`` poses per robot). Tracks are kept as points at least ``min_step_m`` apart (at most ``max_track_points``; past that every
other point is dropped and the track's ``generation`` changes), so a browser receives only the points
appended since its last frame (:meth:`DashboardFeed.frames_since`). See docs/dashboard.md.
Tracks, ellipses and the frame's pose and counters are in ``service/dashboard_frames.py``.
"""

from __future__ import annotations

import bisect
import logging
import math
import threading
from collections import OrderedDict
from dataclasses import dataclass, field
from typing import Any

from .dashboard_crosscheck import crosscheck_frame, crosscheck_key, crosscheck_source
from .messages import GroundTruth, MessageError, TrueMap, is_robot_id, parse
from .dashboard_frames import Track, TruthBuffer, ellipse_2sigma, pose_frame, status_counters, track_delta
from .messages_batch import Batch

__all__ = ["DashboardFeed", "Track", "ellipse_2sigma"]

log = logging.getLogger(__name__)

KEY_PREFIX = "sofastslam"
MAX_TRUTH_STAMPS = 20_000  # truth poses held per robot for the RMSE until the estimate reaches their stamp


@dataclass
class _Robot:
    session: Any
    track: Track
    truth_track: Track
    truth: TruthBuffer = field(default_factory=TruthBuffer)
    sq_sum: float = 0.0
    n_matched: int = 0
    mean_done_stamp: int = -1
    last_update: int = -1
    last_map_update: int = -1
    landmarks: list[dict[str, float]] = field(default_factory=list)
    version: int = 0
    frame: dict[str, Any] = field(default_factory=dict)
    next_traj: float = 0.0
    cc_report: Any = None  # the latest GTSAM cross-check report seen, its key and when it was first seen
    cc_key: tuple[int, int, int] | None = None
    cc_seen: float = 0.0


class DashboardFeed:
    """Frames of every robot for the dashboard's stream (``GET /v1/stream``). Thread-safe."""

    def __init__(
        self,
        manager: Any,
        zenoh_session: Any | None,
        *,
        period_s: float = 0.2,
        trajectory_period_s: float = 1.0,
        min_step_m: float = 0.25,
        max_track_points: int = 4000,
    ) -> None:
        self._manager = manager
        self._crosscheck = crosscheck_source(manager)  # None: this service runs no live cross-check
        self._crosscheck_failed = False
        self.period_s = period_s
        self.trajectory_period_s = trajectory_period_s
        self._min_step = min_step_m
        self._max_points = max_track_points
        self._robots: dict[str, _Robot] = {}
        self._pending_truth: OrderedDict[str, TruthBuffer] = OrderedDict()  # truth of robots without a session yet
        self._lock = threading.Lock()
        self._changed = threading.Condition(self._lock)
        self.tick = 0
        self._viewers = 0  # open streams; the sessions are sampled only while someone watches
        self._stop = threading.Event()
        self._subs: list[Any] = []
        if zenoh_session is not None:
            self._subs.append(zenoh_session.declare_subscriber(f"{KEY_PREFIX}/robots/*/truth", self._on_truth))
            self._subs.append(zenoh_session.declare_subscriber(f"{KEY_PREFIX}/robots/*/truth/map", self._on_truth))
            self._subs.append(zenoh_session.declare_subscriber(f"{KEY_PREFIX}/robots/*/batch", self._on_batch))
        self._thread = threading.Thread(target=self._loop, name="dashboard-feed", daemon=True)
        self._thread.start()

    # ------------------------------------------------------------------ truth (zenoh callback)
    def _on_truth(self, sample: Any) -> None:
        try:
            self.take_truth(str(sample.key_expr), sample.payload.to_bytes())
        except Exception:  # noqa: BLE001 - never raise into zenoh's thread
            log.exception("dashboard: truth message on %s not taken", sample.key_expr)

    def _on_batch(self, sample: Any) -> None:
        try:
            payload = sample.payload.to_bytes()
            if b'"truth"' in payload:  # a batching publisher's truth poses (docs/messages.md, "Batches")
                self.take_truth(str(sample.key_expr), payload)
        except Exception:  # noqa: BLE001 - never raise into zenoh's thread
            log.exception("dashboard: batch on %s not taken", sample.key_expr)

    def take_truth(self, key: str, payload: bytes) -> bool:
        """Keep a truth pose, true map or a batch's truth poses published on ``key``; False (logged at debug) when invalid."""
        parts = key.split("/")
        if len(parts) < 4 or parts[0] != KEY_PREFIX or parts[1] != "robots" or not is_robot_id(parts[2]):
            return False
        rid, channel = parts[2], "/".join(parts[3:])
        model: type[GroundTruth | TrueMap | Batch] = {"truth": GroundTruth, "batch": Batch}.get(channel, TrueMap)
        try:
            msg = parse(model, payload)
        except MessageError as exc:
            log.debug("dashboard: invalid truth of %s: %s", rid, exc)
            return False
        if isinstance(msg, Batch):
            return all([self._keep_truth(rid, g) for g in msg.truth])
        return self._keep_truth(rid, msg)

    def _keep_truth(self, rid: str, msg: GroundTruth | TrueMap) -> bool:
        with self._lock:
            r = self._robots.get(rid)
            truth = r.truth if r is not None else self._pending_truth.setdefault(rid, TruthBuffer())
            if r is None:
                self._pending_truth.move_to_end(rid)
                while len(self._pending_truth) > 64:
                    self._pending_truth.popitem(last=False)
            if isinstance(msg, TrueMap):
                truth.true_map = [(lm.id, lm.x, lm.y) for lm in msg.landmarks]
                return True
            if truth.last_stamp is not None and msg.stamp_ns < truth.last_stamp:  # a new run of the robot
                truth.stamps.clear()
                truth.xy.clear()
                if r is not None:
                    r.truth_track.clear()
            truth.last_stamp = msg.stamp_ns
            if msg.stamp_ns not in truth.xy:
                truth.stamps.append(msg.stamp_ns)
            truth.xy[msg.stamp_ns] = (msg.x, msg.y)
            while len(truth.stamps) > MAX_TRUTH_STAMPS:
                truth.xy.pop(truth.stamps.pop(0), None)
            if r is not None:
                r.truth_track.add(msg.x, msg.y)
        return True

    # ------------------------------------------------------------------ sampling thread
    def _loop(self) -> None:
        import time

        while not self._stop.wait(self.period_s):
            if self._viewers <= 0:
                continue
            try:
                self.sample(time.monotonic())
            except Exception:  # noqa: BLE001 - the feed must outlive one bad sample
                log.exception("dashboard: sampling the sessions failed")

    def sample(self, now: float) -> None:
        """Read every session once and update the frames of those that changed."""
        sessions = {s.robot_id: s for s in self._manager.sessions()}
        with self._lock:
            for rid in list(self._robots):
                if rid not in sessions:
                    del self._robots[rid]
            for rid, s in sessions.items():
                r = self._robots.get(rid)
                if r is None or r.session is not s:
                    truth = self._pending_truth.pop(rid, None) or (r.truth if r is not None else TruthBuffer())
                    r = _Robot(
                        session=s,
                        track=Track(self._min_step, self._max_points, generation=0 if r is None else r.track.generation + 1),
                        truth_track=Track(self._min_step, self._max_points,
                                          generation=0 if r is None else r.truth_track.generation + 1),
                        truth=truth,
                    )
                    for st in truth.stamps:
                        r.truth_track.add(*truth.xy[st])
                    self._robots[rid] = r
        for rid, r in list(self._robots.items()):
            try:
                self._sample_robot(rid, r, now)
            except Exception:  # noqa: BLE001 - one robot's failure never stops the others' frames
                log.exception("dashboard: sampling robot %s failed", rid)
        with self._changed:
            self.tick += 1
            self._changed.notify_all()

    def _sample_robot(self, rid: str, r: _Robot, now: float) -> None:
        s = r.session
        st = s.status()
        pose = s.pose()
        update = -1 if pose is None else pose.update_index
        m = s.map()
        report = self._latest_crosscheck(rid)
        traj = None
        if now >= r.next_traj and update != r.last_update:
            traj = s.trajectory()
            r.next_traj = now + self.trajectory_period_s
        with self._lock:
            if m.update_index != r.last_map_update:
                r.last_map_update = m.update_index
                r.landmarks = []
                for lm in m.landmarks:
                    a, b, ang = ellipse_2sigma(lm.covariance)
                    r.landmarks.append({"id": lm.id, "x": round(lm.x, 3), "y": round(lm.y, 3),
                                        "a": round(a, 3), "b": round(b, 3), "angle": round(ang, 4)})
            if traj is not None:
                self._consume_mean(r, traj.mean_stamps_ns, traj.mean)
            key = crosscheck_key(report)
            cc_changed = key != r.cc_key
            if cc_changed:
                r.cc_report, r.cc_key, r.cc_seen = report, key, now
            changed = update != r.last_update or traj is not None or not r.frame or cc_changed
            r.last_update = update
            if not changed and r.frame and r.frame["status"] == status_counters(st):
                return
            r.version += 1
            r.frame = {
                "id": rid,
                "version": r.version,
                "status": status_counters(st),
                "pose": None if pose is None else pose_frame(pose),
                "landmarks": r.landmarks,
                "n_eff": m.n_eff,
                "particles": m.particles,
                "rmse_m": math.sqrt(r.sq_sum / r.n_matched) if r.n_matched else None,
                "rmse_epochs": r.n_matched,
                "has_truth": bool(r.truth.xy) or bool(r.truth_track.points),
                "true_landmarks": [{"id": i, "x": x, "y": y} for i, x, y in r.truth.true_map],
                "crosscheck_available": self._crosscheck is not None,
                "crosscheck": None if r.cc_report is None else crosscheck_frame(
                    r.cc_report, age_s=now - r.cc_seen, live_stamp_ns=None if pose is None else pose.stamp_ns),
            }

    def _latest_crosscheck(self, rid: str) -> Any:
        """The robot's latest GTSAM cross-check report (None: none yet, or no live cross-check here);
        a failing lookup is logged once and shows as none."""
        if self._crosscheck is None:
            return None
        try:
            return self._crosscheck(rid)
        except Exception:  # noqa: BLE001 - the dashboard must outlive a failing lookup
            if not self._crosscheck_failed:
                self._crosscheck_failed = True
                log.exception("dashboard: the cross-check of %s could not be read", rid)
            return None

    def _consume_mean(self, r: _Robot, stamps: list[int], mean: list[tuple[float, float, float]]) -> None:
        """Add the mean poses newer than the last consumed one to the track, and to the RMSE where truth
        has the same stamp (the paper's eq. 39 error: the weighted-mean position at every control)."""
        start = bisect.bisect_right(stamps, r.mean_done_stamp)
        if start >= len(stamps):
            if stamps and stamps[-1] < r.mean_done_stamp:  # the session was reset to an earlier time
                r.mean_done_stamp = -1
            return
        t = r.truth
        for i in range(start, len(stamps)):
            x, y, _th = mean[i]
            r.track.add(x, y)
            xy = t.xy.get(stamps[i])
            if xy is not None:
                r.sq_sum += (x - xy[0]) ** 2 + (y - xy[1]) ** 2
                r.n_matched += 1
        r.mean_done_stamp = stamps[-1]
        k = bisect.bisect_right(t.stamps, r.mean_done_stamp)  # truth the estimate has passed: not needed again
        for st in t.stamps[:k]:
            t.xy.pop(st, None)
        del t.stamps[:k]

    # ------------------------------------------------------------------ readers
    def attach(self) -> None:
        """A stream opened: sample the sessions from now on (at once for the first viewer)."""
        with self._lock:
            self._viewers += 1

    def detach(self) -> None:
        """A stream closed; sampling stops with the last one (truth is still kept meanwhile)."""
        with self._lock:
            self._viewers = max(0, self._viewers - 1)

    def wait(self, tick: int, timeout: float) -> int:
        """Block until a sample newer than ``tick`` (or ``timeout``); the current tick."""
        with self._changed:
            self._changed.wait_for(lambda: self.tick > tick or self._stop.is_set(), timeout)
            return self.tick

    def frames_since(self, seen: dict[str, tuple[int, int, int, int, int]]) -> tuple[list[dict[str, Any]], list[str]]:
        """Frames a client has not seen, and the robots it knows that are gone. ``seen`` maps a robot to
        (frame version, track generation, track points sent, truth points sent, truth generation) and is
        updated in place. Each frame carries only the track points after those sent (``track.reset``
        True when the client must drop its points first)."""
        out = []
        with self._lock:
            gone = [rid for rid in seen if rid not in self._robots]
            for rid in gone:
                del seen[rid]
            for rid, r in self._robots.items():
                if not r.frame:
                    continue
                ver, gen, sent, tgen, tsent = seen.get(rid, (-1, -1, 0, -1, 0))
                if ver == r.version and tsent == len(r.truth_track.points) and tgen == r.truth_track.generation:
                    continue
                frame = dict(r.frame)
                frame["track"] = track_delta(r.track, gen, sent)
                frame["truth_track"] = track_delta(r.truth_track, tgen, tsent)
                seen[rid] = (r.version, r.track.generation, len(r.track.points),
                             r.truth_track.generation, len(r.truth_track.points))
                out.append(frame)
        return out, gone

    def close(self) -> None:
        for sub in self._subs:
            try:
                sub.undeclare()
            except Exception:  # noqa: BLE001
                log.debug("dashboard: undeclare failed", exc_info=True)
        self._stop.set()
        with self._changed:
            self._changed.notify_all()
        self._thread.join(timeout=5.0)

    def __enter__(self) -> "DashboardFeed":
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


