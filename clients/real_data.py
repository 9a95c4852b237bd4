"""The real-data evaluation behind ``docs/results/real-data.md`` (``sofastslam real-data``).

For each estimator (SOFastSLAM and FastSLAM 2.0 by default, M = 100, one seed):

- UTIAS MRCLAM Dataset 1, robots 1-5 (known association): the filter's map against the Vicon
  landmarks (SE(2)-aligned on the matched landmarks, since Dataset 1 has no robot truth and each run
  starts at (0, 0, 0)); filter against the GTSAM batch smoother (Huber k = 1.345) over the same log:
  path RMSE of the best particle's path against the smoother's keyframes (as ``sofastslam score``'s
  ``filter_vs_reference.path_rmse_m``), map RMSE by id (as is and SE(2)-aligned), final pose
  difference; wall time and real-time factor.
- Victoria Park (unknown association): landmarks mapped, the weighted-mean trajectory against the
  valid GPS fixes (in the GPS frame the importer puts the run in, and SE(2)-aligned), the smoother
  over the filter's own association (rebuilt from its best particle, as ``sofastslam score`` does),
  wall time and real-time factor.
- GTSAM's ``victoria_park.txt`` graph (known ids): the smoother (ours, from the imported log, and
  GTSAM's own ``load2D`` graph optimised directly) against the filters.

Everything is computed from the datasets on each run; nothing is cached or typed in.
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
from service.scoring import filter_association, run_filter

from .importers import import_gtsam_graph, import_mrclam, import_victoria
from .importers.common import ImportResult

__all__ = ["HUBER_K", "default_datasets", "evaluate", "json_ready", "write_json"]

log = logging.getLogger(__name__)

HUBER_K = 1.345
#: Victoria Park estimates are paired with GPS fixes at the nearest control (40 Hz) within this.
GPS_PAIR_NS = 25_000_000
MRCLAM_SWAP = ((11, 17),)
#: The filters on GTSAM's graph are also run with the odometry sigmas scaled by this.
ODOMETRY_INFLATION = 5.0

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


# ---------------------------------------------------------------------------------------------
# MRCLAM


def evaluate_mrclam(root: Path, robots: list[int], estimators: list[str], particles: int, seed: int) -> dict[str, Any]:
    out: dict[str, Any] = {"robots": {}}
    for robot in robots:
        imp = import_mrclam(root, robot, swap_truth=MRCLAM_SWAP)
        seq = imp.sequence
        files_truth = import_mrclam(root, robot).sequence.true_landmarks  # the files' mapping, for the raw number
        runs = {est: run_filter(seq, est, particles, seed) for est in estimators}
        t0 = time.perf_counter()
        sm, starts = _smoother(seq, runs=runs)
        sm_wall = time.perf_counter() - t0
        rec: dict[str, Any] = {
            "controls": seq.n_controls,
            "epochs": seq.n_epochs,
            "observations": seq.n_observations,
            "landmarks_seen": int(np.unique(seq.obs_ids).size),
            "skipped": dict(imp.skipped),
            "duration_s": _f(seq.duration_s(), 1),
            "smoother": {
                "wall_time_s": _f(sm_wall, 2),
                "iterations": sm.iterations,
                **starts,
                "vs_vicon": _map_vs(sm.landmark_ids, sm.landmarks, seq.true_landmark_ids, seq.true_landmarks),
                "vs_vicon_files_mapping": _map_vs(sm.landmark_ids, sm.landmarks, seq.true_landmark_ids, files_truth),
            },
            "filters": {},
        }
        swap_errors = M.landmark_errors(sm.landmark_ids, sm.landmarks, seq.true_landmark_ids, files_truth, align=True)
        rec["smoother"]["files_mapping_errors_m"] = {
            int(i): _f(e, 3) for i, e in zip(swap_errors.ids, swap_errors.errors) if int(i) in (11, 17)
        }
        plot: dict[str, Any] = {"smoother": sm, "seq": seq, "runs": {}}
        for est, run in runs.items():
            fin = run.final
            rec["filters"][est] = {
                "vs_vicon": _map_vs(fin.landmark_ids, fin.landmarks, seq.true_landmark_ids, seq.true_landmarks),
                "vs_vicon_files_mapping": _map_vs(fin.landmark_ids, fin.landmarks, seq.true_landmark_ids, files_truth),
                "vs_smoother": _vs_smoother(run, sm, seq),
                "timing": _timing(run, seq),
                "n_eff_final": _f(fin.n_eff, 1),
            }
            plot["runs"][est] = run
            log.info("mrclam robot %d %s: %s", robot, est, rec["filters"][est])
        out["robots"][robot] = rec
        out.setdefault("_plots", {})[robot] = plot
    return out


# ---------------------------------------------------------------------------------------------
# Victoria Park


def _gps_errors(seq: Sequence, control_poses: Array) -> dict[str, Any]:
    """``control_poses[i]``: the pose after control i; paired with each GPS fix at the nearest control."""
    ts, tp = seq.truth_stamps_ns, seq.truth_poses
    assert ts is not None and tp is not None
    ia, ib = M.associate_nearest(ts, seq.control_stamps_ns, GPS_PAIR_NS)
    est = control_poses[ib]
    ref = np.column_stack([tp[ia, :2], np.zeros(ia.size)])
    raw = np.hypot(*(est[:, :2] - ref[:, :2]).T)
    al = M.ate(est, ref, align=True)
    return {
        "fixes": int(ia.size),
        "rmse_m": _f(np.sqrt(np.mean(raw**2)), 3),
        "median_m": _f(np.median(raw), 3),
        "max_m": _f(np.max(raw), 3),
        "aligned_rmse_m": _f(al.rmse, 3),
        "aligned_rotation_deg": _f(math.degrees(al.transform.theta), 2),
    }


def evaluate_victoria(root: Path, estimators: list[str], particles: int, seed: int) -> dict[str, Any]:
    imp = import_victoria(root)
    seq = imp.sequence
    dr = _dead_reckoning(seq)
    out: dict[str, Any] = {
        "controls": seq.n_controls,
        "epochs": seq.n_epochs,
        "observations": seq.n_observations,
        "gps_fixes": int(seq.truth_stamps_ns.shape[0]) if seq.truth_stamps_ns is not None else 0,
        "duration_s": _f(seq.duration_s(), 1),
        "notes": imp.notes,
        "dead_reckoning_vs_gps": _gps_errors(seq, dr[1:]),
        "filters": {},
    }
    plot: dict[str, Any] = {"seq": seq, "dr": dr, "runs": {}}
    for est in estimators:
        run = run_filter(seq, est, particles, seed)
        fin = run.final
        rec: dict[str, Any] = {
            "landmarks_mapped": int(fin.landmark_ids.size),
            "vs_gps": _gps_errors(seq, run.mean_poses),
            "timing": _timing(run, seq),
            "n_eff_final": _f(fin.n_eff, 1),
        }
        assoc = filter_association(seq, run)
        t0 = time.perf_counter()
        try:
            sm, starts = _smoother(seq, assoc, runs={est: run})
            rec["smoother"] = {
                "wall_time_s": _f(time.perf_counter() - t0, 2),
                **starts,
                "landmarks": int(sm.landmark_ids.size),
                "observations_associated": int(np.sum(assoc >= 0)) if assoc is not None else None,
                "vs_gps": _gps_errors(seq, sm.control_poses[1:]),
            }
            rec["vs_smoother"] = _vs_smoother(run, sm, seq)
            plot["runs"][est] = (run, sm)
        except Exception as exc:  # noqa: BLE001 - report a failed reference instead of losing the run
            log.warning("victoria %s: smoother failed: %s", est, exc)
            rec["smoother"] = {"error": str(exc)}
            plot["runs"][est] = (run, None)
        out["filters"][est] = rec
        log.info("victoria %s: %s", est, rec)
    out["_plots"] = plot
    return out


def _dead_reckoning(seq: Sequence) -> Array:
    from reference.keyframes import control_increments, dead_reckoning

    return dead_reckoning(seq.initial_pose, control_increments(seq))


# ---------------------------------------------------------------------------------------------
# GTSAM graph


def _gtsam_load2d(
    path: Path, pose_ids: list[int], start_poses: Array, sm: SmootherResult
) -> tuple[Array, dict[int, Array], float, float]:
    """GTSAM's own reading of the file (``load2D``, its factors and noise), optimised by LM with a prior
    on the first pose, from ``start_poses`` (one per chain pose) and the smoother's landmarks."""
    import gtsam

    t0 = time.perf_counter()
    graph, loaded = gtsam.load2D(str(path))
    graph.add(gtsam.PriorFactorPose2(pose_ids[0], loaded.atPose2(pose_ids[0]), gtsam.noiseModel.Isotropic.Sigma(3, 1e-4)))
    ours = {int(i): p for i, p in zip(sm.landmark_ids, sm.landmarks)}
    initial = gtsam.Values()
    for pid, p in zip(pose_ids, start_poses):
        initial.insert(pid, gtsam.Pose2(*p))
    for key in loaded.keys():
        if not initial.exists(key):
            sym = gtsam.Symbol(key)
            idx = int(sym.index()) if chr(sym.chr()) == "l" else int(key)
            initial.insert(key, np.asarray(ours.get(idx, loaded.atPoint2(key)), dtype=np.float64))
    params = gtsam.LevenbergMarquardtParams()
    params.setMaxIterations(100)
    params.setRelativeErrorTol(1e-9)
    params.setAbsoluteErrorTol(1e-12)
    result = gtsam.LevenbergMarquardtOptimizer(graph, initial, params).optimize()
    poses = np.array([[result.atPose2(i).x(), result.atPose2(i).y(), result.atPose2(i).theta()] for i in pose_ids])
    lms: dict[int, Array] = {}
    for key in result.keys():
        sym = gtsam.Symbol(key)
        if chr(sym.chr()) == "l":
            lms[int(sym.index())] = np.asarray(result.atPoint2(key))
    return poses, lms, time.perf_counter() - t0, float(graph.error(result))


