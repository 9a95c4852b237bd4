"""The scaled unscented transform (Julier & Uhlmann; Julier 2002), vectorised over leading axes.

This is the plain-numpy linearisation used by UFastSLAM (Kim, Sakthivel & Chung,
"Unscented FastSLAM: a robust and efficient solution to the SLAM problem",
IEEE T-RO 24(4), 2008) and the reference the compiled kernels in
``estimators/_ufastslam_kernels.py`` are tested against.

Scaled sigma points (Julier 2002 "The scaled unscented transformation", eqs. 11-13;
Kim et al. 2008 eqs. 9-11), for an ``n``-dimensional Gaussian ``N(mu, P)``, ``P = S S^T``:

    lambda  = alpha^2 (n + kappa) - n,     gamma = sqrt(n + lambda)
    X_0     = mu,   X_i = mu + gamma S[:, i-1],   X_{n+i} = mu - gamma S[:, i-1]   (i = 1..n)
    Wm_0    = lambda / (n + lambda),       Wc_0 = Wm_0 + (1 - alpha^2 + beta)
    Wm_i    = Wc_i = 1 / (2 (n + lambda))  (i = 1..2n)

Transformed moments ``y_bar = sum Wm_i Y_i``, ``P_yy = sum Wc_i (Y_i - y_bar)(Y_i - y_bar)^T``,
``P_xy = sum Wc_i (X_i - mu)(Y_i - y_bar)^T``.

Angles (never an arithmetic mean of raw angles): the components named in ``angle_dims`` are
*unwrapped about the centre sigma point* ``Y_0`` -- each ``Y_i`` is replaced by
``Y_0 + wrap(Y_i - Y_0)`` -- before the weighted sums, and the mean is wrapped back to
``[-pi, pi)``. Deviations from the mean are wrapped as well. Because the weights sum to one
this is exact for a linear map of the angle, also across +-pi, and, unlike a weighted
circular mean ``atan2(sum w sin, sum w cos)``, it stays valid with the negative centre
weight ``Wm_0`` of the scaled UT (``Wm_0 = -0.23`` at the defaults below for ``n = 5``, about
``-2.5e5`` at ``alpha = 0.002``).

Defaults (``UTParams``): ``alpha = 0.9, beta = 2, kappa = 0`` -- the values of Kim's released
UFastSLAM MATLAB code, which produced the published figures. The paper recommends
``alpha = 0.002`` (vehicle) / ``0.01`` (landmarks). We default to 0.9 because (a) with
``alpha = 0.002`` the sigma points sit ``gamma = alpha sqrt(n) ~ 0.0045`` standard deviations
from the centre, so the UT degenerates to a finite-difference linearisation (the motivation
for using it over the EKF is lost) while ``Wm_0 ~ -2.5e5`` amplifies round-off in the mean;
(b) ``Wc_0 = 1.955 > 0`` at ``alpha = 0.9``, so ``P_yy`` is a sum of positive semidefinite terms
(plus ``R``) and stays positive definite, whereas ``Wc_0 ~ -2.5e5`` can make it indefinite.
Both are configurable (``FilterConfig.options``: ``ut_alpha``, ``ut_alpha_landmark``,
``ut_beta``, ``ut_kappa``).
"""

from __future__ import annotations

from collections.abc import Callable, Sequence as Seq
from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike, NDArray

from .angles import wrap

__all__ = [
    "UTParams",
    "UTWeights",
    "ut_weights",
    "sigma_points",
    "unscented_mean",
    "unscented_deviations",
    "unscented_cov",
    "unscented_cross_cov",
    "unscented_transform",
    "psd_cholesky",
]

Array = NDArray[np.float64]


@dataclass(frozen=True)
class UTParams:
    """Scaling parameters of the scaled UT (Julier 2002). See the module docstring for the defaults."""

    alpha: float = 0.9
    beta: float = 2.0
    kappa: float = 0.0

    def __post_init__(self) -> None:
        if not (self.alpha > 0.0 and np.isfinite(self.alpha)):
            raise ValueError(f"alpha must be positive and finite, got {self.alpha}")
        if not (np.isfinite(self.beta) and np.isfinite(self.kappa)):
            raise ValueError("beta and kappa must be finite")


