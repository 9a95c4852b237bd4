"""Offline scoring of a log: run an estimator, the GTSAM references, and compare them all.

:func:`score_sequence` / :func:`score_log` return a JSON-ready report (plain dicts, floats, None
for undefined values). Keys (docs/design.md):

- ``estimator``, ``particles``, ``seed``, ``log`` {``path`` (the file name only), ``sha256``}, ``sequence``,
  ``association``; ``plots`` (file names in ``plots_dir``) when plots were asked for;
- ``filter_vs_truth``, ``reference_vs_truth``, ``causal_reference_vs_truth`` (present only when the
  log has ground truth): ``position_rmse_m``, ``heading_rmse_rad``, ``final_position_error_m``,
  ``landmark_rmse_m``, ``nees_pose_mean`` (+ ``nees_pose_count``, ``landmarks_matched``,
  ``ate_aligned_rmse_m``); ``dead_reckoning_vs_truth`` (the first three);
- ``filter_vs_causal_reference``: position RMSE of the filter's online epoch estimates against
  the iSAM2 estimate of the same keyframes;
- ``filter_vs_reference``: final pose difference, path RMSE of the highest-weight particle's path
  against the smoother's keyframes, landmark RMSE against the smoother's map, NEES of the
  filter's final pose and map (with the filter's own covariances) against the smoother's;
- ``map_vs_truth`` (when the log has a true map, even without truth poses): landmark RMSE of the
  filter's, the smoother's and iSAM2's maps, raw and after SE(2) alignment of the matched landmarks,
  with the transform;
- ``timing``: ``filter_wall_time_s``, ``smoother_wall_time_s``, ``log_duration_s`` (+ more);
- ``divergence``: the filter's NIS window against its chi2 band over the run, when the estimator
  reports NIS (``estimators.divergence.divergence_report``; docs/real-data.md);
- ``smoother``: iterations, errors, keyframes, factors; ``start_used`` and ``starts`` (final graph
  error per initial guess, None where a start could not be built or solved: ``starts_failed``).

The batch smoother runs Levenberg-Marquardt from several initial guesses and keeps the lowest final
error (``reference.smoother.smooth_multistart``): dead reckoning, the causal iSAM2 pass, and the
filter's highest-weight particle path and map. From dead reckoning alone LM stops in local minima
on long real runs. ``smoother_options={"multi_start": False}`` (``score --single-start``) starts
from dead reckoning only.

Which estimate is compared (docs/design.md, "Reference and scoring"): the filter's weighted mean after every
control against the truth (paper eq. 39, the same numbers as ``estimators.runner.position_rmse``);
the smoother's trajectory densified to every control; iSAM2 at its keyframes. Each estimate is
paired with the nearest truth stamp within 10 ms, never interpolated across gaps (GPS truth); a
NaN truth heading leaves the heading metrics out. Real logs (``source`` ``dataset:...``) get a
Huber loss on the references unless ``smoother_options={"huber_k": 0}``.

The work is split by job: :mod:`service.scoring_filter` (the filter run and its moments),
:mod:`service.scoring_refs` (the GTSAM references, their starts and the association of a log without ids),
:mod:`service.scoring_report` (:func:`build_report`), :mod:`service.scoring_figures` (the per-section
numbers); every public name is re-exported here.

``progress(fraction, message)`` is called with plain arguments, so a job queue can forward it
from a worker process. GTSAM holds the GIL: call these from a worker process in the service.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

from estimators.sequence import Sequence

from .mcap_guard import GuardLimits
from .score_types import STAMP_TOLERANCE_NS, Progress, ScoreRun, truth_at
from .scoring_figures import LANDMARK_MATCH_M
from .scoring_filter import FilterRun, estimator_rng, run_and_score, run_filter, run_filter_with_moments
from .scoring_refs import (
    DATASET_HUBER_K,
    References,
    filter_association,
    reference_position_rmse,
    reference_starts,
    scaled_progress,
    solve_references,
)
from .scoring_report import build_report

__all__ = [
    "score_sequence",
    "score_log",
    "ScoreRun",
    "run_all",
    "run_filter",
    "run_filter_with_moments",
    "run_and_score",
    "estimator_rng",
    "FilterRun",
    "filter_association",
    "build_report",
    "truth_at",
    "STAMP_TOLERANCE_NS",
    "reference_position_rmse",
    "reference_starts",
    "LANDMARK_MATCH_M",
    "References",
    "solve_references",
    "DATASET_HUBER_K",
]

def run_all(
    seq: Sequence,
    estimator: str = "sofastslam",
    particles: int = 100,
    seed: int = 0,
    progress: Progress | None = None,
    smoother_options: dict[str, Any] | None = None,
    estimator_options: dict[str, Any] | None = None,
) -> ScoreRun:
    """Run the estimator (:func:`run_filter_with_moments`), then the iSAM2 pass and the batch smoother.

    The smoother starts from dead reckoning, the iSAM2 estimate and the filter's best particle
    (:func:`reference_starts`), keeping the lowest final error, unless ``smoother_options`` has
    ``multi_start=False``. ``estimator_options``: the estimator's options (docs/cli.md, "Estimator options").
    """
    if progress is not None:
        progress(0.0, f"running {estimator} with {particles} particles (seed {seed})")
    fr = run_filter_with_moments(seq, estimator, particles, seed, scaled_progress(progress, 0.0, 0.5),
                                 options=estimator_options)
    run, means, covs, filter_wall = fr.run, fr.epoch_pose_means, fr.epoch_pose_covs, fr.wall_time_s

    refs = solve_references(seq, run.final, smoother_options, scaled_progress(progress, 0.5, 0.95))
    return ScoreRun(seq, run, covs, means, filter_wall, refs.association, refs.smoother, refs.causal, refs.huber_k,
                    refs.starts, epoch_nis_sums=fr.nis_sums, epoch_nis_counts=fr.nis_counts)


def score_sequence(
    seq: Sequence,
    estimator: str = "sofastslam",
    particles: int = 100,
    seed: int = 0,
    progress: Progress | None = None,
    plots_dir: str | Path | None = None,
    smoother_options: dict[str, Any] | None = None,
    estimator_options: dict[str, Any] | None = None,
) -> dict[str, Any]:
    """Score ``estimator`` on ``seq`` against the truth (if any) and the GTSAM references; see the module doc."""
    sr = run_all(seq, estimator, particles, seed, progress, smoother_options, estimator_options)
    report = build_report(sr, estimator, particles, seed)
    if estimator_options:
        report["estimator_options"] = dict(estimator_options)
    if plots_dir is not None:
        from .plots import write_plots  # matplotlib only when plots are asked for

        if progress is not None:
            progress(0.96, "writing plots")
        written = write_plots(sr, plots_dir, title=f"{estimator}, M={particles}, seed {seed}")
        report["plots"] = [p.name for p in written]  # names in plots_dir: a report never shows server paths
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
    limits: GuardLimits | None = None,
    estimator_options: dict[str, Any] | None = None,
) -> dict[str, Any]:
    """Read an MCAP log and :func:`score_sequence` it; adds the log's file name and SHA-256.

    The log is read by the bounded, verifying reader (``service.mcap_guard_log.read_verified_log``,
    ``limits`` default :class:`~service.mcap_guard.GuardLimits`), so a job worker scoring an upload
    never decompresses past the declared chunk sizes. The report names files, never server paths. A log
    without controls raises :class:`~service.mcaplog.LogError` naming the file.
    """
    from .mcap_guard_log import read_verified_log
    from .mcaplog import LogError, file_sha256, sequence_from_log

    name = Path(path).name
    if progress is not None:
        progress(0.0, f"reading {name}")
    seq = sequence_from_log(read_verified_log(path, limits))
    if seq.n_controls == 0:  # e.g. an unfinished file cut before its first complete chunk
        raise LogError(f"{name}: the log has no /control messages; expected at least one control to score")
    report = score_sequence(seq, estimator, particles, seed, progress, plots_dir, smoother_options,
                            estimator_options)
    report["log"] = {"path": name, "sha256": file_sha256(path)}
    return report
