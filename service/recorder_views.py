"""The Foxglove views of a recorded map, built by the recorder's writer process (``service/recorder_writer.py``;
split from it by job): ``/slam/landmarks`` (a sphere and a 2-sigma ellipse per landmark) and, with the
best particle's path, ``/slam/path`` (docs/recording.md). Each map is parsed and its views built before
any of them is written, so a map that fails writes nothing. The views' JSON is the bytes of
:func:`service.foxglove.scene_update_json` and :func:`service.foxglove.poses_in_frame_json` (the bytes
``json.dumps`` of the message dicts gives), built from per-robot caches:

- the path grows by an epoch between maps and its older part rarely changes (the particles share their
  ancestors), so each robot's last path is kept as its poses' values and JSON strings (:class:`PathCache`)
  and only the poses whose values differ from the last path's, from the first that differs, are formatted
  again;
- a landmark whose mean and covariance are bit for bit those of the robot's last map keeps its ellipse and
  strings (:class:`LandmarkCache`); the others' ellipses (:func:`landmark_rows`, one call for all of them)
  and strings are computed again.

The numbers' texts are ``repr``'s (as ``json.dumps`` writes floats), written for many at once by msgspec
(:func:`float_texts`; ``service/json_floats.py`` explains why and when they agree), instead of one ``%r``
a number: a landmark has 50 of them. The same bytes either way (tests/test_recorder_views.py).
"""

from __future__ import annotations

from collections import OrderedDict

import msgspec
import numpy as np
from numpy.typing import NDArray

from . import foxglove
from .json_floats import FAST
from .messages import MapEstimate

__all__ = ["map_views", "PathCache", "LandmarkCache", "float_texts", "landmark_rows"]

_encode = msgspec.json.Encoder().encode
_SPHERE_M = 0.5  # the landmarks' sphere size (foxglove.scene_update_json's default)
_SPHERE = foxglove._SPHERE.replace("%r", "%s")
_PATH_POSE = foxglove._PATH_POSE.replace("%r", "%s")
_LINE = (foxglove._LINE_HEAD + (foxglove._POINT * foxglove._ELLIPSE_POINTS).replace("}{", "},{")
         + foxglove._LINE_TAIL).replace("%r", "%s")
_ROW = 2 + 2 * foxglove._ELLIPSE_POINTS  # a landmark's numbers: its mean, then its ellipse's points
_N_SIGMA = 2.0  # the ellipses' size (foxglove.landmark_rows's default)
_T = np.linspace(0.0, 2.0 * np.pi, foxglove._ELLIPSE_POINTS, endpoint=False)
_UNIT = np.stack([np.cos(_T), np.sin(_T)], axis=0)  # (2, n): foxglove.ellipse_points's unit circle, computed once


def landmark_rows(means: NDArray[np.float64], covs: NDArray[np.float64]) -> NDArray[np.float64]:
    """:func:`service.foxglove.landmark_rows` of ``means`` (L >= 1, 2) and ``covs`` (L, 2, 2), the same
    operations on the same numbers (so the same bits) with its unit circle computed once (the per-call
    ``linspace``, ``cos``, ``sin`` were a fifth of a small map's cost); ValueError when not finite."""
    sym = 0.5 * (covs + np.swapaxes(covs, 1, 2))
    w, v = np.linalg.eigh(sym)
    sq = v * np.sqrt(np.clip(w, 0.0, None))[:, None, :]
    pts = means[:, :, None] + _N_SIGMA * (sq @ _UNIT)  # (L, 2, n)
    rows = np.column_stack((means, np.swapaxes(pts, 1, 2).reshape(len(means), -1)))
    if not np.isfinite(rows).all():
        raise ValueError("scene_update_json: expected finite numbers (JSON has no NaN or Infinity)")
    return rows


def float_texts(values: NDArray[np.float64]) -> list[str]:
    """``[repr(v) for v in values.ravel().tolist()]`` for finite ``values``. msgspec writes the shortest
    round-trip digits ``repr`` writes for ``1e-4 <= |v| < 1e16`` and zeros (``service/json_floats.py``,
    whose import-time check :data:`~service.json_floats.FAST` says whether the installed msgspec does);
    a value outside that range leaves an ``e`` or ``0.0000`` in msgspec's text (as there), and then the
    values outside it (exponent notation in ``repr``) are given ``repr`` one by one."""
    flat = np.ascontiguousarray(values, dtype=np.float64).ravel()
    vals = flat.tolist()
    if not FAST or not vals:
        return list(map(repr, vals))
    blob = _encode(vals)
    out = blob.decode("ascii")[1:-1].split(",")
    if b"e" in blob or b"0.0000" in blob:  # some value may be outside the range (or a false alarm: 10.00001)
        a = np.abs(flat)
        for k in np.flatnonzero(((a < 1e-4) & (a != 0.0)) | (a >= 1e16)).tolist():
            out[k] = repr(vals[k])
    return out


