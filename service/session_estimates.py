"""The estimate side of a session's worker: the fresh estimate, the readers' map, checkpoints and restore.

:class:`SessionEstimates` is a base of :class:`~service.session_worker.SessionWorker` (split from
it by job): :meth:`~SessionEstimates._refresh_map` brings the readers' map and path up to date
(checked finite; a checkpoint of the estimator when due) and, when publishing, records the map
and puts it on Zenoh and on the live Foxglove sink; :meth:`~SessionEstimates._diverge` restores
the checkpoint (or the initial or reset pose) when the state went non-finite
(docs/design.md, "Service internals"). Worker thread only, under the session lock.
"""

from __future__ import annotations

import itertools
import logging
import math
import threading
import time
from array import array
from typing import Any

import numpy as np

from . import session_checkpoint
from .session_view import map_json, path_stamps

__all__ = ["SessionEstimates", "CheckpointBudget", "CHECKPOINTS"]

log = logging.getLogger("service.session")

_CHECKPOINT_SHARE = 50.0  # checkpoints at most every 50x their cost: <= 2 % of the worker's time


class CheckpointBudget:
    """The checkpoints of every session of a process together take at most ``share`` of one core's
    wall time: a session's own period (``checkpoint_period_s``, and 50x its cost) bounds only its
    own share, and a fleet of sessions on one interpreter would otherwise spend ``sessions x`` that
    (the checkpoint copies the path history, so its cost grows with the run; docs/live-performance.md,
    "Long runs"). Each session reports its last checkpoint's cost and waits the fleet's period, the
    sum of every live session's last cost over ``share``: the same for all (no session starves).
    Thread-safe."""

    def __init__(self, share: float = 0.02) -> None:
        if not 0 < share <= 1:
            raise ValueError(f"CheckpointBudget: expected 0 < share <= 1, got {share}")
        self.share = share
        self._costs: dict[int, float] = {}
        self._total = 0.0
        self._keys = itertools.count()
        self._lock = threading.Lock()

    def key(self) -> int:
        """A new session's key (:meth:`forget` it when the session ends)."""
        return next(self._keys)

    def period(self, key: int, cost_s: float) -> float:
        """Session ``key``'s checkpoint took ``cost_s`` seconds: the seconds until its next one."""
        with self._lock:
            self._total += max(0.0, cost_s) - self._costs.get(key, 0.0)
            self._costs[key] = max(0.0, cost_s)
            self._total = max(0.0, self._total)
            return self._total / self.share

    def forget(self, key: int) -> None:
        with self._lock:
            self._total = max(0.0, self._total - self._costs.pop(key, 0.0))

    @property
    def sessions(self) -> int:
        return len(self._costs)


#: the process's checkpoint budget, shared by every session
CHECKPOINTS = CheckpointBudget()


def _finite_estimate(est: Any) -> bool:
    isfinite = np.isfinite
    for a in (est.pose, est.pose_cov, est.landmarks, est.landmark_covs, est.path):
        if not isfinite(np.asarray(a, dtype=np.float64)).all():  # the method: np.all's dispatch cost ~1.5 us an array
            return False
    return math.isfinite(float(est.n_eff))


