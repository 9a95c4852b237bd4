"""The reference factor graph of a sequence: what the batch smoother and iSAM2 both optimise.

- a ``PriorFactorPose2`` on keyframe 0 at the sequence's initial pose;
- a ``BetweenFactorPose2`` per keyframe interval with the pre-integrated controls and their
  propagated covariance (``reference.keyframes``);
- a ``BearingRangeFactor2D`` per observation, noise ``(sigma_bearing, sigma_range)`` (GTSAM's
  order), optionally wrapped in a Huber m-estimator.

Keys: ``X(k)`` for keyframe ``k`` and ``L(id)`` for landmark ``id``. Landmark ids come from the
log, or from an association array (one id per observation, ``-1`` = not used) when it has none.
"""

from __future__ import annotations

from dataclasses import dataclass

import gtsam
import numpy as np
from gtsam.symbol_shorthand import L, X
from numpy.typing import ArrayLike, NDArray

from estimators.models import observe_inverse
from estimators.sequence import Sequence

from .errors import ReferenceInputError
from .keyframes import Keyframes, preintegrate

__all__ = ["GraphData", "prepare", "X", "L", "pose2", "pose_array", "first_sightings", "GraphBuilder"]

MAX_LANDMARK_ID = 2**56 - 1  # gtsam.Symbol index limit


@dataclass(frozen=True)
class GraphData:
    """Keyframes plus the observations that enter the graph (those with a landmark id)."""

    keyframes: Keyframes
    obs_keyframe: NDArray[np.int64]  # (Q,) keyframe of each used observation
    obs_landmark: NDArray[np.int64]  # (Q,) landmark id of each used observation
    obs_z: NDArray[np.float64]  # (Q, 2) range, bearing
    landmark_ids: NDArray[np.int64]  # (L,) sorted unique ids
    kf_obs_offsets: NDArray[np.int64]  # (K+1,) CSR: keyframe k owns observations [off[k], off[k+1])


def prepare(
    seq: Sequence,
    association: ArrayLike | None = None,
    max_gap: int = 50,
    floor_sigma: float = 1e-3,
) -> GraphData:
    """Pre-integrate the controls and attach every associated observation to its keyframe."""
    if seq.sigma_range_m <= 0 or seq.sigma_bearing_rad <= 0:
        raise ReferenceInputError(
            f"measurement sigmas must be positive, got sigma_range_m={seq.sigma_range_m}, "
            f"sigma_bearing_rad={seq.sigma_bearing_rad}"
        )
    kf = preintegrate(seq, max_gap=max_gap, floor_sigma=floor_sigma)
    counts = np.diff(seq.obs_offsets)
    obs_kf = np.repeat(kf.epoch_keyframe, counts)
    if association is None:
        ids = np.asarray(seq.obs_ids, dtype=np.int64)
        if seq.n_observations and not seq.has_ids:
            raise ReferenceInputError(
                "the log carries no landmark ids (has_ids=False): pass an association array "
                "(one landmark id per observation, -1 for unused)"
            )
    else:
        ids = np.asarray(association, dtype=np.int64)
        if ids.shape != (seq.n_observations,):
            raise ReferenceInputError(
                f"association must hold one id per observation, shape ({seq.n_observations},), got {ids.shape}"
            )
    if ids.size and ids.max() > MAX_LANDMARK_ID:
        raise ReferenceInputError(f"landmark ids must be below 2**56, got {ids.max()}")
    used = ids >= 0
    obs_kf = obs_kf[used]
    obs_lm = ids[used]
    z = np.asarray(seq.obs_z, dtype=np.float64)[used]
    if not np.all(np.isfinite(z)):
        raise ReferenceInputError("observations must be finite (range, bearing)")
    offsets = np.searchsorted(obs_kf, np.arange(kf.n_keyframes + 1), side="left").astype(np.int64)
    return GraphData(
        keyframes=kf,
        obs_keyframe=obs_kf,
        obs_landmark=obs_lm,
        obs_z=z,
        landmark_ids=np.unique(obs_lm),
        kf_obs_offsets=offsets,
    )


def pose2(p: ArrayLike) -> gtsam.Pose2:
    """``gtsam.Pose2`` from ``(x, y, theta)``."""
    a = np.asarray(p, dtype=np.float64)
    return gtsam.Pose2(float(a[0]), float(a[1]), float(a[2]))


