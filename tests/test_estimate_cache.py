"""The cheaper map extraction (``ParticleEstimator.estimate``: the cached back-track of
``estimators/particle_paths.py``, ``particles.particle_map``'s compiled selection, the weights computed
once) gives exactly the Estimate of the reference it replaced (``estimators/estimate_reference.py``),
on resampled particle sets of every estimator, with the history rewritten (resample-move), bounded
(rows dropped) and copied (the session's checkpoints)."""

from __future__ import annotations

import copy
from dataclasses import replace

import numpy as np
import pytest

from _estimate_checks import assert_same_estimate
from estimators import _particle_kernels as pk
from estimators import particles as pc
from estimators.base import FilterConfig, make_estimator
from estimators.estimate_reference import estimate_reference
from estimators.particle_paths import best_path_full, history_rewritten


def _run(name: str, seq, epochs: int, particles: int, every: int, options: dict | None = None,
         history_max: int = 0, seed: int = 3) -> tuple[int, int, object]:
    """Run ``name`` over the first ``epochs`` epochs of ``seq``, comparing estimate() with the reference
    every ``every`` epochs (and a deep copy's estimate); returns (comparisons, epochs after a resampling,
    the estimator)."""
    cfg = FilterConfig.from_sequence(seq, particles=particles, path_history_max=history_max, options=options or {})
    est = make_estimator(name, cfg, np.random.default_rng(seed))
    dts = seq.dts()
    before = seq.epoch_control_index()
    k = n = resampled = 0
    for e in range(min(epochs, seq.n_epochs)):
        while k < before[e]:
            est.predict(seq.controls[k], float(dts[k]))
            k += 1
        z, ids = seq.epoch(e)
        est.update(z, ids if seq.has_ids else None)
        ps = est.ps
        resampled += not np.array_equal(ps.hist_parent[ps.n_hist - 1], np.arange(ps.m))
        if e % every == 0:
            got = est.estimate()
            assert_same_estimate(got, estimate_reference(est))
            if e % (5 * every) == 0:
                assert_same_estimate(copy.deepcopy(est).estimate(), got)  # a checkpoint's cache is its own
            n += 1
    assert_same_estimate(est.estimate(), estimate_reference(est))
    return n, resampled, est


@pytest.mark.parametrize("name, every", [("sofastslam", 1), ("sofastslam", 3), ("fastslam2", 2),
                                         ("fastslam1", 2), ("ufastslam", 4)])
def test_estimate_equals_the_reference_on_resampled_particles(one_loop, name: str, every: int) -> None:
    _, seq = one_loop
    n, resampled, _ = _run(name, seq, 400, 30, every)
    assert n >= 100 and resampled >= 20  # the paths were asked across many resamplings


def test_estimate_equals_the_reference_with_unknown_association(one_loop) -> None:
    """Unknown association: landmark ids are the estimator's slots (and some slots deleted by pruning)."""
    _, seq = one_loop
    seq = replace(seq, has_ids=False, obs_ids=np.full_like(seq.obs_ids, -1))
    n, resampled, _ = _run("sofastslam", seq, 300, 20, 2)
    assert n >= 100 and resampled >= 10


@pytest.mark.parametrize("mode", ["move", "block"])
def test_estimate_equals_the_reference_when_resample_move_rewrites_the_history(one_loop, mode: str) -> None:
    """sofastslam-rm rewrites the stored rows of its window (particle_paths.history_rewritten)."""
    _, seq = one_loop
    n, _, est = _run("sofastslam-rm", seq, 250, 20, 1, options={"lag": 3, "mode": mode})
    info = est.move_info()
    assert n >= 200 and info["moves"] >= 10 and info["accepted"] >= 10  # rows were rewritten, often


def test_estimate_equals_the_reference_with_a_bounded_history(one_loop) -> None:
    """A bounded history drops its oldest half (the cache is forgotten, indices start at hist_start)."""
    _, seq = one_loop
    n, _, est = _run("sofastslam", seq, 300, 20, 1, history_max=40)
    assert n >= 300 and est.ps.hist_start > 200


