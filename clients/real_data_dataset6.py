"""MRCLAM Dataset 6 (robot ground truth): every estimator over several seeds against Vicon and GTSAM.

``sofastslam real-data --parts mrclam6`` (docs/results/real-data.md, "Dataset 6"). For each robot
and each import variant (:data:`VARIANTS`):

- the references, once per log: the causal iSAM2 pass and the GTSAM batch smoother (Huber
  k = 1.345, Levenberg-Marquardt from dead reckoning and from the iSAM2 pass, the lower final
  error kept), as ``sofastslam score`` runs them but without a filter start, so the references do
  not depend on any filter run;
- each estimator at M particles over ``seeds`` estimator seeds, scored by
  :func:`service.scoring.build_report` against the same references (the numbers are ``score``'s):
  position RMSE (weighted mean after every control against the Vicon pose within 10 ms, paper
  eq. 39), heading RMSE, landmark RMSE after an SE(2) alignment of the matched landmarks, mean
  pose NEES at the epochs; and the divergence signal (:mod:`estimators.divergence`) of each run;
- per estimator the median and the worst (largest) value over the seeds of each number;
- from the data alone: the declared noise against Vicon (:mod:`clients.real_data_noise`), the heading
  checks (:mod:`clients.real_data_heading`), the commands' window residuals against Vicon and the
  heading floor of an estimate reset to Vicon at every epoch (:mod:`clients.real_data_odometry`).

Robot 1's truth ends 128 s before its odometry: every estimate is paired only with a truth stamp
within 10 ms, so its last 128 s are not scored. Nothing is cached or typed in.
"""

from __future__ import annotations

import logging
import time
from collections.abc import Callable
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path
from typing import Any

import numpy as np

from estimators.base import FilterConfig, make_estimator
from estimators.divergence import DivergenceRule, divergence_report
from estimators.runner import run_sequence
from estimators.sequence import Sequence
from reference.smoother import causal_reference, smooth_multistart
from service.score_types import EpochRecorder, ScoreRun, truth_at
from service.scoring import build_report, estimator_rng, reference_starts

from .importers import import_mrclam
from .importers.mrclam import DATASET6_COMMAND_CALIBRATION, DATASET6_STRAIGHT_CONTROL_NOISE
from .real_data_heading import aligned_vs_truth, heading_checks
from .real_data_noise import command_delay_scan, noise_validation
from .real_data_odometry import epoch_oracle_bound, odometry_residuals

__all__ = ["VARIANTS", "HUBER_K", "evaluate_dataset6", "score_seed", "references", "METRICS", "ALIGNED"]

log = logging.getLogger(__name__)

HUBER_K = 1.345

#: Import variants compared on the page: name -> (description, ``import_mrclam`` keyword arguments).
VARIANTS: dict[str, tuple[str, dict[str, Any]]] = {
    "files": ("before the fix: each command at its logged stamp, control noise (0.1 m/s, 0.3 rad/s), the previous defaults",
              {"command_delay_s": 0.0, "control_noise": (0.1, 0.3)}),
    "default": ("the importer's defaults: commands delayed by DEFAULT_COMMAND_DELAY_S, DEFAULT_CONTROL_NOISE "
                "(clients/importers/mrclam.py)", {}),
    "calibrated": ("the defaults with the commands calibrated by Dataset 6's Vicon fit, DATASET6_COMMAND_CALIBRATION "
                   "(speed x0.924, yaw rate x0.947 - 0.00228 rad/s; opt-in)",
                   {"command_calibration": DATASET6_COMMAND_CALIBRATION}),
    "straight": ("the calibrated commands with the per-command control noise of Dataset 6's straight driving against "
                 "Vicon, DATASET6_STRAIGHT_CONTROL_NOISE (0.03 m/s, 0.05 rad/s; opt-in; clients/real_data_odometry.py)",
                 {"command_calibration": DATASET6_COMMAND_CALIBRATION, "control_noise": DATASET6_STRAIGHT_CONTROL_NOISE}),
    "estimated": ("--estimate-noise: all four sigmas estimated from the robot's own Vicon truth, default delay",
                  {"estimate_noise_from_truth": True}),
}

#: (key, report path) of each number in the table.
METRICS: dict[str, tuple[str, ...]] = {
    "position_rmse_m": ("filter_vs_truth", "position_rmse_m"),
    "heading_rmse_rad": ("filter_vs_truth", "heading_rmse_rad"),
    "landmark_aligned_rmse_m": ("map_vs_truth", "filter", "aligned_landmark_rmse_m"),
    "nees_pose_mean": ("filter_vs_truth", "nees_pose_mean"),
}

