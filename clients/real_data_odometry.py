"""The MRCLAM commands against Vicon, per window, and the heading floor of any causal estimate (docs/real-data.md).

Issue 13 (part 1) asks what limits a filter's heading on Dataset 6. Two measurements of a log
with robot truth, both from the data alone (no filter run):

- :func:`odometry_residuals`: over consecutive windows of ``window_s`` (1 s), the Vicon heading
  change minus the integrated yaw-rate command, and the Vicon displacement along the start
  heading minus the integrated speed command (the importer's commands, i.e. after its delay and
  any calibration). Reported: the robust std (1.4826 x MAD) and the median of each, the same per
  bin of the commanded turn ``|omega|`` (mean over the window) and of the commanded speed, the
  correlation of the residuals of windows ``lag`` apart (1, 2, 5, 10 windows), and the per-command
  std these spreads imply under the importers' model (each command perturbed independently:
  ``sigma = window std / sqrt(sum dt_i^2)``, :func:`clients.importers.mrclam_noise.estimate_noise`).
  Also the least-squares fit of the squared yaw residual on the squared commanded turn,
  ``e^2 = a^2 + (b |dtheta_cmd|)^2``: ``a`` the spread while not turning, ``b`` the relative
  error of a commanded turn.
- :func:`epoch_oracle_bound`: the heading and position error of an estimate scored after every
  control, as ``sofastslam score`` scores the filters (paper eq. 39), that is set to the Vicon
  pose itself at every observation epoch and dead-reckoned from the commands between epochs
  (``reference.keyframes``). No filter knows more at an epoch than the true pose, and between
  epochs it has only the commands, so its every-control RMSE is not below this one in expectation;
  in one run a filter's carried epoch errors can cancel part of the commands' error that follows
  (measured, with stronger oracles, by :mod:`clients.real_data_oracles`). Scored like the
  filters: raw against the Vicon pose within 10 ms, and after the SE(2) alignment
  (:func:`clients.real_data_heading.aligned_vs_truth`).

Written by hand (numpy): windowed residual statistics of this dataset's format; no library
computes them.
"""

from __future__ import annotations

import logging
from typing import Any

import numpy as np
from numpy.typing import NDArray

from estimators.angles import wrap
from estimators.sequence import Sequence
from reference import se2
from reference.keyframes import control_increments, dead_reckoning
from service.score_types import truth_at

from .importers.mrclam_noise import _interp_poses, _near_truth
from .real_data_heading import aligned_vs_truth

__all__ = ["odometry_residuals", "epoch_oracle_bound", "oracle_track", "oracle_anchors", "TURN_BINS", "SPEED_BINS", "LAGS"]

log = logging.getLogger(__name__)

#: Bins of the commanded turn |omega| [rad/s] (mean over a window) and of the commanded speed [m/s].
TURN_BINS: tuple[tuple[float, float], ...] = ((0.0, 0.01), (0.01, 0.05), (0.05, 0.1), (0.1, 0.2), (0.2, float("inf")))
SPEED_BINS: tuple[tuple[float, float], ...] = ((0.0, 0.03), (0.03, float("inf")))
#: Window lags of the residuals' correlation.
LAGS: tuple[int, ...] = (1, 2, 5, 10)
MIN_WINDOWS = 5


def _robust(e: NDArray[np.float64]) -> float | None:
    return float(1.4826 * np.median(np.abs(e - np.median(e)))) if e.size >= MIN_WINDOWS else None


def _stats(e: NDArray[np.float64]) -> dict[str, Any]:
    return {"windows": int(e.size), "robust_std": _robust(e), "median": float(np.median(e)) if e.size else None,
            "rms": float(np.sqrt(np.mean(e**2))) if e.size else None}


def _autocorr(e: NDArray[np.float64], ok: NDArray[np.bool_], lag: int) -> float | None:
    if e.size <= lag:
        return None
    both = ok[:-lag] & ok[lag:]
    a, b = e[:-lag][both], e[lag:][both]
    if a.size < MIN_WINDOWS or not (np.std(a) > 1e-12 and np.std(b) > 1e-12):
        return None  # too few pairs, or no spread to correlate
    return float(np.corrcoef(a, b)[0, 1])


