"""FastSLAM 2.0 (Bailey's ``fastslam2_sim.m``): proposal vs closed forms, weight, kernels vs numpy, scenario bounds."""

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
from estimators.fastslam2 import FastSLAM2, fs2_proposal_numpy
from estimators.models import observe
from estimators.runner import position_rmse, run_sequence

SR, SB = 0.1, np.radians(1.0)
SQRT_R = np.diag([SR, SB])

#: Bound on the median position RMSE over FILTER_SEEDS of the default two-loop scenario at M = 50.
#: Derivation (20 filter seeds 0..19 on simulator seed 0, this implementation): RMSE sorted
#: 1.82 2.25 2.64 2.83 3.15 3.23 3.35 3.82 3.87 3.96 4.01 4.20 4.40 4.85 6.21 6.51 7.28 8.70 9.39 10.01
#: (median 3.98 m). 2 of 20 runs exceed 9 m, so a median of 5 runs exceeds 9 m with probability
#: P(Binomial(5, 0.1) >= 3) ~ 0.009. Broken variants measured on the same seeds: proposal
#: refinement *and* weights disabled, 10.9-11.8 m (median 11.5) -> fails. Ignoring only the weights
#: (3.3-5.1 m, median 4.2) or only the proposal (median 5.3 m) does *not* raise the RMSE on this
#: scenario (the proposal alone, or the weights alone, keep each particle consistent with its map),
#: so those breakages are caught by the unit tests below (weight = likelihood * prior / proposal at
#: the sample; proposal = EKF posterior), not by this bound.
RMSE_BOUND_M = 9.0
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


def _one_particle_state(pose, p0, lms, lsq):
    m = 4
    poses = np.tile(pose, (m, 1))
    cov = np.tile(p0, (m, 1, 1))
    lm_mean = np.tile(np.asarray(lms, float), (m, 1, 1))
    lm_sqrt = np.tile(np.asarray(lsq, float), (m, 1, 1, 1))
    return poses, cov, lm_mean, lm_sqrt


def _proposal(backend, poses, cov, lm_mean, lm_sqrt, slots, z, noise, jitter=1e-12):
    lw = np.zeros(poses.shape[0])
    if backend == "numba":
        fk.fs2_proposal(poses, cov, lw, lm_mean, lm_sqrt, slots, z, SR, SB, jitter, noise, np.empty(poses.shape[0], bool))
    else:
        fs2_proposal_numpy(poses, cov, lw, lm_mean, lm_sqrt, slots, z, SQRT_R, jitter, noise)
    return lw


def _recover(poses):
    """Mean and covariance of the proposal from samples with noise rows 0, e1, e2, e3."""
    x = poses[0]
    cols = poses[1:] - x
    cols[:, 2] = wrap(cols[:, 2])
    s = cols.T  # column j = S_P e_j
    return x, s @ s.T


@pytest.mark.parametrize("backend", ["numba", "numpy"])
def test_single_landmark_proposal_equals_ekf_posterior(backend: str) -> None:
    """One known landmark: the proposal is the EKF update of N(x0, P0) with S = H_m P_m H_m^T + R."""
    pose = np.array([1.0, 2.0, np.pi - 0.01])  # heading at the wrap
    a = np.array([[0.2, 0.0, 0.0], [0.05, 0.15, 0.0], [0.01, -0.02, 0.03]])
    p0 = a @ a.T
    lm = np.array([[-8.0, 6.0]])
    lsq = np.array([[[0.3, 0.0], [0.1, 0.2]]])
    poses, cov, lm_mean, lm_sqrt = _one_particle_state(pose, p0, lm, lsq)
    z = observe(pose, lm[0]).reshape(1, 2) + [0.25, -0.03]
    noise = np.vstack([np.zeros(3), np.eye(3)])
    lw = _proposal(backend, poses, cov, lm_mean, lm_sqrt, np.zeros((4, 1), np.int64), z, noise, jitter=1e-14)
    x, p = _recover(poses)
    zhat, hv, hm = ekf.observation_jacobians(pose, lm[0])
    sf = hm @ lsq[0] @ lsq[0].T @ hm.T + SQRT_R @ SQRT_R.T
    t = hv @ p0 @ hv.T + sf
    k = np.linalg.solve(t, hv @ p0).T
    v = z[0] - zhat
    v[1] = wrap(v[1])
    x_ekf = pose + k @ v
    p_ekf = p0 - k @ t @ k.T
    np.testing.assert_allclose(wrap(x - x_ekf), 0.0, atol=1e-10)
    np.testing.assert_allclose(p, p_ekf, rtol=1e-7, atol=1e-12)
    assert np.all(cov == 0.0)  # covariance reset after sampling
    # Weight at the sample x (n = 0): likelihood(z | x) * prior(x) / proposal(x).
    zx, _, hmx = ekf.observation_jacobians(x, lm[0])
    vx = z[0] - zx
    vx[1] = wrap(vx[1])
    sx = hmx @ lsq[0] @ lsq[0].T @ hmx.T + SQRT_R @ SQRT_R.T
    d0 = x - pose
    d0[2] = wrap(d0[2])
    ref = (
        multivariate_normal(np.zeros(2), sx).logpdf(vx)
        + multivariate_normal(np.zeros(3), p0 + 1e-14 * np.eye(3)).logpdf(d0)
        - multivariate_normal(np.zeros(3), p_ekf).logpdf(np.zeros(3))
    )
    np.testing.assert_allclose(lw[0], ref, rtol=1e-7)


