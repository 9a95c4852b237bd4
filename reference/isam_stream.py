"""The causal iSAM2 reference fed one input at a time (issue 16; docs/crosscheck.md).

:class:`IsamStream` receives the inputs a filter gets, in stream order (:meth:`IsamStream.add_control`,
:meth:`IsamStream.add_epoch`) and keeps the iSAM2 estimate of the reference graph
(``reference.graph``) over the data so far. Each keyframe is one ``ISAM2.update`` with only its new
factors, so the cost of an input does not grow with the length of the run (iSAM2's own fill-in aside).

Keyframes are the offline pass's (``reference.keyframes.select_keyframes``): every observation epoch,
the first and the last control, and gaps of at most ``max_gap`` controls split evenly. An epoch's
keyframe is updated as soon as the epoch arrives, together with the gap keyframes before it (their
places depend on the gap's length, known only then); the controls after the last epoch wait.
:meth:`IsamStream.finish` adds them and the last keyframe, like the offline pass's end.

Equality with the offline pass (``reference.smoother.causal_reference``): over a prefix that ends
with an observation epoch (or after :meth:`finish`), :meth:`snapshot` holds the same keyframes,
poses, marginals and final map as ``causal_reference`` over that prefix: the same factors, the same
initial guesses, the same updates in the same order. Each interval is pre-integrated by
``reference.keyframes.preintegrate`` on the interval alone instead of on the whole run, which
changes the relative poses by rounding only (tests/test_crosscheck_core_stream.py: below 1e-9).
One exception: two epochs with no control between them share a keyframe; offline they enter one
update, here the second is a further update of the same keyframe (same graph, not the same
iterates). The simulator never does that.

The stream holds a ``gtsam.ISAM2`` (not picklable): build it in the process that runs it from
:class:`StreamModel`, plain picklable data (``StreamModel.from_sequence``, or
``service.crosscheck.stream_model`` from a ``RunConfig``). GTSAM holds the GIL while it updates.
"""

from __future__ import annotations

import logging
import math
import time
from dataclasses import dataclass, field

import gtsam
import numpy as np
from numpy.typing import ArrayLike, NDArray

from estimators.angles import wrap
from estimators.models import observe_inverse
from estimators.sequence import Sequence

from . import se2
from .errors import ReferenceInputError, ReferenceSolveError
from .graph import MAX_LANDMARK_ID, GraphBuilder, L, X, pose2, pose_array
from .keyframes import _check_equivariance, _noise_jacobians, control_increments, select_keyframes
from .smoother import CausalResult

__all__ = ["StreamModel", "ReferenceState", "IsamStream"]

log = logging.getLogger(__name__)

Array = NDArray[np.float64]
_NO_OBS: tuple[NDArray[np.int64], Array] = (np.zeros(0, dtype=np.int64), np.zeros((0, 2)))


@dataclass(frozen=True)
class StreamModel:
    """What an :class:`IsamStream` needs, as plain data (picklable): the run's models and the pass's options.

    Options and their defaults are those of ``reference.smoother.causal_reference``.
    """

    motion_model: str
    motion_params: dict[str, float]
    control_noise: tuple[float, ...]
    sigma_range_m: float
    sigma_bearing_rad: float
    initial_pose: tuple[float, float, float]
    start_stamp_ns: int
    max_gap: int = 50
    floor_sigma: float = 1e-3
    prior_sigmas: tuple[float, float, float] = (1e-4, 1e-4, 1e-4)
    huber_k: float | None = None
    relinearize_threshold: float = 0.1
    pose_covs: bool = True

    @classmethod
    def from_sequence(cls, seq: Sequence, **options: object) -> "StreamModel":
        """The model of ``seq`` (its controls and observations are not copied); ``options`` as the fields."""
        return cls(
            motion_model=seq.motion_model,
            motion_params={k: float(v) for k, v in seq.motion_params.items()},
            control_noise=tuple(float(v) for v in np.asarray(seq.control_noise, dtype=np.float64)),
            sigma_range_m=float(seq.sigma_range_m),
            sigma_bearing_rad=float(seq.sigma_bearing_rad),
            initial_pose=tuple(float(v) for v in np.asarray(seq.initial_pose, dtype=np.float64)),  # type: ignore
            start_stamp_ns=int(seq.start_stamp_ns),
            **options,  # type: ignore[arg-type]
        )


