"""GTSAM references over a whole sequence: the batch smoother and the causal iSAM2 pass.

- :func:`smooth` answers "the best estimate with hindsight": Levenberg-Marquardt over the whole
  graph of ``reference.graph``, from the dead reckoning (or a given guess), with marginal
  covariances of the final pose and of every landmark (pose covariances converted from GTSAM's
  body frame to the world frame, ``J Sigma J^T`` with ``J = blockdiag(R(theta), 1)``).
- :func:`causal_reference` answers "the best estimate a filter could have had online": the same
  graph fed keyframe by keyframe to iSAM2, recording each keyframe's estimate (and marginal) right
  after its data arrived.
- :func:`smooth_multistart` runs the batch solve from several initial guesses (dead reckoning,
  the iSAM2 pass via :func:`causal_start`, a filter's path via :func:`path_start`) and keeps the
  lowest final graph error: from dead reckoning alone LM stops in local minima on long real runs
  (MRCLAM robot 1, Victoria Park).

GTSAM holds the GIL while it optimises: run these in a worker process inside a service.
"""

from __future__ import annotations

import logging
import math
import time
from collections.abc import Callable, Mapping
from dataclasses import dataclass

import gtsam
import numpy as np
from numpy.typing import ArrayLike, NDArray

from estimators.models import observe_inverse
from estimators.sequence import Sequence

from . import se2
from .errors import ReferenceInputError, ReferenceSolveError
from .graph import GraphBuilder, GraphData, L, X, first_sightings, pose2, pose_array, prepare
from .keyframes import control_increments, dead_reckoning

__all__ = [
    "SmootherResult",
    "CausalResult",
    "smooth",
    "causal_reference",
    "Progress",
    "Start",
    "StartOutcome",
    "MultiStartResult",
    "smooth_multistart",
    "densify",
    "causal_start",
    "path_start",
]

log = logging.getLogger(__name__)

Progress = Callable[[float, str], None]
Array = NDArray[np.float64]


@dataclass(frozen=True)
class SmootherResult:
    """Batch smoother output; covariances are in the world frame.

    ``poses[k]`` is keyframe ``k`` (``keyframe_stamps_ns[k]``, after ``keyframe_control_index[k]``
    controls); ``control_poses[c]`` is the smoothed pose after ``c`` controls (keyframe pose
    composed with the dead-reckoned motion since it); ``epoch_keyframe[e]`` is epoch ``e``'s keyframe.
    ``pose_cov_keyframes`` lists the keyframes whose marginal is in ``pose_covs``.
    """

    keyframe_stamps_ns: NDArray[np.int64]
    keyframe_control_index: NDArray[np.int64]
    epoch_keyframe: NDArray[np.int64]
    poses: Array
    control_poses: Array
    dead_reckoning: Array
    landmark_ids: NDArray[np.int64]
    landmarks: Array
    landmark_covs: Array
    final_pose_cov: Array
    pose_cov_keyframes: NDArray[np.int64]
    pose_covs: Array
    iterations: int
    initial_error: float
    final_error: float
    n_factors: int
    timings: dict[str, float]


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


def _initial_keyframe_poses(seq: Sequence, data: GraphData, initial_poses: ArrayLike | None) -> Array:
    kf = data.keyframes
    if initial_poses is None:
        return kf.dead_reckoning[kf.control_index]
    p = np.asarray(initial_poses, dtype=np.float64)
    n = seq.n_controls
    if p.shape == (n, 3):
        p = np.vstack([np.asarray(seq.initial_pose, dtype=np.float64)[None], p])
    if p.shape != (n + 1, 3):
        raise ReferenceInputError(
            f"initial_poses must give the pose after each control, shape ({n}, 3) or ({n + 1}, 3) "
            f"with the initial pose first, got {p.shape}"
        )
    if not np.all(np.isfinite(p)):
        raise ReferenceInputError("initial_poses must be finite")
    return p[kf.control_index]