def evaluate_gtsam_graph(path: Path, estimators: list[str], particles: int, seed: int) -> dict[str, Any]:
    imp: ImportResult = import_gtsam_graph(path)
    seq = imp.sequence
    variants: dict[str, Sequence] = {"file's noise": seq}
    inflated = tuple(ODOMETRY_INFLATION * np.asarray(seq.control_noise))
    variants[f"odometry sigma x{ODOMETRY_INFLATION:g}"] = import_gtsam_graph(path, odometry_sigma=inflated).sequence
    runs = {(v, est): run_filter(s, est, particles, seed) for v, s in variants.items() for est in estimators}
    t0 = time.perf_counter()
    sm, starts = _smoother(seq, runs={f"{est} ({v})": r for (v, est), r in runs.items()})
    sm_wall = time.perf_counter() - t0
    out: dict[str, Any] = {
        "controls": seq.n_controls,
        "epochs": seq.n_epochs,
        "observations": seq.n_observations,
        "landmarks": int(np.unique(seq.obs_ids).size),
        "smoother": {"wall_time_s": _f(sm_wall, 2), "iterations": sm.iterations, "keyframes": int(sm.poses.shape[0]), **starts},
        "filters": {},
    }
    # Cross-check of the reference: GTSAM's load2D graph of the file itself (no pre-integration),
    # optimised by LM from our solution.
    try:
        pose_ids = imp.details["pose_ids"]
        g_poses, g_lms, g_wall, g_err = _gtsam_load2d(path, pose_ids, _densify(seq, sm.keyframe_control_index, sm.poses), sm)
        kf_pose_ids = np.asarray(pose_ids)[sm.keyframe_control_index]
        ours = sm.poses
        theirs = g_poses[sm.keyframe_control_index]
        common = [i for i in sm.landmark_ids.tolist() if i in g_lms]
        out["smoother"]["vs_gtsam_load2d"] = {
            "wall_time_s": _f(g_wall, 2),
            "keyframe_position_rmse_m": _f(M.position_rmse(ours, theirs), 6),
            "landmark_rmse_m": _f(
                M.landmark_errors(sm.landmark_ids, sm.landmarks, np.array(common), np.array([g_lms[i] for i in common])).rmse, 6
            ),
            "keyframes": int(kf_pose_ids.size),
            "final_error_load2d_graph": _f(g_err, 2),
        }
    except Exception as exc:  # noqa: BLE001
        log.warning("gtsam load2D cross-check failed: %s", exc)
        out["smoother"]["vs_gtsam_load2d"] = {"error": str(exc)}
    plot: dict[str, Any] = {"seq": seq, "smoother": sm, "runs": {}}
    for (variant, est), run in runs.items():
        out["filters"].setdefault(variant, {})[est] = {
            "vs_smoother": _vs_smoother(run, sm, seq),
            "timing": _timing(run, variants[variant]),
            "n_eff_final": _f(run.final.n_eff, 1),
            "control_noise": [float(v) for v in variants[variant].control_noise],
        }
        plot["runs"][f"{est} ({variant})"] = run
    out["_plots"] = plot
    return out


