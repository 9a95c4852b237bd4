"""Foxglove live: a Foxglove WebSocket server carrying every robot's recording channels.

``serve --foxglove HOST:PORT`` starts one :class:`FoxgloveLive` (the official ``foxglove-sdk``
package, the optional extra ``pip install -e ".[foxglove]"``). Each robot's channels are the
recording's channels (docs/recording.md) with the robot id in front: ``/<robot>/slam/pose``,
``/<robot>/slam/path``, ``/<robot>/slam/landmarks``, ``/<robot>/slam/map``,
``/<robot>/slam/estimate``, ``/<robot>/config``, ``/<robot>/control``, ``/<robot>/observations``,
``/<robot>/truth``, ``/<robot>/truth/map``, and the live cross-check's ``/<robot>/reference/estimate``,
``/<robot>/reference/pose``, ``/<robot>/crosscheck`` (fed by :func:`write_reference` and
:func:`write_crosscheck`); same schemas (name and bytes), same ``json`` payloads, ``log_time`` =
the stamp. docs/foxglove-live.md has the details.

A session feeds it through a :class:`~service.foxglove_live_sink.RobotSink` (from
:meth:`FoxgloveLive.robot`, or :func:`robot_sink` for the process's installed server), which has
the producer calls of :class:`service.recorder.Recorder`. Subscriptions are counted from the
server's own callbacks (``ServerListener.on_subscribe`` / ``on_unsubscribe``), so a sink encodes
nothing while nobody is subscribed. A client that subscribes to a channel holding state (config,
true map, estimate, pose, map, path, landmarks) gets its newest message at once, sent by a helper
thread (never from the SDK's callback), so Foxglove draws an idle robot too.

Security: the SDK's WebSocket server (0.30) authenticates no client, so :class:`FoxgloveLive`
listens on loopback only (``127.0.0.0/8``, ``::1``, ``localhost``) and refuses any other host,
whether or not the service has a token (docs/foxglove-live.md: reach it over an SSH tunnel).
It advertises no capability: clients cannot publish, call services or set parameters.
"""

from __future__ import annotations

import ipaddress
import logging
import queue
import threading
from typing import Any

from .foxglove_live_sink import CHANNEL_SUFFIXES, LATCHED, LiveTopic, RobotFeed, RobotSink, robot_topic
from .messages import ROBOT_ID_PATTERN, is_robot_id

__all__ = [
    "FoxgloveLive",
    "FoxgloveExposureError",
    "RobotSink",
    "CHANNEL_SUFFIXES",
    "LATCHED",
    "active",
    "robot_sink",
    "robot_topic",
    "write_crosscheck",
    "write_reference",
    "parse_address",
    "check_address",
    "is_loopback_host",
]

log = logging.getLogger(__name__)

_ACTIVE: "FoxgloveLive | None" = None
_ACTIVE_LOCK = threading.Lock()


class FoxgloveExposureError(ValueError):
    """``--foxglove`` names a host beyond loopback (nothing would authenticate its clients)."""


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


def write_reference(robot_id: str, stamp_ns: int, data: bytes, x: float, y: float, theta: float) -> None:
    """The live cross-check's reference pose on ``/<robot>/reference/estimate`` and ``.../reference/pose``
    of the installed server, when the robot has live channels (a running session); else nothing. Never raises."""
    live = _ACTIVE
    if live is not None:
        live.feed_output(robot_id, "reference", int(stamp_ns), data, x, y, theta)


def write_crosscheck(robot_id: str, stamp_ns: int, data: bytes) -> None:
    """A cross-check report on ``/<robot>/crosscheck`` of the installed server (as :func:`write_reference`)."""
    live = _ACTIVE
    if live is not None:
        live.feed_output(robot_id, "crosscheck", int(stamp_ns), data)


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
        self._robots: dict[str, RobotFeed] = {}
        self._by_channel: dict[int, tuple[RobotFeed, LiveTopic]] = {}
        self._closed = False
        self._latch_q: queue.SimpleQueue[tuple[RobotFeed, str, int] | None] = queue.SimpleQueue()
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
        if not is_robot_id(robot_id):
            raise ValueError(f"robot id {robot_id!r}: expected {ROBOT_ID_PATTERN} (it becomes the topic prefix)")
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
                    topics[suffix] = t = LiveTopic(suffix, ch)
                f = self._robots[robot_id] = RobotFeed(robot_id, topics, self._release)
                for t in topics.values():
                    self._by_channel[t.channel.id()] = (f, t)
            f.refs += 1
            return RobotSink(f)

    def feed_output(self, robot_id: str, kind: str, stamp_ns: int, data: bytes, *pose: float) -> None:
        """Send an output produced beside the session (``kind`` ``"reference"`` with ``x, y, theta``, or
        ``"crosscheck"``) on the robot's channels, if it has any. Never raises (counted as a failure)."""
        with self._lock:
            f = self._robots.get(robot_id)
        if f is None:
            return
        try:
            if kind == "reference":
                f.write_reference(stamp_ns, data, *pose)
            elif kind == "crosscheck":
                f.write_crosscheck(stamp_ns, data)
            else:
                raise ValueError(f"{kind!r}: expected 'reference' or 'crosscheck'")
        except Exception:  # noqa: BLE001 - the live view never breaks the cross-check
            f.failed(f"a {kind} output")

    def _release(self, f: RobotFeed) -> None:
        with self._lock:
            f.refs -= 1
            if f.refs > 0 or f.closed:
                return
            self._drop(f)
        self._close_channels(f)

    def _drop(self, f: RobotFeed) -> None:
        """Forget ``f`` (under ``self._lock``); its channels are closed after the lock is released."""
        with f.lock:
            f.closed, f.active = True, 0
        if self._robots.get(f.robot_id) is f:
            del self._robots[f.robot_id]
        for t in f.t.values():
            self._by_channel.pop(t.channel.id(), None)
            t.subs = 0

    @staticmethod
    def _close_channels(f: RobotFeed) -> None:
        # Channel.close() calls on_unsubscribe for each subscriber in this very thread (foxglove-sdk
        # 0.30), and that takes self._lock: never close while holding it.
        for t in f.t.values():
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
            seen = t.sent
        if t.suffix in LATCHED:
            self._latch_q.put((f, t.suffix, seen))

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
            f, suffix, seen = job
            try:
                f.resend(suffix, seen)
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
            feeds = list(self._robots.values())
            for f in feeds:
                self._drop(f)
        for f in feeds:
            self._close_channels(f)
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
