"""SOFastSLAM islands: K independent SOFastSLAM filters on the same data, their estimates averaged.

The island particle model *without interaction* (Verge, Dubarry, Del Moral & Moulines 2015, "On parallel
implementation of sequential Monte Carlo methods: the island particle model", Statistics and Computing
25(2)): the M particles are split into K islands of about M/K particles; each island is a complete
SOFastSLAM (docs/design.md; the paper's eqs. 9-38: DD2 proposal, landmark updates, weights, resampling
inside the island only) with its own random stream; the estimate is the equal-weight average of the
islands' estimates (Verge et al., the non-interacting island estimator). docs/pareto.md ("Islands")
gives the reason and the measurements: with total path degeneracy every island's map is conditioned on
one ancestral path, a single draw from the path posterior, whatever its size; K islands carry K
independent draws, and their average approaches the posterior mean.

- ``mean_pose``: positions the arithmetic mean of the islands' weighted-mean poses, heading the circular
  mean of their headings (:func:`estimators.angles.circular_mean`); each island's mean pose is the
  paper's weighted mean (the estimate eq. 39 scores).
- ``estimate``: that pose; the covariance of the equal-weight mixture of the islands' Gaussians
  (moment-matched: mean of ``P_k + d_k d_k^T``, heading deviations ``d_k`` wrapped about the mean); the map,
  path and NIS of the *medoid* island, the one whose mean pose is nearest the average (position
  distance): a map cannot be averaged across islands in general (under unknown association their
  landmark sets differ), and the medoid's map is the one consistent with the reported pose. ``n_eff``: the
  sum of the islands' (each island resamples on its own N_eff); ``particles``: M.

Options: ``islands=K`` (an integer, 1 <= K <= M; default ``min(DEFAULT_ISLANDS, M)``, so that ``run`` and
``score`` without ``--option islands=K`` run islands too; docs/pareto.md gives the measured choice); the other options go to every island
(e.g. ``time_update``, ``backend``). Island k has ``M // K`` particles, one more for the first ``M % K``.
Random numbers: island 0 draws from the injected Generator itself, islands 1..K-1 from its children
(``Generator.spawn``, which does not draw from the parent's stream), so ``islands=1`` is plain SOFastSLAM
with the same Generator, number for number (tests/test_islands.py).

A loop over the K islands (written here, not vectorised): each island's compiled kernels run over its
own particles, so a step costs K kernel calls of M/K particles instead of one of M; the per-call
overhead dominates at small M/K (docs/pareto.md gives the measured CPU). Registered as
``sofastslam-islands``; the paper's ``sofastslam`` stays the default.
"""

from __future__ import annotations

import logging

import numpy as np
from numpy.typing import NDArray

from . import particles as pc
from .angles import circular_mean, wrap
from .base import Estimate, Estimator, FilterConfig
from .sofastslam import SOFastSLAM

__all__ = ["SOFastSLAMIslands", "DEFAULT_ISLANDS", "island_sizes", "average_poses", "mixture_cov"]

log = logging.getLogger(__name__)

Array = NDArray[np.float64]

#: Islands when ``options`` has no ``islands`` (capped at M): the averaging's gain had levelled off by K = 16
#: on the paper's world (docs/pareto.md, "Islands").
DEFAULT_ISLANDS = 16


def island_sizes(particles: int, islands: int) -> list[int]:
    """The particles of each of ``islands`` islands: ``particles // islands``, one more for the first remainder."""
    if isinstance(islands, bool) or not isinstance(islands, (int, np.integer)) or not 1 <= islands <= particles:
        raise ValueError(f"option 'islands': expected an integer in [1, particles={particles}], got {islands!r}")
    q, r = divmod(int(particles), int(islands))
    return [q + (1 if k < r else 0) for k in range(int(islands))]


def average_poses(poses: Array) -> Array:
    """The average of poses along axis 0 (``(K, ..., 3)``): mean x, y; circular mean heading."""
    p = np.asarray(poses, dtype=np.float64)
    out = p.mean(axis=0)
    out[..., 2] = circular_mean(p[..., 2], axis=0)
    return out


def mixture_cov(means: Array, covs: Array, mean: Array) -> Array:
    """Covariance of the equal-weight mixture of ``N(means[k], covs[k])`` about ``mean`` (heading wrapped)."""
    d = np.asarray(means, dtype=np.float64) - mean
    d[:, 2] = wrap(d[:, 2])
    return np.mean(covs, axis=0) + d.T @ d / d.shape[0]


