"""Trajectory, map and consistency metrics for planar SLAM (numpy; scipy only for chi^2 and matching).

Naming follows evo where it applies: ``poses_xyt`` are ``(N, 3)`` arrays of ``(x, y, theta)``,
``positions_xy`` ``(N, 2)``, ``stamps_ns`` integer nanoseconds. Estimate first, reference second.
Every angle difference is wrapped. Quadratic forms use Cholesky factors and triangular solves,
never inverses; a covariance that is not positive definite raises :class:`MetricInputError`.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike, NDArray
from scipy.optimize import linear_sum_assignment
from scipy.stats import chi2

from estimators.angles import wrap

from . import se2
from .errors import MetricInputError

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


def _xy(a: ArrayLike, name: str) -> Array:
    p = np.asarray(a, dtype=np.float64)
    if p.ndim != 2 or p.shape[1] not in (2, 3):
        raise MetricInputError(f"{name} must have shape (N, 2) or (N, 3), got {p.shape}")
    return p[:, :2]


def _xyt(a: ArrayLike, name: str) -> Array:
    p = np.asarray(a, dtype=np.float64)
    if p.ndim != 2 or p.shape[1] != 3:
        raise MetricInputError(f"{name} must have shape (N, 3) as (x, y, theta), got {p.shape}")
    return p


def _same_length(a: Array, b: Array) -> None:
    if a.shape[0] != b.shape[0]:
        raise MetricInputError(f"estimate and reference must have the same length, got {a.shape[0]} and {b.shape[0]}")
    if a.shape[0] == 0:
        raise MetricInputError("estimate and reference are empty")


# ---------------------------------------------------------------------------------------------
# Absolute errors


def position_errors(est: ArrayLike, ref: ArrayLike) -> Array:
    """Euclidean position error ``|p_hat_t - p_t|`` per row (poses or positions)."""
    a, b = _xy(est, "est"), _xy(ref, "ref")
    _same_length(a, b)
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


# ---------------------------------------------------------------------------------------------
# Alignment


@dataclass(frozen=True)
class Se2Transform:
    """``q = scale R(theta) p + t`` (SE(2), or Sim(2) when ``scale != 1``)."""

    theta: float
    t: Array
    scale: float = 1.0

    def apply_points(self, positions_xy: ArrayLike) -> Array:
        p = np.asarray(positions_xy, dtype=np.float64)
        return self.scale * (p @ se2.rotation(self.theta).T) + self.t

    def apply_poses(self, poses_xyt: ArrayLike) -> Array:
        p = _xyt(poses_xyt, "poses_xyt")
        out = np.empty_like(p)
        out[:, :2] = self.apply_points(p[:, :2])
        out[:, 2] = wrap(p[:, 2] + self.theta)
        return out

    def inverse(self) -> Se2Transform:
        r_inv = se2.rotation(-self.theta)
        return Se2Transform(theta=float(wrap(-self.theta)), t=-(r_inv @ self.t) / self.scale, scale=1.0 / self.scale)


def align_se2(
    est: ArrayLike, ref: ArrayLike, weights: ArrayLike | None = None, with_scale: bool = False
) -> Se2Transform:
    """Native 2-D Umeyama/Kabsch: the ``T`` minimising ``sum w |T(p_est) - p_ref|^2``.

    With centred positions ``a_i``, ``b_i``: ``theta = atan2(sum w (a x b), sum w (a . b))``,
    ``s = sum w (b . R a) / sum w |a|^2`` (Sim(2) only), ``t = mean_b - s R mean_a``.
    Unlike a 3-D Umeyama on ``z = 0`` points this is well posed on a straight (collinear) run;
    it needs at least two distinct estimate positions.
    """
    a, b = _xy(est, "est"), _xy(ref, "ref")
    _same_length(a, b)
    w = np.ones(a.shape[0]) if weights is None else np.asarray(weights, dtype=np.float64)
    ok = np.isfinite(a).all(1) & np.isfinite(b).all(1) & (w > 0)
    a, b, w = a[ok], b[ok], w[ok]
    if a.shape[0] < 2:
        raise MetricInputError("alignment needs at least two finite position pairs")
    w = w / w.sum()
    ma, mb = w @ a, w @ b
    ac, bc = a - ma, b - mb
    var_a = float(w @ np.sum(ac**2, axis=1))
    if var_a <= 1e-300:
        raise MetricInputError("alignment needs at least two distinct estimate positions (all coincide)")
    cross = float(w @ (ac[:, 0] * bc[:, 1] - ac[:, 1] * bc[:, 0]))
    dot = float(w @ np.sum(ac * bc, axis=1))
    theta = float(np.arctan2(cross, dot))
    scale = float(np.hypot(cross, dot) / var_a) if with_scale else 1.0
    t = mb - scale * (se2.rotation(theta) @ ma)
    return Se2Transform(theta=theta, t=t, scale=scale)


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
    est, ref = _xyt(est_xyt, "est_xyt"), _xyt(ref_xyt, "ref_xyt")
    _same_length(est, ref)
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
    p = _xy(poses_xyt, "poses_xyt")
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
    est, ref = _xyt(est_xyt, "est_xyt"), _xyt(ref_xyt, "ref_xyt")
    _same_length(est, ref)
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
# Landmarks


@dataclass(frozen=True)
class LandmarkErrors:
    """Per-landmark position errors of the matched landmarks and their RMSE."""

    ids: NDArray[np.int64]  # reference ids of the matched landmarks
    est_index: NDArray[np.int64]
    ref_index: NDArray[np.int64]
    errors: Array
    rmse: float
    n_unmatched_est: int
    n_unmatched_ref: int


def landmark_errors(
    est_ids: ArrayLike,
    est_xy: ArrayLike,
    ref_ids: ArrayLike,
    ref_xy: ArrayLike,
    transform: Se2Transform | None = None,
    align: bool = False,
) -> LandmarkErrors:
    """Errors of estimated landmarks matched to reference landmarks by id.

    ``transform`` is applied to the estimate first (e.g. the trajectory alignment); ``align=True``
    instead aligns the matched landmarks themselves (:func:`align_se2`).
    """
    ei = np.asarray(est_ids, dtype=np.int64)
    ri = np.asarray(ref_ids, dtype=np.int64)
    ex = np.asarray(est_xy, dtype=np.float64).reshape(-1, 2)
    rx = np.asarray(ref_xy, dtype=np.float64).reshape(-1, 2)
    if ex.shape[0] != ei.shape[0] or rx.shape[0] != ri.shape[0]:
        raise MetricInputError(f"ids and positions disagree: {ei.shape}/{ex.shape}, {ri.shape}/{rx.shape}")
    common, ie, ir = np.intersect1d(ei, ri, assume_unique=False, return_indices=True)
    return _landmark_result(common, ie, ir, ex, rx, transform, align, ei.shape[0], ri.shape[0])


def match_landmarks_nearest(est_xy: ArrayLike, ref_xy: ArrayLike, max_distance: float) -> tuple[NDArray[np.int64], NDArray[np.int64]]:
    """One-to-one matching minimising the total distance (Hungarian), pairs farther than ``max_distance`` dropped.

    For maps whose ids are not comparable (unknown association). Returns ``(est_index, ref_index)``.
    """
    ex = np.asarray(est_xy, dtype=np.float64).reshape(-1, 2)
    rx = np.asarray(ref_xy, dtype=np.float64).reshape(-1, 2)
    if ex.shape[0] == 0 or rx.shape[0] == 0:
        return np.zeros(0, dtype=np.int64), np.zeros(0, dtype=np.int64)
    d = np.hypot(ex[:, None, 0] - rx[None, :, 0], ex[:, None, 1] - rx[None, :, 1])
    big = 1e6 * (1.0 + np.nanmax(np.where(np.isfinite(d), d, 0.0)))
    cost = np.where(np.isfinite(d) & (d <= max_distance), d, big)
    ie, ir = linear_sum_assignment(cost)
    keep = cost[ie, ir] < big
    return ie[keep].astype(np.int64), ir[keep].astype(np.int64)


def landmark_errors_nearest(
    est_xy: ArrayLike, ref_ids: ArrayLike, ref_xy: ArrayLike, max_distance: float, transform: Se2Transform | None = None
) -> LandmarkErrors:
    """Like :func:`landmark_errors`, matching by :func:`match_landmarks_nearest` instead of by id."""
    ex = np.asarray(est_xy, dtype=np.float64).reshape(-1, 2)
    ri = np.asarray(ref_ids, dtype=np.int64)
    rx = np.asarray(ref_xy, dtype=np.float64).reshape(-1, 2)
    moved = transform.apply_points(ex) if transform is not None else ex
    ie, ir = match_landmarks_nearest(moved, rx, max_distance)
    return _landmark_result(ri[ir], ie, ir, ex, rx, transform, False, ex.shape[0], rx.shape[0])


def _landmark_result(
    ids: NDArray[np.int64],
    ie: NDArray[np.int64],
    ir: NDArray[np.int64],
    ex: Array,
    rx: Array,
    transform: Se2Transform | None,
    align: bool,
    n_est: int,
    n_ref: int,
) -> LandmarkErrors:
    a = ex[ie]
    if transform is not None:
        a = transform.apply_points(a)
    if align:
        a = align_se2(a, rx[ir]).apply_points(a)
    e = np.hypot(*(a - rx[ir]).T) if ie.size else np.zeros(0)
    fin = e[np.isfinite(e)]
    return LandmarkErrors(
        ids=np.asarray(ids, dtype=np.int64),
        est_index=ie.astype(np.int64),
        ref_index=ir.astype(np.int64),
        errors=e,
        rmse=float(np.sqrt(np.mean(fin**2))) if fin.size else float("nan"),
        n_unmatched_est=int(n_est - ie.size),
        n_unmatched_ref=int(n_ref - ir.size),
    )


# ---------------------------------------------------------------------------------------------
# Consistency


def quadratic_form(errors: ArrayLike, covs: ArrayLike) -> Array:
    """``e^T P^-1 e`` for stacked errors ``(..., d)`` and covariances ``(..., d, d)``.

    Computed as ``|L^-1 e|^2`` with the Cholesky factor ``P = L L^T`` (a triangular solve, no inverse).
    """
    e = np.asarray(errors, dtype=np.float64)
    p = np.asarray(covs, dtype=np.float64)
    if p.shape != e.shape + e.shape[-1:]:
        raise MetricInputError(f"covariances must have shape {e.shape + e.shape[-1:]}, got {p.shape}")
    if not (np.all(np.isfinite(p)) and np.all(np.isfinite(e))):
        raise MetricInputError("errors and covariances must be finite")
    try:
        chol = np.linalg.cholesky(0.5 * (p + np.swapaxes(p, -1, -2)))
    except np.linalg.LinAlgError as exc:
        raise MetricInputError(f"covariance is not positive definite: {exc}") from exc
    y = np.linalg.solve(chol, e[..., None])[..., 0]
    return np.sum(y**2, axis=-1)


def pose_errors(est_xyt: ArrayLike, ref_xyt: ArrayLike) -> Array:
    """World-frame pose errors ``(x_hat - x, y_hat - y, wrap(th_hat - th))``."""
    a = np.asarray(est_xyt, dtype=np.float64)
    b = np.asarray(ref_xyt, dtype=np.float64)
    if a.shape != b.shape or a.shape[-1] != 3:
        raise MetricInputError(f"poses must be (..., 3) of equal shape, got {a.shape} and {b.shape}")
    e = a - b
    e[..., 2] = wrap(e[..., 2])
    return e


def nees_pose(est_xyt: ArrayLike, ref_xyt: ArrayLike, covs: ArrayLike) -> Array:
    """Pose NEES ``e^T P^-1 e`` with world-frame ``(x, y, theta)`` covariance ``P`` (chi^2(3) if consistent)."""
    return quadratic_form(pose_errors(est_xyt, ref_xyt), covs)


def nees_points(est_xy: ArrayLike, ref_xy: ArrayLike, covs: ArrayLike) -> Array:
    """Landmark NEES with ``(2, 2)`` covariances (chi^2(2) if consistent)."""
    a = np.asarray(est_xy, dtype=np.float64)
    b = np.asarray(ref_xy, dtype=np.float64)
    if a.shape != b.shape or a.shape[-1] != 2:
        raise MetricInputError(f"points must be (..., 2) of equal shape, got {a.shape} and {b.shape}")
    return quadratic_form(a - b, covs)


def nis(innovations: ArrayLike, innovation_covs: ArrayLike, angle_index: int | None = 1) -> Array:
    """Normalised innovation squared ``v^T S^-1 v``; component ``angle_index`` (the bearing) is wrapped."""
    v = np.array(innovations, dtype=np.float64)
    if angle_index is not None:
        v[..., angle_index] = wrap(v[..., angle_index])
    return quadratic_form(v, innovation_covs)


def chi2_band(dof: int, n: int = 1, confidence: float = 0.95) -> tuple[float, float]:
    """Two-sided band of the average of ``n`` independent chi^2(dof) values.

    ``n * mean ~ chi^2(n dof)``, so the band is ``chi2.ppf((1 -+ confidence) / 2, n dof) / n``
    (3 dof, 50 runs, 95 %: about [2.36, 3.72]).
    """
    if dof < 1 or n < 1 or not 0.0 < confidence < 1.0:
        raise MetricInputError(f"need dof >= 1, n >= 1, 0 < confidence < 1; got {dof}, {n}, {confidence}")
    lo = chi2.ppf(0.5 * (1.0 - confidence), n * dof) / n
    hi = chi2.ppf(0.5 * (1.0 + confidence), n * dof) / n
    return float(lo), float(hi)


def fraction_inside(values: ArrayLike, dof: int, confidence: float = 0.95) -> float:
    """Fraction of single chi^2(dof) values (NEES/NIS) inside their two-sided ``confidence`` band."""
    v = np.asarray(values, dtype=np.float64).ravel()
    v = v[np.isfinite(v)]
    if v.size == 0:
        raise MetricInputError("no finite values")
    lo, hi = chi2_band(dof, 1, confidence)
    return float(np.mean((v >= lo) & (v <= hi)))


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
    p = _xyt(poses_xyt, "poses_xyt")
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
