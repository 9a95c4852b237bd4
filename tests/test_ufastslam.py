"""Tests of UFastSLAM (Kim, Sakthivel & Chung 2008): kernels vs numpy reference, the proposal and
weight against a linear-Gaussian closed form, angle handling across +-pi, weights, and accuracy
on the paper's scenario."""

from __future__ import annotations

import numpy as np
import pytest

import estimators._ufastslam_kernels as uk
from clients.simulator import SimConfig, simulate
from estimators import kernels as kn
from estimators import particles as pc
from estimators.angles import wrap
from estimators.base import FilterConfig, make_estimator
from estimators.models import observe
from estimators.runner import run_sequence, position_rmse
from estimators.ufastslam import (
    UFastSLAM,
    UFastSLAMOptions,
    ut_landmark_update_numpy,
    ut_new_landmarks_numpy,
    ut_predict_numpy,
    ut_proposal_numpy,
)
from estimators.unscented import UTParams, psd_cholesky, ut_weights
from _scenario import make_sequence

R_SQ = np.diag([0.1, np.deg2rad(1.0)])
R_COV = R_SQ @ R_SQ.T

MODELS = {
    "bicycle": ({"wheelbase_m": 4.0}, np.array([3.0, 0.2]), np.array([0.3, np.deg2rad(3.0)])),
    "unicycle": ({}, np.array([2.0, 0.3]), np.array([0.2, 0.05])),
    "odometry": ({}, np.array([0.1, 0.01, 0.02]), np.array([0.01, 0.005, 0.002])),
    "acfr": (
        {"wheelbase_m": 2.83, "encoder_offset_m": 0.76, "laser_forward_m": 0.95, "laser_lateral_m": 0.5},
        np.array([2.0, 0.1]),
        np.array([0.1, 0.02]),
    ),
}


def _random_spd(rng: np.random.Generator, m: int, n: int, scale: float) -> np.ndarray:
    g = rng.normal(size=(m, n, n)) * scale
    return g @ np.swapaxes(g, -1, -2) + 1e-6 * scale**2 * np.eye(n)


def _rot3(a: float) -> np.ndarray:
    c, s = np.cos(a), np.sin(a)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


# ------------------------------------------------------------------------------------------
# options
# ------------------------------------------------------------------------------------------


def test_options() -> None:
    o = UFastSLAMOptions.from_options({})
    assert o.vehicle == UTParams(0.9, 2.0, 0.0) and o.landmark == UTParams(0.9, 2.0, 0.0) and o.backend == "numba"
    o = UFastSLAMOptions.from_options({"ut_alpha": 0.002, "ut_alpha_landmark": 0.01, "backend": "numpy"})
    assert o.vehicle.alpha == 0.002 and o.landmark.alpha == 0.01 and o.backend == "numpy"
    with pytest.raises(ValueError):
        UFastSLAMOptions.from_options({"backend": "cuda"})


# ------------------------------------------------------------------------------------------
# compiled kernels == numpy reference, step by step
# ------------------------------------------------------------------------------------------


@pytest.mark.parametrize("model", sorted(MODELS))
def test_predict_kernel_matches_numpy(model: str) -> None:
    params, u, sd = MODELS[model]
    rng = np.random.default_rng(5)
    m = 7
    poses = np.column_stack([rng.normal(size=(m, 2)) * 10, wrap(rng.uniform(-np.pi, np.pi, m))])
    poses[0, 2] = np.pi - 1e-3  # heading sigma points straddle +-pi
    poses[1, 2] = -np.pi + 1e-3
    pcov = _random_spd(rng, m, 3, 0.05)
    pcov[2] = 0.0  # a sampled particle: zero covariance
    v = rng.normal(size=(3, 2))
    pcov[3] = v @ v.T * 1e-3  # rank 2
    sq_q = np.diag(sd)
    w = ut_weights(3 + u.size, UTParams())
    ref_p, ref_c = ut_predict_numpy(poses, pcov, model, params, u, 0.025, sq_q, w)
    kp, kc = poses.copy(), pcov.copy()
    uk.ut_predict(kp, kc, kn.motion_code(model), kn.motion_params(model, params), u, 0.025, sq_q, w.gamma, w.wm, w.wc)
    np.testing.assert_allclose(kp[:, :2], ref_p[:, :2], atol=1e-12)
    np.testing.assert_allclose(wrap(kp[:, 2] - ref_p[:, 2]), 0.0, atol=1e-12)
    np.testing.assert_allclose(kc, ref_c, atol=1e-12)
    assert np.all((-np.pi <= kp[:, 2]) & (kp[:, 2] < np.pi))
    # the heading of the particles near +-pi is predicted near +-pi (not averaged to ~0)
    assert abs(abs(kp[0, 2]) - np.pi) < 0.1 and abs(abs(kp[1, 2]) - np.pi) < 0.1