def _path_strings(values: NDArray[np.float64]) -> list[str]:
    """:func:`service.foxglove.path_pose_strings` of ``values`` (P, 4)."""
    t = float_texts(values)
    fmt = _PATH_POSE
    return [fmt % tuple(t[k:k + 4]) for k in range(0, len(t), 4)]


def _landmark_strings(rows: NDArray[np.float64]) -> tuple[list[str], list[str]]:
    """:func:`service.foxglove.landmark_strings` of ``rows`` (L, 50), the sphere of the default size."""
    t = float_texts(rows)
    s = repr(_SPHERE_M)
    sphere, line = _SPHERE, _LINE
    spheres = [sphere % (t[k], t[k + 1], s, s, s) for k in range(0, len(t), _ROW)]
    lines = [line % tuple(t[k + 2:k + _ROW]) for k in range(0, len(t), _ROW)]
    return spheres, lines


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
        out = (old[1][:k] if k else []) + _path_strings(vals[k:])
        self.formatted += len(vals) - k
        if len(out) <= self.max_poses:
            self._paths[key] = (bits.copy(), out)
            self._poses += len(out)
            while self._poses > self.max_poses:
                _key, (_b, dropped) = self._paths.popitem(last=False)
                self._poses -= len(dropped)
        return out


class LandmarkCache:
    """Per key (a robot id), each landmark's mean and covariance (their bits) and sphere and ellipse strings
    of its last map; up to ``max_landmarks`` in all, least recently used key dropped first."""

    def __init__(self, max_landmarks: int = 100_000) -> None:
        self.max_landmarks = max_landmarks
        self._maps: OrderedDict[str, dict[int, tuple[bytes, str, str]]] = OrderedDict()
        self._n = 0
        self.formatted = 0  # landmarks whose ellipse and strings were computed (not taken from the cache)

    def strings(self, key: str, ids: list[int], means: NDArray[np.float64],
                covs: NDArray[np.float64]) -> tuple[list[str], list[str]]:
        """The sphere and ellipse strings of landmarks ``ids`` (distinct) with ``means`` (L, 2) and ``covs``
        (L, 2, 2); ValueError (nothing cached changes) when a changed landmark's numbers are not finite."""
        old = self._maps.get(key) or {}
        inputs = np.column_stack((means, covs.reshape(-1, 4)))
        keys = [row.tobytes() for row in inputs]
        todo = [k for k, (i, b) in enumerate(zip(ids, keys)) if (hit := old.get(i)) is None or hit[0] != b]
        new: dict[int, tuple[bytes, str, str]] = {}
        if todo:
            sp, li = _landmark_strings(landmark_rows(means[todo], covs[todo]))
            for k, s_, l_ in zip(todo, sp, li):
                new[ids[k]] = (keys[k], s_, l_)
            self.formatted += len(todo)
        spheres, lines = [], []
        for i in ids:
            hit = new.get(i) or old[i]
            new[i] = hit
            spheres.append(hit[1])
            lines.append(hit[2])
        if self._maps.pop(key, None) is not None:
            self._n -= len(old)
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
    a cache None formats its view whole (:func:`service.foxglove.scene_update_json`,
    :func:`service.foxglove.poses_in_frame_json`)."""
    m = MapEstimate.from_json(data)
    ids = np.asarray([lm.id for lm in m.landmarks], dtype=np.int64)
    means = np.asarray([(lm.x, lm.y) for lm in m.landmarks], dtype=np.float64).reshape(-1, 2)
    covs = np.asarray([lm.covariance for lm in m.landmarks], dtype=np.float64).reshape(-1, 2, 2)
    if landmarks is None or len(set(ids.tolist())) != len(ids):  # ids repeat: no cache by id
        out = [("/slam/landmarks", foxglove.scene_update_json(stamp, ids, means, covs))]
    else:
        spheres, lines = landmarks.strings(m.robot_id, ids.tolist(), means, covs)
        out = [("/slam/landmarks", foxglove.scene_update_json_from(stamp, ids, spheres, lines))]
    if path is not None:
        out.append(("/slam/path", path_view(stamp, m.robot_id, path, paths)))
    return out


def path_view(stamp: int, robot_id: str, path: bytes, paths: PathCache | None = _PATHS) -> bytes:
    """The Foxglove ``/slam/path`` of robot ``robot_id``'s path (``path``: (P, 3) float64 bytes), as
    :func:`map_views` writes it with a map; non-finite poses raise ValueError."""
    poses = np.frombuffer(path, dtype=np.float64).reshape(-1, 3)
    if not np.isfinite(poses).all():
        raise ValueError(f"path of robot {robot_id}: expected finite poses")
    if paths is None:
        return foxglove.poses_in_frame_json(stamp, poses)
    return foxglove.poses_in_frame_json_from(stamp, paths.strings(robot_id, poses))
