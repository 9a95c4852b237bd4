"""Shared pieces of the real-data evaluation (``sofastslam real-data``, docs/results/real-data.md).

The GTSAM reference over a log (:func:`_smoother`: Levenberg-Marquardt from several starts,
``reference.smoother.smooth_multistart``), a filter against it (:func:`_vs_smoother`), maps against
a reference map (:func:`_map_vs`), timing, the run's environment and the JSON writer. Used by
:mod:`clients.real_data` (MRCLAM Dataset 1) and :mod:`clients.real_data_victoria` (Victoria Park,
GTSAM's graph).
"""

from __future__ import annotations

import json
import logging
import math
import os
import platform
import subprocess
import time
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from estimators.runner import RunResult
from estimators.sequence import Sequence
from reference import metrics as M
from reference.smoother import SmootherResult

__all__ = ["HUBER_K", "default_datasets", "json_ready", "write_json"]

log = logging.getLogger(__name__)

HUBER_K = 1.345

Array = NDArray[np.float64]


def default_datasets() -> Path:
    """``../shared/datasets`` next to the repository (``SOFASTSLAM_DATASETS`` overrides)."""
    env = os.environ.get("SOFASTSLAM_DATASETS")
    if env:
        return Path(env)
    return Path(__file__).resolve().parents[2] / "shared" / "datasets"


def _f(x: Any, nd: int = 4) -> float | None:
    try:
        v = float(x)
    except (TypeError, ValueError):
        return None
    return round(v, nd) if math.isfinite(v) else None


def _path_rmse(run: RunResult, sm: SmootherResult, n_epochs: int) -> float | None:
    """Best particle's path against the smoother's epoch keyframes (``scoring.build_report``'s definition)."""
    fin = run.final
    if fin.path.shape[0] == 0:
        return None
    ok = (fin.path_stamps_index >= 0) & (fin.path_stamps_index < n_epochs)
    return M.position_rmse(fin.path[ok], sm.poses[sm.epoch_keyframe[fin.path_stamps_index[ok]]])


def _map_vs(ids: NDArray[np.int64], xy: Array, ref_ids: NDArray[np.int64], ref_xy: Array) -> dict[str, Any]:
    raw = M.landmark_errors(ids, xy, ref_ids, ref_xy)
    out: dict[str, Any] = {"matched": int(raw.ids.size), "rmse_m": _f(raw.rmse) if raw.ids.size else None}
    if raw.ids.size >= 2:
        al = M.landmark_errors(ids, xy, ref_ids, ref_xy, align=True)
        out.update(aligned_rmse_m=_f(al.rmse), aligned_max_m=_f(np.max(al.errors)))
    return out


def _vs_smoother(run: RunResult, sm: SmootherResult, seq: Sequence) -> dict[str, Any]:
    fin = run.final
    d = M.pose_errors(fin.pose, sm.poses[-1])
    aligned = None
    if fin.path.shape[0] >= 2:
        ok = (fin.path_stamps_index >= 0) & (fin.path_stamps_index < seq.n_epochs)
        ref = sm.poses[sm.epoch_keyframe[fin.path_stamps_index[ok]]]
        aligned = M.ate(fin.path[ok], ref, align=True).rmse
    return {
        "path_rmse_m": _f(_path_rmse(run, sm, seq.n_epochs)),
        "path_aligned_rmse_m": _f(aligned),
        "final_position_difference_m": _f(math.hypot(d[0], d[1])),
        "final_heading_difference_rad": _f(abs(d[2])),
        "map": _map_vs(fin.landmark_ids, fin.landmarks, sm.landmark_ids, sm.landmarks),
    }


def _timing(run: RunResult, seq: Sequence) -> dict[str, Any]:
    dur = seq.duration_s()
    return {
        "wall_time_s": _f(run.wall_time_s, 2),
        "compile_time_s": _f(run.compile_time_s, 2),
        "log_duration_s": _f(dur, 1),
        "real_time_factor": _f(dur / run.wall_time_s, 1) if run.wall_time_s > 0 else None,
    }


