"""DD2 (estimators.dd2): Kalman equivalence on linear-Gaussian models, exactness for quadratics,
square-root factors, angle handling."""

from __future__ import annotations

import math

import numpy as np

from estimators.angles import wrap
from estimators.dd2 import cho_solve_batched, dd2_measurement_update, dd2_time_update, triangularise

RNG = np.random.default_rng(11)


def _spd_sqrt(n: int, batch: tuple[int, ...] = ()) -> np.ndarray:
    a = RNG.normal(size=batch + (n, n))
    return np.linalg.cholesky(a @ np.swapaxes(a, -1, -2) + 0.2 * np.eye(n))


def test_triangularise_batched_reproduces_covariance_and_is_lower_pd() -> None:
    a = RNG.normal(size=(7, 3, 10))
    s = triangularise(a)
    np.testing.assert_allclose(s @ np.swapaxes(s, -1, -2), a @ np.swapaxes(a, -1, -2), atol=1e-12)
    assert np.all(np.triu(s, 1) == 0.0)
    assert np.all(np.diagonal(s, axis1=-2, axis2=-1) > 0.0)
    z = triangularise(np.zeros((2, 3, 5)))
    assert np.all(z == 0.0)
    narrow = RNG.normal(size=(3, 2))  # fewer columns than rows: a rank-2 factor
    s2 = triangularise(narrow)
    np.testing.assert_allclose(s2 @ s2.T, narrow @ narrow.T, atol=1e-12)


def test_cho_solve_batched() -> None:
    low = _spd_sqrt(3, (5,))
    b = RNG.normal(size=(5, 3, 2))
    x = cho_solve_batched(low, b)
    np.testing.assert_allclose(low @ np.swapaxes(low, -1, -2) @ x, b, atol=1e-10)


def test_time_update_linear_equals_kalman() -> None:
    nx, nw, batch = 3, 2, (4,)
    a = RNG.normal(size=(nx, nx))
    bm = RNG.normal(size=(nx, nw))
    c = RNG.normal(size=nx)
    x = RNG.normal(size=batch + (nx,))
    sx = _spd_sqrt(nx, batch)
    sw = _spd_sqrt(nw)

    def f(xx: np.ndarray, ww: np.ndarray) -> np.ndarray:
        return xx @ a.T + ww @ bm.T + c

    xm, sm = dd2_time_update(f, x, sx, sw)
    p = sx @ np.swapaxes(sx, -1, -2)
    q = sw @ sw.T
    np.testing.assert_allclose(xm, x @ a.T + c, atol=1e-9)
    np.testing.assert_allclose(sm @ np.swapaxes(sm, -1, -2), a @ p @ a.T + bm @ q @ bm.T, atol=1e-9)


def test_measurement_update_linear_equals_kalman() -> None:
    nx, ny, nv, batch = 3, 2, 2, (5,)
    hm = RNG.normal(size=(ny, nx))
    dm = RNG.normal(size=(ny, nv))
    x = RNG.normal(size=batch + (nx,))
    sx = _spd_sqrt(nx, batch)
    sv = _spd_sqrt(nv)
    y = RNG.normal(size=batch + (ny,))

    def g(xx: np.ndarray, vv: np.ndarray) -> np.ndarray:
        return xx @ hm.T + vv @ dm.T

    xn, sxn, ypred, sy, innov = dd2_measurement_update(g, x, sx, sv, y)
    p = sx @ np.swapaxes(sx, -1, -2)
    r = dm @ sv @ sv.T @ dm.T
    s = hm @ p @ hm.T + r
    k = p @ hm.T @ np.linalg.solve(s, np.eye(ny))
    np.testing.assert_allclose(ypred, x @ hm.T, atol=1e-9)
    np.testing.assert_allclose(sy @ np.swapaxes(sy, -1, -2), s, atol=1e-9)
    np.testing.assert_allclose(innov, y - ypred, atol=1e-12)
    np.testing.assert_allclose(xn, x + (k @ (y - x @ hm.T)[..., None])[..., 0], atol=1e-9)
    np.testing.assert_allclose(sxn @ np.swapaxes(sxn, -1, -2), p - k @ s @ np.swapaxes(k, -1, -2), atol=1e-9)
    assert np.all(np.diagonal(sxn, axis1=-2, axis2=-1) > 0)


