"""Consistency metrics: NEES of poses and landmarks, NIS, and their chi^2 bands (split out of
``reference/metrics.py``, which re-exports every name here). Quadratic forms use Cholesky factors and
triangular solves, never inverses; a covariance that is not positive definite raises
:class:`~reference.errors.MetricInputError`.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import ArrayLike, NDArray
from scipy.stats import chi2

from estimators.angles import wrap

from .errors import MetricInputError

__all__ = ["quadratic_form", "pose_errors", "nees_pose", "nees_points", "nis", "chi2_band", "fraction_inside"]

Array = NDArray[np.float64]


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