def _initial_landmarks(
    data: GraphData, kf_poses: Array, initial_landmarks: tuple[ArrayLike, ArrayLike] | None
) -> dict[int, Array]:
    guess = first_sightings(data, kf_poses)
    if initial_landmarks is not None:
        ids = np.asarray(initial_landmarks[0], dtype=np.int64)
        xy = np.asarray(initial_landmarks[1], dtype=np.float64)
        if xy.shape != (ids.shape[0], 2):
            raise ReferenceInputError(f"initial landmarks must be ids (L,) and positions (L, 2), got {ids.shape}, {xy.shape}")
        for i, p in zip(ids, xy):
            if int(i) in guess and np.all(np.isfinite(p)):
                guess[int(i)] = p
    return guess


def _densify(seq: Sequence, data: GraphData, kf_poses: Array) -> Array:
    """Pose after every number of controls: keyframe pose * (dead-reckoned motion since it)."""
    kf = data.keyframes
    c = np.arange(seq.n_controls + 1)
    k = np.searchsorted(kf.control_index, c, side="right") - 1
    rel = se2.between(kf.dead_reckoning[kf.control_index[k]], kf.dead_reckoning[c])
    return se2.compose(kf_poses[k], rel)


def _cov_keyframes(n_keyframes: int, count: int) -> NDArray[np.int64]:
    if count <= 0:
        return np.array([n_keyframes - 1], dtype=np.int64)
    return np.unique(np.linspace(0, n_keyframes - 1, min(count, n_keyframes)).round().astype(np.int64))


class _Problem:
    """The reference graph of one sequence, built once and solved from any number of initial guesses."""

    def __init__(
        self,
        seq: Sequence,
        association: ArrayLike | None,
        max_gap: int,
        floor_sigma: float,
        prior_sigmas: ArrayLike,
        huber_k: float | None,
    ) -> None:
        t0 = time.perf_counter()
        self.seq = seq
        self.data = prepare(seq, association, max_gap=max_gap, floor_sigma=floor_sigma)
        builder = GraphBuilder(data=self.data, initial_pose=seq.initial_pose, sigma_range_m=seq.sigma_range_m,
                               sigma_bearing_rad=seq.sigma_bearing_rad, prior_sigmas=prior_sigmas, huber_k=huber_k)
        self.graph = builder.full_graph()
        self.build_s = time.perf_counter() - t0

    def values(self, initial_poses: ArrayLike | None, initial_landmarks: tuple[ArrayLike, ArrayLike] | None) -> gtsam.Values:
        kf_init = _initial_keyframe_poses(self.seq, self.data, initial_poses)
        values = gtsam.Values()
        for k, p in enumerate(kf_init):
            values.insert(X(k), pose2(p))
        lm_guess = _initial_landmarks(self.data, kf_init, initial_landmarks)
        for i in self.data.landmark_ids:
            values.insert(L(int(i)), lm_guess[int(i)])
        return values

    def optimize(
        self,
        values: gtsam.Values,
        max_iterations: int,
        relative_error_tol: float,
        absolute_error_tol: float,
        progress: Progress | None,
    ) -> tuple[gtsam.Values, int, float, float]:
        """Levenberg-Marquardt from ``values``: (result, iterations, initial error, final error)."""
        params = gtsam.LevenbergMarquardtParams()
        params.setMaxIterations(int(max_iterations))
        params.setRelativeErrorTol(relative_error_tol)
        params.setAbsoluteErrorTol(absolute_error_tol)
        params.setVerbosityLM("SILENT")
        params.setOrderingType("COLAMD")
        if progress is not None:

            def hook(iteration: int, error_before: float, error_after: float) -> None:
                progress(
                    min(1.0, (iteration + 1) / max_iterations),
                    f"LM iteration {iteration + 1}: error {error_before:.6g} -> {error_after:.6g}",
                )

            params.iterationHook = hook
        initial_error = float(self.graph.error(values))
        try:
            optimizer = gtsam.LevenbergMarquardtOptimizer(self.graph, values, params)
            result = optimizer.optimize()
        except RuntimeError as exc:
            raise ReferenceSolveError(f"Levenberg-Marquardt failed on the reference graph: {str(exc).strip()}") from exc
        return result, int(optimizer.iterations()), initial_error, float(self.graph.error(result))

    def finish(
        self,
        result: gtsam.Values,
        iterations: int,
        initial_error: float,
        final_error: float,
        pose_cov_count: int,
        t0: float,
        build_s: float,
        optimize_s: float,
    ) -> SmootherResult:
        """Marginals and the result arrays of the solution ``result``."""
        t_opt = time.perf_counter()
        data, graph = self.data, self.graph
        n_kf = data.keyframes.n_keyframes
        poses = np.array([pose_array(result.atPose2(X(k))) for k in range(n_kf)])
        lm_ids = data.landmark_ids
        lms = np.array([result.atPoint2(L(int(i))) for i in lm_ids]).reshape(-1, 2)
        cov_kf = _cov_keyframes(n_kf, pose_cov_count)
        if cov_kf[-1] != n_kf - 1:
            cov_kf = np.append(cov_kf, n_kf - 1)
        try:
            marginals = gtsam.Marginals(graph, result)
            body = np.array([marginals.marginalCovariance(X(int(k))) for k in cov_kf])
            lm_covs = np.array([marginals.marginalCovariance(L(int(i))) for i in lm_ids]).reshape(-1, 2, 2)
            pose_covs = se2.world_cov_from_body(poses[cov_kf], body)
        except RuntimeError as exc:
            log.warning("marginal covariances of the reference are undefined (%s); reporting NaN", str(exc).strip())
            pose_covs = np.full((cov_kf.shape[0], 3, 3), np.nan)
            lm_covs = np.full((lm_ids.shape[0], 2, 2), np.nan)
        t_marg = time.perf_counter()
        log.info(
            "smoother: %d keyframes, %d landmarks, %d factors, %d LM iterations, error %.6g -> %.6g, %.3f s",
            n_kf, lm_ids.shape[0], graph.size(), iterations, initial_error, final_error, t_marg - t0,
        )
        return SmootherResult(
            keyframe_stamps_ns=data.keyframes.stamps_ns,
            keyframe_control_index=data.keyframes.control_index,
            epoch_keyframe=data.keyframes.epoch_keyframe,
            poses=poses,
            control_poses=_densify(self.seq, data, poses),
            dead_reckoning=data.keyframes.dead_reckoning,
            landmark_ids=lm_ids,
            landmarks=lms,
            landmark_covs=lm_covs,
            final_pose_cov=pose_covs[-1],
            pose_cov_keyframes=cov_kf,
            pose_covs=pose_covs,
            iterations=iterations,
            initial_error=initial_error,
            final_error=final_error,
            n_factors=int(graph.size()),
            timings={
                "build_s": build_s,
                "optimize_s": optimize_s,
                "marginals_s": t_marg - t_opt,
                "total_s": t_marg - t0,
            },
        )