@pytest.mark.parametrize("backend", ["numba", "numpy"])
def test_sequential_proposal_matches_bailey_information_form(backend: str) -> None:
    """Two landmarks: Bailey's ``P = (H_v^T S^-1 H_v + P^-1)^-1``, ``x += P H_v^T S^-1 v``, re-linearised in turn."""
    pose = np.array([0.5, -1.0, 0.4])
    p0 = np.diag([0.3, 0.2, 0.05]) ** 2
    lms = np.array([[12.0, 3.0], [5.0, 14.0]])
    lsq = np.array([[[0.2, 0.0], [0.05, 0.1]], [[0.1, 0.0], [0.0, 0.1]]])
    poses, cov, lm_mean, lm_sqrt = _one_particle_state(pose, p0, lms, lsq)
    z = observe(pose, lms) + [[0.3, 0.02], [-0.2, -0.01]]
    lw = _proposal(backend, poses, cov, lm_mean, lm_sqrt, np.tile([0, 1], (4, 1)), z, np.vstack([np.zeros(3), np.eye(3)]), jitter=1e-14)
    x_got, p_got = _recover(poses)
    x, p = pose.copy(), p0.copy()
    for j in range(2):
        zhat, hv, hm = ekf.observation_jacobians(x, lms[j])
        sf = hm @ lsq[j] @ lsq[j].T @ hm.T + SQRT_R @ SQRT_R.T
        sfi = np.linalg.solve(sf, np.eye(2))
        p = np.linalg.solve(hv.T @ sfi @ hv + np.linalg.solve(p, np.eye(3)), np.eye(3))
        v = z[j] - zhat
        v[1] = wrap(v[1])
        x = x + p @ hv.T @ sfi @ v
    np.testing.assert_allclose(x_got, x, atol=1e-9)
    np.testing.assert_allclose(p_got, p, rtol=1e-6, atol=1e-12)
    assert np.all(np.isfinite(lw))


def test_weight_averages_to_the_marginal_likelihood() -> None:
    """E_q[like * prior / proposal] = p(z | x0) = N(z; h(x0), H_v P0 H_v^T + S) in the near-linear case."""
    rng = np.random.default_rng(0)
    m = 20000
    pose = np.array([1.0, 2.0, 0.3])
    a = rng.normal(size=(3, 3)) * 0.05
    p0 = a @ a.T
    lm = np.array([10.0, 5.0])
    lsq = np.array([[0.3, 0.0], [0.1, 0.2]])
    poses, cov = np.tile(pose, (m, 1)), np.tile(p0, (m, 1, 1))
    lm_mean, lm_sqrt = np.tile(lm, (m, 1, 1)), np.tile(lsq, (m, 1, 1, 1))
    z = (observe(pose, lm) + [0.2, 0.02]).reshape(1, 2)
    lw = _proposal("numba", poses, cov, lm_mean, lm_sqrt, np.zeros((m, 1), np.int64), z, rng.standard_normal((m, 3)))
    zhat, hv, hm = ekf.observation_jacobians(pose, lm)
    s = hv @ p0 @ hv.T + hm @ lsq @ lsq.T @ hm.T + SQRT_R @ SQRT_R.T
    marginal = multivariate_normal(zhat, s).logpdf(z[0])
    assert abs(pc.logsumexp(lw) - np.log(m) - marginal) < 5e-3
    assert lw.std() < 0.02  # nearly sample-independent, as the identity requires


