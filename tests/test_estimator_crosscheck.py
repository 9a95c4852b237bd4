"""Independent cross-check of the four estimators' per-step math on identical inputs.

One particle state (pose, zero pose covariance, known landmarks with covariances), one control
held for 9 steps (the test bed's 0.225 s between epochs) and one epoch of observations go through
SOFastSLAM (DD2), FastSLAM 2.0 (EKF), UFastSLAM (UT) and FastSLAM 1.0, both backends, through the
public ``predict`` / ``update`` interface (see ``tests/_crosscheck.py`` for how the proposal
mean/covariance and the raw weight are read off the particles). References are brute force:

- pose prior: 400,000 Monte Carlo paths of the 9 noisy control steps;
- pose posterior and marginal likelihood ``p(z)``: those paths importance-weighted by
  ``N(z; h(x, m), R)`` with ``m`` drawn from the landmark's Gaussian (unbiased for ``p(z)``);
- landmark posterior given an exact pose: prior samples weighted by the likelihood;
- new landmark: the closed-form mean/covariance of ``g^-1(x, z + v)``, ``v ~ N(0, R)``.

Distances of means are Mahalanobis distances in units of the reference standard deviation
("sd"); covariances are compared by the eigenvalues of ``P_ref^-1 P`` (1 = exact).

What the numbers say (all tolerances below are a few times what was measured):

- At the test bed's noise (0.3 m/s, 3 deg; 0.1 m, 1 deg) the step is nearly linear: DD2, UT and
  EKF proposals agree to ~1 mm, with the brute-force posterior to < 0.05 sd; all weights are the
  marginal likelihood within 1.5 %. FastSLAM 2.0's proposal cannot differ much from FastSLAM 1.0's
  motion-model proposal here either: the pose spread accumulated over 9 steps moves the predicted
  measurement by (0.02 m, 0.2 deg), a fifth of the measurement noise, so the observation barely
  sharpens the prior. That is why the four are indistinguishable on the default scenario.
- With large motion noise (1 m/s, 10 deg; 0.05 m, 0.5 deg) the EKF's predicted mean misses the
  second-order shrinkage ``E[cos(G + w)] = e^{-s^2/2} cos G`` (0.14 sd off, its weight 5 % low)
  while DD2 and UT are within 0.01 sd and 0.5 %.
- Landmark initialisation at 29 m with 5 deg bearing noise: the inverse model's banana puts
  ``r sigma_b^2 / sqrt 2 = 0.16 m`` of spread along the range, more than sigma_r = 0.1 m; the EKF
  initialisation has 0.29 of the true variance there and its mean is 0.6 sd off; DD2 is exact to
  0.5 % (h^2 = 3 makes its mean exact to 4th order), the UT (alpha = 0.9) overestimates by 30 %.
- Per-step NIS of the innovations of the model's own draws is 2 (chi-square, 2 dof) for DD2 and
  the UT: the innovation covariance is right. The mean NIS ~1.4 seen on whole runs for every
  estimator came from the reported particle, the highest-weight one *after* weighting by the same
  innovations, which selects small innovations; it is now the highest-weight one before the epoch.
"""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from _crosscheck import (
    Case,
    draw_truth,
    eig_ratio,
    mahalanobis,
    mc_landmark_posterior,
    mc_pose_posterior,
    mc_prior,
    new_landmark_exact,
    run_step,
)
from estimators.angles import wrap
from estimators.models import observe

BACKENDS = ["numba", "numpy"]
GAUSSIAN = ["fastslam2", "ufastslam", "sofastslam"]  # estimators with a Gaussian pose proposal


def _mild() -> Case:
    """Test-bed noise, one landmark ~21 m away, an innovation of (0.15 m, 1.5 deg)."""
    c = Case()
    c.z = c.measurements() + np.array([[0.15, np.deg2rad(1.5)]])
    return c


def _two_landmarks() -> Case:
    c = Case(
        landmarks=np.array([[20.0, 8.0], [10.0, -6.0]]),
        lm_cov=np.array([np.diag([0.05**2, 0.08**2]), [[0.02, 0.01], [0.01, 0.03]]]),
    )
    c.z = c.measurements() + np.array([[0.15, np.deg2rad(1.5)], [-0.1, np.deg2rad(-0.8)]])
    return c


def _big_motion() -> Case:
    """Motion noise large relative to the measurement noise (1 m/s, 10 deg; 0.05 m, 0.5 deg)."""
    c = Case(sigma_v=1.0, sigma_g=np.deg2rad(10.0), sigma_r=0.05, sigma_b=np.deg2rad(0.5))
    c.z = c.measurements() + np.array([[0.05, np.deg2rad(0.5)]])
    return c


