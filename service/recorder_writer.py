"""The recorder's writer process: ``python -m service.recorder_writer FD`` (started by
:class:`service.recorder.RecorderHost`, never by hand).

It holds every open recording's :class:`service.mcaplog.LogWriter` and applies the requests
that arrive on the socket ``FD`` in order, one at a time, so it is the single writer the MCAP
library needs. Nothing it is handed can stop it: every item is checked before anything of it
is encoded (stamps ints in 0..2**64-1, payloads bytes, known topics, parseable config and map
JSON, finite numbers); an item that fails is skipped and counted (per file and in total, by
reason; ``stats`` reports them), an exception while encoding is caught and counted the same
way, and a request that fails (``open`` of an existing path, say) answers an error.

Protocol (pickled tuples over the socket):

- parent -> writer: ``("items", rid, [item, ...])`` (no answer) and requests ``(op, token, ...)``
  for ``ping``, ``open rid path flush_period_s chunk_size [compression]`` (``zstd``, the default, ``lz4`` or
  ``none``: :data:`COMPRESSIONS`), ``flush rid``, ``close rid``,
  ``stats``, ``exit``;
- writer -> parent: ``("reply", token, value, error)``, and notes ``("flushed", rid,
  (items, offset), None)`` after every flush of a file (its first ``items`` items are on disk in
  its first ``offset`` bytes, a clean record boundary) and ``("skipped", 0, total, None)``.

Items: ``("upd", topic, stamp, raw, pose_json, x, y, theta, foxglove_pose)``, ``("in", topic,
stamp, raw)``, ``("config", json)``, ``("pose", stamp, pose_json, x, y, theta, foxglove_pose)``,
``("map", stamp, map_json, path_bytes | None)``, and the live cross-check's ``("ref", stamp,
reference_pose_json, x, y, theta)`` and ``("crosscheck", stamp, report_json)`` (docs/crosscheck-live.md).
See docs/recording.md.
"""

from __future__ import annotations

import logging
import math
import signal
import sys
import time
from collections import Counter
from multiprocessing.connection import Connection
from typing import IO, Any

import numpy as np

from . import foxglove
from .mcaplog import LogWriter
from .messages import SCHEMA_NAMES, MapEstimate, PoseEstimate, RunConfig, schema_bytes
from .recorder_channels import (_COMPRESSION_TYPES, _CROSSCHECK_MODELS, COMPRESSIONS, CROSSCHECK_TOPICS, INPUT_TOPICS,
                                OUTPUT_TOPICS)
from .recorder_bulk import BULK_KINDS, write_bulk_item
from .recorder_fast import _fast_message_write, install_fast_add_message, install_fast_message_write  # noqa: F401
from .recorder_views import map_views as _map_views

__all__ = ["OUTPUT_TOPICS", "CROSSCHECK_TOPICS", "INPUT_TOPICS", "COMPRESSIONS", "writer_main"]

log = logging.getLogger(__name__)

_DATA_TOPICS = frozenset(t for t in INPUT_TOPICS if t != "/config")
_U64 = (1 << 64) - 1
_NUMBER = (float, int)


def _stamp(v: object) -> int | None:
    """``v`` as an MCAP time (an int in 0..2**64-1), or None."""
    if type(v) is not int:
        if not isinstance(v, np.integer):
            return None
        v = int(v)
    return v if 0 <= v <= _U64 else None  # type: ignore[operator]


def _pose_ok(x: object, y: object, th: object) -> bool:
    try:
        return (type(x) in _NUMBER and type(y) in _NUMBER and type(th) in _NUMBER
                and math.isfinite(x) and math.isfinite(y) and math.isfinite(th))  # type: ignore[arg-type]
    except OverflowError:  # an int beyond float
        return False


