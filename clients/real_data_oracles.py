"""Optimistic causal bounds on the heading (and position) error after every control (docs/real-data.md).

Issue 13 (part 1) asks whether a causal filter can reach 0.1 rad aligned heading RMSE on every
robot of MRCLAM Dataset 6, scored after every control (paper eq. 39) as ``sofastslam score``
scores the filters. Each oracle below knows the Vicon pose at every observation epoch (the
reset of :func:`clients.real_data_odometry.oracle_anchors`) and carries it through the gaps
with the commands, given more knowledge of the commands than a filter has:

- ``epoch``: the commands as imported (:func:`clients.real_data_odometry.epoch_oracle_bound`);
- ``in_sample``: the commands calibrated by the constant ``v' = a v``, ``omega' = b omega + c``
  and an extra delay ``d`` fitted **on the robot's own Vicon** to minimise this oracle's own
  heading error (least squares, exact for (b, c) at each delay since the heading after control n
  is ``theta_anchor + b Omega_n + c T_n``, ``Omega_n`` and ``T_n`` the commanded turn and the time
  since the anchor; ``a`` by least squares on the displacement since the anchor, linear in ``a``;
  ``d`` on a grid): no constant calibration of these commands does better on this robot;
- ``in_sample_offset``: the same with a free constant heading offset added (fitted with (b, c)):
  the oracle's error minus its mean, a lower bound on what any SE(2) rotation of a solution can
  remove (see below);
- ``causal``: a time-varying calibration, ``(b_k, c_k)`` refitted at every epoch k on the Vicon
  up to that epoch only (over the last ``W`` seconds; the oracle's own error since each earlier
  anchor, the same least squares) and used until the next epoch: causal in the truth, so it is
  what an online yaw-rate scale/bias state could at best learn (it would have the filter's poses,
  not Vicon's). A prior of (1, 0) worth about one control (``RIDGE``) keeps the first fits
  defined. ``W`` from :data:`CAUSAL_WINDOWS_S`, the best kept (in sample, optimistic).

Each is scored like the filters: heading and position RMSE against the Vicon pose within 10 ms
(``service.score_types.truth_at``), the heading error's mean and its standard deviation (the
RMSE after the best constant heading offset), and the errors after the SE(2) alignment of the
track onto Vicon (:func:`clients.real_data_heading.aligned_vs_truth`).

Why these bound a causal filter, and where one can beat them (:func:`filter_against_oracle`
measures it on a run): between epochs a filter's mean heading moves by the commands, so its
error after control n is ``eps_k + o_n``, ``eps_k`` its error at the last epoch k and ``o_n`` the
``epoch`` oracle's. The mean square is ``mean(eps^2) + mean(o^2) + 2 mean(eps o)``; it is below
the oracle's only if ``eps_k`` anticipates the commands' error of the gap that follows, which a
causal estimate can do only as far as that error is predictable from the past (what ``causal``
measures with a perfect past). After the SE(2) alignment a constant rotation ``phi`` of the
whole solution is taken out as well: the aligned heading RMSE is at least the standard deviation
of ``eps + o`` (the minimum over every constant ``phi``), which with the cross term at zero is at
least ``std(o)``, the ``in_sample_offset`` figure at the in-sample calibration. The oracle's own
alignment removes almost nothing (its positions are reset at every epoch, so its track is not
rotated), while a filter whose map has turned with its heading has that rotation removed: that
is how robot 4's SOFastSLAM median (0.094 rad aligned) is below the ``epoch`` oracle (0.099) and
not below its standard deviation.

Written by hand (numpy): the oracles are closed-form least squares over this dataset's resets;
no library computes them.
"""

from __future__ import annotations

import dataclasses
import logging
from typing import Any

import numpy as np
from numpy.typing import NDArray

from estimators.angles import wrap
from estimators.sequence import Sequence
from service.score_types import truth_at

from .importers.mrclam_noise import _interp_poses
from .real_data_heading import aligned_vs_truth
from .real_data_odometry import oracle_anchors, oracle_track

