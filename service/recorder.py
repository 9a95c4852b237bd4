"""Per-session MCAP recording on its own writer thread.

A :class:`Recorder` owns one :class:`service.mcaplog.LogWriter` and one writer thread fed by a
bounded queue, so the session worker never touches the MCAP writer (which does no locking).
It records the accepted inputs in processing order (``/config``, ``/control``,
``/observations``, ``/truth``, ``/truth/map``: the foundation's log format, so a recording
replays and scores like any log) and the outputs:

- ``/slam/estimate``  ``sofastslam.PoseEstimate`` after every processed input;
- ``/slam/map``       ``sofastslam.MapEstimate`` (throttled by the session);
- ``/slam/pose``      ``foxglove.PoseInFrame``;
- ``/slam/path``      ``foxglove.PosesInFrame`` (highest-weight particle's path, with each map);
- ``/slam/landmarks`` ``foxglove.SceneUpdate`` (spheres + covariance ellipses, with each map).

Durability: the writer ends the open chunk and flushes the file about every
``flush_period_s`` seconds (only when something was written), so a ``kill -9`` loses at most
about that much; :func:`service.mcaplog.read_log` recovers an unfinished file up to its last
complete chunk. :meth:`Recorder.close` finishes the file (summary and footer).
:meth:`Recorder.snapshot` writes a finished copy of what is recorded so far.
"""

from __future__ import annotations

import io
import json
import logging
import queue
import shutil
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import IO, Any

import numpy as np
from mcap.records import Channel, Message, Schema
from mcap.stream_reader import StreamReader

from . import foxglove
from .mcaplog import TOPICS, LogWriter
from .messages import (
    SCHEMA_NAMES,
    Control,
    GroundTruth,
    MapEstimate,
    Observations,
    PoseEstimate,
    RunConfig,
    TrueMap,
    schema_bytes,
)

__all__ = ["Recorder", "RecorderError", "OUTPUT_TOPICS", "copy_finished_prefix"]

log = logging.getLogger(__name__)

#: output topic -> schema name
OUTPUT_TOPICS: dict[str, str] = {
    "/slam/estimate": SCHEMA_NAMES[PoseEstimate],
    "/slam/map": SCHEMA_NAMES[MapEstimate],
    "/slam/pose": "foxglove.PoseInFrame",
    "/slam/path": "foxglove.PosesInFrame",
    "/slam/landmarks": "foxglove.SceneUpdate",
}

InputMessage = RunConfig | Control | Observations | GroundTruth | TrueMap
_INPUT_TOPIC: dict[type, str] = {v: k for k, v in TOPICS.items()}


class RecorderError(RuntimeError):
    """The recorder is closed or its writer thread failed."""


@dataclass
class _Barrier:
    """Queue marker: the writer flushes, stores the file offset and sets ``done``."""

    done: threading.Event = field(default_factory=threading.Event)
    offset: int = -1


_STOP = object()