def smooth(
    seq: Sequence,
    association: ArrayLike | None = None,
    initial_poses: ArrayLike | None = None,
    initial_landmarks: tuple[ArrayLike, ArrayLike] | None = None,
    max_gap: int = 50,
    floor_sigma: float = 1e-4,
    prior_sigmas: ArrayLike = (1e-4, 1e-4, 1e-4),
    huber_k: float | None = None,
    max_iterations: int = 100,
    relative_error_tol: float = 1e-9,
    absolute_error_tol: float = 1e-12,
    pose_cov_count: int = 50,
    progress: Progress | None = None,
) -> SmootherResult:
    """Batch Levenberg-Marquardt over the whole reference graph of ``seq``.

    ``association``: one landmark id per observation (``-1`` = unused), required when the log has
    no ids. ``initial_poses``: pose after each control ((N, 3) or (N + 1, 3)); default dead
    reckoning. ``initial_landmarks``: ``(ids, xy)`` guesses; default the first sighting.
    ``pose_cov_count``: number of evenly spaced keyframes whose marginal is returned.
    ``floor_sigma``: eigenvalue floor of the between-factor covariances. The batch solve is
    damped and needs only 0.1 mm / 0.1 mrad; the 1 mm floor that iSAM2 needs makes the batch
    covariance measurably conservative (mean final-pose NEES 2.16 instead of 2.38 over 40
    one-loop runs of the paper's scenario, 95 % band [2.29, 3.81]).
    ``progress(fraction, message)`` is called at every LM iteration (fraction of ``max_iterations``).
    A single start can stop in a local minimum on long real runs: see :func:`smooth_multistart`.
    """
    t0 = time.perf_counter()
    problem = _Problem(seq, association, max_gap, floor_sigma, prior_sigmas, huber_k)
    values = problem.values(initial_poses, initial_landmarks)
    t1 = time.perf_counter()
    result, iterations, e0, e1 = problem.optimize(values, max_iterations, relative_error_tol, absolute_error_tol, progress)
    return problem.finish(result, iterations, e0, e1, pose_cov_count, t0, t1 - t0, time.perf_counter() - t1)