def _exact_pose(**kw) -> Case:
    """No controls: the particle's pose is exact, so every estimator's weight is p(z | x, N(m, P_m))."""
    c = Case(steps=0, **kw)
    c.z = observe(c.pose, c.landmarks) + np.array([[0.12, np.deg2rad(1.2)]])
    return c


@pytest.fixture(scope="module")
def mild_mc():
    c = _mild()
    return c, mc_pose_posterior(c)


@pytest.fixture(scope="module")
def big_mc():
    c = _big_motion()
    return c, mc_pose_posterior(c)


def _prior_moments(case: Case) -> tuple[np.ndarray, np.ndarray]:
    x = mc_prior(case, 400_000, np.random.default_rng(5))
    ref = case.mean_path_end()
    d = x - ref
    d[:, 2] = wrap(d[:, 2])
    return ref + d.mean(axis=0), np.cov(d.T)


# ------------------------------------------------------------------------------------------------
# time update
# ------------------------------------------------------------------------------------------------


@pytest.mark.parametrize("backend", BACKENDS)
def test_time_update_mean_dd2_and_ut_second_order_ekf_first(backend: str) -> None:
    """9 steps at (1 m/s, 10 deg): DD2 and UT predicted means within 0.01 sd of the Monte Carlo prior mean;
    the EKF (FastSLAM 2.0) mean is more than 0.1 sd off (it ignores ``E[cos(G + w)] = e^{-s^2/2} cos G``).
    At the test bed's noise DD2 and UT are within 0.01 sd, the EKF within 0.06 sd (0.04 measured, < 1 mm)."""
    for case, tol_good, ekf_far in ((_big_motion(), 0.01, 0.1), (_mild(), 0.01, None)):
        mu, p = _prior_moments(case)
        d = {n: mahalanobis(run_step(n, case, backend).predicted_mean - mu, p) for n in GAUSSIAN}
        assert d["sofastslam"] < tol_good and d["ufastslam"] < tol_good, d
        if ekf_far is None:
            assert d["fastslam2"] < 0.06, d
        else:
            assert d["fastslam2"] > ekf_far, d


# ------------------------------------------------------------------------------------------------
# proposal and weight
# ------------------------------------------------------------------------------------------------


@pytest.mark.parametrize("backend", BACKENDS)
def test_proposal_mildly_nonlinear_dd2_equals_ekf_and_brute_force(backend: str, mild_mc) -> None:
    """Landmark ~21 m away, sigma_r = 0.1 m: DD2 proposal mean within 2 mm / 1e-4 rad of the EKF's and
    0.1 mm of the UT's; covariances within 2 % of each other; every proposal within 0.05 sd of the
    importance-sampled posterior, covariance eigenvalue ratios in [0.95, 1.07] (the remaining 5 % is
    the non-Gaussian 9-step prior, which a Gaussian prior of the same moments removes)."""
    case, mc = mild_mc
    r = {n: run_step(n, case, backend) for n in GAUSSIAN}
    so, fs2, uf = r["sofastslam"], r["fastslam2"], r["ufastslam"]
    dx = so.proposal_mean - fs2.proposal_mean
    assert np.all(np.abs(dx[:2]) < 2e-3) and abs(wrap(dx[2])) < 1e-4, dx
    assert np.all(np.abs(so.proposal_mean - uf.proposal_mean) < 1e-4)
    ratio = eig_ratio(fs2.proposal_cov, so.proposal_cov)
    assert ratio.min() > 0.98 and ratio.max() < 1.02, ratio
    for n, x in r.items():
        assert mahalanobis(x.proposal_mean - mc.mean, mc.cov) < 0.05, n
        e = eig_ratio(mc.cov, x.proposal_cov)
        assert e.min() > 0.95 and e.max() < 1.07, (n, e)


@pytest.mark.parametrize("backend", BACKENDS)
def test_weights_are_the_marginal_likelihood(backend: str, mild_mc) -> None:
    """Raw log-weight increment vs the brute-force ``log p(z)`` (standard error ~0.0015):
    SOFastSLAM's eq. 27 and UFastSLAM's within 0.01 (1 %), FastSLAM 2.0's
    ``p(z | x_s) N(x_s; x0, P0) / q(x_s)`` at ``x_s`` = the proposal mean within 0.03."""
    case, mc = mild_mc
    tol = {"sofastslam": 0.01, "ufastslam": 0.01, "fastslam2": 0.03}
    for n in GAUSSIAN:
        lw = run_step(n, case, backend).log_weight
        assert abs(lw - mc.log_marginal) < tol[n], (n, lw, mc.log_marginal)


