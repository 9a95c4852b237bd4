"""The cross-check of a session's filter against GTSAM over its data so far (issue 16; docs/crosscheck.md).

:func:`check_prefix` runs ``score``'s references (:func:`service.scoring.solve_references`: the iSAM2
pass and the multi-start batch smoother) over a prefix of a session's inputs and compares the filter's
estimates over it (:class:`service.crosscheck_inputs.FilterTrack`) with them; :func:`verdict` maps the
figures to ``consistent`` / ``drifting`` / ``diverged`` with the thresholds of :data:`DEFAULT_THRESHOLDS`.
:func:`check_recording` does it all from a session's recording files (what the check process runs).

GTSAM holds the GIL while it solves: run these in a worker process inside the service.
"""

from __future__ import annotations

import logging
import math
import time
from collections.abc import Iterable, Mapping
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray
from scipy.stats import chi2

from estimators.base import Estimate
from estimators.sequence import Sequence
from reference import metrics as M
from reference.smoother import CausalResult, SmootherResult

from .crosscheck_inputs import FilterTrack, prefix_sequence, read_recording, stream_model, track_from_messages
from .mcaplog import sequence_from_log
from .messages_crosscheck import CrosscheckFigures, CrosscheckReport
from .score_types import truth_at
from .scoring import run_filter, solve_references
from .scoring_figures import causal_vs_truth, json_float, mean_nees, smoother_vs_truth, vs_truth

__all__ = [
    "DEFAULT_THRESHOLDS",
    "check_prefix",
    "check_recording",
    "verdict",
    "stream_model",
    "prefix_sequence",
    "FilterTrack",
]

log = logging.getLogger(__name__)

Array = NDArray[np.float64]

#: The verdict's thresholds (docs/crosscheck.md, "Verdict", gives the measurements behind each).
#: ``recent_s``: the filter-vs-smoother figures that decide cover the last ``recent_s`` seconds of the window.
#: ``*_frac``: a fraction of the map's extent (the diagonal of the smoother's path and map).
#: ``chi2_p``: the smoother's graph error above the ``chi2_p`` quantile of chi2(dof) (not with a Huber loss).
DEFAULT_THRESHOLDS: dict[str, float] = {
    "recent_s": 60.0,
    "position_drifting_frac": 0.075,
    "position_diverged_frac": 0.2,
    "heading_drifting_rad": 0.15,
    "heading_diverged_rad": 0.5,
    "chi2_p": 0.99,
    "min_poses": 20.0,
}


def _smoother_at(seq: Sequence, sm: SmootherResult, stamps: NDArray[np.int64]) -> Array:
    """The smoother's pose after every input with a stamp at or before each of ``stamps``."""
    c = np.searchsorted(seq.control_stamps_ns, stamps, side="right")
    return sm.control_poses[c]


def _pose_figures(est: Array, ref: Array) -> dict[str, Any]:
    ok = np.isfinite(est).all(1) & np.isfinite(ref).all(1)
    if not ok.any():
        return {"poses": 0}
    e, r = est[ok], ref[ok]
    d = M.pose_errors(e[-1], r[-1])
    return {
        "position_rmse_m": json_float(M.position_rmse(e, r)),
        "heading_rmse_rad": json_float(M.heading_rmse(e, r)),
        "final_position_error_m": json_float(np.hypot(d[0], d[1])),
        "final_heading_error_rad": json_float(abs(d[2])),
        "poses": int(ok.sum()),
    }


def _landmarks(track: FilterTrack, ids: NDArray[np.int64], xy: Array) -> dict[str, Any]:
    """Landmark RMSE between the filter's map and a reference's, matched by id (as ``score``: without ids in
    the log the references use the filter's association, so their ids are the filter's)."""
    if not track.landmark_ids.size or not ids.size:
        return {"landmark_rmse_m": None, "landmarks_matched": 0}
    le = M.landmark_errors(track.landmark_ids, track.landmarks, ids, xy)
    return {"landmark_rmse_m": json_float(le.rmse), "landmarks_matched": int(le.ids.size)}


