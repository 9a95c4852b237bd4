"""The figures a score and a cross-check both report: estimates against the truth, NEES, maps.

Split from ``service/scoring.py`` so that ``service/crosscheck.py`` computes the smoother's figures
with the very code ``score`` uses (docs/crosscheck.md). Every figure is a JSON-safe float or None.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np
from numpy.typing import NDArray

from estimators.sequence import Sequence
from reference import metrics as M
from reference.errors import MetricInputError
from reference.smoother import CausalResult, SmootherResult

from .score_types import Array, truth_at

__all__ = [
    "LANDMARK_MATCH_M",
    "json_float",
    "paired",
    "mean_nees",
    "vs_truth",
    "map_vs_truth",
    "smoother_vs_truth",
    "causal_vs_truth",
]

#: Gate for nearest-neighbour landmark matching when ids are not comparable (no ids in the log).
LANDMARK_MATCH_M = 5.0


def json_float(x: Any) -> float | None:
    """JSON-safe float: None for NaN/inf/None."""
    if x is None:
        return None
    v = float(x)
    return v if math.isfinite(v) else None


def paired(poses: Array, truth: Array) -> NDArray[np.bool_]:
    return np.isfinite(truth[:, :2]).all(1) & np.isfinite(poses[:, :2]).all(1)


def mean_nees(poses: Array, truth: Array, covs: Array) -> tuple[float | None, int]:
    """Mean pose NEES over rows with a truth pose (heading included), a finite and positive definite covariance."""
    ok = np.isfinite(poses).all(1) & np.isfinite(truth).all(1) & np.isfinite(covs).all((1, 2))
    vals = []
    for i in np.flatnonzero(ok):
        try:
            vals.append(float(M.nees_pose(poses[i], truth[i], covs[i])))
        except MetricInputError:
            continue
    return (json_float(np.mean(vals)) if vals else None), len(vals)


def _landmarks_vs_truth(seq: Sequence, est_ids: Array, est_xy: Array, align: bool = False) -> M.LandmarkErrors:
    """Match by id when the log has ids, else by position (Hungarian, gate ``LANDMARK_MATCH_M``)."""
    if seq.has_ids:
        return M.landmark_errors(est_ids, est_xy, seq.true_landmark_ids, seq.true_landmarks, align=align)
    le = M.landmark_errors_nearest(est_xy, seq.true_landmark_ids, seq.true_landmarks, max_distance=LANDMARK_MATCH_M)
    if align and le.ids.size >= 2:
        return M.landmark_errors(le.ids, est_xy[le.est_index], seq.true_landmark_ids, seq.true_landmarks, align=True)
    return le


def vs_truth(
    seq: Sequence,
    poses: Array,
    truth: Array,
    nees: tuple[float | None, int],
    lm: tuple[Array, Array] | None,
) -> dict[str, Any] | None:
    """Errors of ``poses`` against ``truth`` (paired rows; NaN truth = no pair); None if nothing pairs."""
    ok = paired(poses, truth)
    if not ok.any():
        return None
    p, t = poses[ok], truth[ok]
    out: dict[str, Any] = {
        "position_rmse_m": json_float(M.position_rmse(p, t)),
        "heading_rmse_rad": json_float(M.heading_rmse(p, t)) if np.isfinite(t[:, 2]).any() else None,
        "final_position_error_m": json_float(np.hypot(*(p[-1, :2] - t[-1, :2]))),
        "landmark_rmse_m": None,
        "landmarks_matched": 0,
        "nees_pose_mean": nees[0],
        "nees_pose_count": nees[1],
        "pairs": int(ok.sum()),
    }
    try:
        out["ate_aligned_rmse_m"] = json_float(M.ate(p, np.where(np.isfinite(t), t, 0.0), align=True).rmse)
    except MetricInputError:
        out["ate_aligned_rmse_m"] = None
    if lm is not None and seq.true_landmarks is not None and seq.true_landmark_ids is not None:
        le = _landmarks_vs_truth(seq, lm[0], lm[1])
        out["landmark_rmse_m"] = json_float(le.rmse)
        out["landmarks_matched"] = int(le.ids.size)
    return out


def map_vs_truth(seq: Sequence, est_ids: Array, est_xy: Array) -> dict[str, Any]:
    """Landmark RMSE against the true map, raw and after SE(2) alignment of the matched landmarks."""
    raw = _landmarks_vs_truth(seq, est_ids, est_xy)
    out: dict[str, Any] = {
        "landmark_rmse_m": json_float(raw.rmse),
        "landmarks_matched": int(raw.ids.size),
        "aligned_landmark_rmse_m": None,
        "alignment": None,
    }
    if raw.ids.size >= 2:
        a = est_xy[raw.est_index]
        b = np.asarray(seq.true_landmarks)[raw.ref_index]
        try:
            tf = M.align_se2(a, b)
        except MetricInputError:
            return out
        out["aligned_landmark_rmse_m"] = json_float(np.sqrt(np.mean(np.sum((tf.apply_points(a) - b) ** 2, axis=1))))
        out["alignment"] = {"theta_rad": json_float(tf.theta), "tx_m": json_float(tf.t[0]), "ty_m": json_float(tf.t[1])}
    return out


def smoother_vs_truth(seq: Sequence, sm: SmootherResult) -> dict[str, Any] | None:
    """``score``'s ``reference_vs_truth``: the smoother densified to every control against the truth at the
    control stamps, NEES at the keyframes with a marginal, its map; None when no truth pairs."""
    kf_truth = truth_at(seq, sm.keyframe_stamps_ns)
    return vs_truth(
        seq, sm.control_poses[1:], truth_at(seq, seq.control_stamps_ns),
        mean_nees(sm.poses[sm.pose_cov_keyframes], kf_truth[sm.pose_cov_keyframes], sm.pose_covs),
        (sm.landmark_ids, sm.landmarks),
    )


def causal_vs_truth(seq: Sequence, ca: CausalResult) -> dict[str, Any] | None:
    """``score``'s ``causal_reference_vs_truth``: iSAM2 at its keyframes against the truth, its NEES and map."""
    kf_truth = truth_at(seq, ca.keyframe_stamps_ns)
    nees = mean_nees(ca.poses, kf_truth, ca.pose_covs)
    return vs_truth(seq, ca.poses, kf_truth, nees, (ca.landmark_ids, ca.landmarks))
