"""Trajectory, map and consistency metrics for planar SLAM (numpy; scipy only for chi^2 and matching).

Naming follows evo where it applies: ``poses_xyt`` are ``(N, 3)`` arrays of ``(x, y, theta)``,
``positions_xy`` ``(N, 2)``, ``stamps_ns`` integer nanoseconds. Estimate first, reference second.
Every angle difference is wrapped. Quadratic forms use Cholesky factors and triangular solves,
never inverses; a covariance that is not positive definite raises :class:`MetricInputError`.

One module per kind, all re-exported here (``reference.metrics.X`` keeps working): trajectory errors
(ATE, RPE) and stamp association here, alignment and the input checks in ``metrics_align``, landmark
maps in ``metrics_landmarks``, NEES/NIS and chi^2 bands in ``metrics_consistency``.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike, NDArray

from estimators.angles import wrap

from . import se2
from .errors import MetricInputError
from .metrics_align import Se2Transform, align_se2, as_poses, as_positions, check_pairs
from .metrics_consistency import chi2_band, fraction_inside, nees_points, nees_pose, nis, pose_errors, quadratic_form
from .metrics_landmarks import LandmarkErrors, landmark_errors, landmark_errors_nearest, match_landmarks_nearest

__all__ = [
    "Se2Transform",
    "AteResult",
    "RpeResult",
    "LandmarkErrors",
    "position_errors",
    "position_rmse",
    "heading_errors",
    "heading_rmse",
    "align_se2",
    "ate",
    "rpe",
    "path_length",
    "landmark_errors",
    "match_landmarks_nearest",
    "landmark_errors_nearest",
    "quadratic_form",
    "pose_errors",
    "nees_pose",
    "nees_points",
    "nis",
    "chi2_band",
    "fraction_inside",
    "associate_nearest",
    "interpolate_poses",
]

Array = NDArray[np.float64]


# ---------------------------------------------------------------------------------------------
# Absolute errors


def position_errors(est: ArrayLike, ref: ArrayLike) -> Array:
    """Euclidean position error ``|p_hat_t - p_t|`` per row (poses or positions)."""
    a, b = as_positions(est, "est"), as_positions(ref, "ref")
    check_pairs(a, b)
    return np.hypot(a[:, 0] - b[:, 0], a[:, 1] - b[:, 1])


def position_rmse(est: ArrayLike, ref: ArrayLike) -> float:
    """Position RMSE, paper eq. (39): ``sqrt(1/T sum_t ((x_hat_t - x_t)^2 + (y_hat_t - y_t)^2))``.

    Rows whose reference is NaN are skipped.
    """
    e = position_errors(est, ref)
    e = e[np.isfinite(e)]
    if e.size == 0:
        raise MetricInputError("no finite position pairs")
    return float(np.sqrt(np.mean(e**2)))


def heading_errors(est: ArrayLike, ref: ArrayLike) -> Array:
    """Wrapped heading differences ``wrap(th_hat - th)``; accepts poses (N, 3) or angles (N,)."""
    a = np.asarray(est, dtype=np.float64)
    b = np.asarray(ref, dtype=np.float64)
    a = a[:, 2] if a.ndim == 2 else a
    b = b[:, 2] if b.ndim == 2 else b
    if a.shape != b.shape or a.ndim != 1:
        raise MetricInputError(f"headings must be (N,) or poses (N, 3) of equal length, got {a.shape} and {b.shape}")
    return wrap(a - b)


def heading_rmse(est: ArrayLike, ref: ArrayLike) -> float:
    """RMSE of wrapped heading differences; rows with a NaN heading (e.g. GPS truth) are skipped."""
    e = heading_errors(est, ref)
    e = e[np.isfinite(e)]
    if e.size == 0:
        raise MetricInputError("no finite heading pairs")
    return float(np.sqrt(np.mean(e**2)))


@dataclass(frozen=True)
class AteResult:
    """Absolute trajectory error statistics (positions), and the alignment used (identity if none)."""

    errors: Array
    rmse: float
    mean: float
    median: float
    max: float
    heading_rmse: float
    transform: Se2Transform


def ate(est_xyt: ArrayLike, ref_xyt: ArrayLike, align: bool = False, with_scale: bool = False) -> AteResult:
    """Absolute trajectory error, optionally after :func:`align_se2` of the estimate onto the reference."""
    est, ref = as_poses(est_xyt, "est_xyt"), as_poses(ref_xyt, "ref_xyt")
    check_pairs(est, ref)
    tf = align_se2(est, ref, with_scale=with_scale) if align else Se2Transform(0.0, np.zeros(2))
    aligned = tf.apply_poses(est)
    e = position_errors(aligned, ref)
    fin = e[np.isfinite(e)]
    if fin.size == 0:
        raise MetricInputError("no finite position pairs")
    h = heading_errors(aligned, ref)
    h = h[np.isfinite(h)]
    return AteResult(
        errors=e,
        rmse=float(np.sqrt(np.mean(fin**2))),
        mean=float(fin.mean()),
        median=float(np.median(fin)),
        max=float(fin.max()),
        heading_rmse=float(np.sqrt(np.mean(h**2))) if h.size else float("nan"),
        transform=tf,
    )


# ---------------------------------------------------------------------------------------------
# Relative pose error


def path_length(poses_xyt: ArrayLike) -> Array:
    """Cumulative distance travelled along the positions, starting at 0."""
    p = as_positions(poses_xyt, "poses_xyt")
    return np.concatenate(([0.0], np.cumsum(np.hypot(*np.diff(p, axis=0).T))))


@dataclass(frozen=True)
class RpeResult:
    """Relative pose errors of the pairs ``(i, j)``: ``E = (ref_i^-1 ref_j)^-1 (est_i^-1 est_j)``."""

    pairs: NDArray[np.int64]  # (P, 2)
    translation_errors: Array
    rotation_errors: Array
    translation_rmse: float
    rotation_rmse: float


def rpe(
    est_xyt: ArrayLike,
    ref_xyt: ArrayLike,
    delta: float,
    unit: str = "m",
    stamps_ns: ArrayLike | None = None,
) -> RpeResult:
    """Relative pose error over a window of ``delta`` metres (``unit="m"``, distance along the reference),
    seconds (``"s"``, needs ``stamps_ns``) or frames (``"frames"``).

    For every start ``i`` the end ``j`` is the first pose whose window coordinate is at least
    ``delta`` beyond ``i``'s.
    """
    est, ref = as_poses(est_xyt, "est_xyt"), as_poses(ref_xyt, "ref_xyt")
    check_pairs(est, ref)
    if delta <= 0:
        raise MetricInputError(f"delta must be positive, got {delta}")
    if unit == "m":
        coord = path_length(ref)
    elif unit == "s":
        if stamps_ns is None:
            raise MetricInputError("unit='s' needs stamps_ns")
        s = np.asarray(stamps_ns, dtype=np.int64)
        if s.shape != (est.shape[0],):
            raise MetricInputError(f"stamps_ns must have shape ({est.shape[0]},), got {s.shape}")
        coord = (s - s[0]).astype(np.float64) * 1e-9
    elif unit == "frames":
        coord = np.arange(est.shape[0], dtype=np.float64)
    else:
        raise MetricInputError(f"unit must be 'm', 's' or 'frames', got {unit!r}")
    j = np.searchsorted(coord, coord + delta - 1e-12 * max(1.0, delta), side="left")
    i = np.flatnonzero(j < est.shape[0])
    j = j[i]
    if i.size == 0:
        raise MetricInputError(f"no pose pair is {delta} {unit} apart")
    e = se2.between(se2.between(ref[i], ref[j]), se2.between(est[i], est[j]))
    te = np.hypot(e[:, 0], e[:, 1])
    re = np.abs(wrap(e[:, 2]))
    return RpeResult(
        pairs=np.column_stack([i, j]).astype(np.int64),
        translation_errors=te,
        rotation_errors=re,
        translation_rmse=float(np.sqrt(np.nanmean(te**2))),
        rotation_rmse=float(np.sqrt(np.nanmean(re**2))),
    )


# ---------------------------------------------------------------------------------------------
# Stamp association


def associate_nearest(
    stamps_a_ns: ArrayLike, stamps_b_ns: ArrayLike, max_diff_ns: int = 10_000_000
) -> tuple[NDArray[np.int64], NDArray[np.int64]]:
    """For each stamp of ``a``, the nearest stamp of ``b`` if within ``max_diff_ns`` (evo's rule, 10 ms default).

    Both must be sorted. Returns ``(index_a, index_b)``.
    """
    a = np.asarray(stamps_a_ns, dtype=np.int64)
    b = np.asarray(stamps_b_ns, dtype=np.int64)
    if b.size == 0 or a.size == 0:
        return np.zeros(0, dtype=np.int64), np.zeros(0, dtype=np.int64)
    if np.any(np.diff(b) < 0) or np.any(np.diff(a) < 0):
        raise MetricInputError("stamps must be sorted")
    j = np.searchsorted(b, a)
    lo = np.clip(j - 1, 0, b.size - 1)
    hi = np.clip(j, 0, b.size - 1)
    pick = np.where(np.abs(b[hi] - a) < np.abs(a - b[lo]), hi, lo)
    ok = np.abs(b[pick] - a) <= max_diff_ns
    return np.flatnonzero(ok).astype(np.int64), pick[ok].astype(np.int64)


def interpolate_poses(stamps_ns: ArrayLike, poses_xyt: ArrayLike, query_ns: ArrayLike) -> tuple[Array, NDArray[np.bool_]]:
    """Linear interpolation of poses at ``query_ns`` (headings along the shorter arc).

    Returns ``(poses (Q, 3), valid (Q,))``; queries outside ``[stamps[0], stamps[-1]]`` are NaN and invalid.
    """
    s = np.asarray(stamps_ns, dtype=np.int64)
    p = as_poses(poses_xyt, "poses_xyt")
    q = np.asarray(query_ns, dtype=np.int64)
    if s.shape != (p.shape[0],) or s.size == 0:
        raise MetricInputError(f"stamps_ns must have shape ({p.shape[0]},) and not be empty, got {s.shape}")
    if np.any(np.diff(s) <= 0):
        raise MetricInputError("stamps must be strictly increasing for interpolation")
    valid = (q >= s[0]) & (q <= s[-1])
    j = np.clip(np.searchsorted(s, q, side="right"), 1, max(s.size - 1, 1))
    out = np.full((q.size, 3), np.nan)
    if s.size == 1:
        out[valid] = p[0]
        return out, valid
    i0, i1 = j - 1, j
    f = ((q - s[i0]).astype(np.float64) / (s[i1] - s[i0]).astype(np.float64))[:, None]
    xy = p[i0, :2] + f * (p[i1, :2] - p[i0, :2])
    th = wrap(p[i0, 2] + f[:, 0] * wrap(p[i1, 2] - p[i0, 2]))
    out[valid, :2] = xy[valid]
    out[valid, 2] = th[valid]
    return out, valid