#: The same errors after the SE(2) alignment of the pose track onto the Vicon truth
#: (clients/real_data_heading.py, :func:`aligned_vs_truth`); the issue's target is judged on these.
ALIGNED: dict[str, str] = {
    "position_aligned_rmse_m": "position_rmse_m",
    "heading_aligned_rmse_rad": "heading_rmse_rad",
    "alignment_rotation_rad": "rotation_rad",
}


def _aligned(poses: Any, truth: Any) -> dict[str, Any]:
    a = aligned_vs_truth(poses, truth)
    return {k: (None if a is None else a[v]) for k, v in ALIGNED.items()}


def _get(d: Any, path: tuple[str, ...]) -> Any:
    for k in path:
        if not isinstance(d, dict):
            return None
        d = d.get(k)
    return d


def references(seq: Sequence) -> tuple[Any, Any, float]:
    """(causal iSAM2 result, smoother multi-start result, wall seconds of both)."""
    t0 = time.perf_counter()
    ca = causal_reference(seq, huber_k=HUBER_K)
    ms = smooth_multistart(seq, reference_starts(seq, ca), huber_k=HUBER_K)
    return ca, ms, time.perf_counter() - t0


def score_seed(seq: Sequence, estimator: str, particles: int, seed: int, ca: Any, ms: Any,
               rule: DivergenceRule | None = None) -> dict[str, Any]:
    """One filter run scored against the given references: the numbers of :data:`METRICS`, the
    divergence summary and the wall time."""
    est = make_estimator(estimator, FilterConfig.from_sequence(seq, particles=particles), estimator_rng(seed))
    rec = EpochRecorder(seq.n_epochs)
    run = run_sequence(est, seq, on_epoch=rec)
    sr = ScoreRun(seq, run, rec.pose_covs, rec.pose_means, max(run.wall_time_s - rec.spent_s, 0.0), None,
                  ms.result, ca, HUBER_K, ms, rec.nis_sums, rec.nis_counts)
    rep = build_report(sr, estimator, particles, seed)
    out: dict[str, Any] = {"seed": int(seed), **{k: _get(rep, p) for k, p in METRICS.items()}}
    out.update(_aligned(run.mean_poses, truth_at(seq, seq.control_stamps_ns)))
    out["wall_time_s"] = sr.filter_wall_time_s
    out["divergence"] = divergence_report(rec.nis_sums, rec.nis_counts, seq.epoch_stamps_ns, seq.start_stamp_ns, rule)
    out["_report"] = rep
    return out


def _summary(values: list[float | None]) -> dict[str, float | None]:
    v = np.array([x for x in values if x is not None], dtype=np.float64)
    if not v.size:
        return {"median": None, "worst": None}
    return {"median": float(np.median(v)), "worst": float(np.max(v))}


