"""The Rao-Blackwellised particle core shared by FastSLAM 1.0/2.0, UFastSLAM and SOFastSLAM.

A :class:`ParticleSet` is a bag of arrays (never a list of particle objects):

=================  ==============  ====================================================
``poses``          (M, 3)          x, y, theta (theta wrapped to [-pi, pi))
``log_weights``    (M,)            normalised log weights (``logsumexp == 0``)
``lm_mean``        (M, C, 2)       landmark means, C = capacity (>= used slots)
``lm_sqrt``        (M, C, 2, 2)    lower-triangular square roots of landmark covariances
``lm_count``       (M, C) int64    times each landmark was observed (0 = free slot)
``lm_misses``      (M, C) int64    consecutive epochs predicted visible but not observed
``lm_ids``         (M, C) int64    landmark id in each slot, -1 = free / deleted
``n_lm``           (M,) int64      slots used per particle (slots ``>= n_lm`` are free)
``extra``          dict            estimator-specific per-particle arrays (leading axis M),
                                   e.g. SOFastSLAM's pose square root (M, 3, 3)
=================  ==============  ====================================================

How an estimator uses it:

1. ``ps = make_particles(M, pose0, extra={...})``.
2. ``predict``: move ``ps.poses`` in place (and ``ps.extra`` arrays).
3. ``update``: find slots, for known ids ``find_slots(ps, ids)`` -> (M, k), -1 where the
   particle has not got the landmark yet; for unknown association see
   ``estimators.association``. Add per-observation log-likelihoods to ``ps.log_weights``,
   then ``normalise(ps)``; ``maybe_resample(ps, rng, threshold, method)``; update known
   landmarks in place (``ps.lm_mean[rows, slots]`` ...); add new ones with
   ``add_landmarks(ps, rows, means, sqrts, ids)`` (it grows the capacity geometrically,
   so re-read ``ps.lm_mean`` etc. after calling it; never cache the arrays across calls);
   finish with ``record_history(ps)``.
4. Resampling (``resample(ps, idx)``) gathers every array by index; sorted indices (what the
   resamplers return) in place, others by fancy indexing into new arrays. Either way every row
   is a copy: particles never share landmark storage. Slots from ``n_lm[i]`` on are free in
   particle ``i`` (id -1, zeros), which lets the in-place gather skip the unused capacity.

Ancestry: ``record_history`` stores the poses after each update in ``hist_poses (H, M, 3)``
and, for each particle, the index of its ancestor in the previous row (``hist_parent``);
resampling only composes the pending ancestor map, so no path is copied per resample.
``best_path`` back-tracks one particle's path on request (``estimators/particle_paths.py``: it walks
only down to where its previous walk joins; code that writes a stored row calls
``particle_paths.history_rewritten``). With ``hist_max > 0`` (a long-running
session) the history is bounded: when it holds ``hist_max`` rows the oldest half is dropped
(``hist_start`` counts the dropped rows), so paths cover the recent updates only.

Weights, N_eff and resampling live in ``estimators/particle_weights.py`` and are re-exported here
(``particles.normalise``, ``particles.maybe_resample``, ... keep working).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from numpy.typing import NDArray

from . import _particle_kernels as pk
from . import kernels as kn
from .angles import circular_mean, wrap
from .particle_paths import PathCache, best_index, best_path, forget_paths
from .particle_weights import (
    logsumexp, maybe_resample, n_eff, normalise, resample, stratified_indices, systematic_indices, weights,
)

__all__ = [
    "ParticleSet", "make_particles", "ensure_capacity", "add_landmarks", "find_slots", "delete_landmarks",
    "active_mask", "normalise", "weights", "n_eff", "stratified_indices", "systematic_indices", "resample",
    "maybe_resample", "record_history", "best_index", "best_path", "mean_pose", "pose_mean_cov",
    "pose_mean_cov_numpy", "particle_map", "particle_map_numpy", "sqrt_psd", "logsumexp", "wrap",
]

Array = NDArray[np.float64]
IntArray = NDArray[np.int64]


@dataclass
class ParticleSet:
    """Arrays of M particles (see the module docstring). Mutable: estimators update in place."""

    poses: Array
    log_weights: Array
    lm_mean: Array
    lm_sqrt: Array
    lm_count: IntArray
    lm_misses: IntArray
    lm_ids: IntArray
    n_lm: IntArray
    extra: dict[str, np.ndarray] = field(default_factory=dict)
    hist_poses: Array = field(default_factory=lambda: np.zeros((0, 0, 3)))
    hist_parent: IntArray = field(default_factory=lambda: np.zeros((0, 0), dtype=np.int64))
    n_hist: int = 0
    pending_parent: IntArray = field(default_factory=lambda: np.zeros(0, dtype=np.int64))
    hist_start: int = 0  # update index of history row 0 (rows dropped so far)
    hist_max: int = 0  # rows kept at most (0: unbounded); past it the oldest half is dropped
    path_cache: PathCache = field(default_factory=PathCache)  # best_path's last walk (particle_paths)

    @property
    def m(self) -> int:
        return int(self.poses.shape[0])

    @property
    def capacity(self) -> int:
        return int(self.lm_mean.shape[1])

    @property
    def max_landmarks(self) -> int:
        """Largest number of used slots over the particles."""
        return int(self.n_lm.max()) if self.n_lm.size else 0


def make_particles(
    m: int,
    pose: Array,
    capacity: int = 16,
    extra: dict[str, np.ndarray] | None = None,
    history_capacity: int = 256,
    history_max: int = 0,
) -> ParticleSet:
    """M particles at ``pose`` with equal weights and an empty map; ``history_max``: path rows
    kept (0: all; else at least 2, see the module docstring)."""
    if history_max < 0 or history_max == 1:
        raise ValueError(f"history_max: expected 0 (unbounded) or at least 2, got {history_max}")
    p = np.asarray(pose, dtype=np.float64).reshape(3).copy()
    p[2] = float(wrap(p[2]))
    ex = {} if extra is None else dict(extra)
    for k, v in ex.items():
        if v.shape[0] != m:
            raise ValueError(f"extra array {k!r} must have leading axis {m}, got {v.shape}")
    cap = max(int(capacity), 1)
    cap_h = max(int(history_capacity), 1)
    if history_max:
        cap_h = min(cap_h, int(history_max))
    return ParticleSet(
        poses=np.tile(p, (m, 1)),
        log_weights=np.full(m, -np.log(m)),
        lm_mean=np.zeros((m, cap, 2)),
        lm_sqrt=np.zeros((m, cap, 2, 2)),
        lm_count=np.zeros((m, cap), dtype=np.int64),
        lm_misses=np.zeros((m, cap), dtype=np.int64),
        lm_ids=np.full((m, cap), -1, dtype=np.int64),
        n_lm=np.zeros(m, dtype=np.int64),
        extra=ex,
        hist_poses=np.zeros((cap_h, m, 3)),
        hist_parent=np.zeros((cap_h, m), dtype=np.int64),
        n_hist=0,
        pending_parent=np.arange(m, dtype=np.int64),
        hist_max=int(history_max),
    )


def _grow(a: np.ndarray, axis: int, new: int, fill: float | int) -> np.ndarray:
    shape = list(a.shape)
    shape[axis] = new
    # zeros come from calloc's zero pages (a path history of M = 1000 grows to ~60 MB: 5x faster than a fill)
    out = np.zeros(shape, dtype=a.dtype) if fill == 0 else np.full(shape, fill, dtype=a.dtype)
    sl = [slice(None)] * a.ndim
    sl[axis] = slice(0, a.shape[axis])
    out[tuple(sl)] = a
    return out


def ensure_capacity(ps: ParticleSet, needed: int) -> None:
    """Make room for ``needed`` landmark slots per particle (capacity doubles; no per-step reallocation)."""
    cap = ps.capacity
    if needed <= cap:
        return
    new = max(needed, 2 * cap)
    ps.lm_mean = _grow(ps.lm_mean, 1, new, 0.0)
    ps.lm_sqrt = _grow(ps.lm_sqrt, 1, new, 0.0)
    ps.lm_count = _grow(ps.lm_count, 1, new, 0)
    ps.lm_misses = _grow(ps.lm_misses, 1, new, 0)
    ps.lm_ids = _grow(ps.lm_ids, 1, new, -1)


def add_landmarks(
    ps: ParticleSet,
    rows: IntArray,
    means: Array,
    sqrts: Array,
    ids: IntArray | None = None,
) -> IntArray:
    """Append one landmark to each particle in ``rows`` (rows may repeat); return the slots used.

    ``means`` (P, 2), ``sqrts`` (P, 2, 2) lower-triangular; ``ids`` (P,) default: the slot
    index (the id scheme of unknown association: ids 0, 1, 2, ... per particle).
    The count of a new landmark is 1 and its miss counter 0 (FastSLAM's initialisation, eqs. 35-37).
    """
    rows = np.asarray(rows, dtype=np.int64).reshape(-1)
    p = rows.shape[0]
    if p == 0:
        return np.zeros(0, dtype=np.int64)
    order = np.argsort(rows, kind="stable")
    sr = rows[order]
    first = np.searchsorted(sr, sr, side="left")
    rank_sorted = np.arange(p) - first
    rank = np.empty(p, dtype=np.int64)
    rank[order] = rank_sorted
    slots = ps.n_lm[rows] + rank
    ensure_capacity(ps, int(slots.max()) + 1)
    ps.lm_mean[rows, slots] = means
    ps.lm_sqrt[rows, slots] = sqrts
    ps.lm_count[rows, slots] = 1
    ps.lm_misses[rows, slots] = 0
    ps.lm_ids[rows, slots] = slots if ids is None else np.asarray(ids, dtype=np.int64).reshape(-1)
    np.add.at(ps.n_lm, rows, 1)
    return slots


def find_slots(ps: ParticleSet, ids: IntArray) -> IntArray:
    """Slot of each landmark id in each particle, (M, k); -1 where the particle lacks it."""
    ids = np.asarray(ids, dtype=np.int64).reshape(-1)
    n = ps.max_landmarks
    out = np.full((ps.m, ids.shape[0]), -1, dtype=np.int64)
    if n == 0 or ids.shape[0] == 0:
        return out
    lid = ps.lm_ids[:, :n]
    for j, i in enumerate(ids):
        hit = lid == i
        any_ = hit.any(axis=1)
        out[any_, j] = hit[any_].argmax(axis=1)
    return out


def delete_landmarks(ps: ParticleSet, rows: IntArray, slots: IntArray) -> None:
    """Delete landmarks: the slots become free (id -1, count 0); ``n_lm`` is not reduced."""
    ps.lm_ids[rows, slots] = -1
    ps.lm_count[rows, slots] = 0
    ps.lm_misses[rows, slots] = 0


def active_mask(ps: ParticleSet) -> NDArray[np.bool_]:
    """(M, n) mask of the slots holding a landmark, n = ``ps.max_landmarks``."""
    return ps.lm_ids[:, : ps.max_landmarks] >= 0


def record_history(ps: ParticleSet) -> None:
    """Store the current poses as a new path row with their ancestors in the previous row."""
    h = ps.n_hist
    if h < ps.hist_poses.shape[0] and not (ps.hist_max and h >= ps.hist_max) and ps.pending_parent.shape == (ps.m,):
        pk.record_row(ps.hist_poses, ps.hist_parent, h, ps.poses, ps.pending_parent)  # the usual case, compiled
        ps.n_hist = h + 1
        return
    if ps.hist_max and h >= ps.hist_max:
        # Drop the oldest rows, keeping the newest half: each kept row's ancestors are in the
        # row before it, so the kept rows back-track on their own (the first one's parents
        # are never read).
        keep = ps.hist_max // 2
        ps.hist_poses[:keep] = ps.hist_poses[h - keep : h].copy()
        ps.hist_parent[:keep] = ps.hist_parent[h - keep : h].copy()
        ps.hist_start += h - keep
        h = keep
        forget_paths(ps)
    if h >= ps.hist_poses.shape[0]:
        new = 2 * ps.hist_poses.shape[0]
        if ps.hist_max:
            new = min(new, ps.hist_max)
        ps.hist_poses = _grow(ps.hist_poses, 0, new, 0.0)
        ps.hist_parent = _grow(ps.hist_parent, 0, new, 0)
    ps.hist_poses[h] = ps.poses
    ps.hist_parent[h] = ps.pending_parent
    ps.pending_parent = np.arange(ps.m, dtype=np.int64)
    ps.n_hist = h + 1


def mean_pose(ps: ParticleSet) -> Array:
    """Weighted mean pose; circular mean for the heading (compiled; called after every control)."""
    out = np.empty(3)
    kn.weighted_mean_pose(ps.poses, ps.log_weights, out)
    return out


def pose_mean_cov(ps: ParticleSet, w: Array | None = None) -> tuple[Array, Array]:
    """Weighted mean and covariance of the particle poses (heading deviations wrapped about the mean);
    ``w``: the normalised weights if the caller has them already (``weights(ps)``).

    The deviations in one compiled pass (``_particle_kernels.pose_deviations``); the sums, sines and
    cosines by numpy as in :func:`pose_mean_cov_numpy`, whose values it gives exactly.
    """
    if w is None:
        w = weights(ps)
    p = ps.poses
    mean = np.empty(3)
    mean[:2] = w @ p[:, :2]
    mean[2] = float(circular_mean(p[:, 2], w))
    m = p.shape[0]
    d, dw = np.empty((m, 3)), np.empty((m, 3))
    pk.pose_deviations(p, mean, w, d, dw)
    cov = dw.T @ d
    return mean, 0.5 * (cov + cov.T)


def pose_mean_cov_numpy(ps: ParticleSet) -> tuple[Array, Array]:
    """:func:`pose_mean_cov` in numpy expressions (the reference)."""
    w = weights(ps)
    p = ps.poses
    mean = np.empty(3)
    mean[:2] = w @ p[:, :2]
    mean[2] = float(circular_mean(p[:, 2], w))
    d = p - mean
    d[:, 2] = wrap(d[:, 2])
    cov = (d * w[:, None]).T @ d
    return mean, 0.5 * (cov + cov.T)


def particle_map(ps: ParticleSet, i: int) -> tuple[IntArray, Array, Array]:
    """Map of particle ``i``: ``(ids (L,), means (L, 2), covariances (L, 2, 2))``, sorted by id.

    The selection in one compiled call (``_particle_kernels.map_rows``), the covariances ``S S^T`` by
    numpy's matmul of the same square roots: the values of :func:`particle_map_numpy` exactly.
    """
    ids, means, s = pk.map_rows(ps.lm_ids, ps.lm_mean, ps.lm_sqrt, int(i), int(ps.n_lm[i]))
    return ids, means, s @ np.swapaxes(s, -1, -2)


def particle_map_numpy(ps: ParticleSet, i: int) -> tuple[IntArray, Array, Array]:
    """:func:`particle_map` by numpy indexing (the reference)."""
    n = int(ps.n_lm[i])
    ids = ps.lm_ids[i, :n]
    keep = np.flatnonzero(ids >= 0)
    keep = keep[np.argsort(ids[keep], kind="stable")]
    s = ps.lm_sqrt[i, keep]
    return ids[keep].copy(), ps.lm_mean[i, keep].copy(), s @ np.swapaxes(s, -1, -2)


def sqrt_psd(cov: Array) -> Array:
    """Lower-triangular square root of a symmetric PSD matrix (QR of the eigen square root; works when singular)."""
    c = np.asarray(cov, dtype=np.float64)
    vals, vecs = np.linalg.eigh(0.5 * (c + c.T))
    if np.min(vals) < -1e-12 * max(1.0, float(np.max(np.abs(vals)))):
        raise ValueError("covariance is not positive semi-definite")
    a = vecs * np.sqrt(np.clip(vals, 0.0, None))
    r = np.linalg.qr(a.T, mode="r")
    s = r.T
    sign = np.where(np.diag(s) < 0, -1.0, 1.0)
    return s * sign[None, :]