def test_the_cached_walk_stops_where_the_previous_path_joins() -> None:
    """Asked again with nothing new, the walk reads no row; after one more update it reads only the rows
    down to where the lineages join (coalesced: far fewer than the history)."""
    rng = np.random.default_rng(4)
    m = 50
    ps = pc.make_particles(m, np.zeros(3), history_capacity=4)
    for t in range(300):
        ps.poses[:] = rng.normal(size=(m, 3)) + t
        ps.log_weights[:] = rng.normal(scale=2.0, size=m)
        pc.normalise(ps)
        pc.resample(ps, pc.stratified_indices(pc.weights(ps), rng))
        pc.record_history(ps)
    i = 7
    path, _ = pc.best_path(ps, i)
    np.testing.assert_array_equal(path, best_path_full(ps, i)[0])
    c = ps.path_cache
    assert c.walked == ps.n_hist  # the first walk reads every row
    again, _ = pc.best_path(ps, i)
    assert c.walked == 0 and np.array_equal(again, path) and again is not path
    again[:] = 0.0  # the caller owns the copy
    np.testing.assert_array_equal(pc.best_path(ps, i)[0], path)
    ps.poses[:] = rng.normal(size=(m, 3))
    pc.resample(ps, pc.stratified_indices(np.full(m, 1.0 / m), rng))
    pc.record_history(ps)
    np.testing.assert_array_equal(pc.best_path(ps, 3)[0], best_path_full(ps, 3)[0])
    assert 1 <= c.walked < 40 < ps.n_hist  # down to where the lineages join
    # a rewritten row must be told: the cache then holds below it only, and the walk re-reads it
    ps.hist_poses[ps.n_hist - 5] += 1.0
    history_rewritten(ps, ps.n_hist - 5)
    np.testing.assert_array_equal(pc.best_path(ps, 3)[0], best_path_full(ps, 3)[0])
    assert c.walked >= 5
    small = np.zeros(2, dtype=np.int64)  # the kernel refuses arrays too short for the history
    assert pk.back_track_cached(ps.hist_poses, ps.hist_parent, ps.n_hist, 0, small, np.zeros((2, 3)), 0) == -1


def test_particle_map_equals_the_numpy_selection() -> None:
    """Unsorted ids, deleted slots, empty particles and repeated calls: particle_map == particle_map_numpy."""
    rng = np.random.default_rng(5)
    m = 12
    ps = pc.make_particles(m, np.zeros(3), capacity=2)
    for j in rng.permutation(40):
        rows = np.flatnonzero(rng.random(m) < 0.6)
        s = np.zeros((rows.size, 2, 2))
        s[:, 0, 0], s[:, 1, 0], s[:, 1, 1] = rng.random(rows.size), rng.normal(size=rows.size), rng.random(rows.size)
        pc.add_landmarks(ps, rows, rng.normal(size=(rows.size, 2)) * 50, s, np.full(rows.size, 100 + j))
    rows, slots = np.nonzero(rng.random((m, 8)) < 0.3)
    pc.delete_landmarks(ps, rows, slots)
    ps.n_lm[0] = 0
    for i in range(m):
        got, ref = pc.particle_map(ps, i), pc.particle_map_numpy(ps, i)
        for g, r in zip(got, ref):
            assert g.shape == r.shape and g.dtype == r.dtype
            np.testing.assert_array_equal(g, r)
        assert np.all(np.diff(got[0]) > 0) or got[0].size <= 1
    assert pc.particle_map(ps, 0)[0].shape == (0,)


def test_pose_mean_cov_equals_the_numpy_expressions() -> None:
    """Headings straddling +-pi (the deviations' wrap takes its slow path), NaN-free weights of every
    spread, M from 1 to 1000: the compiled deviations give the numpy reference's mean and covariance."""
    rng = np.random.default_rng(6)
    for m in (1, 2, 7, 100, 1000):
        for spread in (1e-3, 0.5, 3.0):
            ps = pc.make_particles(m, np.zeros(3))
            ps.poses[:, :2] = rng.normal(size=(m, 2)) * 10
            ps.poses[:, 2] = pc.wrap(np.pi + rng.normal(size=m) * spread)
            ps.log_weights[:] = rng.normal(scale=spread, size=m)
            pc.normalise(ps)
            for got, ref in zip(pc.pose_mean_cov(ps), pc.pose_mean_cov_numpy(ps)):
                np.testing.assert_array_equal(got, ref)
            w = pc.weights(ps)
            for got, ref in zip(pc.pose_mean_cov(ps, w), pc.pose_mean_cov_numpy(ps)):
                np.testing.assert_array_equal(got, ref)


def test_stable_argsort_is_numpys_stable_order() -> None:
    """The compiled merge sort behind particle_map: numpy's stable permutation for sorted, permuted and
    tied ids of every length (only the first k values are sorted)."""
    rng = np.random.default_rng(7)
    for k in (0, 1, 2, 3, 5, 8, 17, 100, 1001):
        for trial in range(12):
            v = rng.integers(0, k // 3 + 1, size=k) if trial % 2 else rng.permutation(k)
            if trial % 3 == 0:
                v = np.sort(v)
            v = np.concatenate([v, [-5, 10**9]]).astype(np.int64)  # beyond k: never looked at
            np.testing.assert_array_equal(pk.stable_argsort(v, k), np.argsort(v[:k], kind="stable"))
