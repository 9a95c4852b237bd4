"""Particle core (estimators.particles): weights, resampling, storage, ancestry."""

from __future__ import annotations

import math

import numpy as np
import pytest

from estimators import particles as pc


def _filled(m: int = 6, n_lm: int = 3, seed: int = 0) -> pc.ParticleSet:
    rng = np.random.default_rng(seed)
    ps = pc.make_particles(m, np.zeros(3), capacity=2, extra={"pose_sqrt": rng.normal(size=(m, 3, 3))})
    ps.poses[:] = rng.normal(size=(m, 3))
    for j in range(n_lm):
        pc.add_landmarks(ps, np.arange(m), rng.normal(size=(m, 2)), np.tile(np.eye(2), (m, 1, 1)), np.full(m, 10 + j))
    ps.log_weights[:] = rng.normal(size=m)
    pc.normalise(ps)
    return ps


def test_normalise_log_sum_exp_and_extremes() -> None:
    ps = pc.make_particles(4, np.zeros(3))
    ps.log_weights[:] = [1e4, 1e4 - 1.0, -np.inf, 1e4 - 800.0]  # exp would overflow/underflow
    pc.normalise(ps)
    assert abs(pc.logsumexp(ps.log_weights)) < 1e-12
    w = pc.weights(ps)
    np.testing.assert_allclose(w[:2], [1 / (1 + math.exp(-1)), math.exp(-1) / (1 + math.exp(-1))], rtol=1e-12)
    assert w[2] == 0.0
    ps.log_weights[:] = -np.inf  # total underflow: back to uniform instead of NaN
    pc.normalise(ps)
    np.testing.assert_allclose(pc.weights(ps), 0.25)
    ps.log_weights[:] = [0.0, np.nan, 0.0, 0.0]  # NaN is treated as zero weight
    pc.normalise(ps)
    np.testing.assert_allclose(pc.weights(ps), [1 / 3, 0, 1 / 3, 1 / 3])


def test_n_eff() -> None:
    ps = pc.make_particles(10, np.zeros(3))
    assert abs(pc.n_eff(ps) - 10) < 1e-9
    ps.log_weights[:] = -np.inf
    ps.log_weights[3] = 0.0
    assert abs(pc.n_eff(ps) - 1) < 1e-12


@pytest.mark.parametrize("method", [pc.stratified_indices, pc.systematic_indices])
def test_resampling_unbiased_in_expectation(method) -> None:
    rng = np.random.default_rng(3)
    w = np.array([0.5, 0.2, 0.15, 0.1, 0.04, 0.01, 0.0, 0.0])
    m = w.size
    draws = 4000
    counts = np.zeros(m)
    for _ in range(draws):
        counts += np.bincount(method(w, rng), minlength=m)
    # per-draw count std <= 0.5 for these low-variance schemes: the mean's std <= 0.008
    np.testing.assert_allclose(counts / draws, m * w, atol=0.04)
    assert counts[6] == 0 and counts[7] == 0


def test_systematic_counts_are_floor_or_ceil() -> None:
    rng = np.random.default_rng(5)
    w = rng.dirichlet(np.ones(20))
    for _ in range(200):
        c = np.bincount(pc.systematic_indices(w, rng), minlength=20)
        assert np.all(c >= np.floor(20 * w) - 1e-9) and np.all(c <= np.ceil(20 * w) + 1e-9)


def test_maybe_resample_threshold_and_normalised_weights() -> None:
    rng = np.random.default_rng(1)
    ps = _filled()
    ps.log_weights[:] = 0.0
    pc.normalise(ps)
    assert not pc.maybe_resample(ps, rng, 0.75)  # N_eff = M
    ps.log_weights[:] = [0.0, -50, -50, -50, -50, -50]
    pc.normalise(ps)
    assert pc.maybe_resample(ps, rng, 0.75, "systematic")
    np.testing.assert_allclose(pc.weights(ps), 1 / 6)
    assert abs(pc.logsumexp(ps.log_weights)) < 1e-12
    assert np.all(ps.pending_parent == 0)


def test_resampling_never_aliases_landmark_arrays() -> None:
    ps = _filled()
    before = {k: getattr(ps, k) for k in ("poses", "lm_mean", "lm_sqrt", "lm_count", "lm_ids", "n_lm")}
    ex_before = ps.extra["pose_sqrt"]
    pc.resample(ps, np.array([2, 2, 2, 0, 0, 5]))
    for k, old in before.items():
        assert not np.shares_memory(getattr(ps, k), old), k
    assert not np.shares_memory(ps.extra["pose_sqrt"], ex_before)
    np.testing.assert_array_equal(ps.lm_mean[0], before["lm_mean"][2])
    ref = ps.lm_mean[1].copy()
    ps.lm_mean[0, 0] += 100.0  # mutate one copy
    ps.lm_sqrt[0, 0] *= 3.0
    ps.extra["pose_sqrt"][0] += 1.0
    np.testing.assert_array_equal(ps.lm_mean[1], ref)
    np.testing.assert_array_equal(ps.lm_mean[2], ref)
    np.testing.assert_array_equal(ps.lm_sqrt[1], before["lm_sqrt"][2])
    np.testing.assert_array_equal(ps.extra["pose_sqrt"][1], ex_before[2])
    np.testing.assert_array_equal(before["lm_mean"][2], ref)  # the source is untouched too