@pytest.mark.parametrize("backend", BACKENDS)
def test_two_landmarks_sequential_update(backend: str) -> None:
    """Two known landmarks in one epoch: the sequential per-landmark updates give the joint posterior
    (within 0.05 sd) and the chain-rule weight ``p(z1) p(z2 | z1)`` = brute-force ``p(z1, z2)`` within 0.01."""
    case = _two_landmarks()
    mc = mc_pose_posterior(case)
    for n in GAUSSIAN:
        r = run_step(n, case, backend)
        assert mahalanobis(r.proposal_mean - mc.mean, mc.cov) < 0.05, n
        e = eig_ratio(mc.cov, r.proposal_cov)
        assert e.min() > 0.95 and e.max() < 1.07, (n, e)
        tol = 0.03 if n == "fastslam2" else 0.01
        assert abs(r.log_weight - mc.log_marginal) < tol, (n, r.log_weight, mc.log_marginal)


@pytest.mark.parametrize("backend", BACKENDS)
def test_landmark_uncertainty_enters_proposal_and_weight(backend: str) -> None:
    """Landmark sd (0.5, 0.4) m, innovation (0.3 m, 1.5 deg): every proposal within 0.05 sd of the
    brute-force posterior (which draws the landmark) and every weight within 0.015 of ``log p(z)``;
    dropping the landmark covariance (1e-10 m^2) would move the mean by > 0.5 sd and the weight by > 2."""
    case = Case(lm_cov=np.array([np.diag([0.5**2, 0.4**2])]))
    case.z = case.measurements() + np.array([[0.3, np.deg2rad(1.5)]])
    mc = mc_pose_posterior(case)
    point = dataclasses.replace(case, lm_cov=np.array([np.eye(2) * 1e-10]))
    for n in GAUSSIAN:
        r = run_step(n, case, backend)
        assert mahalanobis(r.proposal_mean - mc.mean, mc.cov) < 0.05, n
        assert abs(r.log_weight - mc.log_marginal) < 0.015, (n, r.log_weight, mc.log_marginal)
        r0 = run_step(n, point, backend)
        assert mahalanobis(r0.proposal_mean - mc.mean, mc.cov) > 0.5 and r.log_weight - r0.log_weight > 2.0, n


@pytest.mark.parametrize("backend", BACKENDS)
def test_large_motion_noise_dd2_closer_to_brute_force_than_ekf(backend: str, big_mc) -> None:
    """(1 m/s, 10 deg; 0.05 m, 0.5 deg): DD2's proposal mean within 0.05 sd of the brute-force
    posterior and at least 3x closer than the EKF's; DD2's weight within 0.01 of ``log p(z)``, the
    EKF's more than 0.03 off (measured: DD2 0.026 sd / +0.002, EKF 0.114 sd / -0.054)."""
    case, mc = big_mc
    so = run_step("sofastslam", case, backend)
    fs2 = run_step("fastslam2", case, backend)
    d_so = mahalanobis(so.proposal_mean - mc.mean, mc.cov)
    d_fs2 = mahalanobis(fs2.proposal_mean - mc.mean, mc.cov)
    assert d_so < 0.05 and d_fs2 > 3.0 * d_so, (d_so, d_fs2)
    assert abs(so.log_weight - mc.log_marginal) < 0.01, (so.log_weight, mc.log_marginal)
    assert abs(fs2.log_weight - mc.log_marginal) > 0.03, (fs2.log_weight, mc.log_marginal)


@pytest.mark.parametrize("backend", BACKENDS)
def test_exact_pose_all_four_weights_agree_with_brute_force(backend: str) -> None:
    """Zero pose covariance (the proposal is the pose itself): all four weights are
    ``N(z; h(x, m), H_m P_m H_m^T + R)`` = brute-force ``p(z | x)`` within 0.005, and with each other."""
    case = _exact_pose()
    mc = mc_pose_posterior(case)
    lw = {n: run_step(n, case, backend).log_weight for n in ("fastslam1", *GAUSSIAN)}
    for n, v in lw.items():
        assert abs(v - mc.log_marginal) < 0.005, (n, v, mc.log_marginal)
    assert lw["fastslam1"] == pytest.approx(lw["fastslam2"], abs=1e-9)
    assert lw["sofastslam"] == pytest.approx(lw["ufastslam"], abs=1e-4)


# ------------------------------------------------------------------------------------------------
# landmark update and initialisation
# ------------------------------------------------------------------------------------------------


