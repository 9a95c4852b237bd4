"""Angle helpers: wrapping and circular statistics (never arithmetic means of angles)."""

from __future__ import annotations

import numpy as np
from numpy.typing import ArrayLike, NDArray

__all__ = ["wrap", "circular_mean", "unwrap_about", "TWO_PI"]

TWO_PI = 2.0 * np.pi


def wrap(angle: ArrayLike) -> NDArray[np.float64]:
    """Wrap angles to [-pi, pi); returns a new array (or float array of shape ()).

    Angles already inside the interval come back bit for bit unchanged
    (``a - 2 pi floor((a + pi) / 2 pi)`` subtracts an exact zero), as in Bailey's ``pi_to_pi``.
    """
    a = np.asarray(angle, dtype=np.float64)
    return a - TWO_PI * np.floor((a + np.pi) / TWO_PI)


def unwrap_about(angle: ArrayLike, centre: ArrayLike) -> NDArray[np.float64]:
    """Return ``angle`` shifted by multiples of 2*pi to lie within pi of ``centre``.

    Used for perturbation and sigma points that straddle +-pi before they are averaged.
    """
    c = np.asarray(centre, dtype=np.float64)
    return c + wrap(np.asarray(angle, dtype=np.float64) - c)


def circular_mean(angle: ArrayLike, weights: ArrayLike | None = None, axis: int = 0) -> NDArray[np.float64]:
    """Weighted circular mean ``atan2(sum w sin a, sum w cos a)`` along ``axis``."""
    a = np.asarray(angle, dtype=np.float64)
    if weights is None:
        s = np.sin(a).sum(axis=axis)
        c = np.cos(a).sum(axis=axis)
    else:
        w = np.asarray(weights, dtype=np.float64)
        s = (w * np.sin(a)).sum(axis=axis)
        c = (w * np.cos(a)).sum(axis=axis)
    return np.arctan2(s, c)
