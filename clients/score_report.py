"""The human summary of a score report (``sofastslam score`` and ``sofastslam evaluate``).

The report is :func:`service.scoring.score_log`'s dictionary (its fields: service/scoring.py's module doc and
docs/design.md, "Reference and scoring").
Lengths in metres, headings in degrees, times in seconds, NEES without unit (docs/cli.md).
Standard library only: ``evaluate`` prints this without importing the estimators.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

from clients.format import MISSING, degrees, metres, num, plural, seconds, table

__all__ = ["report_lines", "START_NAMES"]

#: the batch smoother's initial guesses, as ``service.scoring.reference_starts`` names them
START_NAMES = {"dead_reckoning": "dead reckoning", "causal": "iSAM2 pass", "filter": "filter's best particle"}

_VS_TRUTH = (
    ("filter", "filter_vs_truth"),
    ("batch smoother (GTSAM)", "reference_vs_truth"),
    ("causal iSAM2 (GTSAM)", "causal_reference_vs_truth"),
    ("dead reckoning", "dead_reckoning_vs_truth"),
)


def _get(d: Mapping[str, Any] | None, *keys: str) -> Any:
    for k in keys:
        if not isinstance(d, Mapping):
            return None
        d = d.get(k)
    return d


def _count(d: Mapping[str, Any], key: str, word: str) -> str:
    v = d.get(key)
    return plural(v, word) if isinstance(v, int) else f"{MISSING} {word}s"


def _truth_table(report: Mapping[str, Any]) -> list[str]:
    rows = []
    for name, key in _VS_TRUTH:
        r = report.get(key)
        if not r:
            continue
        rows.append([
            name,
            metres(r.get("position_rmse_m")),
            degrees(r.get("heading_rmse_rad")),
            metres(r.get("final_position_error_m")),
            metres(r.get("ate_aligned_rmse_m")),
            metres(r.get("landmark_rmse_m")),
            num(r.get("nees_pose_mean"), 3),
        ])
    if not rows:
        return ["against truth: the log has no truth"]
    return ["against truth:", *table(
        ["", "pos RMSE [m]", "heading RMSE [deg]", "final error [m]", "aligned ATE [m]", "map RMSE [m]", "pose NEES [-]"],
        rows, indent="  ",
    )]


def _cross_table(report: Mapping[str, Any]) -> list[str]:
    fr = report.get("filter_vs_reference") or {}
    fc = report.get("filter_vs_causal_reference") or {}
    diff = fr.get("final_pose_difference") or {}
    rows = [
        ["filter vs batch smoother", metres(fr.get("path_rmse_m")), metres(diff.get("position_m")),
         degrees(diff.get("dtheta_rad")), metres(fr.get("landmark_rmse_m")), num(fr.get("nees_final_pose"), 3)],
        ["filter vs causal iSAM2", metres(fc.get("position_rmse_m")), MISSING, MISSING, MISSING, MISSING],
    ]
    return [
        "against each other (the filter vs the GTSAM references over the same data):",
        *table(["", "path RMSE [m]", "final pos diff [m]", "final heading diff [deg]", "map RMSE [m]",
                "final pose NEES [-]"], rows, indent="  "),
        "  (filter vs iSAM2: the filter's pose after each observation epoch against iSAM2's causal estimate there)",
    ]


def _smoother_lines(report: Mapping[str, Any]) -> list[str]:
    sm = report.get("smoother") or {}
    lines = []
    starts = sm.get("starts") or {}
    if len(starts) == 1:
        ((name, err),) = starts.items()
        lines.append(
            f"batch smoother: one initial guess, {START_NAMES.get(name, name)}; final graph error "
            f"(1/2 sum of squared whitened residuals) {'failed' if err is None else num(err)}"
        )
    elif starts:
        used = sm.get("start_used")
        tried = ", ".join(
            f"{START_NAMES.get(k, k)} {'failed' if v is None else num(v)}" for k, v in starts.items()
        )
        lines.append(
            f"batch smoother: solved from {len(starts)} initial guesses and kept the one with the lowest final "
            f"graph error, {START_NAMES.get(used, used)}"
        )
        lines.append(f"  final graph error (1/2 sum of squared whitened residuals) per start: {tried}")
    elif sm:
        lines.append(f"batch smoother: one start (dead reckoning), final graph error {num(sm.get('final_error'))}")
    if sm:
        huber = sm.get("huber_k")
        lines.append(
            f"  {_count(sm, 'keyframes', 'keyframe')}, {_count(sm, 'landmarks', 'landmark')}, "
            f"{_count(sm, 'factors', 'factor')}, {_count(sm, 'iterations', 'iteration')}; robust loss: {'Huber k = ' + num(huber, trim=True) if huber else 'none'}"
        )
    return lines


def _timing_lines(report: Mapping[str, Any]) -> list[str]:
    t = report.get("timing") or {}
    dur = t.get("log_duration_s")
    rows = []
    for name, key in (("filter", "filter_wall_time_s"), ("batch smoother", "smoother_wall_time_s"),
                      ("causal iSAM2", "causal_reference_wall_time_s")):
        wall = t.get(key)
        rtf = None if wall is None or dur is None or wall <= 0 else dur / wall
        rows.append([name, seconds(wall), num(rtf, 3)])
    lines = [f"wall time (log duration {seconds(dur)} s):",
             *table(["", "wall time [s]", "real-time factor [-]"], rows, indent="  ")]
    if t.get("filter_compile_time_s") is not None:
        lines.append(f"  (filter compile and warm-up {seconds(t['filter_compile_time_s'])} s, not counted)")
    return lines


def _divergence_lines(report: Mapping[str, Any]) -> list[str]:
    """The divergence signal (estimators.divergence, docs/real-data.md), when the report has it."""
    d = report.get("divergence")
    if not isinstance(d, Mapping):
        return []
    rule = d.get("rule") or {}
    head = (f"divergence: NIS window of {rule.get('window', MISSING)} updates against its "
            f"{num(100 * rule['p'], trim=True) if isinstance(rule.get('p'), (int, float)) else MISSING} % chi2 band")
    if d.get("diverged"):
        spans = d.get("spans") or []
        first = d.get("first_divergence_s")
        lines = [
            f"{head}: DIVERGED from {seconds(first)} s (above the band for {rule.get('persist', MISSING)} consecutive updates), "
            f"{num(100 * d['diverged_fraction'], 3)} % of the updates"
            if isinstance(d.get("diverged_fraction"), (int, float)) else f"{head}: DIVERGED",
        ]
        if spans:
            shown = ", ".join(f"{seconds(a)}-{seconds(b)} s" for a, b in spans[:5])
            lines.append(f"  diverged over {plural(len(spans), 'span')}: {shown}{' ...' if len(spans) > 5 else ''}")
    else:
        lines = [f"{head}: not diverged"]
    lines.append(
        f"  mean NIS per innovation {num(d.get('mean_nis'), 3)} (2 if consistent); window above the band "
        f"{num(None if d.get('fraction_above') is None else 100 * d['fraction_above'], 3)} % of the updates, below "
        f"{num(None if d.get('fraction_below') is None else 100 * d['fraction_below'], 3)} %"
    )
    return lines


def report_lines(report: Mapping[str, Any], *, log_name: str | None = None) -> list[str]:
    """The human summary of a score report. ``log_name`` replaces the report's own file name
    (a remote evaluation stores the upload under a name of its own)."""
    log = report.get("log") or {}
    seq = report.get("sequence") or {}
    sha = str(log.get("sha256") or "")[:12] or MISSING
    lines = [
        f"log        {log_name or log.get('path') or MISSING}  (sha256 {sha}): {seq.get('n_controls', MISSING)} controls, "
        f"{seq.get('n_epochs', MISSING)} observation epochs, {seq.get('n_observations', MISSING)} observations",
        f"estimator  {report.get('estimator')}, M = {report.get('particles')} particles, seed {report.get('seed')}; "
        f"association: {report.get('association')}",
        "",
        *_truth_table(report),
        "",
        *[*_divergence_lines(report), ""][: None if report.get("divergence") else 0],  # a lost filter, seen first
        *_cross_table(report),
        "",
        *_smoother_lines(report),
        "",
        *_timing_lines(report),
    ]
    return lines