# ---------------------------------------------------------------------------------------------
# Several initial guesses, the lowest final error kept


@dataclass(frozen=True)
class Start:
    """An initial guess for :func:`smooth_multistart`.

    ``poses``: the pose after each control, (N, 3) or (N + 1, 3) with the initial pose first;
    None = dead reckoning. ``landmarks``: ``(ids, xy)`` guesses; landmarks missing from it (or
    None) start at the inverse observation of their first sighting from the start's poses.
    """

    poses: ArrayLike | None = None
    landmarks: tuple[ArrayLike, ArrayLike] | None = None


@dataclass(frozen=True)
class StartOutcome:
    """What one start gave: errors and LM iterations, or why it was skipped (``error``).

    ``wall_time_s``: the solve (initial values and LM); ``build_time_s``: building the start (its callable).
    """

    initial_error: float | None
    final_error: float | None
    iterations: int | None
    wall_time_s: float
    build_time_s: float = 0.0
    error: str | None = None


@dataclass(frozen=True)
class MultiStartResult:
    """The kept solution (``result``, from the start ``start_used``) and every start's outcome, in the order tried."""

    result: SmootherResult
    start_used: str
    starts: dict[str, StartOutcome]

    def final_errors(self) -> dict[str, float | None]:
        """Final graph error per start (None for a start that could not be built or solved)."""
        return {name: o.final_error for name, o in self.starts.items()}


StartSpec = Start | Callable[[], Start]


def smooth_multistart(
    seq: Sequence,
    starts: Mapping[str, StartSpec],
    association: ArrayLike | None = None,
    max_gap: int = 50,
    floor_sigma: float = 1e-4,
    prior_sigmas: ArrayLike = (1e-4, 1e-4, 1e-4),
    huber_k: float | None = None,
    max_iterations: int = 100,
    relative_error_tol: float = 1e-9,
    absolute_error_tol: float = 1e-12,
    pose_cov_count: int = 50,
    tie_rtol: float = 1e-9,
    progress: Progress | None = None,
) -> MultiStartResult:
    """:func:`smooth` from each of ``starts`` (name -> :class:`Start`, or a callable building one), keeping the
    solution with the lowest final graph error.

    The graph is built once; marginals are computed for the kept solution only, which is the
    solution :func:`smooth` gives from that start. A start whose callable raises, whose guess is
    malformed or whose LM fails is skipped (its ``error`` says why); a later start replaces the
    kept one only when its final error is lower by more than ``tie_rtol`` (relative), so ties keep
    the earlier start. Raises :class:`ReferenceSolveError` when no start could be solved.
    Other arguments as in :func:`smooth`.
    """
    t0 = time.perf_counter()
    if not starts:
        raise ReferenceInputError("smooth_multistart needs at least one start")
    problem = _Problem(seq, association, max_gap, floor_sigma, prior_sigmas, huber_k)
    outcomes: dict[str, StartOutcome] = {}
    best: tuple[float, str, gtsam.Values, int, float] | None = None
    optimize_s = 0.0
    n = len(starts)
    for j, (name, spec) in enumerate(starts.items()):
        tb = time.perf_counter()
        ts: float | None = None
        sub = None
        if progress is not None:
            def sub(fraction: float, message: str, j: int = j, name: str = name) -> None:
                progress((j + min(max(fraction, 0.0), 1.0)) / n, f"start {name}: {message}")

            progress(j / n, f"smoother start {name} ({j + 1}/{n})")
        try:
            start = spec() if callable(spec) else spec
            ts = time.perf_counter()
            values = problem.values(start.poses, start.landmarks)
            result, iterations, e0, e1 = problem.optimize(values, max_iterations, relative_error_tol, absolute_error_tol, sub)
        except Exception as exc:  # noqa: BLE001 - a start that cannot be built or solved is skipped, the others count
            now = time.perf_counter()
            built = now if ts is None else ts
            outcomes[name] = StartOutcome(None, None, None, now - built, built - tb, str(exc) or type(exc).__name__)
            log.warning("smoother start %r skipped: %s", name, exc)
            continue
        assert ts is not None
        dt = time.perf_counter() - ts
        optimize_s += dt
        outcomes[name] = StartOutcome(e0, e1, iterations, dt, ts - tb)
        log.info("smoother start %r: error %.6g -> %.6g in %d iterations, %.3f s", name, e0, e1, iterations, dt)
        if math.isfinite(e1) and (best is None or e1 < best[0] * (1.0 - tie_rtol)):
            best = (e1, name, result, iterations, e0)
    if best is None:
        raise ReferenceSolveError(
            "every smoother start failed: " + "; ".join(f"{k}: {o.error}" for k, o in outcomes.items())
        )
    e1, name, result, iterations, e0 = best
    sm = problem.finish(result, iterations, e0, e1, pose_cov_count, t0, problem.build_s, optimize_s)
    return MultiStartResult(sm, name, outcomes)


