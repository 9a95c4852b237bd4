"""The Foxglove views of a recorded map, built by the recorder's writer process (``service/recorder_writer.py``;
split from it by job): ``/slam/landmarks`` (a sphere and a 2-sigma ellipse per landmark) and, with the
best particle's path, ``/slam/path`` (docs/recording.md). Each map is parsed and its views built before
any of them is written, so a map that fails writes nothing. The views' JSON is formatted directly
(:func:`service.foxglove.scene_update_json`, :func:`service.foxglove.poses_in_frame_json`: the bytes
``json.dumps`` of the message dicts gives). The path grows by an epoch between maps and its older part
rarely changes (the particles share their ancestors), so each robot's last path is kept as its
poses' values and JSON strings (:class:`PathCache`) and only the poses whose values differ from the
last path's, from the first that differs, are formatted again; likewise a landmark whose mean and
ellipse are bit for bit those of the robot's last map keeps its strings (:class:`LandmarkCache`).
The same bytes either way (tests/test_recorder_views.py).
"""

from __future__ import annotations

import numpy as np

from collections import OrderedDict

from numpy.typing import NDArray

from . import foxglove
from .messages import MapEstimate

__all__ = ["map_views", "PathCache"]


class PathCache:
    """The last path's pose values and JSON strings of up to ``max_poses`` poses in all, per key (a robot
    id), least recently used dropped first."""

    def __init__(self, max_poses: int = 200_000) -> None:
        self.max_poses = max_poses
        self._paths: OrderedDict[str, tuple[NDArray[np.uint64], list[str]]] = OrderedDict()
        self._poses = 0
        self.formatted = 0  # poses formatted (not taken from the cache): for tests and figures

    def strings(self, key: str, poses: NDArray[np.float64]) -> list[str]:
        """The JSON strings of ``poses``' :func:`service.foxglove.path_pose_values`, reusing the cached
        strings of the longest leading run of poses whose values are bit for bit the last path's."""
        vals = foxglove.path_pose_values(poses)
        bits = np.ascontiguousarray(vals).view(np.uint64)  # bits: -0.0 and 0.0 print differently
        old = self._paths.pop(key, None)
        k = 0
        if old is not None:
            self._poses -= len(old[1])
            m = min(len(old[1]), len(bits))
            diff = np.flatnonzero((old[0][:m] != bits[:m]).any(axis=1))
            k = int(diff[0]) if len(diff) else m
        out = (old[1][:k] if k else []) + foxglove.path_pose_strings(vals[k:])
        self.formatted += len(vals) - k
        if len(out) <= self.max_poses:
            self._paths[key] = (bits.copy(), out)
            self._poses += len(out)
            while self._poses > self.max_poses:
                _key, (_b, dropped) = self._paths.popitem(last=False)
                self._poses -= len(dropped)
        return out


class LandmarkCache:
    """Per key (a robot id), each landmark's numbers (:func:`service.foxglove.landmark_rows`) and sphere and
    ellipse strings of its last map; up to ``max_landmarks`` in all, least recently used key dropped first."""

    def __init__(self, max_landmarks: int = 100_000) -> None:
        self.max_landmarks = max_landmarks
        self._maps: OrderedDict[str, dict[int, tuple[bytes, str, str]]] = OrderedDict()
        self._n = 0
        self.formatted = 0  # landmarks formatted (not taken from the cache)

    def strings(self, key: str, ids: list[int], rows: NDArray[np.float64]) -> tuple[list[str], list[str]]:
        old = self._maps.pop(key, None) or {}
        self._n -= len(old)
        new: dict[int, tuple[bytes, str, str]] = {}
        spheres, lines, todo = [], [], []
        for k, (i, row) in enumerate(zip(ids, rows)):
            b = row.tobytes()
            hit = old.get(i)
            if hit is not None and hit[0] == b:
                new[i] = hit
            else:
                todo.append(k)
                new[i] = (b, "", "")
        if todo:
            sp, li = foxglove.landmark_strings(rows[todo])
            for k, s_, l_ in zip(todo, sp, li):
                new[ids[k]] = (new[ids[k]][0], s_, l_)
            self.formatted += len(todo)
        for i in ids:
            _b, s_, l_ = new[i]
            spheres.append(s_)
            lines.append(l_)
        if len(new) <= self.max_landmarks:
            self._maps[key] = new
            self._n += len(new)
            while self._n > self.max_landmarks:
                _key, dropped = self._maps.popitem(last=False)
                self._n -= len(dropped)
        return spheres, lines


#: the writer process's caches (one process holds every open recording)
_PATHS = PathCache()
_LANDMARKS = LandmarkCache()


def map_views(stamp: int, data: bytes, path: bytes | None, paths: PathCache | None = _PATHS,
              landmarks: LandmarkCache | None = _LANDMARKS) -> list[tuple[str, bytes]]:
    """The Foxglove views of one map (landmarks, and the path when given), built before any is written;
    a cache None formats its view whole."""
    m = MapEstimate.from_json(data)
    ids = np.asarray([lm.id for lm in m.landmarks], dtype=np.int64)
    means = np.asarray([(lm.x, lm.y) for lm in m.landmarks], dtype=np.float64).reshape(-1, 2)
    covs = np.asarray([lm.covariance for lm in m.landmarks], dtype=np.float64).reshape(-1, 2, 2)
    if landmarks is None or len(set(ids.tolist())) != len(ids):  # ids repeat: no cache by id
        out = [("/slam/landmarks", foxglove.scene_update_json(stamp, ids, means, covs))]
    else:
        spheres, lines = landmarks.strings(m.robot_id, ids.tolist(), foxglove.landmark_rows(means, covs))
        out = [("/slam/landmarks", foxglove.scene_update_json_from(stamp, ids, spheres, lines))]
    if path is not None:
        poses = np.frombuffer(path, dtype=np.float64).reshape(-1, 3)
        if paths is None:
            out.append(("/slam/path", foxglove.poses_in_frame_json(stamp, poses)))
        else:
            out.append(("/slam/path", foxglove.poses_in_frame_json_from(stamp, paths.strings(m.robot_id, poses))))
    return out
