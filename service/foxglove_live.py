"""Foxglove live: a Foxglove WebSocket server carrying every robot's recording channels.

``serve --foxglove HOST:PORT`` starts one :class:`FoxgloveLive` (the official ``foxglove-sdk``
package, the optional extra ``pip install -e ".[foxglove]"``). Each robot's channels are the
recording's channels (docs/recording.md) with the robot id in front: ``/<robot>/slam/pose``,
``/<robot>/slam/path``, ``/<robot>/slam/landmarks``, ``/<robot>/slam/map``,
``/<robot>/slam/estimate``, ``/<robot>/config``, ``/<robot>/control``, ``/<robot>/observations``,
``/<robot>/truth``, ``/<robot>/truth/map``; same schemas (name and bytes), same ``json``
payloads, ``log_time`` = the stamp. docs/foxglove-live.md has the details.

A session feeds it through a :class:`RobotSink`, which has the producer calls of
:class:`service.recorder.Recorder` (``write_input``, ``write_update``, ``write_estimate``,
``write_map``, ``closed``, ``close``). A sink is cheap when nobody is subscribed: every call
returns after one attribute test (plus keeping a reference to the newest estimate and map), and
nothing is encoded. Subscriptions are counted from the server's own callbacks
(``ServerListener.on_subscribe`` / ``on_unsubscribe``). A client that subscribes to a topic that
holds state (config, true map, estimate, pose, map, path, landmarks) gets its newest message at
once, sent by a helper thread, so Foxglove draws an idle robot too.

Security: the SDK's WebSocket server (0.30) authenticates no client, so :class:`FoxgloveLive`
listens on loopback only (``127.0.0.0/8``, ``::1``, ``localhost``) and refuses any other host,
whether or not the service has a token (docs/foxglove-live.md: reach it over an SSH tunnel).
The server advertises no capability: clients cannot publish, call services or set parameters.
"""

from __future__ import annotations

import ipaddress
import json
import logging
import math
import queue
import threading
from typing import TYPE_CHECKING, Any

import numpy as np

from . import foxglove as fx
from .mcaplog import TOPICS
from .messages import SCHEMA_NAMES, MapEstimate, PoseEstimate, schema_bytes
from .recorder_writer import OUTPUT_TOPICS

if TYPE_CHECKING:
    from .messages import Control, GroundTruth, Observations, RunConfig, TrueMap

__all__ = [
    "FoxgloveLive",
    "FoxgloveExposureError",
    "RobotSink",
    "CHANNEL_SUFFIXES",
    "LATCHED",
    "active",
    "robot_sink",
    "robot_topic",
    "parse_address",
    "check_address",
    "is_loopback_host",
]

log = logging.getLogger(__name__)

#: per-robot channel suffix -> (schema name, schema bytes): the recording's channels, in its order
CHANNEL_SUFFIXES: dict[str, tuple[str, bytes]] = {
    **{t: (SCHEMA_NAMES[m], schema_bytes(m)) for t, m in TOPICS.items()},
    **{
        t: (name, fx.schema_bytes(name) if name.startswith("foxglove.")
            else schema_bytes(PoseEstimate if t == "/slam/estimate" else MapEstimate))
        for t, name in OUTPUT_TOPICS.items()
    },
}
#: suffixes whose newest message a new subscriber gets at once
LATCHED = frozenset({"/config", "/truth/map", "/slam/estimate", "/slam/pose", "/slam/map", "/slam/path",
                     "/slam/landmarks"})
_INPUT_SUFFIX: dict[type, str] = {m: t for t, m in TOPICS.items()}

_ACTIVE: "FoxgloveLive | None" = None
_ACTIVE_LOCK = threading.Lock()


class FoxgloveExposureError(ValueError):
    """``--foxglove`` names a host beyond loopback (nothing would authenticate its clients)."""


def robot_topic(robot_id: str, suffix: str) -> str:
    """The live topic of a robot's channel: ``robot_topic("r1", "/slam/pose") == "/r1/slam/pose"``."""
    return f"/{robot_id}{suffix}"


def is_loopback_host(host: str) -> bool:
    """True for ``localhost`` and loopback addresses (127.0.0.0/8, ::1); same rule as ``service.app``."""
    h = host.strip("[]")
    if h == "localhost":
        return True
    try:
        return ipaddress.ip_address(h).is_loopback
    except ValueError:
        return False  # another host name may resolve anywhere