def _figures(section: dict[str, Any] | None) -> CrosscheckFigures | None:
    """Figures of a ``score`` section (``scoring_figures.vs_truth``)."""
    if section is None:
        return None
    return CrosscheckFigures(
        position_rmse_m=section["position_rmse_m"],
        heading_rmse_rad=section["heading_rmse_rad"],
        final_position_error_m=section["final_position_error_m"],
        landmark_rmse_m=section["landmark_rmse_m"],
        landmarks_matched=section["landmarks_matched"] if section["landmark_rmse_m"] is not None else None,
        nees_mean=section["nees_pose_mean"],
        nees_count=section["nees_pose_count"],
        poses=section["pairs"],
    )


def verdict(
    figures: Mapping[str, float | None], thresholds: Mapping[str, float] | None = None
) -> tuple[str, list[str]]:
    """``(verdict, reasons)`` of the deciding figures (docs/crosscheck.md, "Verdict").

    ``figures``: ``position_m``, ``heading_rad`` and ``poses`` (the filter against the smoother over the recent
    window), ``map_extent_m``, ``chi2_ratio`` and ``chi2_dof`` (the smoother's graph; ``chi2_ratio`` None: not
    judged, as with a Huber loss). ``nees`` is shown in the reasons but decides nothing: a healthy particle
    filter's pose covariance collapses after a loop closure (docs/crosscheck.md). The worst rule that fires
    decides; every rule that fires is a reason, with its numbers. Fewer than ``min_poses`` poses:
    ``consistent``, not judged yet.
    """
    t = {**DEFAULT_THRESHOLDS, **(thresholds or {})}
    poses = figures.get("poses") or 0
    if poses < t["min_poses"]:
        least = int(t["min_poses"])
        return "consistent", [f"only {int(poses)} poses in the recent window (fewer than {least}): not judged"]
    extent = figures.get("map_extent_m")
    rules: list[tuple[str, str, str, float, float, str]] = [
        ("heading_rad", "heading RMSE against the smoother", " rad", t["heading_drifting_rad"],
         t["heading_diverged_rad"], "heading"),
    ]
    if extent:
        rules.append(("position_m", f"position RMSE against the smoother (map extent {extent:.3g} m)", " m",
                      t["position_drifting_frac"] * extent, t["position_diverged_frac"] * extent, "position"))
    dof = figures.get("chi2_dof")
    if figures.get("chi2_ratio") is not None and dof:
        bound = float(chi2.ppf(t["chi2_p"], dof) / dof)
        rules.append(("chi2_ratio", f"smoother's graph error per degree of freedom (dof {int(dof)})", "", bound,
                      math.inf, "chi2"))
    worst = 0
    reasons: list[str] = []
    within: list[str] = []
    for key, what, unit, drift, diverge, name in rules:
        v = figures.get(key)
        if v is None:
            continue
        if v > diverge:
            worst = max(worst, 2)
            reasons.append(f"{what} {v:.3g}{unit} > {diverge:.3g}{unit} ({name}: diverged)")
        elif v > drift:
            worst = max(worst, 1)
            reasons.append(f"{what} {v:.3g}{unit} > {drift:.3g}{unit} ({name}: drifting)")
        else:
            within.append(f"{what} {v:.3g}{unit} <= {drift:.3g}{unit}")
    if not reasons:
        nees = figures.get("nees")
        shown = [*within, *([f"pose NEES {nees:.3g} (reported only)"] if nees is not None else [])]
        reasons.append(f"every figure within its drifting threshold: {'; '.join(shown)}")
    return ("consistent", "drifting", "diverged")[worst], reasons


