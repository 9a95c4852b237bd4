"""Per-session MCAP recording, written by a separate writer process.

A :class:`RecorderHost` owns one writer process (a fresh interpreter, never ``fork``: Zenoh
may be open) that holds every session's :class:`service.mcaplog.LogWriter`; a :class:`Recorder` is
one session's handle on it. Producers only append small tuples to a buffer; a sender thread
ships the buffers to the writer process every ``send_period_s`` (50 ms) over a pipe. So the
JSON building and MCAP encoding run outside the service process and do not compete with the
estimators, the Zenoh callbacks or the HTTP server for the GIL. The writer process handles its
files one message at a time, in order, so it is the single writer the MCAP library needs.

Each recording holds the accepted inputs in processing order (``/config``, ``/control``,
``/observations``, ``/truth``, ``/truth/map``: the foundation's log format, so a recording
replays and scores like any log) and the outputs:

- ``/slam/estimate``  ``sofastslam.PoseEstimate`` after every processed input;
- ``/slam/map``       ``sofastslam.MapEstimate`` (throttled by the session);
- ``/slam/pose``      ``foxglove.PoseInFrame`` (throttled by the session, every epoch);
- ``/slam/path``      ``foxglove.PosesInFrame`` (highest-weight particle's path, with each map);
- ``/slam/landmarks`` ``foxglove.SceneUpdate`` (spheres + covariance ellipses, with each map).

Durability: the writer ends the open chunk and flushes each file about every
``flush_period_s`` (only when something was written), so a ``kill -9`` of service and writer
loses at most about ``flush_period_s + send_period_s``; :func:`service.mcaplog.read_log` recovers
the unfinished file up to its last complete chunk. When only the service dies, the writer sees
the pipe close and finishes every file. :meth:`Recorder.close` finishes one file;
:meth:`Recorder.snapshot` writes a finished copy of what is recorded so far.
"""

from __future__ import annotations

import io
import itertools
import json
import logging
import os
import shutil
import signal
import socket
import struct
import subprocess
import sys
import threading
import time
from collections import deque
from multiprocessing.connection import Connection
from dataclasses import dataclass, field
from pathlib import Path
from collections.abc import Callable, Iterator
from typing import IO, Any

import numpy as np
from mcap.data_stream import RecordBuilder
from mcap.opcode import Opcode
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

__all__ = ["Recorder", "RecorderHost", "RecorderHealth", "RecorderError", "OUTPUT_TOPICS", "copy_finished_prefix"]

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
_SEND_BATCH = 4096  # items per pipe message
_BACKPRESSURE = 100_000  # buffered items at which producers ship themselves (blocking on the pipe)


class RecorderError(RuntimeError):
    """The recorder is closed, or its writer process failed or did not answer in time."""


@dataclass(frozen=True)
class RecorderHealth:
    """The writer process's state, as ``/healthz`` reports it: ``alive`` False (with ``reason``)
    while it is down; ``restarts`` so far; ``skipped_items`` the writer could not encode."""

    alive: bool
    restarts: int
    skipped_items: int
    reason: str | None


# ---------------------------------------------------------------------------------- parent side
@dataclass
class _Pending:
    done: threading.Event = field(default_factory=threading.Event)
    value: Any = None
    error: str | None = None


