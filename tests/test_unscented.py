"""Tests of the scaled unscented transform (estimators/unscented.py)."""

from __future__ import annotations

import numpy as np
import pytest

from estimators.angles import wrap
from estimators.models import bicycle
from estimators.unscented import (
    UTParams,
    psd_cholesky,
    sigma_points,
    unscented_mean,
    unscented_transform,
    ut_weights,
)

PARAMS = [UTParams(0.9, 2.0, 0.0), UTParams(0.002, 2.0, 0.0), UTParams(1.0, 0.0, 1.0), UTParams(0.5, 2.0, 3.0)]


@pytest.mark.parametrize("p", PARAMS)
@pytest.mark.parametrize("n", [1, 2, 5])
def test_weights_sum_and_second_moment(p: UTParams, n: int) -> None:
    w = ut_weights(n, p)
    assert w.wm.shape == (2 * n + 1,)
    assert np.isclose(w.wm.sum(), 1.0, rtol=0, atol=1e-9)
    # sum Wc_i = sum Wm_i + 1 - alpha^2 + beta
    assert np.isclose(w.wc.sum(), 1.0 + 1.0 - p.alpha**2 + p.beta, atol=1e-6)
    # 2 * W_i * gamma^2 = 1: the sigma points reproduce the covariance
    assert np.isclose(2 * w.wm[1] * w.gamma**2, 1.0)


def test_invalid_scaling_rejected() -> None:
    with pytest.raises(ValueError):
        ut_weights(2, UTParams(alpha=1.0, kappa=-2.0))
    with pytest.raises(ValueError):
        UTParams(alpha=0.0)


@pytest.mark.parametrize("p", PARAMS)
def test_linear_map_exact(p: UTParams) -> None:
    """A linear map y = A x + b: UT mean and covariances equal the closed form A mu + b, A P A^T, P A^T."""
    rng = np.random.default_rng(1)
    n, d, batch = 5, 3, 4
    a = rng.normal(size=(d, n))
    b = rng.normal(size=d)
    mu = rng.normal(size=(batch, n)) * 10
    g = rng.normal(size=(batch, n, n))
    pcov = g @ np.swapaxes(g, -1, -2) + 0.1 * np.eye(n)
    s = np.linalg.cholesky(pcov)
    w = ut_weights(n, p)
    ym, pyy, pxy, _, _ = unscented_transform(lambda x: x @ a.T + b, mu, s, w)
    tol = 1e-9 if p.alpha > 0.1 else 1e-6  # Wm_0 ~ -2.5e5 at alpha = 0.002 costs digits
    np.testing.assert_allclose(ym, mu @ a.T + b, atol=tol * 10)
    np.testing.assert_allclose(pyy, a @ pcov @ a.T, atol=tol * 100, rtol=tol)
    np.testing.assert_allclose(pxy, pcov @ a.T, atol=tol * 100, rtol=tol)


def _polar_to_cart(x: np.ndarray) -> np.ndarray:
    return np.stack([x[..., 0] * np.cos(x[..., 1]), x[..., 0] * np.sin(x[..., 1])], axis=-1)


