"""GTSAM references over a whole sequence: the batch smoother and the causal iSAM2 pass.

- :func:`smooth` answers "the best estimate with hindsight": Levenberg-Marquardt over the whole
  graph of ``reference.graph``, from the dead reckoning (or a given guess), with marginal
  covariances of the final pose and of every landmark (pose covariances converted from GTSAM's
  body frame to the world frame, ``J Sigma J^T`` with ``J = blockdiag(R(theta), 1)``).
- :func:`causal_reference` (``reference.causal``, re-exported here) answers "the best estimate a
  filter could have had online": the same graph fed keyframe by keyframe to iSAM2, recording each
  keyframe's estimate (and marginal) right after its data arrived.
- :func:`smooth_multistart` runs the batch solve from several initial guesses (dead reckoning,
  the iSAM2 pass via :func:`causal_start`, a filter's path via :func:`path_start`; these are in
  ``reference.starts``, re-exported here) and keeps the lowest final graph error: from dead
  reckoning alone LM stops in local minima on long real runs (MRCLAM robot 1, Victoria Park).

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

from estimators.sequence import Sequence

from . import se2
from .causal import CausalResult, causal_reference
from .errors import ReferenceInputError, ReferenceSolveError
from .graph import GraphBuilder, GraphData, L, X, first_sightings, pose2, pose_array, prepare
from .starts import Start, causal_start, densify, path_start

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
