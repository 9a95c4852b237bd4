"""EKF Jacobians against central finite differences, and the EKF helpers against dense formulas."""

from __future__ import annotations

import numpy as np
import pytest

from estimators import ekf
from estimators.angles import wrap
from estimators.models import motion, observe, observe_inverse

PARAMS = {"wheelbase_m": 4.0}
ACFR = {"wheelbase_m": 2.83, "encoder_offset_m": 0.76, "laser_forward_m": 3.78, "laser_lateral_m": 0.5}
EPS = 1e-6


def _num_jac(f, x: np.ndarray, angle_rows: tuple[int, ...] = ()) -> np.ndarray:
    """Central differences of f (batched (M, n) -> (M, r)) w.r.t. the last axis of x; angle rows wrapped."""
    cols = []
    for j in range(x.shape[-1]):
        e = np.zeros(x.shape[-1])
        e[j] = EPS
        d = f(x + e) - f(x - e)
        for r in angle_rows:
            d[..., r] = wrap(d[..., r])
        cols.append(d / (2 * EPS))
    return np.stack(cols, axis=-1)


def _poses(rng: np.random.Generator, m: int = 7) -> np.ndarray:
    p = rng.normal(size=(m, 3)) * [5.0, 5.0, 2.0]
    p[0, 2] = np.pi - 1e-3  # near the wrap
    p[1, 2] = -np.pi + 1e-3
    return p


CONTROLS = {
    "bicycle": np.array([3.0, 0.2]),
    "unicycle": np.array([1.5, -0.4]),
    "odometry": np.array([0.3, -0.1, 0.05]),
    "acfr": np.array([2.0, 0.3]),
}


MODELS = ["bicycle", "unicycle", "odometry", "acfr"]


@pytest.mark.parametrize("model", MODELS)
def test_motion_jacobians_match_finite_differences(model: str) -> None:
    rng = np.random.default_rng(1)
    poses = _poses(rng)
    u = CONTROLS[model] + 0.05 * rng.normal(size=(poses.shape[0], CONTROLS[model].size))
    dt = 0.1
    prm = ACFR if model == "acfr" else PARAMS
    fx, fu = ekf.motion_jacobians(model, poses, u, dt, prm)
    nx = _num_jac(lambda p: motion(model, p, u, dt, prm), poses, angle_rows=(2,))
    nu = _num_jac(lambda c: motion(model, poses, c, dt, prm), u, angle_rows=(2,))
    np.testing.assert_allclose(fx, nx, atol=1e-7)
    np.testing.assert_allclose(fu, nu, atol=1e-7)
    # A shared control (k,) broadcasts over the particles.
    fx1, fu1 = ekf.motion_jacobians(model, poses, u[0], dt, prm)
    np.testing.assert_allclose(fx1[0], fx[0])
    np.testing.assert_allclose(fu1[0], fu[0])


@pytest.mark.parametrize("model", MODELS)
def test_compiled_motion_jacobians_match_numpy(model: str) -> None:
    from estimators import _fastslam_kernels as fk
    from estimators import kernels as kn

    rng = np.random.default_rng(11)
    poses = _poses(rng, 4)
    prm = ACFR if model == "acfr" else PARAMS
    u = CONTROLS[model]
    fx, fu = ekf.motion_jacobians(model, poses, u, 0.05, prm)
    code, arr = kn.motion_code(model), kn.motion_params(model, prm)
    for i in range(poses.shape[0]):
        a, b = np.empty((3, 3)), np.empty((3, u.size))
        fk.motion_jacobians(code, arr, poses[i, 2], u[0], u[1], 0.05, a, b)
        np.testing.assert_allclose(a, fx[i], atol=1e-14)
        np.testing.assert_allclose(b, fu[i], atol=1e-14)


def test_motion_jacobian_rejects_unknown_model() -> None:
    with pytest.raises(ValueError):
        ekf.motion_jacobians("hovercraft", np.zeros(3), np.zeros(2), 0.1, PARAMS)