class _File:
    """One open recording in the writer process."""

    def __init__(self, path: str, flush_period_s: float, chunk_size: int, compression: str = "zstd") -> None:
        kind = _COMPRESSION_TYPES.get(compression) if isinstance(compression, str) else None
        if kind is None:
            raise ValueError(f"compression: expected one of {', '.join(COMPRESSIONS)}, got {compression!r}")
        self.path = path
        self.f: IO[bytes] = open(path, "xb")
        try:
            self.w = LogWriter(self.f, chunk_size=chunk_size, compression=kind)
            for model, topic in ((m, t) for t, m in INPUT_TOPICS.items()):
                self.w.add_channel(topic, SCHEMA_NAMES[model], schema_bytes(model))
            for topic, name in OUTPUT_TOPICS.items():
                data = foxglove.schema_bytes(name) if name.startswith("foxglove.") else schema_bytes(
                    PoseEstimate if topic == "/slam/estimate" else MapEstimate
                )
                self.w.add_channel(topic, name, data)
            for topic, name in CROSSCHECK_TOPICS.items():
                model = _CROSSCHECK_MODELS.get(topic)
                self.w.add_channel(topic, name, foxglove.schema_bytes(name) if model is None else schema_bytes(model))
        except BaseException:
            self.f.close()
            raise
        self.period = flush_period_s
        self.dirty = False
        self.next_flush = time.monotonic() + flush_period_s
        self.items = 0  # items received for this file (written or skipped)
        self.skipped: Counter[str] = Counter()
        self.error: str | None = None  # an I/O error: the file takes nothing more

    def _estimate(self, stamp: int, data: bytes, x: Any, y: Any, th: Any, fox: Any) -> str | None:
        """``/slam/estimate`` and, when asked for and finite, the Foxglove ``/slam/pose`` of one update."""
        pose = bool(fox) and _pose_ok(x, y, th)
        w = self.w
        w.write_raw("/slam/estimate", stamp, data)
        self.dirty = True
        if pose:
            w.write_raw("/slam/pose", stamp, foxglove.pose_in_frame_json(stamp, x, y, th))
        return "nonfinite_pose" if fox and not pose else None

    def write(self, item: Any) -> str | None:
        """Encode one item; returns None, or the reason it was (wholly or partly) skipped."""
        if type(item) is not tuple or not item:
            return "bad_item"
        w = self.w
        kind = item[0]
        if kind == "upd":
            if len(item) != 9:
                return "bad_item"
            _k, topic, stamp, raw, data, x, y, th, fox = item
            if topic not in _DATA_TOPICS:
                return "unknown_topic"
            stamp = _stamp(stamp)
            if stamp is None:
                return "bad_stamp"
            if not (isinstance(raw, bytes) and isinstance(data, bytes)):
                return "bad_payload"
            w.write_raw(topic, stamp, raw)
            return self._estimate(stamp, data, x, y, th, fox)
        if kind == "in":
            if len(item) != 4:
                return "bad_item"
            _k, topic, stamp, raw = item
            if topic not in _DATA_TOPICS:
                return "unknown_topic"
            stamp = _stamp(stamp)
            if stamp is None:
                return "bad_stamp"
            if not isinstance(raw, bytes):
                return "bad_payload"
            w.write_raw(topic, stamp, raw)
        elif kind in BULK_KINDS:  # many records in one item (service/recorder_bulk.py)
            reason = write_bulk_item(w, item, _DATA_TOPICS)
            if reason is None or reason == "nonfinite_pose":
                self.dirty = True
            return reason
        elif kind == "config":
            if len(item) != 2 or not isinstance(item[1], (bytes, str)):
                return "bad_item"
            try:
                cfg = RunConfig.from_json(item[1])
            except Exception:  # noqa: BLE001 - any validation failure
                return "bad_config"
            if _stamp(cfg.start_stamp_ns) is None:
                return "bad_stamp"
            w.write(cfg)
        elif kind == "pose":
            if len(item) != 7:
                return "bad_item"
            _k, stamp, data, x, y, th, fox = item
            stamp = _stamp(stamp)
            if stamp is None:
                return "bad_stamp"
            if not isinstance(data, bytes):
                return "bad_payload"
            return self._estimate(stamp, data, x, y, th, fox)
        elif kind == "map":
            if len(item) != 4:
                return "bad_item"
            _k, stamp, data, path = item
            stamp = _stamp(stamp)
            if stamp is None:
                return "bad_stamp"
            if not isinstance(data, bytes) or not (path is None or (isinstance(path, bytes) and len(path) % 24 == 0)):
                return "bad_payload"
            try:
                views = _map_views(stamp, data, path)
            except Exception:  # noqa: BLE001 - unparseable or non-finite map: nothing of it is written
                return "bad_map"
            w.write_raw("/slam/map", stamp, data)
            for topic, payload in views:
                w.write_raw(topic, stamp, payload)
        elif kind == "ref":  # the causal reference's pose: /reference/estimate and its Foxglove /reference/pose
            if len(item) != 6:
                return "bad_item"
            _k, stamp, data, x, y, th = item
            stamp = _stamp(stamp)
            if stamp is None:
                return "bad_stamp"
            if not isinstance(data, bytes):
                return "bad_payload"
            if not _pose_ok(x, y, th):
                return "nonfinite_pose"
            w.write_raw("/reference/estimate", stamp, data)
            w.write_raw("/reference/pose", stamp, foxglove.pose_in_frame_json(stamp, x, y, th))
        elif kind == "crosscheck":
            if len(item) != 3:
                return "bad_item"
            _k, stamp, data = item
            stamp = _stamp(stamp)
            if stamp is None:
                return "bad_stamp"
            if not isinstance(data, bytes):
                return "bad_payload"
            w.write_raw("/crosscheck", stamp, data)
        else:
            return "unknown_kind"
        self.dirty = True
        return None

    def flush(self) -> int:
        self.w.flush()
        self.dirty = False
        self.next_flush = time.monotonic() + self.period
        return self.f.tell()

    def close(self) -> None:
        try:
            self.w.close()
            self.f.flush()
        finally:
            self.f.close()


