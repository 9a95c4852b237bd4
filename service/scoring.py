"""Offline scoring of a log: run an estimator, the GTSAM references, and compare them all.

:func:`score_sequence` / :func:`score_log` return a JSON-ready report (plain dicts, floats, None
for undefined values). Keys (docs/design.md):

- ``estimator``, ``particles``, ``seed``, ``log`` {``path``, ``sha256``}, ``sequence``, ``association``;
- ``filter_vs_truth``, ``reference_vs_truth``, ``causal_reference_vs_truth`` (present only when the
  log has ground truth): ``position_rmse_m``, ``heading_rmse_rad``, ``final_position_error_m``,
  ``landmark_rmse_m``, ``nees_pose_mean`` (+ ``nees_pose_count``, ``landmarks_matched``,
  ``ate_aligned_rmse_m``); ``dead_reckoning_vs_truth`` (the first three);
- ``filter_vs_causal_reference``: position RMSE of the filter's online epoch estimates against
  the iSAM2 estimate of the same keyframes;
- ``filter_vs_reference``: final pose difference, path RMSE of the highest-weight particle's path
  against the smoother's keyframes, landmark RMSE against the smoother's map, NEES of the
  filter's final pose and map (with the filter's own covariances) against the smoother's;
- ``timing``: ``filter_wall_time_s``, ``smoother_wall_time_s``, ``log_duration_s`` (+ more);
- ``smoother``: iterations, errors, keyframes, factors.

Which estimate is compared (``shared/docs/conventions.md``): the filter's weighted mean after every
control against the truth (paper eq. 39, the same numbers as ``estimators.runner.position_rmse``);
the smoother's trajectory densified to every control; iSAM2 at its keyframes.

``progress(fraction, message)`` is called with plain arguments, so a job queue can forward it
from a worker process. GTSAM holds the GIL: call these from a worker process in the service.
"""

from __future__ import annotations

import logging
import math
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from estimators import particles as pc
from estimators.base import Estimator, FilterConfig, ParticleEstimator, make_estimator
from estimators.runner import RunResult, position_rmse as runner_position_rmse, run_sequence
from estimators.sequence import Sequence
from reference import metrics as M
from reference.association import associate_to_map
from reference.errors import MetricInputError
from reference.smoother import CausalResult, SmootherResult, causal_reference, smooth

__all__ = [
    "score_sequence",
    "score_log",
    "ScoreRun",
    "run_all",
    "run_filter",
    "filter_association",
    "build_report",
    "truth_at",
    "LANDMARK_MATCH_M",
]

log = logging.getLogger(__name__)

Progress = Callable[[float, str], None]
Array = NDArray[np.float64]

#: Gate for nearest-neighbour landmark matching when ids are not comparable (no ids in the log).
LANDMARK_MATCH_M = 5.0
#: Stamp tolerance when pairing estimates with the truth (evo's default is 10 ms).
STAMP_TOLERANCE_NS = 10_000_000


@dataclass(frozen=True)
class ScoreRun:
    """Everything computed for one score: the filter run, the references and per-epoch filter pose moments."""

    seq: Sequence
    run: RunResult
    epoch_pose_covs: Array  # (E, 3, 3) weighted particle covariance after each epoch
    epoch_pose_means: Array  # (E, 3)
    filter_wall_time_s: float  # run time less the time spent collecting the above
    association: NDArray[np.int64] | None  # per observation, when the log has no ids
    smoother: SmootherResult
    causal: CausalResult


def _f(x: Any) -> float | None:
    """JSON-safe float: None for NaN/inf/None."""
    if x is None:
        return None
    v = float(x)
    return v if math.isfinite(v) else None


def _scaled(progress: Progress | None, lo: float, hi: float) -> Progress | None:
    if progress is None:
        return None

    def inner(fraction: float, message: str) -> None:
        progress(lo + (hi - lo) * min(max(float(fraction), 0.0), 1.0), message)

    return inner