def _measurement_state(rng: np.random.Generator, m: int = 6, cap: int = 4):
    poses = np.column_stack([rng.normal(size=(m, 2)), wrap(rng.uniform(-np.pi, np.pi, m))])
    poses[0, 2] = np.pi - 0.01
    pcov = _random_spd(rng, m, 3, 0.03)
    pcov[1] = 0.0
    lm_mean = poses[:, None, :2] + rng.uniform(5.0, 20.0, size=(m, cap, 1)) * np.stack(
        [np.cos(rng.uniform(-np.pi, np.pi, (m, cap))), np.sin(rng.uniform(-np.pi, np.pi, (m, cap)))], -1
    )
    lm_sqrt = psd_cholesky(_random_spd(rng, m * cap, 2, 0.1)).reshape(m, cap, 2, 2)
    slots = np.array([[0, 1, -1], [2, -1, 3], [-1, -1, -1], [1, 0, 2], [3, -1, 0], [0, 2, 1]], dtype=np.int64)[:m]
    z = np.array([[8.0, np.pi - 0.02], [12.0, -np.pi + 0.01], [6.0, 0.3]])
    return poses, pcov, lm_mean, lm_sqrt, slots, z


def test_proposal_kernel_matches_numpy() -> None:
    rng = np.random.default_rng(11)
    poses, pcov, lm_mean, lm_sqrt, slots, z = _measurement_state(rng)
    w = ut_weights(5, UTParams())
    normals = rng.standard_normal((poses.shape[0], 3))
    ref = ut_proposal_numpy(poses, pcov, lm_mean, lm_sqrt, slots, z, R_COV, w, normals)
    kp, kc, lw, nis = poses.copy(), pcov.copy(), np.zeros(poses.shape[0]), np.empty(slots.shape)
    uk.ut_proposal(kp, kc, lm_mean, lm_sqrt, slots, z, R_COV, w.gamma, w.wm, w.wc, normals, lw, nis)
    np.testing.assert_allclose(kp[:, :2], ref[0][:, :2], atol=1e-9)
    np.testing.assert_allclose(wrap(kp[:, 2] - ref[0][:, 2]), 0.0, atol=1e-9)
    assert np.all(kc == 0.0) and np.all(ref[1] == 0.0)
    np.testing.assert_allclose(lw, ref[2], rtol=1e-9, atol=1e-9)
    np.testing.assert_array_equal(np.isnan(nis), slots < 0)
    np.testing.assert_allclose(nis[slots >= 0], ref[3][slots >= 0], rtol=1e-9)
    assert lw[2] == 0.0  # no known landmark: no weight change, pose sampled from the prediction


