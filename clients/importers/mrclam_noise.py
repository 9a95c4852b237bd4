"""``--estimate-noise`` for MRCLAM: noise levels from the robot ground truth (docs/real-data.md, "Noise").

:func:`estimate_noise` compares the camera detections and the velocity commands with the Vicon
poses; ``clients/real_data_noise.py`` checks the result at several time scales.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np
from numpy.typing import NDArray

from estimators.angles import wrap
from estimators.models import unicycle

__all__ = ["estimate_noise", "NOISE_WINDOW_S", "TRUTH_PAIR_NS"]

#: Window (s) over which --estimate-noise compares the commands with the ground-truth motion.
NOISE_WINDOW_S = 1.0


def _interp_poses(stamps: NDArray[np.int64], poses: NDArray[np.float64], at: NDArray[np.int64]) -> NDArray[np.float64]:
    """Linear interpolation of (x, y, unwrapped theta) at ``at`` (clamped at the ends)."""
    t = (stamps - stamps[0]).astype(np.float64)
    q = (at - stamps[0]).astype(np.float64)
    th = np.unwrap(poses[:, 2])
    return np.column_stack([np.interp(q, t, poses[:, 0]), np.interp(q, t, poses[:, 1]), wrap(np.interp(q, t, th))])


#: A detection or window end is compared with the truth only within this of a truth stamp (Vicon
#: runs at ~60 Hz with gaps of up to 2 s; robot 1 of Dataset 6 has no truth for its last 128 s).
TRUTH_PAIR_NS = 50_000_000


def _near_truth(truth_stamps_ns: NDArray[np.int64], at: NDArray[np.int64]) -> NDArray[np.bool_]:
    """Stamps in ``at`` within ``TRUTH_PAIR_NS`` of some truth stamp (never extrapolated past its ends)."""
    ts = np.asarray(truth_stamps_ns, dtype=np.int64)
    q = np.asarray(at, dtype=np.int64)
    if ts.size == 0:
        return np.zeros(q.shape, dtype=bool)
    i = np.clip(np.searchsorted(ts, q), 1, max(ts.size - 1, 1))
    d = np.minimum(np.abs(q - ts[i - 1]), np.abs(ts[np.minimum(i, ts.size - 1)] - q))
    return d <= TRUTH_PAIR_NS


def estimate_noise(
    control_stamps_ns: NDArray[np.int64],
    controls: NDArray[np.float64],
    start_stamp_ns: int,
    z: NDArray[np.float64],
    z_stamps_ns: NDArray[np.int64],
    z_ids: NDArray[np.int64],
    truth_stamps_ns: NDArray[np.int64],
    truth_poses: NDArray[np.float64],
    landmark_ids: NDArray[np.int64],
    landmarks: NDArray[np.float64],
    window_s: float = NOISE_WINDOW_S,
    return_errors: bool = False,
) -> dict[str, Any]:
    """Noise std from the data and the robot ground truth (robust: 1.4826 x median absolute error).

    Sensor: the range/bearing error of every detection within ``TRUTH_PAIR_NS`` of a truth stamp
    against the one predicted from the interpolated true pose and the true landmark (detections
    after the truth ends, or in its gaps, are not used). Controls: over windows of ``window_s`` the
    displacement along the heading and the heading change from the truth are compared with those
    integrated from the commands; the model perturbs each control independently, so a window's
    error has std ``sigma * sqrt(sum dt_i^2)`` and ``sigma = err / sqrt(sum dt_i^2)``.
    ``return_errors`` adds ``_errors`` {range, bearing, v, omega}: the per-detection and per-window
    (normalised) errors behind the numbers (clients/real_data_noise.py).
    """
    lm = {int(i): p for i, p in zip(landmark_ids, landmarks)}
    keep = np.array([int(i) in lm for i in z_ids], dtype=bool) & _near_truth(truth_stamps_ns, z_stamps_ns)
    poses = _interp_poses(truth_stamps_ns, truth_poses, z_stamps_ns[keep])
    m = np.array([lm[int(i)] for i in z_ids[keep]]).reshape(-1, 2)
    d = m - poses[:, :2]
    er = z[keep, 0] - np.hypot(d[:, 0], d[:, 1])
    eb = wrap(z[keep, 1] - wrap(np.arctan2(d[:, 1], d[:, 0]) - poses[:, 2]))

    dts = np.diff(np.concatenate(([start_stamp_ns], control_stamps_ns))).astype(np.float64) * 1e-9
    t_end = control_stamps_ns.astype(np.float64) * 1e-9
    w_idx = np.floor((t_end - t_end[0]) / window_s).astype(np.int64)
    ev: list[float] = []
    ew: list[float] = []
    for w in np.unique(w_idx):
        sel = np.flatnonzero(w_idx == w)
        if sel.size < 3:
            continue
        a = int(sel[0])
        t0 = int(control_stamps_ns[a - 1]) if a > 0 else int(start_stamp_ns)
        t1 = int(control_stamps_ns[sel[-1]])
        if t0 < truth_stamps_ns[0] or t1 > truth_stamps_ns[-1] or not _near_truth(truth_stamps_ns, np.array([t0, t1])).all():
            continue
        p0, p1 = _interp_poses(truth_stamps_ns, truth_poses, np.array([t0, t1], dtype=np.int64))
        p = np.zeros(3)
        for i in sel:
            p = unicycle(p, controls[i], dts[i])
        c, s = math.cos(p0[2]), math.sin(p0[2])
        gx = c * (p1[0] - p0[0]) + s * (p1[1] - p0[1])  # true displacement in the start frame
        scale = math.sqrt(float(np.sum(dts[sel] ** 2)))
        ev.append((gx - p[0]) / scale)
        ew.append(float(wrap(p1[2] - p0[2] - p[2])) / scale)

    def robust(e: NDArray[np.float64] | list[float]) -> float:
        a = np.asarray(e, dtype=np.float64)
        return float(1.4826 * np.median(np.abs(a))) if a.size else float("nan")

    out: dict[str, Any] = {
        "sigma_range_m": robust(er),
        "sigma_bearing_rad": robust(eb),
        "sigma_v_mps": robust(ev),
        "sigma_omega_radps": robust(ew),
        "range_bias_m": float(np.median(er)) if er.size else float("nan"),
        "bearing_bias_rad": float(np.median(eb)) if eb.size else float("nan"),
        "detections_used": int(er.size),
        "windows_used": len(ev),
    }
    if return_errors:
        out["_errors"] = {"range": er, "bearing": eb, "v": np.asarray(ev), "omega": np.asarray(ew)}
    return out
