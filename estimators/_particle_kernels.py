"""Compiled (numba) helpers of ``estimators.particles``: resampling's gather done in place.

The resamplers (stratified, systematic) return non-decreasing indices. For those the gather
``a[:] = a[idx]`` can run in place, row by row, without a temporary: a row ``i`` whose source
``p = idx[i]`` lies after it is written in a forward pass (every later row still holds its
original), then the rows whose source lies before them in a backward pass (a monotone ``idx``
never makes a forward row the source of a backward one: ``p < i`` with ``idx[p] > p`` would give
``idx[p] > p = idx[i]``). Rows with ``idx[i] == i`` are not touched.

The epoch's weight bookkeeping is compiled too (one call each instead of several numpy calls,
which dominate an epoch at M = 100): :func:`normalise_finite`, :func:`weights_neff`,
:func:`resample_strata_in_place` (the resampler's indices and the gather in one call),
:func:`record_row` (a path row), :func:`back_track` and :func:`back_track_cached`
(``particle_paths.best_path``'s walks), :func:`map_rows` (``particles.particle_map``'s selection), :func:`pose_deviations`
(``particles.pose_mean_cov``'s). Their sums run left to right where numpy sums pairwise and ``math.exp`` is libm's where numpy has its own, so
they differ from the numpy expressions they replace in rounding only (docs/equivariant.md).
"""

from __future__ import annotations

import math

from typing import TYPE_CHECKING

import numpy as np
from numba import njit

from . import kernels as kn

if TYPE_CHECKING:  # pragma: no cover
    from .particles import ParticleSet

__all__ = [
    "strata_indices", "sorted_in_range", "gather_sorted_rows", "resample_in_place", "normalise_finite",
    "weights_neff", "resample_strata_in_place", "record_row", "back_track", "back_track_cached",
    "map_rows", "stable_argsort", "pose_deviations",
]


@njit(cache=True, nogil=True)
def strata_indices(w: np.ndarray, r: np.ndarray) -> np.ndarray:
    """Resampling indices for the points ``u_i = (i + r_i) / M`` (``r`` (M,) stratified, (1,) systematic).

    ``c = cumsum(w) / c[-1]`` (a running sum, as ``np.cumsum``); index ``i`` = the number of
    ``c`` at most ``u_i`` (``np.searchsorted(c, u, "right")``), at most ``M - 1``. The points rise,
    so one merge pass finds them all. Non-decreasing by construction.
    """
    m = w.shape[0]
    c = np.empty(m)
    acc = 0.0
    for i in range(m):
        acc += w[i]
        c[i] = acc
    last = c[m - 1]
    for i in range(m):
        c[i] /= last
    out = np.empty(m, dtype=np.int64)
    one = r.shape[0] == 1
    j = 0
    for i in range(m):
        u = (i + (r[0] if one else r[i])) / m
        while j < m and c[j] <= u:
            j += 1
        out[i] = j if j < m else m - 1
    return out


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


@njit(cache=True, nogil=True, inline="always")
def _copy_particle(i, p, n, poses, n_lm, parent, lm_mean, lm_sqrt, lm_count, lm_misses, lm_ids, extra):
    for c in range(poses.shape[1]):
        poses[i, c] = poses[p, c]
    n_lm[i] = n_lm[p]
    parent[i] = parent[p]
    for s in range(n):
        lm_mean[i, s, 0] = lm_mean[p, s, 0]
        lm_mean[i, s, 1] = lm_mean[p, s, 1]
        lm_sqrt[i, s, 0, 0] = lm_sqrt[p, s, 0, 0]
        lm_sqrt[i, s, 0, 1] = lm_sqrt[p, s, 0, 1]
        lm_sqrt[i, s, 1, 0] = lm_sqrt[p, s, 1, 0]
        lm_sqrt[i, s, 1, 1] = lm_sqrt[p, s, 1, 1]
        lm_count[i, s] = lm_count[p, s]
        lm_misses[i, s] = lm_misses[p, s]
        lm_ids[i, s] = lm_ids[p, s]
    for r in range(extra.shape[1]):
        for c in range(extra.shape[2]):
            extra[i, r, c] = extra[p, r, c]


@njit(cache=True, nogil=True)
def _gather_particles(idx, n, poses, n_lm, parent, lm_mean, lm_sqrt, lm_count, lm_misses, lm_ids, extra):
    """The two passes of :func:`gather_sorted_rows` over the standard particle arrays and one (M, a, b)
    extra array at once; ``False`` (nothing touched) unless ``idx`` is :func:`sorted_in_range`."""
    m = poses.shape[0]
    if not sorted_in_range(idx, m) or extra.shape[0] != m:
        return False
    for i in range(m):
        p = idx[i]
        if p > i:
            _copy_particle(i, p, n, poses, n_lm, parent, lm_mean, lm_sqrt, lm_count, lm_misses, lm_ids, extra)
    for i in range(m - 1, -1, -1):
        p = idx[i]
        if p < i:
            _copy_particle(i, p, n, poses, n_lm, parent, lm_mean, lm_sqrt, lm_count, lm_misses, lm_ids, extra)
    return True