def test_landmark_update_and_new_kernels_match_numpy() -> None:
    rng = np.random.default_rng(12)
    poses, _, lm_mean, lm_sqrt, slots, z = _measurement_state(rng)
    wl = ut_weights(4, UTParams())
    ref_m, ref_s = ut_landmark_update_numpy(poses, lm_mean, lm_sqrt, slots, z, R_SQ, wl)
    km, ks, cnt = lm_mean.copy(), lm_sqrt.copy(), np.ones(slots.shape[:1] + (lm_mean.shape[1],), dtype=np.int64)
    uk.ut_landmark_update(poses, km, ks, cnt, slots, z, R_SQ, wl.gamma, wl.wm, wl.wc)
    np.testing.assert_allclose(km, ref_m, atol=1e-9)
    np.testing.assert_allclose(ks @ np.swapaxes(ks, -1, -2), ref_s @ np.swapaxes(ref_s, -1, -2), atol=1e-12)
    assert np.all(np.triu(ks, 1) == 0.0)
    expect = np.ones_like(cnt)
    for i, q in zip(*np.nonzero(slots >= 0)):
        expect[i, slots[i, q]] += 1
    np.testing.assert_array_equal(cnt, expect)
    # updated landmarks are more certain than before (det of the covariance shrinks)
    i, q = 0, 0
    s_before, s_after = lm_sqrt[i, slots[i, q]], ks[i, slots[i, q]]
    assert np.prod(np.diag(s_after)) < np.prod(np.diag(s_before))

    wn = ut_weights(2, UTParams())
    rows = np.array([0, 3, 3, 5], dtype=np.int64)
    zn = np.array([[5.0, 0.1], [20.0, np.pi - 0.01], [3.0, -1.0], [10.0, -np.pi + 0.001]])
    ref_nm, ref_ns = ut_new_landmarks_numpy(poses, rows, zn, R_SQ, wn)
    om, os_ = np.empty((4, 2)), np.empty((4, 2, 2))
    uk.ut_new_landmarks(poses, rows, zn, R_SQ, wn.gamma, wn.wm, wn.wc, om, os_)
    np.testing.assert_allclose(om, ref_nm, atol=1e-10)
    np.testing.assert_allclose(os_, ref_ns, atol=1e-12)
    # the mean is (to second order) the inverse model at z
    direct = poses[rows, :2] + zn[:, :1] * np.column_stack([np.cos(poses[rows, 2] + zn[:, 1]), np.sin(poses[rows, 2] + zn[:, 1])])
    np.testing.assert_allclose(om, direct, atol=0.02)


# ------------------------------------------------------------------------------------------
# the proposal and the weight against the linear-Gaussian closed form
# ------------------------------------------------------------------------------------------


def _jac(f, x: np.ndarray, eps: float = 1e-6) -> np.ndarray:
    cols = []
    for j in range(x.size):
        d = np.zeros_like(x)
        d[j] = eps
        a, b = f(x + d), f(x - d)
        diff = a - b
        diff[1] = wrap(diff[1])
        cols.append(diff / (2 * eps))
    return np.stack(cols, axis=1)