@dataclass(frozen=True)
class UTWeights:
    """Sigma-point weights for dimension ``n``: ``wm``/``wc`` of shape ``(2n+1,)``, spread ``gamma``."""

    n: int
    lam: float
    gamma: float
    wm: Array
    wc: Array


def ut_weights(n: int, params: UTParams | None = None) -> UTWeights:
    """Weights of the scaled UT (Julier 2002 eq. 13; Kim et al. 2008 eq. 11) for an ``n``-dim state."""
    p = params or UTParams()
    if n < 1:
        raise ValueError(f"n must be >= 1, got {n}")
    lam = p.alpha**2 * (n + p.kappa) - n
    c = n + lam
    if not c > 0.0:
        raise ValueError(f"n + lambda = {c} must be positive (alpha={p.alpha}, kappa={p.kappa}, n={n})")
    wm = np.full(2 * n + 1, 0.5 / c)
    wc = wm.copy()
    wm[0] = lam / c
    wc[0] = lam / c + (1.0 - p.alpha**2 + p.beta)
    wm.setflags(write=False)
    wc.setflags(write=False)
    return UTWeights(n=n, lam=float(lam), gamma=float(np.sqrt(c)), wm=wm, wc=wc)


def _angle_mask(d: int, angle_dims: Seq[int]) -> NDArray[np.bool_]:
    mask = np.zeros(d, dtype=bool)
    if len(angle_dims):
        mask[np.asarray(angle_dims, dtype=np.int64)] = True
    return mask


def sigma_points(mean: ArrayLike, sqrt_cov: ArrayLike, gamma: float) -> Array:
    """Sigma points ``(..., 2n+1, n)`` from ``mean (..., n)`` and a square-root factor ``(..., n, n)``.

    ``X_0 = mu``, ``X_i = mu + gamma S[:, i-1]``, ``X_{n+i} = mu - gamma S[:, i-1]``; any ``S`` with
    ``S S^T = P`` works (a lower Cholesky factor in practice; zero columns for a singular ``P``).
    Angle components are left unwrapped around the centre (models wrap their own outputs).
    """
    mu = np.asarray(mean, dtype=np.float64)
    s = np.asarray(sqrt_cov, dtype=np.float64)
    cols = gamma * np.swapaxes(s, -1, -2)  # (..., n, n): row j is column j of S
    mu_b = mu[..., None, :]
    return np.concatenate([mu_b, mu_b + cols, mu_b - cols], axis=-2)


def _unwrapped(y: Array, angle_dims: Seq[int]) -> Array:
    """Copy of sigma-point images ``(..., 2n+1, d)`` with angle components unwrapped about ``Y_0``."""
    y = np.array(y, dtype=np.float64, copy=True)
    for a in angle_dims:
        c = y[..., :1, a]
        y[..., a] = c + wrap(y[..., a] - c)
    return y


def unscented_mean(y: ArrayLike, wm: ArrayLike, angle_dims: Seq[int] = ()) -> Array:
    """Weighted mean ``sum Wm_i Y_i`` over axis -2 of ``y (..., 2n+1, d)``; angles unwrapped about ``Y_0``.

    Angle components of the result are wrapped to [-pi, pi).
    """
    yu = _unwrapped(np.asarray(y, dtype=np.float64), angle_dims)
    w = np.asarray(wm, dtype=np.float64)
    # sum of deviations from the centre point (small numbers) plus the centre: less round-off
    # than sum Wm_i Y_i with a large negative Wm_0 (sum Wm_i = 1).
    y0 = yu[..., 0, :]
    m = y0 + np.einsum("i,...id->...d", w, yu - y0[..., None, :])
    for a in angle_dims:
        m[..., a] = wrap(m[..., a])
    return m


