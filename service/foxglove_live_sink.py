"""One robot's live Foxglove channels and the session's handle on them (docs/foxglove-live.md).

:class:`RobotSink` has the producer calls of :class:`service.recorder.Recorder`
(``write_input``, ``write_update``, ``write_estimate``, ``write_map``, ``write_reference``,
``write_crosscheck``, ``closed``, ``close``),
so a session feeds it like a second recorder. The channels are the recording's
(docs/recording.md) with the robot id in front (:func:`robot_topic`), the same schema names and
bytes (:data:`CHANNEL_SUFFIXES`) and the same ``json`` payloads the recorder's writer encodes,
``log_time`` = the stamp.

Cheap when nobody is subscribed: each call keeps a reference to the newest estimate or map (to
answer a later subscriber, see :data:`LATCHED`), tests one counter and returns; nothing is
encoded. The counters are kept by :class:`service.foxglove_live.FoxgloveLive` from the server's
subscribe callbacks. This module does not import foxglove-sdk: channels are handed in.
"""

from __future__ import annotations

import json
import logging
import math
import threading
from collections.abc import Callable
from typing import TYPE_CHECKING, Any

import numpy as np

from . import foxglove as fx
from .mcaplog import TOPICS
from .messages import SCHEMA_NAMES, MapEstimate, PoseEstimate, schema_bytes
from .messages_crosscheck import CrosscheckReport, ReferencePose
from .recorder_writer import CROSSCHECK_TOPICS, OUTPUT_TOPICS

if TYPE_CHECKING:
    from .messages import Control, GroundTruth, Observations, RunConfig, TrueMap

__all__ = ["CHANNEL_SUFFIXES", "LATCHED", "RobotSink", "RobotFeed", "LiveTopic", "robot_topic"]

log = logging.getLogger(__name__)

#: per-robot channel suffix -> (schema name, schema bytes): the recording's channels, in its order
CHANNEL_SUFFIXES: dict[str, tuple[str, bytes]] = {
    **{t: (SCHEMA_NAMES[m], schema_bytes(m)) for t, m in TOPICS.items()},
    **{
        t: (name, fx.schema_bytes(name) if name.startswith("foxglove.")
            else schema_bytes(PoseEstimate if t == "/slam/estimate" else MapEstimate))
        for t, name in OUTPUT_TOPICS.items()
    },
    **{
        t: (name, fx.schema_bytes(name) if name.startswith("foxglove.")
            else schema_bytes(ReferencePose if t == "/reference/estimate" else CrosscheckReport))
        for t, name in CROSSCHECK_TOPICS.items()
    },
}
_STATE_INPUTS = ("/config", "/truth/map")
_ESTIMATE = ("/slam/estimate", "/slam/pose")
_MAP = ("/slam/map", "/slam/landmarks", "/slam/path")
_REFERENCE = ("/reference/estimate", "/reference/pose")
#: suffixes whose newest message a new subscriber gets at once (the inputs that are state, and every output)
LATCHED = frozenset(_STATE_INPUTS + _ESTIMATE + _MAP + _REFERENCE + ("/crosscheck",))
_INPUT_SUFFIX: dict[type, str] = {m: t for t, m in TOPICS.items()}


def robot_topic(robot_id: str, suffix: str) -> str:
    """The live topic of a robot's channel: ``robot_topic("r1", "/slam/pose") == "/r1/slam/pose"``."""
    return f"/{robot_id}{suffix}"


def _dumps(obj: Any) -> bytes:
    return json.dumps(obj, separators=(",", ":"), allow_nan=False).encode()  # as the recorder's writer


def _finite(x: float, y: float, th: float) -> bool:
    return math.isfinite(x) and math.isfinite(y) and math.isfinite(th)


def map_payload(suffix: str, m: MapEstimate, path: np.ndarray | None, data: bytes | None = None) -> bytes | None:
    """The payload of map channel ``suffix`` for map ``m`` (``data``: its JSON if encoded already) and
    best path ``path`` (P, 3), or None (``/slam/path`` without a path): byte for byte what the
    recorder's writer writes."""
    if suffix == "/slam/map":
        return m.to_json() if data is None else data
    stamp = int(m.stamp_ns)
    if suffix == "/slam/landmarks":
        lms = m.landmarks
        ids = np.asarray([lm.id for lm in lms], dtype=np.int64)
        means = np.asarray([(lm.x, lm.y) for lm in lms], dtype=np.float64).reshape(-1, 2)
        covs = np.asarray([lm.covariance for lm in lms], dtype=np.float64).reshape(-1, 2, 2)
        return _dumps(fx.scene_update(stamp, ids, means, covs))
    if suffix == "/slam/path":
        return None if path is None else _dumps(fx.poses_in_frame(stamp, path))
    raise ValueError(f"{suffix!r}: expected one of {_MAP}")