__all__ = ["oracle_bounds", "in_sample_calibration", "causal_calibration", "segment_bound", "filter_against_oracle",
           "shifted", "track_errors", "causal_track", "DELAY_GRID_S", "CAUSAL_WINDOWS_S", "RIDGE"]

log = logging.getLogger(__name__)

#: Extra command delays [s] scanned by the in-sample fit, on top of the sequence's own.
DELAY_GRID_S: tuple[float, ...] = tuple(round(-0.2 + 0.02 * i, 2) for i in range(31))
#: Trailing windows [s] of the causal refit (inf: all of the past).
CAUSAL_WINDOWS_S: tuple[float, ...] = (30.0, 60.0, 120.0, 300.0, float("inf"))
#: Prior of the causal fit towards (b, c) = (1, 0): weights on (b - 1)^2 [rad^2] and c^2 [s^2], about one control's.
RIDGE: tuple[float, float] = (1.0, 100.0)
#: Multiples of :data:`RIDGE` tried by the causal fit (the strongest stays near the uncalibrated oracle).
RIDGE_SCALES: tuple[float, ...] = (1.0, 1e2, 1e4)


def _cum0(x: NDArray[np.float64]) -> NDArray[np.float64]:
    return np.concatenate(([0.0], np.cumsum(x)))


def shifted(seq: Sequence, extra_delay_s: float) -> Sequence:
    """``seq`` with every command acting ``extra_delay_s`` later (start stamp too; the initial pose is the Vicon
    pose interpolated at the new start, the first truth pose if it is earlier), as if imported with that much
    more ``command_delay_s``."""
    if extra_delay_s == 0.0:
        return seq
    if seq.truth_poses is None or seq.truth_stamps_ns is None:
        raise ValueError("shifted: expected a sequence with truth poses (the new start's pose)")
    d = int(round(extra_delay_s * 1e9))
    start = int(seq.start_stamp_ns) + d
    ts = np.asarray(seq.truth_stamps_ns, dtype=np.int64)
    pose0 = _interp_poses(ts, np.asarray(seq.truth_poses, dtype=np.float64), np.array([start], dtype=np.int64))[0]
    return dataclasses.replace(seq, start_stamp_ns=start, control_stamps_ns=np.asarray(seq.control_stamps_ns) + d,
                               initial_pose=pose0)


def _recalibrated(seq: Sequence, a: float | NDArray[np.float64], b: float | NDArray[np.float64],
                  c: float | NDArray[np.float64]) -> Sequence:
    u = np.asarray(seq.controls, dtype=np.float64)
    return dataclasses.replace(seq, controls=np.column_stack([a * u[:, 0], b * u[:, 1] + c]))


def _features(seq: Sequence) -> dict[str, Any]:
    """Per control n = 1..N: commanded turn ``om`` (and its left and right parts ``om_l``, ``om_r``) and time ``t``
    since the anchor, the true heading change ``D`` since it (from the imported commands' oracle error), the scored
    mask, the anchors and the truth."""
    anchor_idx, anchor_pose, j = oracle_anchors(seq)
    dt = seq.dts()
    w = np.asarray(seq.controls, dtype=np.float64)[:, 1]
    n = np.arange(1, seq.n_controls + 1)
    a = anchor_idx[j]

    def since(x: NDArray[np.float64]) -> NDArray[np.float64]:
        c = _cum0(x)
        return c[n] - c[a]

    om, om_l, t = since(w * dt), since(np.maximum(w, 0.0) * dt), since(dt)
    truth = truth_at(seq, seq.control_stamps_ns)
    ok = np.isfinite(truth).all(1)
    e0 = wrap(anchor_pose[j, 2] + om - np.where(ok, truth[:, 2], 0.0))
    return {"om": om, "om_l": om_l, "om_r": om - om_l, "t": t, "D": om - e0, "ok": ok, "truth": truth,
            "anchor_idx": anchor_idx, "anchor_pose": anchor_pose, "j": j}


