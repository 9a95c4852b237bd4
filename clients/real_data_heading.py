"""Heading checks of an MRCLAM log against its Vicon truth, and SE(2)-aligned errors (docs/real-data.md).

Issue 13 asks whether the heading errors on Dataset 6 come from the data handling. For a log
with robot truth, :func:`heading_checks` measures what could make every estimate's heading wrong
by a constant or systematic amount:

- ``motion_offset``: the Vicon heading against the direction of the Vicon path's velocity while
  driving straight (2 s windows, heading change < 0.02 rad, at least 0.1 m travelled): a
  constant offset would mean the marker frame is rotated against the body frame;
- ``yaw_rate_lag``: the lag that maximises the cross-correlation of the Vicon yaw rate with the
  (imported, i.e. delayed) yaw-rate command (0.05 s grid): 0 when the truth and the commands are
  time-aligned;
- ``yaw_rate_fit``: least squares of the Vicon heading change over 5 s windows on the integrated
  command and the time, ``dtheta = scale * int(omega) + bias * T``: a systematic error of the
  commands (a scale and a drift, the same for every seed and every estimator);
- ``speed_fit``: the Vicon distance (chord) over 1 s windows against the integrated speed command (scale);
- the bearing bias against the Vicon pose and the true map is in
  ``clients.real_data_noise.noise_validation``.

:func:`aligned_vs_truth` scores a pose track after the SE(2) alignment (``reference.metrics.ate``,
native 2-D Umeyama on the positions) of the track onto the truth: position and heading RMSE after
the *same* transform, and the transform's rotation. The run is anchored only at its first pose;
the heading of the whole solution (path and map) against the Vicon frame is set by the dead
reckoning before the first landmarks are mapped, which no later observation corrects (a rotated
path with a rotated map explains every range and bearing equally well). The alignment removes
that one rotation, as the landmark RMSE's alignment does for the map.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np
from numpy.typing import NDArray

from estimators.angles import wrap
from estimators.sequence import Sequence
from reference import metrics as M
from reference.errors import MetricInputError

from .importers.mrclam_noise import _interp_poses, _near_truth

__all__ = ["aligned_vs_truth", "heading_checks", "motion_offset", "yaw_rate_lag", "yaw_rate_fit", "speed_fit"]

GRID_NS = 50_000_000


def aligned_vs_truth(poses: NDArray[np.float64], truth: NDArray[np.float64]) -> dict[str, Any] | None:
    """Position and heading RMSE of ``poses`` (N, 3) after the SE(2) alignment of their positions onto
    ``truth`` (N, 3; NaN rows: no pair), and the alignment's rotation and translation; None if fewer
    than two rows pair."""
    p, t = np.asarray(poses, dtype=np.float64), np.asarray(truth, dtype=np.float64)
    ok = np.isfinite(p).all(1) & np.isfinite(t).all(1)
    if int(ok.sum()) < 2:
        return None
    try:
        a = M.ate(p[ok], t[ok], align=True)
    except MetricInputError:
        return None
    return {
        "position_rmse_m": float(a.rmse),
        "heading_rmse_rad": float(a.heading_rmse),
        "rotation_rad": float(a.transform.theta),
        "translation_m": float(np.hypot(*a.transform.t)),
        "pairs": int(ok.sum()),
    }


def _grid(seq: Sequence) -> tuple[NDArray[np.int64], NDArray[np.float64], NDArray[np.bool_]]:
    """0.05 s grid inside the truth's and the commands' span, the truth interpolated there, and
    which grid points are within 50 ms of a truth stamp (no gap bridged)."""
    assert seq.truth_stamps_ns is not None and seq.truth_poses is not None
    ts = np.asarray(seq.truth_stamps_ns, dtype=np.int64)
    lo, hi = max(int(ts[0]), int(seq.start_stamp_ns)), min(int(ts[-1]), int(seq.control_stamps_ns[-1]))
    g = np.arange(lo, hi, GRID_NS, dtype=np.int64)
    return g, _interp_poses(ts, np.asarray(seq.truth_poses, dtype=np.float64), g), _near_truth(ts, g)


def motion_offset(seq: Sequence, window_s: float = 2.0) -> dict[str, Any]:
    """Median and robust std of ``wrap(direction of the Vicon velocity - Vicon heading)`` over straight
    forward windows (module doc)."""
    g, p, near = _grid(seq)
    k = max(1, int(round(window_s * 1e9 / GRID_NS)))
    th = np.unwrap(p[:, 2])
    dx, dy, dth = p[k:, 0] - p[:-k, 0], p[k:, 1] - p[:-k, 1], th[k:] - th[:-k]
    ok = near[k:] & near[:-k] & (np.abs(dth) < 0.02) & (np.hypot(dx, dy) > 0.1)
    off = wrap(np.arctan2(dy, dx) - 0.5 * (th[k:] + th[:-k]))[ok]
    fwd = off[np.abs(off) < math.pi / 2]
    if fwd.size == 0:
        return {"windows": 0, "median_rad": None, "robust_std_rad": None}
    med = float(np.median(fwd))
    return {"windows": int(fwd.size), "median_rad": med, "robust_std_rad": float(1.4826 * np.median(np.abs(fwd - med)))}


def _command_omega_on(seq: Sequence, g: NDArray[np.int64]) -> NDArray[np.float64]:
    """The held yaw-rate command in force at each grid stamp (control i acts up to its stamp)."""
    i = np.clip(np.searchsorted(seq.control_stamps_ns, g, side="left"), 0, seq.n_controls - 1)
    return np.asarray(seq.controls[i, 1], dtype=np.float64)


def yaw_rate_lag(seq: Sequence, max_lag_s: float = 0.5) -> dict[str, Any]:
    """The lag (seconds; positive: the truth follows the commands) of the cross-correlation maximum
    between the Vicon yaw rate and the yaw-rate command on a 0.05 s grid, and the correlation there."""
    g, p, near = _grid(seq)
    rate = np.diff(np.unwrap(p[:, 2])) / (GRID_NS * 1e-9)
    okr = near[1:] & near[:-1]
    cmd = _command_omega_on(seq, g[:-1] + GRID_NS // 2)
    m = int(round(max_lag_s * 1e9 / GRID_NS))
    best: tuple[float, int] = (-2.0, 0)
    for lag in range(-m, m + 1):
        a, b, ok = (rate[lag:], cmd[: rate.size - lag], okr[lag:]) if lag >= 0 else (rate[:lag], cmd[-lag:], okr[:lag])
        if int(ok.sum()) < 10:
            continue
        c = float(np.corrcoef(a[ok], b[ok])[0, 1])
        if c > best[0]:
            best = (c, lag)
    return {"lag_s": round(best[1] * GRID_NS * 1e-9, 3), "correlation": best[0]}


def yaw_rate_fit(seq: Sequence, window_s: float = 5.0) -> dict[str, Any]:
    """``dtheta_vicon = scale * int(omega_cmd) + bias * T`` over windows of ``window_s`` (least squares),
    with the rms window error before (scale 1, bias 0) and after the fit."""
    assert seq.truth_stamps_ns is not None and seq.truth_poses is not None
    ts = np.asarray(seq.truth_stamps_ns, dtype=np.int64)
    c = np.concatenate(([seq.start_stamp_ns], seq.control_stamps_ns)).astype(np.int64)
    cum = np.concatenate(([0.0], np.cumsum(seq.controls[:, 1] * np.diff(c) * 1e-9)))
    lo, hi = max(int(ts[0]), int(c[0])), min(int(ts[-1]), int(c[-1]))
    g = np.arange(lo, hi, int(window_s * 1e9), dtype=np.int64)
    near = _near_truth(ts, g)
    th = np.unwrap(_interp_poses(ts, np.asarray(seq.truth_poses, dtype=np.float64), g)[:, 2])
    ok = near[1:] & near[:-1]
    y = np.diff(th)[ok]
    w = np.diff(np.interp((g - c[0]).astype(np.float64), (c - c[0]).astype(np.float64), cum))[ok]
    if y.size < 3:
        return {"windows": int(y.size), "scale": None, "bias_radps": None, "rms_before_rad": None, "rms_after_rad": None}
    A = np.column_stack([w, np.full(y.size, window_s)])
    (scale, bias), *_ = np.linalg.lstsq(A, y, rcond=None)
    return {
        "windows": int(y.size),
        "scale": float(scale),
        "bias_radps": float(bias),
        "rms_before_rad": float(np.sqrt(np.mean((y - w) ** 2))),
        "rms_after_rad": float(np.sqrt(np.mean((y - A @ np.array([scale, bias])) ** 2))),
        "net_vicon_rad": float(y.sum()),
        "net_command_rad": float(w.sum()),
    }


def speed_fit(seq: Sequence, window_s: float = 1.0) -> dict[str, Any]:
    """``distance_vicon = scale * int(|v_cmd|)`` over windows of ``window_s`` (least squares through 0).
    The Vicon distance is the chord between the window's ends: summing the 0.05 s steps would add the
    Vicon jitter to every step, and the chord of a 1 s arc at these speeds and yaw rates is within
    0.2 % of its length."""
    g, p, near = _grid(seq)
    k = max(1, int(round(window_s * 1e9 / GRID_NS)))
    idx = np.arange(0, g.size, k)
    c = np.concatenate(([seq.start_stamp_ns], seq.control_stamps_ns)).astype(np.int64)
    cum = np.concatenate(([0.0], np.cumsum(np.abs(seq.controls[:, 0]) * np.diff(c) * 1e-9)))
    w = np.diff(np.interp((g[idx] - c[0]).astype(np.float64), (c - c[0]).astype(np.float64), cum))
    d = np.hypot(np.diff(p[idx, 0]), np.diff(p[idx, 1]))
    keep = near[idx][1:] & near[idx][:-1] & (w > 0)
    if int(keep.sum()) < 3:
        return {"windows": int(keep.sum()), "scale": None}
    return {"windows": int(keep.sum()), "scale": float(d[keep] @ w[keep] / (w[keep] @ w[keep]))}


def heading_checks(seq: Sequence) -> dict[str, Any]:
    """:func:`motion_offset`, :func:`yaw_rate_lag`, :func:`yaw_rate_fit` and :func:`speed_fit` of a log
    with truth poses."""
    if seq.truth_poses is None or seq.truth_stamps_ns is None or len(seq.truth_stamps_ns) < 2:
        raise ValueError("heading_checks: expected a sequence with truth poses")
    return {"motion_offset": motion_offset(seq), "yaw_rate_lag": yaw_rate_lag(seq), "yaw_rate_fit": yaw_rate_fit(seq),
            "speed_fit": speed_fit(seq)}
