"""What a cross-check reads (docs/crosscheck.md): a prefix of a session's inputs, the filter's
estimates over it, and the causal reference's model.

- :func:`stream_model`: the :class:`reference.isam_stream.StreamModel` of a session's ``RunConfig``
  (the options ``score`` gives the iSAM2 pass: Huber on real logs).
- :func:`prefix_sequence`: the first inputs of a :class:`~estimators.sequence.Sequence`, as the log of
  that prefix would read.
- :class:`FilterTrack`: the filter's estimates over a window (the mean pose after each processed
  input, the full pose moments where emitted, the final map), from a session's messages
  (:func:`track_from_messages`) or from a filter run like a session's (:func:`run_filter_track`).
- :func:`read_recording`: a session's recording so far, cut at its last map: the prefix's inputs as a
  :class:`~service.mcaplog.Log` and the filter's estimates up to that map.
"""

from __future__ import annotations

import logging
from collections.abc import Callable, Iterable, Iterator
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from estimators import particles as pc
from estimators.base import Estimate, Estimator, FilterConfig, ParticleEstimator, make_estimator
from estimators.sequence import Sequence
from reference.isam_stream import StreamModel

from .messages import MapEstimate, MessageError, PoseEstimate, RunConfig
from .mcaplog import TOPICS, Log, sequence_fields
from .scoring import DATASET_HUBER_K, estimator_rng

__all__ = [
    "stream_model",
    "prefix_sequence",
    "FilterTrack",
    "track_from_messages",
    "run_filter_track",
    "Recording",
    "read_recording",
]

log = logging.getLogger(__name__)

Array = NDArray[np.float64]


def stream_model(config: RunConfig, **options: Any) -> StreamModel:
    """The causal reference's model of a session: its motion and sensor models, its initial pose, and
    ``score``'s options for the iSAM2 pass (``huber_k`` 1.345 when ``source`` starts with ``dataset:``)."""
    f = sequence_fields(config)
    if "huber_k" not in options and str(config.source).startswith("dataset:"):
        options["huber_k"] = DATASET_HUBER_K
    return StreamModel(
        motion_model=f["motion_model"],
        motion_params=f["motion_params"],
        control_noise=tuple(float(v) for v in f["control_noise"]),
        sigma_range_m=float(f["sigma_range_m"]),
        sigma_bearing_rad=float(f["sigma_bearing_rad"]),
        initial_pose=tuple(float(v) for v in f["initial_pose"]),  # type: ignore[arg-type]
        start_stamp_ns=int(f["start_stamp_ns"]),
        **options,
    )


def prefix_sequence(
    seq: Sequence, end_stamp_ns: int, n_controls: int | None = None, n_epochs: int | None = None
) -> Sequence:
    """The inputs of ``seq`` up to ``end_stamp_ns`` (controls, epochs and truth with a stamp at or before it);
    ``n_controls`` / ``n_epochs`` cut at a count instead. The true map is kept."""
    t = int(end_stamp_ns)
    nc = int(np.searchsorted(seq.control_stamps_ns, t, side="right")) if n_controls is None else int(n_controls)
    ne = int(np.searchsorted(seq.epoch_stamps_ns, t, side="right")) if n_epochs is None else int(n_epochs)
    if not (0 <= nc <= seq.n_controls and 0 <= ne <= seq.n_epochs):
        raise ValueError(f"a prefix holds 0..{seq.n_controls} controls and 0..{seq.n_epochs} epochs, got {nc}, {ne}")
    k = int(seq.obs_offsets[ne])
    truth: dict[str, Any] = {}
    if seq.truth_stamps_ns is not None and seq.truth_poses is not None:
        nt = int(np.searchsorted(seq.truth_stamps_ns, t, side="right"))
        truth = {"truth_stamps_ns": seq.truth_stamps_ns[:nt], "truth_poses": seq.truth_poses[:nt]}
    return replace(
        seq,
        control_stamps_ns=seq.control_stamps_ns[:nc],
        controls=seq.controls[:nc],
        epoch_stamps_ns=seq.epoch_stamps_ns[:ne],
        obs_offsets=seq.obs_offsets[: ne + 1],
        obs_z=seq.obs_z[:k],
        obs_ids=seq.obs_ids[:k],
        obs_true_ids=None if seq.obs_true_ids is None else seq.obs_true_ids[:k],
        **truth,
    )


