"""Per-session MCAP recording, written by a supervised writer process.

A :class:`RecorderHost` owns one writer process (``python -m service.recorder_writer FD``, a
fresh interpreter: no fork after Zenoh is open, no re-import of the caller's ``__main__``)
that holds every session's file; a :class:`Recorder` is one session's handle on it. Producers
(:meth:`Recorder.write_input`, :meth:`~Recorder.write_update`, :meth:`~Recorder.write_map` or its JSON's
:meth:`~Recorder.write_map_json`, and the bulk items of :mod:`service.recorder_bulk`: :meth:`~Recorder.write_run`,
:meth:`~Recorder.write_inputs_raw`)
only append small tuples to a buffer; the host's supervisor thread ships the buffers every
``send_period_s`` (50 ms), so the JSON building and MCAP encoding run outside the service
process and do not compete with the estimators, the Zenoh callbacks or the HTTP server for the GIL.

Each recording holds the accepted inputs in processing order (``/config``, ``/control``,
``/observations``, ``/truth``, ``/truth/map``: the log format, so a recording replays and
scores like any log) and the outputs (``/slam/estimate``, ``/slam/map``, ``/slam/pose``,
``/slam/path``, ``/slam/landmarks``: :data:`OUTPUT_TOPICS`), and the live cross-check's
``/reference/estimate``, ``/reference/pose`` and ``/crosscheck`` (:data:`CROSSCHECK_TOPICS`,
written from the cross-check's thread: docs/crosscheck-live.md).

Durability and supervision (docs/recording.md): the writer ends the open chunk and flushes each
file about every ``flush_period_s`` and reports each flush; a recorder keeps what it shipped
until then. If the writer dies, the host restarts it and the recording continues in a new file
``<robot>-<UTC time>.mcap`` (:attr:`Recorder.path` follows; :attr:`Recorder.paths` lists all)
with its config first and nothing lost; the old file is finished up to its last flush. A
``kill -9`` of service and writer together loses at most about ``flush_period_s +
send_period_s``; when only the service dies, the writer sees the socket close and finishes
every file. :meth:`Recorder.snapshot_stream` streams a finished copy of what is recorded so far
(the flushed prefix verbatim, then a summary: ``service/mcap_snapshot.py``).
"""

from __future__ import annotations

import logging
import threading
import time
from collections import deque
from pathlib import Path
from typing import Any

import numpy as np

from .mcap_snapshot import SnapshotStream, copy_finished_prefix, finished_file_stream, prefix_stream
from .mcaplog import TOPICS
from .messages import Control, GroundTruth, MapEstimate, Observations, RunConfig, TrueMap
from .recorder_bulk import BulkProducers
from .recorder_host import RecorderHealth, WriterHost, next_recording_path
from .recorder_proc import RecorderError, RecorderTimeout, WriterProcess
from .recorder_writer import COMPRESSIONS, CROSSCHECK_TOPICS, OUTPUT_TOPICS

__all__ = [
    "Recorder",
    "RecorderHost",
    "RecorderHealth",
    "RecorderError",
    "RecorderTimeout",
    "OUTPUT_TOPICS",
    "CROSSCHECK_TOPICS",
    "COMPRESSIONS",
    "copy_finished_prefix",
    "next_recording_path",
]

log = logging.getLogger(__name__)

InputMessage = RunConfig | Control | Observations | GroundTruth | TrueMap
_INPUT_TOPIC: dict[type, str] = {v: k for k, v in TOPICS.items()}
_SEND_BATCH = 4096  # items per pipe message
_BACKPRESSURE = 100_000  # buffered items at which producers ship themselves (blocking on the pipe)
_DOWN_MAX = 100_000  # buffered items kept per recorder while the writer is down (newer ones are dropped)
_REPLAY_MAX = 100_000  # shipped items kept per recorder until the writer reports them on disk


class RecorderHost(WriterHost):
    """The supervised writer process shared by the recorders of one service (or of one
    standalone :class:`Recorder`); see :class:`service.recorder_host.WriterHost` for the
    supervision parameters, :meth:`health` and :meth:`stats`."""

    def open(self, path: str | Path, *, flush_period_s: float = 1.0, chunk_size: int = 256 * 1024,
             compression: str = "zstd") -> "Recorder":
        """Start recording to ``path`` (must not exist; parent directories are created)."""
        return Recorder(path, host=self, flush_period_s=flush_period_s, chunk_size=chunk_size, compression=compression)