def densify(seq: Sequence, anchor_control_index: ArrayLike, anchor_poses: ArrayLike) -> Array:
    """Pose after every number of controls (N + 1, 3) from poses known after some numbers of controls.

    Each control's pose is the latest anchor at or before it (the last of equal indices) composed
    with the dead-reckoned motion since; before the first anchor, the initial pose.
    """
    ci = np.asarray(anchor_control_index, dtype=np.int64)
    ap = np.asarray(anchor_poses, dtype=np.float64).reshape(-1, 3)
    if ci.shape != (ap.shape[0],):
        raise ReferenceInputError(f"anchors: {ci.shape[0]} control indices for {ap.shape[0]} poses")
    n = seq.n_controls
    if ci.size and (ci.min() < 0 or ci.max() > n):
        raise ReferenceInputError(f"anchor control indices must lie in [0, {n}]")
    order = np.argsort(ci, kind="stable")
    ci = np.concatenate(([0], ci[order]))
    ap = np.vstack([np.asarray(seq.initial_pose, dtype=np.float64)[None], ap[order]])
    dr = dead_reckoning(seq.initial_pose, control_increments(seq))
    c = np.arange(n + 1)
    k = np.searchsorted(ci, c, side="right") - 1
    return se2.compose(ap[k], se2.between(dr[ci[k]], dr[c]))


def causal_start(seq: Sequence, causal: CausalResult) -> Start:
    """Start from the iSAM2 pass: its keyframe poses densified with the dead-reckoned motion, its final map."""
    return Start(densify(seq, causal.keyframe_control_index, causal.poses), (causal.landmark_ids, causal.landmarks))


