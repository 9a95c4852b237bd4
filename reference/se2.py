"""Vectorised SE(2) algebra on ``(..., 3)`` arrays of ``(x, y, theta)`` (pure numpy).

Conventions match GTSAM's ``Pose2``: ``compose(a, b) = a * b``, tangent vectors are
``(v_x, v_y, omega)`` in the body frame (right perturbation ``T Exp(xi)``), and
``adjoint(T)`` maps body-frame tangent vectors of ``T`` to the world frame:
``T Exp(xi) T^-1 = Exp(Ad_T xi)``.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import ArrayLike, NDArray

from estimators.angles import wrap

__all__ = ["compose", "inverse", "between", "adjoint", "rotation", "transform_points", "world_cov_from_body"]

Array = NDArray[np.float64]


def rotation(theta: ArrayLike) -> Array:
    """Rotation matrices ``(..., 2, 2)`` of angles ``(...)``."""
    t = np.asarray(theta, dtype=np.float64)
    c, s = np.cos(t), np.sin(t)
    return np.stack([np.stack([c, -s], axis=-1), np.stack([s, c], axis=-1)], axis=-2)


def compose(a: ArrayLike, b: ArrayLike) -> Array:
    """``a * b``: ``t = t_a + R(th_a) t_b``, ``th = wrap(th_a + th_b)``; broadcasts."""
    pa = np.asarray(a, dtype=np.float64)
    pb = np.asarray(b, dtype=np.float64)
    c, s = np.cos(pa[..., 2]), np.sin(pa[..., 2])
    out = np.empty(np.broadcast_shapes(pa.shape, pb.shape))
    out[..., 0] = pa[..., 0] + c * pb[..., 0] - s * pb[..., 1]
    out[..., 1] = pa[..., 1] + s * pb[..., 0] + c * pb[..., 1]
    out[..., 2] = wrap(pa[..., 2] + pb[..., 2])
    return out


def inverse(a: ArrayLike) -> Array:
    """``a^-1 = (-R^T t, -th)``."""
    p = np.asarray(a, dtype=np.float64)
    c, s = np.cos(p[..., 2]), np.sin(p[..., 2])
    out = np.empty(p.shape)
    out[..., 0] = -(c * p[..., 0] + s * p[..., 1])
    out[..., 1] = -(-s * p[..., 0] + c * p[..., 1])
    out[..., 2] = wrap(-p[..., 2])
    return out


def between(a: ArrayLike, b: ArrayLike) -> Array:
    """``a^-1 * b``: ``(R(th_a)^T (t_b - t_a), wrap(th_b - th_a))``; broadcasts."""
    pa = np.asarray(a, dtype=np.float64)
    pb = np.asarray(b, dtype=np.float64)
    c, s = np.cos(pa[..., 2]), np.sin(pa[..., 2])
    dx = pb[..., 0] - pa[..., 0]
    dy = pb[..., 1] - pa[..., 1]
    out = np.empty(np.broadcast_shapes(pa.shape, pb.shape))
    out[..., 0] = c * dx + s * dy
    out[..., 1] = -s * dx + c * dy
    out[..., 2] = wrap(pb[..., 2] - pa[..., 2])
    return out


def adjoint(a: ArrayLike) -> Array:
    """Adjoint matrices ``(..., 3, 3)``: ``[[R, (y, -x)^T], [0, 0, 1]]`` (GTSAM ``Pose2::AdjointMap``)."""
    p = np.asarray(a, dtype=np.float64)
    c, s = np.cos(p[..., 2]), np.sin(p[..., 2])
    out = np.zeros(p.shape[:-1] + (3, 3))
    out[..., 0, 0] = c
    out[..., 0, 1] = -s
    out[..., 1, 0] = s
    out[..., 1, 1] = c
    out[..., 0, 2] = p[..., 1]
    out[..., 1, 2] = -p[..., 0]
    out[..., 2, 2] = 1.0
    return out


def transform_points(a: ArrayLike, points: ArrayLike) -> Array:
    """Apply pose(s) ``a`` to points ``(..., 2)``: ``t + R(th) p``."""
    p = np.asarray(a, dtype=np.float64)
    q = np.asarray(points, dtype=np.float64)
    c, s = np.cos(p[..., 2]), np.sin(p[..., 2])
    out = np.empty(np.broadcast_shapes(p.shape[:-1], q.shape[:-1]) + (2,))
    out[..., 0] = p[..., 0] + c * q[..., 0] - s * q[..., 1]
    out[..., 1] = p[..., 1] + s * q[..., 0] + c * q[..., 1]
    return out


def world_cov_from_body(poses: ArrayLike, body_covs: ArrayLike) -> Array:
    """Covariance of ``(x, y, theta)`` in the world frame from GTSAM's body-frame marginal.

    ``J Sigma J^T`` with ``J = blockdiag(R(theta), 1)`` (GTSAM marginals are in the body frame; docs/design.md, "Units and conventions").
    """
    p = np.asarray(poses, dtype=np.float64)
    cov = np.asarray(body_covs, dtype=np.float64)
    j = np.zeros(p.shape[:-1] + (3, 3))
    j[..., :2, :2] = rotation(p[..., 2])
    j[..., 2, 2] = 1.0
    return j @ cov @ np.swapaxes(j, -1, -2)
