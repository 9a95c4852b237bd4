"""The compiled weight bookkeeping of estimators.particles (``_particle_kernels``) against the numpy
expressions it replaced: normalise, weights and N_eff, maybe_resample's indices and gather, the path
row, best_path's walk (docs/equivariant.md, "The epoch update, lean by design")."""

from __future__ import annotations

import copy

import numpy as np
import pytest

from estimators import _particle_kernels as pk
from estimators import particles as pc


def _filled(m: int, seed: int, capacity: int = 4) -> pc.ParticleSet:
    rng = np.random.default_rng(seed)
    ps = pc.make_particles(m, np.zeros(3), capacity=capacity, extra={"pose_sqrt": rng.normal(size=(m, 3, 3))})
    ps.poses[:] = rng.normal(size=(m, 3))
    for j in range(3):
        rows = np.flatnonzero(rng.random(m) < 0.7)
        pc.add_landmarks(ps, rows, rng.normal(size=(rows.size, 2)), np.tile(np.eye(2), (rows.size, 1, 1)),
                         np.full(rows.size, 10 + j))  # fmt: skip
    ps.log_weights[:] = rng.normal(scale=3.0, size=m)
    return ps


def _old_best_path(ps: pc.ParticleSet, i: int) -> np.ndarray:
    """best_path's Python loop before it was compiled (the reference)."""
    h = ps.n_hist
    path = np.empty((h, 3))
    j = int(ps.pending_parent[i])
    for t in range(h - 1, -1, -1):
        path[t] = ps.hist_poses[t, j]
        j = int(ps.hist_parent[t, j])
    return path


def test_normalise_equals_logsumexp_to_rounding() -> None:
    rng = np.random.default_rng(0)
    for m in (1, 2, 7, 100, 1000):
        lw = rng.normal(scale=50.0, size=m)
        lw[rng.random(m) < 0.1] = -np.inf  # zero weights stay zero
        if np.all(np.isneginf(lw)):
            lw[0] = 0.0
        ref = lw - (np.max(lw) + np.log(np.sum(np.exp(lw - np.max(lw)))))
        got = lw.copy()
        assert pk.normalise_finite(got)
        np.testing.assert_allclose(got, ref, rtol=1e-13, atol=1e-12)
        assert np.array_equal(np.isneginf(got), np.isneginf(ref))


@pytest.mark.parametrize("bad", [np.nan, np.inf])
def test_normalise_leaves_nan_and_inf_to_the_careful_path(bad: float) -> None:
    lw = np.array([0.0, bad, -1.0])
    before = lw.copy()
    assert not pk.normalise_finite(lw)
    np.testing.assert_array_equal(lw, before)  # untouched
    ps = pc.make_particles(3, np.zeros(3))
    ps.log_weights[:] = before
    pc.normalise(ps)  # NaN / +inf count as zero weight
    assert ps.log_weights[1] == -np.inf
    np.testing.assert_allclose(np.exp(ps.log_weights).sum(), 1.0, rtol=1e-14)
    allneg = np.full(4, -np.inf)
    assert not pk.normalise_finite(allneg)


def test_weights_neff_equal_the_numpy_weights() -> None:
    rng = np.random.default_rng(1)
    for m in (1, 3, 100, 1000):
        ps = pc.make_particles(m, np.zeros(3))
        ps.log_weights[:] = rng.normal(scale=5.0, size=m)
        w = np.empty(m)
        neff = pk.weights_neff(ps.log_weights, w)
        np.testing.assert_allclose(w, pc.weights(ps), rtol=1e-13, atol=1e-300)
        assert neff == pytest.approx(pc.n_eff(ps), rel=1e-13)


@pytest.mark.parametrize("method", ["stratified", "systematic"])
def test_maybe_resample_equals_indices_then_resample(method: str) -> None:
    """The fused compiled path gives exactly the particles of the resampler's indices gathered by
    ``resample`` (same random numbers drawn), over many sizes and weights."""
    rng = np.random.default_rng(2)
    for trial in range(40):
        m = int(rng.integers(1, 60))
        ps = _filled(m, seed=trial)
        pc.normalise(ps)
        ref = copy.deepcopy(ps)
        did = pc.maybe_resample(ps, np.random.default_rng(trial), 1.0, method)
        r_rng = np.random.default_rng(trial)
        w = pc.weights(ref)
        if 1.0 / float(np.dot(w, w)) >= m:  # uniform weights: neither resamples
            assert not did
            continue
        assert did
        idx = pc.stratified_indices(w, r_rng) if method == "stratified" else pc.systematic_indices(w, r_rng)
        pc.resample(ref, idx)
        for k in ("poses", "lm_mean", "lm_sqrt", "lm_count", "lm_misses", "lm_ids", "n_lm", "pending_parent",
                  "log_weights"):  # fmt: skip
            np.testing.assert_array_equal(getattr(ps, k), getattr(ref, k), err_msg=k)
        np.testing.assert_array_equal(ps.extra["pose_sqrt"], ref.extra["pose_sqrt"])


def test_maybe_resample_with_two_extras_takes_the_general_path() -> None:
    m = 20
    ps = _filled(m, seed=3)
    ps.extra["cov"] = np.random.default_rng(4).normal(size=(m, 3, 3))
    pc.normalise(ps)
    ref = copy.deepcopy(ps)
    assert pc.maybe_resample(ps, np.random.default_rng(9), 1.0)
    pc.resample(ref, pc.stratified_indices(pc.weights(ref), np.random.default_rng(9)))
    for k in ("pose_sqrt", "cov"):
        np.testing.assert_array_equal(ps.extra[k], ref.extra[k])
    np.testing.assert_array_equal(ps.poses, ref.poses)


def test_history_and_best_path_equal_the_python_loop_on_resampled_particles() -> None:
    """record_history's compiled row and best_path's compiled walk against the old Python loop, over a
    history with many resamplings (sorted and unsorted indices), the growth of the history, and a
    bounded history that dropped rows."""
    for hist_max in (0, 8):
        rng = np.random.default_rng(10 + hist_max)
        m = 17
        ps = pc.make_particles(m, np.zeros(3), extra={"pose_sqrt": np.zeros((m, 3, 3))}, history_capacity=2,
                               history_max=hist_max)  # fmt: skip
        parents_ref: list[np.ndarray] = []
        for t in range(40):
            ps.poses[:] = rng.normal(size=(m, 3)) + t
            if t % 3 == 1:
                pc.resample(ps, np.sort(rng.integers(0, m, m)))
            elif t % 3 == 2:
                pc.resample(ps, rng.integers(0, m, m))
            pending = ps.pending_parent.copy()
            pc.record_history(ps)
            parents_ref.append(pending)
            np.testing.assert_array_equal(ps.hist_parent[ps.n_hist - 1], pending)
            np.testing.assert_array_equal(ps.hist_poses[ps.n_hist - 1], ps.poses)
            np.testing.assert_array_equal(ps.pending_parent, np.arange(m))
            ps.log_weights[:] = rng.normal(size=m)
            for i in range(m):
                path, idx = pc.best_path(ps, i)
                np.testing.assert_array_equal(path, _old_best_path(ps, i))
                np.testing.assert_array_equal(idx, np.arange(ps.hist_start, ps.hist_start + ps.n_hist))
            assert np.array_equal(pc.best_path(ps)[0], _old_best_path(ps, pc.best_index(ps)))
        assert (ps.hist_start > 0) == (hist_max > 0)
        assert ps.n_hist > 0
    empty = pc.make_particles(3, np.zeros(3))
    assert pc.best_path(empty, 1)[0].shape == (0, 3)