class Recorder:
    """Record one session to ``path`` (created; parent directories too).

    Thread-safe producers: :meth:`write_input`, :meth:`write_estimate`, :meth:`write_map`.
    If the queue stays full for ``put_timeout_s`` the item is dropped and counted
    (``dropped``) rather than stalling the session forever.
    """

    def __init__(
        self,
        path: str | Path,
        *,
        flush_period_s: float = 1.0,
        queue_size: int = 20_000,
        chunk_size: int = 256 * 1024,
        put_timeout_s: float = 2.0,
    ) -> None:
        if flush_period_s <= 0:
            raise ValueError(f"flush_period_s must be > 0, got {flush_period_s}")
        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self.flush_period_s = float(flush_period_s)
        self._put_timeout = float(put_timeout_s)
        self._queue: queue.Queue[Any] = queue.Queue(maxsize=queue_size)
        self._file: IO[bytes] = open(self.path, "xb")
        self._writer = LogWriter(self._file, chunk_size=chunk_size)
        for model, topic in _INPUT_TOPIC.items():
            self._writer.add_channel(topic, SCHEMA_NAMES[model], schema_bytes(model))
        for topic, name in OUTPUT_TOPICS.items():
            data = foxglove.schema_bytes(name) if name.startswith("foxglove.") else schema_bytes(
                PoseEstimate if topic == "/slam/estimate" else MapEstimate
            )
            self._writer.add_channel(topic, name, data)
        self._lock = threading.Lock()
        self._closed = False
        self._finished = threading.Event()
        self._error: BaseException | None = None
        self.written = 0
        self.dropped = 0
        self.flushes = 0
        self._thread = threading.Thread(target=self._run, name=f"recorder:{self.path.name}", daemon=True)
        self._thread.start()

    # -- producers ----------------------------------------------------------------
    def write_input(self, msg: InputMessage, raw: bytes | None = None) -> None:
        """Record an accepted input message on its log topic (``raw``: its validated JSON as received)."""
        self._put(("in", msg, raw))

    def write_estimate(
        self, stamp_ns: int, data: bytes, x: float, y: float, theta: float, *, foxglove_pose: bool = True
    ) -> None:
        """Record ``/slam/estimate`` (``data``: a PoseEstimate's JSON) and, with ``foxglove_pose``,
        the Foxglove ``/slam/pose`` of one update."""
        self._put(("pose", stamp_ns, data, x, y, theta, foxglove_pose))

    def write_map(self, m: MapEstimate, path_poses: Any | None = None) -> None:
        """Record ``/slam/map``, ``/slam/landmarks`` and (with ``path_poses`` (P, 3)) ``/slam/path``."""
        self._put(("map", m, path_poses))

    def _put(self, item: Any) -> None:
        if self._closed:
            raise RecorderError(f"recorder {self.path} is closed")
        if self._error is not None:
            raise RecorderError(f"recorder {self.path} failed: {self._error!r}")
        try:
            self._queue.put(item, timeout=self._put_timeout)
        except queue.Full:
            with self._lock:
                self.dropped += 1
            log.warning("recorder %s: queue full for %.1f s, dropped a message", self.path, self._put_timeout)

    # -- writer thread ------------------------------------------------------------
    def _run(self) -> None:
        w = self._writer
        next_flush = time.monotonic() + self.flush_period_s
        dirty = False
        try:
            while True:
                timeout = max(0.0, next_flush - time.monotonic()) if dirty else None
                try:
                    item = self._queue.get(timeout=timeout)
                except queue.Empty:
                    item = None
                if item is _STOP:
                    break
                if isinstance(item, _Barrier):
                    w.flush()
                    item.offset = self._file.tell()
                    dirty = False
                    next_flush = time.monotonic() + self.flush_period_s
                    item.done.set()
                    continue
                if item is not None:
                    self._write_item(item)
                    dirty = True
                if dirty and time.monotonic() >= next_flush:
                    w.flush()
                    self.flushes += 1
                    dirty = False
                    next_flush = time.monotonic() + self.flush_period_s
        except BaseException as exc:  # noqa: BLE001 - reported to producers and close()
            self._error = exc
            log.exception("recorder %s: writer thread failed", self.path)
        finally:
            try:
                w.close()
                self._file.flush()
                self._file.close()
            except Exception:  # noqa: BLE001
                log.exception("recorder %s: finishing the file failed", self.path)
            self._finished.set()
            # release anyone waiting on a barrier that will never be served
            while True:
                try:
                    rest = self._queue.get_nowait()
                except queue.Empty:
                    break
                if isinstance(rest, _Barrier):
                    rest.done.set()

    def _write_item(self, item: tuple[Any, ...]) -> None:
        w = self._writer
        kind = item[0]
        if kind == "in":
            msg, raw = item[1], item[2]
            topic = _INPUT_TOPIC.get(type(msg))
            if raw is None or topic is None or topic == "/config":
                w.write(msg)
            else:
                w.write_raw(topic, msg.stamp_ns, raw)
            self.written += 1
        elif kind == "pose":
            _k, stamp, data, x, y, th, fox = item
            w.write_raw("/slam/estimate", stamp, data)
            self.written += 1
            if fox:
                w.write_raw("/slam/pose", stamp, foxglove.pose_in_frame_json(stamp, x, y, th))
                self.written += 1
        elif kind == "map":
            m: MapEstimate = item[1]
            w.write_raw("/slam/map", m.stamp_ns, m.to_json())
            ids = [lm.id for lm in m.landmarks]
            means = [(lm.x, lm.y) for lm in m.landmarks]
            covs = [lm.covariance for lm in m.landmarks]
            w.write_raw(
                "/slam/landmarks",
                m.stamp_ns,
                _dumps(
                    foxglove.scene_update(
                        m.stamp_ns,
                        np.asarray(ids, dtype=np.int64),
                        np.asarray(means, dtype=np.float64).reshape(-1, 2),
                        np.asarray(covs, dtype=np.float64).reshape(-1, 2, 2),
                    )
                ),
            )
            self.written += 2
            if item[2] is not None:
                w.write_raw("/slam/path", m.stamp_ns, _dumps(foxglove.poses_in_frame(m.stamp_ns, item[2])))
                self.written += 1
        else:  # pragma: no cover - internal protocol
            raise RecorderError(f"unknown recorder item {kind!r}")

    # -- control ------------------------------------------------------------------
    @property
    def closed(self) -> bool:
        return self._closed

    def flush(self, timeout: float = 10.0) -> int:
        """Flush now (end the open chunk); returns the byte offset of the flushed prefix."""
        b = _Barrier()
        self._put(b)
        if not b.done.wait(timeout):
            raise RecorderError(f"recorder {self.path}: flush did not complete within {timeout} s")
        if b.offset < 0:
            raise RecorderError(f"recorder {self.path}: closed before the flush")
        return b.offset

    def snapshot(self, dest: str | Path, timeout: float = 10.0) -> Path:
        """A finished MCAP copy at ``dest`` of everything recorded up to now.

        Live: flushes, then rewrites the flushed prefix (every complete chunk) as a finished
        file. Closed: copies the finished file.
        """
        dest = Path(dest)
        if self._finished.is_set() or self._closed:
            self._finished.wait(timeout)
            shutil.copyfile(self.path, dest)
            return dest
        try:
            offset = self.flush(timeout)
        except RecorderError:
            if self._finished.wait(timeout):
                shutil.copyfile(self.path, dest)
                return dest
            raise
        copy_finished_prefix(self.path, offset, dest)
        return dest

    def close(self, timeout: float = 30.0) -> None:
        """Write what is queued, finish the file. Idempotent."""
        with self._lock:
            if self._closed:
                already = True
            else:
                self._closed = True
                already = False
        if not already:
            try:
                self._queue.put(_STOP, timeout=timeout)
            except queue.Full:
                log.error("recorder %s: queue still full after %.0f s at close", self.path, timeout)
        self._thread.join(timeout)
        if self._thread.is_alive():
            log.error("recorder %s: writer thread did not finish within %.0f s", self.path, timeout)
        if self._error is not None:
            raise RecorderError(f"recorder {self.path} failed: {self._error!r}")

    def __enter__(self) -> "Recorder":
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def _dumps(obj: Any) -> bytes:
    return json.dumps(obj, separators=(",", ":"), allow_nan=False).encode()