def test_capacity_grows_geometrically_and_keeps_contents() -> None:
    ps = pc.make_particles(3, np.zeros(3), capacity=2)
    caps = []
    for j in range(9):
        pc.add_landmarks(ps, np.array([0, 1, 2]), np.full((3, 2), float(j)), np.tile(np.eye(2), (3, 1, 1)), np.full(3, j))
        caps.append(ps.capacity)
    assert caps == [2, 2, 4, 4, 8, 8, 8, 8, 16]
    np.testing.assert_array_equal(ps.lm_mean[1, :9, 0], np.arange(9))
    np.testing.assert_array_equal(ps.n_lm, 9)
    # repeated rows in one call get consecutive slots
    slots = pc.add_landmarks(ps, np.array([1, 0, 1]), np.zeros((3, 2)), np.zeros((3, 2, 2)))
    np.testing.assert_array_equal(slots, [9, 9, 10])
    np.testing.assert_array_equal(ps.n_lm, [10, 11, 9])
    np.testing.assert_array_equal(pc.find_slots(ps, np.array([4, 99])), [[4, -1], [4, -1], [4, -1]])


def test_delete_and_particle_map() -> None:
    ps = _filled(m=2, n_lm=3)
    pc.delete_landmarks(ps, np.array([0]), np.array([1]))
    ids, lms, covs = pc.particle_map(ps, 0)
    np.testing.assert_array_equal(ids, [10, 12])
    np.testing.assert_allclose(covs, np.tile(np.eye(2), (2, 1, 1)))
    assert pc.find_slots(ps, np.array([11]))[0, 0] == -1


