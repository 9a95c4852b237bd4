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

``progress(fraction, message)`` is called with plain arguments, so a job queue can forward it
from a worker process. GTSAM holds the GIL: call these from a worker process in the service.
"""

from __future__ import annotations

import logging
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from estimators.base import Estimate, Estimator, FilterConfig, make_estimator
from estimators.divergence import divergence_report
from estimators.runner import RunResult, run_sequence
from estimators.sequence import Sequence
from reference import metrics as M
from reference.association import associate_to_map
from reference.errors import MetricInputError
from reference.smoother import (
    CausalResult,
    MultiStartResult,
    SmootherResult,
    Start,
    StartSpec,
    causal_reference,
    causal_start,
    path_start,
    smooth,
    smooth_multistart,
)

from .mcap_guard import GuardLimits
from .score_types import STAMP_TOLERANCE_NS, Array, EpochRecorder, Progress, ScoreRun, truth_at
from .scoring_figures import LANDMARK_MATCH_M, causal_vs_truth, map_vs_truth, smoother_vs_truth
from .scoring_figures import json_float as _f
from .scoring_figures import mean_nees as _mean_nees
from .scoring_figures import paired as _paired
from .scoring_figures import vs_truth as _vs_truth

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
]

log = logging.getLogger(__name__)


#: Huber threshold used by default on real logs (``RunConfig.source`` starting with ``dataset:``).
DATASET_HUBER_K = 1.345
#: Share of the references' progress given to the iSAM2 pass (score: 0.5-0.7 of 0.5-0.95)
_CAUSAL_SHARE = 4.0 / 9.0


def _scaled(progress: Progress | None, lo: float, hi: float) -> Progress | None:
    if progress is None:
        return None

    def inner(fraction: float, message: str) -> None:
        progress(lo + (hi - lo) * min(max(float(fraction), 0.0), 1.0), message)

    return inner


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


def run_all(
    seq: Sequence,
    estimator: str = "sofastslam",
    particles: int = 100,
    seed: int = 0,
    progress: Progress | None = None,
    smoother_options: dict[str, Any] | None = None,
) -> ScoreRun:
    """Run the estimator (:func:`run_filter_with_moments`), then the iSAM2 pass and the batch smoother.

    The smoother starts from dead reckoning, the iSAM2 estimate and the filter's best particle
    (:func:`reference_starts`), keeping the lowest final error, unless ``smoother_options`` has
    ``multi_start=False``.
    """
    if progress is not None:
        progress(0.0, f"running {estimator} with {particles} particles (seed {seed})")
    fr = run_filter_with_moments(seq, estimator, particles, seed, _scaled(progress, 0.0, 0.5))
    run, means, covs, filter_wall = fr.run, fr.epoch_pose_means, fr.epoch_pose_covs, fr.wall_time_s

    refs = solve_references(seq, run.final, smoother_options, _scaled(progress, 0.5, 0.95))
    return ScoreRun(seq, run, covs, means, filter_wall, refs.association, refs.smoother, refs.causal, refs.huber_k,
                    refs.starts, epoch_nis_sums=fr.nis_sums, epoch_nis_counts=fr.nis_counts)


@dataclass(frozen=True)
class References:
    """The GTSAM references of one sequence as ``score`` computes them (:func:`solve_references`)."""

    association: NDArray[np.int64] | None  # per observation, when the log has no ids
    causal: CausalResult
    smoother: SmootherResult
    starts: MultiStartResult | None  # None: single start (dead reckoning)
    huber_k: float | None


def solve_references(
    seq: Sequence,
    final: Estimate | None,
    smoother_options: dict[str, Any] | None = None,
    progress: Progress | None = None,
    causal: CausalResult | None = None,
) -> References:
    """The references of ``score`` (one code path for ``score`` and the cross-check, docs/crosscheck.md).

    ``final``: the filter's final estimate over ``seq`` (its best particle's path and map give the
    association when the log has no ids, and the smoother's ``filter`` start); None: no filter start
    (then the log must carry ids). ``causal``: the iSAM2 pass over ``seq`` when already computed
    (``reference.isam_stream.IsamStream.snapshot``, the same numbers), else it is run here.
    The smoother starts from dead reckoning, the iSAM2 estimate and the filter (:func:`reference_starts`),
    keeping the lowest final error, unless ``smoother_options`` has ``multi_start=False``.
    """
    association = filter_association(seq, final) if final is not None else None
    if final is None and seq.n_observations and not seq.has_ids:
        raise ValueError("the log carries no landmark ids: the references need the filter's final estimate")
    opts, multi_start = _smoother_opts(seq, smoother_options)
    if causal is None:
        causal_opts = {k: v for k, v in opts.items() if k in ("max_gap", "prior_sigmas", "huber_k")}
        causal = causal_reference(
            seq, association=association, progress=_scaled(progress, 0.0, _CAUSAL_SHARE), **causal_opts
        )
    ms = None
    if multi_start:
        ms = smooth_multistart(
            seq, reference_starts(seq, causal, final), association=association,
            progress=_scaled(progress, _CAUSAL_SHARE, 1.0), **opts,
        )
        sm = ms.result
    else:
        sm = smooth(seq, association=association, progress=_scaled(progress, _CAUSAL_SHARE, 1.0), **opts)
    return References(association, causal, sm, ms, opts["huber_k"])


def _smoother_opts(seq: Sequence, smoother_options: dict[str, Any] | None) -> tuple[dict[str, Any], bool]:
    """``smooth`` keyword arguments (Huber by default on real logs) and whether to use several starts."""
    opts = dict(smoother_options or {})
    multi_start = bool(opts.pop("multi_start", True))
    huber = opts.pop("huber_k", None)
    if huber is None and str(seq.extra.get("source", "")).startswith("dataset:"):
        huber = DATASET_HUBER_K  # real data: robust observations unless switched off with huber_k=0
    opts["huber_k"] = float(huber) if huber else None
    return opts, multi_start


def reference_starts(
    seq: Sequence, causal: CausalResult | None = None, run: RunResult | Estimate | None = None
) -> dict[str, StartSpec]:
    """The smoother's initial guesses, in the order tried (ties keep the earlier): ``dead_reckoning``,
    ``causal`` (the iSAM2 pass densified with the dead-reckoned motion, its map) and ``filter`` (the
    highest-weight particle's path at the epochs, its map; other landmarks from their first sighting)."""
    starts: dict[str, StartSpec] = {"dead_reckoning": Start()}
    if causal is not None:
        starts["causal"] = lambda: causal_start(seq, causal)
    if run is not None:
        fin = run.final if isinstance(run, RunResult) else run
        starts["filter"] = lambda: path_start(seq, fin.path, fin.path_stamps_index, fin.landmark_ids, fin.landmarks)
    return starts


def filter_association(seq: Sequence, run: RunResult | Estimate) -> NDArray[np.int64] | None:
    """None when the log has ids; else one landmark id per observation from the filter's best particle
    (``run.final``, or the final :class:`~estimators.base.Estimate` itself)."""
    if seq.has_ids:
        return None
    fin = run.final if isinstance(run, RunResult) else run
    association = associate_to_map(seq, fin.path, fin.path_stamps_index, fin.landmark_ids, fin.landmarks, fin.landmark_covs)
    log.info(
        "no ids in the log: %d of %d observations associated from the filter's best particle",
        int(np.sum(association >= 0)), seq.n_observations,
    )
    return association


def run_filter(seq: Sequence, estimator: str, particles: int, seed: int) -> RunResult:
    """Run ``estimator`` over ``seq`` exactly as :func:`run_all` does (same config and seeding)."""
    est = make_estimator(estimator, FilterConfig.from_sequence(seq, particles=particles), estimator_rng(seed))
    return run_sequence(est, seq)


def reference_position_rmse(
    seq: Sequence, association: NDArray[np.int64] | None = None, **smoother_options: Any
) -> tuple[float, float]:
    """Position RMSE against the truth of the batch smoother and the causal iSAM2 pass, as ``score`` computes them
    (without a filter run: the smoother starts from dead reckoning and from the iSAM2 pass, ``multi_start=False``
    for dead reckoning only). ``huber_k`` as given (no dataset default).
    """
    if seq.truth_poses is None:
        raise ValueError("the sequence has no ground truth; expected truth_stamps_ns/truth_poses")
    opts = dict(smoother_options)
    multi_start = bool(opts.pop("multi_start", True))
    causal_opts = {k: v for k, v in opts.items() if k in ("max_gap", "prior_sigmas", "huber_k")}
    ca = causal_reference(seq, association=association, pose_covs=False, **causal_opts)
    if multi_start:
        sm = smooth_multistart(seq, reference_starts(seq, ca), association=association, **opts).result
    else:
        sm = smooth(seq, association=association, **opts)
    t_ctrl = truth_at(seq, seq.control_stamps_ns)
    t_kf = truth_at(seq, ca.keyframe_stamps_ns)
    ok_s, ok_c = _paired(sm.control_poses[1:], t_ctrl), _paired(ca.poses, t_kf)
    return (
        M.position_rmse(sm.control_poses[1:][ok_s], t_ctrl[ok_s]),
        M.position_rmse(ca.poses[ok_c], t_kf[ok_c]),
    )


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
) -> dict[str, Any]:
    """Read an MCAP log and :func:`score_sequence` it; adds the log's file name and SHA-256.

    The log is read by the bounded, verifying reader (``service.mcap_guard_log.read_verified_log``,
    ``limits`` default :class:`~service.mcap_guard.GuardLimits`), so a job worker scoring an upload
    never decompresses past the declared chunk sizes. The report names files, never server paths.
    """
    from .mcap_guard_log import read_verified_log
    from .mcaplog import file_sha256, sequence_from_log

    name = Path(path).name
    if progress is not None:
        progress(0.0, f"reading {name}")
    seq = sequence_from_log(read_verified_log(path, limits))
    report = score_sequence(seq, estimator, particles, seed, progress, plots_dir, smoother_options)
    report["log"] = {"path": name, "sha256": file_sha256(path)}
    return report
