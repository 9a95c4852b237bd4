"""The causal iSAM2 reference: one keyframe update, shared by the offline pass and the live stream.

:class:`KeyframeIsam` is the iSAM2 update loop of the reference graph (``reference.graph``): each
keyframe enters in one ``ISAM2.update`` with only its new factors (the prior on keyframe 0, or the
pre-integrated motion from the keyframe before, and its observations); a new keyframe starts at the
previous keyframe's online estimate composed with the relative motion, a new landmark at the inverse
observation from that guess, and each keyframe's estimate (and marginal) is recorded right after
its update. Two users feed it:

- :func:`causal_reference`, the offline pass over a whole sequence (used by ``score`` and the
  multi-start smoother): keyframes and relative motion from ``reference.graph.prepare``;
- ``reference.isam_stream.IsamStream``, the live pass fed one control or epoch at a time
  (docs/crosscheck.md): the same keyframes, each interval pre-integrated when it closes.

Both therefore give the same estimates for the same factors. GTSAM holds the GIL while it updates:
run this in a worker process inside a service.
"""

from __future__ import annotations

import logging
import time
from collections.abc import Callable
from dataclasses import dataclass

import gtsam
import numpy as np
from numpy.typing import ArrayLike, NDArray

from estimators.models import observe_inverse
from estimators.sequence import Sequence

from . import se2
from .errors import ReferenceSolveError
from .graph import GraphBuilder, L, X, pose2, pose_array, prepare

__all__ = ["CausalResult", "KeyframeIsam", "causal_reference"]

log = logging.getLogger(__name__)

Array = NDArray[np.float64]
Progress = Callable[[float, str], None]


@dataclass(frozen=True)
class CausalResult:
    """iSAM2 pass: ``poses[k]`` / ``pose_covs[k]`` are keyframe ``k``'s estimate right after its data.

    The landmarks are the online map after the last keyframe (world-frame covariances).
    """

    keyframe_stamps_ns: NDArray[np.int64]
    keyframe_control_index: NDArray[np.int64]
    epoch_keyframe: NDArray[np.int64]
    poses: Array
    pose_covs: Array
    landmark_ids: NDArray[np.int64]
    landmarks: Array
    landmark_covs: Array
    final_pose_cov: Array
    timings: dict[str, float]


class KeyframeIsam:
    """iSAM2 over the reference graph, one keyframe per :meth:`add` (see the module doc).

    ``poses[k]`` / ``covs[k]`` (world frame; NaN without ``pose_covs``) are keyframe ``k``'s estimate
    right after its update, ``update_s[k]`` the time its updates took. Holds a ``gtsam.ISAM2``:
    not picklable.
    """

    def __init__(
        self,
        initial_pose: ArrayLike,
        sigma_range_m: float,
        sigma_bearing_rad: float,
        prior_sigmas: ArrayLike = (1e-4, 1e-4, 1e-4),
        huber_k: float | None = None,
        relinearize_threshold: float = 0.1,
        pose_covs: bool = True,
    ) -> None:
        self.initial_pose = np.asarray(initial_pose, dtype=np.float64)
        self.builder = GraphBuilder(None, self.initial_pose, sigma_range_m, sigma_bearing_rad, prior_sigmas, huber_k)
        ip = gtsam.ISAM2Params()
        ip.setRelinearizeThreshold(relinearize_threshold)
        ip.relinearizeSkip = 1
        self.isam = gtsam.ISAM2(ip)
        self.pose_covs = pose_covs
        self.known: set[int] = set()
        self.poses: list[Array] = []
        self.covs: list[Array] = []
        self.update_s: list[float] = []
        self._prev = pose2(self.initial_pose)

    @property
    def n_keyframes(self) -> int:
        return len(self.poses)

    def add(
        self, between: tuple[ArrayLike, ArrayLike] | None, landmark_ids: NDArray[np.int64], z: Array
    ) -> None:
        """Keyframe ``k = n_keyframes``: the prior (``between`` None, k = 0) or ``(relative pose, covariance)``
        from ``k - 1``; ``landmark_ids`` (q,) and ``z`` (q, 2) its observations."""
        tk = time.perf_counter()
        k = self.n_keyframes
        g = gtsam.NonlinearFactorGraph()
        v = gtsam.Values()
        if between is None:
            g.add(self.builder.prior())
            guess = pose2(self.initial_pose)
        else:
            rel, cov = between
            g.add(self.builder.between_factor(k - 1, rel, cov))
            guess = self._prev.compose(pose2(rel))
        v.insert(X(k), guess)
        self._observe(g, v, k, pose_array(guess), landmark_ids, z)
        self._update(g, v, k)
        self.update_s.append(time.perf_counter() - tk)

    def observe_again(self, landmark_ids: NDArray[np.int64], z: Array) -> None:
        """Further observations on the latest keyframe, in one more update (its estimate replaced)."""
        tk = time.perf_counter()
        k = self.n_keyframes - 1
        g = gtsam.NonlinearFactorGraph()
        v = gtsam.Values()
        self._observe(g, v, k, self.poses[-1], landmark_ids, z)
        self.poses.pop()
        self.covs.pop()
        self._update(g, v, k)
        self.update_s[-1] += time.perf_counter() - tk

    def result(
        self, stamps_ns: ArrayLike, control_index: ArrayLike, epoch_keyframe: ArrayLike, started: float | None = None
    ) -> CausalResult:
        """The pass so far: the keyframes' estimates, the current map and marginals (one estimate of every
        variable and a marginal per landmark). ``timings["total_s"]``: since ``started`` (a
        ``time.perf_counter()``), or the updates' time."""
        est = self.isam.calculateEstimate()
        lm_ids = np.array(sorted(self.known), dtype=np.int64)
        lms = np.array([est.atPoint2(L(int(i))) for i in lm_ids]).reshape(-1, 2)
        n_kf = self.n_keyframes
        try:
            lm_covs = np.array([self.isam.marginalCovariance(L(int(i))) for i in lm_ids]).reshape(-1, 2, 2)
            final_pose = pose_array(est.atPose2(X(n_kf - 1)))
            final_cov = se2.world_cov_from_body(final_pose, self.isam.marginalCovariance(X(n_kf - 1)))
        except RuntimeError as exc:
            log.warning("iSAM2 marginals undefined (%s); reporting NaN", str(exc).strip())
            lm_covs = np.full((lm_ids.shape[0], 2, 2), np.nan)
            final_cov = np.full((3, 3), np.nan)
        upd = np.asarray(self.update_s)
        return CausalResult(
            keyframe_stamps_ns=np.asarray(stamps_ns, dtype=np.int64),
            keyframe_control_index=np.asarray(control_index, dtype=np.int64),
            epoch_keyframe=np.asarray(epoch_keyframe, dtype=np.int64),
            poses=np.array(self.poses).reshape(-1, 3),
            pose_covs=np.array(self.covs).reshape(-1, 3, 3),
            landmark_ids=lm_ids,
            landmarks=lms,
            landmark_covs=lm_covs,
            final_pose_cov=final_cov,
            timings={
                "total_s": float(upd.sum()) if started is None else time.perf_counter() - started,
                "mean_update_s": float(upd.mean()),
                "max_update_s": float(upd.max()),
            },
        )

    def _observe(
        self, g: gtsam.NonlinearFactorGraph, v: gtsam.Values, k: int, guess: Array,
        landmark_ids: NDArray[np.int64], z: Array,
    ) -> None:
        """Bearing-range factors on ``X(k)``; new landmarks at the inverse observation from ``guess``."""
        for lid, zi in zip(np.asarray(landmark_ids).tolist(), z):
            if lid not in self.known:
                self.known.add(lid)
                v.insert(L(lid), observe_inverse(guess, zi))
        for f in self.builder.observation_factors(k, landmark_ids, z):
            g.add(f)

    def _update(self, g: gtsam.NonlinearFactorGraph, v: gtsam.Values, k: int) -> None:
        try:
            self.isam.update(g, v)
            self._prev = self.isam.calculateEstimatePose2(X(k))
            p = pose_array(self._prev)
            cov = np.full((3, 3), np.nan)
            if self.pose_covs:
                cov = se2.world_cov_from_body(p, self.isam.marginalCovariance(X(k)))
        except RuntimeError as exc:
            raise ReferenceSolveError(f"iSAM2 failed at keyframe {k}: {str(exc).strip()}") from exc
        self.poses.append(p)
        self.covs.append(cov)