@pytest.mark.parametrize("backend", ["numba", "numpy"])
def test_sequential_proposal_equals_joint_linear_gaussian(backend: str) -> None:
    """Two known landmarks in one epoch, small uncertainties (nearly linear regime).

    Joint linearised model over s = [x; m1; m2], C = blkdiag(P, P_m1, P_m2): S = H C H^T + blkdiag(R, R),
    log-weight = log N(v; 0, S) (the chain rule of the sequential updates), pose posterior
    mean x + (C H^T S^-1 v)[:3], covariance (C - C H^T S^-1 H C)[:3, :3]. The UT agrees to the
    size of the neglected second-order terms (sigma ~ 0.03 m at 10 m: ~1e-5 relative).
    """
    x = np.array([2.0, 1.0, np.pi - 0.05])
    p = np.array([[4e-4, 1e-4, 1e-5], [1e-4, 9e-4, -2e-5], [1e-5, -2e-5, 4e-6]])
    m1, m2 = np.array([-8.0, 4.0]), np.array([-3.0, 12.0])
    pm1, pm2 = np.array([[2.5e-3, 5e-4], [5e-4, 1.6e-3]]), np.array([[1e-3, 0.0], [0.0, 4e-3]])
    z = np.stack([observe(x, m1) + [0.05, -0.01], observe(x, m2) + [-0.08, 0.02]])
    z[:, 1] = wrap(z[:, 1])

    def h(s: np.ndarray) -> np.ndarray:
        return np.concatenate([observe(s[:3], s[3:5]), observe(s[:3], s[5:7])])

    s0 = np.concatenate([x, m1, m2])
    c = np.zeros((7, 7))
    c[:3, :3], c[3:5, 3:5], c[5:7, 5:7] = p, pm1, pm2
    hj = np.vstack([_jac(lambda s: observe(s[:3], s[3:5]), s0), _jac(lambda s: observe(s[:3], s[5:7]), s0)])
    sj = hj @ c @ hj.T + np.kron(np.eye(2), R_COV)
    v = z.reshape(-1) - h(s0)
    v[1::2] = wrap(v[1::2])
    ls = np.linalg.cholesky(sj)
    y = np.linalg.solve(ls, v)
    ll_ref = -0.5 * y @ y - np.sum(np.log(np.diag(ls))) - 2 * np.log(2 * np.pi)
    gain = np.linalg.solve(sj, hj @ c).T
    mean_ref = x + (gain @ v)[:3]
    cov_ref = (c - gain @ sj @ gain.T)[:3, :3]

    # 4 identical particles: normals 0 and the unit vectors reveal the posterior mean and factor
    m = 4
    poses = np.tile(x, (m, 1))
    pcov = np.tile(p, (m, 1, 1))
    lm_mean = np.tile(np.stack([m1, m2]), (m, 1, 1))
    lm_sqrt = np.tile(np.stack([np.linalg.cholesky(pm1), np.linalg.cholesky(pm2)]), (m, 1, 1, 1))
    slots = np.tile(np.array([[0, 1]], dtype=np.int64), (m, 1))
    normals = np.vstack([np.zeros(3), np.eye(3)])
    w = ut_weights(5, UTParams())
    if backend == "numba":
        lw, nis = np.zeros(m), np.empty((m, 2))
        uk.ut_proposal(poses, pcov, lm_mean, lm_sqrt, slots, z, R_COV, w.gamma, w.wm, w.wc, normals, lw, nis)
        xs = poses
    else:
        xs, pcov, lw, nis = ut_proposal_numpy(poses, pcov, lm_mean, lm_sqrt, slots, z, R_COV, w, normals)
    np.testing.assert_allclose(lw, ll_ref, atol=2e-3)
    np.testing.assert_allclose(xs[0, :2], mean_ref[:2], atol=1e-5)
    assert abs(wrap(xs[0, 2] - mean_ref[2])) < 1e-6
    lcols = xs[1:] - xs[0]
    lcols[:, 2] = wrap(lcols[:, 2])
    cov = lcols.T @ lcols
    np.testing.assert_allclose(cov, cov_ref, rtol=2e-2, atol=1e-9)
    # the proposal is tighter than the prior, and the weight is not flat
    assert np.trace(cov) < np.trace(p)
    assert np.all(pcov == 0.0)


# ------------------------------------------------------------------------------------------
# angles: rotating the world (heading across +-pi, bearings near +-pi) changes nothing relative
# ------------------------------------------------------------------------------------------