def parse_address(text: str, flag: str = "--foxglove") -> tuple[str, int]:
    """``HOST:PORT`` (``[v6]:PORT`` for IPv6; port 0 picks a free one) -> (host, port)."""
    host, sep, port = str(text).strip().rpartition(":")
    if not sep or not host.strip("[]") or not port.isdigit() or not 0 <= int(port) <= 65535:
        raise ValueError(f"{flag} {text!r}: expected HOST:PORT, e.g. 127.0.0.1:8765 or [::1]:8765")
    return host.strip("[]"), int(port)


def check_address(host: str, token: str | None = None, flag: str = "--foxglove") -> None:
    """Raise :class:`FoxgloveExposureError` unless ``host`` is loopback (a token does not change that)."""
    if is_loopback_host(host):
        return
    why = ("the service's --token protects REST and Zenoh only, and " if token else "")
    raise FoxgloveExposureError(
        f"{flag} {host}: refusing to serve Foxglove beyond loopback: {why}foxglove-sdk's WebSocket server "
        "authenticates no client; bind 127.0.0.1 and reach it through an SSH tunnel "
        "(ssh -L 8765:127.0.0.1:8765 HOST), see docs/foxglove-live.md"
    )


def active() -> "FoxgloveLive | None":
    """The running :class:`FoxgloveLive` of this process (``serve --foxglove``), or None."""
    return _ACTIVE


def robot_sink(robot_id: str) -> "RobotSink | None":
    """A sink feeding ``robot_id``'s live channels, or None when no :class:`FoxgloveLive` runs."""
    live = _ACTIVE
    if live is None:
        return None
    try:
        return live.robot(robot_id)
    except RuntimeError:  # closed meanwhile
        return None


def _dumps(obj: Any) -> bytes:
    return json.dumps(obj, separators=(",", ":"), allow_nan=False).encode()  # as the recorder's writer


class _Topic:
    __slots__ = ("suffix", "channel", "subs", "sent")

    def __init__(self, suffix: str, channel: Any) -> None:
        self.suffix, self.channel, self.subs, self.sent = suffix, channel, 0, 0

    def log(self, data: bytes, stamp: int) -> None:
        self.channel.log(data, log_time=stamp)
        self.sent += 1


class _Feed:
    """One robot's channels and newest state; shared by the sinks of its sessions (counted in ``refs``)."""

    def __init__(self, live: "FoxgloveLive", robot_id: str, topics: dict[str, _Topic]) -> None:
        self.live, self.robot_id, self.t = live, robot_id, topics
        self.refs = 0
        self.active = 0  # subscriptions over all of this robot's channels (0: every write returns at once)
        self.lock = threading.Lock()  # orders a latched resend with the worker's sends
        self.closed = False
        self.last: dict[str, Any] = {}  # suffix -> newest /config, /truth/map payload
        self.last_est: tuple[int, bytes, float, float, float] | None = None
        self.last_map: tuple[MapEstimate, np.ndarray | None] | None = None
        self.errors = 0

    # -------------------------------------------------------------- sends (caller checked self.active)
    def send_est(self, stamp: int, data: bytes, x: float, y: float, th: float, pose: bool) -> None:
        t = self.t["/slam/estimate"]
        if t.subs:
            t.log(data, stamp)
        p = self.t["/slam/pose"]
        if pose and p.subs and math.isfinite(x) and math.isfinite(y) and math.isfinite(th):
            p.log(fx.pose_in_frame_json(stamp, x, y, th), stamp)

    def send_map(self, m: MapEstimate, path: np.ndarray | None) -> None:
        stamp = int(m.stamp_ns)
        t = self.t["/slam/map"]
        if t.subs:
            t.log(m.to_json(), stamp)
        t = self.t["/slam/landmarks"]
        if t.subs:
            lms = m.landmarks
            ids = np.asarray([lm.id for lm in lms], dtype=np.int64)
            means = np.asarray([(lm.x, lm.y) for lm in lms], dtype=np.float64).reshape(-1, 2)
            covs = np.asarray([lm.covariance for lm in lms], dtype=np.float64).reshape(-1, 2, 2)
            t.log(_dumps(fx.scene_update(stamp, ids, means, covs)), stamp)
        t = self.t["/slam/path"]
        if path is not None and t.subs:
            t.log(_dumps(fx.poses_in_frame(stamp, path)), stamp)

    def resend(self, suffix: str) -> None:
        """Send the newest message of ``suffix`` again (a client just subscribed to it)."""
        with self.lock:
            if self.closed:
                return
            t = self.t[suffix]
            if suffix in ("/config", "/truth/map"):
                item = self.last.get(suffix)
                if item is not None:
                    t.log(item[1], item[0])
            elif suffix in ("/slam/estimate", "/slam/pose"):
                e = self.last_est
                if e is not None:
                    stamp, data, x, y, th = e
                    if suffix == "/slam/estimate":
                        t.log(data, stamp)
                    elif math.isfinite(x) and math.isfinite(y) and math.isfinite(th):
                        t.log(fx.pose_in_frame_json(stamp, x, y, th), stamp)
            elif self.last_map is not None:
                m, path = self.last_map
                stamp = int(m.stamp_ns)
                if suffix == "/slam/map":
                    t.log(m.to_json(), stamp)
                elif suffix == "/slam/landmarks":
                    lms = m.landmarks
                    t.log(_dumps(fx.scene_update(
                        stamp, np.asarray([lm.id for lm in lms], dtype=np.int64),
                        np.asarray([(lm.x, lm.y) for lm in lms], dtype=np.float64).reshape(-1, 2),
                        np.asarray([lm.covariance for lm in lms], dtype=np.float64).reshape(-1, 2, 2))), stamp)
                elif path is not None:
                    t.log(_dumps(fx.poses_in_frame(stamp, path)), stamp)

    def failed(self, what: str) -> None:
        self.errors += 1
        if self.errors == 1:
            log.warning("foxglove live: robot %s: %s failed (later failures counted only)", self.robot_id, what,
                        exc_info=True)


