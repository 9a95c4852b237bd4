"""Shared numba helpers (estimators.kernels) against the numpy models and linear algebra."""

from __future__ import annotations

import math

import numpy as np
import pytest
from scipy.stats import multivariate_normal

from estimators import kernels as kn
from estimators import models
from estimators.angles import circular_mean, wrap
from estimators.dd2 import triangularise

RNG = np.random.default_rng(7)


def test_wrap_bit_identical_to_angles_wrap() -> None:
    a = np.concatenate([RNG.uniform(-20, 20, 200), [math.pi, -math.pi, 0.0, 3 * math.pi, -3 * math.pi, 1e-17]])
    got = np.array([kn.wrap(float(x)) for x in a])
    np.testing.assert_array_equal(got, wrap(a))
    assert np.all(got >= -math.pi) and np.all(got < math.pi)


def test_wrap_fast_path_is_the_formula_bit_for_bit() -> None:
    """kn.wrap returns |a| < 3 unchanged: the formula's value there, at the ends of that range, around
    +-pi, for signed zeros and huge or non-finite angles."""
    edges = [3.0, -3.0, math.pi, -math.pi, 0.0, -0.0, 1e300, -1e300, 2.0**52, 5e-324]
    near = [np.nextafter(e, d) for e in edges for d in (-np.inf, np.inf)]
    a = np.array(edges + near + list(RNG.uniform(-4.0, 4.0, 2000)) + [np.nan, np.inf, -np.inf])
    got = np.array([kn.wrap(float(x)) for x in a])
    with np.errstate(invalid="ignore"):
        ref = a - kn.TWO_PI * np.floor((a + math.pi) / kn.TWO_PI)
        ref_angles = wrap(a)
    np.testing.assert_array_equal(got, ref)
    np.testing.assert_array_equal(np.signbit(got), np.signbit(ref))
    np.testing.assert_array_equal(got, ref_angles)


@pytest.mark.parametrize("name", ["bicycle", "unicycle", "odometry"])
def test_motion_matches_numpy_models(name: str) -> None:
    code = kn.motion_code(name)
    prm = kn.motion_params(name, {"wheelbase_m": 4.0})
    k = models.CONTROL_DIMS[name]
    for _ in range(50):
        pose = np.array([RNG.normal(0, 50), RNG.normal(0, 50), RNG.uniform(-math.pi, math.pi)])
        u = RNG.normal(0, 1, k)
        uu = np.zeros(3)
        uu[:k] = u
        x, y, th = kn.motion(code, prm, *pose, *uu, 0.025)
        ref = models.motion(name, pose, u, 0.025, {"wheelbase_m": 4.0})
        np.testing.assert_allclose([x, y], ref[:2], rtol=0, atol=1e-12)
        assert abs(wrap(th - ref[2])) < 1e-12


def test_motion_code_rejects_unknown() -> None:
    with pytest.raises(ValueError):
        kn.motion_code("hovercraft")


def test_observe_and_inverse_match_models() -> None:
    for _ in range(50):
        pose = np.array([RNG.normal(0, 20), RNG.normal(0, 20), RNG.uniform(-4, 4)])
        lm = pose[:2] + RNG.normal(0, 15, 2)
        r, b = kn.observe(*pose, *lm)
        np.testing.assert_allclose([r, b], models.observe(pose, lm), atol=1e-12)
        mx, my = kn.observe_inverse(*pose, r, b)
        np.testing.assert_allclose([mx, my], lm, atol=1e-9)


def test_observe_jacobians_finite_differences() -> None:
    pose = np.array([1.0, -2.0, 3.1])
    lm = np.array([-8.0, 1.5])
    hv = np.zeros((2, 3))
    hm = np.zeros((2, 2))
    kn.observe_jacobians(*pose, *lm, hv, hm)
    eps = 1e-6
    for j in range(3):
        d = np.zeros(3)
        d[j] = eps
        zp, zm = models.observe(pose + d, lm), models.observe(pose - d, lm)
        diff = zp - zm
        diff[1] = wrap(diff[1])
        np.testing.assert_allclose(hv[:, j], diff / (2 * eps), atol=1e-7)
    for j in range(2):
        d = np.zeros(2)
        d[j] = eps
        diff = models.observe(pose, lm + d) - models.observe(pose, lm - d)
        diff[1] = wrap(diff[1])
        np.testing.assert_allclose(hm[:, j], diff / (2 * eps), atol=1e-7)