@pytest.mark.parametrize("backend", ["numba", "numpy"])
def test_rotation_equivariance_across_pi(backend: str) -> None:
    """Particle A: heading pi - 0.004, landmark right behind (bearing ~ +-pi), predicted over 9 steps;
    particle B: the same rotated by phi = -2.4 (heading ~ 0.74). Observations are relative, so the
    weight must be equal and every pose/landmark estimate the rotated one (zero normals), up to
    the UT's dependence on the choice of square root (chol(R P R^T) != R chol(P): sigma points differ
    by a rotation, which only changes the neglected higher-order terms, ~1e-5 relative here). An
    unwrapped angle anywhere would give errors of order 1 (2 pi)."""
    phi = -2.4
    rot = _rot3(phi)
    x_a = np.array([3.0, -2.0, np.pi - 0.004])
    p_a = np.array([[0.02, 0.005, 0.001], [0.005, 0.03, -0.002], [0.001, -0.002, 0.004]])
    lm_a = x_a[:2] + 9.0 * np.array([np.cos(x_a[2] + np.pi - 0.002), np.sin(x_a[2] + np.pi - 0.002)])
    pm_a = np.array([[0.04, 0.01], [0.01, 0.02]])

    def rotated(pose: np.ndarray) -> np.ndarray:
        return np.r_[rot[:2, :2] @ pose[:2], wrap(pose[2] + phi)]

    x_b = rotated(x_a)
    poses = np.stack([x_a, x_b])
    pcov = np.stack([p_a, rot @ p_a @ rot.T])
    lm_mean = np.stack([lm_a, rot[:2, :2] @ lm_a])[:, None, :]
    lm_sqrt = np.stack([np.linalg.cholesky(pm_a), np.linalg.cholesky(rot[:2, :2] @ pm_a @ rot[:2, :2].T)])[:, None]
    u, sd = np.array([3.0, 0.05]), np.array([0.3, np.deg2rad(3.0)])
    params = {"wheelbase_m": 4.0}
    wp, w5, w4 = ut_weights(5, UTParams()), ut_weights(5, UTParams()), ut_weights(4, UTParams())
    z = np.array([[9.3, -np.pi + 0.003]])  # across +-pi from the predicted bearing (~ pi - 0.002)
    slots = np.zeros((2, 1), dtype=np.int64)
    normals = np.zeros((2, 3))
    if backend == "numba":
        code, prm = kn.motion_code("bicycle"), kn.motion_params("bicycle", params)
        for _ in range(9):
            uk.ut_predict(poses, pcov, code, prm, u, 0.025, np.diag(sd), wp.gamma, wp.wm, wp.wc)
        pred_poses, pred_cov = poses.copy(), pcov.copy()
        lw, nis = np.zeros(2), np.empty((2, 1))
        uk.ut_proposal(poses, pcov, lm_mean, lm_sqrt, slots, z, R_COV, w5.gamma, w5.wm, w5.wc, normals, lw, nis)
        cnt = np.ones((2, 1), dtype=np.int64)
        uk.ut_landmark_update(poses, lm_mean, lm_sqrt, cnt, slots, z, R_SQ, w4.gamma, w4.wm, w4.wc)
    else:
        for _ in range(9):
            poses, pcov = ut_predict_numpy(poses, pcov, "bicycle", params, u, 0.025, np.diag(sd), wp)
        pred_poses, pred_cov = poses.copy(), pcov.copy()
        poses, pcov, lw, nis = ut_proposal_numpy(poses, pcov, lm_mean, lm_sqrt, slots, z, R_COV, w5, normals)
        lm_mean, lm_sqrt = ut_landmark_update_numpy(poses, lm_mean, lm_sqrt, slots, z, R_SQ, w4)
    # prediction: equivariant, heading stays near +-pi for A
    assert abs(abs(pred_poses[0, 2]) - np.pi) < 0.05
    exp_b = rotated(pred_poses[0])
    np.testing.assert_allclose(pred_poses[1, :2], exp_b[:2], atol=1e-6)
    assert abs(wrap(pred_poses[1, 2] - exp_b[2])) < 1e-8
    np.testing.assert_allclose(pred_cov[1], rot @ pred_cov[0] @ rot.T, rtol=1e-4, atol=1e-9)
    # proposal, weight, NIS: innovation wrapped (a raw difference would be ~2 pi)
    assert nis[0, 0] < 20.0
    np.testing.assert_allclose(lw[0], lw[1], atol=1e-3)
    np.testing.assert_allclose(nis[0], nis[1], rtol=1e-3)
    exp_b = rotated(poses[0])
    np.testing.assert_allclose(poses[1, :2], exp_b[:2], atol=1e-4)
    assert abs(wrap(poses[1, 2] - exp_b[2])) < 1e-4
    # landmark update
    np.testing.assert_allclose(lm_mean[1, 0], rot[:2, :2] @ lm_mean[0, 0], atol=1e-4)
    ca = lm_sqrt[0, 0] @ lm_sqrt[0, 0].T
    np.testing.assert_allclose(lm_sqrt[1, 0] @ lm_sqrt[1, 0].T, rot[:2, :2] @ ca @ rot[:2, :2].T, rtol=1e-3, atol=1e-5)


# ------------------------------------------------------------------------------------------
# the estimator
# ------------------------------------------------------------------------------------------