def pose_array(p: gtsam.Pose2) -> NDArray[np.float64]:
    """``(x, y, theta)`` of a ``gtsam.Pose2`` (theta in GTSAM's (-pi, pi])."""
    return np.array([p.x(), p.y(), p.theta()])


def first_sightings(data: GraphData, keyframe_poses: ArrayLike) -> dict[int, NDArray[np.float64]]:
    """Landmark guesses from the inverse observation model at each landmark's first sighting."""
    poses = np.asarray(keyframe_poses, dtype=np.float64)
    ids, first = np.unique(data.obs_landmark, return_index=True)
    xy = observe_inverse(poses[data.obs_keyframe[first]], data.obs_z[first])
    return {int(i): xy[j] for j, i in enumerate(ids)}


class GraphBuilder:
    """Builds the factors of one :class:`GraphData` (noise models are created once).

    ``data`` may be None for a builder of explicit factors only (:meth:`between_factor`,
    :meth:`observation_factors`: the live iSAM2 stream, which has no whole-run data).
    """

    def __init__(
        self,
        data: GraphData | None,
        initial_pose: ArrayLike,
        sigma_range_m: float,
        sigma_bearing_rad: float,
        prior_sigmas: ArrayLike = (1e-4, 1e-4, 1e-4),
        huber_k: float | None = None,
    ) -> None:
        self._data = data
        self.initial_pose = np.asarray(initial_pose, dtype=np.float64)
        self.prior_noise = gtsam.noiseModel.Diagonal.Sigmas(np.asarray(prior_sigmas, dtype=np.float64))
        br = gtsam.noiseModel.Diagonal.Sigmas(np.array([sigma_bearing_rad, sigma_range_m], dtype=np.float64))
        if huber_k is not None:
            if huber_k <= 0:
                raise ReferenceInputError(f"huber_k must be positive, got {huber_k}")
            br = gtsam.noiseModel.Robust.Create(gtsam.noiseModel.mEstimator.Huber.Create(float(huber_k)), br)
        self.br_noise = br

    @property
    def data(self) -> GraphData:
        if self._data is None:
            raise ReferenceInputError("this GraphBuilder has no GraphData: build factors from explicit data")
        return self._data

    def prior(self) -> gtsam.PriorFactorPose2:
        return gtsam.PriorFactorPose2(X(0), pose2(self.initial_pose), self.prior_noise)

    @staticmethod
    def between_factor(k: int, rel_pose: ArrayLike, rel_cov: ArrayLike) -> gtsam.BetweenFactorPose2:
        """Factor from keyframe ``k`` to ``k + 1``: relative pose and its (3, 3) covariance."""
        noise = gtsam.noiseModel.Gaussian.Covariance(np.asarray(rel_cov, dtype=np.float64))
        return gtsam.BetweenFactorPose2(X(k), X(k + 1), pose2(rel_pose), noise)

    def observation_factors(
        self, k: int, landmark_ids: NDArray[np.int64], z: NDArray[np.float64]
    ) -> list[gtsam.BearingRangeFactor2D]:
        """Bearing-range factors on keyframe ``k``: one per (landmark id, (range, bearing))."""
        ids = np.asarray(landmark_ids).tolist()
        rb = np.asarray(z, dtype=np.float64).reshape(-1, 2).tolist()
        noise = self.br_noise
        return [gtsam.BearingRangeFactor2D(X(k), L(lid), gtsam.Rot2(b), r, noise) for lid, (r, b) in zip(ids, rb)]

    def between(self, k: int) -> gtsam.BetweenFactorPose2:
        """Factor from keyframe ``k`` to ``k + 1`` of the data."""
        kf = self.data.keyframes
        return self.between_factor(k, kf.rel_poses[k], kf.rel_covs[k])

    def observations(self, k: int) -> list[gtsam.BearingRangeFactor2D]:
        """Bearing-range factors of the observations attached to keyframe ``k``."""
        d = self.data
        a, b = int(d.kf_obs_offsets[k]), int(d.kf_obs_offsets[k + 1])
        return self.observation_factors(k, d.obs_landmark[a:b], d.obs_z[a:b])

    def full_graph(self) -> gtsam.NonlinearFactorGraph:
        """Every factor of the sequence."""
        g = gtsam.NonlinearFactorGraph()
        g.add(self.prior())
        n = self.data.keyframes.n_keyframes
        for k in range(n - 1):
            g.add(self.between(k))
        for k in range(n):
            for f in self.observations(k):
                g.add(f)
        return g