def test_bounded_history_keeps_the_recent_path_of_the_unbounded_one() -> None:
    """history_max bounds memory: the paths are the unbounded ones' last rows, indices offset."""
    m, steps, hmax = 5, 57, 8
    full = pc.make_particles(m, np.zeros(3), history_capacity=2)
    part = pc.make_particles(m, np.zeros(3), history_capacity=2, history_max=hmax)
    rng = np.random.default_rng(4)
    for t in range(steps):
        step = rng.normal(size=(m, 3))
        for ps in (full, part):
            ps.poses = ps.poses + step
        if t % 4 == 1:
            idx = rng.integers(0, m, m)
            pc.resample(full, idx)
            pc.resample(part, idx)
        pc.record_history(full)
        pc.record_history(part)
        assert part.n_hist <= hmax and part.hist_poses.shape[0] <= hmax
        for i in range(m):
            p_full, i_full = pc.best_path(full, i)
            p_part, i_part = pc.best_path(part, i)
            n = part.n_hist
            assert part.hist_start + n == t + 1 and n >= min(t + 1, hmax // 2)
            np.testing.assert_array_equal(p_part, p_full[-n:])
            np.testing.assert_array_equal(i_part, i_full[-n:])
    with pytest.raises(ValueError, match="history_max"):
        pc.make_particles(m, np.zeros(3), history_max=1)


def test_ancestry_backtracks_without_copying_paths() -> None:
    m = 4
    ps = pc.make_particles(m, np.zeros(3), history_capacity=1)
    truth_paths = [[np.array([i, 0.0, 0.0])] for i in range(m)]  # explicit per-particle path copies
    rng = np.random.default_rng(2)
    for t in range(12):
        ps.poses[:, 0] += rng.normal(size=m)
        ps.poses[:, 1] = t
        if t % 3 == 2:
            idx = rng.integers(0, m, m)
            pc.resample(ps, idx)
            truth_paths = [[p.copy() for p in truth_paths[j]] for j in idx]
        pc.record_history(ps)
        for i in range(m):
            truth_paths[i].append(ps.poses[i].copy())
    assert ps.hist_poses.shape[0] == 16 and ps.hist_poses.shape[1] == m  # grew geometrically from 1
    for i in range(m):
        path, idx = pc.best_path(ps, i)
        np.testing.assert_allclose(path, np.array(truth_paths[i][1:]))
        np.testing.assert_array_equal(idx, np.arange(12))
    # resampling after the last record is honoured too
    pc.resample(ps, np.array([3, 3, 1, 0]))
    np.testing.assert_allclose(pc.best_path(ps, 0)[0], np.array(truth_paths[3][1:]))


def test_mean_pose_and_cov_across_pi() -> None:
    ps = pc.make_particles(200, np.zeros(3))
    rng = np.random.default_rng(4)
    ps.poses[:, 2] = pc.wrap(math.pi + rng.normal(0, 0.1, 200))
    ps.poses[:, :2] = rng.normal(0, 1, (200, 2))
    m = pc.mean_pose(ps)
    mean, cov = pc.pose_mean_cov(ps)
    assert abs(pc.wrap(m[2] - math.pi)) < 0.03 and abs(pc.wrap(mean[2] - m[2])) < 1e-12
    assert 0.005 < cov[2, 2] < 0.02  # ~0.1^2, not ~pi^2
    np.testing.assert_allclose(mean[:2], m[:2], atol=1e-12)


def test_sqrt_psd_singular() -> None:
    c = np.diag([1.0, 0.0, 4.0])
    s = pc.sqrt_psd(c)
    np.testing.assert_allclose(s @ s.T, c, atol=1e-12)
    with pytest.raises(ValueError):
        pc.sqrt_psd(-np.eye(3))


@pytest.mark.parametrize("sorted_idx", [True, False])
def test_in_place_resample_equals_the_gather(sorted_idx: bool) -> None:
    """Sorted indices are gathered in place (used slots only), others by fancy indexing: same values;
    the free slots stay free (ids -1, zeros) and the rows never share storage."""
    rng = np.random.default_rng(5)
    for trial in range(30):
        m = int(rng.integers(1, 40))
        ps = _filled(m=m, n_lm=3, seed=trial)
        pc.ensure_capacity(ps, 8)  # free slots beyond the used ones
        extra_rows = int(rng.integers(0, m))
        pc.add_landmarks(ps, rng.integers(0, m, extra_rows), rng.normal(size=(extra_rows, 2)),
                         np.tile(np.eye(2), (extra_rows, 1, 1)))  # fmt: skip
        idx = rng.integers(0, m, m)
        if sorted_idx:
            idx = np.sort(idx)
        names = ("poses", "lm_mean", "lm_sqrt", "lm_count", "lm_misses", "lm_ids", "n_lm", "pending_parent")
        ref = {k: getattr(ps, k)[idx].copy() for k in names}
        ref_extra = ps.extra["pose_sqrt"][idx].copy()
        pc.resample(ps, idx)
        for k, v in ref.items():
            np.testing.assert_array_equal(getattr(ps, k), v, err_msg=k)
        np.testing.assert_array_equal(ps.extra["pose_sqrt"], ref_extra)
        np.testing.assert_array_equal(ps.log_weights, np.full(m, -np.log(m)))
        for i in range(m):  # invariant: slots from n_lm on are free
            assert np.all(ps.lm_ids[i, ps.n_lm[i]:] == -1) and not np.any(ps.lm_mean[i, ps.n_lm[i]:])
        ps.lm_mean[0, 0] += 1.0  # rows are copies: the other copies of the same source keep their values
        np.testing.assert_array_equal(ps.lm_mean[1:], ref["lm_mean"][1:])


def test_sorted_in_range_guards_the_in_place_path() -> None:
    from estimators import _particle_kernels as pk

    assert pk.sorted_in_range(np.array([0, 0, 2]), 3)
    assert not pk.sorted_in_range(np.array([0, 2, 1]), 3)
    assert not pk.sorted_in_range(np.array([-1, 0, 1]), 3)  # negative: numpy's wrap-around, gather path
    assert not pk.sorted_in_range(np.array([0, 1, 3]), 3)
    assert not pk.sorted_in_range(np.array([0, 1]), 3)


def test_compiled_strata_indices_equal_the_numpy_formulation() -> None:
    """``stratified_indices`` / ``systematic_indices`` equal cumsum + searchsorted("right") on the same draws."""
    rng = np.random.default_rng(11)
    for trial in range(200):
        m = int(rng.integers(1, 300))
        w = rng.random(m) ** 4
        w[rng.random(m) < 0.3] = 0.0  # zero weights: repeated cumulative values (ties)
        if not w.any():
            w[0] = 1.0
        w /= w.sum()
        for method in ("stratified", "systematic"):
            seed = int(rng.integers(1 << 30))
            fn = pc.stratified_indices if method == "stratified" else pc.systematic_indices
            got = fn(w, np.random.default_rng(seed))
            r = np.random.default_rng(seed)
            u = (np.arange(m) + (r.random(m) if method == "stratified" else r.random())) / m
            c = np.cumsum(w)
            c /= c[-1]
            ref = np.minimum(np.searchsorted(c, u, side="right"), m - 1)
            np.testing.assert_array_equal(got, ref)
            assert got.dtype == np.int64 and np.all(np.diff(got) >= 0)