def _bicycle_config(m: int, **kw) -> FilterConfig:
    return FilterConfig(
        motion_model="bicycle",
        motion_params={"wheelbase_m": 4.0},
        control_noise=np.array([0.3, np.deg2rad(3.0)]),
        sigma_range_m=0.1,
        sigma_bearing_rad=np.deg2rad(1.0),
        particles=m,
        **kw,
    )


def test_weights_select_the_consistent_particles() -> None:
    """Half the particles are displaced 1 m after the map is built; re-observing the landmarks must
    weight them down (NIS ~ 100) and resampling must keep only the consistent half. This fails if the
    weights are ignored (the displaced particles, with zero pose covariance, would stay)."""
    est = make_estimator("ufastslam", _bicycle_config(20), np.random.default_rng(3))
    assert isinstance(est, UFastSLAM)
    lms = np.array([[10.0, 3.0], [15.0, -4.0], [8.0, -6.0]])
    ids = np.array([4, 7, 9])
    z = observe(np.zeros(3), lms)
    est.update(z, ids)
    e0 = est.estimate()
    np.testing.assert_array_equal(e0.landmark_ids, ids)
    np.testing.assert_allclose(e0.landmarks, lms, atol=0.02)
    est.ps.poses[10:, 0] += 1.0
    est.update(z, ids)
    assert np.all(np.abs(est.ps.poses[:, 0]) < 0.3), est.ps.poses[:, 0]
    e1 = est.estimate()
    assert e1.n_eff == pytest.approx(20.0)  # resampled
    assert e1.nis.shape == (3,) and np.all(e1.nis < 20.0)
    assert e1.path.shape == (2, 3)


def test_backends_agree_on_a_short_run() -> None:
    """The compiled kernels and the numpy reference give the same run (same seed) to round-off."""
    for has_ids in (True, False):
        seq = make_sequence(seed=2, n_controls=720, has_ids=has_ids)
        out = []
        for backend in ("numba", "numpy"):
            cfg = FilterConfig.from_sequence(seq, particles=12, options={"backend": backend})
            res = run_sequence(make_estimator("ufastslam", cfg, np.random.default_rng(9)), seq, warmup=False)
            out.append(res)
        a, b = out
        np.testing.assert_allclose(a.mean_poses[:, :2], b.mean_poses[:, :2], atol=1e-7)
        np.testing.assert_allclose(wrap(a.mean_poses[:, 2] - b.mean_poses[:, 2]), 0.0, atol=1e-8)
        np.testing.assert_array_equal(a.final.landmark_ids, b.final.landmark_ids)
        np.testing.assert_allclose(a.final.landmarks, b.final.landmarks, atol=1e-7)
        np.testing.assert_allclose(a.final.landmark_covs, b.final.landmark_covs, atol=1e-9)
        assert a.final.landmarks.shape[0] >= 5
        assert a.final.n_eff == pytest.approx(b.final.n_eff, rel=1e-6)


#: One-loop default scenario (sim seed 0), M = 50, filter seeds 0..5: the MEDIAN position RMSE
#: (paper eq. 39) over the six runs must stay below RMSE_BOUND_M.
#:
#: Derivation (measured on this machine, numba backend): 60 runs with filter seeds 0..59 gave a
#: heavy-tailed single-run RMSE, median 4.18 m, mean 4.73 m, 95th percentile 8.9 m, max 10.7 m
#: (SOFastSLAM on the same data: median 3.99 m, mean 4.57 m over 20 runs). Bootstrap of the median
#: of 6 runs from those 60: 50 % 4.3 m, 99 % 7.4 m, 99.9 % 8.3 m -> bound 8.5 m, so a correct filter
#: fails with probability < 0.1 % whatever realisation a refactoring produces. Broken filters:
#: an unwrapped bearing innovation gives 89-91 m, a sign error in the Kalman gain 73-116 m.
#: What this test canNOT detect on this scenario (measured, 20 filter seeds, medians): ignoring the
#: weights (3.78 m; also for SOFastSLAM, 3.77 m -- observations are sparse and the proposal does the
#: work, weights add resampling variance), no landmark update (3.73 m) or no pose update in the
#: proposal (6.90 m). Those are covered by the unit tests above (weights, Kalman update, equivalence
#: to the joint linear-Gaussian closed form).
RMSE_BOUND_M = 8.5
FILTER_SEEDS = range(6)