def resample_in_place(ps: ParticleSet, idx: np.ndarray) -> bool:
    """``particles.resample`` in place when ``idx`` is :func:`sorted_in_range`; whether it ran.

    Of the landmark arrays only the first ``max_landmarks`` slots are gathered: the slots from
    ``n_lm[i]`` on are free (id -1, zeros) in every particle ``i``, so those beyond the largest
    ``n_lm`` are free in every source and every destination row alike. One compiled call when the
    estimator carries at most one extra (M, a, b) array (every estimator here), else one more per extra.
    """
    m = ps.m
    if idx.ndim != 1 or idx.shape[0] != m:
        return False
    extra = list(ps.extra.values())
    one = extra[0] if len(extra) == 1 and extra[0].ndim == 3 else np.empty((m, 0, 0))
    rest = [] if len(extra) == 1 and extra[0].ndim == 3 else extra
    if any(a.shape[0] != m or a.dtype.kind not in "fiub" for a in rest):
        return False
    if not _gather_particles(
        idx, ps.max_landmarks, ps.poses, ps.n_lm, ps.pending_parent, ps.lm_mean, ps.lm_sqrt, ps.lm_count,
        ps.lm_misses, ps.lm_ids, one,
    ):  # fmt: skip
        return False
    for a in rest:
        r = a.reshape(m, -1)  # a view when C-contiguous; otherwise write back the gathered copy
        gather_sorted_rows(r, idx, r.shape[1])
        if not np.shares_memory(r, a):
            a[...] = r.reshape(a.shape)
    ps.log_weights = np.full(m, -np.log(m))
    return True


@njit(cache=True, nogil=True)
def normalise_finite(lw: np.ndarray) -> bool:
    """``lw -= logsumexp(lw)`` in place when the maximum of ``lw`` is finite (no NaN, no +inf, not all
    -inf); ``False`` (nothing touched) otherwise, for ``particles.normalise``'s careful path."""
    m = lw.shape[0]
    if m == 0:
        return False
    mx = -np.inf
    for i in range(m):
        v = lw[i]
        if not v <= mx:  # NaN lands here too
            if math.isnan(v):
                return False
            mx = v
    if not math.isfinite(mx):
        return False
    s = 0.0
    for i in range(m):
        s += math.exp(lw[i] - mx)
    c = mx + math.log(s)
    for i in range(m):
        lw[i] = lw[i] - c
    return True


@njit(cache=True, nogil=True)
def weights_neff(lw: np.ndarray, w: np.ndarray) -> float:
    """Normalised weights ``w = exp(lw - max) / sum`` into ``w`` and the effective sample size ``1 / sum w^2``."""
    m = lw.shape[0]
    mx = lw[0]
    for i in range(1, m):
        if lw[i] > mx:
            mx = lw[i]
    s = 0.0
    for i in range(m):
        e = math.exp(lw[i] - mx)
        w[i] = e
        s += e
    q = 0.0
    for i in range(m):
        v = w[i] / s
        w[i] = v
        q += v * v
    return 1.0 / q


@njit(cache=True, nogil=True)
def resample_strata_in_place(
    w, r, lw_value, lw, poses, n_lm, parent, lm_mean, lm_sqrt, lm_count, lm_misses, lm_ids, extra
):  # fmt: skip
    """:func:`strata_indices` of ``w`` and ``r``, the in-place gather of :func:`_gather_particles` over the
    first ``max(n_lm)`` slots, and ``lw[:] = lw_value``: ``particles.resample`` of the resampler's indices
    in one call. Returns ``False`` (nothing touched) when ``extra`` is not (M, a, b)."""
    m = poses.shape[0]
    if extra.shape[0] != m:
        return False
    n = 0
    for i in range(m):
        if n_lm[i] > n:
            n = n_lm[i]
    idx = strata_indices(w, r)
    _gather_particles(idx, n, poses, n_lm, parent, lm_mean, lm_sqrt, lm_count, lm_misses, lm_ids, extra)
    for i in range(m):
        lw[i] = lw_value
    return True


@njit(cache=True, nogil=True)
def record_row(hist_poses, hist_parent, h, poses, pending):
    """Path row ``h``: ``hist_poses[h] = poses``, ``hist_parent[h] = pending``, then ``pending[i] = i``."""
    for i in range(poses.shape[0]):
        hist_poses[h, i, 0] = poses[i, 0]
        hist_poses[h, i, 1] = poses[i, 1]
        hist_poses[h, i, 2] = poses[i, 2]
        hist_parent[h, i] = pending[i]
        pending[i] = i