def run_all(
    seq: Sequence,
    estimator: str = "sofastslam",
    particles: int = 100,
    seed: int = 0,
    progress: Progress | None = None,
    smoother_options: dict[str, Any] | None = None,
) -> ScoreRun:
    """Run the estimator (seeded ``default_rng(seed)``), then the batch smoother and the iSAM2 pass."""
    config = FilterConfig.from_sequence(seq, particles=particles)
    est = make_estimator(estimator, config, np.random.default_rng(seed))
    n_e = seq.n_epochs
    covs = np.full((n_e, 3, 3), np.nan)
    means = np.full((n_e, 3), np.nan)
    spent = [0.0]
    every = max(1, n_e // 100)
    p_filter = _scaled(progress, 0.0, 0.5)

    def on_epoch(e: int, estimator_: Estimator) -> None:
        t0 = time.perf_counter()
        if isinstance(estimator_, ParticleEstimator):
            means[e], covs[e] = pc.pose_mean_cov(estimator_.ps)
        else:
            snap = estimator_.estimate()
            means[e], covs[e] = snap.pose, snap.pose_cov
        if p_filter is not None and (e % every == 0 or e == n_e - 1):
            p_filter((e + 1) / max(n_e, 1), f"{estimator}: epoch {e + 1}/{n_e}")
        spent[0] += time.perf_counter() - t0

    if progress is not None:
        progress(0.0, f"running {estimator} with {particles} particles (seed {seed})")
    run = run_sequence(est, seq, on_epoch=on_epoch)
    filter_wall = max(run.wall_time_s - spent[0], 0.0)

    association = filter_association(seq, run)
    opts = dict(smoother_options or {})
    sm = smooth(seq, association=association, progress=_scaled(progress, 0.5, 0.7), **opts)
    causal_opts = {k: v for k, v in opts.items() if k in ("max_gap", "prior_sigmas", "huber_k")}
    ca = causal_reference(seq, association=association, progress=_scaled(progress, 0.7, 0.95), **causal_opts)
    return ScoreRun(seq, run, covs, means, filter_wall, association, sm, ca)


def filter_association(seq: Sequence, run: RunResult) -> NDArray[np.int64] | None:
    """None when the log has ids; else one landmark id per observation from the filter's best particle."""
    if seq.has_ids:
        return None
    fin = run.final
    association = associate_to_map(seq, fin.path, fin.path_stamps_index, fin.landmark_ids, fin.landmarks, fin.landmark_covs)
    log.info(
        "no ids in the log: %d of %d observations associated from the filter's best particle",
        int(np.sum(association >= 0)), seq.n_observations,
    )
    return association


def run_filter(seq: Sequence, estimator: str, particles: int, seed: int) -> RunResult:
    """Run ``estimator`` over ``seq`` exactly as :func:`run_all` does (same config and seeding)."""
    est = make_estimator(estimator, FilterConfig.from_sequence(seq, particles=particles), np.random.default_rng(seed))
    return run_sequence(est, seq)


def truth_at(seq: Sequence, stamps_ns: NDArray[np.int64]) -> Array:
    """Truth poses at ``stamps_ns``: the nearest truth stamp within 10 ms, else linear interpolation."""
    ts = np.asarray(seq.truth_stamps_ns, dtype=np.int64)
    tp = np.asarray(seq.truth_poses, dtype=np.float64)
    out, _ = M.interpolate_poses(ts, tp, stamps_ns)
    ia, ib = M.associate_nearest(np.asarray(stamps_ns, dtype=np.int64), ts, STAMP_TOLERANCE_NS)
    exact = ts[ib] == np.asarray(stamps_ns)[ia]
    out[ia[exact]] = tp[ib[exact]]
    return out


def _mean_nees(est: Array, ref: Array, covs: Array) -> tuple[float | None, int]:
    ok = np.isfinite(est).all(1) & np.isfinite(ref).all(1) & np.isfinite(covs).all((1, 2))
    vals = []
    for i in np.flatnonzero(ok):
        try:
            vals.append(float(M.nees_pose(est[i], ref[i], covs[i])))
        except MetricInputError:
            continue
    return (_f(np.mean(vals)) if vals else None), len(vals)


def _landmarks_vs(
    has_ids: bool, est_ids: Array, est_xy: Array, ref_ids: Array, ref_xy: Array
) -> M.LandmarkErrors:
    if has_ids:
        return M.landmark_errors(est_ids, est_xy, ref_ids, ref_xy)
    return M.landmark_errors_nearest(est_xy, ref_ids, ref_xy, max_distance=LANDMARK_MATCH_M)


def _vs_truth(
    seq: Sequence,
    poses: Array,
    truth: Array,
    final_pose: Array,
    final_truth: Array,
    nees: tuple[float | None, int],
    lm: tuple[Array, Array] | None,
) -> dict[str, Any]:
    ok = np.isfinite(truth[:, :2]).all(1) & np.isfinite(poses[:, :2]).all(1)
    out: dict[str, Any] = {
        "position_rmse_m": _f(M.position_rmse(poses[ok], truth[ok])),
        "heading_rmse_rad": _f(M.heading_rmse(poses[ok], truth[ok])) if np.isfinite(truth[ok, 2]).any() else None,
        "final_position_error_m": _f(np.hypot(*(final_pose[:2] - final_truth[:2]))),
        "landmark_rmse_m": None,
        "landmarks_matched": 0,
        "nees_pose_mean": nees[0],
        "nees_pose_count": nees[1],
    }
    try:
        out["ate_aligned_rmse_m"] = _f(M.ate(poses[ok], np.nan_to_num(truth[ok]), align=True).rmse)
    except MetricInputError:
        out["ate_aligned_rmse_m"] = None
    if lm is not None and seq.true_landmarks is not None and seq.true_landmark_ids is not None:
        le = _landmarks_vs(seq.has_ids, lm[0], lm[1], seq.true_landmark_ids, seq.true_landmarks)
        out["landmark_rmse_m"] = _f(le.rmse)
        out["landmarks_matched"] = int(le.ids.size)
    return out


def build_report(sr: ScoreRun, estimator: str, particles: int, seed: int) -> dict[str, Any]:
    """The report dict of a :class:`ScoreRun` (see the module doc for the keys)."""
    seq, run, sm, ca = sr.seq, sr.run, sr.smoother, sr.causal
    fin = run.final
    report: dict[str, Any] = {
        "estimator": estimator,
        "particles": int(particles),
        "seed": int(seed),
        "log": {"path": None, "sha256": None},
        "sequence": {
            "n_controls": seq.n_controls,
            "n_epochs": seq.n_epochs,
            "n_observations": seq.n_observations,
            "motion_model": seq.motion_model,
            "has_ids": bool(seq.has_ids),
            "has_truth": seq.truth_poses is not None,
        },
        "association": "log ids" if seq.has_ids else "filter's best particle (rebuilt from its path and map)",
    }
    if sr.association is not None:
        report["association_used"] = int(np.sum(sr.association >= 0))

    # filter vs references
    epoch_kf = sm.epoch_keyframe
    fvc = M.position_rmse(run.epoch_estimates, ca.poses[ca.epoch_keyframe]) if seq.n_epochs else None
    report["filter_vs_causal_reference"] = {"position_rmse_m": _f(fvc), "keyframes": int(seq.n_epochs)}
    d = M.pose_errors(fin.pose, sm.poses[-1])
    path_rmse = None
    if fin.path.shape[0]:
        ok = (fin.path_stamps_index >= 0) & (fin.path_stamps_index < seq.n_epochs)
        path_rmse = M.position_rmse(fin.path[ok], sm.poses[epoch_kf[fin.path_stamps_index[ok]]])
    lm_ref = M.landmark_errors(fin.landmark_ids, fin.landmarks, sm.landmark_ids, sm.landmarks)
    try:
        nees_final = float(M.nees_pose(fin.pose, sm.poses[-1], fin.pose_cov))
    except MetricInputError:
        nees_final = None
    nees_map = None
    if lm_ref.ids.size:
        try:
            nees_map = float(
                np.mean(
                    M.nees_points(
                        fin.landmarks[lm_ref.est_index],
                        sm.landmarks[lm_ref.ref_index],
                        fin.landmark_covs[lm_ref.est_index],
                    )
                )
            )
        except MetricInputError:
            nees_map = None
    report["filter_vs_reference"] = {
        "final_pose_difference": {
            "dx_m": _f(d[0]),
            "dy_m": _f(d[1]),
            "dtheta_rad": _f(d[2]),
            "position_m": _f(np.hypot(d[0], d[1])),
        },
        "path_rmse_m": _f(path_rmse),
        "landmark_rmse_m": _f(lm_ref.rmse),
        "landmarks_matched": int(lm_ref.ids.size),
        "nees_final_pose": _f(nees_final),
        "nees_map_mean": _f(nees_map),
    }

    # versus the truth
    if seq.truth_poses is not None and seq.truth_stamps_ns is not None and len(seq.truth_stamps_ns):
        ctrl_truth = truth_at(seq, seq.control_stamps_ns)
        final_truth = ctrl_truth[-1]
        f_rmse, f_final = runner_position_rmse(run.mean_poses, seq)
        ep_truth = truth_at(seq, seq.epoch_stamps_ns)
        fvt = _vs_truth(
            seq, run.mean_poses, ctrl_truth, run.mean_poses[-1], final_truth,
            _mean_nees(sr.epoch_pose_means, ep_truth, sr.epoch_pose_covs),
            (fin.landmark_ids, fin.landmarks),
        )
        fvt["position_rmse_m"], fvt["final_position_error_m"] = _f(f_rmse), _f(f_final)
        report["filter_vs_truth"] = fvt
        kf_truth = truth_at(seq, sm.keyframe_stamps_ns)
        report["reference_vs_truth"] = _vs_truth(
            seq, sm.control_poses[1:], ctrl_truth, sm.poses[-1], final_truth,
            _mean_nees(sm.poses[sm.pose_cov_keyframes], kf_truth[sm.pose_cov_keyframes], sm.pose_covs),
            (sm.landmark_ids, sm.landmarks),
        )
        report["causal_reference_vs_truth"] = _vs_truth(
            seq, ca.poses, kf_truth, ca.poses[-1], final_truth,
            _mean_nees(ca.poses, kf_truth, ca.pose_covs),
            (ca.landmark_ids, ca.landmarks),
        )
        report["dead_reckoning_vs_truth"] = {
            k: v
            for k, v in _vs_truth(
                seq, sm.dead_reckoning[1:], ctrl_truth, sm.dead_reckoning[-1], final_truth, (None, 0), None
            ).items()
            if k in ("position_rmse_m", "heading_rmse_rad", "final_position_error_m")
        }

    report["timing"] = {
        "filter_wall_time_s": _f(sr.filter_wall_time_s),
        "filter_compile_time_s": _f(run.compile_time_s),
        "smoother_wall_time_s": _f(sm.timings["total_s"]),
        "causal_reference_wall_time_s": _f(ca.timings["total_s"]),
        "log_duration_s": _f(seq.duration_s()),
    }
    report["smoother"] = {
        "keyframes": int(sm.poses.shape[0]),
        "landmarks": int(sm.landmark_ids.size),
        "factors": int(sm.n_factors),
        "iterations": int(sm.iterations),
        "initial_error": _f(sm.initial_error),
        "final_error": _f(sm.final_error),
    }
    return report


def score_sequence(
    seq: Sequence,
    estimator: str = "sofastslam",
    particles: int = 100,
    seed: int = 0,
    progress: Progress | None = None,
    plots_dir: str | Path | None = None,
    smoother_options: dict[str, Any] | None = None,
) -> dict[str, Any]:
    """Score ``estimator`` on ``seq`` against the truth (if any) and the GTSAM references; see the module doc."""
    sr = run_all(seq, estimator, particles, seed, progress, smoother_options)
    report = build_report(sr, estimator, particles, seed)
    if plots_dir is not None:
        from .plots import write_plots  # matplotlib only when plots are asked for

        if progress is not None:
            progress(0.96, "writing plots")
        report["plots"] = [str(p) for p in write_plots(sr, plots_dir, title=f"{estimator}, M={particles}, seed {seed}")]
    if progress is not None:
        progress(1.0, "done")
    return report


def score_log(
    path: str | Path,
    estimator: str = "sofastslam",
    particles: int = 100,
    seed: int = 0,
    progress: Progress | None = None,
    plots_dir: str | Path | None = None,
    smoother_options: dict[str, Any] | None = None,
) -> dict[str, Any]:
    """Read an MCAP log (``service.mcaplog.read_sequence``) and :func:`score_sequence` it; adds path and SHA-256."""
    from .mcaplog import file_sha256, read_sequence

    if progress is not None:
        progress(0.0, f"reading {path}")
    seq = read_sequence(path)
    report = score_sequence(seq, estimator, particles, seed, progress, plots_dir, smoother_options)
    report["log"] = {"path": str(path), "sha256": file_sha256(path)}
    return report