def _median_rmse(seq, m: int, seeds=FILTER_SEEDS) -> tuple[float, list]:
    rmses, finals = [], []
    for s in seeds:
        cfg = FilterConfig.from_sequence(seq, particles=m)
        res = run_sequence(make_estimator("ufastslam", cfg, np.random.default_rng(s)), seq, warmup=(s == seeds[0]))
        rmses.append(position_rmse(res.mean_poses, seq)[0])
        finals.append(res.final)
    return float(np.median(rmses)), finals


def test_rmse_one_loop_default_scenario(one_loop) -> None:
    _, seq = one_loop
    heading = seq.truth_poses[:, 2]
    assert np.any(np.abs(np.diff(heading)) > np.pi)  # the vehicle drives across heading +-pi
    med, finals = _median_rmse(seq, 50)
    assert med < RMSE_BOUND_M, med
    assert all(len(f.landmark_ids) == len(np.unique(seq.obs_ids)) for f in finals)


def test_unknown_association_one_loop() -> None:
    """Ids hidden: ML association. Same bound as known ids: 40 runs (filter seeds 0..39) gave median
    3.99 m, mean 4.39 m, max 8.75 m (known ids: 4.18 / 4.73 / 10.7 m); bootstrap of the median of 4:
    99.9 % quantile 7.7 m < 8.5 m. And a map without duplicates: exactly one estimated landmark near
    each landmark that was seen."""
    _, seq = simulate(SimConfig(seed=0, loops=1, ids=False))
    _, known_seq = simulate(SimConfig(seed=0, loops=1))
    seen = np.unique(known_seq.obs_ids)
    med, finals = _median_rmse(seq, 50, seeds=range(4))
    assert med < RMSE_BOUND_M, med
    true = seq.true_landmarks[np.searchsorted(seq.true_landmark_ids, seen)]
    for f in finals[:2]:
        d = np.linalg.norm(f.landmarks[:, None, :] - true[None, :, :], axis=-1)
        assert len(f.landmark_ids) == len(seen)
        near = d.argmin(axis=1)
        assert len(np.unique(near)) == len(seen)  # one estimate per true landmark
        assert np.all(d.min(axis=1) < 3 * RMSE_BOUND_M)


def test_wraparound_360_sensor() -> None:
    """A 360 degree sensor sees landmarks at bearings near +-pi; accuracy must not degrade.

    With twice the observations the filter is better than with the 180 degree sensor: 20 runs
    (filter seeds 0..19) gave median 2.05 m, mean 2.19 m, max 4.64 m; bootstrap of the median of 4:
    99.9 % quantile 4.6 m -> bound 5.0 m (a bearing wrap error near +-pi diverges by tens of metres).
    """
    _, seq = simulate(SimConfig(seed=0, loops=1, fov_rad=2 * np.pi))
    assert np.any(np.abs(np.abs(wrap(seq.obs_z[:, 1])) - np.pi) < 0.05)
    med, _ = _median_rmse(seq, 50, seeds=range(4))
    assert med < 5.0, med


def test_particle_state_is_not_aliased_after_resampling() -> None:
    est = make_estimator("ufastslam", _bicycle_config(8), np.random.default_rng(0))
    z = observe(np.zeros(3), np.array([[10.0, 1.0]]))
    est.update(z, np.array([0]))
    est.ps.log_weights[:] = np.log(np.r_[0.93, np.full(7, 0.01)])
    pc.resample(est.ps, np.zeros(8, dtype=np.int64))
    est.ps.lm_mean[0, 0, 0] += 5.0
    est.ps.extra["pose_cov"][0, 0, 0] = 1.0
    assert est.ps.lm_mean[1, 0, 0] != est.ps.lm_mean[0, 0, 0]
    assert est.ps.extra["pose_cov"][1, 0, 0] == 0.0
