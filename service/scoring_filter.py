"""The filter's side of a score: one estimator run over a log, with the pose moments per epoch.

:func:`run_filter_with_moments` is the run ``score`` makes (``FilterConfig.from_sequence`` and
:func:`estimator_rng`, the same seeding as ``run``); :func:`run_and_score` gives its numbers against the
truth without the references (paper eq. 39 for the position RMSE; docs/design.md, "Reference and
scoring"). Re-exported by :mod:`service.scoring`.
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import NDArray

from estimators.base import Estimator, FilterConfig, make_estimator
from estimators.runner import RunResult, run_sequence
from estimators.sequence import Sequence

from .score_types import Array, EpochRecorder, Progress, truth_at
from .scoring_figures import mean_nees as _mean_nees
from .scoring_figures import vs_truth as _vs_truth

__all__ = ["estimator_rng", "FilterRun", "run_filter_with_moments", "run_and_score", "run_filter"]


def estimator_rng(seed: int) -> np.random.Generator:
    """The seeding convention of ``score`` (and ``run``): ``numpy.random.default_rng(seed)``."""
    return np.random.default_rng(int(seed))


@dataclass(frozen=True)
class FilterRun:
    """A filter run plus the weighted particle pose mean/covariance after each epoch (for the NEES)."""

    run: RunResult
    epoch_pose_means: Array  # (E, 3)
    epoch_pose_covs: Array  # (E, 3, 3)
    wall_time_s: float  # the run's wall time less the time spent collecting the moments and reporting progress
    time_update: dict[str, Any] | None = None  # the estimator's time_update_info(), where it has one
    nis_sums: Array | None = None  # (E,) clipped NIS total of each epoch's update (estimators.divergence)
    nis_counts: NDArray[np.int64] | None = None  # (E,) innovations behind each total


def run_filter_with_moments(
    seq: Sequence,
    estimator: str,
    particles: int,
    seed: int,
    progress: Progress | None = None,
    options: dict[str, Any] | None = None,
) -> FilterRun:
    """Run ``estimator`` (``FilterConfig.from_sequence``, :func:`estimator_rng`) and record the pose moments per epoch.

    ``options``: the estimator's options (e.g. ``{"time_update": "per-particle"}``, docs/equivariant.md)."""
    cfg = FilterConfig.from_sequence(seq, particles=particles, **({"options": dict(options)} if options else {}))
    est = make_estimator(estimator, cfg, estimator_rng(seed))
    n_e = seq.n_epochs
    rec = EpochRecorder(n_e)
    spent = [0.0]
    every = max(1, n_e // 100)

    def on_epoch(e: int, estimator_: Estimator) -> None:
        rec(e, estimator_)
        if progress is not None and (e % every == 0 or e == n_e - 1):
            t0 = time.perf_counter()
            progress((e + 1) / max(n_e, 1), f"{estimator}: epoch {e + 1}/{n_e}")
            spent[0] += time.perf_counter() - t0

    run = run_sequence(est, seq, on_epoch=on_epoch)
    info = getattr(est, "time_update_info", None)
    return FilterRun(run, rec.pose_means, rec.pose_covs, max(run.wall_time_s - spent[0] - rec.spent_s, 0.0),
                     info() if callable(info) else None, rec.nis_sums, rec.nis_counts)


def run_and_score(
    seq: Sequence, estimator: str, particles: int, seed: int, options: dict[str, Any] | None = None
) -> dict[str, Any]:
    """The filter's numbers of a score without the references (issue 6): ``position_rmse_m``,
    ``final_position_error_m``, ``heading_rmse_rad``, ``nees_pose_mean``, ``wall_time_s``, ``n_controls``, ``n_epochs``.

    Raises ``ValueError`` when the sequence has no truth poses.
    """
    fr = run_filter_with_moments(seq, estimator, particles, seed, options=options)
    v = _vs_truth(
        seq, fr.run.mean_poses, truth_at(seq, seq.control_stamps_ns),
        _mean_nees(fr.epoch_pose_means, truth_at(seq, seq.epoch_stamps_ns), fr.epoch_pose_covs), None,
    )
    if v is None:
        raise ValueError("the sequence has no truth pose within 10 ms of any control stamp; expected ground truth")
    return {
        "position_rmse_m": v["position_rmse_m"],
        "final_position_error_m": v["final_position_error_m"],
        "heading_rmse_rad": v["heading_rmse_rad"],
        "nees_pose_mean": v["nees_pose_mean"],
        "wall_time_s": fr.wall_time_s,
        "n_controls": seq.n_controls,
        "n_epochs": seq.n_epochs,
        **({"time_update": fr.time_update} if fr.time_update is not None else {}),
    }



def run_filter(seq: Sequence, estimator: str, particles: int, seed: int) -> RunResult:
    """Run ``estimator`` over ``seq`` exactly as ``service.scoring.run_all`` does (same config and seeding)."""
    est = make_estimator(estimator, FilterConfig.from_sequence(seq, particles=particles), estimator_rng(seed))
    return run_sequence(est, seq)
