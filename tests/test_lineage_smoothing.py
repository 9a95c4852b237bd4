"""The lineage smoother's sparse Gauss-Newton (estimators/lineage_smoothing.py, docs/pareto.md "Lineage smoothing").

GTSAM's style: a truth, measurements from it, a corrupted start, the solution recovered; and the solution, its
landmark covariances and the last pose's marginal against a dense least-squares solve of residuals written here
independently (estimators.models.observe, the relative pose by hand) with a finite-difference Jacobian."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.optimize import least_squares

from estimators.angles import wrap
from estimators.lineage_smoothing import BETWEEN_FLOOR, LineageProblem, relative_pose, solve
from estimators.models import observe


def _truth(n: int = 12, n_lm: int = 5, seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    rng = np.random.default_rng(seed)
    poses = np.zeros((n + 1, 3))
    for e in range(1, n + 1):  # an arc with some wobble
        th = poses[e - 1, 2]
        poses[e] = poses[e - 1] + [2.0 * np.cos(th), 2.0 * np.sin(th), 0.25 + 0.05 * rng.standard_normal()]
    poses[:, 2] = wrap(poses[:, 2])
    lms = rng.uniform(-6.0, 10.0, (n_lm, 2))
    return poses, lms


def _problem(poses: np.ndarray, lms: np.ndarray, noise: float, seed: int = 1) -> LineageProblem:
    rng = np.random.default_rng(seed)
    n = poses.shape[0] - 1
    bm = relative_pose(poses[:-1], poses[1:])
    a = rng.standard_normal((n, 3, 3)) * 0.05
    bc = a @ np.swapaxes(a, 1, 2) + np.diag([0.02, 0.01, 0.003])
    bm = bm + noise * np.einsum("eij,ej->ei", np.linalg.cholesky(bc), rng.standard_normal((n, 3)))
    op, ol = np.meshgrid(np.arange(1, n + 1), np.arange(lms.shape[0]), indexing="ij")
    op, ol = op.ravel(), ol.ravel()
    sr, sb = 0.1, np.deg2rad(1.0)
    z = observe(poses[op], lms[ol]) + noise * rng.standard_normal((op.size, 2)) * [sr, sb]
    return LineageProblem(poses[0].copy(), np.diag([1e-4, 1e-4, 1e-5]), bm, bc, op.astype(np.int64),
                          ol.astype(np.int64), z, lms.shape[0], sr, sb)  # fmt: skip


def _dense_residuals(p: LineageProblem, v: np.ndarray) -> np.ndarray:
    """The same least-squares problem written independently (whitened by Cholesky of each covariance)."""
    n = p.n_poses
    x = v[: 3 * n].reshape(n, 3)
    lm = v[3 * n :].reshape(-1, 2)
    out = []
    d0 = x[0] - p.prior_mean
    d0[2] = wrap(d0[2])
    out.append(np.linalg.solve(np.linalg.cholesky(p.prior_cov + 1e-10 * np.eye(3)), d0))
    for e in range(n - 1):
        a, b = x[e], x[e + 1]
        c, s = np.cos(a[2]), np.sin(a[2])
        rel = np.array([[c, s], [-s, c]]) @ (b[:2] - a[:2])
        d = np.array([rel[0], rel[1], b[2] - a[2]]) - p.between_mean[e]
        d[2] = wrap(d[2])
        out.append(np.linalg.solve(np.linalg.cholesky(p.between_cov[e] + BETWEEN_FLOOR * np.eye(3)), d))
    zp = observe(x[p.obs_pose], lm[p.obs_landmark])
    dz = zp - p.z
    dz[:, 1] = wrap(dz[:, 1])
    out.append((dz / [p.sigma_range_m, p.sigma_bearing_rad]).ravel())
    return np.concatenate(out)


def test_noise_free_problem_recovers_the_truth_from_a_corrupted_start() -> None:
    poses, lms = _truth()
    p = _problem(poses, lms, noise=0.0)
    rng = np.random.default_rng(5)
    x0 = poses + rng.normal(0, [0.3, 0.3, 0.05], poses.shape)
    l0 = lms + rng.normal(0, 0.5, lms.shape)
    sol = solve(p, x0, l0)
    assert sol.converged
    np.testing.assert_allclose(sol.poses, poses, atol=1e-7)
    np.testing.assert_allclose(sol.landmarks, lms, atol=1e-7)
    assert sol.cost < 1e-12


def test_solution_and_covariances_equal_a_dense_least_squares_solve() -> None:
    poses, lms = _truth(n=10, n_lm=4, seed=3)
    p = _problem(poses, lms, noise=1.0, seed=4)
    rng = np.random.default_rng(6)
    x0 = poses + rng.normal(0, [0.2, 0.2, 0.03], poses.shape)
    l0 = lms + rng.normal(0, 0.3, lms.shape)
    sol = solve(p, x0, l0, max_iterations=30, tol=1e-10)
    ref = least_squares(lambda v: _dense_residuals(p, v), np.concatenate([x0.ravel(), l0.ravel()]),
                        xtol=1e-14, ftol=1e-14, gtol=1e-14)  # fmt: skip
    n = 3 * p.n_poses
    np.testing.assert_allclose(sol.poses, ref.x[:n].reshape(-1, 3), atol=1e-7)
    np.testing.assert_allclose(sol.landmarks, ref.x[n:].reshape(-1, 2), atol=1e-7)
    np.testing.assert_allclose(sol.cost, 0.5 * np.sum(ref.fun**2), rtol=1e-8)
    h = ref.jac.T @ ref.jac  # dense normal matrix at the solution (finite differences)
    for j in range(p.n_landmarks):
        k = n + 2 * j
        np.testing.assert_allclose(sol.landmark_covs[j], np.linalg.inv(h[k : k + 2, k : k + 2]), rtol=1e-4)
    np.testing.assert_allclose(sol.last_pose_cov, np.linalg.inv(h)[n - 3 : n, n - 3 : n], rtol=1e-4, atol=1e-12)
    assert np.all(np.linalg.eigvalsh(sol.landmark_covs) > 0) and np.all(np.linalg.eigvalsh(sol.last_pose_cov) > 0)


def test_shapes_are_checked() -> None:
    poses, lms = _truth(n=4, n_lm=2)
    p = _problem(poses, lms, 0.0)
    with pytest.raises(ValueError, match="expected poses"):
        solve(p, poses[:-1], lms)