class _Prefix(io.RawIOBase):
    """The first ``limit`` bytes of a binary file, as a read-only stream."""

    def __init__(self, f: IO[bytes], limit: int) -> None:
        self._f = f
        self._left = int(limit)

    def readable(self) -> bool:
        return True

    def readinto(self, b: Any) -> int:
        n = min(len(b), self._left)
        if n <= 0:
            return 0
        data = self._f.read(n)
        b[: len(data)] = data
        self._left -= len(data)
        return len(data)


def copy_finished_prefix(src: str | Path, offset: int, dest: str | Path) -> int:
    """Rewrite the first ``offset`` bytes of the MCAP ``src`` (a flushed, unfinished file)
    as a finished file ``dest``; returns the number of messages copied.

    Every schema, channel, message and the ``sofastslam`` metadata (via the ``/config``
    message) are kept; ``log_time = publish_time`` as in the source.
    """
    schemas: dict[int, Schema] = {}
    channels: dict[int, Channel] = {}
    n = 0
    dest = Path(dest)
    with open(src, "rb") as f, LogWriter(dest) as out:
        reader = StreamReader(io.BufferedReader(_Prefix(f, offset)), skip_magic=False, validate_crcs=True)
        try:
            for rec in reader.records:
                if isinstance(rec, Schema):
                    schemas[rec.id] = rec
                elif isinstance(rec, Channel):
                    channels[rec.id] = rec
                    sch = schemas.get(rec.schema_id)
                    if sch is not None:
                        out.add_channel(rec.topic, sch.name, sch.data, dict(rec.metadata))
                elif isinstance(rec, Message):
                    ch = channels.get(rec.channel_id)
                    if ch is None or ch.schema_id not in schemas:
                        continue
                    if ch.topic == "/config":
                        out.write(RunConfig.from_json(rec.data), rec.log_time)
                    else:
                        out.write_raw(ch.topic, rec.log_time, rec.data)
                    n += 1
        except Exception as exc:  # noqa: BLE001 - the prefix ends without a footer
            log.debug("snapshot of %s ends at byte %d (%s)", src, offset, type(exc).__name__)
    return n
