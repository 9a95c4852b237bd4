"""One open recording in the recorder's writer process (``service/recorder_writer.py``; split from it by
job): its file and :class:`~service.mcaplog.LogWriter`, the checks of each item before anything of it is
encoded (stamps ints in 0..2**64-1, payloads bytes, known topics, parseable config and map JSON, finite
numbers) and the records each item kind writes (docs/recording.md, "IPC items").
"""

from __future__ import annotations

import math
import time
from collections import Counter
from typing import IO, Any

import numpy as np

from . import foxglove
from .mcaplog import LogWriter
from .messages import SCHEMA_NAMES, MapEstimate, PoseEstimate, RunConfig, schema_bytes
from .recorder_bulk import BULK_KINDS, write_bulk_item
from .recorder_channels import _COMPRESSION_TYPES, _CROSSCHECK_MODELS, COMPRESSIONS, CROSSCHECK_TOPICS, INPUT_TOPICS, OUTPUT_TOPICS
from .recorder_views import map_views as _map_views
from .recorder_views import path_view as _path_view

__all__ = ["RecordingFile", "DATA_TOPICS"]

DATA_TOPICS = frozenset(t for t in INPUT_TOPICS if t != "/config")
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


class RecordingFile:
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
            if topic not in DATA_TOPICS:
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
            if topic not in DATA_TOPICS:
                return "unknown_topic"
            stamp = _stamp(stamp)
            if stamp is None:
                return "bad_stamp"
            if not isinstance(raw, bytes):
                return "bad_payload"
            w.write_raw(topic, stamp, raw)
        elif kind in BULK_KINDS:  # many records in one item (service/recorder_bulk.py)
            reason = write_bulk_item(w, item, DATA_TOPICS)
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
        elif kind == "path":  # a map's path recorded after the map (service/session_estimates.py)
            if len(item) != 4:
                return "bad_item"
            _k, stamp, robot_id, path = item
            stamp = _stamp(stamp)
            if stamp is None:
                return "bad_stamp"
            if not (isinstance(robot_id, str) and isinstance(path, bytes) and len(path) % 24 == 0):
                return "bad_payload"
            try:
                view = _path_view(stamp, robot_id, path)
            except Exception:  # noqa: BLE001 - a non-finite path: not written
                return "bad_path"
            w.write_raw("/slam/path", stamp, view)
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
