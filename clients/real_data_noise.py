"""Validation of MRCLAM noise levels against the robot ground truth (docs/real-data.md, "Noise").

For a log with Vicon truth, :func:`noise_validation` compares the noise a log declares (the
importer's defaults, or ``--estimate-noise``'s estimate) with the errors measured against the truth:

- sensor: each detection's range and bearing error against the one predicted from the Vicon pose
  (interpolated, only within 50 ms of a truth stamp) and the true landmark, divided by the declared
  sigma; a Gaussian model predicts 68.3 % within 1 sigma, 95.4 % within 2, 99.7 % within 3;
- delay: :func:`command_delay_scan`, the shift of the commands that best matches their
  integrated yaw rate with the Vicon heading change over 1 s windows (0 on a log imported with
  the right ``--command-delay``);
- controls: over windows of T seconds, the along-track displacement and heading change of the
  truth against those integrated from the commands. The model perturbs every command
  independently, so it predicts a window error of std ``sigma * sqrt(sum dt_i^2)``; the ratio of
  the measured robust std to that is 1 for a model that fits, at every T. It grows with T when the
  command errors are correlated in time (the long observation gaps of Dataset 6 are 25-78 s).
"""

from __future__ import annotations

from typing import Any

import numpy as np

from estimators.sequence import Sequence

from .importers.mrclam import estimate_noise
from .importers.mrclam_noise import _interp_poses

__all__ = ["noise_validation", "command_delay_scan", "WINDOWS_S"]

WINDOWS_S = (1.0, 5.0, 20.0, 60.0)


def _coverage(e: np.ndarray, sigma: float) -> dict[str, float]:
    a = np.abs(e) / sigma
    return {f"within_{k}_sigma": float(np.mean(a <= k)) for k in (1, 2, 3)}


def noise_validation(seq: Sequence, windows_s: tuple[float, ...] = WINDOWS_S) -> dict[str, Any]:
    """The declared noise of ``seq`` against its truth (see the module doc). Needs truth poses and a true map."""
    if seq.truth_poses is None or seq.truth_stamps_ns is None or seq.true_landmarks is None or seq.true_landmark_ids is None:
        raise ValueError("noise_validation: expected a sequence with truth poses and a true map")
    z_stamps = np.repeat(seq.epoch_stamps_ns, np.diff(seq.obs_offsets))
    args = (seq.control_stamps_ns, seq.controls, seq.start_stamp_ns, seq.obs_z, z_stamps, seq.obs_ids,
            seq.truth_stamps_ns, seq.truth_poses, seq.true_landmark_ids, seq.true_landmarks)
    sr, sb = float(seq.sigma_range_m), float(seq.sigma_bearing_rad)
    sv, sw = (float(v) for v in seq.control_noise)
    per_window: dict[str, Any] = {}
    base = None
    for w in windows_s:
        est = estimate_noise(*args, window_s=w, return_errors=True)
        if base is None:
            base = est
        per_window[f"{w:g}"] = {
            "windows": est["windows_used"],
            "sigma_v_mps": est["sigma_v_mps"],
            "sigma_omega_radps": est["sigma_omega_radps"],
            "ratio_v": est["sigma_v_mps"] / sv,
            "ratio_omega": est["sigma_omega_radps"] / sw,
        }
    assert base is not None
    er, eb = base["_errors"]["range"], base["_errors"]["bearing"]
    return {
        "declared": {"sigma_range_m": sr, "sigma_bearing_rad": sb, "sigma_v_mps": sv, "sigma_omega_radps": sw},
        "detections": int(er.size),
        "range": {"robust_std_m": base["sigma_range_m"], "bias_m": base["range_bias_m"], **_coverage(er, sr)},
        "bearing": {"robust_std_rad": base["sigma_bearing_rad"], "bias_rad": base["bearing_bias_rad"], **_coverage(eb, sb)},
        "controls_by_window_s": per_window,
    }


def command_delay_scan(seq: Sequence, max_shift_s: float = 0.5, step_s: float = 0.02, window_s: float = 1.0) -> dict[str, Any]:
    """The extra command delay (seconds, ``0 .. max_shift_s``) that minimises the mean squared
    error between the Vicon heading change and the integrated yaw-rate command over ``window_s``
    windows (sampled every 50 ms inside the truth's span); ``mse_at_zero`` and ``mse_best`` in rad^2."""
    if seq.truth_poses is None or seq.truth_stamps_ns is None:
        raise ValueError("command_delay_scan: expected a sequence with truth poses")
    ts = np.asarray(seq.truth_stamps_ns, dtype=np.int64)
    c = np.concatenate(([seq.start_stamp_ns], seq.control_stamps_ns)).astype(np.int64)
    cum = np.concatenate(([0.0], np.cumsum(seq.controls[:, 1] * np.diff(c) * 1e-9)))
    shift_ns = int(round(max_shift_s * 1e9))
    grid = np.arange(max(int(ts[0]), int(c[0]) + shift_ns), min(int(ts[-1]), int(c[-1])), 50_000_000, dtype=np.int64)
    k = max(1, int(round(window_s / 0.05)))
    if grid.size <= k:
        raise ValueError("command_delay_scan: the truth and the commands overlap for less than one window")
    th = np.unwrap(_interp_poses(ts, np.asarray(seq.truth_poses, dtype=np.float64), grid)[:, 2])
    dth = th[k:] - th[:-k]
    cf = (c - c[0]).astype(np.float64)
    out = []
    for lag in np.arange(0.0, max_shift_s + 1e-9, step_s):
        w = np.interp((grid - c[0]).astype(np.float64) - lag * 1e9, cf, cum)
        out.append((float(np.mean((w[k:] - w[:-k] - dth) ** 2)), float(lag)))
    best = min(out)
    return {"best_extra_delay_s": round(best[1], 3), "mse_best_rad2": best[0], "mse_at_zero_rad2": out[0][0]}