def odometry_residuals(seq: Sequence, window_s: float = 1.0) -> dict[str, Any]:
    """The window residuals of the commands against the Vicon truth (module doc)."""
    if seq.truth_poses is None or seq.truth_stamps_ns is None or len(seq.truth_stamps_ns) < 2:
        raise ValueError("odometry_residuals: expected a sequence with truth poses")
    if not window_s > 0:
        raise ValueError(f"odometry_residuals: expected a window > 0 s, got {window_s!r}")
    ts = np.asarray(seq.truth_stamps_ns, dtype=np.int64)
    c = np.concatenate(([seq.start_stamp_ns], seq.control_stamps_ns)).astype(np.int64)
    dt = np.diff(c).astype(np.float64) * 1e-9
    u = np.asarray(seq.controls, dtype=np.float64)

    def cum(x: NDArray[np.float64]) -> NDArray[np.float64]:
        return np.concatenate(([0.0], np.cumsum(x)))

    lo, hi = max(int(ts[0]), int(c[0])), min(int(ts[-1]), int(c[-1]))
    g = np.arange(lo, hi, int(round(window_s * 1e9)), dtype=np.int64)
    if g.size < MIN_WINDOWS + 1:
        raise ValueError(f"odometry_residuals: expected at least {MIN_WINDOWS + 1} windows of {window_s} s inside the truth")
    x, cx = (g - c[0]).astype(np.float64), (c - c[0]).astype(np.float64)

    def over_windows(per_control: NDArray[np.float64]) -> NDArray[np.float64]:
        return np.diff(np.interp(x, cx, cum(per_control)))

    dth_cmd = over_windows(u[:, 1] * dt)
    turn = over_windows(np.abs(u[:, 1]) * dt) / window_s
    # commanded displacement along the window's start heading: sum v dt cos(theta_mid - theta_start)
    th_c = cum(u[:, 1] * dt)
    mid = th_c[:-1] + 0.5 * u[:, 1] * dt
    th0 = np.interp(x[:-1], cx, th_c)
    dist_cmd = np.cos(th0) * over_windows(u[:, 0] * dt * np.cos(mid)) + np.sin(th0) * over_windows(u[:, 0] * dt * np.sin(mid))
    sum_dt2 = over_windows(dt**2)
    p = _interp_poses(ts, np.asarray(seq.truth_poses, dtype=np.float64), g)
    near = _near_truth(ts, g)
    ok = near[1:] & near[:-1]
    d = p[1:, :2] - p[:-1, :2]
    along = np.cos(p[:-1, 2]) * d[:, 0] + np.sin(p[:-1, 2]) * d[:, 1]
    e_w = wrap(np.diff(np.unwrap(p[:, 2])) - dth_cmd)
    e_v = along - dist_cmd
    scale = float(np.sqrt(np.median(sum_dt2[ok]))) if ok.any() else float("nan")
    ew, ev, tw, sv, dc = e_w[ok], e_v[ok], turn[ok], np.abs(dist_cmd[ok]) / window_s, np.abs(dth_cmd[ok])

    def bins(sel_of: NDArray[np.float64], edges: tuple[tuple[float, float], ...]) -> list[dict[str, Any]]:
        out = []
        for a, b in edges:
            s = (sel_of >= a) & (sel_of < b)
            out.append({"from": a, "to": None if not np.isfinite(b) else b, "yaw": _stats(ew[s]), "speed": _stats(ev[s])})
        return out

    fit: dict[str, Any] = {"a_rad": None, "b": None}
    if ew.size >= MIN_WINDOWS:
        A = np.column_stack([np.ones(ew.size), dc**2])
        (a2, b2), *_ = np.linalg.lstsq(A, ew**2, rcond=None)
        fit = {"a_rad": float(np.sqrt(max(a2, 0.0))), "b": float(np.sqrt(max(b2, 0.0)))}
    yaw, speed = _stats(ew), _stats(ev)
    return {
        "window_s": float(window_s),
        "windows": int(ew.size),
        "per_command_scale_s": scale,
        "yaw": yaw,
        "speed": speed,
        "per_command_sigma": {
            "omega_radps": None if yaw["robust_std"] is None else yaw["robust_std"] / scale,
            "v_mps": None if speed["robust_std"] is None else speed["robust_std"] / scale,
        },
        "turn_bins": bins(tw, TURN_BINS),
        "speed_bins": bins(sv, SPEED_BINS),
        "autocorrelation": {"lags": list(LAGS), "yaw": [_autocorr(e_w, ok, k) for k in LAGS],
                            "speed": [_autocorr(e_v, ok, k) for k in LAGS]},
        "yaw_fit": fit,
    }