def test_observation_jacobians_match_finite_differences() -> None:
    rng = np.random.default_rng(2)
    poses = _poses(rng)
    lm = poses[:, :2] + rng.normal(size=(poses.shape[0], 2)) * 8.0
    lm[0] = poses[0, :2] + [-10.0, 1e-4]  # bearing near +-pi relative to the x axis
    zhat, hv, hm = ekf.observation_jacobians(poses, lm)
    np.testing.assert_allclose(zhat, observe(poses, lm), atol=1e-12)
    np.testing.assert_allclose(hv, _num_jac(lambda p: observe(p, lm), poses, angle_rows=(1,)), atol=1e-6)
    np.testing.assert_allclose(hm, _num_jac(lambda m: observe(poses, m), lm, angle_rows=(1,)), atol=1e-6)


def test_inverse_jacobians_match_finite_differences() -> None:
    rng = np.random.default_rng(3)
    poses = _poses(rng)
    z = np.column_stack([rng.uniform(1.0, 30.0, poses.shape[0]), rng.uniform(-np.pi, np.pi, poses.shape[0])])
    m, gv, gz = ekf.inverse_jacobians(poses, z)
    np.testing.assert_allclose(m, observe_inverse(poses, z), atol=1e-12)
    np.testing.assert_allclose(gv, _num_jac(lambda p: observe_inverse(p, z), poses), atol=1e-6)
    np.testing.assert_allclose(gz, _num_jac(lambda zz: observe_inverse(poses, zz), z), atol=1e-6)
    # The inverse really inverts the observation model.
    np.testing.assert_allclose(observe(poses, m), np.column_stack([z[:, 0], wrap(z[:, 1])]), atol=1e-9)


def test_predict_pose_covariance_dense() -> None:
    rng = np.random.default_rng(4)
    a = rng.normal(size=(3, 3))
    p = a @ a.T
    fx, fu = ekf.motion_jacobians("bicycle", np.array([1.0, 2.0, 0.3]), np.array([3.0, 0.1]), 0.025, PARAMS)
    q = np.diag([0.3**2, np.radians(3) ** 2])
    out = ekf.predict_pose_covariance(p, fx, fu, q)
    np.testing.assert_allclose(out, fx @ p @ fx.T + fu @ q @ fu.T, atol=1e-12)


def test_landmark_update_sqrt_matches_kalman_update() -> None:
    rng = np.random.default_rng(5)
    n = 6
    poses = _poses(rng, n)
    lm = poses[:, :2] + rng.normal(size=(n, 2)) * 10.0
    a = rng.normal(size=(n, 2, 2))
    lsq = np.linalg.cholesky(a @ np.swapaxes(a, -1, -2) + 0.1 * np.eye(2))
    sr = np.diag([0.1, np.radians(1.0)])
    zhat, _, hm = ekf.observation_jacobians(poses, lm)
    v = rng.normal(size=(n, 2)) * [0.1, 0.02]
    mean, lnew = ekf.landmark_update_sqrt(lm, lsq, v, hm, sr)
    for i in range(n):
        p = lsq[i] @ lsq[i].T
        s = hm[i] @ p @ hm[i].T + sr @ sr.T
        k = p @ hm[i].T @ np.linalg.solve(s, np.eye(2))
        np.testing.assert_allclose(mean[i], lm[i] + k @ v[i], rtol=1e-10, atol=1e-10)
        np.testing.assert_allclose(lnew[i] @ lnew[i].T, p - k @ s @ k.T, rtol=1e-8, atol=1e-12)
        assert lnew[i, 0, 1] == 0.0 and lnew[i, 0, 0] > 0 and lnew[i, 1, 1] > 0


def test_new_landmark_and_log_gauss() -> None:
    poses = np.array([[1.0, -2.0, 0.4], [0.0, 0.0, np.pi - 0.01]])
    z = np.array([[10.0, 0.3], [5.0, 0.02]])
    sr = np.diag([0.1, np.radians(1.0)])
    m, lc = ekf.new_landmark_sqrt(poses, z, sr)
    _, _, gz = ekf.inverse_jacobians(poses, z)
    for i in range(2):
        np.testing.assert_allclose(lc[i] @ lc[i].T, gz[i] @ sr @ sr.T @ gz[i].T, atol=1e-14)
    cov = np.array([[2.0, 0.3], [0.3, 0.5]])
    v = np.array([0.4, -0.7])
    ref = -0.5 * v @ np.linalg.solve(cov, v) - 0.5 * np.log(np.linalg.det(2 * np.pi * cov))
    np.testing.assert_allclose(ekf.log_gauss(v, cov), ref, rtol=1e-12)