def track_errors(track: NDArray[np.float64], truth: NDArray[np.float64], heading_offset_rad: float = 0.0) -> dict[str, Any]:
    """Scored like the filters (rows with truth): heading RMSE, mean and std (the RMSE after the best constant
    offset), position RMSE, and both after the SE(2) alignment of the track onto the truth."""
    ok = np.isfinite(truth).all(1) & np.isfinite(track).all(1)
    if int(ok.sum()) < 2:
        raise ValueError("track_errors: expected at least two controls paired with a truth pose")
    e_h = wrap(track[ok, 2] + heading_offset_rad - truth[ok, 2])
    e_p = np.hypot(*(track[ok, :2] - truth[ok, :2]).T)
    al = aligned_vs_truth(track, truth)
    return {
        "heading_rmse_rad": float(np.sqrt(np.mean(e_h**2))),
        "heading_mean_rad": float(np.mean(e_h)),
        "heading_std_rad": float(np.std(e_h)),
        "heading_aligned_rmse_rad": None if al is None else al["heading_rmse_rad"],
        "position_rmse_m": float(np.sqrt(np.mean(e_p**2))),
        "position_aligned_rmse_m": None if al is None else al["position_rmse_m"],
        "alignment_rotation_rad": None if al is None else al["rotation_rad"],
    }


def _worst_gaps(seq: Sequence, f: dict[str, Any], track: NDArray[np.float64], k: int = 3) -> list[dict[str, float]]:
    """The ``k`` stretches between resets holding most of the squared heading error: start [s from the run's
    start], length [s], share of the run's squared heading error."""
    ok = f["ok"]
    e2 = np.where(ok, wrap(track[:, 2] - np.where(ok, f["truth"][:, 2], 0.0)) ** 2, 0.0)
    per = np.bincount(f["j"], weights=e2, minlength=f["anchor_idx"].size)
    tot = float(per.sum())
    stamps = np.concatenate(([seq.start_stamp_ns], np.asarray(seq.control_stamps_ns, dtype=np.int64)))
    ends = np.concatenate((f["anchor_idx"][1:], [seq.n_controls]))
    out = []
    for g in np.argsort(per)[::-1][:k]:
        a, b = int(f["anchor_idx"][g]), int(ends[g])
        out.append({"start_s": (int(stamps[a]) - seq.start_stamp_ns) * 1e-9, "length_s": (int(stamps[b]) - int(stamps[a])) * 1e-9,
                    "share": float(per[g] / tot) if tot > 0 else 0.0})
    return out


def _speed_scale(track: NDArray[np.float64], f: dict[str, Any]) -> float:
    """Least-squares ``a`` of ``p = p_anchor + a (track - p_anchor)`` against the truth (positions linear in ``a``)."""
    ok = f["ok"]
    p_a = f["anchor_pose"][f["j"], :2]
    d, r = (track[:, :2] - p_a)[ok], (f["truth"][:, :2] - p_a)[ok]
    den = float(np.sum(d * d))
    return float(np.sum(d * r) / den) if den > 0 else 1.0


def _with_speed(track: NDArray[np.float64], f: dict[str, Any], a: float) -> NDArray[np.float64]:
    p_a = f["anchor_pose"][f["j"], :2]
    return np.column_stack([p_a + a * (track[:, :2] - p_a), track[:, 2]])