class RecorderHost:
    """The writer process shared by the recorders of one service (or of one standalone Recorder).

    Started on construction (``spawn``, about 0.5 s); :meth:`close` finishes every open
    recording and stops the process. Thread-safe.
    """

    def __init__(
        self,
        on_restart: Callable[[list[tuple[Path, Path]]], None] | None = None,
        *,
        send_period_s: float = 0.05,
        start_timeout: float = 60.0,
    ) -> None:
        self.on_restart = on_restart
        # A fresh interpreter (``python -m service.recorder FD``), not multiprocessing's spawn: no
        # fork after Zenoh is open, and no re-import of the caller's __main__ (scripts without a
        # ``__main__`` guard work too).
        ours, theirs = socket.socketpair()
        env = dict(os.environ)
        env["PYTHONPATH"] = os.pathsep.join([p for p in sys.path if p] + [env.get("PYTHONPATH", "")]).rstrip(os.pathsep)
        try:
            self._proc = subprocess.Popen(
                [sys.executable, "-m", "service.recorder", str(theirs.fileno())],
                pass_fds=[theirs.fileno()], stdin=subprocess.DEVNULL, env=env, close_fds=True,
            )
        finally:
            theirs.close()
        self._conn = Connection(ours.detach())
        self._send_lock = threading.Lock()
        self._pending: dict[int, _Pending] = {}
        self._pending_lock = threading.Lock()
        self._tokens = itertools.count(1)
        self._ids = itertools.count(1)
        self._recorders: dict[int, Recorder] = {}
        self._closed = False
        self._exiting = False
        self._failed: str | None = None
        self.send_period_s = float(send_period_s)
        self._stop = threading.Event()
        self._reader = threading.Thread(target=self._read_loop, name="recorder-replies", daemon=True)
        self._reader.start()
        self._request(("ping",), start_timeout)
        self._sender = threading.Thread(target=self._send_loop, name="recorder-sender", daemon=True)
        self._sender.start()

    # -- plumbing
    def _send(self, msg: tuple[Any, ...]) -> None:
        if self._failed is not None:
            raise RecorderError(f"recorder process failed: {self._failed}")
        try:
            with self._send_lock:
                self._conn.send(msg)
        except (OSError, EOFError, ValueError) as exc:
            self._fail(f"pipe to the writer process: {exc!r}")
            raise RecorderError(f"recorder process unavailable: {exc!r}") from None

    def _request(self, msg: tuple[Any, ...], timeout: float) -> Any:
        token = next(self._tokens)
        p = _Pending()
        with self._pending_lock:
            self._pending[token] = p
        try:
            self._send((msg[0], token) + tuple(msg[1:]))
            if not p.done.wait(timeout):
                raise RecorderError(f"recorder process did not answer {msg[0]!r} within {timeout:.0f} s")
        finally:
            with self._pending_lock:
                self._pending.pop(token, None)
        if p.error is not None:
            raise RecorderError(p.error)
        return p.value

    def _read_loop(self) -> None:
        while True:
            try:
                kind, token, value, error = self._conn.recv()
            except (EOFError, OSError):
                if not self._exiting:
                    self._fail("the writer process exited")
                return
            except Exception as exc:  # noqa: BLE001
                self._fail(f"bad reply from the writer process: {exc!r}")
                return
            with self._pending_lock:
                p = self._pending.get(token)
            if p is not None:
                p.value, p.error = value, error
                p.done.set()

    def _fail(self, why: str) -> None:
        if self._failed is None:
            self._failed = why
            log.error("recorder: %s; recordings stop here", why)
        with self._pending_lock:
            for p in self._pending.values():
                p.error = why
                p.done.set()

    def _send_loop(self) -> None:
        while not self._stop.wait(self.send_period_s):
            for rec in list(self._recorders.values()):
                try:
                    rec._ship()
                except RecorderError:
                    pass

    # -- recorders
    def open(self, path: str | Path, *, flush_period_s: float = 1.0, chunk_size: int = 256 * 1024) -> "Recorder":
        """Start recording to ``path`` (must not exist; parent directories are created)."""
        return Recorder(path, host=self, flush_period_s=flush_period_s, chunk_size=chunk_size)

    def _register(self, path: Path, flush_period_s: float, chunk_size: int, rec: "Recorder") -> int:
        if self._closed:
            raise RecorderError("recorder host is closed")
        if flush_period_s <= 0:
            raise ValueError(f"flush_period_s must be > 0, got {flush_period_s}")
        path.parent.mkdir(parents=True, exist_ok=True)
        rid = next(self._ids)
        self._request(("open", rid, str(path), float(flush_period_s), int(chunk_size)), 30.0)
        self._recorders[rid] = rec
        return rid

    def _forget(self, rid: int) -> None:
        self._recorders.pop(rid, None)

    @property
    def alive(self) -> bool:
        return self._failed is None and self._proc.poll() is None

    def health(self) -> RecorderHealth:
        """The writer's state now (never blocks)."""
        alive = self.alive
        reason = None if alive else (self._failed or "the writer process exited")
        return RecorderHealth(alive=alive, restarts=0, skipped_items=0, reason=reason)

    def close(self, timeout: float = 30.0) -> None:
        """Finish every open recording, then stop the writer process. Idempotent."""
        if self._closed:
            return
        for rec in list(self._recorders.values()):
            try:
                rec.close(timeout)
            except RecorderError as exc:
                log.error("recorder %s: %s", rec.path, exc)
        self._stop.set()
        self._sender.join(timeout)
        try:
            if self._failed is None:
                self._exiting = True
                self._request(("exit",), timeout)
        except RecorderError as exc:
            log.error("recorder process: %s", exc)
        self._closed = True
        try:
            self._proc.wait(timeout)
        except subprocess.TimeoutExpired:
            log.error("recorder process did not exit within %.0f s; terminating it", timeout)
            self._proc.terminate()
            try:
                self._proc.wait(5.0)
            except subprocess.TimeoutExpired:
                self._proc.kill()
                self._proc.wait(5.0)
        self._conn.close()
        self._reader.join(5.0)

    def __enter__(self) -> "RecorderHost":
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