def test_cholesky_helpers_and_loglik() -> None:
    for _ in range(20):
        a = RNG.normal(size=(2, 2))
        p = a @ a.T + 0.1 * np.eye(2)
        l00, l10, l11 = kn.chol2(p[0, 0], p[0, 1], p[1, 1])
        np.testing.assert_allclose([[l00, 0], [l10, l11]], np.linalg.cholesky(p), atol=1e-12)
        b = RNG.normal(size=2)
        y = kn.solve_lower2(l00, l10, l11, *b)
        np.testing.assert_allclose(np.array([[l00, 0], [l10, l11]]) @ y, b, atol=1e-12)
        ll = kn.gauss_loglik2(l00, l10, l11, *b)
        assert abs(ll - multivariate_normal(np.zeros(2), p).logpdf(b)) < 1e-10
        a3 = RNG.normal(size=(3, 3))
        p3 = a3 @ a3.T + 0.1 * np.eye(3)
        out = np.zeros((3, 3))
        kn.chol3(p3, out)
        np.testing.assert_allclose(out, np.linalg.cholesky(p3), atol=1e-12)


@pytest.mark.parametrize("shape", [(3, 10), (2, 6), (2, 12), (3, 3), (2, 2), (3, 12)])
def test_tria_inplace_reproduces_covariance(shape: tuple[int, int]) -> None:
    n, m = shape
    for _ in range(10):
        a = RNG.normal(size=shape)
        w = a.copy()
        kn.tria_inplace(w, n)
        low = w[:, :n]
        np.testing.assert_allclose(low @ low.T, a @ a.T, atol=1e-12)
        assert np.all(np.triu(low, 1) == 0.0) and np.all(np.diag(low) >= 0.0)
        assert np.all(w[:, n:] == 0.0)
        np.testing.assert_allclose(low, triangularise(a), atol=1e-12)


def test_tria_inplace_zero_and_rank_deficient() -> None:
    w = np.zeros((3, 10))
    kn.tria_inplace(w, 3)
    assert np.all(w == 0.0)
    a = np.zeros((3, 10))
    a[:, 4] = [1.0, -2.0, 0.5]
    a[:, 7] = [0.0, 1.0, 1.0]
    w = a.copy()
    kn.tria_inplace(w, 3)
    np.testing.assert_allclose(w[:, :3] @ w[:, :3].T, a @ a.T, atol=1e-12)
    assert np.all(np.isfinite(w))


def test_weighted_mean_pose_circular_across_pi() -> None:
    poses = np.column_stack([RNG.normal(5, 1, 100), RNG.normal(-3, 1, 100), wrap(math.pi + RNG.normal(0, 0.05, 100))])
    lw = RNG.normal(0, 1, 100) - 1e4  # far from 0: must not underflow
    out = np.zeros(3)
    kn.weighted_mean_pose(poses, lw, out)
    w = np.exp(lw - lw.max())
    w /= w.sum()
    np.testing.assert_allclose(out[:2], w @ poses[:, :2], atol=1e-12)
    assert abs(wrap(out[2] - circular_mean(poses[:, 2], w))) < 1e-12
    assert abs(wrap(out[2] - math.pi)) < 0.05  # an arithmetic mean would give ~0


def test_unrolled_trias_equal_tria_inplace_bit_for_bit() -> None:
    """``_small_tria.tria35`` / ``tria24`` are ``tria_inplace`` unrolled: the same bits, degenerate inputs too."""
    from estimators._small_tria import tria24, tria35

    rng = np.random.default_rng(8)
    for n, m, fn, full in ((3, 5, tria35, True), (2, 4, tria24, False)):
        for trial in range(3000):
            a = rng.normal(size=(n, m)) * 10.0 ** rng.integers(-8, 4)
            kind = trial % 6
            if kind == 1:
                a[rng.integers(n)] = 0.0  # a zero row
            elif kind == 2:
                a[:, rng.integers(m)] = 0.0  # a zero column
            elif kind == 3:
                a[0, 1:] = 0.0  # already triangular in the first row
            elif kind == 4:
                a[np.tril_indices(n, 0, m)] *= -1.0  # negative diagonal
            elif kind == 5:
                a[:] = 0.0
                a[n - 1, n - 1] = 3.0
            ref = a.copy()
            kn.tria_inplace(ref, n)
            got = fn(*a.ravel().tolist())
            want = [ref[r, c] for r in range(n) for c in range(n if full else r + 1)]
            assert np.array_equal(np.array(got), np.array(want)), (n, trial, a)
