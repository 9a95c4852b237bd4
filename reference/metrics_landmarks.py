"""Landmark map errors: estimated landmarks matched to reference ones by id or by nearest position
(Hungarian, scipy's ``linear_sum_assignment``); split out of ``reference/metrics.py``, which re-exports
every name here.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike, NDArray
from scipy.optimize import linear_sum_assignment

from .errors import MetricInputError
from .metrics_align import Se2Transform, align_se2

__all__ = ["LandmarkErrors", "landmark_errors", "match_landmarks_nearest", "landmark_errors_nearest"]

Array = NDArray[np.float64]


# ---------------------------------------------------------------------------------------------
# Landmarks


@dataclass(frozen=True)
class LandmarkErrors:
    """Per-landmark position errors of the matched landmarks and their RMSE."""

    ids: NDArray[np.int64]  # reference ids of the matched landmarks
    est_index: NDArray[np.int64]
    ref_index: NDArray[np.int64]
    errors: Array
    rmse: float
    n_unmatched_est: int
    n_unmatched_ref: int


def landmark_errors(
    est_ids: ArrayLike,
    est_xy: ArrayLike,
    ref_ids: ArrayLike,
    ref_xy: ArrayLike,
    transform: Se2Transform | None = None,
    align: bool = False,
) -> LandmarkErrors:
    """Errors of estimated landmarks matched to reference landmarks by id.

    ``transform`` is applied to the estimate first (e.g. the trajectory alignment); ``align=True``
    instead aligns the matched landmarks themselves (:func:`align_se2`).
    """
    ei = np.asarray(est_ids, dtype=np.int64)
    ri = np.asarray(ref_ids, dtype=np.int64)
    ex = np.asarray(est_xy, dtype=np.float64).reshape(-1, 2)
    rx = np.asarray(ref_xy, dtype=np.float64).reshape(-1, 2)
    if ex.shape[0] != ei.shape[0] or rx.shape[0] != ri.shape[0]:
        raise MetricInputError(f"ids and positions disagree: {ei.shape}/{ex.shape}, {ri.shape}/{rx.shape}")
    common, ie, ir = np.intersect1d(ei, ri, assume_unique=False, return_indices=True)
    return _landmark_result(common, ie, ir, ex, rx, transform, align, ei.shape[0], ri.shape[0])


def match_landmarks_nearest(est_xy: ArrayLike, ref_xy: ArrayLike, max_distance: float) -> tuple[NDArray[np.int64], NDArray[np.int64]]:
    """One-to-one matching minimising the total distance (Hungarian), pairs farther than ``max_distance`` dropped.

    For maps whose ids are not comparable (unknown association). Returns ``(est_index, ref_index)``.
    """
    ex = np.asarray(est_xy, dtype=np.float64).reshape(-1, 2)
    rx = np.asarray(ref_xy, dtype=np.float64).reshape(-1, 2)
    if ex.shape[0] == 0 or rx.shape[0] == 0:
        return np.zeros(0, dtype=np.int64), np.zeros(0, dtype=np.int64)
    d = np.hypot(ex[:, None, 0] - rx[None, :, 0], ex[:, None, 1] - rx[None, :, 1])
    big = 1e6 * (1.0 + np.nanmax(np.where(np.isfinite(d), d, 0.0)))
    cost = np.where(np.isfinite(d) & (d <= max_distance), d, big)
    ie, ir = linear_sum_assignment(cost)
    keep = cost[ie, ir] < big
    return ie[keep].astype(np.int64), ir[keep].astype(np.int64)


def landmark_errors_nearest(
    est_xy: ArrayLike, ref_ids: ArrayLike, ref_xy: ArrayLike, max_distance: float, transform: Se2Transform | None = None
) -> LandmarkErrors:
    """Like :func:`landmark_errors`, matching by :func:`match_landmarks_nearest` instead of by id."""
    ex = np.asarray(est_xy, dtype=np.float64).reshape(-1, 2)
    ri = np.asarray(ref_ids, dtype=np.int64)
    rx = np.asarray(ref_xy, dtype=np.float64).reshape(-1, 2)
    moved = transform.apply_points(ex) if transform is not None else ex
    ie, ir = match_landmarks_nearest(moved, rx, max_distance)
    return _landmark_result(ri[ir], ie, ir, ex, rx, transform, False, ex.shape[0], rx.shape[0])


def _landmark_result(
    ids: NDArray[np.int64],
    ie: NDArray[np.int64],
    ir: NDArray[np.int64],
    ex: Array,
    rx: Array,
    transform: Se2Transform | None,
    align: bool,
    n_est: int,
    n_ref: int,
) -> LandmarkErrors:
    a = ex[ie]
    if transform is not None:
        a = transform.apply_points(a)
    if align:
        a = align_se2(a, rx[ir]).apply_points(a)
    e = np.hypot(*(a - rx[ir]).T) if ie.size else np.zeros(0)
    fin = e[np.isfinite(e)]
    return LandmarkErrors(
        ids=np.asarray(ids, dtype=np.int64),
        est_index=ie.astype(np.int64),
        ref_index=ir.astype(np.int64),
        errors=e,
        rmse=float(np.sqrt(np.mean(fin**2))) if fin.size else float("nan"),
        n_unmatched_est=int(n_est - ie.size),
        n_unmatched_ref=int(n_ref - ir.size),
    )