# ---------------------------------------------------------------------------------------------


def evaluate(
    datasets: Path,
    estimators: list[str],
    particles: int = 100,
    seed: int = 0,
    robots: list[int] | None = None,
    parts: tuple[str, ...] = ("mrclam", "victoria", "gtsam"),
) -> dict[str, Any]:
    """Run every part; the result holds JSON-ready numbers (and ``_plots`` entries, not JSON)."""
    res: dict[str, Any] = {
        "estimators": estimators,
        "particles": particles,
        "seed": seed,
        "huber_k": HUBER_K,
        "environment": _environment(),
    }
    t0 = time.perf_counter()
    if "mrclam" in parts:
        res["mrclam"] = evaluate_mrclam(datasets / "utias_mrclam_dataset1", robots or [1, 2, 3, 4, 5], estimators, particles, seed)
    if "victoria" in parts:
        res["victoria"] = evaluate_victoria(datasets / "victoria_park", estimators, particles, seed)
    if "gtsam" in parts:
        res["gtsam_graph"] = evaluate_gtsam_graph(
            datasets / "victoria_park" / "gtsam_isam_graph" / "victoria_park.txt", estimators, particles, seed
        )
    res["total_wall_time_s"] = _f(time.perf_counter() - t0, 1)
    return res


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

