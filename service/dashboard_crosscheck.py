"""The GTSAM cross-check of a live session as the dashboard shows it (issue 16; docs/dashboard.md).

The session manager's ``crosscheck_latest(robot_id)`` gives a robot's latest
:class:`service.messages_crosscheck.CrosscheckReport` (or None). :func:`crosscheck_source` is the one
place that checks the manager has it (a service without the live cross-check has not), and
:func:`crosscheck_frame` turns a report into the JSON the page draws: the verdict and its reasons, the
figures of the filter against the batch smoother, the causal iSAM2 reference and truth (positions in
metres, headings in degrees), the check's window, and its age (wall seconds since the dashboard first
saw it, and stream seconds between the check's last input and the robot's latest pose).
"""

from __future__ import annotations

import logging
import math
from collections.abc import Callable
from typing import Any

__all__ = ["FIGURE_KEYS", "crosscheck_frame", "crosscheck_key", "crosscheck_source"]

log = logging.getLogger(__name__)

#: comparisons of a report, in the page's row order: (report attribute, label)
FIGURE_KEYS: tuple[tuple[str, str], ...] = (
    ("filter_vs_smoother", "filter vs GTSAM smoother"),
    ("filter_vs_reference", "filter vs causal iSAM2"),
    ("filter_vs_truth", "filter vs truth"),
    ("smoother_vs_truth", "smoother vs truth"),
    ("reference_vs_truth", "iSAM2 vs truth"),
)


def crosscheck_source(manager: Any) -> Callable[[str], Any] | None:
    """``manager.crosscheck_latest`` when the service runs live cross-checks, else None (then the page
    says the cross-check is off): a manager without the method, or one whose ``crosscheck`` host is None
    (``serve --crosscheck-every 0``, or no recording: docs/crosscheck-live.md)."""
    fn = getattr(manager, "crosscheck_latest", None)
    if not callable(fn) or getattr(manager, "crosscheck", True) is None:
        return None
    return fn


def crosscheck_key(report: Any) -> tuple[int, int, int] | None:
    """What identifies one check of one session (a new session starts again at check 0)."""
    if report is None:
        return None
    return (report.check_index, report.window_start_stamp_ns, report.stamp_ns)


def _deg(rad: float | None) -> float | None:
    return None if rad is None else math.degrees(rad)


def _figures(f: Any) -> dict[str, Any] | None:
    if f is None:
        return None
    return {
        "position_rmse_m": f.position_rmse_m,
        "heading_rmse_deg": _deg(f.heading_rmse_rad),
        "final_position_error_m": f.final_position_error_m,
        "final_heading_error_deg": _deg(f.final_heading_error_rad),
        "landmark_rmse_m": f.landmark_rmse_m,
        "landmarks_matched": f.landmarks_matched,
        "nees_mean": f.nees_mean,
        "nees_count": f.nees_count,
        "poses": f.poses,
    }


def crosscheck_frame(report: Any, *, age_s: float, live_stamp_ns: int | None) -> dict[str, Any]:
    """The page's view of ``report``: ``verdict``, ``reasons``, ``check_index``, the window
    (``window_start_s``, ``stamp_s`` in stream seconds, ``controls``, ``epochs``), ``figures`` (one
    entry per :data:`FIGURE_KEYS` comparison the report has: ``label`` and the figures, headings in
    degrees), ``age_s`` (wall seconds since first seen), ``behind_s`` (stream seconds from the check's
    last input to ``live_stamp_ns``; None without a live pose) and ``duration_s`` of the check."""
    figures = []
    for key, label in FIGURE_KEYS:
        f = _figures(getattr(report, key, None))
        if f is not None:
            figures.append({"key": key, "label": label, **f})
    behind = None if live_stamp_ns is None else max(live_stamp_ns - report.stamp_ns, 0) / 1e9
    return {
        "verdict": report.verdict,
        "reasons": list(report.reasons),
        "check_index": report.check_index,
        "window_start_s": report.window_start_stamp_ns / 1e9,
        "stamp_s": report.stamp_ns / 1e9,
        "controls": report.controls,
        "epochs": report.epochs,
        "figures": figures,
        "age_s": max(age_s, 0.0),
        "behind_s": behind,
        "duration_s": report.duration_s,
    }