class Recorder:
    """One recording. ``Recorder(path)`` starts a private :class:`RecorderHost` (closed with it);
    sessions get theirs from a shared host via :meth:`RecorderHost.open`.

    Producers (:meth:`write_input`, :meth:`write_estimate`, :meth:`write_map`) never block
    on disk and never raise for a failed writer process (the failure is logged once and the
    items are counted in ``dropped``).
    """

    def __init__(
        self,
        path: str | Path,
        *,
        host: RecorderHost | None = None,
        flush_period_s: float = 1.0,
        chunk_size: int = 256 * 1024,
    ) -> None:
        self.path = Path(path)
        self._buf: deque[tuple[Any, ...]] = deque()
        self._ship_lock = threading.Lock()
        self._closed = False
        self._finished = False
        self.dropped = 0
        self._own_host = host is None
        self._host = RecorderHost() if host is None else host
        try:
            self._rid = self._host._register(self.path, flush_period_s, chunk_size, self)
        except BaseException:
            if self._own_host:
                self._host.close()
            raise

    # -- producers
    def write_input(self, msg: InputMessage, raw: bytes | None = None) -> None:
        """Record an accepted input message on its log topic (``raw``: its validated JSON as received)."""
        topic = _INPUT_TOPIC[type(msg)]
        if topic == "/config":
            self._put(("config", msg.to_json()))
            return
        self._put(("in", topic, msg.stamp_ns, raw if raw is not None else msg.to_json()))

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
            raise RecorderError(f"recorder {self.path} is closed")
        buf = self._buf
        buf.append(("upd", topic, stamp_ns, raw, data, x, y, theta, foxglove_pose))
        if len(buf) >= _BACKPRESSURE:
            try:
                self._ship()
            except RecorderError:
                pass

    def write_map(self, m: MapEstimate, path_poses: Any | None = None) -> None:
        """Record ``/slam/map``, ``/slam/landmarks`` and (with ``path_poses`` (P, 3)) ``/slam/path``."""
        path = None if path_poses is None else np.ascontiguousarray(path_poses, dtype=np.float64).reshape(-1, 3).tobytes()
        self._put(("map", int(m.stamp_ns), m.to_json(), path))

    def _put(self, item: tuple[Any, ...]) -> None:
        if self._closed:
            raise RecorderError(f"recorder {self.path} is closed")
        buf = self._buf
        buf.append(item)  # deque.append is atomic: no lock on the producers' hot path
        if len(buf) >= _BACKPRESSURE:  # the sender thread is not keeping up: ship from here
            try:
                self._ship()
            except RecorderError:
                pass

    def _ship(self) -> None:
        with self._ship_lock:  # one shipper at a time keeps batches in order
            buf = self._buf
            while buf:
                batch = [buf.popleft() for _ in range(min(len(buf), _SEND_BATCH))]
                try:
                    self._host._send(("items", self._rid, batch))
                except RecorderError:
                    if self.dropped == 0:
                        log.error("recorder %s: writer process unavailable; dropping items", self.path)
                    self.dropped += len(batch) + len(buf)
                    buf.clear()
                    raise

    # -- control
    @property
    def closed(self) -> bool:
        return self._closed

    def flush(self, timeout: float = 10.0) -> int:
        """Write what is buffered and end the open chunk; returns the byte offset of the flushed prefix."""
        self._ship()
        return int(self._host._request(("flush", self._rid), timeout))

    def snapshot(self, dest: str | Path, timeout: float = 10.0) -> Path:
        """A finished MCAP copy at ``dest`` of everything recorded up to now.

        Live: flushes, then rewrites the flushed prefix (every complete chunk) as a finished
        file. Closed: copies the finished file.
        """
        dest = Path(dest)
        if self._finished:
            shutil.copyfile(self.path, dest)
            return dest
        offset = self.flush(timeout)
        copy_finished_prefix(self.path, offset, dest)
        return dest

    def snapshot_stream(self, timeout: float = 10.0) -> Iterator[bytes]:
        """The bytes of a finished MCAP file of everything recorded up to now (for download).

        Flushes before returning (raises :class:`RecorderError` when the writer does not answer);
        the bytes are produced as the iterator is consumed.
        """
        import tempfile

        fd, tmp = tempfile.mkstemp(suffix=".mcap", dir=self.path.parent)
        os.close(fd)
        os.unlink(tmp)
        try:
            self.snapshot(tmp, timeout)
        except BaseException:
            Path(tmp).unlink(missing_ok=True)
            raise
        return _stream_and_delete(Path(tmp))

    def close(self, timeout: float = 30.0) -> None:
        """Write what is buffered and finish the file (summary, footer). Idempotent."""
        if self._closed:
            return
        self._closed = True
        try:
            try:
                self._ship()
            except RecorderError:
                pass
            self._host._request(("close", self._rid), timeout)
            self._finished = True
        finally:
            self._host._forget(self._rid)
            if self._own_host:
                self._host.close(timeout)

    def __enter__(self) -> "Recorder":
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def _stream_and_delete(path: Path, chunk: int = 1 << 20) -> Iterator[bytes]:
    try:
        with open(path, "rb") as f:
            while block := f.read(chunk):
                yield block
    finally:
        path.unlink(missing_ok=True)


