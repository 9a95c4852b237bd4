"""Compiled (numba) helpers of ``estimators.particles``: resampling's gather done in place.

The resamplers (stratified, systematic) return non-decreasing indices. For those the gather
``a[:] = a[idx]`` can run in place, row by row, without a temporary: a row ``i`` whose source
``p = idx[i]`` lies after it is written in a forward pass (every later row still holds its
original), then the rows whose source lies before them in a backward pass (a monotone ``idx``
never makes a forward row the source of a backward one: ``p < i`` with ``idx[p] > p`` would give
``idx[p] > p = idx[i]``). Rows with ``idx[i] == i`` are not touched.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

import numpy as np
from numba import njit

if TYPE_CHECKING:  # pragma: no cover
    from .particles import ParticleSet

__all__ = ["sorted_in_range", "gather_sorted_rows", "resample_in_place"]


@njit(cache=True, nogil=True)
def sorted_in_range(idx: np.ndarray, m: int) -> bool:
    """Whether ``idx`` (m,) is non-decreasing with every value in ``[0, m)``."""
    if idx.shape[0] != m or m == 0:
        return False
    if idx[0] < 0 or idx[m - 1] >= m:
        return False
    for i in range(1, m):
        if idx[i] < idx[i - 1]:
            return False
    return True


@njit(cache=True, nogil=True)
def gather_sorted_rows(a: np.ndarray, idx: np.ndarray, width: int) -> None:
    """``a[i, :width] = a_before[idx[i], :width]`` for every row, in place (``idx`` as :func:`sorted_in_range`)."""
    m = a.shape[0]
    for i in range(m):
        p = idx[i]
        if p > i:
            for c in range(width):
                a[i, c] = a[p, c]
    for i in range(m - 1, -1, -1):
        p = idx[i]
        if p < i:
            for c in range(width):
                a[i, c] = a[p, c]


def resample_in_place(ps: ParticleSet, idx: np.ndarray) -> bool:
    """``particles.resample`` in place when ``idx`` is sorted and every array C-contiguous; whether it ran."""
    m = ps.m
    whole = [ps.poses, ps.n_lm, ps.pending_parent, *ps.extra.values()]
    slots = [ps.lm_mean, ps.lm_sqrt, ps.lm_count, ps.lm_misses, ps.lm_ids]
    if idx.ndim != 1 or not sorted_in_range(idx, m):
        return False
    if not all(a.flags.c_contiguous and a.shape[0] == m and a.dtype.kind in "fiub" for a in whole + slots):
        return False
    n = ps.max_landmarks
    for a in whole:
        rows = a.reshape(m, -1)  # a view (C-contiguous)
        gather_sorted_rows(rows, idx, rows.shape[1])
    for a in slots:
        rows = a.reshape(m, -1)
        gather_sorted_rows(rows, idx, n * (rows.shape[1] // a.shape[1]))  # the used slots only
    ps.log_weights = np.full(m, -np.log(m))
    return True
