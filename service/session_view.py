"""What a session's readers see: the snapshot its worker publishes (copy-on-write under a short lock).

:class:`~service.session.RobotSession` never lets a reader (REST, the ``.../state`` queryable)
wait for its worker: :meth:`status`, :meth:`pose`, :meth:`map` and :meth:`trajectory` are built
from the last :class:`SessionView` publication. The worker replaces whole objects, never
mutates a published one, and holds :attr:`SessionView.lock` only to swap references (and to
halve the mean-pose history); readers hold it only to take references. How old a read can be
(docs/design.md, "Service internals"):

- pose: the last update (the worker publishes the pose JSON after every update);
- status counters: the end of the last batch the worker processed (at most 64 inputs);
- map, best path and N_eff: the last map publication (the map kept as its JSON, parsed on the first read) (every ``map_period_s`` of wall time while
  inputs are processed, and once the worker has been idle for ``min(map_period_s, 0.1 s)``);
- the mean-pose history of the trajectory: the last update.
"""

from __future__ import annotations

import threading
from array import array
from dataclasses import dataclass, field
from typing import Any

import msgspec
import numpy as np

from estimators.base import Estimate

from .messages import LandmarkEstimate, MapEstimate, PoseEstimate, Trajectory
from .messages_base import MAX_LANDMARKS_IN_MAP
from .tracking import NisSummary

__all__ = ["Counters", "SessionView", "build_map", "map_json", "path_stamps"]


@dataclass(slots=True)
class Counters:
    """The worker's counters and stream stamps at the end of one batch (never mutated once published)."""

    update_index: int = 0
    controls: int = 0
    epochs: int = 0
    truth: int = 0
    truth_maps: int = 0
    dt_capped: int = 0
    obs_before_control: int = 0
    diverged: int = 0
    buffered: int = 0  #: entries in the reorder buffer
    dropped: dict[str, int] = field(default_factory=dict)
    late: dict[str, int] = field(default_factory=dict)
    gaps: dict[str, int] = field(default_factory=dict)
    rejected: dict[str, int] = field(default_factory=dict)  #: rejections by the worker's stream checks
    last_control_stamp_seen: int | None = None
    last_obs_stamp_seen: int | None = None
    last_truth_stamp: int | None = None
    last_processed_stamp: int | None = None
    last_control_seq: int | None = None
    last_obs_seq: int | None = None
    jump_stamp: int | None = None
    nis: NisSummary = NisSummary(None, None, 0, 0)
    nonfinite: bool = False
    last_cap_wall: float | None = None
    last_processed_wall: float | None = None
    internal_errors: int = 0  #: failures of outputs (pose, map, taps) that never undid an update


def path_stamps(est: Estimate, update_stamps: array, start: int) -> np.ndarray:
    """The stamp of each epoch of ``est.path`` (int64, a new array): ``update_stamps`` holds the stamps of the
    epochs from index ``start`` on (0 for an epoch it no longer holds). The caller owns ``update_stamps`` (the
    worker: nothing appends to it meanwhile); it is read in place, not copied."""
    idx = np.asarray(est.path_stamps_index, dtype=np.int64).reshape(-1) - start
    out = np.zeros(len(idx), dtype=np.int64)
    n = len(update_stamps)
    if n:
        us = np.frombuffer(update_stamps, dtype=np.int64)  # a view: the array cannot grow while it lives
        try:
            ok = (idx >= 0) & (idx < n)
            out[ok] = us[idx[ok]]
        finally:
            del us  # released before the worker appends again
    return out


def build_map(robot_id: str, est: Estimate, stamp_ns: int, update_index: int) -> MapEstimate:
    """The :class:`MapEstimate` of one estimate (its landmarks are the best particle's map)."""
    covs = np.asarray(est.landmark_covs, dtype=np.float64).reshape(-1, 4).tolist()
    lms = np.asarray(est.landmarks, dtype=np.float64).reshape(-1, 2).tolist()
    ids = np.asarray(est.landmark_ids).reshape(-1).tolist()
    return MapEstimate(
        robot_id=robot_id,
        stamp_ns=stamp_ns,
        update_index=update_index,
        x=float(est.pose[0]),
        y=float(est.pose[1]),
        theta=float(est.pose[2]),
        covariance=[float(v) for v in np.asarray(est.pose_cov).reshape(9)],
        n_eff=float(max(0.0, est.n_eff)),
        particles=int(est.particles),
        landmarks=[LandmarkEstimate(id=int(i), x=mx, y=my, covariance=c) for i, (mx, my), c in zip(ids, lms, covs)],
    )


_encode = msgspec.json.Encoder().encode