def in_sample_calibration(seq: Sequence, delays_s: tuple[float, ...] = DELAY_GRID_S, offset: bool = False,
                          split_turns: bool = False) -> dict[str, Any]:
    """The constant (a, b, c, extra delay) that minimises the epoch oracle's heading error on this log's own truth
    (module doc): its RMSE, or its standard deviation with ``offset`` (a free constant heading offset fitted too);
    with ``split_turns`` a yaw-rate scale for left (omega > 0) and one for right turns. The oracle's errors with
    it, the heading RMSE (std) at every delay of the grid, and the stretches holding most of the error."""
    best: tuple[float, float, NDArray[np.float64]] | None = None  # (score, d, coefficients)
    per_delay: dict[str, float] = {}
    for d in delays_s:
        f = _features(shifted(seq, d))
        ok = f["ok"]
        turn = [f["om_l"][ok], f["om_r"][ok]] if split_turns else [f["om"][ok]]
        A = np.column_stack(turn + [f["t"][ok]] + ([np.ones(int(ok.sum()))] if offset else []))
        x, *_ = np.linalg.lstsq(A, f["D"][ok], rcond=None)
        score = float(np.sqrt(np.mean((A @ x - f["D"][ok]) ** 2)))
        per_delay[f"{d:+.2f}"] = score
        if best is None or score < best[0]:
            best = (score, d, x)
    assert best is not None
    _, d, x = best
    b_l, b_r = (float(x[0]), float(x[1])) if split_turns else (float(x[0]), float(x[0]))
    c = float(x[2 if split_turns else 1])
    off = float(x[-1]) if offset else 0.0
    s = shifted(seq, d)
    f = _features(s)
    w = np.asarray(s.controls, dtype=np.float64)[:, 1]
    track = oracle_track(_recalibrated(s, 1.0, np.where(w > 0, b_l, b_r), c))
    a = _speed_scale(track, f)
    track = _with_speed(track, f, a)
    fit: dict[str, Any] = {"speed_scale": a, "yaw_bias_radps": c, "extra_delay_s": d, "heading_offset_rad": off}
    fit.update({"yaw_scale_left": b_l, "yaw_scale_right": b_r} if split_turns else {"yaw_scale": b_l})
    return {"fit": fit, "score_by_extra_delay": per_delay, "worst_gaps": _worst_gaps(s, f, track),
            **track_errors(track, f["truth"], off)}


def _causal_coefficients(f: dict[str, Any], stamps: NDArray[np.int64], window_s: float,
                         ridge: tuple[float, float] = RIDGE) -> NDArray[np.float64]:
    """(K + 1, 2): the (b, c) each anchor uses, fitted on the scored controls up to it within ``window_s``
    (normal equations from prefix sums, with the prior ``ridge`` towards (1, 0))."""
    ok = f["ok"].astype(np.float64)
    om, t, D = f["om"] * ok, f["t"] * ok, np.where(f["ok"], f["D"], 0.0)
    P = {k: _cum0(v) for k, v in {"oo": om * om, "ot": om * t, "tt": t * t, "od": om * D, "td": t * D}.items()}
    hi = f["anchor_idx"]  # controls done by each anchor: the poses after controls 1..hi are in its past
    span = int(window_s * 1e9) if np.isfinite(window_s) else np.iinfo(np.int64).max // 4
    cut = stamps[np.maximum(hi - 1, 0)] - span
    lo = np.minimum(np.searchsorted(stamps, cut, side="right"), hi)
    S = {k: v[hi] - v[lo] for k, v in P.items()}
    lb, lc = ridge
    a11, a12, a22 = S["oo"] + lb, S["ot"], S["tt"] + lc
    r1, r2 = S["od"] + lb, S["td"]
    det = a11 * a22 - a12 * a12
    return np.column_stack([(a22 * r1 - a12 * r2) / det, (a11 * r2 - a12 * r1) / det])


def causal_track(seq: Sequence, coefficients: NDArray[np.float64], f: dict[str, Any] | None = None) -> NDArray[np.float64]:
    """The oracle track (N, 3) whose commands between anchor k and the next are calibrated by ``coefficients[k]``
    = (b_k, c_k) (:func:`_causal_coefficients`; one row per anchor, the start's first)."""
    f = _features(seq) if f is None else f
    bc = np.asarray(coefficients, dtype=np.float64)
    if bc.shape != (f["anchor_idx"].size, 2):
        raise ValueError(f"causal_track: expected ({f['anchor_idx'].size}, 2) coefficients, got {bc.shape}")
    j_ctrl = np.searchsorted(f["anchor_idx"], np.arange(seq.n_controls), side="right") - 1  # anchor of control i
    return oracle_track(_recalibrated(seq, 1.0, bc[j_ctrl, 0], bc[j_ctrl, 1]))


