"""Square-root second-order central difference filter DD2 (Nørgaard, Poulsen & Ravn 2000).

Plain numpy REFERENCE implementation, vectorised over any leading (batch) axes; the
SOFastSLAM compiled kernels are tested against it. Notation and equation numbers follow
docs/equivariant.md (the paper's eqs. 9-26): Stirling interpolation with step
``h`` (``h^2 = 3``, optimal for Gaussian priors), square-root factors throughout,
re-triangularised by Householder QR.

Angles: outputs listed in ``angle_out`` / ``angle_y`` are handled by taking every deviation
from the centre evaluation wrapped to [-pi, pi) (i.e. the perturbation points are unwrapped
about the centre) and wrapping the final mean and the innovation.

Noise is non-additive: the functions take ``f(x, w)`` / ``g(x, v)`` with zero-mean noise
``w ~ N(0, S_w S_w^T)``; additive noise is the special case ``g(x, v) = h(x) + v``.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence

import numpy as np
from numpy.typing import NDArray

from .angles import wrap

__all__ = ["H_DEFAULT", "triangularise", "dd2_time_update", "dd2_measurement_update", "dd2_moments", "cho_solve_batched"]

Array = NDArray[np.float64]
H_DEFAULT = float(np.sqrt(3.0))


def triangularise(a: Array) -> Array:
    """Lower-triangular ``S`` (..., n, n) with ``S S^T = A A^T`` for ``a`` (..., n, m).

    ``S = R^T`` with ``R`` from the QR decomposition of ``A^T`` (batched LAPACK Householder),
    diagonal made non-negative. Works for rank-deficient and zero ``A``.
    """
    a = np.asarray(a, dtype=np.float64)
    n, m = a.shape[-2], a.shape[-1]
    if m < n:
        pad = np.zeros(a.shape[:-1] + (n - m,))
        a = np.concatenate([a, pad], axis=-1)
    r = np.linalg.qr(np.swapaxes(a, -1, -2), mode="r")  # (..., n, n)
    s = np.swapaxes(r[..., :n, :n], -1, -2).copy()
    sign = np.where(np.diagonal(s, axis1=-2, axis2=-1) < 0.0, -1.0, 1.0)
    s *= sign[..., None, :]
    return np.tril(s)


def _solve_lower(l: Array, b: Array) -> Array:
    """Forward substitution ``L y = b``, L (..., n, n) lower, b (..., n, k); batched over leading axes."""
    n = l.shape[-1]
    y = np.empty(np.broadcast_shapes(l.shape[:-2], b.shape[:-2]) + b.shape[-2:])
    for i in range(n):
        acc = b[..., i, :].copy()
        for j in range(i):
            acc = acc - l[..., i, j, None] * y[..., j, :]
        y[..., i, :] = acc / l[..., i, i, None]
    return y


def _solve_lower_t(l: Array, b: Array) -> Array:
    """Back substitution ``L^T y = b`` for lower-triangular L."""
    n = l.shape[-1]
    y = np.empty(np.broadcast_shapes(l.shape[:-2], b.shape[:-2]) + b.shape[-2:])
    for i in range(n - 1, -1, -1):
        acc = b[..., i, :].copy()
        for j in range(i + 1, n):
            acc = acc - l[..., j, i, None] * y[..., j, :]
        y[..., i, :] = acc / l[..., i, i, None]
    return y


def cho_solve_batched(l: Array, b: Array) -> Array:
    """Solve ``(L L^T) X = B`` with two triangular solves (never an inverse); batched."""
    return _solve_lower_t(l, _solve_lower(l, b))


def _wrap_cols(d: Array, idx: Sequence[int]) -> Array:
    for i in idx:
        d[..., i] = wrap(d[..., i])
    return d


def dd2_moments(
    func: Callable[[Array, Array], Array],
    x: Array,
    sx: Array,
    sw: Array,
    h: float = H_DEFAULT,
    angle_out: Sequence[int] = (),
) -> tuple[Array, Array, Array, Array, Array, Array]:
    """Evaluate ``func`` at the DD2 points and return the Stirling-interpolation blocks.

    ``x`` (..., nx), ``sx`` (..., nx, nx), ``sw`` (..., nw, nw) (nw may be 0).
    Returns ``(mean, S_1x, S_1w, S_2x, S_2w, f0)`` (paper eqs. 9, 10, 13, 14 / 11, 12, 15, 16):
    ``S_1x[:, j] = (f(x + h s_j) - f(x - h s_j)) / 2h``,
    ``S_2x[:, j] = sqrt(h^2 - 1) / (2 h^2) (f(x + h s_j) + f(x - h s_j) - 2 f(x))`` and the same
    for the noise; ``mean = f0 + 1/(2h^2) sum_j [f(x+h s_j) + f(x-h s_j) - 2 f0]`` over state and
    noise columns, which equals the paper's ``(h^2-n_x-n_w)/h^2 f0 + 1/(2h^2) sum [f(+) + f(-)]``.
    """
    x = np.asarray(x, dtype=np.float64)
    sx = np.asarray(sx, dtype=np.float64)
    sw = np.asarray(sw, dtype=np.float64)
    nx, nw = x.shape[-1], sw.shape[-1]
    batch = np.broadcast_shapes(x.shape[:-1], sx.shape[:-2], sw.shape[:-2])
    p = 1 + 2 * nx + 2 * nw
    xs = np.broadcast_to(x[..., None, :], batch + (p, nx)).copy()
    ws = np.zeros(batch + (p, nw))
    dx = h * np.swapaxes(np.broadcast_to(sx, batch + (nx, nx)), -1, -2)  # rows = columns of S_x, scaled
    xs[..., 1 : 1 + nx, :] += dx
    xs[..., 1 + nx : 1 + 2 * nx, :] -= dx
    if nw:
        dw = h * np.swapaxes(np.broadcast_to(sw, batch + (nw, nw)), -1, -2)
        ws[..., 1 + 2 * nx : 1 + 2 * nx + nw, :] = dw
        ws[..., 1 + 2 * nx + nw :, :] = -dw
    fy = np.asarray(func(xs, ws), dtype=np.float64)
    f0 = fy[..., 0, :]
    d = _wrap_cols(fy - f0[..., None, :], angle_out)  # deviations from the centre (angles unwrapped)
    dpx, dmx = d[..., 1 : 1 + nx, :], d[..., 1 + nx : 1 + 2 * nx, :]
    dpw, dmw = d[..., 1 + 2 * nx : 1 + 2 * nx + nw, :], d[..., 1 + 2 * nx + nw :, :]
    c2 = np.sqrt(h * h - 1.0) / (2.0 * h * h)
    s1x = np.swapaxes((dpx - dmx) / (2.0 * h), -1, -2)
    s1w = np.swapaxes((dpw - dmw) / (2.0 * h), -1, -2)
    s2x = np.swapaxes(c2 * (dpx + dmx), -1, -2)
    s2w = np.swapaxes(c2 * (dpw + dmw), -1, -2)
    mean = f0 + (d[..., 1:, :].sum(axis=-2)) / (2.0 * h * h)
    _wrap_cols(mean, angle_out)
    return mean, s1x, s1w, s2x, s2w, f0


def dd2_time_update(
    f: Callable[[Array, Array], Array],
    x: Array,
    sx: Array,
    sw: Array,
    h: float = H_DEFAULT,
    angle_out: Sequence[int] = (),
) -> tuple[Array, Array]:
    """DD2 time update with non-additive noise (paper eqs. 9, 10, 13, 14, 17-19).

    ``f(x (..., P, nx), w (..., P, nw)) -> (..., P, nx')``. Returns the predicted mean and its
    lower-triangular square root ``tria([S_xx1, S_xw1, S_xx2, S_xw2])``.
    """
    mean, s1x, s1w, s2x, s2w, _ = dd2_moments(f, x, sx, sw, h, angle_out)
    return mean, triangularise(np.concatenate([s1x, s1w, s2x, s2w], axis=-1))


def dd2_measurement_update(
    g: Callable[[Array, Array], Array],
    x: Array,
    sx: Array,
    sv: Array,
    y: Array,
    h: float = H_DEFAULT,
    angle_x: Sequence[int] = (),
    angle_y: Sequence[int] = (),
) -> tuple[Array, Array, Array, Array, Array]:
    """DD2 measurement update (paper eqs. 11, 12, 15, 16, 20-26).

    ``g(x (..., P, nx), v (..., P, nv)) -> (..., P, ny)``; ``y`` (..., ny) the measurement.
    Returns ``(x_new, S_x_new, y_pred, S_y, innovation)`` with
    ``S_y = tria([S_yx1, S_yv1, S_yx2, S_yv2])``, ``P_xy = S_x S_yx1^T``,
    ``K = P_xy (S_y S_y^T)^-1`` (triangular solves), ``x_new = x + K (y - y_pred)`` (innovation
    angles wrapped) and ``S_x_new = tria([S_x - K S_yx1, K S_yv1, K S_yx2, K S_yv2])``.
    """
    x = np.asarray(x, dtype=np.float64)
    sx = np.asarray(sx, dtype=np.float64)
    ypred, s1x, s1v, s2x, s2v, _ = dd2_moments(g, x, sx, sv, h, angle_y)
    sy = triangularise(np.concatenate([s1x, s1v, s2x, s2v], axis=-1))
    pxy = sx @ np.swapaxes(s1x, -1, -2)  # (..., nx, ny)
    k = np.swapaxes(cho_solve_batched(sy, np.swapaxes(pxy, -1, -2)), -1, -2)  # (..., nx, ny)
    innov = _wrap_cols(np.asarray(y, dtype=np.float64) - ypred, angle_y)
    xn = x + (k @ innov[..., None])[..., 0]
    _wrap_cols(xn, angle_x)
    sxn = triangularise(np.concatenate([sx - k @ s1x, k @ s1v, k @ s2x, k @ s2v], axis=-1))
    return xn, sxn, ypred, sy, innov