def test_polar_to_cartesian_reference() -> None:
    """Julier-Uhlmann's polar->cartesian example (r = 1, sigma_r = 0.02, theta = 90 deg, sigma = 15 deg).

    Exact moments (independent Gaussian r, theta): E[x, y] = r0 e^{-s^2/2} (cos t0, sin t0),
    E[x^2] = (r0^2 + sr^2)(1 + cos 2t0 e^{-2 s^2})/2 etc. The UT mean has the closed form
    r0 (cos t0, sin t0) (1 - 2 W (1 - cos(gamma s))) with W = 1/(2(n+lambda)) (sigma points along r
    cancel), which the implementation must reproduce to round-off; against the exact moments the UT
    mean is correct to second order (error O(s^4)), far better than the linearised mean r0 (cos, sin).
    """
    r0, sr, t0, st = 1.0, 0.02, np.pi / 2, np.deg2rad(15.0)
    mu = np.array([r0, t0])
    s = np.diag([sr, st])
    true_mean = r0 * np.exp(-(st**2) / 2) * np.array([np.cos(t0), np.sin(t0)])
    m2 = r0**2 + sr**2
    e2c, e2s = (1 + np.cos(2 * t0) * np.exp(-2 * st**2)) / 2, (1 - np.cos(2 * t0) * np.exp(-2 * st**2)) / 2
    exy = np.sin(2 * t0) * np.exp(-2 * st**2) / 2
    true_cov = m2 * np.array([[e2c, exy], [exy, e2s]]) - np.outer(true_mean, true_mean)
    lin_mean = r0 * np.array([np.cos(t0), np.sin(t0)])
    for p in (UTParams(0.9, 2.0, 0.0), UTParams(1.0, 0.0, 1.0), UTParams(0.01, 2.0, 0.0)):
        w = ut_weights(2, p)
        ym, pyy, _, _, _ = unscented_transform(_polar_to_cart, mu, s, w)
        closed = lin_mean * (1 - 2 * w.wm[1] * (1 - np.cos(w.gamma * st)))
        np.testing.assert_allclose(ym, closed, atol=1e-10)
        err_ut = np.linalg.norm(ym - true_mean)
        err_lin = np.linalg.norm(lin_mean - true_mean)
        assert err_ut < 0.05 * err_lin, (p, err_ut, err_lin)
        assert err_ut < st**4  # second-order accurate
        # covariance: the along-range variance, which linearisation (sr^2 = 4e-4 vs 2.6e-3 exact)
        # misses by its second-order term, is captured; with n + lambda = 3 (kappa = 1,
        # Julier-Uhlmann's choice for Gaussians) both variances are within 5 %
        lin_yy = sr**2
        assert abs(pyy[1, 1] - true_cov[1, 1]) < 0.5 * abs(lin_yy - true_cov[1, 1])
        rtol = 0.05 if p.kappa == 1.0 else 0.5
        np.testing.assert_allclose(np.diag(pyy), np.diag(true_cov), rtol=rtol)


def test_polar_to_cartesian_monte_carlo() -> None:
    """A larger bearing spread (30 deg) checked against a 4e5-sample Monte Carlo reference."""
    rng = np.random.default_rng(7)
    mu = np.array([10.0, 0.3])
    sd = np.array([0.5, np.deg2rad(30.0)])
    samples = _polar_to_cart(mu + sd * rng.standard_normal((400_000, 2)))
    mc_mean = samples.mean(axis=0)
    mc_cov = np.cov(samples.T)
    ym, pyy, _, _, _ = unscented_transform(_polar_to_cart, mu, np.diag(sd), ut_weights(2, UTParams(1.0, 0.0, 1.0)))
    # kappa = 1 gives n + lambda = 3 (Julier-Uhlmann's Gaussian choice): mean within 2 % of |mean|
    assert np.linalg.norm(ym - mc_mean) < 0.02 * np.linalg.norm(mc_mean)
    np.testing.assert_allclose(pyy, mc_cov, rtol=0.1, atol=0.1)
    lin = mu[0] * np.array([np.cos(mu[1]), np.sin(mu[1])])
    assert np.linalg.norm(ym - mc_mean) < 0.2 * np.linalg.norm(lin - mc_mean)