def _robot(root: str, robot: int, variant: str, estimators: list[str], particles: int, seeds: list[int]) -> dict[str, Any]:
    """Everything for one robot and one variant (runs in a worker process with --jobs > 1)."""
    _desc, kwargs = VARIANTS[variant]
    imp = import_mrclam(root, robot, **kwargs)
    seq = imp.sequence
    ca, ms, ref_wall = references(seq)
    first: dict[str, Any] | None = None
    filters: dict[str, Any] = {}
    for est in estimators:
        runs = []
        for s in seeds:
            r = score_seed(seq, est, particles, s, ca, ms)
            rep = r.pop("_report")
            if first is None:
                first = rep
            runs.append(r)
            log.info("dataset6 %s robot %d %s seed %d: %s", variant, robot, est, s,
                     {k: r[k] for k in METRICS})
        filters[est] = {
            "seeds": runs,
            **{k: _summary([r[k] for r in runs]) for k in (*METRICS, "position_aligned_rmse_m", "heading_aligned_rmse_rad")},
            "alignment_rotation_abs_rad": _summary([None if r["alignment_rotation_rad"] is None
                                                    else abs(r["alignment_rotation_rad"]) for r in runs]),
            "diverged_seeds": int(sum(bool(r["divergence"]["diverged"]) for r in runs)),
            "wall_time_s": _summary([r["wall_time_s"] for r in runs]),
        }
    assert first is not None
    refs = {
        "smoother": {
            "position_rmse_m": _get(first, ("reference_vs_truth", "position_rmse_m")),
            "heading_rmse_rad": _get(first, ("reference_vs_truth", "heading_rmse_rad")),
            "landmark_aligned_rmse_m": _get(first, ("map_vs_truth", "reference", "aligned_landmark_rmse_m")),
            "nees_pose_mean": _get(first, ("reference_vs_truth", "nees_pose_mean")),
            "start_used": ms.start_used,
            **_aligned(ms.result.control_poses[1:], truth_at(seq, seq.control_stamps_ns)),
        },
        "isam2": {
            "position_rmse_m": _get(first, ("causal_reference_vs_truth", "position_rmse_m")),
            "heading_rmse_rad": _get(first, ("causal_reference_vs_truth", "heading_rmse_rad")),
            "landmark_aligned_rmse_m": _get(first, ("map_vs_truth", "causal_reference", "aligned_landmark_rmse_m")),
            "nees_pose_mean": _get(first, ("causal_reference_vs_truth", "nees_pose_mean")),
            **_aligned(ca.poses, truth_at(seq, ca.keyframe_stamps_ns)),
        },
        "dead_reckoning": {
            "position_rmse_m": _get(first, ("dead_reckoning_vs_truth", "position_rmse_m")),
            "heading_rmse_rad": _get(first, ("dead_reckoning_vs_truth", "heading_rmse_rad")),
        },
        "wall_time_s": ref_wall,
    }
    truth_end = int(seq.truth_stamps_ns[-1]) if seq.truth_stamps_ns is not None else None
    return {
        "variant": variant,
        "robot": robot,
        "controls": seq.n_controls,
        "epochs": seq.n_epochs,
        "observations": seq.n_observations,
        "duration_s": seq.duration_s(),
        "truth_ends_before_end_s": None if truth_end is None else max(0.0, (int(seq.control_stamps_ns[-1]) - truth_end) * 1e-9),
        "control_noise": [float(v) for v in seq.control_noise],
        "sigma_range_m": float(seq.sigma_range_m),
        "sigma_bearing_rad": float(seq.sigma_bearing_rad),
        "notes": imp.notes,
        "skipped": dict(imp.skipped),
        "references": refs,
        "filters": filters,
        "noise_validation": noise_validation(seq),
        "command_delay_scan": command_delay_scan(seq),
        "heading_checks": heading_checks(seq),
        "odometry_residuals": odometry_residuals(seq),
        "epoch_oracle": epoch_oracle_bound(seq),
    }


def evaluate_dataset6(
    root: Path,
    robots: list[int],
    estimators: list[str],
    particles: int = 100,
    seeds: int = 10,
    variants: list[str] | None = None,
    jobs: int = 1,
    on_done: Callable[[dict[str, Any]], None] | None = None,
) -> dict[str, Any]:
    """Every (variant, robot): see the module doc. ``jobs`` worker processes (1: in this process)."""
    names = variants or list(VARIANTS)
    bad = [v for v in names if v not in VARIANTS]
    if bad:
        raise ValueError(f"dataset 6 variants: expected some of {sorted(VARIANTS)}, got {bad}")
    if not (Path(root) / "Robot1_Groundtruth.dat").is_file():
        raise FileNotFoundError(f"{root}: expected MRCLAM Dataset 6 with RobotN_Groundtruth.dat")
    seed_list = list(range(int(seeds)))
    tasks = [(str(root), r, v, estimators, particles, seed_list) for v in names for r in robots]
    t0 = time.perf_counter()
    results: list[dict[str, Any]] = []
    if jobs <= 1:
        for t in tasks:
            results.append(_robot(*t))
            if on_done is not None:
                on_done(results[-1])
    else:
        with ProcessPoolExecutor(max_workers=jobs) as pool:
            for res in pool.map(_robot, *zip(*tasks)):
                results.append(res)
                if on_done is not None:
                    on_done(res)
    out: dict[str, Any] = {
        "particles": particles,
        "seeds": seed_list,
        "estimators": estimators,
        "huber_k": HUBER_K,
        "variants": {v: {"description": VARIANTS[v][0], "import": VARIANTS[v][1], "robots": {}} for v in names},
        "wall_time_s": None,
    }
    for res in results:
        out["variants"][res["variant"]]["robots"][str(res["robot"])] = res
    out["wall_time_s"] = time.perf_counter() - t0
    return out
