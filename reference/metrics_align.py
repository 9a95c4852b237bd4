"""SE(2)/Sim(2) alignment of an estimate onto a reference, and the input checks every metric shares
(split out of ``reference/metrics.py``, which re-exports :class:`Se2Transform` and :func:`align_se2`).

Conventions as in ``reference.metrics``: ``poses_xyt`` ``(N, 3)``, ``positions_xy`` ``(N, 2)``, estimate
first, reference second; a bad input raises :class:`~reference.errors.MetricInputError` naming what was
expected.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike, NDArray

from estimators.angles import wrap

from . import se2
from .errors import MetricInputError

__all__ = ["Se2Transform", "align_se2", "as_positions", "as_poses", "check_pairs"]

Array = NDArray[np.float64]


def as_positions(a: ArrayLike, name: str) -> Array:
    """The ``(x, y)`` columns of poses ``(N, 3)`` or positions ``(N, 2)``, as float64."""
    p = np.asarray(a, dtype=np.float64)
    if p.ndim != 2 or p.shape[1] not in (2, 3):
        raise MetricInputError(f"{name} must have shape (N, 2) or (N, 3), got {p.shape}")
    return p[:, :2]


def as_poses(a: ArrayLike, name: str) -> Array:
    """Poses ``(N, 3)`` as ``(x, y, theta)``, float64."""
    p = np.asarray(a, dtype=np.float64)
    if p.ndim != 2 or p.shape[1] != 3:
        raise MetricInputError(f"{name} must have shape (N, 3) as (x, y, theta), got {p.shape}")
    return p


def check_pairs(a: Array, b: Array) -> None:
    """Estimate and reference rows pair up: the same number, at least one."""
    if a.shape[0] != b.shape[0]:
        raise MetricInputError(f"estimate and reference must have the same length, got {a.shape[0]} and {b.shape[0]}")
    if a.shape[0] == 0:
        raise MetricInputError("estimate and reference are empty")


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
        p = as_poses(poses_xyt, "poses_xyt")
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
    a, b = as_positions(est, "est"), as_positions(ref, "ref")
    check_pairs(a, b)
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
