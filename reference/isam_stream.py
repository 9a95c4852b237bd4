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

Equality with the offline pass (``reference.causal.causal_reference``): over a prefix that ends
with an observation epoch (or after :meth:`finish`), :meth:`snapshot` holds the same keyframes,
poses, marginals and final map as ``causal_reference`` over that prefix, bit for bit
(tests/test_crosscheck_core_stream.py): both feed one ``reference.causal.KeyframeIsam`` the same
factors in the same order, and each interval is pre-integrated by the offline pass's own functions
(``reference.keyframes.interval_covariances`` on the interval alone, the pose from the run's dead
reckoning carried by ``keyframes.DeadReckoning``). One exception: two epochs with no control between
them share a keyframe; offline they enter one update, here the second is a further update of the
same keyframe (same graph, not the same iterates). The simulator never does that.

The stream holds a ``gtsam.ISAM2`` (not picklable): build it in the process that runs it from
:class:`StreamModel`, plain picklable data (``StreamModel.from_sequence``, or
``service.crosscheck.stream_model`` from a ``RunConfig``). GTSAM holds the GIL while it updates.
"""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike, NDArray

from estimators.sequence import Sequence

from . import se2
from .causal import CausalResult, KeyframeIsam
from .errors import ReferenceInputError
from .graph import MAX_LANDMARK_ID
from .keyframes import DeadReckoning, check_equivariance, control_increments, interval_covariances, select_keyframes

__all__ = ["StreamModel", "ReferenceState", "IsamStream"]

log = logging.getLogger(__name__)

Array = NDArray[np.float64]
_NO_OBS: tuple[NDArray[np.int64], Array] = (np.zeros(0, dtype=np.int64), np.zeros((0, 2)))


@dataclass(frozen=True)
class StreamModel:
    """What an :class:`IsamStream` needs, as plain data (picklable): the run's models and the pass's options.

    Options and their defaults are those of ``reference.causal.causal_reference``.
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
        self._run = KeyframeIsam(model.initial_pose, model.sigma_range_m, model.sigma_bearing_rad, model.prior_sigmas,
                                 model.huber_k, model.relinearize_threshold, model.pose_covs)
        self._stamps: list[int] = []  # per keyframe, beside the poses in self._run
        self._control_index: list[int] = []
        self._epoch_keyframe: list[int] = []
        self._n_controls = 0
        self._n_epochs = 0
        # controls after the last keyframe: stamps and values; _base_stamp is the stamp before the first
        self._pend_stamps: list[int] = []
        self._pend_u: list[list[float]] = []
        self._base_stamp = int(model.start_stamp_ns)
        self._last_stamp = int(model.start_stamp_ns)
        self._last_epoch_stamp: int | None = None
        self._finished = False
        self._dead_reckoning = DeadReckoning(model.initial_pose)  # the run's, carried interval by interval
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
        return len(self._stamps)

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
        if not self._stamps:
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
        if not self._stamps:
            self._commit(None, obs, stamp, 0)  # keyframe 0 with the prior and this epoch
        elif not self._pend_stamps:
            self._run.observe_again(*obs)  # no control since the last keyframe: the same keyframe
        else:
            self._close_interval(obs, stamp)
        self._epoch_keyframe.append(len(self._stamps) - 1)
        self._n_epochs += 1
        self._last_stamp = stamp
        self._last_epoch_stamp = stamp

    def finish(self) -> CausalResult:
        """Add the controls after the last epoch and the last keyframe (as the offline pass ends); no input after."""
        self._check_open()
        if not self._stamps:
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
        if not self._stamps:
            return None
        cov = self._run.covs[-1]
        return ReferenceState(
            stamp_ns=self._stamps[-1],
            control_index=self._control_index[-1],
            pose=self._run.poses[-1].copy(),
            covariance=None if not np.all(np.isfinite(cov)) else cov.copy(),
            keyframes=len(self._stamps),
            controls=self._n_controls,
            epochs=self._n_epochs,
            landmarks=len(self._run.known),
        )

    def snapshot(self) -> CausalResult:
        """The pass so far as a :class:`~reference.causal.CausalResult` (keyframe estimates, the current map).

        Costs one estimate of every variable and a marginal per landmark: call it per check, not per input.
        """
        if not self._stamps:
            raise ReferenceInputError("the stream has no keyframe yet; feed a control or an epoch first")
        return self._run.result(self._stamps, self._control_index, self._epoch_keyframe)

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

        Both are ``reference.keyframes.preintegrate``'s: the covariance by its ``interval_covariances`` on
        the interval alone, the pose from the run's dead reckoning carried by ``keyframes.DeadReckoning``
        (running sums from the first control), so both are the offline pass's to the last bit.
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
            check_equivariance(seq, inc)  # once, as the offline pass does on the whole run
            self._checked = True
        dr = self._dead_reckoning.advance(inc)  # (b - a + 1, 3): the run's dead reckoning over the interval
        bounds = np.array([0, b - a], dtype=np.int64)
        return se2.between(dr[0], dr[-1]), interval_covariances(seq, inc, dr, bounds, self.model.floor_sigma)[0]

    def _close_interval(self, obs: tuple[NDArray[np.int64], Array], epoch_stamp: int | None) -> None:
        """Keyframes over the pending controls: the gap's splits, then the last (with the epoch, if any)."""
        n = len(self._pend_stamps)
        cuts = select_keyframes(n, np.zeros(0, dtype=np.int64), self.model.max_gap)  # 0, splits, n
        base_ci = self._control_index[-1]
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
        """One iSAM2 update adding a keyframe: the prior (``between`` None, the first) or the motion from the last."""
        self._run.add(between, *obs)
        self._stamps.append(int(stamp))
        self._control_index.append(int(control_index))