def _versus_causal(
    seq: Sequence, ca: CausalResult, track: FilterTrack, recent_from: int
) -> tuple[dict[str, Any], dict[str, Any]]:
    """Filter against iSAM2 (both causal): the filter's pose after each epoch against the epoch's keyframe
    right after its data, over the window and over its recent part (with the NEES of the filter's moments
    at the keyframe of the same number of controls)."""
    stamps, poses = track.stamps_ns, track.poses
    whole: dict[str, Any] = {"poses": 0}
    recent: dict[str, Any] = {"poses": 0}
    if not (seq.n_epochs and stamps.size):
        return whole, recent
    j = np.searchsorted(stamps, seq.epoch_stamps_ns, side="right") - 1
    ok = (j >= 0) & (stamps[np.maximum(j, 0)] == seq.epoch_stamps_ns)
    est = np.where(ok[:, None], poses[np.maximum(j, 0)], np.nan)
    ref = ca.poses[ca.epoch_keyframe]
    whole = _pose_figures(est, ref)
    r = seq.epoch_stamps_ns > recent_from
    recent = _pose_figures(est[r], ref[r])
    # moments: the keyframe after as many controls, when there is one (an epoch's or a gap's)
    c = np.searchsorted(seq.control_stamps_ns, track.moment_stamps_ns, side="right")
    k = np.searchsorted(ca.keyframe_control_index, c)
    has = (k < ca.keyframe_control_index.shape[0]) & (ca.keyframe_control_index[np.minimum(k, len(ca.poses) - 1)] == c)
    rm = has & (track.moment_stamps_ns > recent_from)
    nees = mean_nees(track.moment_poses[rm], ca.poses[k[rm]], track.moment_covs[rm])
    recent.update(nees_mean=nees[0], nees_count=nees[1])
    return whole, recent


def _chi2(seq: Sequence, sm: SmootherResult, association: NDArray[np.int64] | None) -> tuple[float | None, int]:
    """``(2 * final error / dof, dof)`` of the smoother's graph: the ratio is about 1 when the data fit the
    config's noise models (chi2 with dof = measurement dimensions less variable dimensions)."""
    ids = seq.obs_ids if association is None else association
    n_obs = int(np.sum(np.asarray(ids) >= 0))
    k, n_lm = int(sm.poses.shape[0]), int(sm.landmark_ids.shape[0])
    dof = max(3 + 3 * (k - 1) + 2 * n_obs - 3 * k - 2 * n_lm, 0)
    return (json_float(2.0 * sm.final_error / dof) if dof > 0 else None), dof


def _map_extent(sm: SmootherResult) -> float | None:
    pts = np.vstack([sm.poses[:, :2], sm.landmarks.reshape(-1, 2)])
    pts = pts[np.isfinite(pts).all(1)]
    if pts.shape[0] < 2:
        return None
    return json_float(np.hypot(*(pts.max(0) - pts.min(0))))


