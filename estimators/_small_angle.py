"""``atan2(c, d)`` for the small angles of DD2's bearing deviations, without libm's general ``atan2``.

SOFastSLAM's observation step takes 12 of its 14 bearing evaluations per landmark and particle as
the angle between two nearby lines of sight, ``atan2(v0 x v, v0 . v)`` (docs/equivariant.md, "The
epoch update, lean by design"): a small angle in the right half-plane. libm's ``atan2`` serves
every quadrant and magnitude and was the largest single cost of the step (about 40-60 ns a call on
the development machine against a few ns of arithmetic). For ``d > 0`` and ``|c| <= d / 8``,
``atan(t)``, ``t = c / d``, is the Taylor series ``t - t^3/3 + t^5/5 - ...`` to ``t^19``: the first
term left out is below ``|t| * 2^-60`` (``t^2 <= 2^-6``), so the value differs from the correctly
rounded one by rounding only (the division and the last addition, at most 2 ulp measured,
``tests/test_kernels_small_angle.py``). Anything else goes to ``math.atan2``.

Written by hand because no maintained library offers a numba-callable small-argument arctangent;
the series' coefficients are the exact ``(-1)^k / (2k + 1)`` rounded to double.
"""

from __future__ import annotations

import math

from numba import njit

__all__ = ["atan2_small", "SMALL_RATIO"]

#: Largest ``|c| / d`` served by the series (beyond it: ``math.atan2``).
SMALL_RATIO = 0.125


@njit(cache=True, nogil=True, inline="always")
def atan2_small(c: float, d: float) -> float:
    """``math.atan2(c, d)`` to rounding; the series when ``d > 0`` and ``|c| <= d / 8``."""
    if d > 0.0 and abs(c) <= SMALL_RATIO * d:
        t = c / d
        t2 = t * t
        if t2 == 0.0:  # atan(t) = t to double precision; keeps the sign of a zero
            return t
        p = -1.0 / 19.0
        p = p * t2 + 1.0 / 17.0
        p = p * t2 - 1.0 / 15.0
        p = p * t2 + 1.0 / 13.0
        p = p * t2 - 1.0 / 11.0
        p = p * t2 + 1.0 / 9.0
        p = p * t2 - 1.0 / 7.0
        p = p * t2 + 1.0 / 5.0
        p = p * t2 - 1.0 / 3.0
        return t + t * (t2 * p)
    return math.atan2(c, d)