def path_start(
    seq: Sequence,
    path: ArrayLike,
    path_epoch_index: ArrayLike,
    landmark_ids: ArrayLike | None = None,
    landmarks: ArrayLike | None = None,
) -> Start:
    """Start from a filter's path (pose after epoch ``path_epoch_index[i]``, e.g. its best particle's) and map.

    Keyframes between epochs follow the dead-reckoned motion; landmarks without a guess start at
    their first sighting from these poses.
    """
    p = np.asarray(path, dtype=np.float64).reshape(-1, 3)
    e = np.asarray(path_epoch_index, dtype=np.int64)
    if e.shape != (p.shape[0],):
        raise ReferenceInputError(f"path: {p.shape[0]} poses for {e.shape[0]} epoch indices")
    ok = (e >= 0) & (e < seq.n_epochs) & np.isfinite(p).all(axis=1)
    if not ok.any():
        raise ReferenceInputError("the path has no finite pose at an epoch of the sequence")
    poses = densify(seq, seq.epoch_control_index()[e[ok]], p[ok])
    lm = None
    if landmark_ids is not None and landmarks is not None:
        lm = (np.asarray(landmark_ids, dtype=np.int64), np.asarray(landmarks, dtype=np.float64).reshape(-1, 2))
    return Start(poses, lm)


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

    A new keyframe is initialised at the previous keyframe's online estimate composed with the
    pre-integrated motion; a new landmark at the inverse observation from that guess.
    ``pose_covs``: also record each keyframe's marginal right after its update (about 0.3 ms each).
    ``floor_sigma``: iSAM2 has no damping; below about 0.3 mm / 0.3 mrad it raised
    IndeterminantLinearSystem on the paper's scenario (9-step bicycle intervals have a
    covariance eigenvalue near 1.6e-8), so the default is 1 mm / 1 mrad.
    """
    t0 = time.perf_counter()
    data = prepare(seq, association, max_gap=max_gap, floor_sigma=floor_sigma)
    builder = GraphBuilder(data, seq.initial_pose, seq.sigma_range_m, seq.sigma_bearing_rad, prior_sigmas, huber_k)
    kf = data.keyframes
    n_kf = kf.n_keyframes
    ip = gtsam.ISAM2Params()
    ip.setRelinearizeThreshold(relinearize_threshold)
    ip.relinearizeSkip = 1
    isam = gtsam.ISAM2(ip)
    poses = np.empty((n_kf, 3))
    covs = np.full((n_kf, 3, 3), np.nan)
    known: set[int] = set()
    update_times = np.empty(n_kf)
    prev = pose2(seq.initial_pose)
    for k in range(n_kf):
        tk = time.perf_counter()
        g = gtsam.NonlinearFactorGraph()
        v = gtsam.Values()
        if k == 0:
            g.add(builder.prior())
            guess = pose2(seq.initial_pose)
        else:
            g.add(builder.between(k - 1))
            guess = prev.compose(pose2(kf.rel_poses[k - 1]))
        v.insert(X(k), guess)
        a, b = int(data.kf_obs_offsets[k]), int(data.kf_obs_offsets[k + 1])
        if b > a:
            guess_xyt = pose_array(guess)
            for i in range(a, b):
                lid = int(data.obs_landmark[i])
                if lid not in known:
                    known.add(lid)
                    v.insert(L(lid), observe_inverse(guess_xyt, data.obs_z[i]))
            for f in builder.observations(k):
                g.add(f)
        try:
            isam.update(g, v)
            prev = isam.calculateEstimatePose2(X(k))
            poses[k] = pose_array(prev)
            if pose_covs:
                covs[k] = se2.world_cov_from_body(poses[k], isam.marginalCovariance(X(k)))
        except RuntimeError as exc:
            raise ReferenceSolveError(f"iSAM2 failed at keyframe {k} of {n_kf}: {str(exc).strip()}") from exc
        update_times[k] = time.perf_counter() - tk
        if progress is not None and (k % progress_every == 0 or k == n_kf - 1):
            progress((k + 1) / n_kf, f"iSAM2 keyframe {k + 1}/{n_kf}")
    est = isam.calculateEstimate()
    lm_ids = data.landmark_ids
    lms = np.array([est.atPoint2(L(int(i))) for i in lm_ids]).reshape(-1, 2)
    try:
        lm_covs = np.array([isam.marginalCovariance(L(int(i))) for i in lm_ids]).reshape(-1, 2, 2)
        final_pose = pose_array(est.atPose2(X(n_kf - 1)))
        final_cov = se2.world_cov_from_body(final_pose, isam.marginalCovariance(X(n_kf - 1)))
    except RuntimeError as exc:
        log.warning("iSAM2 marginals undefined (%s); reporting NaN", str(exc).strip())
        lm_covs = np.full((lm_ids.shape[0], 2, 2), np.nan)
        final_cov = np.full((3, 3), np.nan)
    total = time.perf_counter() - t0
    log.info("causal iSAM2: %d keyframes, %.3f s (max update %.1f ms)", n_kf, total, 1e3 * update_times.max())
    return CausalResult(
        keyframe_stamps_ns=kf.stamps_ns,
        keyframe_control_index=kf.control_index,
        epoch_keyframe=kf.epoch_keyframe,
        poses=poses,
        pose_covs=covs,
        landmark_ids=lm_ids,
        landmarks=lms,
        landmark_covs=lm_covs,
        final_pose_cov=final_cov,
        timings={
            "total_s": total,
            "mean_update_s": float(update_times.mean()),
            "max_update_s": float(update_times.max()),
        },
    )
