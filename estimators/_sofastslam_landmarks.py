"""Compiled (numba) pieces of SOFastSLAM's observation step shared with, or run after, the pose proposal
of ``estimators._sofastslam_kernels`` (split out of it, which re-exports :func:`gain2`): the gain row,
the DD2 columns of one perturbation pair, and the landmark stage given the sampled pose (the
landmark's DD2 points and square-root update, eqs. 28-34, and a new landmark's initialisation,
eqs. 35-37). Equation numbers follow the paper's as restated in docs/equivariant.md and
docs/design.md ("Estimators").

The helpers are ``inline="always"`` (inlined into the kernels that call them, as before the split:
the same operations in the same order, so the same numbers); ``cache=True`` as every kernel.
"""

from __future__ import annotations

import math

from numba import njit

from . import kernels as kn
from ._small_angle import atan2_small
from ._small_tria import tria24

__all__ = ["gain2", "pair_columns", "landmark_columns", "landmark_evals", "landmark_update", "landmark_init"]


@njit(cache=True, nogil=True)
def gain2(q00, q10, q11, p0, p1):
    """Row of K = P_xy (L L^T)^-1 for one row (p0, p1) of P_xy (two triangular solves)."""
    t0 = p0 / q00
    t1 = (p1 - q10 * t0) / q11
    k1 = t1 / q11
    k0 = (t0 - q10 * k1) / q00
    return k0, k1


@njit(cache=True, nogil=True, inline="always")
def pair_columns(dx0, dy0, g0r, dxp, dyp, dxm, dym, atp, b, c1, c2c, i2h, c2):
    """The Stirling columns of one perturbation pair (eqs. 11, 12, 15, 16 / 28-31): ``b[:, c1]`` first
    order, ``b[:, c2c]`` second order; returns the pair's sums of deviations (for the mean).

    ``v0 = (dx0, dy0)`` is the landmark seen from the centre (range ``g0r``), ``v+- = (dxp, dyp)``,
    ``(dxm, dym)`` from the perturbed points, whose headings move by ``+-atp``. The bearing deviation is
    the angle from ``v0`` to ``v``, ``atan2(v0 x v, v0 . v)``, minus the heading change: the difference
    of the two bearings mod 2 pi without forming either (a small angle: ``_small_angle.atan2_small``, a
    series instead of libm's general ``atan2``; it differs from the difference of the wrapped bearings
    only in rounding, and has none of its cancellation)."""
    dpr = math.sqrt(dxp * dxp + dyp * dyp) - g0r
    dmr = math.sqrt(dxm * dxm + dym * dym) - g0r
    dpb = kn.wrap(atan2_small(dx0 * dyp - dy0 * dxp, dx0 * dxp + dy0 * dyp) - atp)
    dmb = kn.wrap(atan2_small(dx0 * dym - dy0 * dxm, dx0 * dxm + dy0 * dym) + atp)
    b[0, c1] = (dpr - dmr) * i2h
    b[1, c1] = (dpb - dmb) * i2h
    b[0, c2c] = c2 * (dpr + dmr)
    b[1, c2c] = c2 * (dpb + dmb)
    return dpr + dmr, dpb + dmb


@njit(cache=True, nogil=True, inline="always")
def landmark_columns(b, c1, c2c, px, py, pt, mx, my, ex, ey, g0r, g0b, i2h, c2):
    """:func:`pair_columns` of the landmark perturbation ``m +- (ex, ey)`` seen from pose ``(px, py, pt)``."""
    dx0 = mx - px
    dy0 = my - py
    dxp, dyp, dxm, dym = (mx + ex) - px, (my + ey) - py, (mx - ex) - px, (my - ey) - py
    return pair_columns(dx0, dy0, g0r, dxp, dyp, dxm, dym, 0.0, b, c1, c2c, i2h, c2)


@njit(cache=True, nogil=True, inline="always")
def landmark_evals(i, s, px, py, pt, lm_mean, lm_sqrt, sr, sb, h, B2, Y2):
    """The DD2 points of landmark ``s`` of particle ``i`` seen from the sampled pose (eqs. 28-31):
    ``B2[i]`` = [S_ym1 (2), S_R (2), S_ym2 (2)], ``Y2[i]`` the predicted observation."""
    c2 = math.sqrt(h * h - 1.0) / (2.0 * h * h)
    i2h = 1.0 / (2.0 * h)
    i2h2 = 1.0 / (2.0 * h * h)
    b2 = B2[i]
    mx = lm_mean[i, s, 0]
    my = lm_mean[i, s, 1]
    g0r, g0b = kn.observe(px, py, pt, mx, my)
    e00 = h * lm_sqrt[i, s, 0, 0]
    e10 = h * lm_sqrt[i, s, 1, 0]
    sumr, sumb = landmark_columns(b2, 0, 4, px, py, pt, mx, my, e00, e10, g0r, g0b, i2h, c2)
    sr_, sb_ = landmark_columns(b2, 1, 5, px, py, pt, mx, my, 0.0, h * lm_sqrt[i, s, 1, 1], g0r, g0b, i2h, c2)
    sumr += sr_
    sumb += sb_
    b2[0, 2] = sr
    b2[1, 2] = 0.0
    b2[0, 3] = 0.0
    b2[1, 3] = sb
    Y2[i, 0] = g0r + sumr * i2h2
    Y2[i, 1] = kn.wrap(g0b + sumb * i2h2)