def causal_calibration(seq: Sequence, windows_s: tuple[float, ...] = CAUSAL_WINDOWS_S,
                       ridge_scales: tuple[float, ...] = RIDGE_SCALES) -> dict[str, Any]:
    """The oracle with (b, c) refitted at every epoch on the truth before it (module doc); the best (window,
    prior) kept, and the heading RMSE of every pair."""
    f = _features(seq)
    stamps = np.asarray(seq.control_stamps_ns, dtype=np.int64)
    best: tuple[float, float, float, NDArray[np.float64], NDArray[np.float64]] | None = None
    grid: dict[str, float] = {}
    for w in windows_s:
        for k in ridge_scales:
            bc = _causal_coefficients(f, stamps, w, (RIDGE[0] * k, RIDGE[1] * k))
            track = causal_track(seq, bc, f)
            e = wrap(track[f["ok"], 2] - f["truth"][f["ok"], 2])
            score = float(np.sqrt(np.mean(e**2)))
            grid[f"{'all' if not np.isfinite(w) else f'{w:g}'} s, prior x{k:g}"] = score
            if best is None or score < best[0]:
                best = (score, w, k, bc, track)
    assert best is not None
    _, w, k, bc, track = best
    return {"window_s": None if not np.isfinite(w) else w, "prior_scale": k, "heading_rmse_by_setting": grid,
            "yaw_scale_range": [float(bc[1:, 0].min()), float(bc[1:, 0].max())] if len(bc) > 1 else None,
            "yaw_bias_range_radps": [float(bc[1:, 1].min()), float(bc[1:, 1].max())] if len(bc) > 1 else None,
            **track_errors(track, f["truth"])}


def segment_bound(seq: Sequence, delays_s: tuple[float, ...] = DELAY_GRID_S, calibrate: bool = True) -> dict[str, Any]:
    """The heading RMSE of the best estimate whose heading moves by the (calibrated) commands between detections,
    each stretch's offset chosen in hindsight: a lower bound for every such estimator (module doc), raw or aligned.

    The stretches are split at every observation epoch (truth or not). Within one, any such track's error is a
    constant plus the dead-reckoning error, so the least error is the dead-reckoning error's spread about its mean
    in each stretch; with ``calibrate``, (b, c, extra delay) minimise it (least squares with one intercept per
    stretch), otherwise the commands are taken as imported."""
    best: tuple[float, float, float, float] | None = None
    per_delay: dict[str, float] = {}
    for d in (delays_s if calibrate else (0.0,)):
        s = shifted(seq, d)
        dt = s.dts()
        om = _cum0(np.asarray(s.controls, dtype=np.float64)[:, 1] * dt)[1:]
        t = _cum0(dt)[1:]
        truth = truth_at(s, s.control_stamps_ns)
        ok = np.isfinite(truth).all(1)
        e = np.unwrap(wrap(float(s.initial_pose[2]) + om[ok] - truth[ok, 2]))  # dead-reckoning error, continuous
        D = om[ok] - e  # the true heading change since the start (up to a constant)
        ep_k = np.searchsorted(np.asarray(s.control_stamps_ns, dtype=np.int64), np.asarray(s.epoch_stamps_ns, dtype=np.int64),
                               side="right")
        seg = np.searchsorted(ep_k, np.arange(1, s.n_controls + 1)[ok], side="right")
        _, inv, cnt = np.unique(seg, return_inverse=True, return_counts=True)

        def demean(x: NDArray[np.float64]) -> NDArray[np.float64]:
            return x - (np.bincount(inv, weights=x) / cnt)[inv]

        Om, T, Dd = demean(om[ok]), demean(t[ok]), demean(D)
        if calibrate:
            A = np.column_stack([Om, T])
            x, *_ = np.linalg.lstsq(A, Dd, rcond=None)
            r, b, c = A @ x - Dd, float(x[0]), float(x[1])
        else:
            r, b, c = Om - Dd, 1.0, 0.0
        score = float(np.sqrt(np.mean(r**2)))
        per_delay[f"{d:+.2f}"] = score
        if best is None or score < best[0]:
            best = (score, d, b, c)
    assert best is not None
    score, d, b, c = best
    return {"heading_rmse_rad": score, "fit": {"yaw_scale": b, "yaw_bias_radps": c, "extra_delay_s": d},
            "score_by_extra_delay": per_delay if calibrate else None}