class SessionEstimates:
    """Estimate, map and restore of :class:`~service.session.RobotSession` (see the module docstring)."""

    robot_id: str
    _est: Any

    # ------------------------------------------------------------------ estimate, map, restore
    def _fresh_estimate(self) -> Any:
        cache = self._est_cache
        if cache is not None and cache[0] == self._update_index:
            return cache[1]
        est = self._est.estimate()
        self._est_cache = (self._update_index, est)
        cov = np.asarray(est.pose_cov, dtype=np.float64).reshape(9)
        if np.all(np.isfinite(cov)):
            stamp = self._last_pose_stamp if self._last_pose_stamp is not None else self.config.start_stamp_ns
            self._cov_json = "[" + ",".join(repr(v) for v in cov.tolist()) + "]"
            self._cov_stamp_json = str(stamp)
        return est

    def _refresh_map(self, publish: bool, final: bool = False) -> None:
        """Bring the readers' map and path up to date (checked finite; a checkpoint when due);
        with ``publish`` also put the map on Zenoh and record it, with its path when the path is due
        (:meth:`_path_due`; always when ``final``). Worker only, under the lock."""
        ui = self._update_index
        try:
            cache = self._map_cache
            if cache is None or cache[0] != ui:
                est = self._fresh_estimate()
                if not _finite_estimate(est):
                    self._diverge("the estimate at map publication")
                    return
                self._restores = 0
                stamp = self._last_pose_stamp if self._last_pose_stamp is not None else self.config.start_stamp_ns
                data = map_json(self.robot_id, est, stamp, ui)  # the map in one pass: recorded, put, parsed by readers
                self._view.publish_map(data, ui, est, path_stamps(est, self._update_stamps, self._update_stamps_start))
                cache = self._map_cache = (ui, data, est, stamp)
                now = time.monotonic()
                if now >= self._next_checkpoint and ui > 0:
                    self._checkpoint = session_checkpoint.take(self._est)
                    self._ck_epochs = self._update_stamps_start + len(self._update_stamps)
                    cost = time.monotonic() - now  # ~0.07 ms at M=100 early, ~1 ms after 1,000 epochs (the path history)
                    fleet = CHECKPOINTS.period(self._ck_key, cost)
                    self._next_checkpoint = now + max(self.options.checkpoint_period_s, _CHECKPOINT_SHARE * cost, fleet)
            self._map_index = ui
            if publish:
                self._pub_map_index = ui
                _, data, est, stamp = cache
                path = np.asarray(est.path, dtype=np.float64)
                rec, taps = self._recorder, self._taps
                if rec is not None and not rec.closed:
                    with_path = final or self._path_due(len(path))
                    # the recorder needs the JSON and its stamp, not the model
                    rec.write_map_json(stamp, data, path if with_path else None)
                    if with_path:
                        self._pub_path_index = ui
                else:  # nothing records a path
                    self._pub_path_index = ui
                if taps:
                    self._tap("write_map", self._view.map_model(data), path, data=data)  # parsed once, shared with readers
                pub = self._pub_map
                if pub is not None:
                    try:
                        pub.put(data)
                    except Exception:  # noqa: BLE001
                        self._rlog.warning(f"publish:{self.robot_id}", "robot %s: map publication failed", self.robot_id)
        except Exception:  # noqa: BLE001 - readers keep the previous map; not retried before the next update
            self._internal_errors += 1
            self._map_index = self._pub_map_index = ui
            self._rlog.warning(f"map:{self.robot_id}", "robot %s: map publication failed", self.robot_id)
            log.debug("map publication failed", exc_info=True)

    def _path_due(self, poses: int) -> bool:
        """Whether a map recorded now carries its path (``poses`` of it): at most
        ``path_poses_per_s`` path poses a second are recorded (amortised: after a path of P poses the
        next waits P / path_poses_per_s seconds of wall time), so a long session's ``/slam/path``
        costs the writer a bounded rate, not one growing with the run (docs/recording.md)."""
        if self.options.path_poses_per_s > 0 and time.monotonic() < self._next_path:
            return False
        self._path_recorded(poses)
        return True

    def _path_recorded(self, poses: int) -> None:
        """A path of ``poses`` poses was recorded now: the next waits ``poses / path_poses_per_s`` s."""
        rate = self.options.path_poses_per_s
        self._next_path = time.monotonic() + (poses / rate if rate > 0 else 0.0)

    def _record_path(self) -> None:
        """Record the path of the last recorded map, which went without it (at the end of the stream
        or when the worker is idle). Worker only, under the lock."""
        cache, rec = self._map_cache, self._recorder
        if cache is None or cache[0] != self._pub_map_index or rec is None or rec.closed:
            self._pub_path_index = self._pub_map_index  # nothing to record it from (or to): not retried
            return
        ui, _data, est, stamp = cache
        try:
            rec.write_path(stamp, self.robot_id, np.asarray(est.path, dtype=np.float64))
            self._pub_path_index = ui
            self._path_recorded(len(est.path))
        except Exception:  # noqa: BLE001 - the recording keeps its earlier path
            self._internal_errors += 1
            self._pub_path_index = ui
            self._rlog.warning(f"path:{self.robot_id}", "robot %s: path recording failed", self.robot_id)

    def _diverge(self, where: str) -> None:
        """The state went non-finite: restore the checkpoint (or the initial/reset pose), count, tell."""
        self._diverged += 1
        if self._checkpoint is not None and self._restores < 2:
            self._est = self._checkpoint.restore()
            source = "checkpoint"
            keep = self._ck_epochs - self._update_stamps_start
            if keep >= 0:
                del self._update_stamps[keep:]
            else:
                self._update_stamps, self._update_stamps_start = array("q"), self._ck_epochs
        else:  # no checkpoint yet, or restoring it did not help: the initial (or reset) pose
            self._checkpoint = None
            pose = self._reset_pose
            self._est.reset(None if pose is None else np.asarray(pose, dtype=np.float64))
            self._update_stamps, self._update_stamps_start = array("q"), 0
            source = "initial pose" if pose is None else "reset pose"
        self._restores += 1
        self._update_index += 1
        self._est_cache = self._map_cache = None
        text = f"robot {self.robot_id}: {where} is not finite; restored the {source}"
        log.warning("%s (diverged %d times)", text, self._diverged)
        if self._events is not None:
            self._events.emit(
                self.robot_id, "diverged", text, reason="non_finite", restored_from=source, diverged=self._diverged
            )