@pytest.mark.parametrize("centre", [np.pi - 0.02, -np.pi + 0.02, np.pi - 1e-12, 0.4])
def test_angle_sigma_points_across_pi(centre: float) -> None:
    """Heading sigma points straddling +-pi: the mean stays at the centre, the variance is not inflated.

    The identity map on (x, y, theta) wraps theta, so the images jump by 2 pi; the unwrapped
    mean must equal wrap(centre) and the covariance must equal P exactly (linear map).
    """
    p = np.array([[0.5, 0.1, 0.02], [0.1, 0.3, -0.01], [0.02, -0.01, 0.05]])
    s = np.linalg.cholesky(p)
    mu = np.array([1.0, -2.0, centre])
    w = ut_weights(3, UTParams())

    def ident(x: np.ndarray) -> np.ndarray:
        y = x.copy()
        y[..., 2] = wrap(y[..., 2])
        return y

    x = sigma_points(mu, s, w.gamma)
    assert np.ptp(wrap(x[:, 2])) > np.pi or abs(centre) < 3  # they do straddle +-pi near pi
    ym, pyy, pxy, _, _ = unscented_transform(ident, mu, s, w, in_angle_dims=(2,), out_angle_dims=(2,))
    assert abs(wrap(ym[2] - centre)) < 1e-12
    assert -np.pi <= ym[2] < np.pi
    np.testing.assert_allclose(pyy, p, atol=1e-12)
    np.testing.assert_allclose(pxy, p, atol=1e-12)


def test_motion_across_pi_matches_rotated() -> None:
    """The bicycle model at heading ~pi gives the same covariance as at heading 0 rotated by pi."""
    w = ut_weights(5, UTParams())
    pq = np.diag([0.1, 0.2, 0.03])
    sq = np.diag([0.3, np.deg2rad(3.0)])
    u = np.array([3.0, 0.1])
    a = np.pi - 1e-3
    rot = np.array([[np.cos(a), -np.sin(a), 0], [np.sin(a), np.cos(a), 0], [0, 0, 1]])

    def f(x: np.ndarray) -> np.ndarray:
        return bicycle(x[..., :3], u + x[..., 3:], 0.025, {"wheelbase_m": 4.0})

    res = []
    for th, pp in ((0.0, pq), (a, rot @ pq @ rot.T)):
        s = np.zeros((5, 5))
        s[:3, :3] = np.linalg.cholesky(pp)
        s[3:, 3:] = sq
        mu = np.array([0.0, 0.0, th, 0.0, 0.0])
        ym, pyy, _, _, _ = unscented_transform(f, mu, s, w, in_angle_dims=(2,), out_angle_dims=(2,))
        res.append((ym, pyy))
    (m0, p0), (m1, p1) = res
    np.testing.assert_allclose(p1, rot @ p0 @ rot.T, atol=1e-12)
    assert abs(wrap(m1[2] - m0[2] - a)) < 1e-12
    np.testing.assert_allclose(m1[:2], rot[:2, :2] @ m0[:2], atol=1e-12)
    # a naive arithmetic mean of the wrapped headings would land near 0, not near pi
    assert abs(abs(m1[2]) - np.pi) < 0.01


def test_unscented_mean_is_not_arithmetic() -> None:
    y = np.array([[np.pi - 0.1], [-np.pi + 0.1], [np.pi - 0.1]])
    wm = np.array([0.5, 0.25, 0.25])
    m = unscented_mean(y, wm, angle_dims=(0,))
    assert abs(wrap(m[0] - (np.pi - 0.05))) < 1e-12


def test_psd_cholesky() -> None:
    rng = np.random.default_rng(3)
    g = rng.normal(size=(6, 3, 3))
    p = g @ np.swapaxes(g, -1, -2)
    np.testing.assert_allclose(psd_cholesky(p), np.linalg.cholesky(p), atol=1e-12)
    # singular (rank 2 and rank 0) input: zero columns, L L^T == P
    v = rng.normal(size=(3, 2))
    ps = np.stack([v @ v.T, np.zeros((3, 3))])
    ls = psd_cholesky(ps)
    np.testing.assert_allclose(ls @ np.swapaxes(ls, -1, -2), ps, atol=1e-12)
    assert np.all(np.triu(ls[0], 1) == 0)
    assert np.all(ls[1] == 0)