class LiveTopic:
    """One channel: the foxglove-sdk ``Channel``, its subscription count and the messages sent."""

    __slots__ = ("suffix", "channel", "subs", "sent")

    def __init__(self, suffix: str, channel: Any) -> None:
        self.suffix, self.channel, self.subs, self.sent = suffix, channel, 0, 0

    def log(self, data: bytes, stamp: int) -> None:
        self.sent += 1  # before the send: a subscriber counted after this sees the message or gets it latched
        self.channel.log(data, log_time=stamp)


class RobotFeed:
    """One robot's channels and newest state, shared by the sinks of its sessions (``refs`` of them:
    a restarted session overlaps the old one). ``active`` counts the subscriptions over all its
    channels; ``lock`` orders a latched resend with the session's sends."""

    def __init__(self, robot_id: str, topics: dict[str, LiveTopic], release: Callable[["RobotFeed"], None]) -> None:
        self.robot_id, self.t, self.release = robot_id, topics, release
        self.refs = 0
        self.active = 0
        self.lock = threading.Lock()
        self.closed = False
        self.last: dict[str, tuple[int, bytes]] = {}  # newest /config and /truth/map: (stamp, payload)
        self.last_est: tuple[int, bytes, float, float, float] | None = None
        self.last_map: tuple[MapEstimate, np.ndarray | None, bytes | None] | None = None
        self.last_ref: tuple[int, bytes, float, float, float] | None = None  # the cross-check's reference pose
        self.errors = 0

    def send_est(self, stamp: int, data: bytes, x: float, y: float, th: float, pose: bool) -> None:
        """Under ``lock``, after the caller saw ``active``."""
        t = self.t["/slam/estimate"]
        if t.subs:
            t.log(data, stamp)
        p = self.t["/slam/pose"]
        if pose and p.subs and _finite(x, y, th):
            p.log(fx.pose_in_frame_json(stamp, x, y, th), stamp)

    def send_map(self, m: MapEstimate, path: np.ndarray | None, data: bytes | None, only: str | None = None) -> None:
        """Under ``lock``: the map's channels that have subscribers (or just ``only``)."""
        stamp = int(m.stamp_ns)
        for suffix in _MAP if only is None else (only,):
            t = self.t[suffix]
            if t.subs:
                payload = map_payload(suffix, m, path, data)
                if payload is not None:
                    t.log(payload, stamp)

    def resend(self, suffix: str, seen: int) -> None:
        """Send the newest message of ``suffix`` again: a client subscribed when ``seen`` messages had
        been sent on it; nothing is sent if a newer one went out since (the client got that one)."""
        with self.lock:
            t = self.t[suffix]
            if self.closed or t.sent != seen:
                return
            if suffix in _STATE_INPUTS:
                item = self.last.get(suffix)
                if item is not None:
                    t.log(item[1], item[0])
            elif suffix in _ESTIMATE or suffix in _REFERENCE:
                e = self.last_est if suffix in _ESTIMATE else self.last_ref
                if e is not None:
                    stamp, data, x, y, th = e
                    if suffix in ("/slam/estimate", "/reference/estimate"):
                        t.log(data, stamp)
                    elif _finite(x, y, th):
                        t.log(fx.pose_in_frame_json(stamp, x, y, th), stamp)
            elif suffix == "/crosscheck":
                item = self.last.get(suffix)
                if item is not None:
                    t.log(item[1], item[0])
            elif self.last_map is not None:
                self.send_map(*self.last_map, only=suffix)

    def write_reference(self, stamp: int, data: bytes, x: float, y: float, th: float) -> None:
        """``/reference/estimate`` (a ReferencePose's JSON) and ``/reference/pose`` (PoseInFrame; not for a
        non-finite pose), as the recorder's writer writes them. Any thread."""
        self.last_ref = (stamp, data, x, y, th)
        if not self.active or self.closed:
            return
        with self.lock:
            t = self.t["/reference/estimate"]
            if t.subs:
                t.log(data, stamp)
            p = self.t["/reference/pose"]
            if p.subs and _finite(x, y, th):
                p.log(fx.pose_in_frame_json(stamp, x, y, th), stamp)

    def write_crosscheck(self, stamp: int, data: bytes) -> None:
        """``/crosscheck`` (a CrosscheckReport's JSON). Any thread."""
        self.last["/crosscheck"] = (stamp, data)
        t = self.t["/crosscheck"]
        if self.active and t.subs and not self.closed:
            with self.lock:
                t.log(data, stamp)

    def failed(self, what: str) -> None:
        self.errors += 1
        if self.errors == 1:
            log.warning("foxglove live: robot %s: %s failed (later failures are counted only)", self.robot_id, what,
                        exc_info=True)