def oracle_anchors(seq: Sequence) -> tuple[NDArray[np.int64], NDArray[np.float64], NDArray[np.int64]]:
    """The oracle's resets: ``anchor_idx`` (K + 1,), the number of controls done at the start (0) and at each
    observation epoch inside the truth (within 50 ms of a truth stamp); ``anchor_pose`` (K + 1, 3), the initial
    pose and the Vicon pose (interpolated) at those epochs; ``j`` (N,), the anchor of the pose after control
    n = 1..N (the last anchor with ``anchor_idx <= n``)."""
    if seq.truth_poses is None or seq.truth_stamps_ns is None or len(seq.truth_stamps_ns) < 2:
        raise ValueError("epoch oracle: expected a sequence with truth poses")
    ts = np.asarray(seq.truth_stamps_ns, dtype=np.int64)
    ep = np.asarray(seq.epoch_stamps_ns, dtype=np.int64)
    ep = ep[_near_truth(ts, ep) & (ep >= ts[0]) & (ep <= ts[-1])]
    # controls done by each epoch (the part of a control that straddles an epoch, <= 15 ms, is ignored)
    k_ep = np.searchsorted(np.asarray(seq.control_stamps_ns, dtype=np.int64), ep, side="right")
    anchor_idx = np.concatenate(([0], k_ep)).astype(np.int64)
    anchor_pose = np.vstack([np.asarray(seq.initial_pose, dtype=np.float64)[None, :],
                             _interp_poses(ts, np.asarray(seq.truth_poses, dtype=np.float64), ep)])
    n = np.arange(1, seq.n_controls + 1)
    j = (np.searchsorted(anchor_idx, n, side="right") - 1).astype(np.int64)
    return anchor_idx, anchor_pose, j


def oracle_track(seq: Sequence) -> NDArray[np.float64]:
    """The pose after every control (N, 3): reset to the Vicon pose (interpolated) at each observation epoch
    inside the truth, dead-reckoned from the commands in between (module doc; :func:`oracle_anchors`)."""
    anchor_idx, anchor_pose, j = oracle_anchors(seq)
    dr = dead_reckoning(seq.initial_pose, control_increments(seq))  # (N + 1, 3): after 0..N controls
    n = np.arange(1, seq.n_controls + 1)
    return se2.compose(anchor_pose[j], se2.between(dr[anchor_idx[j]], dr[n]))


def epoch_oracle_bound(seq: Sequence) -> dict[str, Any]:
    """Heading and position RMSE of :func:`oracle_track` after every control, raw (truth within 10 ms) and
    after the SE(2) alignment; with the share of the run more than 5 s and 20 s after the last epoch."""
    track = oracle_track(seq)
    truth = truth_at(seq, seq.control_stamps_ns)
    ok = np.isfinite(truth).all(1)
    e_h = wrap(track[ok, 2] - truth[ok, 2])
    e_p = np.hypot(*(track[ok, :2] - truth[ok, :2]).T)
    ep = np.asarray(seq.epoch_stamps_ns, dtype=np.int64)
    cs = np.asarray(seq.control_stamps_ns, dtype=np.int64)[ok]
    last = np.searchsorted(ep, cs, side="right") - 1
    anchor = np.where(last >= 0, ep[np.maximum(last, 0)] if ep.size else 0, seq.start_stamp_ns)
    since = (cs - anchor) * 1e-9
    a = aligned_vs_truth(track, truth)
    return {
        "position_rmse_m": float(np.sqrt(np.mean(e_p**2))),
        "heading_rmse_rad": float(np.sqrt(np.mean(e_h**2))),
        "position_aligned_rmse_m": None if a is None else a["position_rmse_m"],
        "heading_aligned_rmse_rad": None if a is None else a["heading_rmse_rad"],
        "share_over_5s_since_epoch": float(np.mean(since > 5.0)),
        "share_over_20s_since_epoch": float(np.mean(since > 20.0)),
        "longest_gap_s": float(since.max()) if since.size else None,
    }