def oracle_bounds(seq: Sequence) -> dict[str, Any]:
    """Every oracle of the module doc on one log (the causal one at the in-sample delay: optimistic)."""
    f = _features(seq)
    ins = in_sample_calibration(seq)
    track = oracle_track(seq)
    out = {
        "epoch": {**track_errors(track, f["truth"]), "worst_gaps": _worst_gaps(seq, f, track)},
        "in_sample": ins,
        "in_sample_offset": in_sample_calibration(seq, offset=True),
        "in_sample_split": in_sample_calibration(seq, offset=True, split_turns=True),
        "causal": causal_calibration(shifted(seq, ins["fit"]["extra_delay_s"])),
        "segment": segment_bound(seq, calibrate=False),
        "segment_in_sample": segment_bound(seq),
        "epochs_used": int(f["anchor_idx"].size - 1),
    }
    log.info("oracles: epoch %.4f, in-sample %.4f, offset %.4f, causal %.4f rad", out["epoch"]["heading_rmse_rad"],
             ins["heading_rmse_rad"], out["in_sample_offset"]["heading_std_rad"], out["causal"]["heading_rmse_rad"])
    return out


def filter_against_oracle(seq: Sequence, poses: NDArray[np.float64]) -> dict[str, Any]:
    """A filter's poses after every control (N, 3) against the epoch oracle: its heading error after control n
    is ``eps_n + o_n``, ``o_n`` the oracle's and ``eps_n`` the rest (module doc), so its variance (the square of
    the RMSE after the best constant offset, a lower bound on its aligned heading RMSE) is exactly
    ``var(o) + var(eps) + 2 cov(eps, o)``: the last two (``bracket_rad2``) are what the filter adds to, or takes
    from, the oracle. ``eps_gap_drift_rms_rad``: the rms change of ``eps`` since the first control of its gap (0
    when the filter's heading moves by the commands between epochs, so ``eps`` is its error at the last epoch
    carried on). With the raw mean squares and the errors of both (:func:`track_errors`)."""
    p = np.asarray(poses, dtype=np.float64)
    if p.shape != (seq.n_controls, 3):
        raise ValueError(f"filter_against_oracle: expected poses of shape ({seq.n_controls}, 3), got {p.shape}")
    f = _features(seq)
    orc = oracle_track(seq)
    ok = f["ok"] & np.isfinite(p).all(1)
    e_f = wrap(p[:, 2] - np.where(f["ok"], f["truth"][:, 2], 0.0))
    o = wrap(orc[:, 2] - np.where(f["ok"], f["truth"][:, 2], 0.0))
    eps = wrap(e_f - o)
    # each control's first scored control under the same anchor (n_controls: none)
    idx = np.where(ok, np.arange(seq.n_controls), seq.n_controls)
    groups = np.unique(f["j"])
    first_ok = np.minimum.reduceat(idx, np.searchsorted(f["j"], groups))
    first = first_ok[np.searchsorted(groups, f["j"])]
    has = ok & (first < seq.n_controls)
    drift = wrap(eps[has] - eps[np.minimum(first[has], seq.n_controls - 1)])
    ee, oo = eps[ok], o[ok]
    cov2 = float(2.0 * np.mean((ee - ee.mean()) * (oo - oo.mean())))
    return {
        "filter": track_errors(p, f["truth"]),
        "oracle": track_errors(orc, f["truth"]),
        "filter_var_rad2": float(np.var(ee + oo)),
        "oracle_var_rad2": float(np.var(oo)),
        "eps_var_rad2": float(np.var(ee)),
        "cov2_rad2": cov2,
        "bracket_rad2": float(np.var(ee)) + cov2,
        "eps_mean_rad": float(np.mean(ee)),
        "eps_ms_rad2": float(np.mean(ee**2)),
        "cross_term_rad2": float(2.0 * np.mean(ee * oo)),
        "eps_gap_drift_rms_rad": float(np.sqrt(np.mean(drift**2))) if drift.size else 0.0,
    }
