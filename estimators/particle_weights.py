"""Particle weights and resampling of a :class:`~estimators.particles.ParticleSet` (split out of
``estimators/particles.py``, which re-exports every name here; docs/design.md, "particle core API").

Log weights are kept normalised (``logsumexp == 0``); ``N_eff = 1 / sum(w_i^2)`` decides when to
resample (``N_eff < threshold * M``, the simulator's rule); the stratified and systematic
resamplers return non-decreasing indices, which :func:`resample` gathers in place
(``_particle_kernels``, docs/equivariant.md for the rounding-level differences of the compiled sums).
"""

from __future__ import annotations

from functools import lru_cache
from typing import TYPE_CHECKING

import numpy as np
from numpy.typing import NDArray

from . import _particle_kernels as pk

if TYPE_CHECKING:  # pragma: no cover
    from .particles import ParticleSet

__all__ = [
    "logsumexp", "normalise", "weights", "n_eff", "stratified_indices", "systematic_indices", "resample",
    "maybe_resample",
]

Array = NDArray[np.float64]
IntArray = NDArray[np.int64]


def logsumexp(a: Array) -> float:
    """``log(sum(exp(a)))`` without overflow/underflow."""
    mx = float(np.max(a))
    if not np.isfinite(mx):
        return mx
    return mx + float(np.log(np.sum(np.exp(a - mx))))


def normalise(ps: ParticleSet) -> None:
    """Normalise the log weights in place with log-sum-exp (NaN/+inf count as zero weight; all zero -> uniform)."""
    lw = ps.log_weights
    if pk.normalise_finite(lw):  # the usual case, compiled: no NaN, no +inf, not all -inf
        return
    bad = ~np.isfinite(lw) & ~(lw == -np.inf)
    if bad.any():
        lw[bad] = -np.inf
    s = logsumexp(lw)
    if not np.isfinite(s):
        lw[:] = -np.log(ps.m)
        return
    lw -= s


def weights(ps: ParticleSet) -> Array:
    """Normalised weights ``exp(log_weights - logsumexp)``."""
    lw = ps.log_weights
    w = np.exp(lw - np.max(lw))
    return w / w.sum()


def n_eff(ps: ParticleSet) -> float:
    """Effective sample size ``1 / sum(w_i^2)`` of the normalised weights."""
    w = weights(ps)
    return float(1.0 / np.dot(w, w))


def stratified_indices(w: Array, rng: np.random.Generator) -> IntArray:
    """Stratified resampling: one uniform draw in each stratum [i/M, (i+1)/M) (``u = (i + r_i) / M``,
    index = how many normalised cumulative weights are <= u; compiled, ``_particle_kernels.strata_indices``)."""
    w = np.ascontiguousarray(w, dtype=np.float64)
    return pk.strata_indices(w, rng.random(w.shape[0]))


def systematic_indices(w: Array, rng: np.random.Generator) -> IntArray:
    """Systematic resampling: one uniform offset shared by all strata."""
    w = np.ascontiguousarray(w, dtype=np.float64)
    return pk.strata_indices(w, np.full(1, rng.random()))


def resample(ps: ParticleSet, idx: IntArray) -> None:
    """Replace the particles by ``ps[idx]`` (every row a copy, never a view); weights -> 1/M.

    Non-decreasing indices in ``[0, M)`` (what the resamplers return) are gathered in place
    (``_particle_kernels.gather_sorted_rows``; of the landmark arrays only the first
    ``max_landmarks`` slots, the others are free in every particle); other indices by fancy
    indexing into new arrays. Both leave the same values.
    """
    idx = np.asarray(idx, dtype=np.int64)
    if pk.resample_in_place(ps, idx):
        return
    ps.poses = ps.poses[idx]
    ps.lm_mean = ps.lm_mean[idx]
    ps.lm_sqrt = ps.lm_sqrt[idx]
    ps.lm_count = ps.lm_count[idx]
    ps.lm_misses = ps.lm_misses[idx]
    ps.lm_ids = ps.lm_ids[idx]
    ps.n_lm = ps.n_lm[idx]
    ps.extra = {k: v[idx] for k, v in ps.extra.items()}
    ps.pending_parent = ps.pending_parent[idx]
    ps.log_weights = np.full(ps.m, -np.log(ps.m))


def maybe_resample(
    ps: ParticleSet, rng: np.random.Generator, threshold: float = 0.75, method: str = "stratified"
) -> bool:
    """Resample when ``N_eff < threshold * M`` (the simulator's rule); return whether it did."""
    m = ps.m
    w = np.empty(m)
    neff = pk.weights_neff(ps.log_weights, w)  # == weights(ps), n_eff(ps) to rounding, one compiled pass
    if neff >= threshold * m:
        return False
    if method == "stratified":
        r = rng.random(m)
    elif method == "systematic":
        r = np.full(1, rng.random())
    else:
        raise ValueError(f"unknown resampler {method!r}")
    extra = list(ps.extra.values())
    if len(extra) == 1 and extra[0].ndim == 3 and ps.log_weights.shape == (m,):
        # the resampler's indices and resample()'s in-place gather in one compiled call
        if pk.resample_strata_in_place(
            w, r, _uniform_log_weight(m), ps.log_weights, ps.poses, ps.n_lm, ps.pending_parent, ps.lm_mean,
            ps.lm_sqrt, ps.lm_count, ps.lm_misses, ps.lm_ids, extra[0],
        ):  # fmt: skip
            return True
    resample(ps, pk.strata_indices(w, r))
    return True


@lru_cache(maxsize=64)
def _uniform_log_weight(m: int) -> float:
    """``-np.log(m)``, the log weight after resampling (numpy's log, as ``resample`` fills it)."""
    return float(-np.log(m))