def unscented_deviations(y: ArrayLike, mean: ArrayLike, angle_dims: Seq[int] = ()) -> Array:
    """``Y_i - y_bar`` ``(..., 2n+1, d)``, angle components wrapped to [-pi, pi)."""
    d = np.asarray(y, dtype=np.float64) - np.asarray(mean, dtype=np.float64)[..., None, :]
    for a in angle_dims:
        d[..., a] = wrap(d[..., a])
    return d


def unscented_cov(y: ArrayLike, mean: ArrayLike, wc: ArrayLike, angle_dims: Seq[int] = ()) -> Array:
    """``P_yy = sum Wc_i (Y_i - y_bar)(Y_i - y_bar)^T`` ``(..., d, d)`` (Julier 2002 eq. 12)."""
    d = unscented_deviations(y, mean, angle_dims)
    w = np.asarray(wc, dtype=np.float64)
    p = np.einsum("i,...ij,...ik->...jk", w, d, d)
    return 0.5 * (p + np.swapaxes(p, -1, -2))


def unscented_cross_cov(
    x: ArrayLike,
    x_mean: ArrayLike,
    y: ArrayLike,
    y_mean: ArrayLike,
    wc: ArrayLike,
    x_angle_dims: Seq[int] = (),
    y_angle_dims: Seq[int] = (),
) -> Array:
    """``P_xy = sum Wc_i (X_i - x_bar)(Y_i - y_bar)^T`` ``(..., n, d)``."""
    dx = unscented_deviations(x, x_mean, x_angle_dims)
    dy = unscented_deviations(y, y_mean, y_angle_dims)
    return np.einsum("i,...ij,...ik->...jk", np.asarray(wc, dtype=np.float64), dx, dy)


def unscented_transform(
    f: Callable[[Array], Array],
    mean: ArrayLike,
    sqrt_cov: ArrayLike,
    weights: UTWeights,
    in_angle_dims: Seq[int] = (),
    out_angle_dims: Seq[int] = (),
) -> tuple[Array, Array, Array, Array, Array]:
    """Propagate ``N(mean, S S^T)`` through ``f`` (vectorised over axis -2 and leading axes).

    ``f`` maps sigma points ``(..., 2n+1, n)`` to images ``(..., 2n+1, d)``.
    Returns ``(y_mean, P_yy, P_xy, X, Y)``; ``P_xy`` is taken about the input mean.
    """
    mu = np.asarray(mean, dtype=np.float64)
    x = sigma_points(mu, sqrt_cov, weights.gamma)
    y = np.asarray(f(x), dtype=np.float64)
    ym = unscented_mean(y, weights.wm, out_angle_dims)
    pyy = unscented_cov(y, ym, weights.wc, out_angle_dims)
    pxy = unscented_cross_cov(x, mu, y, ym, weights.wc, in_angle_dims, out_angle_dims)
    return ym, pyy, pxy, x, y


def psd_cholesky(p: ArrayLike, tol: float = 0.0) -> Array:
    """Lower factor ``L`` with ``L L^T = P`` for symmetric positive *semi*-definite ``P (..., n, n)``.

    Batched column-by-column Cholesky (outer-product form) in which a pivot ``<= tol`` (a
    singular direction, e.g. the zero pose covariance right after sampling, or the rank-2
    covariance one step later) yields a zero column instead of a failure; slightly negative
    pivots from round-off are treated the same way. Exact for PSD input up to round-off.
    The same rule as the compiled ``estimators.kernels.chol2`` / ``chol3`` (pivot ``> 0``).
    """
    a = np.array(p, dtype=np.float64, copy=True)
    n = a.shape[-1]
    out = np.zeros_like(a)
    for j in range(n):
        piv = a[..., j, j]
        ok = piv > tol
        d = np.sqrt(np.where(ok, piv, 1.0))
        col = np.where(ok[..., None], a[..., j:, j] / d[..., None], 0.0)
        out[..., j:, j] = col
        # Schur complement update of the trailing block
        a[..., j:, j:] -= col[..., :, None] * col[..., None, :]
    return out
