"""The report of a score: :func:`build_report` turns a :class:`~service.score_types.ScoreRun` into plain dicts.

The keys are listed in :mod:`service.scoring`'s module doc (docs/design.md, "Reference and scoring"):
the filter against both references, every estimate against the truth (paired within 10 ms, paper
eq. 39 for the filter's position RMSE), the maps against the true map, timing, divergence and the
smoother's diagnostics. Re-exported by :mod:`service.scoring`.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from estimators.divergence import divergence_report
from reference import metrics as M
from reference.errors import MetricInputError

from .score_types import ScoreRun, truth_at
from .scoring_figures import LANDMARK_MATCH_M, causal_vs_truth, map_vs_truth, smoother_vs_truth
from .scoring_figures import json_float as _f
from .scoring_figures import mean_nees as _mean_nees
from .scoring_figures import vs_truth as _vs_truth

__all__ = ["build_report"]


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

    # versus the truth (each estimate paired with the nearest truth stamp within 10 ms)
    if seq.truth_poses is not None and seq.truth_stamps_ns is not None and len(seq.truth_stamps_ns):
        ctrl_truth = truth_at(seq, seq.control_stamps_ns)
        ep_truth = truth_at(seq, seq.epoch_stamps_ns)
        sections = {
            "filter_vs_truth": _vs_truth(
                seq, run.mean_poses, ctrl_truth,
                _mean_nees(sr.epoch_pose_means, ep_truth, sr.epoch_pose_covs), (fin.landmark_ids, fin.landmarks),
            ),
            "reference_vs_truth": smoother_vs_truth(seq, sm),
            "causal_reference_vs_truth": causal_vs_truth(seq, ca),
        }
        dr = _vs_truth(seq, sm.dead_reckoning[1:], ctrl_truth, (None, 0), None)
        if dr is not None:
            sections["dead_reckoning_vs_truth"] = {
                k: dr[k] for k in ("position_rmse_m", "heading_rmse_rad", "final_position_error_m", "ate_aligned_rmse_m")
            }
        report.update({k: v for k, v in sections.items() if v is not None})
    if seq.true_landmarks is not None and seq.true_landmark_ids is not None and len(seq.true_landmark_ids):
        report["map_vs_truth"] = {
            "matching": "id" if seq.has_ids else f"nearest within {LANDMARK_MATCH_M} m",
            "filter": map_vs_truth(seq, fin.landmark_ids, fin.landmarks),
            "reference": map_vs_truth(seq, sm.landmark_ids, sm.landmarks),
            "causal_reference": map_vs_truth(seq, ca.landmark_ids, ca.landmarks),
        }

    report["timing"] = {
        "filter_wall_time_s": _f(sr.filter_wall_time_s),
        "filter_compile_time_s": _f(run.compile_time_s),
        "smoother_wall_time_s": _f(sm.timings["total_s"]),
        "causal_reference_wall_time_s": _f(ca.timings["total_s"]),
        "log_duration_s": _f(seq.duration_s()),
    }
    if sr.epoch_nis_sums is not None and sr.epoch_nis_counts is not None:  # docs/real-data.md, "Divergence"
        report["divergence"] = divergence_report(sr.epoch_nis_sums, sr.epoch_nis_counts, seq.epoch_stamps_ns,
                                                 seq.start_stamp_ns)
    report["smoother"] = {
        "keyframes": int(sm.poses.shape[0]),
        "landmarks": int(sm.landmark_ids.size),
        "factors": int(sm.n_factors),
        "iterations": int(sm.iterations),
        "initial_error": _f(sm.initial_error),
        "final_error": _f(sm.final_error),
        "huber_k": _f(sr.huber_k),
    }
    if sr.smoother_starts is not None:
        ms = sr.smoother_starts
        report["smoother"].update(
            multi_start=True,
            start_used=ms.start_used,
            starts={k: _f(v) for k, v in ms.final_errors().items()},
            starts_failed={k: o.error for k, o in ms.starts.items() if o.error is not None},
        )
    else:
        report["smoother"].update(
            multi_start=False, start_used="dead_reckoning", starts={"dead_reckoning": _f(sm.final_error)}, starts_failed={}
        )
    return report