@pytest.mark.parametrize("backend", BACKENDS)
def test_landmark_update_given_the_pose(backend: str) -> None:
    """Landmark ~21 m away, sd (5, 8) cm, exact pose: every estimator's update within 0.01 sd of the
    importance-sampled posterior, covariance within 1 %. Landmark 3.2 m away with sd 0.3 m (prior 4x
    the posterior): DD2 and UT (statistical linearisation over the prior) are conservative
    (eigenvalue ratios >= 1, <= 1.3) and within 0.25 sd; the EKF is 7 % overconfident."""
    case = _exact_pose()
    mm, mcov = mc_landmark_posterior(case, case.pose, 0)
    for n in ("fastslam1", *GAUSSIAN):
        r = run_step(n, case, backend)
        assert mahalanobis(r.lm_mean[0] - mm, mcov) < 0.01, n
        e = eig_ratio(mcov, r.lm_cov[0])
        assert e.min() > 0.99 and e.max() < 1.01, (n, e)
    close = _exact_pose(landmarks=np.array([[2.0, 2.5]]), lm_cov=np.array([np.diag([0.3**2, 0.3**2])]))
    mm, mcov = mc_landmark_posterior(close, close.pose, 0)
    for n in ("ufastslam", "sofastslam"):
        r = run_step(n, close, backend)
        assert mahalanobis(r.lm_mean[0] - mm, mcov) < 0.25, n
        e = eig_ratio(mcov, r.lm_cov[0])
        assert e.min() > 0.99 and e.max() < 1.3, (n, e)
    e = eig_ratio(mcov, run_step("fastslam2", close, backend).lm_cov[0])
    assert e.min() < 0.95, e


@pytest.mark.parametrize("backend", BACKENDS)
def test_new_landmark_initialisation(backend: str) -> None:
    """Against the closed-form moments of ``g^-1(x, z + v)``. 21 m, (0.1 m, 1 deg): DD2 and UT within
    0.001 sd and 0.5 %, EKF within 0.05 sd and 0.5 %. 29 m, (0.1 m, 5 deg): DD2 within 0.001 sd and
    1 %; the EKF 0.6 sd off with 0.29 of the true variance along the range (bounds 0.5 sd, 0.4);
    the UT (alpha = 0.9) within 0.01 sd but up to 30 % too wide (bound 1.35)."""
    for sb, lm in ((1.0, [20.0, 8.0]), (5.0, [25.0, 15.0])):
        case = _exact_pose(sigma_b=np.deg2rad(sb), landmarks=np.array([lm]))
        out = {}
        for n in ("fastslam1", *GAUSSIAN):
            r = run_step(n, case, backend)
            em, ec = new_landmark_exact(r.new_pose, case.z[0], case.sigma_r, case.sigma_b)
            out[n] = (mahalanobis(r.new_mean[0] - em, ec), eig_ratio(ec, r.new_cov[0]))
        d, e = out["sofastslam"]
        assert d < 1e-3 and e.min() > 0.99 and e.max() < (1.005 if sb == 1.0 else 1.01), out
        d, e = out["fastslam2"]
        assert out["fastslam1"][0] == pytest.approx(d, abs=1e-12)
        d_u, e_u = out["ufastslam"]
        if sb == 1.0:
            assert d < 0.05 and e.min() > 0.995 and e.max() < 1.005, out
            assert d_u < 1e-3 and e_u.min() > 0.995 and e_u.max() < 1.005, out
        else:
            assert d > 0.5 and e.min() < 0.4, out
            assert d_u < 0.01 and e_u.max() < 1.35, out


# ------------------------------------------------------------------------------------------------
# innovation covariance (NIS)
# ------------------------------------------------------------------------------------------------


@pytest.mark.parametrize("name", ["sofastslam", "ufastslam"])
def test_per_step_nis_is_chi2_2(name: str) -> None:
    """1,500 epochs drawn from the model itself (pose from the 9-step prior, landmark from its Gaussian,
    noise from R): the mean NIS of the predicted innovation is 2 within 0.2 (standard error 0.05).
    An innovation covariance 35 % too large would give 1.48."""
    case = _mild()
    rng = np.random.default_rng(11)
    v = []
    for _ in range(1500):
        c = dataclasses.replace(case, z=draw_truth(case, rng))
        v.append(run_step(name, c).nis)
    nis = np.concatenate(v)
    assert nis.size == 1500
    assert abs(nis.mean() - 2.0) < 0.2, nis.mean()


