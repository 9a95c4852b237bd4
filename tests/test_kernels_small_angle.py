"""``estimators._small_angle.atan2_small`` against libm's ``math.atan2``: rounding only inside the
series' range (small angles in the right half-plane, at most 1 ulp apart measured), libm's value
exactly outside it."""

from __future__ import annotations

import math

import numpy as np
from numba import njit

from estimators._small_angle import SMALL_RATIO, atan2_small


@njit(cache=True)
def _many(c, d, out):
    for i in range(c.shape[0]):
        out[i] = atan2_small(c[i], d[i])


def _ulps(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    return np.abs(a - b) / np.spacing(np.maximum(np.abs(b), np.finfo(float).tiny))


def test_series_range_within_one_ulp_of_libm() -> None:
    rng = np.random.default_rng(0)
    n = 400_000
    d = np.exp(rng.uniform(-20.0, 20.0, n))
    c = d * rng.uniform(-SMALL_RATIO, SMALL_RATIO, n)
    c[:100] = d[:100] * SMALL_RATIO  # the ends of the range
    c[100:200] = -d[100:200] * SMALL_RATIO
    c[200:250] = 0.0
    c[250:300] = -0.0
    c[300:400] = d[300:400] * 1e-300  # subnormal-sized angles
    out = np.empty(n)
    _many(c, d, out)
    ref = np.array([math.atan2(a, b) for a, b in zip(c.tolist(), d.tolist())])
    assert _ulps(out, ref).max() <= 1.0
    assert np.all(out[200:300] == 0.0)
    np.testing.assert_array_equal(np.signbit(out), np.signbit(ref))
    assert np.all(np.sign(out) == np.sign(ref))


def test_outside_the_series_range_is_libm_exactly() -> None:
    rng = np.random.default_rng(1)
    n = 100_000
    ang = rng.uniform(-math.pi, math.pi, n)
    r = np.exp(rng.uniform(-5.0, 5.0, n))
    c, d = r * np.sin(ang), r * np.cos(ang)
    outside = ~((d > 0) & (np.abs(c) <= SMALL_RATIO * d))
    c, d = c[outside], d[outside]
    c = np.concatenate([c, [0.0, -0.0, 1.0, -1.0, 0.0, np.nan, 1.0]])
    d = np.concatenate([d, [-1.0, -1.0, 0.0, 0.0, 0.0, 1.0, np.inf]])
    out = np.empty(c.shape[0])
    _many(c, d, out)
    ref = np.array([math.atan2(a, b) for a, b in zip(c.tolist(), d.tolist())])
    np.testing.assert_array_equal(out, ref)
    np.testing.assert_array_equal(np.signbit(out), np.signbit(ref))