class _Island(SOFastSLAM):
    """SOFastSLAM that also sums the log of each epoch's weight normaliser: ``log_evidence`` is the log of
    the island's estimate of the data's likelihood (the product over epochs of the weighted mean
    incremental weight, eq. 27; the normalising constant of Verge et al.'s island weights)."""

    name = "sofastslam-island"

    def __init__(self, config: FilterConfig, rng: np.random.Generator) -> None:
        super().__init__(config, rng)
        self.log_evidence = 0.0

    def _finish(self, ps: pc.ParticleSet, kind: NDArray[np.int8], slot: NDArray[np.int64], nis: Array, best: int) -> None:
        lw = ps.log_weights  # normalised before the epoch, plus its log incremental weights
        top = float(np.max(lw))
        if np.isfinite(top):
            self.log_evidence += top + float(np.log(np.sum(np.exp(lw - top))))
        super()._finish(ps, kind, slot, nis, best)

    def reset(self, pose: Array | None = None) -> None:
        super().reset(pose)
        self.log_evidence = 0.0


class SOFastSLAMIslands(Estimator):
    """K non-interacting SOFastSLAM islands, their estimates averaged (module docstring)."""

    name = "sofastslam-islands"

    def __init__(self, config: FilterConfig, rng: np.random.Generator) -> None:
        super().__init__(config, rng)
        opts = dict(config.options)
        k = opts.pop("islands", min(DEFAULT_ISLANDS, config.particles))
        sizes = island_sizes(config.particles, k)
        rngs = [rng, *rng.spawn(len(sizes) - 1)] if len(sizes) > 1 else [rng]
        self.islands: list[_Island] = [
            _Island(config.with_(particles=m, options=dict(opts)), g) for m, g in zip(sizes, rngs)
        ]
        self._buf = np.zeros((len(sizes), 0, 3))
        log.debug("sofastslam-islands: %d islands of %s particles", len(sizes), sizes)

    @property
    def ps(self) -> pc.ParticleSet:
        """The first island's particles (kernel warm-up and diagnostics only; the estimate is :meth:`estimate`)."""
        return self.islands[0].ps

    @property
    def last_nis(self) -> Array:
        """NIS of the last update: the medoid island's (as :meth:`estimate` reports)."""
        return self.islands[self._medoid(self._island_means())].last_nis

    def predict(self, control: Array, dt: float) -> None:
        for isl in self.islands:
            isl.predict(control, dt)

    def predict_many(self, controls: Array, dts: Array, out: Array) -> None:
        """``for j: predict(controls[j], dts[j]); out[j] = mean_pose()``: each island's own ``predict_many``."""
        n = len(dts)
        if len(self.islands) == 1:
            self.islands[0].predict_many(controls, dts, out)
            return
        if self._buf.shape[1] < n:
            self._buf = np.zeros((len(self.islands), n, 3))
        for k, isl in enumerate(self.islands):
            isl.predict_many(controls, dts, self._buf[k, :n])
        out[:] = average_poses(self._buf[:, :n])

    def update(self, z: Array, ids: NDArray[np.int64] | None) -> None:
        for isl in self.islands:
            isl.update(z, ids)

    def island_weights(self) -> Array:
        """Normalised ``exp(log_evidence)`` of the islands (diagnostic: how unequal their evidence is)."""
        le = np.array([isl.log_evidence for isl in self.islands])
        w = np.exp(le - le.max())
        return w / w.sum()

    def _island_means(self) -> Array:
        return np.stack([isl.mean_pose() for isl in self.islands])

    def mean_pose(self) -> Array:
        if len(self.islands) == 1:
            return self.islands[0].mean_pose()
        return average_poses(self._island_means())

    def _medoid(self, means: Array) -> int:
        avg = means[0] if len(means) == 1 else average_poses(means)
        return int(np.argmin(np.hypot(means[:, 0] - avg[0], means[:, 1] - avg[1])))

    def estimate(self) -> Estimate:
        snaps = [isl.estimate() for isl in self.islands]
        if len(snaps) == 1:
            return snaps[0]
        means = np.stack([s.pose for s in snaps])
        mean = average_poses(means)
        best = snaps[self._medoid(means)]
        return Estimate(
            pose=mean,
            pose_cov=mixture_cov(means, np.stack([s.pose_cov for s in snaps]), mean),
            landmark_ids=best.landmark_ids,
            landmarks=best.landmarks,
            landmark_covs=best.landmark_covs,
            n_eff=float(sum(s.n_eff for s in snaps)),
            particles=int(sum(s.particles for s in snaps)),
            path=best.path,
            path_stamps_index=best.path_stamps_index,
            nis=best.nis,
        )

    def reset(self, pose: Array | None = None) -> None:
        for isl in self.islands:
            isl.reset(pose)