# ---------------------------------------------------------------------------------- writer process
class _File:
    def __init__(self, path: str, flush_period_s: float, chunk_size: int) -> None:
        self.path = path
        self.f: IO[bytes] = open(path, "xb")
        self.w = LogWriter(self.f, chunk_size=chunk_size)
        for model, topic in _INPUT_TOPIC.items():
            self.w.add_channel(topic, SCHEMA_NAMES[model], schema_bytes(model))
        for topic, name in OUTPUT_TOPICS.items():
            data = foxglove.schema_bytes(name) if name.startswith("foxglove.") else schema_bytes(
                PoseEstimate if topic == "/slam/estimate" else MapEstimate
            )
            self.w.add_channel(topic, name, data)
        self.period = flush_period_s
        self.dirty = False
        self.next_flush = time.monotonic() + flush_period_s

    def write(self, item: tuple[Any, ...]) -> None:
        w = self.w
        kind = item[0]
        if kind == "upd":
            _k, topic, stamp, raw, data, x, y, th, fox = item
            w.write_raw(topic, stamp, raw)
            w.write_raw("/slam/estimate", stamp, data)
            if fox:
                w.write_raw("/slam/pose", stamp, foxglove.pose_in_frame_json(stamp, x, y, th))
        elif kind == "in":
            _k, topic, stamp, raw = item
            w.write_raw(topic, stamp, raw)
        elif kind == "config":
            cfg = RunConfig.from_json(item[1])
            w.write(cfg)
        elif kind == "pose":
            _k, stamp, data, x, y, th, fox = item
            w.write_raw("/slam/estimate", stamp, data)
            if fox:
                w.write_raw("/slam/pose", stamp, foxglove.pose_in_frame_json(stamp, x, y, th))
        elif kind == "map":
            _k, stamp, data, path = item
            w.write_raw("/slam/map", stamp, data)
            m = MapEstimate.from_json(data)
            ids = np.asarray([lm.id for lm in m.landmarks], dtype=np.int64)
            means = np.asarray([(lm.x, lm.y) for lm in m.landmarks], dtype=np.float64).reshape(-1, 2)
            covs = np.asarray([lm.covariance for lm in m.landmarks], dtype=np.float64).reshape(-1, 2, 2)
            w.write_raw("/slam/landmarks", stamp, _dumps(foxglove.scene_update(stamp, ids, means, covs)))
            if path is not None:
                poses = np.frombuffer(path, dtype=np.float64).reshape(-1, 3)
                w.write_raw("/slam/path", stamp, _dumps(foxglove.poses_in_frame(stamp, poses)))
        else:
            raise RecorderError(f"unknown recorder item {kind!r}")
        self.dirty = True

    def flush(self) -> int:
        self.w.flush()
        self.dirty = False
        self.next_flush = time.monotonic() + self.period
        return self.f.tell()

    def close(self) -> None:
        self.w.close()
        self.f.flush()
        self.f.close()


