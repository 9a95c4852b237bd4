"""Victoria Park and GTSAM's Victoria Park graph for ``sofastslam real-data`` (docs/results/real-data.md).

- Victoria Park (unknown association): landmarks mapped, the weighted-mean trajectory against the
  valid GPS fixes (in the GPS frame the importer puts the run in, and SE(2)-aligned), the smoother
  over the filter's own association (rebuilt from its best particle, as ``sofastslam score`` does),
  wall time and real-time factor.
- GTSAM's ``victoria_park.txt`` graph (known ids): the smoother (ours, from the imported log, and
  GTSAM's own ``load2D`` graph optimised directly) against the filters.
"""

from __future__ import annotations

import logging
import math
import time
from pathlib import Path
from typing import Any

import numpy as np

from estimators.sequence import Sequence
from reference import metrics as M
from reference.smoother import SmootherResult
from service.scoring import filter_association, run_filter

from .importers import import_gtsam_graph, import_victoria
from .importers.common import ImportResult
from .real_data_common import Array, _densify, _f, _smoother, _timing, _vs_smoother

__all__ = ["evaluate_victoria", "evaluate_gtsam_graph", "GPS_PAIR_NS", "ODOMETRY_INFLATION"]

log = logging.getLogger(__name__)

#: Victoria Park estimates are paired with GPS fixes at the nearest control (40 Hz) within this.
GPS_PAIR_NS = 25_000_000
#: The filters on GTSAM's graph are also run with the odometry sigmas scaled by this.
ODOMETRY_INFLATION = 5.0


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