@dataclass(frozen=True)
class ReferenceState:
    """The latest keyframe of the stream: its stamp, pose and (world-frame) marginal covariance."""

    stamp_ns: int
    control_index: int
    pose: Array
    covariance: Array | None
    keyframes: int
    controls: int
    epochs: int
    landmarks: int


@dataclass
class _Keyframes:
    stamps: list[int] = field(default_factory=list)
    control_index: list[int] = field(default_factory=list)
    poses: list[Array] = field(default_factory=list)
    covs: list[Array] = field(default_factory=list)
    update_s: list[float] = field(default_factory=list)


class IsamStream:
    """Causal iSAM2 over a stream of controls and observation epochs (see the module doc)."""

    def __init__(self, model: StreamModel) -> None:
        if model.sigma_range_m <= 0 or model.sigma_bearing_rad <= 0:
            raise ReferenceInputError(
                f"measurement sigmas must be positive, got sigma_range_m={model.sigma_range_m}, "
                f"sigma_bearing_rad={model.sigma_bearing_rad}"
            )
        if model.max_gap < 1:
            raise ReferenceInputError(f"max_gap must be a positive number of control steps, got {model.max_gap}")
        if len(model.initial_pose) != 3 or not all(math.isfinite(v) for v in model.initial_pose):
            raise ReferenceInputError(f"initial_pose must be 3 finite numbers, got {model.initial_pose}")
        self.model = model
        self._k = len(model.control_noise)
        ip = gtsam.ISAM2Params()
        ip.setRelinearizeThreshold(model.relinearize_threshold)
        ip.relinearizeSkip = 1
        self._isam = gtsam.ISAM2(ip)
        # the offline pass's noise models and prior; its per-keyframe factors need a whole run's GraphData
        self._builder = GraphBuilder(
            None, model.initial_pose, model.sigma_range_m, model.sigma_bearing_rad,  # type: ignore[arg-type]
            model.prior_sigmas, model.huber_k,
        )
        self._kf = _Keyframes()
        self._epoch_keyframe: list[int] = []
        self._known: set[int] = set()
        self._prev = pose2(model.initial_pose)
        self._n_controls = 0
        self._n_epochs = 0
        # controls after the last keyframe: stamps and values; _base_stamp is the stamp before the first
        self._pend_stamps: list[int] = []
        self._pend_u: list[list[float]] = []
        self._base_stamp = int(model.start_stamp_ns)
        self._last_stamp = int(model.start_stamp_ns)
        self._last_epoch_stamp: int | None = None
        self._finished = False
        self._sum_theta = 0.0  # dead reckoning: running sums of the heading and position increments
        self._sum_xy = np.zeros(2)
        self._checked = False

    # ------------------------------------------------------------------ inputs

    @property
    def n_controls(self) -> int:
        return self._n_controls

    @property
    def n_epochs(self) -> int:
        return self._n_epochs

    @property
    def n_keyframes(self) -> int:
        return len(self._kf.stamps)

    def add_control(self, stamp_ns: int, u: ArrayLike) -> None:
        """One control acting until ``stamp_ns`` (the estimators' semantics, docs/design.md)."""
        self._check_open()
        stamp = self._check_stamp(stamp_ns, "control")
        if self._last_epoch_stamp is not None and stamp <= self._last_epoch_stamp:
            raise ReferenceInputError(
                f"control at {stamp} ns after the epoch at {self._last_epoch_stamp} ns: a control at or before an "
                "epoch's stamp comes before it in stream order"
            )
        v = np.asarray(u, dtype=np.float64).reshape(-1)
        if v.shape != (self._k,) or not np.all(np.isfinite(v)):
            raise ReferenceInputError(f"a control must be {self._k} finite numbers, got {np.asarray(u).tolist()!r}")
        if not self._kf.stamps:
            self._commit(None, _NO_OBS, self.model.start_stamp_ns, 0)  # keyframe 0: the prior alone
        self._pend_stamps.append(stamp)
        self._pend_u.append(v.tolist())
        self._n_controls += 1
        self._last_stamp = stamp

    def add_epoch(self, stamp_ns: int, z: ArrayLike, ids: ArrayLike) -> None:
        """One observation epoch: ``z`` (k, 2) range, bearing; ``ids`` (k,) landmark ids, -1 for unused.

        Observations without an id do not enter the graph (the offline pass needs an association
        for a log without ids; a live stream without ids gives a pose-only reference).
        """
        self._check_open()
        stamp = self._check_stamp(stamp_ns, "epoch")
        obs = self._observations(z, ids)
        if not self._kf.stamps:
            self._commit(None, obs, stamp, 0)  # keyframe 0 with the prior and this epoch
        elif not self._pend_stamps:
            self._observe_again(obs)  # no control since the last keyframe: the same keyframe
        else:
            self._close_interval(obs, stamp)
        self._epoch_keyframe.append(len(self._kf.stamps) - 1)
        self._n_epochs += 1
        self._last_stamp = stamp
        self._last_epoch_stamp = stamp

    def finish(self) -> CausalResult:
        """Add the controls after the last epoch and the last keyframe (as the offline pass ends); no input after."""
        self._check_open()
        if not self._kf.stamps:
            self._commit(None, _NO_OBS, self.model.start_stamp_ns, 0)
        if self._pend_stamps:
            self._close_interval(_NO_OBS, None)
        self._finished = True
        return self.snapshot()

    def _observations(self, z: ArrayLike, ids: ArrayLike) -> tuple[NDArray[np.int64], Array]:
        """The used observations of an epoch (id >= 0), validated as ``reference.graph.prepare`` does."""
        zz = np.asarray(z, dtype=np.float64)
        ii = np.asarray(ids)
        zz = zz.reshape(-1, 2) if zz.size else np.zeros((0, 2))
        if ii.size and not np.issubdtype(ii.dtype, np.integer):
            raise ReferenceInputError(f"landmark ids must be integers, got dtype {ii.dtype}")
        ii = ii.astype(np.int64).reshape(-1) if ii.size else np.zeros(0, dtype=np.int64)
        if ii.shape != (zz.shape[0],):
            raise ReferenceInputError(
                f"an epoch needs one id per observation: {zz.shape[0]} observations, {ii.shape[0]} ids"
            )
        if not np.all(np.isfinite(zz)):
            raise ReferenceInputError("observations must be finite (range, bearing)")
        if ii.size and ii.max() > MAX_LANDMARK_ID:
            raise ReferenceInputError(f"landmark ids must be below 2**56, got {ii.max()}")
        used = ii >= 0
        return ii[used], zz[used]

    # ------------------------------------------------------------------ outputs

    def pose(self) -> ReferenceState | None:
        """The latest keyframe's estimate (None before any input)."""
        kf = self._kf
        if not kf.stamps:
            return None
        cov = kf.covs[-1]
        return ReferenceState(
            stamp_ns=kf.stamps[-1],
            control_index=kf.control_index[-1],
            pose=kf.poses[-1].copy(),
            covariance=None if not np.all(np.isfinite(cov)) else cov.copy(),
            keyframes=len(kf.stamps),
            controls=self._n_controls,
            epochs=self._n_epochs,
            landmarks=len(self._known),
        )

    def snapshot(self) -> CausalResult:
        """The pass so far as a :class:`~reference.smoother.CausalResult` (keyframe estimates, the current map).

        Costs one estimate of every variable and a marginal per landmark: call it per check, not per input.
        """
        kf = self._kf
        if not kf.stamps:
            raise ReferenceInputError("the stream has no keyframe yet; feed a control or an epoch first")
        est = self._isam.calculateEstimate()
        lm_ids = np.array(sorted(self._known), dtype=np.int64)
        lms = np.array([est.atPoint2(L(int(i))) for i in lm_ids]).reshape(-1, 2)
        n_kf = len(kf.stamps)
        try:
            lm_covs = np.array([self._isam.marginalCovariance(L(int(i))) for i in lm_ids]).reshape(-1, 2, 2)
            final_pose = pose_array(est.atPose2(X(n_kf - 1)))
            final_cov = se2.world_cov_from_body(final_pose, self._isam.marginalCovariance(X(n_kf - 1)))
        except RuntimeError as exc:
            log.warning("iSAM2 marginals undefined (%s); reporting NaN", str(exc).strip())
            lm_covs = np.full((lm_ids.shape[0], 2, 2), np.nan)
            final_cov = np.full((3, 3), np.nan)
        upd = np.asarray(kf.update_s)
        return CausalResult(
            keyframe_stamps_ns=np.asarray(kf.stamps, dtype=np.int64),
            keyframe_control_index=np.asarray(kf.control_index, dtype=np.int64),
            epoch_keyframe=np.asarray(self._epoch_keyframe, dtype=np.int64),
            poses=np.array(kf.poses).reshape(-1, 3),
            pose_covs=np.array(kf.covs).reshape(-1, 3, 3),
            landmark_ids=lm_ids,
            landmarks=lms,
            landmark_covs=lm_covs,
            final_pose_cov=final_cov,
            timings={"total_s": float(upd.sum()), "mean_update_s": float(upd.mean()), "max_update_s": float(upd.max())},
        )

    # ------------------------------------------------------------------ internals

    def _check_open(self) -> None:
        if self._finished:
            raise ReferenceInputError("the stream was finished; start a new IsamStream for more data")

    def _check_stamp(self, stamp_ns: int, what: str) -> int:
        if isinstance(stamp_ns, bool) or not isinstance(stamp_ns, (int, np.integer)):
            raise ReferenceInputError(f"a {what} stamp must be an integer of nanoseconds, got {stamp_ns!r}")
        stamp = int(stamp_ns)
        if stamp < self._last_stamp:
            raise ReferenceInputError(
                f"{what} at {stamp} ns is older than the last input ({self._last_stamp} ns); "
                "feed inputs in stream order"
            )
        return stamp

    def _interval(self, a: int, b: int) -> tuple[Array, Array]:
        """Relative pose and covariance over the pending controls ``[a, b)``.

        The covariance is ``reference.keyframes.preintegrate``'s over the interval alone; the pose is the
        difference of the run's dead reckoning, accumulated as ``reference.keyframes.dead_reckoning`` sums
        it (a running sum from the first control), so it is the offline pass's to the last bit.
        """
        m = self.model
        start = self._base_stamp if a == 0 else self._pend_stamps[a - 1]
        seq = Sequence(
            motion_model=m.motion_model,
            motion_params=dict(m.motion_params),
            control_noise=np.asarray(m.control_noise, dtype=np.float64),
            sigma_range_m=m.sigma_range_m,
            sigma_bearing_rad=m.sigma_bearing_rad,
            max_range_m=math.inf,
            fov_rad=2 * math.pi,
            has_ids=True,
            start_stamp_ns=int(start),
            initial_pose=np.zeros(3),
            control_stamps_ns=np.asarray(self._pend_stamps[a:b], dtype=np.int64),
            controls=np.asarray(self._pend_u[a:b], dtype=np.float64).reshape(-1, self._k),
            epoch_stamps_ns=np.zeros(0, dtype=np.int64),
            obs_offsets=np.zeros(1, dtype=np.int64),
            obs_z=np.zeros((0, 2)),
            obs_ids=np.zeros(0, dtype=np.int64),
        )
        inc = control_increments(seq)
        if not self._checked:
            _check_equivariance(seq, inc)  # once, as the offline pass does on the whole run
            self._checked = True
        dr = self._advance(inc)  # (b - a + 1, 3): the run's dead reckoning over the interval
        return se2.between(dr[0], dr[-1]), self._covariance(seq, inc, dr)

    def _covariance(self, seq: Sequence, inc: Array, dr: Array) -> Array:
        """``reference.keyframes.preintegrate``'s covariance of one interval, from the run's dead reckoning.

        The same operations on the same numbers as the offline pass (its global dead reckoning), so the
        same bits: iSAM2 amplifies a last-bit difference here to 1e-8 m over a few hundred keyframes.
        """
        q = np.diag(np.asarray(self.model.control_noise, dtype=np.float64) ** 2)
        d = _noise_jacobians(seq, inc)
        s_inv = se2.between(dr[-1], dr[1:])
        a = se2.adjoint(s_inv) @ d
        contrib = a @ q @ np.swapaxes(a, -1, -2)
        covs = np.add.reduceat(contrib, np.zeros(1, dtype=np.int64), axis=0)
        covs = 0.5 * (covs + np.swapaxes(covs, -1, -2))
        lam, vec = np.linalg.eigh(covs)
        lam = np.maximum(lam, self.model.floor_sigma**2)
        return ((vec * lam[..., None, :]) @ np.swapaxes(vec, -1, -2))[0]

    def _advance(self, inc: Array) -> Array:
        """The run's dead reckoning before and after each of ``inc``, ``(n + 1, 3)``: ``keyframes.dead_reckoning``'s
        running sums from the first control (the same additions in the same order), carried on."""
        p0 = self.model.initial_pose
        th = np.cumsum(np.concatenate(([self._sum_theta], inc[:, 2])))
        theta = p0[2] + th
        c, s = np.cos(theta[:-1]), np.sin(theta[:-1])
        dxy = np.column_stack([c * inc[:, 0] - s * inc[:, 1], s * inc[:, 0] + c * inc[:, 1]])
        xy = np.cumsum(np.vstack([self._sum_xy[None], dxy]), axis=0)
        self._sum_theta = float(th[-1])
        self._sum_xy = xy[-1].copy()
        return np.column_stack([np.asarray(p0[:2]) + xy, wrap(theta)])

    def _close_interval(self, obs: tuple[NDArray[np.int64], Array], epoch_stamp: int | None) -> None:
        """Keyframes over the pending controls: the gap's splits, then the last (with the epoch, if any)."""
        n = len(self._pend_stamps)
        cuts = select_keyframes(n, np.zeros(0, dtype=np.int64), self.model.max_gap)  # 0, splits, n
        base_ci = self._kf.control_index[-1]
        none = (np.zeros(0, dtype=np.int64), np.zeros((0, 2)))
        for j in range(1, cuts.shape[0]):
            a, b = int(cuts[j - 1]), int(cuts[j])
            last = j == cuts.shape[0] - 1
            stamp = epoch_stamp if (last and epoch_stamp is not None) else self._pend_stamps[b - 1]
            self._commit(self._interval(a, b), obs if last else none, stamp, base_ci + b)
        self._base_stamp = self._pend_stamps[-1]
        self._pend_stamps.clear()
        self._pend_u.clear()

    def _commit(
        self, between: tuple[Array, Array] | None, obs: tuple[NDArray[np.int64], Array], stamp: int, control_index: int
    ) -> None:
        """One iSAM2 update adding keyframe ``k``: the prior (``between`` None, k = 0) or the factor from ``k - 1``."""
        tk = time.perf_counter()
        k = len(self._kf.stamps)
        g = gtsam.NonlinearFactorGraph()
        v = gtsam.Values()
        if between is None:
            g.add(self._builder.prior())
            guess = pose2(self.model.initial_pose)
        else:
            rel, cov = between
            g.add(gtsam.BetweenFactorPose2(X(k - 1), X(k), pose2(rel), gtsam.noiseModel.Gaussian.Covariance(cov)))
            guess = self._prev.compose(pose2(rel))
        v.insert(X(k), guess)
        self._add_observations(g, v, obs, k, pose_array(guess))
        self._update(g, v, k)
        kf = self._kf
        kf.stamps.append(int(stamp))
        kf.control_index.append(int(control_index))
        kf.update_s.append(time.perf_counter() - tk)

    def _add_observations(
        self, g: gtsam.NonlinearFactorGraph, v: gtsam.Values, obs: tuple[NDArray[np.int64], Array], k: int, guess: Array
    ) -> None:
        """Bearing-range factors on ``X(k)`` (as ``GraphBuilder.observations``); new landmarks from ``guess``."""
        ids, z = obs
        for lid, zi in zip(ids.tolist(), z):
            if lid not in self._known:
                self._known.add(lid)
                v.insert(L(lid), observe_inverse(guess, zi))
        noise = self._builder.br_noise
        for lid, (r, b) in zip(ids.tolist(), z.tolist()):
            g.add(gtsam.BearingRangeFactor2D(X(k), L(lid), gtsam.Rot2(b), r, noise))

    def _observe_again(self, obs: tuple[NDArray[np.int64], Array]) -> None:
        """A further epoch on the latest keyframe (no control between): its factors in one more update."""
        tk = time.perf_counter()
        k = len(self._kf.stamps) - 1
        g = gtsam.NonlinearFactorGraph()
        v = gtsam.Values()
        self._add_observations(g, v, obs, k, self._kf.poses[-1])
        self._kf.poses.pop()
        self._kf.covs.pop()
        self._update(g, v, k)
        self._kf.update_s[-1] += time.perf_counter() - tk
    def _update(self, g: gtsam.NonlinearFactorGraph, v: gtsam.Values, k: int) -> None:
        try:
            self._isam.update(g, v)
            self._prev = self._isam.calculateEstimatePose2(X(k))
            p = pose_array(self._prev)
            cov = np.full((3, 3), np.nan)
            if self.model.pose_covs:
                cov = se2.world_cov_from_body(p, self._isam.marginalCovariance(X(k)))
        except RuntimeError as exc:
            raise ReferenceSolveError(f"iSAM2 failed at keyframe {k}: {str(exc).strip()}") from exc
        self._kf.poses.append(p)
        self._kf.covs.append(cov)