def causal_reference(
    seq: Sequence,
    association: ArrayLike | None = None,
    max_gap: int = 50,
    floor_sigma: float = 1e-3,
    prior_sigmas: ArrayLike = (1e-4, 1e-4, 1e-4),
    huber_k: float | None = None,
    relinearize_threshold: float = 0.1,
    pose_covs: bool = True,
    progress: Progress | None = None,
    progress_every: int = 100,
) -> CausalResult:
    """Feed the reference graph to iSAM2 keyframe by keyframe; record each keyframe's estimate at once.

    ``association``: one landmark id per observation (``-1`` = unused), required when the log has
    no ids. A new keyframe is initialised at the previous keyframe's online estimate composed with the
    pre-integrated motion; a new landmark at the inverse observation from that guess.
    ``pose_covs``: also record each keyframe's marginal right after its update (about 0.3 ms each).
    ``floor_sigma``: iSAM2 has no damping; below about 0.3 mm / 0.3 mrad it raised
    IndeterminantLinearSystem on the paper's scenario (9-step bicycle intervals have a
    covariance eigenvalue near 1.6e-8), so the default is 1 mm / 1 mrad.
    ``progress(fraction, message)`` after keyframe ``k`` when ``k % progress_every == 0`` and after the last.
    """
    t0 = time.perf_counter()
    data = prepare(seq, association, max_gap=max_gap, floor_sigma=floor_sigma)
    kf = data.keyframes
    n_kf = kf.n_keyframes
    run = KeyframeIsam(seq.initial_pose, seq.sigma_range_m, seq.sigma_bearing_rad, prior_sigmas, huber_k,
                       relinearize_threshold, pose_covs)
    off = data.kf_obs_offsets
    for k in range(n_kf):
        between = None if k == 0 else (kf.rel_poses[k - 1], kf.rel_covs[k - 1])
        a, b = int(off[k]), int(off[k + 1])
        run.add(between, data.obs_landmark[a:b], data.obs_z[a:b])
        if progress is not None and (k % progress_every == 0 or k == n_kf - 1):
            progress((k + 1) / n_kf, f"iSAM2 keyframe {k + 1}/{n_kf}")
    res = run.result(kf.stamps_ns, kf.control_index, kf.epoch_keyframe, started=t0)
    log.info("causal iSAM2: %d keyframes, %.3f s (max update %.1f ms)", n_kf, res.timings["total_s"],
             1e3 * res.timings["max_update_s"])
    return res