def _densify(seq: Sequence, kf_control_index: NDArray[np.int64], kf_poses: Array) -> Array:
    """Pose after every number of controls (N + 1, 3): keyframe pose composed with the dead-reckoned motion since it."""
    from reference import se2
    from reference.keyframes import control_increments, dead_reckoning

    dr = dead_reckoning(seq.initial_pose, control_increments(seq))
    c = np.arange(seq.n_controls + 1)
    k = np.clip(np.searchsorted(kf_control_index, c, side="right") - 1, 0, kf_control_index.size - 1)
    return se2.compose(kf_poses[k], se2.between(dr[kf_control_index[k]], dr[c]))


def _smoother(
    seq: Sequence, association: NDArray[np.int64] | None = None, runs: dict[str, RunResult] | None = None
) -> tuple[SmootherResult, dict[str, Any]]:
    """The reference: Levenberg-Marquardt (Huber) from several starts, the lowest final error kept
    (``reference.smoother.smooth_multistart``, as ``sofastslam score`` does).

    Starts: dead reckoning, the causal iSAM2 pass's estimate
    (keyframe poses densified with the dead-reckoned motion, its final landmarks), and each given
    filter run's weighted-mean path and map. Batch LM from dead reckoning alone gets caught in local
    minima on these long runs (GTSAM's victoria_park.txt: error 1.7e5 from dead reckoning against
    2.3e3 from the iSAM2 start).
    """
    from reference.smoother import Start, causal_reference, smooth_multistart

    isam_wall: list[float] = []

    def isam2_start() -> Start:
        t0 = time.perf_counter()
        ca = causal_reference(seq, association=association, huber_k=HUBER_K, pose_covs=False)
        init = _densify(seq, ca.keyframe_control_index, ca.poses)
        isam_wall.append(time.perf_counter() - t0)
        return Start(init, (ca.landmark_ids, ca.landmarks))

    starts: dict[str, Any] = {"dead reckoning": Start(), "iSAM2 pass": isam2_start}
    for name, run in (runs or {}).items():
        starts[f"filter {name}"] = Start(run.mean_poses, (run.final.landmark_ids, run.final.landmarks))
    ms = smooth_multistart(seq, starts, association=association, huber_k=HUBER_K, pose_cov_count=0, max_iterations=200)
    tried: dict[str, Any] = {}
    for name, o in ms.starts.items():
        if o.error is not None:
            tried[name] = {"error": o.error}
        else:
            tried[name] = {"final_error": _f(o.final_error, 2), "iterations": o.iterations, "wall_time_s": _f(o.wall_time_s, 2)}
    if isam_wall:
        tried["iSAM2 pass"]["isam2_wall_time_s"] = _f(isam_wall[0], 2)
    return ms.result, {"start": ms.start_used, "starts": tried}



def _environment() -> dict[str, Any]:
    try:
        commit = subprocess.run(["git", "rev-parse", "--short", "HEAD"], capture_output=True, text=True, timeout=5).stdout.strip()
    except (OSError, subprocess.SubprocessError):
        commit = ""
    try:
        load = os.getloadavg()[0]
    except OSError:
        load = float("nan")
    cpu = platform.processor() or platform.machine()
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                cpu = line.split(":", 1)[1].strip()
                break
    except OSError:
        pass
    return {
        "commit": commit,
        "cpu": cpu,
        "cpus": os.cpu_count(),
        "load_average_1min_at_start": _f(load, 2),
        "python": platform.python_version(),
        "date_utc": time.strftime("%Y-%m-%d %H:%M UTC", time.gmtime()),
    }


def json_ready(res: dict[str, Any]) -> dict[str, Any]:
    """A copy without the ``_plots`` entries."""

    def strip(x: Any) -> Any:
        if isinstance(x, dict):
            return {str(k): strip(v) for k, v in x.items() if not str(k).startswith("_")}
        if isinstance(x, list):
            return [strip(v) for v in x]
        return x

    return strip(res)


def write_json(res: dict[str, Any], path: Path) -> None:
    path.write_text(json.dumps(json_ready(res), indent=2, sort_keys=True) + "\n")