@dataclass(frozen=True)
class FilterTrack:
    """The filter's estimates over a window, as a session emits them.

    ``stamps_ns``/``poses``: the weighted-mean pose after each processed input (``PoseEstimate``);
    ``moment_*``: the full pose estimate with its covariance where one was emitted (``MapEstimate``,
    or after each epoch offline); ``landmark_*``: the map (highest-weight particle) at the window's end.
    """

    stamps_ns: NDArray[np.int64]
    poses: Array
    moment_stamps_ns: NDArray[np.int64]
    moment_poses: Array
    moment_covs: Array
    landmark_ids: NDArray[np.int64]
    landmarks: Array
    landmark_covs: Array

    def __post_init__(self) -> None:
        p, m, n = self.stamps_ns.shape[0], self.moment_stamps_ns.shape[0], self.landmark_ids.shape[0]
        shapes = {
            "poses": (self.poses.shape, (p, 3)),
            "moment_poses": (self.moment_poses.shape, (m, 3)),
            "moment_covs": (self.moment_covs.shape, (m, 3, 3)),
            "landmarks": (self.landmarks.shape, (n, 2)),
            "landmark_covs": (self.landmark_covs.shape, (n, 2, 2)),
        }
        for name, (got, want) in shapes.items():
            if got != want:
                raise ValueError(f"FilterTrack.{name}: expected shape {want}, got {got}")
        if p and np.any(np.diff(self.stamps_ns) < 0):
            raise ValueError("FilterTrack.stamps_ns must be in stream order (non-decreasing)")


def track_from_messages(estimates: Iterable[PoseEstimate], maps: Iterable[MapEstimate]) -> FilterTrack:
    """A session's track from its ``PoseEstimate`` after each input and its ``MapEstimate`` records;
    the map of the window's end is the last map."""
    est = list(estimates)
    mp = list(maps)
    last = mp[-1] if mp else None
    lms = [] if last is None else last.landmarks
    return FilterTrack(
        stamps_ns=np.array([e.stamp_ns for e in est], dtype=np.int64),
        poses=np.array([(e.x, e.y, e.theta) for e in est], dtype=np.float64).reshape(-1, 3),
        moment_stamps_ns=np.array([m.stamp_ns for m in mp], dtype=np.int64),
        moment_poses=np.array([(m.x, m.y, m.theta) for m in mp], dtype=np.float64).reshape(-1, 3),
        moment_covs=np.array([m.covariance for m in mp], dtype=np.float64).reshape(-1, 3, 3),
        landmark_ids=np.array([lm.id for lm in lms], dtype=np.int64),
        landmarks=np.array([(lm.x, lm.y) for lm in lms], dtype=np.float64).reshape(-1, 2),
        landmark_covs=np.array([lm.covariance for lm in lms], dtype=np.float64).reshape(-1, 2, 2),
    )


Perturb = Callable[[int, Estimator], None]