@pytest.mark.parametrize("name", ["fastslam1", "fastslam2", "ufastslam", "sofastslam"])
def test_reported_nis_on_a_whole_loop_is_not_selection_biased(name: str, one_loop) -> None:
    """One loop of the default scenario, M = 50: the mean of ``Estimate.nis`` over the run is in
    [1.8, 3.2]. It is reported for the particle that had the highest weight before the epoch; taking
    the highest-weight particle after weighting by the same innovations (as before) gave 1.26-1.41 for
    all four estimators although the per-step NIS is chi-square(2) (``test_per_step_nis_is_chi2_2``);
    ~2.4 is FastSLAM's usual mild overconfidence of path-conditioned maps."""
    from estimators.base import FilterConfig, make_estimator
    from estimators.runner import run_sequence

    seq = one_loop[1]
    est = make_estimator(name, FilterConfig.from_sequence(seq, particles=50), np.random.default_rng(0))
    vals: list[float] = []
    run_sequence(est, seq, on_epoch=lambda e, es: vals.extend(es.estimate().nis.tolist()), warmup=False)
    assert len(vals) > 900
    assert 1.8 < float(np.mean(vals)) < 3.2, np.mean(vals)


# ------------------------------------------------------------------------------------------------
# the regime where the observation-driven proposal pays
# ------------------------------------------------------------------------------------------------


def test_regime_one_particle_proposal_beats_motion_model_proposal() -> None:
    """Two loops of the default scenario, M = 1, sim seeds 0-7 (paired: same data for every estimator).

    Derivation. With one particle the normalised weight is 1 whatever the observations, and FastSLAM
    1.0's proposal is the motion model: the observations never move its pose, so its estimate is dead
    reckoning with the received control plus its own draw from Q (2 Q in all relative to the truth).
    Asserted exactly below: removing every observation leaves its path bit-identical. Its heading
    is a random walk of intensity ``q = 2 (V sigma_G / WB)^2 dt = 7.7e-5 rad^2/s`` (V = 3 m/s,
    sigma_G = 3 deg, WB = 4 m, dt = 0.025 s), so the lateral error after t seconds has variance
    ``V^2 q t^3 / 3`` and the RMS over a loop of T = 217 s is ``V sqrt(q T^3 / 12)`` ~ 24 m on a
    straight path (measured over 20 seeds, two loops: 14-34 m, median 20 m). FastSLAM 2.0 and
    SOFastSLAM move the single particle by ``K (z - z_hat)`` with ``K = P H^T T^-1 != 0`` at every epoch
    with a known landmark, so their error is that of the particle's map (2.7-13.6 m, median 7 m, about
    the M = 100 level). Bound: each wins on >= 7 of the 8 seeds and the median paired ratio
    RMSE / RMSE(FastSLAM 1.0) is < 0.6 (measured over 20 seeds: 20/20 wins, median ratio ~0.33;
    the same 20/20 at (1 m/s, 10 deg; 0.05 m, 0.5 deg), medians 11-13 vs 65 m).
    At M >= 3 no such regime was found (test-bed noise, large motion noise, precise sensor, 1 s
    observation period, a 4x denser map, at M = 10 and 3; ``docs/results/estimator_audit.md``): there the
    per-epoch ESS of FastSLAM 1.0's weights, ``M sqrt(1 + 2 rho^2) / (1 + rho^2)`` per constrained
    direction for a prior/likelihood sd ratio rho, is 0.999 M at the test bed's rho ~ 0.2.
    """
    import dataclasses as dc

    from clients.simulator import SimConfig, simulate
    from estimators.base import FilterConfig, make_estimator
    from estimators.runner import run_sequence, position_rmse

    def rmse(seq, name: str, seed: int) -> tuple[float, np.ndarray]:
        est = make_estimator(name, FilterConfig.from_sequence(seq, particles=1), np.random.default_rng(seed))
        r = run_sequence(est, seq, warmup=False)
        return position_rmse(r.mean_poses, seq)[0], r.mean_poses

    res: dict[str, list[float]] = {"fastslam1": [], "fastslam2": [], "sofastslam": []}
    for seed in range(8):
        seq = simulate(SimConfig(seed=seed))[1]
        for name in res:
            val, path = rmse(seq, name, seed)
            res[name].append(val)
            if name == "fastslam1" and seed == 0:
                blind = dc.replace(seq, obs_offsets=np.zeros_like(seq.obs_offsets), obs_z=np.zeros((0, 2)), obs_ids=np.zeros(0, np.int64), obs_true_ids=None)
                np.testing.assert_array_equal(rmse(blind, name, seed)[1], path)
    f1 = np.array(res["fastslam1"])
    for name in ("fastslam2", "sofastslam"):
        v = np.array(res[name])
        assert np.sum(v < f1) >= 7 and np.median(v / f1) < 0.6, (name, v, f1)