def test_predicted_mean_exact_for_quadratic() -> None:
    nx, nw = 3, 2
    qa = RNG.normal(size=(nx, nx))
    qa = qa + qa.T
    qb = RNG.normal(size=(nw, nw))
    qb = qb + qb.T
    x = RNG.normal(size=nx)
    sx = _spd_sqrt(nx)
    sw = _spd_sqrt(nw)

    def f(xx: np.ndarray, ww: np.ndarray) -> np.ndarray:
        q1 = np.einsum("...i,ij,...j->...", xx, qa, xx) + np.einsum("...i,ij,...j->...", ww, qb, ww)
        q2 = xx[..., 0] * xx[..., 1] + 3.0 * ww[..., 0] - xx[..., 2] ** 2
        return np.stack([q1, q2], -1)

    mean, _ = dd2_time_update(f, x, sx, sw)
    p = sx @ sx.T
    q = sw @ sw.T
    e1 = x @ qa @ x + np.trace(qa @ p) + np.trace(qb @ q)
    e2 = x[0] * x[1] + p[0, 1] - (x[2] ** 2 + p[2, 2])
    np.testing.assert_allclose(mean, [e1, e2], rtol=1e-12, atol=1e-12)


def test_angle_outputs_straddling_pi() -> None:
    """A bearing near +-pi: wrapped and continuous output functions give the same update."""
    x = np.array([0.0, 0.0, 0.0])
    sx = np.diag([0.3, 0.3, 0.05])
    lm = np.array([-20.0, 0.01])  # directly behind: bearing ~ +pi
    sv = np.diag([0.1, math.radians(1.0)])

    def g_wrapped(xx: np.ndarray, vv: np.ndarray) -> np.ndarray:
        d = lm - xx[..., :2]
        b = wrap(np.arctan2(d[..., 1], d[..., 0]) - xx[..., 2] + vv[..., 1])
        return np.stack([np.hypot(d[..., 0], d[..., 1]) + vv[..., 0], b], -1)

    def g_cont(xx: np.ndarray, vv: np.ndarray) -> np.ndarray:
        d = lm - xx[..., :2]
        b = np.mod(np.arctan2(d[..., 1], d[..., 0]) - xx[..., 2] + vv[..., 1], 2 * math.pi)  # ~pi, no jump
        return np.stack([np.hypot(d[..., 0], d[..., 1]) + vv[..., 0], b], -1)

    y = np.array([20.05, -math.pi + 0.002])  # the measurement reported on the other side of the cut
    a = dd2_measurement_update(g_wrapped, x, sx, sv, y, angle_x=(2,), angle_y=(1,))
    b = dd2_measurement_update(g_cont, x, sx, sv, np.array([y[0], y[1] + 2 * math.pi]), angle_x=(2,), angle_y=(1,))
    np.testing.assert_allclose(a[0], b[0], atol=1e-9)
    np.testing.assert_allclose(a[1], b[1], atol=1e-9)
    np.testing.assert_allclose(a[3], b[3], atol=1e-9)
    assert abs(a[4][1]) < 0.1  # the innovation is wrapped, not ~2 pi
    # time update of a heading at +-pi: mean stays near pi, deviations do not jump
    sx2 = np.diag([0.1, 0.1, 0.2])

    def f(xx: np.ndarray, ww: np.ndarray) -> np.ndarray:
        out = xx.copy()
        out[..., 2] = wrap(xx[..., 2] + ww[..., 0])
        return out

    m, s = dd2_time_update(f, np.array([0.0, 0.0, math.pi - 0.01]), sx2, np.array([[0.05]]), angle_out=(2,))
    assert abs(wrap(m[2] - (math.pi - 0.01))) < 1e-12
    np.testing.assert_allclose((s @ s.T)[2, 2], 0.2**2 + 0.05**2, atol=1e-12)
