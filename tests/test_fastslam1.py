"""FastSLAM 1.0 (Bailey's ``fastslam1_sim.m``): weight, landmark update, kernels vs numpy, scenario bounds."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.stats import multivariate_normal

from clients.simulator import SimConfig, simulate
from estimators import _fastslam_kernels as fk
from estimators import ekf
from estimators import particles as pc
from estimators.angles import wrap
from estimators.base import FilterConfig, make_estimator
from estimators.fastslam1 import FastSLAM1, FastSLAMOptions, landmark_update_numpy
from estimators.models import bicycle, observe
from estimators.runner import position_rmse, run_sequence

SR, SB = 0.1, np.radians(1.0)
SQRT_R = np.diag([SR, SB])

#: Bound on the median position RMSE over FILTER_SEEDS of the default two-loop scenario at M = 50.
#: Derivation (20 filter seeds 0..19 on simulator seed 0, this implementation): RMSE sorted
#: 1.47 2.19 2.35 2.93 3.05 3.06 3.13 3.42 3.60 4.24 4.36 4.56 4.66 5.05 5.20 5.75 5.96 7.00 7.96 13.54
#: (median 4.30 m). 1 of 20 runs exceeds 8 m, so a median of 5 runs exceeds 8 m with probability
#: P(Binomial(5, 0.05) >= 3) ~ 0.001. With the weights ignored (no weighting, no resampling) the
#: same 20 seeds give 8.50-11.40 m (median 9.59): every run is above the bound, so the median is too.
RMSE_BOUND_M = 8.0
FILTER_SEEDS = range(5)


def _config(m: int, **kw) -> FilterConfig:
    base = dict(
        motion_model="bicycle",
        motion_params={"wheelbase_m": 4.0},
        control_noise=np.array([0.3, np.radians(3.0)]),
        sigma_range_m=SR,
        sigma_bearing_rad=SB,
        particles=m,
    )
    base.update(kw)
    return FilterConfig(**base)


def test_options() -> None:
    assert FastSLAMOptions.from_options({}).backend == "numba"
    with pytest.raises(ValueError):
        FastSLAMOptions.from_options({"backend": "cuda"})
    with pytest.raises(ValueError):
        FastSLAMOptions.from_options({"pose_jitter": 0.0})
    with pytest.raises(ValueError):
        make_estimator("fastslam1", _config(4), np.random.default_rng(0)).predict(np.zeros(3), 0.1)


@pytest.mark.parametrize("backend", ["numba", "numpy"])
def test_predict_samples_each_particle_control(backend: str) -> None:
    """Each particle moves with u + S_Q n_i (its own draw from the injected Generator)."""
    cfg = _config(5000, options={"backend": backend})
    est = FastSLAM1(cfg, np.random.default_rng(0))
    u = np.array([3.0, 0.1])
    est.predict(u, 0.5)
    n = np.random.default_rng(0).standard_normal((5000, 2))
    expect = bicycle(np.zeros(3), u + cfg.control_noise * n, 0.5, {"wheelbase_m": 4.0})
    np.testing.assert_allclose(est.ps.poses, expect, atol=1e-12)


@pytest.mark.parametrize("backend", ["numba", "numpy"])
def test_weight_and_landmark_update_are_bailey_s(backend: str) -> None:
    """Weight N(z - zhat; 0, H_m P_m H_m^T + R) before the update, then the Kalman update of the landmark."""
    rng = np.random.default_rng(1)
    m = 6
    poses = rng.normal(size=(m, 3))
    poses[0, 2] = np.pi - 1e-3
    lm = poses[:, :2] + rng.normal(size=(m, 2)) * 10
    a = rng.normal(size=(m, 2, 2)) * 0.3
    lsq = np.linalg.cholesky(a @ np.swapaxes(a, -1, -2) + 0.01 * np.eye(2))
    lm_mean, lm_sqrt = lm[:, None].copy(), lsq[:, None].copy()
    count, miss = np.ones((m, 1), np.int64), np.full((m, 1), 3, np.int64)
    z = observe(poses[0], lm[0]).reshape(1, 2) + [0.1, 0.01]
    slots = np.zeros((m, 1), np.int64)
    slots[3] = -1  # not a known landmark for this particle: skipped
    lw = np.zeros(m)
    if backend == "numba":
        nis = np.empty((m, 1))
        fk.landmark_update_epoch(poses, lw, lm_mean, lm_sqrt, count, miss, slots, z, SR, SB, nis)
    else:
        nis = landmark_update_numpy(poses, lw, lm_mean, lm_sqrt, count, miss, slots, z, SQRT_R)
    for i in range(m):
        if i == 3:
            assert lw[i] == 0.0 and np.isnan(nis[i, 0]) and count[i, 0] == 1 and miss[i, 0] == 3
            np.testing.assert_array_equal(lm_mean[i, 0], lm[i])
            continue
        zhat, _, hm = ekf.observation_jacobians(poses[i], lm[i])
        v = z[0] - zhat
        v[1] = wrap(v[1])
        p = lsq[i] @ lsq[i].T
        s = hm @ p @ hm.T + SQRT_R @ SQRT_R.T
        np.testing.assert_allclose(lw[i], multivariate_normal(np.zeros(2), s).logpdf(v), rtol=1e-10)
        np.testing.assert_allclose(nis[i, 0], v @ np.linalg.solve(s, v), rtol=1e-10)
        k = np.linalg.solve(s, hm @ p).T
        np.testing.assert_allclose(lm_mean[i, 0], lm[i] + k @ v, atol=1e-10)
        np.testing.assert_allclose(lm_sqrt[i, 0] @ lm_sqrt[i, 0].T, p - k @ s @ k.T, rtol=1e-8, atol=1e-14)
        assert lm_sqrt[i, 0, 0, 1] == 0.0 and count[i, 0] == 2 and miss[i, 0] == 0


def test_new_landmark_kernel_matches_inverse_model() -> None:
    poses = np.array([[1.0, -2.0, 0.4], [0.0, 0.0, np.pi - 0.01], [5.0, 5.0, -3.0]])
    z = np.array([[10.0, 0.3], [5.0, 0.02], [29.0, -1.5]])
    means, sq = fk.new_landmarks(poses, np.array([0, 1, 2, 1]), np.array([0, 1, 2, 0]), z, SR, SB)
    ref_m, ref_s = ekf.new_landmark_sqrt(poses[[0, 1, 2, 1]], z[[0, 1, 2, 0]], SQRT_R)
    np.testing.assert_allclose(means, ref_m, atol=1e-12)
    np.testing.assert_allclose(sq, ref_s, atol=1e-12)


def test_resampling_considered_at_every_epoch() -> None:
    est = make_estimator("fastslam1", _config(8), np.random.default_rng(1))
    est.ps.log_weights[:] = np.log(np.r_[0.93, np.full(7, 0.01)])
    est.update(np.zeros((0, 2)), np.zeros(0, np.int64))  # an epoch without observations still resamples
    assert len(np.unique(est.ps.hist_parent[est.ps.n_hist - 1])) < 8
    np.testing.assert_allclose(pc.weights(est.ps), 1 / 8)


def test_weights_prefer_the_particle_consistent_with_its_map() -> None:
    est = make_estimator("fastslam1", _config(2, resample_threshold=0.0), np.random.default_rng(0))
    lm = np.array([10.0, 4.0])
    pc.add_landmarks(est.ps, np.array([0, 1]), np.array([lm, lm + [0.0, 1.0]]), np.tile(np.eye(2) * 0.05, (2, 1, 1)), np.array([7, 7]))
    est.update(observe(np.zeros(3), lm).reshape(1, 2), np.array([7]))
    assert pc.weights(est.ps)[0] > 1.0 - 1e-6


def _run_prefix(est, seq, n_controls: int):
    eci = seq.epoch_control_index()
    dts = seq.dts()
    e = 0
    for i in range(n_controls):
        est.predict(seq.controls[i], dts[i])
        while e < seq.n_epochs and eci[e] == i + 1:
            est.update(*seq.epoch(e))
            e += 1
    return est


@pytest.mark.parametrize("ids", [True, False])
def test_backends_agree_on_a_short_run(ids: bool) -> None:
    """Compiled kernels and the numpy reference: same random numbers, same run (known and unknown association)."""
    _, seq = simulate(SimConfig(seed=3, loops=1, ids=ids))
    out = []
    for backend in ("numba", "numpy"):
        cfg = FilterConfig.from_sequence(seq, particles=16, options={"backend": backend})
        out.append(_run_prefix(FastSLAM1(cfg, np.random.default_rng(5)), seq, 1800 if ids else 900))
    a, b = out
    assert a.ps.max_landmarks > 3
    np.testing.assert_allclose(a.ps.poses, b.ps.poses, atol=1e-8)
    np.testing.assert_allclose(a.ps.log_weights, b.ps.log_weights, atol=1e-7)
    np.testing.assert_array_equal(a.ps.lm_ids, b.ps.lm_ids)
    np.testing.assert_allclose(a.ps.lm_mean, b.ps.lm_mean, atol=1e-8)
    np.testing.assert_allclose(a.ps.lm_sqrt, b.ps.lm_sqrt, atol=1e-9)
    np.testing.assert_allclose(a.estimate().path, b.estimate().path, atol=1e-8)


def _median_rmse(seq, m: int, seeds=FILTER_SEEDS) -> tuple[float, list]:
    rmses, finals = [], []
    for s in seeds:
        cfg = FilterConfig.from_sequence(seq, particles=m)
        res = run_sequence(make_estimator("fastslam1", cfg, np.random.default_rng(s)), seq, warmup=False)
        rmses.append(position_rmse(res.mean_poses, seq)[0])
        finals.append(res.final)
    return float(np.median(rmses)), finals


def test_rmse_default_scenario(two_loop) -> None:
    """Median over 5 filter seeds of the two-loop default scenario at M = 50 below RMSE_BOUND_M (see its derivation)."""
    _, seq = two_loop
    med, finals = _median_rmse(seq, 50)
    assert med < RMSE_BOUND_M, med
    assert all(len(f.landmark_ids) == len(np.unique(seq.obs_ids)) for f in finals)
    assert all(f.path.shape == (seq.n_epochs, 3) for f in finals)


def test_unknown_association_one_loop() -> None:
    """Ids hidden: per-particle ML association.

    Bound: 1.5 x the known-ids median on this loop (4.00 m over filter seeds 0..19, M = 50) = 6 m,
    on the median of filter seeds 0..3. Measured (seeds 0..7): ids hidden 4.12 4.46 2.53 9.10 3.31
    2.45 3.29 5.00 (median 3.72; seeds 0..3: 4.29) vs known ids 3.37 4.69 4.97 3.68 3.30 4.13 4.62
    4.09 (median 4.11). Also the map: exactly one estimate per landmark seen, no duplicates.
    """
    _, seq = simulate(SimConfig(seed=0, loops=1, ids=False))
    _, known = simulate(SimConfig(seed=0, loops=1))
    seen = np.unique(known.obs_ids)
    med, finals = _median_rmse(seq, 50, seeds=range(4))
    assert med < 6.0, med
    true = seq.true_landmarks[np.searchsorted(seq.true_landmark_ids, seen)]
    for f in finals[:2]:
        assert len(f.landmark_ids) == len(seen)
        d = np.linalg.norm(f.landmarks[:, None, :] - true[None, :, :], axis=-1)
        assert len(np.unique(d.argmin(axis=1))) == len(seen)


def test_wraparound_360_sensor(one_loop) -> None:
    """A 360 degree sensor (bearings near +-pi), vehicle crossing heading +-pi.

    Measured (filter seeds 0..7, M = 50): 1.76 1.28 1.72 3.40 0.93 1.17 2.74 2.80 m (median 1.74);
    same 6 m bound as above on the median of seeds 0..2.
    """
    _, base = one_loop
    assert np.any(np.abs(np.diff(base.truth_poses[:, 2])) > np.pi)
    _, seq = simulate(SimConfig(seed=0, loops=1, fov_rad=2 * np.pi))
    assert np.any(np.abs(np.abs(wrap(seq.obs_z[:, 1])) - np.pi) < 0.05)
    med, _ = _median_rmse(seq, 50, seeds=range(3))
    assert med < 6.0, med


def test_particle_state_is_not_aliased_after_resampling() -> None:
    est = make_estimator("fastslam1", _config(8), np.random.default_rng(0))
    est.update(observe(np.zeros(3), np.array([[10.0, 1.0]])), np.array([0]))
    est.ps.log_weights[:] = np.log(np.r_[0.93, np.full(7, 0.01)])
    est.update(np.zeros((0, 2)), np.zeros(0, np.int64))
    before = est.ps.lm_mean[1, 0].copy()
    est.ps.lm_mean[0, 0, 0] += 5.0
    np.testing.assert_array_equal(est.ps.lm_mean[1, 0], before)