def test_weights_prefer_the_particle_consistent_with_its_map() -> None:
    est = make_estimator("fastslam2", _config(2, resample_threshold=0.0), np.random.default_rng(0))
    lm = np.array([10.0, 4.0])
    z = observe(np.zeros(3), lm).reshape(1, 2)
    sq = np.tile(np.eye(2) * 0.05, (2, 1, 1))
    pc.add_landmarks(est.ps, np.array([0, 1]), np.array([lm, lm + [0.0, 1.0]]), sq, np.array([7, 7]))
    for _ in range(9):
        est.predict(np.array([0.5, 0.0]), 0.025)
    est.update(z, np.array([7]))
    # Particle 0's map explains z; particle 1's landmark is 1 m off across the line of sight, far
    # outside the predicted pose spread: its weight is smaller by many orders of magnitude.
    w = pc.weights(est.ps)
    assert w[0] > 1.0 - 1e-6, w
    # With resampling on, the inconsistent particle is dropped.
    est2 = make_estimator("fastslam2", _config(2), np.random.default_rng(0))
    pc.add_landmarks(est2.ps, np.array([0, 1]), np.array([lm, lm + [0.0, 1.0]]), sq, np.array([7, 7]))
    est2.update(z, np.array([7]))
    np.testing.assert_array_equal(est2.ps.hist_parent[est2.ps.n_hist - 1], [0, 0])


def test_predict_kernel_matches_numpy() -> None:
    rng = np.random.default_rng(3)
    for model, params, u in [
        ("bicycle", {"wheelbase_m": 4.0}, np.array([3.0, 0.2])),
        ("unicycle", {}, np.array([1.0, 0.3])),
        ("odometry", {}, np.array([0.1, 0.02, 0.01])),
    ]:
        k = u.size
        cfgs = [
            FilterConfig(
                motion_model=model, motion_params=params, control_noise=np.full(k, 0.1), sigma_range_m=SR,
                sigma_bearing_rad=SB, particles=6, options={"backend": b, "predict_noise": True},
            )
            for b in ("numba", "numpy")
        ]
        ests = [FastSLAM2(c, np.random.default_rng(1)) for c in cfgs]
        poses = rng.normal(size=(6, 3))
        poses[:, 2] = wrap(poses[:, 2] * 3)
        a = rng.normal(size=(6, 3, 3)) * 0.1
        for e in ests:
            e.ps.poses[:] = poses
            e.ps.extra["cov"][:] = a @ np.swapaxes(a, -1, -2)
            for _ in range(3):
                e.predict(u, 0.05)
        np.testing.assert_allclose(ests[0].ps.poses, ests[1].ps.poses, atol=1e-12)
        np.testing.assert_allclose(ests[0].ps.extra["cov"], ests[1].ps.extra["cov"], atol=1e-12)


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
        out.append(_run_prefix(FastSLAM2(cfg, np.random.default_rng(5)), seq, 1800 if ids else 900))
    a, b = out
    assert a.ps.max_landmarks > 3
    np.testing.assert_allclose(a.ps.poses, b.ps.poses, atol=1e-8)
    np.testing.assert_allclose(a.ps.log_weights, b.ps.log_weights, atol=1e-7)
    np.testing.assert_array_equal(a.ps.lm_ids, b.ps.lm_ids)
    np.testing.assert_allclose(a.ps.lm_mean, b.ps.lm_mean, atol=1e-8)
    np.testing.assert_allclose(a.ps.lm_sqrt, b.ps.lm_sqrt, atol=1e-9)
    ea, eb = a.estimate(), b.estimate()
    np.testing.assert_allclose(ea.path, eb.path, atol=1e-8)


def test_new_landmarks_only_samples_from_the_prediction_and_keeps_weights() -> None:
    est = make_estimator("fastslam2", _config(8), np.random.default_rng(1))
    for _ in range(9):
        est.predict(np.array([3.0, 0.1]), 0.025)
    before = est.ps.poses.copy()
    assert np.all(est.ps.extra["cov"][:, 0, 0] > 0)
    est.update(np.array([[10.0, 0.2]]), np.array([4]))
    assert np.all(est.ps.extra["cov"] == 0.0)
    assert np.all(np.abs(est.ps.poses - before).max(axis=1) > 0)  # sampled
    np.testing.assert_allclose(pc.weights(est.ps), 1 / 8)  # weight unchanged
    assert np.all(est.ps.n_lm == 1)


