"""Types shared by scoring and its plots: :class:`ScoreRun`, :func:`truth_at` and :class:`EpochRecorder`.

``service/scoring.py`` computes a score and ``service/plots.py`` draws one; both import
this module, so neither imports the other (docs/design.md: imports point down only).
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from estimators import particles as pc
from estimators.base import Estimator, ParticleEstimator
from estimators.divergence import CLIP_NIS, clipped_total
from estimators.runner import RunResult
from estimators.sequence import Sequence
from reference import metrics as M
from reference.smoother import CausalResult, MultiStartResult, SmootherResult

__all__ = ["ScoreRun", "truth_at", "Progress", "Array", "STAMP_TOLERANCE_NS", "EpochRecorder"]

Progress = Callable[[float, str], None]
Array = NDArray[np.float64]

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
    huber_k: float | None = None
    smoother_starts: MultiStartResult | None = None  # None: single start (dead reckoning)
    epoch_nis_sums: Array | None = None  # (E,) NIS total of each epoch's finite innovations (EpochRecorder)
    epoch_nis_counts: NDArray[np.int64] | None = None  # (E,) how many; None: not recorded


def truth_at(seq: Sequence, stamps_ns: NDArray[np.int64], tolerance_ns: int = STAMP_TOLERANCE_NS) -> Array:
    """Truth pose paired with each stamp: the nearest truth stamp within ``tolerance_ns`` (evo's rule), else NaN.

    No interpolation, so gaps in the truth (GPS outages) are never bridged.
    """
    q = np.asarray(stamps_ns, dtype=np.int64)
    out = np.full((q.shape[0], 3), np.nan)
    if seq.truth_stamps_ns is None or seq.truth_poses is None:
        return out
    ia, ib = M.associate_nearest(q, np.asarray(seq.truth_stamps_ns, dtype=np.int64), tolerance_ns)
    out[ia] = np.asarray(seq.truth_poses, dtype=np.float64)[ib]
    return out


class EpochRecorder:
    """An ``on_epoch`` hook of :func:`estimators.runner.run_sequence`: after each epoch, the weighted
    particle pose mean and covariance (for the NEES) and the NIS total (each value clipped at
    ``clip``) and count of the update's finite known-landmark innovations (``last_nis``, for the
    divergence signal, docs/real-data.md).

    ``spent_s``: time spent in the hook (to subtract from the run's wall time)."""

    def __init__(self, n_epochs: int, clip: float | None = CLIP_NIS) -> None:
        self.clip = clip  #: each NIS value is clipped here before summing (estimators.divergence)
        self.pose_means = np.full((n_epochs, 3), np.nan)
        self.pose_covs = np.full((n_epochs, 3, 3), np.nan)
        self.nis_sums = np.zeros(n_epochs)
        self.nis_counts = np.zeros(n_epochs, dtype=np.int64)
        self.spent_s = 0.0

    def __call__(self, e: int, est: Estimator) -> None:
        t0 = time.perf_counter()
        if isinstance(est, ParticleEstimator):
            self.pose_means[e], self.pose_covs[e] = pc.pose_mean_cov(est.ps)
        else:
            snap = est.estimate()
            self.pose_means[e], self.pose_covs[e] = snap.pose, snap.pose_cov
        nis = getattr(est, "last_nis", None)
        if nis is not None:
            self.nis_sums[e], self.nis_counts[e] = clipped_total(nis, self.clip)
        self.spent_s += time.perf_counter() - t0