class RobotSink:
    """One session's handle on a robot's live channels, with :class:`~service.recorder.Recorder`'s
    producer calls. Never raises into the session: a failure is counted (``FoxgloveLive.stats()``)
    and logged once; calls after :meth:`close` are ignored."""

    __slots__ = ("_f", "_closed")

    def __init__(self, feed: RobotFeed) -> None:
        self._f = feed
        self._closed = False

    @property
    def robot_id(self) -> str:
        return self._f.robot_id

    @property
    def closed(self) -> bool:
        return self._closed

    @property
    def subscribed(self) -> bool:
        """True while some client is subscribed to one of this robot's channels."""
        return self._f.active > 0 and not self._closed

    def write_input(self, msg: "RunConfig | Control | Observations | GroundTruth | TrueMap",
                    raw: bytes | None = None) -> None:
        """An accepted input on its channel (``raw``: its JSON as received; else ``msg.to_json()``;
        the config is always ``msg.to_json()``, as in the recording)."""
        f = self._f
        if self._closed:
            return
        try:
            suffix = _INPUT_SUFFIX[type(msg)]
            t = f.t[suffix]
            if suffix == "/config":
                item = (int(msg.start_stamp_ns), msg.to_json())  # type: ignore[union-attr]
            elif suffix == "/truth/map" or (f.active and t.subs):
                item = (int(msg.stamp_ns), msg.to_json() if raw is None else raw)  # type: ignore[union-attr]
            else:
                return
            if suffix in _STATE_INPUTS:
                f.last[suffix] = item
            if f.active and t.subs:
                with f.lock:
                    t.log(item[1], item[0])
        except Exception:  # noqa: BLE001 - the live view never breaks a session
            f.failed("an input")

    def write_estimate(self, stamp_ns: int, data: bytes, x: float, y: float, theta: float, *,
                       foxglove_pose: bool = True) -> None:
        """``/slam/estimate`` (``data``: a PoseEstimate's JSON) and, with ``foxglove_pose``, ``/slam/pose``."""
        f = self._f
        f.last_est = (stamp_ns, data, x, y, theta)
        if not f.active or self._closed:
            return
        try:
            with f.lock:
                f.send_est(stamp_ns, data, x, y, theta, foxglove_pose)
        except Exception:  # noqa: BLE001
            f.failed("an estimate")

    def write_update(self, topic: str, stamp_ns: int, raw: bytes, data: bytes, x: float, y: float, theta: float,
                     foxglove_pose: bool) -> None:
        """One processed input (``raw`` on its log ``topic``, e.g. ``/control``) and the estimate after it."""
        f = self._f
        f.last_est = (stamp_ns, data, x, y, theta)
        if not f.active or self._closed:
            return
        try:
            with f.lock:
                t = f.t[topic]
                if t.subs:
                    t.log(raw, stamp_ns)
                f.send_est(stamp_ns, data, x, y, theta, foxglove_pose)
        except Exception:  # noqa: BLE001
            f.failed("an update")

    def write_map(self, m: MapEstimate, path_poses: Any | None = None, *, data: bytes | None = None) -> None:
        """``/slam/map``, ``/slam/landmarks`` and (with ``path_poses`` (P, 3)) ``/slam/path``; ``data``:
        ``m.to_json()`` when the caller has it already. The arrays are kept by reference for a later
        subscriber: hand over ones that are not changed later (an :class:`~estimators.base.Estimate`'s
        are not)."""
        f = self._f
        if self._closed:
            return
        try:
            path = None if path_poses is None else np.asarray(path_poses, dtype=np.float64).reshape(-1, 3)
            f.last_map = (m, path, data)
            if f.active:
                with f.lock:
                    f.send_map(m, path, data)
        except Exception:  # noqa: BLE001
            f.failed("a map")

    def write_reference(self, stamp_ns: int, data: bytes, x: float, y: float, theta: float) -> None:
        """The live cross-check's causal reference pose: ``/reference/estimate`` (``data``: a ReferencePose's
        JSON) and ``/reference/pose`` (as :meth:`service.recorder.Recorder.write_reference`)."""
        if self._closed:
            return
        try:
            self._f.write_reference(int(stamp_ns), data, x, y, theta)
        except Exception:  # noqa: BLE001
            self._f.failed("a reference pose")

    def write_crosscheck(self, stamp_ns: int, data: bytes) -> None:
        """One cross-check report on ``/crosscheck`` (``data``: a CrosscheckReport's JSON)."""
        if self._closed:
            return
        try:
            self._f.write_crosscheck(int(stamp_ns), data)
        except Exception:  # noqa: BLE001
            self._f.failed("a cross-check report")

    def close(self) -> None:
        """Idempotent; the robot's channels are unadvertised once its last sink closes."""
        if not self._closed:
            self._closed = True
            self._f.release(self._f)