_MESSAGE_HEAD = struct.Struct("<BQHIQQ")  # opcode, record length, channel_id, sequence, log_time, publish_time


def _fast_message_write(self: Message, stream: RecordBuilder) -> None:
    """``mcap.records.Message.write`` in two buffer writes (the library packs each field
    separately and seeks back to patch the record length): the same bytes."""
    data = self.data
    buf = stream._buffer
    buf.write(_MESSAGE_HEAD.pack(
        Opcode.MESSAGE, 22 + len(data), self.channel_id, self.sequence, self.log_time, self.publish_time
    ))
    buf.write(data)


def _install_fast_message_write() -> bool:
    """Use :func:`_fast_message_write` for MCAP message records in this (writer) process, if it
    encodes sample records byte for byte as the installed library does; returns whether it does.
    The records are most of the writer's work (a message per input, per estimate, per pose)."""
    if Message.write is _fast_message_write:
        return True
    samples = [
        Message(channel_id=3, log_time=1_234_567_890_123, data=b'{"a":1}', publish_time=1_234_567_890_124, sequence=42),
        Message(channel_id=65535, log_time=2**64 - 1, data=b"", publish_time=0, sequence=2**32 - 1),
    ]
    for m in samples:
        ref, fast = RecordBuilder(), RecordBuilder()
        ref.write(b"prefix")
        fast.write(b"prefix")
        Message.write(m, ref)
        _fast_message_write(m, fast)
        if ref.count != fast.count or ref.end() != fast.end():
            log.warning("recorder: mcap %s encodes messages differently; using its own writer", Message.__module__)
            return False
    Message.write = _fast_message_write  # type: ignore[method-assign]
    return True


def _writer_main(conn: Any) -> None:
    """The writer process: apply requests in order, flush periodically, finish files at the end."""
    files: dict[int, _File] = {}
    stop = [False]
    # SIGTERM/SIGINT sent to the whole process group (Ctrl-C, systemd, `timeout`) are for the
    # service, which then closes every recording and asks us to exit; if the service dies
    # instead, the socket closes and we finish every file. So both signals are ignored here.
    signal.signal(signal.SIGTERM, signal.SIG_IGN)
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    try:
        while not stop[0]:
            now = time.monotonic()
            due = [f for f in files.values() if f.dirty and f.next_flush <= now]
            for f in due:
                f.flush()
            waits = [f.next_flush - now for f in files.values() if f.dirty]
            timeout = max(0.0, min(waits)) if waits else 0.5
            if not conn.poll(min(timeout, 0.5)):
                continue
            try:
                req = conn.recv()
            except (EOFError, OSError):
                break  # the service went away: finish every file below
            op = req[0]
            if op == "items":
                f = files.get(req[1])
                if f is not None:
                    for item in req[2]:
                        f.write(item)
                continue
            token = req[1]
            value: Any = None
            error: str | None = None
            try:
                if op == "ping":
                    value = "pong"
                elif op == "open":
                    _op, _t, rid, path, period, chunk = req
                    files[rid] = _File(path, period, chunk)
                elif op == "flush":
                    value = files[req[2]].flush()
                elif op == "close":
                    f = files.pop(req[2], None)
                    if f is not None:
                        f.close()
                elif op == "exit":
                    stop[0] = True
                else:
                    error = f"unknown request {op!r}"
            except Exception as exc:  # noqa: BLE001 - reported to the requester
                error = f"{op}: {type(exc).__name__}: {exc}"
            try:
                conn.send(("reply", token, value, error))
            except (OSError, EOFError):
                break
    finally:
        for f in files.values():
            try:
                f.close()
            except Exception:  # noqa: BLE001 - finish the others
                pass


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


if __name__ == "__main__":  # the writer process: ``python -m service.recorder FD``
    if len(sys.argv) != 2 or not sys.argv[1].isdigit():
        sys.exit("usage: python -m service.recorder FD  (started by service.recorder.RecorderHost)")
    _install_fast_message_write()
    _writer_main(Connection(int(sys.argv[1])))
