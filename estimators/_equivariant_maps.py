"""The maps of the equivariant time update (docs/equivariant.md, "Equivariance"): from the canonical
particle to every particle, compiled and as numpy references; split from ``estimators.equivariant``
(which re-exports them).

- :func:`map_sqrt`: ``poses[i] = p_i (+) m_c`` and the square root ``tria(blkdiag(R(theta_i), 1) S_c)`` (DD2);
- :func:`map_cov`: the same mean and ``A_i P_c A_i^T`` (FastSLAM 2.0's EKF covariance);
- :func:`any_nonzero`: the interval's zero-covariance check.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit
from numpy.typing import NDArray

from . import kernels as kn
from .angles import wrap
from .dd2 import triangularise

__all__ = ["map_sqrt", "map_cov", "map_sqrt_numpy", "map_cov_numpy", "any_nonzero"]

Array = NDArray[np.float64]

# --------------------------------------------------------------------------------------------
# kernels: the map from the canonical particle to every particle, and the epoch sums
# --------------------------------------------------------------------------------------------


@njit(cache=True, nogil=True, inline="always")
def _compose(anchors: np.ndarray, i: int, m0: float, m1: float, m2: float, poses: np.ndarray) -> tuple[float, float]:
    """``poses[i] = anchors[i] (+) (m0, m1, m2)`` (SE(2) composition, heading wrapped); returns
    ``(cos, sin)`` of the anchor's heading, which the covariance maps rotate by. Inlined into both maps."""
    t = anchors[i, 2]
    c = math.cos(t)
    s = math.sin(t)
    poses[i, 0] = anchors[i, 0] + c * m0 - s * m1
    poses[i, 1] = anchors[i, 1] + s * m0 + c * m1
    poses[i, 2] = kn.wrap(t + m2)
    return c, s


@njit(cache=True, nogil=True)
def map_sqrt(anchors: np.ndarray, mc: np.ndarray, sc: np.ndarray, poses: np.ndarray, sx: np.ndarray) -> None:
    """``poses[i] = anchors[i] (+) mc``, ``sx[i] = tria(blkdiag(R(th_i), 1) sc)`` (lower, diagonal >= 0;
    ``sc`` lower triangular with a non-negative diagonal, as the DD2 time update leaves it)."""
    a = np.empty((3, 3))
    m0 = mc[0]
    m1 = mc[1]
    m2 = mc[2]
    for i in range(anchors.shape[0]):
        c, s = _compose(anchors, i, m0, m1, m2, poses)
        # A S_c keeps a zero third column (S_c lower): one Givens rotation of columns 0, 1 makes it
        # lower triangular again (the same factor as tria, which is unique when A S_c is regular)
        r00 = c * sc[0, 0] - s * sc[1, 0]
        r01 = -s * sc[1, 1]
        nrm = math.sqrt(r00 * r00 + r01 * r01)
        if nrm == 0.0:
            for k in range(3):
                a[0, k] = c * sc[0, k] - s * sc[1, k]
                a[1, k] = s * sc[0, k] + c * sc[1, k]
                a[2, k] = sc[2, k]
            kn.tria_inplace(a, 3)
            for r in range(3):
                for k in range(3):
                    sx[i, r, k] = a[r, k]
            continue
        gc = r00 / nrm
        gs = r01 / nrm
        x1 = s * sc[0, 0] + c * sc[1, 0]
        y1 = c * sc[1, 1]
        l10 = gc * x1 + gs * y1
        l11 = -gs * x1 + gc * y1
        l20 = gc * sc[2, 0] + gs * sc[2, 1]
        l21 = -gs * sc[2, 0] + gc * sc[2, 1]
        if l11 < 0.0:
            l11 = -l11
            l21 = -l21
        sx[i, 0, 0] = nrm
        sx[i, 0, 1] = 0.0
        sx[i, 0, 2] = 0.0
        sx[i, 1, 0] = l10
        sx[i, 1, 1] = l11
        sx[i, 1, 2] = 0.0
        sx[i, 2, 0] = l20
        sx[i, 2, 1] = l21
        sx[i, 2, 2] = sc[2, 2]


@njit(cache=True, nogil=True)
def map_cov(anchors: np.ndarray, mc: np.ndarray, pcov: np.ndarray, poses: np.ndarray, cov: np.ndarray) -> None:
    """``poses[i] = anchors[i] (+) mc``, ``cov[i] = A_i pcov A_i^T`` with ``A_i = blkdiag(R(th_i), 1)``."""
    m0 = mc[0]
    m1 = mc[1]
    m2 = mc[2]
    p00 = pcov[0, 0]
    p01 = pcov[0, 1]
    p02 = pcov[0, 2]
    p11 = pcov[1, 1]
    p12 = pcov[1, 2]
    p22 = pcov[2, 2]
    for i in range(anchors.shape[0]):
        c, s = _compose(anchors, i, m0, m1, m2, poses)
        # R P11 R^T, R p12
        b00 = c * p00 - s * p01
        b01 = c * p01 - s * p11
        b10 = s * p00 + c * p01
        b11 = s * p01 + c * p11
        n00 = b00 * c - b01 * s
        n01 = b00 * s + b01 * c
        n11 = b10 * s + b11 * c
        n02 = c * p02 - s * p12
        n12 = s * p02 + c * p12
        cov[i, 0, 0] = n00
        cov[i, 0, 1] = n01
        cov[i, 1, 0] = n01
        cov[i, 1, 1] = n11
        cov[i, 0, 2] = n02
        cov[i, 2, 0] = n02
        cov[i, 1, 2] = n12
        cov[i, 2, 1] = n12
        cov[i, 2, 2] = p22


@njit(cache=True, nogil=True)
def _any_nonzero3(a: np.ndarray) -> bool:
    for i in range(a.shape[0]):
        for r in range(a.shape[1]):
            for c in range(a.shape[2]):
                if a[i, r, c] != 0.0:  # NaN too, as np.any
                    return True
    return False


def any_nonzero(a: np.ndarray) -> bool:
    """``np.any(a)``; one compiled pass for the (M, 3, 3) float arrays of the interval check."""
    if a.ndim == 3 and a.dtype == np.float64:
        return bool(_any_nonzero3(a))
    return bool(np.any(a))


def _rotations(anchors: Array) -> Array:
    c, s = np.cos(anchors[:, 2]), np.sin(anchors[:, 2])
    a = np.zeros((anchors.shape[0], 3, 3))
    a[:, 0, 0], a[:, 0, 1], a[:, 1, 0], a[:, 1, 1], a[:, 2, 2] = c, -s, s, c, 1.0
    return a


def _compose_numpy(anchors: Array, mc: Array, a: Array) -> Array:
    poses = anchors + (a @ mc)
    poses[:, 2] = wrap(anchors[:, 2] + mc[2])
    return poses


def map_sqrt_numpy(anchors: Array, mc: Array, sc: Array) -> tuple[Array, Array]:
    """Numpy reference of :func:`map_sqrt`: ``(poses, tria(A_i sc))``."""
    a = _rotations(anchors)
    return _compose_numpy(anchors, mc, a), triangularise(a @ sc)


def map_cov_numpy(anchors: Array, mc: Array, pcov: Array) -> tuple[Array, Array]:
    """Numpy reference of :func:`map_cov`: ``(poses, A_i pcov A_i^T)``."""
    a = _rotations(anchors)
    return _compose_numpy(anchors, mc, a), a @ pcov @ np.swapaxes(a, -1, -2)