def map_json(robot_id: str, est: Estimate, stamp_ns: int, update_index: int) -> bytes:
    """The JSON of ``build_map(robot_id, est, stamp_ns, update_index)`` in one pass from the arrays, without the
    model: a dict of the :class:`MapEstimate` fields in its order encoded by msgspec (about 4x cheaper than the
    model's validation and ``to_json``; floats in shortest round-trip form, as pydantic writes them), for the
    recording and ``.../map``; readers parse it once (:meth:`SessionView.map_model`). The caller checked the
    estimate finite. Tests check it parses to :func:`build_map`'s model (tests/test_session_checkpoint.py)."""
    ids = np.asarray(est.landmark_ids).reshape(-1).tolist()
    if len(ids) > MAX_LANDMARKS_IN_MAP:
        raise ValueError(f"map of robot {robot_id}: expected at most {MAX_LANDMARKS_IN_MAP} landmarks, got {len(ids)}")
    lms = np.asarray(est.landmarks, dtype=np.float64).reshape(-1, 2).tolist()
    covs = np.asarray(est.landmark_covs, dtype=np.float64).reshape(-1, 4).tolist()
    x, y, th = np.asarray(est.pose, dtype=np.float64).reshape(3).tolist()
    return _encode({
        "robot_id": robot_id, "stamp_ns": int(stamp_ns), "update_index": int(update_index), "x": x, "y": y, "theta": th,
        "covariance": np.asarray(est.pose_cov, dtype=np.float64).reshape(9).tolist(),
        "n_eff": float(max(0.0, est.n_eff)), "particles": int(est.particles),
        "landmarks": [{"id": i, "x": m[0], "y": m[1], "covariance": c} for i, m, c in zip(ids, lms, covs)],
    })


class SessionView:
    """The published snapshot of one session (see the module docstring)."""

    def __init__(self, robot_id: str, mean_history_max: int) -> None:
        self.robot_id = robot_id
        self.lock = threading.Lock()
        self.counters = Counters()
        # the pose after every update: the JSON bytes (what is published on Zenoh), parsed on read
        self.pose_json: bytes | None = None
        self._pose_cache: tuple[bytes, PoseEstimate] | None = None
        # at map publication: the map's JSON (what is recorded and put on Zenoh), parsed on read
        self.map_json: bytes | None = None
        self._map_cache: tuple[bytes, MapEstimate] | None = None
        self.map_index = -1
        self.n_eff: float | None = None
        self._path: np.ndarray = np.zeros((0, 3))
        self._path_stamps: np.ndarray = np.zeros(0, dtype=np.int64)  # made a list on read
        # the causal mean pose after every update (appended by the worker without the lock:
        # appends are atomic; halving happens under the lock, and readers cut to the shortest)
        self.hist_t = array("q")
        self.hist_x = array("d")
        self.hist_y = array("d")
        self.hist_th = array("d")
        self.hist_truncated = False
        self.hist_max = mean_history_max

    # -- worker side
    def append_mean(self, stamp: int, x: float, y: float, th: float) -> None:
        hist_t = self.hist_t
        if len(hist_t) >= self.hist_max:
            with self.lock:
                half = len(hist_t) // 2
                for arr in (hist_t, self.hist_x, self.hist_y, self.hist_th):
                    del arr[:half]
                self.hist_truncated = True
        hist_t.append(stamp)
        self.hist_x.append(x)
        self.hist_y.append(y)
        self.hist_th.append(th)

    def append_means(self, stamps: list[int], xs: list[float], ys: list[float], ths: list[float]) -> None:
        """:meth:`append_mean` of each pose of a run, in order (the in-order lane: service/session_lane.py)."""
        hist_t = self.hist_t
        if len(hist_t) + len(stamps) > self.hist_max:
            for s, x, y, t in zip(stamps, xs, ys, ths):
                self.append_mean(s, x, y, t)
            return
        hist_t.extend(stamps)
        self.hist_x.extend(xs)
        self.hist_y.extend(ys)
        self.hist_th.extend(ths)

    def publish_map(self, data: bytes, update_index: int, est: Estimate, stamps: np.ndarray) -> None:
        """The map of ``est`` at ``update_index`` (``data``: its :func:`map_json`), with its path, the path's
        stamps (:func:`path_stamps`: never mutated once published) and N_eff."""
        path = np.asarray(est.path, dtype=np.float64).reshape(-1, 3)  # a fresh array per estimate
        n_eff = float(max(0.0, est.n_eff))
        with self.lock:
            self.map_json, self.map_index, self.n_eff = data, update_index, n_eff
            self._path, self._path_stamps = path, stamps

    # -- readers
    def pose(self) -> PoseEstimate | None:
        data = self.pose_json
        if data is None:
            return None
        cache = self._pose_cache
        if cache is None or cache[0] is not data:
            cache = (data, PoseEstimate.model_validate_json(data))
            self._pose_cache = cache  # one reference swap: a racing reader parses the same bytes
        return cache[1]

    def trajectory(self) -> Trajectory:
        with self.lock:
            path, stamps = self._path, self._path_stamps
            t, x, y, th = self.hist_t.tolist(), self.hist_x.tolist(), self.hist_y.tolist(), self.hist_th.tolist()
            truncated = self.hist_truncated
        n = min(len(t), len(x), len(y), len(th))
        return Trajectory(
            robot_id=self.robot_id,
            path_stamps_ns=stamps.tolist(),
            path=[tuple(p) for p in path.tolist()],
            mean_stamps_ns=t[:n],
            mean=list(zip(x[:n], y[:n], th[:n])),
            mean_truncated=truncated,
        )

    def snapshot_map(self) -> tuple[MapEstimate | None, Any]:
        """The last published map (parsed from its JSON once per publication) and its N_eff."""
        with self.lock:
            data, n_eff = self.map_json, self.n_eff
        return (None if data is None else self.map_model(data)), n_eff

    def map_model(self, data: bytes) -> MapEstimate:
        """The :class:`MapEstimate` of a published map's JSON, parsed (and so validated) once per publication."""
        cache = self._map_cache
        if cache is None or cache[0] is not data:
            cache = (data, MapEstimate.model_validate_json(data))
            self._map_cache = cache  # one reference swap: a racing reader parses the same bytes
        return cache[1]