def run_filter_track(
    seq: Sequence,
    estimator: str,
    particles: int,
    seed: int,
    options: dict[str, Any] | None = None,
    perturb: Perturb | None = None,
) -> tuple[FilterTrack, Estimate]:
    """Run a filter over ``seq`` as a session does (the mean after each input, the moments after each epoch)
    and as ``score`` builds it (``FilterConfig.from_sequence``, ``estimator_rng(seed)``), so its final
    estimate is ``score``'s run's. ``perturb(e, estimator)`` is called after epoch ``e`` (fault injection)."""
    cfg = FilterConfig.from_sequence(seq, particles=particles, **({"options": dict(options)} if options else {}))
    est = make_estimator(estimator, cfg, estimator_rng(seed))
    ci = seq.epoch_control_index()
    dts = seq.dts().tolist()
    stamps: list[int] = []
    poses: list[Array] = []
    m_stamps: list[int] = []
    m_poses: list[Array] = []
    m_covs: list[Array] = []
    i = 0
    for e in range(seq.n_epochs + 1):
        stop = int(ci[e]) if e < seq.n_epochs else seq.n_controls
        while i < stop:
            est.predict(seq.controls[i], dts[i])
            stamps.append(int(seq.control_stamps_ns[i]))
            poses.append(np.array(est.mean_pose(), dtype=np.float64))
            i += 1
        if e == seq.n_epochs:
            break
        z, ids = seq.epoch(e)
        est.update(z, ids)  # as estimators.runner does
        if perturb is not None:
            perturb(e, est)
        stamps.append(int(seq.epoch_stamps_ns[e]))
        poses.append(np.array(est.mean_pose(), dtype=np.float64))
        if isinstance(est, ParticleEstimator):
            mean, cov = pc.pose_mean_cov(est.ps)
        else:
            snap = est.estimate()
            mean, cov = snap.pose, snap.pose_cov
        m_stamps.append(int(seq.epoch_stamps_ns[e]))
        m_poses.append(np.asarray(mean, dtype=np.float64))
        m_covs.append(np.asarray(cov, dtype=np.float64))
    final = est.estimate()
    track = FilterTrack(
        stamps_ns=np.array(stamps, dtype=np.int64),
        poses=np.array(poses, dtype=np.float64).reshape(-1, 3),
        moment_stamps_ns=np.array(m_stamps, dtype=np.int64),
        moment_poses=np.array(m_poses, dtype=np.float64).reshape(-1, 3),
        moment_covs=np.array(m_covs, dtype=np.float64).reshape(-1, 3, 3),
        landmark_ids=np.asarray(final.landmark_ids, dtype=np.int64).reshape(-1),
        landmarks=np.asarray(final.landmarks, dtype=np.float64).reshape(-1, 2),
        landmark_covs=np.asarray(final.landmark_covs, dtype=np.float64).reshape(-1, 2, 2),
    )
    return track, final


# ---------------------------------------------------------------------------------------------
# A session's recording so far


@dataclass(frozen=True)
class Recording:
    """A recording cut at its last ``/slam/map``: the inputs the filter had processed then, and its estimates."""

    log: Log
    estimates: list[PoseEstimate]
    maps: list[MapEstimate]


def _records(path: Path) -> Iterator[tuple[str, bytes]]:
    """``(topic, data)`` of every message in file order; an unfinished file (being written) up to its last
    complete record."""
    from mcap.records import Channel, Message
    from mcap.stream_reader import StreamReader

    channels: dict[int, str] = {}
    with open(path, "rb") as f:
        try:
            for rec in StreamReader(f, skip_magic=False, validate_crcs=True).records:
                if isinstance(rec, Channel):
                    channels[rec.id] = rec.topic
                elif isinstance(rec, Message) and rec.channel_id in channels:
                    yield channels[rec.channel_id], rec.data
        except Exception as exc:  # noqa: BLE001 - a file being written ends with one of many exception types
            log.debug("%s: read up to an incomplete record (%s)", path, type(exc).__name__)


def read_recording(paths: Iterable[str | Path]) -> Recording:
    """The recording's files (oldest first) cut at the last ``/slam/map``: its inputs before that map, in
    processing order, and the filter's estimates up to it. Raises ``ValueError`` without a map or a config."""
    items: list[tuple[str, bytes]] = []
    for p in paths:
        items.extend(_records(Path(p)))
    last_map = max((i for i, (topic, _d) in enumerate(items) if topic == "/slam/map"), default=None)
    if last_map is None:
        raise ValueError("the recording has no /slam/map yet; a check needs the filter's map at its window's end")
    lg = Log(config=None)
    estimates: list[PoseEstimate] = []
    maps: list[MapEstimate] = []
    for topic, data in items[: last_map + 1]:
        try:
            if topic == "/slam/estimate":
                estimates.append(PoseEstimate.from_json(data))
            elif topic == "/slam/map":
                maps.append(MapEstimate.from_json(data))
            elif topic in TOPICS:
                lg.add(TOPICS[topic].from_json(data))
        except MessageError as exc:
            raise ValueError(f"the recording holds an invalid {topic} message: {exc}") from None
    if lg.config is None:
        raise ValueError("the recording has no /config; expected the session's RunConfig first")
    return Recording(lg, estimates, maps)

