"""Helpers of tests/test_crosscheck_core*.py and tests/bench_crosscheck_core.py: a run checked periodically,
offline, as a live session would be (docs/crosscheck.md)."""

from __future__ import annotations

from collections.abc import Callable, Iterator

import numpy as np

from estimators.angles import wrap
from estimators.base import Estimate, Estimator
from estimators.sequence import Sequence
from reference.isam_stream import IsamStream, StreamModel
from reference.smoother import CausalResult
from service.crosscheck import check_prefix, prefix_sequence
from service.crosscheck_inputs import FilterTrack, run_filter_track
from service.messages_crosscheck import CrosscheckReport


def feed(stream: IsamStream, seq: Sequence, snapshot_after: set[int] | None = None) -> dict[int, CausalResult]:
    """Feed ``seq`` in stream order; the stream's snapshot after each epoch in ``snapshot_after``."""
    out: dict[int, CausalResult] = {}
    ci = seq.epoch_control_index()
    i = 0
    for e in range(seq.n_epochs):
        while i < ci[e]:
            stream.add_control(int(seq.control_stamps_ns[i]), seq.controls[i])
            i += 1
        z, ids = seq.epoch(e)
        stream.add_epoch(int(seq.epoch_stamps_ns[e]), z, ids)
        if snapshot_after and e in snapshot_after:
            out[e] = stream.snapshot()
    while i < seq.n_controls:
        stream.add_control(int(seq.control_stamps_ns[i]), seq.controls[i])
        i += 1
    return out


def heading_offset(seq: Sequence, at_s: float, delta_rad: float) -> Callable[[int, Estimator], None]:
    """A fault: every particle's heading turned by ``delta_rad`` after the first epoch at or after ``at_s``."""
    e0 = int(np.searchsorted(seq.epoch_stamps_ns, seq.start_stamp_ns + int(at_s * 1e9)))

    def perturb(e: int, est: Estimator) -> None:
        if e == e0:
            ps = est.ps  # type: ignore[attr-defined]
            ps.poses[:, 2] = wrap(ps.poses[:, 2] + delta_rad)

    return perturb


def slice_track(track: FilterTrack, end_ns: int, final: Estimate) -> FilterTrack:
    """The track up to ``end_ns`` with ``final``'s map (the estimate at that stamp)."""
    keep = track.stamps_ns <= end_ns
    mk = track.moment_stamps_ns <= end_ns
    return FilterTrack(
        stamps_ns=track.stamps_ns[keep], poses=track.poses[keep],
        moment_stamps_ns=track.moment_stamps_ns[mk], moment_poses=track.moment_poses[mk],
        moment_covs=track.moment_covs[mk],
        landmark_ids=np.asarray(final.landmark_ids, dtype=np.int64).reshape(-1),
        landmarks=np.asarray(final.landmarks, dtype=np.float64).reshape(-1, 2),
        landmark_covs=np.asarray(final.landmark_covs, dtype=np.float64).reshape(-1, 2, 2),
    )


def checks_over_run(
    seq: Sequence,
    every_s: float,
    estimator: str,
    particles: int,
    seed: int,
    perturb: Callable[[int, Estimator], None] | None = None,
    max_checks: int | None = None,
) -> Iterator[CrosscheckReport]:
    """One filter run over ``seq``; a check every ``every_s`` of stream time, each on the prefix ending at the
    last epoch before the check's time, with the causal stream's snapshot there and the filter's estimate."""
    ends = []
    t = seq.start_stamp_ns + int(every_s * 1e9)
    last = int(seq.epoch_stamps_ns[-1])
    while t <= last and (max_checks is None or len(ends) < max_checks):
        ends.append(int(np.searchsorted(seq.epoch_stamps_ns, t, side="right")) - 1)
        t += int(every_s * 1e9)
    finals: dict[int, Estimate] = {}
    want = set(ends)

    def hook(e: int, est: Estimator) -> None:
        if perturb is not None:
            perturb(e, est)
        if e in want:
            finals[e] = est.estimate()

    stop = int(seq.epoch_stamps_ns[ends[-1]]) if ends else 0
    track, _ = run_filter_track(prefix_sequence(seq, stop), estimator, particles, seed, perturb=hook)
    snaps = feed(IsamStream(StreamModel.from_sequence(seq)), prefix_sequence(seq, stop), want)
    for k, e in enumerate(ends):
        end = int(seq.epoch_stamps_ns[e])
        yield check_prefix(
            prefix_sequence(seq, end), slice_track(track, end, finals[e]), robot_id=seq.robot_id, check_index=k,
            final=finals[e], causal=snaps[e],
        )