@njit(cache=True, nogil=True, inline="always")
def landmark_update(i, s, zr, zb, lm_mean, lm_sqrt, B2, Y2, a2, pv):
    """The update of landmark ``s`` of particle ``i`` by ``(zr, zb)`` from :func:`landmark_evals` (eqs. 32-34)."""
    b2 = B2[i]
    g00 = 0.0
    g01 = 0.0
    g11 = 0.0
    for c in range(2, 6):
        g00 += b2[0, c] * b2[0, c]
        g01 += b2[0, c] * b2[1, c]
        g11 += b2[1, c] * b2[1, c]
    f00 = g00 + b2[0, 0] * b2[0, 0] + b2[0, 1] * b2[0, 1]
    f01 = g01 + b2[0, 0] * b2[1, 0] + b2[0, 1] * b2[1, 1]
    f11 = g11 + b2[1, 0] * b2[1, 0] + b2[1, 1] * b2[1, 1]
    q00, q10, q11 = kn.chol2(f00, f01, f11)
    lg00, lg10, lg11 = kn.chol2(g00, g01, g11)
    e0 = zr - Y2[i, 0]
    e1 = kn.wrap(zb - Y2[i, 1])
    for r in range(2):
        p0 = 0.0
        p1 = 0.0
        for c in range(r + 1):
            lc = lm_sqrt[i, s, r, c]
            p0 += lc * b2[0, c]
            p1 += lc * b2[1, c]
        k0, k1 = gain2(q00, q10, q11, p0, p1)
        pv[r] = k0 * e0 + k1 * e1
        for c in range(2):
            a2[r, c] = lm_sqrt[i, s, r, c] - (k0 * b2[0, c] + k1 * b2[1, c])
        a2[r, 2] = k0 * lg00 + k1 * lg10
        a2[r, 3] = k1 * lg11
    lm_mean[i, s, 0] = lm_mean[i, s, 0] + pv[0]
    lm_mean[i, s, 1] = lm_mean[i, s, 1] + pv[1]
    t00, t10, t11 = tria24(a2[0, 0], a2[0, 1], a2[0, 2], a2[0, 3], a2[1, 0], a2[1, 1], a2[1, 2], a2[1, 3])
    lm_sqrt[i, s, 0, 0] = t00
    lm_sqrt[i, s, 0, 1] = 0.0
    lm_sqrt[i, s, 1, 0] = t10
    lm_sqrt[i, s, 1, 1] = t11


@njit(cache=True, nogil=True, inline="always")
def landmark_init(i, s, px, py, pt, zr, zb, lm_mean, lm_sqrt, sr, sb, h, ai):
    """New landmark ``s`` of particle ``i``: DD2 transform of the inverse observation model (eqs. 35-37)."""
    c2 = math.sqrt(h * h - 1.0) / (2.0 * h * h)
    i2h = 1.0 / (2.0 * h)
    i2h2 = 1.0 / (2.0 * h * h)
    f0x, f0y = kn.observe_inverse(px, py, pt, zr, zb)
    sumx = 0.0
    sumy = 0.0
    for c in range(2):
        dr = h * sr if c == 0 else 0.0
        db = h * sb if c == 1 else 0.0
        fpx, fpy = kn.observe_inverse(px, py, pt, zr + dr, zb + db)
        fmx, fmy = kn.observe_inverse(px, py, pt, zr - dr, zb - db)
        dpx = fpx - f0x
        dpy = fpy - f0y
        dmx = fmx - f0x
        dmy = fmy - f0y
        ai[0, c] = (dpx - dmx) * i2h
        ai[1, c] = (dpy - dmy) * i2h
        ai[0, 2 + c] = c2 * (dpx + dmx)
        ai[1, 2 + c] = c2 * (dpy + dmy)
        sumx += dpx + dmx
        sumy += dpy + dmy
    lm_mean[i, s, 0] = f0x + sumx * i2h2
    lm_mean[i, s, 1] = f0y + sumy * i2h2
    # tria(ai) = Cholesky factor of ai ai^T (positive definite for r > 0)
    l00, l10, l11 = kn.chol2(
        ai[0, 0] * ai[0, 0] + ai[0, 1] * ai[0, 1] + ai[0, 2] * ai[0, 2] + ai[0, 3] * ai[0, 3],
        ai[0, 0] * ai[1, 0] + ai[0, 1] * ai[1, 1] + ai[0, 2] * ai[1, 2] + ai[0, 3] * ai[1, 3],
        ai[1, 0] * ai[1, 0] + ai[1, 1] * ai[1, 1] + ai[1, 2] * ai[1, 2] + ai[1, 3] * ai[1, 3],
    )
    lm_sqrt[i, s, 0, 0] = l00
    lm_sqrt[i, s, 0, 1] = 0.0
    lm_sqrt[i, s, 1, 0] = l10
    lm_sqrt[i, s, 1, 1] = l11