@njit(cache=True, nogil=True)
def back_track(hist_poses, hist_parent, h, j, path):
    """``particles.best_path``'s walk: ``path[t] = hist_poses[t, j_t]`` for ``t = h-1 .. 0``, starting at
    ``j_{h-1} = j`` and going to each row's ancestor ``j_{t-1} = hist_parent[t, j_t]``."""
    for t in range(h - 1, -1, -1):
        path[t, 0] = hist_poses[t, j, 0]
        path[t, 1] = hist_poses[t, j, 1]
        path[t, 2] = hist_poses[t, j, 2]
        j = hist_parent[t, j]


@njit(cache=True, nogil=True)
def back_track_cached(hist_poses, hist_parent, h, j, anc, path, n_valid):
    """:func:`back_track` into a cached walk (``particle_paths.best_path``): ``anc[t]``/``path[t]`` hold the
    previous walk's particle and pose at row ``t``, for ``t < n_valid``. Walks down from row ``h - 1`` writing
    ``anc`` and ``path`` until a row ``t < n_valid`` where ``anc[t] == j_t``: rows ``0..t`` are then the
    previous walk's already. Returns the number of rows walked (-1, nothing written: ``anc`` or ``path``
    has fewer than ``h`` rows)."""
    if anc.shape[0] < h or path.shape[0] < h:
        return -1
    walked = 0
    for t in range(h - 1, -1, -1):
        if t < n_valid and anc[t] == j:
            break
        anc[t] = j
        path[t, 0] = hist_poses[t, j, 0]
        path[t, 1] = hist_poses[t, j, 1]
        path[t, 2] = hist_poses[t, j, 2]
        j = hist_parent[t, j]
        walked += 1
    return walked


@njit(cache=True, nogil=True)
def stable_argsort(vals, k):
    """The order of ``np.argsort(vals[:k], kind="stable")`` (the same permutation: a stable sort's is
    unique). ``vals`` already non-decreasing (the usual map) is one pass; otherwise a bottom-up merge
    sort of the indices, written here because numba's own ``argsort(kind="mergesort")`` takes ~3 s to
    compile on a fresh clone (the first map a live session publishes would wait for it)."""
    order = np.empty(k, dtype=np.int64)
    for r in range(k):
        order[r] = r
    done = True
    for r in range(1, k):
        if vals[r] < vals[r - 1]:
            done = False
            break
    if done:
        return order
    tmp = np.empty(k, dtype=np.int64)
    width = 1
    while width < k:
        lo = 0
        while lo < k:
            mid = min(lo + width, k)
            hi = min(lo + 2 * width, k)
            a = lo
            b = mid
            for o in range(lo, hi):
                if a < mid and (b >= hi or vals[order[a]] <= vals[order[b]]):  # ties: the left run first
                    tmp[o] = order[a]
                    a += 1
                else:
                    tmp[o] = order[b]
                    b += 1
            lo = hi
        order, tmp = tmp, order
        width *= 2
    return order


@njit(cache=True, nogil=True)
def map_rows(lm_ids, lm_mean, lm_sqrt, i, n):
    """``particles.particle_map``'s selection: the landmarks of particle ``i`` among its first ``n`` slots
    (id >= 0), ordered by id (:func:`stable_argsort`, as ``np.argsort(kind="stable")``); returns copies
    ``(ids (L,), means (L, 2), square roots (L, 2, 2))``."""
    keep = np.empty(n, dtype=np.int64)
    vals = np.empty(n, dtype=np.int64)
    k = 0
    for s in range(n):
        if lm_ids[i, s] >= 0:
            keep[k] = s
            vals[k] = lm_ids[i, s]
            k += 1
    order = stable_argsort(vals, k)
    ids = np.empty(k, dtype=np.int64)
    means = np.empty((k, 2))
    sqrts = np.empty((k, 2, 2))
    for r in range(k):
        s = keep[order[r]]
        ids[r] = lm_ids[i, s]
        means[r, 0] = lm_mean[i, s, 0]
        means[r, 1] = lm_mean[i, s, 1]
        sqrts[r, 0, 0] = lm_sqrt[i, s, 0, 0]
        sqrts[r, 0, 1] = lm_sqrt[i, s, 0, 1]
        sqrts[r, 1, 0] = lm_sqrt[i, s, 1, 0]
        sqrts[r, 1, 1] = lm_sqrt[i, s, 1, 1]
    return ids, means, sqrts


@njit(cache=True, nogil=True)
def pose_deviations(poses, mean, w, d, dw):
    """``particles.pose_mean_cov``'s deviations in one pass: ``d = poses - mean`` with the heading's
    wrapped (``kernels.wrap``, bit-identical to ``angles.wrap``) and ``dw = d * w[:, None]``; the same
    IEEE operations as the numpy expressions, so the same values."""
    for i in range(poses.shape[0]):
        d0 = poses[i, 0] - mean[0]
        d1 = poses[i, 1] - mean[1]
        d2 = kn.wrap(poses[i, 2] - mean[2])
        d[i, 0] = d0
        d[i, 1] = d1
        d[i, 2] = d2
        dw[i, 0] = d0 * w[i]
        dw[i, 1] = d1 * w[i]
        dw[i, 2] = d2 * w[i]