class RobotSink:
    """One session's handle on a robot's live channels, with :class:`~service.recorder.Recorder`'s
    producer calls. Never raises into the session: a failure is counted (``FoxgloveLive.stats``) and
    logged once; writes after :meth:`close` are ignored."""

    __slots__ = ("_f", "_closed")

    def __init__(self, feed: _Feed) -> None:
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
        """An accepted input on its channel (``raw``: its JSON as received; else ``msg.to_json()``)."""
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
            if suffix in LATCHED:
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

    def write_map(self, m: MapEstimate, path_poses: Any | None = None) -> None:
        """``/slam/map``, ``/slam/landmarks`` and (with ``path_poses`` (P, 3)) ``/slam/path``."""
        f = self._f
        if self._closed:
            return
        try:
            path = None if path_poses is None else np.asarray(path_poses, dtype=np.float64).reshape(-1, 3)
            f.last_map = (m, path)
            if f.active:
                with f.lock:
                    f.send_map(m, path)
        except Exception:  # noqa: BLE001
            f.failed("a map")

    def close(self) -> None:
        """Idempotent; the robot's channels are unadvertised once its last sink closes."""
        if not self._closed:
            self._closed = True
            self._f.live._release(self._f)


class FoxgloveLive:
    """A Foxglove WebSocket server (foxglove-sdk, own ``Context``) for every robot of the service.

    ``FoxgloveLive(host, port)`` starts it (port 0: a free port, see :attr:`port`); with
    ``install=True`` it is also the process's :func:`active` server that :func:`robot_sink`
    hands sinks from. Raises :class:`FoxgloveExposureError` beyond loopback, ``ValueError`` when
    the port cannot be bound, ``ImportError`` naming the extra when foxglove-sdk is missing.
    """

    def __init__(self, host: str = "127.0.0.1", port: int = 8765, *, token: str | None = None,
                 name: str = "sofastslam", message_backlog_size: int | None = None, install: bool = False) -> None:
        check_address(host, token)
        try:
            import foxglove
            from foxglove.websocket import ServerListener
        except ImportError as exc:
            raise ImportError(
                "--foxglove needs the foxglove-sdk package: pip install -e \".[foxglove]\" "
                "(or pip install foxglove-sdk==0.30.3)"
            ) from exc
        self._foxglove = foxglove
        self._lock = threading.Lock()  # robots, refs, channel ids, subscription counts
        self._robots: dict[str, _Feed] = {}
        self._by_channel: dict[int, tuple[_Feed, _Topic]] = {}
        self._closed = False
        self._latch_q: queue.SimpleQueue[tuple[_Feed, str] | None] = queue.SimpleQueue()
        self._ctx = foxglove.Context()
        owner = self

        class _Listener(ServerListener):  # called on the SDK's threads: count and queue, never block
            def on_subscribe(self, client: Any, channel: Any) -> None:
                owner._on_subscribe(int(channel.id))

            def on_unsubscribe(self, client: Any, channel: Any) -> None:
                owner._on_unsubscribe(int(channel.id))

        try:
            self._server = foxglove.start_server(
                name=name, host=host, port=int(port), capabilities=[], server_listener=_Listener(),
                context=self._ctx, message_backlog_size=message_backlog_size,
            )
        except RuntimeError as exc:  # FoxgloveError: Failed to bind port: ...
            raise ValueError(f"--foxglove {host}:{port}: cannot listen ({exc}); pick another port") from exc
        self.host = host
        self._latcher = threading.Thread(target=self._latch_loop, name="foxglove-latch", daemon=True)
        self._latcher.start()
        self.installed = False
        if install:
            global _ACTIVE
            with _ACTIVE_LOCK:
                if _ACTIVE is not None:
                    self.close()
                    raise RuntimeError("a FoxgloveLive is already installed in this process")
                _ACTIVE, self.installed = self, True
        log.info("foxglove live on %s (open in Foxglove: Open connection > Foxglove WebSocket)", self.url)

    @property
    def port(self) -> int:
        return int(self._server.port)

    @property
    def url(self) -> str:
        """``ws://HOST:PORT`` for the Foxglove app's "Foxglove WebSocket" connection."""
        h = self.host
        return f"ws://[{h}]:{self.port}" if ":" in h else f"ws://{h}:{self.port}"

    # ------------------------------------------------------------------ robots
    def robot(self, robot_id: str) -> RobotSink:
        """A new sink for ``robot_id``; its channels are advertised with the robot's first sink."""
        with self._lock:
            if self._closed:
                raise RuntimeError("FoxgloveLive is closed")
            f = self._robots.get(robot_id)
            if f is None:
                topics = {}
                for suffix, (sname, sdata) in CHANNEL_SUFFIXES.items():
                    ch = self._foxglove.Channel(
                        robot_topic(robot_id, suffix), message_encoding="json", context=self._ctx,
                        schema=self._foxglove.Schema(name=sname, encoding="jsonschema", data=sdata),
                        metadata={"robot": robot_id},
                    )
                    topics[suffix] = t = _Topic(suffix, ch)
                f = self._robots[robot_id] = _Feed(self, robot_id, topics)
                for t in topics.values():
                    self._by_channel[t.channel.id()] = (f, t)
            f.refs += 1
            return RobotSink(f)

    def _release(self, f: _Feed) -> None:
        with self._lock:
            f.refs -= 1
            if f.refs > 0 or f.closed:
                return
            self._drop(f)

    def _drop(self, f: _Feed) -> None:  # under self._lock
        with f.lock:
            f.closed, f.active = True, 0
        if self._robots.get(f.robot_id) is f:
            del self._robots[f.robot_id]
        for t in f.t.values():
            self._by_channel.pop(t.channel.id(), None)
            t.subs = 0
            try:
                t.channel.close()  # unadvertised to every client
            except Exception:  # noqa: BLE001
                log.debug("closing %s failed", t.channel, exc_info=True)

    # ------------------------------------------------------------------ subscriptions (SDK threads)
    def _on_subscribe(self, channel_id: int) -> None:
        with self._lock:
            hit = self._by_channel.get(channel_id)
            if hit is None:
                return
            f, t = hit
            t.subs += 1
            f.active += 1
        if t.suffix in LATCHED:
            self._latch_q.put((f, t.suffix))

    def _on_unsubscribe(self, channel_id: int) -> None:
        with self._lock:
            hit = self._by_channel.get(channel_id)
            if hit is None or hit[1].subs <= 0:
                return
            hit[1].subs -= 1
            hit[0].active -= 1

    def _latch_loop(self) -> None:
        while True:
            job = self._latch_q.get()
            if job is None:
                return
            f, suffix = job
            try:
                f.resend(suffix)
            except Exception:  # noqa: BLE001
                f.failed(f"the latched {suffix}")

    # ------------------------------------------------------------------ state
    def topics(self) -> list[str]:
        """Every advertised topic, robot by robot."""
        with self._lock:
            return [robot_topic(r, s) for r, f in self._robots.items() for s in f.t]

    def stats(self) -> dict[str, Any]:
        """Per robot: sinks, failures, and per topic ``{"subscribers": n, "sent": k}`` (messages sent)."""
        with self._lock:
            return {
                r: {"sinks": f.refs, "errors": f.errors,
                    "topics": {robot_topic(r, s): {"subscribers": t.subs, "sent": t.sent} for s, t in f.t.items()}}
                for r, f in self._robots.items()
            }

    @property
    def closed(self) -> bool:
        return self._closed

    def close(self) -> None:
        """Unadvertise every channel and stop the server. Idempotent; sinks keep working as no-ops."""
        global _ACTIVE
        with self._lock:
            if self._closed:
                return
            self._closed = True
            for f in list(self._robots.values()):
                self._drop(f)
        if self.installed:
            with _ACTIVE_LOCK:
                if _ACTIVE is self:
                    _ACTIVE = None
        self._latch_q.put(None)
        self._latcher.join(timeout=5.0)
        self._server.stop()
        log.info("foxglove live stopped")

    def __enter__(self) -> "FoxgloveLive":
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