def test_resampling_only_at_epochs_with_known_landmarks() -> None:
    est = make_estimator("fastslam2", _config(8), np.random.default_rng(1))
    est.ps.log_weights[:] = np.log(np.r_[0.93, np.full(7, 0.01)])
    est.update(np.zeros((0, 2)), np.zeros(0, np.int64))  # no observation: weights untouched
    assert est.ps.log_weights[0] > np.log(0.9)
    est.update(np.array([[10.0, 0.2]]), np.array([4]))  # only a new landmark: no resampling
    assert est.ps.log_weights[0] > np.log(0.9)
    est.predict(np.array([3.0, 0.0]), 0.025)
    est.update(np.array([[10.0, 0.2]]), np.array([4]))  # known: resampled (N_eff ~ 1.2 < 6)
    assert len(np.unique(est.ps.hist_parent[est.ps.n_hist - 1])) < 8


def _median_rmse(seq, m: int, seeds=FILTER_SEEDS) -> tuple[float, list]:
    rmses, finals = [], []
    for s in seeds:
        cfg = FilterConfig.from_sequence(seq, particles=m)
        res = run_sequence(make_estimator("fastslam2", cfg, np.random.default_rng(s)), seq, warmup=False)
        rmses.append(position_rmse(res.mean_poses, seq)[0])
        finals.append(res.final)
    return float(np.median(rmses)), finals


def test_rmse_default_scenario(two_loop) -> None:
    """Median over 5 filter seeds of the two-loop default scenario at M = 50 below RMSE_BOUND_M (see its derivation)."""
    _, seq = two_loop
    med, finals = _median_rmse(seq, 50)
    assert med < RMSE_BOUND_M, med
    assert all(len(f.landmark_ids) == len(np.unique(seq.obs_ids)) for f in finals)


def test_unknown_association_one_loop() -> None:
    """Ids hidden: per-particle ML association gated with the predicted pose covariance.

    Bound: 1.5 x the known-ids median on this loop (4.02 m over filter seeds 0..19, M = 50) = 6 m,
    on the median of filter seeds 0..3. Measured (seeds 0..7): ids hidden 3.68 5.00 3.66 10.67 4.66
    2.00 4.79 6.67 (median 4.72; seeds 0..3: 4.34) vs known ids 3.42 1.99 2.88 4.24 3.97 2.64 2.71
    4.05 (median 3.15). Also the map: exactly one estimate per landmark seen, no duplicates.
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
    """A 360 degree sensor sees landmarks at bearings near +-pi; the vehicle drives across heading +-pi.

    Measured (filter seeds 0..7, M = 50): 2.89 1.30 2.37 1.46 1.98 2.37 2.12 2.29 m (more landmarks
    in view than the 180 degree default, median 2.2 m); same 6 m bound as above.
    """
    _, base = one_loop
    assert np.any(np.abs(np.diff(base.truth_poses[:, 2])) > np.pi)
    _, seq = simulate(SimConfig(seed=0, loops=1, fov_rad=2 * np.pi))
    assert np.any(np.abs(np.abs(wrap(seq.obs_z[:, 1])) - np.pi) < 0.05)
    med, _ = _median_rmse(seq, 50, seeds=range(3))
    assert med < 6.0, med


def test_proposal_beats_fastslam1_against_a_known_map() -> None:
    """The observation-driven proposal: with the map given (landmarks pre-loaded, tight) and M = 1,
    FastSLAM 2.0 tracks the truth (measured 0.28 m RMSE) while FastSLAM 1.0, whose proposal is the
    motion model, drifts (8.8 m); a proposal that ignores the observations fails the 1 m bound."""
    _, seq = simulate(SimConfig(seed=0, loops=1))
    n = len(seq.true_landmarks)
    out = {}
    for name in ("fastslam2", "fastslam1"):
        cfg = FilterConfig.from_sequence(seq, particles=1)
        est = make_estimator(name, cfg, np.random.default_rng(2))
        pc.add_landmarks(est.ps, np.zeros(n, np.int64), seq.true_landmarks, np.tile(np.eye(2) * 1e-3, (n, 1, 1)), seq.true_landmark_ids)
        res = run_sequence(est, seq, warmup=False)
        out[name] = position_rmse(res.mean_poses, seq)[0]
    assert out["fastslam2"] < 1.0, out
    assert out["fastslam2"] < 0.25 * out["fastslam1"], out