def check_prefix(
    seq: Sequence,
    track: FilterTrack,
    *,
    robot_id: str,
    check_index: int = 0,
    final: Estimate | None = None,
    causal: CausalResult | None = None,
    smoother_options: dict[str, Any] | None = None,
    thresholds: Mapping[str, float] | None = None,
) -> CrosscheckReport:
    """Check the filter over the prefix ``seq`` (a session's inputs so far, e.g. :func:`prefix_sequence`).

    ``track``: the filter's estimates over the same inputs. ``final``: the filter's final estimate, whose
    best-particle path and map are the smoother's ``filter`` start (and the association without ids), as in
    ``score``; None: no filter start. ``causal``: the iSAM2 pass over ``seq`` when already computed
    (``IsamStream.snapshot()`` over an epoch-ended prefix gives ``causal_reference``'s numbers), else run here.
    The smoother's figures (``smoother_vs_truth``, ``smoother_final_error``) are ``score``'s over the same
    prefix with the same ``final`` (one code path). Raises ``ValueError`` on an empty prefix.
    """
    t0, c0 = time.perf_counter(), time.process_time()
    th = {**DEFAULT_THRESHOLDS, **(thresholds or {})}
    if seq.n_controls == 0 and seq.n_epochs == 0:
        raise ValueError("the prefix holds no input; a check needs at least one control or epoch")
    refs = solve_references(seq, final, smoother_options, causal=causal)
    sm, ca = refs.smoother, refs.causal
    stamps, poses = track.stamps_ns, track.poses
    end = max(int(seq.control_stamps_ns[-1]) if seq.n_controls else seq.start_stamp_ns,
              int(seq.epoch_stamps_ns[-1]) if seq.n_epochs else seq.start_stamp_ns)
    sm_at = _smoother_at(seq, sm, stamps)
    vs_sm = _pose_figures(poses, sm_at)
    vs_sm.update(_landmarks(track, sm.landmark_ids, sm.landmarks))
    nees = mean_nees(track.moment_poses, _smoother_at(seq, sm, track.moment_stamps_ns), track.moment_covs)
    vs_sm.update(nees_mean=nees[0], nees_count=nees[1])

    # filter after each epoch against iSAM2 at the epoch's keyframe (score's filter_vs_causal_reference)
    recent_from = end - int(th["recent_s"] * 1e9)
    vs_ca, vs_ca_recent = _versus_causal(seq, ca, track, recent_from)
    vs_ca.update(_landmarks(track, ca.landmark_ids, ca.landmarks))

    r = stamps > recent_from
    recent = _pose_figures(poses[r], sm_at[r])
    rm = track.moment_stamps_ns > recent_from
    nees_recent = mean_nees(
        track.moment_poses[rm], _smoother_at(seq, sm, track.moment_stamps_ns[rm]), track.moment_covs[rm]
    )
    ratio, dof = _chi2(seq, sm, refs.association)
    extent = _map_extent(sm)
    decide = {"nees": nees_recent[0], "position_m": recent.get("position_rmse_m"),
              "heading_rad": recent.get("heading_rmse_rad"), "poses": recent.get("poses", 0), "map_extent_m": extent,
              "chi2_ratio": ratio if refs.huber_k is None else None, "chi2_dof": dof}
    v, reasons = verdict(decide, th)

    truth_sections: dict[str, CrosscheckFigures | None] = {}
    if seq.truth_poses is not None and seq.truth_stamps_ns is not None and len(seq.truth_stamps_ns):
        ft = vs_truth(seq, poses, truth_at(seq, stamps),
                      mean_nees(track.moment_poses, truth_at(seq, track.moment_stamps_ns), track.moment_covs),
                      (track.landmark_ids, track.landmarks))
        truth_sections = {"smoother_vs_truth": _figures(smoother_vs_truth(seq, sm)), "filter_vs_truth": _figures(ft),
                          "reference_vs_truth": _figures(causal_vs_truth(seq, ca))}
    starts = refs.starts
    return CrosscheckReport(
        robot_id=robot_id,
        check_index=check_index,
        window_start_stamp_ns=int(seq.start_stamp_ns),
        stamp_ns=end,
        controls=seq.n_controls,
        epochs=seq.n_epochs,
        verdict=v,  # type: ignore[arg-type]
        reasons=reasons,
        filter_vs_smoother=CrosscheckFigures(**vs_sm),
        filter_vs_reference=CrosscheckFigures(**vs_ca),
        filter_vs_smoother_recent=CrosscheckFigures(**recent, nees_mean=nees_recent[0], nees_count=nees_recent[1]),
        filter_vs_reference_recent=CrosscheckFigures(**vs_ca_recent),
        **truth_sections,
        thresholds={k: float(x) for k, x in th.items()},
        smoother_final_error=json_float(sm.final_error),
        smoother_chi2_ratio=ratio,
        smoother_dof=dof,
        smoother_start_used=starts.start_used if starts is not None else "dead_reckoning",
        smoother_keyframes=int(sm.poses.shape[0]),
        map_extent_m=extent,
        duration_s=time.perf_counter() - t0,
        cpu_s=time.process_time() - c0,
    )


def check_recording(
    paths: Iterable[str | Path],
    *,
    robot_id: str | None = None,
    check_index: int = 0,
    smoother_options: dict[str, Any] | None = None,
    thresholds: Mapping[str, float] | None = None,
) -> CrosscheckReport:
    """:func:`check_prefix` over a session's recording so far (files oldest first), cut at its last map.

    The window is the inputs recorded before that map (the filter's state at the map); the track is the
    recorded ``/slam/estimate`` and ``/slam/map`` up to it. The smoother's ``filter`` start is the filter
    re-run over the window exactly as ``score`` runs it (the config's estimator, particles and seed), so
    the smoother's figures are ``score``'s over the same prefix (the live filter's path is not recorded
    with its epochs' stamps).
    """
    rec = read_recording(paths)
    cfg = rec.log.config
    assert cfg is not None
    seq = sequence_from_log(rec.log)
    final = None
    if cfg.seed is not None or not seq.has_ids:
        final = run_filter(seq, cfg.estimator, cfg.particles, int(cfg.seed or 0)).final
    return check_prefix(
        seq, track_from_messages(rec.estimates, rec.maps), robot_id=robot_id or cfg.robot_id, check_index=check_index,
        final=final, smoother_options=smoother_options, thresholds=thresholds,
    )