class Recorder(BulkProducers):
    """One recording. ``Recorder(path)`` starts a private :class:`RecorderHost` (closed with it);
    sessions get theirs from a shared host via :meth:`RecorderHost.open`.

    Producers never block on disk and never raise for a writer that is down: items wait in
    the buffer (at most ``_DOWN_MAX``; beyond that they are dropped and counted in ``dropped``)
    and are delivered after the restart.
    """

    def __init__(
        self,
        path: str | Path,
        *,
        host: RecorderHost | None = None,
        flush_period_s: float = 1.0,
        chunk_size: int = 256 * 1024,
        compression: str = "zstd",
    ) -> None:
        if not flush_period_s > 0:
            raise ValueError(f"flush_period_s: expected seconds > 0, got {flush_period_s}")
        if compression not in COMPRESSIONS:
            raise ValueError(f"compression: expected one of {', '.join(COMPRESSIONS)}, got {compression!r}")
        #: the chunks' compression (docs/recording.md, "Compression"); a file continued after a writer restart keeps it
        self.compression = compression
        self._path = Path(path)
        self._paths = [self._path]
        self.flush_period_s = float(flush_period_s)
        self.chunk_size = int(chunk_size)
        self._buf: deque[tuple[Any, ...]] = deque()
        self._ship_lock = threading.Lock()  # one shipper at a time keeps batches in order
        self._ack_lock = threading.Lock()  # never held while sending (the reader thread takes it)
        self._unacked: deque[tuple[int, list[tuple[Any, ...]]]] = deque()  # (items sent up to it, batch)
        self._unacked_n = 0
        self._sent = 0  # items shipped to the current file
        self._acked_offset: int | None = None  # the current file's last flushed prefix
        self._config_item: tuple[Any, ...] | None = None
        self._truth_map_item: tuple[Any, ...] | None = None  # the latest /truth/map, written again like the config
        self._gen: WriterProcess | None = None  # the writer process that has the current file open
        self._opened = False
        self._done = False  # finished, given up, or failed: the host no longer reopens it
        self._failed: str | None = None
        self._closed = False
        self._finished = False
        self.dropped = 0
        self._own_host = host is None
        self._host = RecorderHost() if host is None else host
        try:
            self._rid = self._host._register(self)
        except BaseException:
            if self._own_host:
                self._host.close()
            raise

    # ------------------------------------------------------------------ producers
    def write_input(self, msg: InputMessage, raw: bytes | None = None) -> None:
        """Record an accepted input message on its log topic (``raw``: its validated JSON as received)."""
        topic = _INPUT_TOPIC[type(msg)]
        if topic == "/config":
            item: tuple[Any, ...] = ("config", msg.to_json())
            self._config_item = item  # written first again if the recording moves to a new file
            self._put(item)
            return
        item = ("in", topic, msg.stamp_ns, raw if raw is not None else msg.to_json())  # type: ignore[union-attr]
        if topic == "/truth/map":
            self._truth_map_item = item  # a new file after a writer restart gets it too (scoring needs it)
        self._put(item)

    def write_estimate(
        self, stamp_ns: int, data: bytes, x: float, y: float, theta: float, *, foxglove_pose: bool = True
    ) -> None:
        """Record ``/slam/estimate`` (``data``: a PoseEstimate's JSON) and, with ``foxglove_pose``,
        the Foxglove ``/slam/pose`` of one update."""
        self._put(("pose", stamp_ns, data, x, y, theta, foxglove_pose))

    def write_update(
        self, topic: str, stamp_ns: int, raw: bytes, data: bytes, x: float, y: float, theta: float, foxglove_pose: bool
    ) -> None:
        """One processed input and the estimate after it, as one item (the session's hot path):
        ``raw`` (the input's JSON as received) on the input ``topic``, then what
        :meth:`write_estimate` records."""
        if self._closed:
            raise RecorderError(f"recorder {self._path} is closed")
        buf = self._buf
        buf.append(("upd", topic, stamp_ns, raw, data, x, y, theta, foxglove_pose))
        if len(buf) >= _BACKPRESSURE:
            self._ship()

    def write_map(self, m: MapEstimate, path_poses: Any | None = None, *, data: bytes | None = None) -> None:
        """Record ``/slam/map``, ``/slam/landmarks`` and (with ``path_poses`` (P, 3)) ``/slam/path``;
        ``data``: ``m.to_json()`` when the caller has it already (encoded once for Zenoh and the recording)."""
        self.write_map_json(m.stamp_ns, m.to_json() if data is None else data, path_poses)

    def write_map_json(self, stamp_ns: int, data: bytes, path_poses: Any | None = None) -> None:
        """:meth:`write_map` of a map given as its JSON (``data``: a MapEstimate's ``to_json()``, ``stamp_ns``
        its ``stamp_ns``): the same item without the model, which the session would otherwise parse only for
        its stamp (docs/live-performance.md, "The map publication without its model")."""
        path = None if path_poses is None else np.ascontiguousarray(path_poses, dtype=np.float64).reshape(-1, 3).tobytes()
        self._put(("map", int(stamp_ns), data, path))

    def write_path(self, stamp_ns: int, robot_id: str, path_poses: Any) -> None:
        """Record ``/slam/path`` alone (``path_poses`` (P, 3) of robot ``robot_id``): the path of a map
        recorded without it (the session bounds the path poses it records a second: docs/recording.md)."""
        path = np.ascontiguousarray(path_poses, dtype=np.float64).reshape(-1, 3).tobytes()
        self._put(("path", int(stamp_ns), str(robot_id), path))

    def write_reference(self, stamp_ns: int, data: bytes, x: float, y: float, theta: float) -> None:
        """Record the live cross-check's causal reference pose: ``/reference/estimate`` (``data``: a
        ReferencePose's JSON) and the Foxglove ``/reference/pose`` (docs/crosscheck-live.md). Thread-safe."""
        self._put(("ref", int(stamp_ns), data, x, y, theta))

    def write_crosscheck(self, stamp_ns: int, data: bytes) -> None:
        """Record one cross-check report on ``/crosscheck`` (``data``: a CrosscheckReport's JSON). Thread-safe."""
        self._put(("crosscheck", int(stamp_ns), data))

    def _put(self, item: tuple[Any, ...]) -> None:
        if self._closed:
            raise RecorderError(f"recorder {self._path} is closed")
        buf = self._buf
        buf.append(item)  # deque.append is atomic: no lock on the producers' hot path
        if len(buf) >= _BACKPRESSURE:  # the supervisor is not keeping up: ship from here
            self._ship()

    # ------------------------------------------------------------------ shipping (host side)
    def _ship(self) -> None:
        with self._ship_lock:
            if self._failed is not None:
                self._drop(len(self._buf))
                return
            g = self._host._live()
            if g is None or self._gen is not g:
                self._cap_locked()
                return
            try:
                self._send_buffer(g)
            except RecorderError:
                pass  # the writer died: what was sent is kept for the restart

    def _send_buffer(self, g: WriterProcess) -> None:
        buf = self._buf
        while buf:
            batch = [buf.popleft() for _ in range(min(len(buf), _SEND_BATCH))]
            self._sent += len(batch)
            with self._ack_lock:
                self._unacked.append((self._sent, batch))
                self._unacked_n += len(batch)
                while self._unacked_n > _REPLAY_MAX:  # the writer is not flushing: stop keeping the oldest
                    _end, old = self._unacked.popleft()
                    self._unacked_n -= len(old)
                    self.dropped += len(old)
            g.send(("items", self._rid, batch))

    def _acked(self, items: int, offset: int) -> None:
        """The writer flushed the current file: its first ``items`` items are in its first ``offset`` bytes."""
        with self._ack_lock:
            self._acked_offset = int(offset)
            q = self._unacked
            while q and q[0][0] <= items:
                self._unacked_n -= len(q.popleft()[1])
            if q and q[0][0] - len(q[0][1]) < items:  # a batch partly on disk
                end, batch = q[0]
                keep = end - items
                self._unacked_n -= len(batch) - keep
                q[0] = (end, batch[len(batch) - keep:])

    def _cap_buffer(self) -> None:
        with self._ship_lock:
            self._cap_locked()

    def _cap_locked(self) -> None:
        excess = len(self._buf) - _DOWN_MAX
        if excess > 0:
            if self.dropped == 0:
                log.error("recorder %s: writer down; buffer full, dropping new items", self._path)
            for _ in range(excess):
                self._buf.pop()
            self.dropped += excess

    def _drop(self, n: int) -> None:
        for _ in range(n):
            self._buf.popleft()
        self.dropped += n

    def _reopen(self, g: WriterProcess) -> tuple[Path | None, Path | None, int | None] | None:
        """Continue on writer ``g``: open a new file (or this recorder's own path, if it never
        had one), write the config, then what the old writer had not flushed and what was
        buffered. Returns ``(old file | None, new file | None (failed), old file's flushed bytes)``,
        or None when there is nothing to do. Raises :class:`RecorderError` if ``g`` dies meanwhile."""
        with self._ship_lock:
            if self._done or self._gen is g:
                return None
            old = self._path if (self._opened or self._path.exists()) else None
            new = next_recording_path(self._path) if old is not None else self._path
            with self._ack_lock:
                replay = [it for _end, batch in self._unacked for it in batch]
                acked = self._acked_offset if self._opened else None
            first = replay[0] if replay else (self._buf[0] if self._buf else None)
            if old is not None and self._config_item is not None and first is not self._config_item:
                # on disk in the old file only: written first again (the true map too, once it was sent)
                pending = set(map(id, replay)) | set(map(id, tuple(self._buf)))
                head = [self._config_item]
                if self._truth_map_item is not None and id(self._truth_map_item) not in pending:
                    head.append(self._truth_map_item)
                replay[:0] = head
            try:
                g.call(("open", self._rid, str(new), self.flush_period_s, self.chunk_size, self.compression), 30.0)
            except RecorderError as exc:
                if g.dead:
                    raise
                self._failed = str(exc)
                self._done = True
                self.dropped += len(replay) + len(self._buf)
                self._buf.clear()
                log.error("recorder %s: cannot continue in %s: %s; dropping its items", self._path, new, exc)
                return old, None, acked
            with self._ack_lock:
                self._unacked.clear()
                self._unacked_n = 0
                self._acked_offset = None
            self._sent = 0
            if old is not None:
                if acked is None and old in self._paths:  # nothing of it flushed: the host removes it
                    self._paths.remove(old)
                self._path = new
                self._paths.append(new)
            self._gen, self._opened = g, True
            self._buf.extendleft(reversed(replay))  # one C call: producers' appends stay behind it
            try:
                self._send_buffer(g)
            except RecorderError:
                pass  # died again: kept for the next restart
            return (old, new, acked) if old is not None else None

    # ------------------------------------------------------------------ control
    @property
    def path(self) -> Path:
        """The file being written now (it changes when the recording moves after a writer restart)."""
        return self._path

    @property
    def paths(self) -> list[Path]:
        """Every file of this recording, oldest first."""
        return list(self._paths)

    @property
    def closed(self) -> bool:
        return self._closed

    def _flush(self, timeout: float) -> tuple[Path, int]:
        self._ship()
        with self._ship_lock:
            g, path = self._gen, self._path
        if self._failed is not None:
            raise RecorderError(f"recorder {path}: {self._failed}")
        if g is None or g is not self._host._live():
            raise RecorderError(f"recorder {path}: the writer process is down ({self._host.health().reason})")
        return path, int(g.call(("flush", self._rid), timeout))

    def flush(self, timeout: float = 10.0) -> int:
        """Write what is buffered and end the open chunk; returns the byte offset of the flushed prefix."""
        return self._flush(timeout)[1]

    def snapshot_stream(self, timeout: float = 10.0) -> SnapshotStream:
        """A finished MCAP file of everything recorded in the current file up to now, as blocks
        of bytes (``.size`` is the total). Flushes before returning (raises
        :class:`RecorderError` when the writer is down, :class:`RecorderTimeout` when it does not
        answer in ``timeout``); the bytes are read as the stream is consumed: the flushed prefix
        verbatim, then DataEnd, summary and footer."""
        if self._finished or (self._closed and self._done):  # finished by the writer, or here
            return finished_file_stream(self._path)
        path, offset = self._flush(timeout)
        return prefix_stream(path, offset)

    def snapshot(self, dest: str | Path, timeout: float = 10.0) -> Path:
        """A finished MCAP copy at ``dest`` of everything recorded (in the current file) up to now."""
        dest = Path(dest)
        stream = self.snapshot_stream(timeout)
        with open(dest, "wb") as out:
            for block in stream:
                out.write(block)
        return dest

    def close(self, timeout: float = 30.0) -> None:
        """Write what is buffered and finish the file (summary, footer). Idempotent. If the
        writer is down and does not come back within ``timeout``, the file is finished here up
        to its last complete chunk and the rest is counted in ``dropped``."""
        if self._closed:
            return
        self._closed = True
        deadline = time.monotonic() + timeout
        try:
            while not self._finished and not self._done:
                g = self._host._wait_up(deadline - time.monotonic())
                if g is None:
                    break
                if self._gen is not g:  # not moved to the new writer yet
                    self._host._reopen_now(self, g)
                    if self._gen is not g:
                        break
                    continue
                try:
                    self._ship()
                    g.call(("close", self._rid), max(0.1, deadline - time.monotonic()))
                    self._finished = True
                except RecorderTimeout:
                    break
                except RecorderError:
                    if not g.dead:
                        break
        finally:
            with self._ship_lock:
                self._done = True
                unsent = len(self._buf)
            self._host._forget(self._rid)
            if not self._finished:
                self._drop(unsent)
                g = self._gen
                if self._opened and (g is None or g.dead):
                    self._host._finish_later(self)
                log.error("recorder %s: closed without its writer; %d items dropped", self._path, self.dropped)
            if self._own_host:
                self._host.close(timeout)

    def __enter__(self) -> "Recorder":
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