# ------------------------------------------------------------------------------------ the loop
class _Writer:
    def __init__(self, conn: Any) -> None:
        self.conn = conn
        self.files: dict[int, _File] = {}
        self.skipped: Counter[str] = Counter()  # every file's, and items for no open file
        self.reported_skips = 0
        self.stop = False

    def note(self, kind: str, rid: int, value: Any) -> None:
        self.conn.send((kind, rid, value, None))

    def skip(self, f: _File | None, reason: str, n: int = 1) -> None:
        self.skipped[reason] += n
        if f is not None:
            f.skipped[reason] += n

    def items(self, rid: Any, batch: Any) -> None:
        f = self.files.get(rid)
        if not isinstance(batch, list):
            self.skip(f, "bad_item")
            return
        if f is None:
            self.skip(None, "no_open_file", len(batch))
            return
        if f.error is not None:
            f.items += len(batch)
            self.skip(f, "file_error", len(batch))
            return
        write = f.write
        for item in batch:
            f.items += 1
            try:
                reason = write(item)
            except OSError as exc:  # disk full, I/O error: this file takes nothing more
                f.error = f"{type(exc).__name__}: {exc}"
                log.error("recorder %s: %s; the file takes no more items", f.path, f.error)
                reason = "file_error"
            except Exception as exc:  # noqa: BLE001 - validated above; whatever still fails is skipped
                reason = f"encode_error:{type(exc).__name__}"
            if reason is not None:
                self.skip(f, reason)

    def flush(self, rid: int, f: _File) -> int:
        offset = f.flush()
        self.note("flushed", rid, (f.items, offset))
        return offset

    def request(self, req: tuple[Any, ...]) -> tuple[Any, str | None]:
        op = req[0]
        if op == "ping":
            return "pong", None
        if op == "open":
            _op, _t, rid, path, period, chunk, *rest = req
            if rid in self.files:
                return None, f"open: recording {rid} is already open"
            self.files[rid] = _File(str(path), float(period), int(chunk), *rest[:1])
            return None, None
        if op == "flush":
            f = self.files.get(req[2])
            if f is None:
                return None, f"flush: recording {req[2]} is not open"
            if f.error is not None:
                return None, f"flush: {f.path}: {f.error}"
            return self.flush(req[2], f), None
        if op == "close":
            f = self.files.pop(req[2], None)
            if f is not None:
                f.close()
            return None, None
        if op == "stats":
            return {
                "skipped": sum(self.skipped.values()),
                "skip_reasons": dict(self.skipped),
                "files": {rid: {"path": f.path, "items": f.items, "skipped": sum(f.skipped.values()),
                                "skip_reasons": dict(f.skipped), "error": f.error} for rid, f in self.files.items()},
            }, None
        if op == "exit":
            self.stop = True
            return None, None
        return None, f"unknown request {op!r}"

    def run(self) -> None:
        conn = self.conn
        while not self.stop:
            now = time.monotonic()
            for rid, f in list(self.files.items()):
                if f.dirty and f.next_flush <= now and f.error is None:
                    try:
                        self.flush(rid, f)
                    except OSError as exc:
                        f.error = f"{type(exc).__name__}: {exc}"
                        log.error("recorder %s: %s", f.path, f.error)
            waits = [f.next_flush - now for f in self.files.values() if f.dirty and f.error is None]
            timeout = max(0.0, min(waits)) if waits else 0.5
            if not conn.poll(min(timeout, 0.5)):
                continue
            try:
                req = conn.recv()
            except (EOFError, OSError):
                break  # the service went away: finish every file (caller)
            except Exception:  # noqa: BLE001 - an unreadable message is dropped, the next one read
                self.skip(None, "bad_request")
                continue
            if type(req) is not tuple or not req:
                self.skip(None, "bad_request")
                continue
            if req[0] == "items" and len(req) == 3:
                self.items(req[1], req[2])
            else:
                token = req[1] if len(req) > 1 else None
                try:
                    value, error = self.request(req)
                except Exception as exc:  # noqa: BLE001 - reported to the requester
                    value, error = None, f"{req[0]}: {type(exc).__name__}: {exc}"
                if token is not None:
                    conn.send(("reply", token, value, error))
            total = sum(self.skipped.values())
            if total != self.reported_skips:
                self.reported_skips = total
                self.note("skipped", 0, total)

    def finish_all(self) -> None:
        for f in self.files.values():
            try:
                f.close()
            except Exception as exc:  # noqa: BLE001 - finish the others
                log.error("recorder %s: could not finish: %s", f.path, exc)
        self.files.clear()


def writer_main(conn: Any) -> None:
    """The writer process: apply requests in order, flush periodically, finish files at the end."""
    # SIGTERM/SIGINT sent to the whole process group (Ctrl-C, systemd, `timeout`) are for the
    # service, which then closes every recording and asks us to exit; if the service dies
    # instead, the socket closes and we finish every file. So both signals are ignored here.
    signal.signal(signal.SIGTERM, signal.SIG_IGN)
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    w = _Writer(conn)
    try:
        w.run()
    except (OSError, EOFError):
        pass  # the socket broke while answering: the service is gone
    finally:
        w.finish_all()


if __name__ == "__main__":
    if len(sys.argv) != 2 or not sys.argv[1].isdigit():
        sys.exit("usage: python -m service.recorder_writer FD  (started by service.recorder.RecorderHost)")
    logging.basicConfig(level=logging.WARNING, format="%(asctime)s recorder-writer %(levelname)s %(message)s")
    install_fast_message_write()
    install_fast_add_message()
    writer_main(Connection(int(sys.argv[1])))
