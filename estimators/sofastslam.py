"""SOFastSLAM: FastSLAM with the square-root second-order central difference filter (DD2).

Dai, Xu, Li, "Second order central difference particle filter FastSLAM algorithm",
Control Theory & Applications 35(9), 2018 (see ``shared/docs/sofastslam.md``). Per particle:

1. ``predict``: DD2 time update of the pose (eqs. 9, 10, 13, 14, 17-19) with the control noise
   entering non-additively through the motion model; the particle carries the lower-triangular
   square root of its pose covariance (``ps.extra["pose_sqrt"]``, (M, 3, 3)) between epochs.
2. ``update``: for each observed landmark the particle already has, a DD2 measurement update of
   the pose (eqs. 11, 12, 15, 16, 20-26) whose noise is ``[landmark offset; measurement noise]``
   with square root ``blkdiag(S_m, S_R)`` (the landmark uncertainty as non-additive noise);
   the weight gains ``log N(z - z_pred; 0, S_y S_y^T)`` (eq. 27) for each such landmark;
   the pose is then sampled from ``N(x, S_x S_x^T)`` and its covariance reset to zero
   (also when only new landmarks are seen, as FastSLAM 2.0 does).
3. Landmarks: DD2 measurement update of each observed landmark given the sampled pose
   (eqs. 28-34, square-root form); new landmarks by the DD2 transform of the inverse
   observation model of ``z ~ N(z, R)`` (eqs. 35-37).
4. Resample when ``N_eff < resample_threshold * M``.

Two backends compute the same thing (``config.options["backend"]``): ``"numba"`` (default),
compiled per-particle kernels (Householder triangularisation per particle, hoisted shared
sines/cosines of the control for the bicycle model), and ``"numpy"``, the reference built on
``estimators.dd2``. Both draw the same random numbers from the injected Generator in the same
order (one ``standard_normal((M, 3))`` per non-empty epoch; resampling uniforms), so they agree
to rounding. Options: ``backend``, ``h`` (Stirling step, default sqrt(3)).
"""

from __future__ import annotations

import logging
import math

import numpy as np
from numba import njit
from numpy.typing import NDArray

from . import association as da
from . import dd2
from . import kernels as kn
from . import particles as pc
from .angles import wrap
from .base import FilterConfig, ParticleEstimator
from .models import motion as motion_np
from .models import observe as observe_np
from .models import observe_inverse as observe_inverse_np

__all__ = ["SOFastSLAM"]

log = logging.getLogger(__name__)

Array = NDArray[np.float64]


# --------------------------------------------------------------------------------------------
# compiled kernels
# --------------------------------------------------------------------------------------------


@njit(cache=True, nogil=True)
def _predict_kernel(poses, sx, code, prm, u, sw, dt, h, a):
    """DD2 time update of every particle's pose and pose square root, in place (eqs. 9-19).

    ``u`` (3,) control (zero-padded), ``sw`` (nw,) control noise std (diagonal S_w),
    ``a`` (3, 2 (3 + nw)) scratch. Column layout ``[S_xx1, S_xw1, S_xx2, S_xw2]``.
    """
    m = poses.shape[0]
    nw = sw.shape[0]
    c2 = math.sqrt(h * h - 1.0) / (2.0 * h * h)
    i2h = 1.0 / (2.0 * h)
    i2h2 = 1.0 / (2.0 * h * h)
    u0 = u[0]
    u1 = u[1]
    u2 = u[2]
    o2 = 3 + nw  # offset of the second-order block
    if code == 0:
        # bicycle: shared (hoisted) values of the control and its perturbations
        vdt = u0 * dt
        wb = prm[0]
        sg = math.sin(u1)
        dth0 = vdt * sg / wb
        dv = h * sw[0] * dt  # V perturbation times dt
        dg = h * sw[1]
        cdg = math.cos(dg)
        sdg = math.sin(dg)
        dthp = vdt * math.sin(u1 + dg) / wb - dth0
        dthm = vdt * math.sin(u1 - dg) / wb - dth0
        for i in range(m):
            px = poses[i, 0]
            py = poses[i, 1]
            pt = poses[i, 2]
            ang = u1 + pt
            C = math.cos(ang)
            S = math.sin(ang)
            sumx = 0.0
            sumy = 0.0
            sumt = 0.0
            for c in range(3):
                ax = h * sx[i, 0, c]
                ay = h * sx[i, 1, c]
                at = h * sx[i, 2, c]
                if at != 0.0:
                    cd = math.cos(at)
                    sd = math.sin(at)
                else:
                    cd = 1.0
                    sd = 0.0
                cp = C * cd - S * sd
                sp = S * cd + C * sd
                cm = C * cd + S * sd
                sm = S * cd - C * sd
                dpx = ax + vdt * (cp - C)
                dpy = ay + vdt * (sp - S)
                dpt = kn.wrap(at)
                dmx = -ax + vdt * (cm - C)
                dmy = -ay + vdt * (sm - S)
                dmt = kn.wrap(-at)
                a[0, c] = (dpx - dmx) * i2h
                a[1, c] = (dpy - dmy) * i2h
                a[2, c] = (dpt - dmt) * i2h
                a[0, o2 + c] = c2 * (dpx + dmx)
                a[1, o2 + c] = c2 * (dpy + dmy)
                a[2, o2 + c] = c2 * (dpt + dmt)
                sumx += dpx + dmx
                sumy += dpy + dmy
                sumt += dpt + dmt
            # speed: f is linear in V -> first order only
            a[0, 3] = dv * C / h
            a[1, 3] = dv * S / h
            a[2, 3] = dv * sg / wb / h
            a[0, o2 + 3] = 0.0
            a[1, o2 + 3] = 0.0
            a[2, o2 + 3] = 0.0
            # steer
            cp = C * cdg - S * sdg
            sp = S * cdg + C * sdg
            cm = C * cdg + S * sdg
            sm = S * cdg - C * sdg
            dpx = vdt * (cp - C)
            dpy = vdt * (sp - S)
            dmx = vdt * (cm - C)
            dmy = vdt * (sm - S)
            a[0, 4] = (dpx - dmx) * i2h
            a[1, 4] = (dpy - dmy) * i2h
            a[2, 4] = (dthp - dthm) * i2h
            a[0, o2 + 4] = c2 * (dpx + dmx)
            a[1, o2 + 4] = c2 * (dpy + dmy)
            a[2, o2 + 4] = c2 * (dthp + dthm)
            sumx += dpx + dmx
            sumy += dpy + dmy
            sumt += dthp + dthm
            poses[i, 0] = px + vdt * C + sumx * i2h2
            poses[i, 1] = py + vdt * S + sumy * i2h2
            poses[i, 2] = kn.wrap(pt + dth0 + sumt * i2h2)
            kn.tria_inplace(a, 3)
            for r in range(3):
                for c in range(3):
                    sx[i, r, c] = a[r, c]
        return
    # generic model: evaluate the motion function at every DD2 point
    for i in range(m):
        px = poses[i, 0]
        py = poses[i, 1]
        pt = poses[i, 2]
        f0x, f0y, f0t = kn.motion(code, prm, px, py, pt, u0, u1, u2, dt)
        sumx = 0.0
        sumy = 0.0
        sumt = 0.0
        for c in range(3 + nw):
            if c < 3:
                ax = h * sx[i, 0, c]
                ay = h * sx[i, 1, c]
                at = h * sx[i, 2, c]
                fpx, fpy, fpt = kn.motion(code, prm, px + ax, py + ay, pt + at, u0, u1, u2, dt)
                fmx, fmy, fmt = kn.motion(code, prm, px - ax, py - ay, pt - at, u0, u1, u2, dt)
                col1 = c
                col2 = o2 + c
            else:
                q = c - 3
                d = h * sw[q]
                e0 = d if q == 0 else 0.0
                e1 = d if q == 1 else 0.0
                e2 = d if q == 2 else 0.0
                fpx, fpy, fpt = kn.motion(code, prm, px, py, pt, u0 + e0, u1 + e1, u2 + e2, dt)
                fmx, fmy, fmt = kn.motion(code, prm, px, py, pt, u0 - e0, u1 - e1, u2 - e2, dt)
                col1 = c
                col2 = o2 + c
            dpx = fpx - f0x
            dpy = fpy - f0y
            dpt = kn.wrap(fpt - f0t)
            dmx = fmx - f0x
            dmy = fmy - f0y
            dmt = kn.wrap(fmt - f0t)
            a[0, col1] = (dpx - dmx) * i2h
            a[1, col1] = (dpy - dmy) * i2h
            a[2, col1] = (dpt - dmt) * i2h
            a[0, col2] = c2 * (dpx + dmx)
            a[1, col2] = c2 * (dpy + dmy)
            a[2, col2] = c2 * (dpt + dmt)
            sumx += dpx + dmx
            sumy += dpy + dmy
            sumt += dpt + dmt
        poses[i, 0] = f0x + sumx * i2h2
        poses[i, 1] = f0y + sumy * i2h2
        poses[i, 2] = kn.wrap(f0t + sumt * i2h2)
        kn.tria_inplace(a, 3)
        for r in range(3):
            for c in range(3):
                sx[i, r, c] = a[r, c]


@njit(cache=True, nogil=True)
def _gain2(q00, q10, q11, p0, p1):
    """Row of K = P_xy (L L^T)^-1 for one row (p0, p1) of P_xy (two triangular solves)."""
    t0 = p0 / q00
    t1 = (p1 - q10 * t0) / q11
    k1 = t1 / q11
    k0 = (t0 - q10 * k1) / q00
    return k0, k1


@njit(cache=True, nogil=True)
def _update_kernel(poses, sx, lm_mean, lm_sqrt, lm_count, kind, slot, z, sr, sb, normals, h, loglik, nis):
    """SOFastSLAM observation step for every particle, in place (eqs. 11-16, 20-37).

    ``kind``/``slot`` (M, k) from the association (1 known, 2 new with its slot allocated,
    0 ignored); ``normals`` (M, 3) pre-drawn standard normals for the pose sample;
    outputs ``loglik`` (M,) (eq. 27 summed over known landmarks) and ``nis`` (M, k).
    """
    m = poses.shape[0]
    k = z.shape[0]
    c2 = math.sqrt(h * h - 1.0) / (2.0 * h * h)
    i2h = 1.0 / (2.0 * h)
    i2h2 = 1.0 / (2.0 * h * h)
    b = np.empty((2, 12))  # [S_yx1 (3), S_ym1 (2), S_R (2), S_yx2 (3), S_ym2 (2)]
    w = np.empty((2, 12))
    a3 = np.empty((3, 12))
    b2 = np.empty((2, 6))  # [S_yx1 (2), S_R (2), S_yx2 (2)]
    w2 = np.empty((2, 6))
    a2 = np.empty((2, 6))
    ai = np.empty((2, 4))
    pv = np.empty(3)
    for i in range(m):
        ll = 0.0
        sample = False
        px = poses[i, 0]
        py = poses[i, 1]
        pt = poses[i, 2]
        for j in range(k):
            nis[i, j] = np.nan
            if kind[i, j] == 2:
                sample = True
            if kind[i, j] != 1:
                continue
            sample = True
            s = slot[i, j]
            mx = lm_mean[i, s, 0]
            my = lm_mean[i, s, 1]
            l00 = lm_sqrt[i, s, 0, 0]
            l10 = lm_sqrt[i, s, 1, 0]
            l11 = lm_sqrt[i, s, 1, 1]
            g0r, g0b = kn.observe(px, py, pt, mx, my)
            sumr = 0.0
            sumb = 0.0
            for c in range(3):  # pose perturbations
                ax = h * sx[i, 0, c]
                ay = h * sx[i, 1, c]
                at = h * sx[i, 2, c]
                gpr, gpb = kn.observe(px + ax, py + ay, pt + at, mx, my)
                gmr, gmb = kn.observe(px - ax, py - ay, pt - at, mx, my)
                dpr = gpr - g0r
                dpb = kn.wrap(gpb - g0b)
                dmr = gmr - g0r
                dmb = kn.wrap(gmb - g0b)
                b[0, c] = (dpr - dmr) * i2h
                b[1, c] = (dpb - dmb) * i2h
                b[0, 7 + c] = c2 * (dpr + dmr)
                b[1, 7 + c] = c2 * (dpb + dmb)
                sumr += dpr + dmr
                sumb += dpb + dmb
            for c in range(2):  # landmark perturbations (non-additive noise)
                ex = h * l00 if c == 0 else 0.0
                ey = h * l10 if c == 0 else h * l11
                gpr, gpb = kn.observe(px, py, pt, mx + ex, my + ey)
                gmr, gmb = kn.observe(px, py, pt, mx - ex, my - ey)
                dpr = gpr - g0r
                dpb = kn.wrap(gpb - g0b)
                dmr = gmr - g0r
                dmb = kn.wrap(gmb - g0b)
                b[0, 3 + c] = (dpr - dmr) * i2h
                b[1, 3 + c] = (dpb - dmb) * i2h
                b[0, 10 + c] = c2 * (dpr + dmr)
                b[1, 10 + c] = c2 * (dpb + dmb)
                sumr += dpr + dmr
                sumb += dpb + dmb
            b[0, 5] = sr
            b[1, 5] = 0.0
            b[0, 6] = 0.0
            b[1, 6] = sb
            yr = g0r + sumr * i2h2
            yb = kn.wrap(g0b + sumb * i2h2)
            for r in range(2):
                for c in range(12):
                    w[r, c] = b[r, c]
            kn.tria_inplace(w, 2)
            q00 = w[0, 0]
            q10 = w[1, 0]
            q11 = w[1, 1]
            e0 = z[j, 0] - yr
            e1 = kn.wrap(z[j, 1] - yb)
            y0 = e0 / q00
            y1 = (e1 - q10 * y0) / q11
            nis[i, j] = y0 * y0 + y1 * y1
            ll += kn.gauss_loglik2(q00, q10, q11, e0, e1)
            # gain K (3, 2) = S_x S_yx1^T (S_y S_y^T)^-1, then the square-root update
            for r in range(3):
                p0 = 0.0
                p1 = 0.0
                for c in range(r + 1):
                    p0 += sx[i, r, c] * b[0, c]
                    p1 += sx[i, r, c] * b[1, c]
                k0, k1 = _gain2(q00, q10, q11, p0, p1)
                pv[r] = k0 * e0 + k1 * e1
                for c in range(12):
                    kb = k0 * b[0, c] + k1 * b[1, c]
                    if c < 3:
                        a3[r, c] = sx[i, r, c] - kb
                    else:
                        a3[r, c] = kb
            px += pv[0]
            py += pv[1]
            pt = kn.wrap(pt + pv[2])
            kn.tria_inplace(a3, 3)
            for r in range(3):
                for c in range(3):
                    sx[i, r, c] = a3[r, c]
        if sample:
            n0 = normals[i, 0]
            n1 = normals[i, 1]
            n2 = normals[i, 2]
            px += sx[i, 0, 0] * n0
            py += sx[i, 1, 0] * n0 + sx[i, 1, 1] * n1
            pt = kn.wrap(pt + sx[i, 2, 0] * n0 + sx[i, 2, 1] * n1 + sx[i, 2, 2] * n2)
            for r in range(3):
                for c in range(3):
                    sx[i, r, c] = 0.0
        poses[i, 0] = px
        poses[i, 1] = py
        poses[i, 2] = pt
        loglik[i] = ll
        # landmarks given the sampled pose
        for j in range(k):
            s = slot[i, j]
            if kind[i, j] == 1:
                mx = lm_mean[i, s, 0]
                my = lm_mean[i, s, 1]
                l00 = lm_sqrt[i, s, 0, 0]
                l10 = lm_sqrt[i, s, 1, 0]
                l11 = lm_sqrt[i, s, 1, 1]
                g0r, g0b = kn.observe(px, py, pt, mx, my)
                sumr = 0.0
                sumb = 0.0
                for c in range(2):
                    ex = h * l00 if c == 0 else 0.0
                    ey = h * l10 if c == 0 else h * l11
                    gpr, gpb = kn.observe(px, py, pt, mx + ex, my + ey)
                    gmr, gmb = kn.observe(px, py, pt, mx - ex, my - ey)
                    dpr = gpr - g0r
                    dpb = kn.wrap(gpb - g0b)
                    dmr = gmr - g0r
                    dmb = kn.wrap(gmb - g0b)
                    b2[0, c] = (dpr - dmr) * i2h
                    b2[1, c] = (dpb - dmb) * i2h
                    b2[0, 4 + c] = c2 * (dpr + dmr)
                    b2[1, 4 + c] = c2 * (dpb + dmb)
                    sumr += dpr + dmr
                    sumb += dpb + dmb
                b2[0, 2] = sr
                b2[1, 2] = 0.0
                b2[0, 3] = 0.0
                b2[1, 3] = sb
                yr = g0r + sumr * i2h2
                yb = kn.wrap(g0b + sumb * i2h2)
                for r in range(2):
                    for c in range(6):
                        w2[r, c] = b2[r, c]
                kn.tria_inplace(w2, 2)
                q00 = w2[0, 0]
                q10 = w2[1, 0]
                q11 = w2[1, 1]
                e0 = z[j, 0] - yr
                e1 = kn.wrap(z[j, 1] - yb)
                for r in range(2):
                    p0 = 0.0
                    p1 = 0.0
                    for c in range(r + 1):
                        lc = lm_sqrt[i, s, r, c]
                        p0 += lc * b2[0, c]
                        p1 += lc * b2[1, c]
                    k0, k1 = _gain2(q00, q10, q11, p0, p1)
                    pv[r] = k0 * e0 + k1 * e1
                    for c in range(6):
                        kb = k0 * b2[0, c] + k1 * b2[1, c]
                        if c < 2:
                            a2[r, c] = lm_sqrt[i, s, r, c] - kb
                        else:
                            a2[r, c] = kb
                lm_mean[i, s, 0] = mx + pv[0]
                lm_mean[i, s, 1] = my + pv[1]
                kn.tria_inplace(a2, 2)
                lm_sqrt[i, s, 0, 0] = a2[0, 0]
                lm_sqrt[i, s, 0, 1] = 0.0
                lm_sqrt[i, s, 1, 0] = a2[1, 0]
                lm_sqrt[i, s, 1, 1] = a2[1, 1]
                lm_count[i, s] += 1
            elif kind[i, j] == 2:
                zr = z[j, 0]
                zb = z[j, 1]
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
                kn.tria_inplace(ai, 2)
                lm_sqrt[i, s, 0, 0] = ai[0, 0]
                lm_sqrt[i, s, 0, 1] = 0.0
                lm_sqrt[i, s, 1, 0] = ai[1, 0]
                lm_sqrt[i, s, 1, 1] = ai[1, 1]


# --------------------------------------------------------------------------------------------
# plain numpy reference (estimators.dd2)
# --------------------------------------------------------------------------------------------


def _gauss_loglik_sqrt(sy: Array, e: Array) -> tuple[Array, Array]:
    """``log N(e; 0, S S^T)`` and the NIS for batched 2-vectors (eq. 27)."""
    y = dd2._solve_lower(sy, e[..., None])[..., 0]
    nis = (y * y).sum(-1)
    logdet = np.log(np.abs(sy[..., 0, 0] * sy[..., 1, 1]))
    return -0.5 * nis - logdet - np.log(2.0 * np.pi), nis


def predict_numpy(
    poses: Array, sx: Array, model: str, params: dict, u: Array, sw: Array, dt: float, h: float
) -> tuple[Array, Array]:
    """Reference DD2 time update (eqs. 9, 10, 13, 14, 17-19) over all particles."""

    def f(x: Array, w: Array) -> Array:
        return motion_np(model, x, u + w, dt, params)

    return dd2.dd2_time_update(f, poses, sx, np.diag(sw), h, angle_out=(2,))


def update_numpy(
    poses: Array,
    sx: Array,
    lm_mean: Array,
    lm_sqrt: Array,
    lm_count: NDArray[np.int64],
    kind: NDArray[np.int8],
    slot: NDArray[np.int64],
    z: Array,
    sr: float,
    sb: float,
    normals: Array,
    h: float,
) -> tuple[Array, Array]:
    """Reference SOFastSLAM observation step on top of ``estimators.dd2``; arrays updated in place.

    Returns ``(loglik (M,), nis (M, k))``.
    """
    m, k = kind.shape
    srt = np.diag([sr, sb])
    loglik = np.zeros(m)
    nis = np.full((m, k), np.nan)
    for j in range(k):
        rows = np.flatnonzero(kind[:, j] == da.KNOWN)
        if rows.size == 0:
            continue
        s = slot[rows, j]
        lm = lm_mean[rows, s]
        sv = np.zeros((rows.size, 4, 4))
        sv[:, :2, :2] = lm_sqrt[rows, s]
        sv[:, 2:, 2:] = srt

        def g(x: Array, v: Array, lm: Array = lm) -> Array:
            out = observe_np(x, lm[:, None, :] + v[..., :2])
            return out + v[..., 2:]

        xn, sxn, _, sy, innov = dd2.dd2_measurement_update(g, poses[rows], sx[rows], sv, z[j], h, (2,), (1,))
        ll, ni = _gauss_loglik_sqrt(sy, innov)
        loglik[rows] += ll
        nis[rows, j] = ni
        poses[rows] = xn
        sx[rows] = sxn
    samp = np.flatnonzero(((kind == da.KNOWN) | (kind == da.NEW)).any(axis=1))
    if samp.size:
        d = (sx[samp] @ normals[samp, :, None])[..., 0]
        poses[samp] = poses[samp] + d
        poses[samp, 2] = wrap(poses[samp, 2])
        sx[samp] = 0.0
    for j in range(k):
        rows = np.flatnonzero(kind[:, j] == da.KNOWN)
        if rows.size:
            s = slot[rows, j]
            xs = poses[rows]

            def gl(mm: Array, v: Array, xs: Array = xs) -> Array:
                return observe_np(xs[:, None, :], mm) + v

            mn, smn, _, _, _ = dd2.dd2_measurement_update(gl, lm_mean[rows, s], lm_sqrt[rows, s], srt, z[j], h, (), (1,))
            lm_mean[rows, s] = mn
            lm_sqrt[rows, s] = smn
            lm_count[rows, s] += 1
        rows = np.flatnonzero(kind[:, j] == da.NEW)
        if rows.size:
            s = slot[rows, j]
            xs = poses[rows]

            def finv(zz: Array, w: Array, xs: Array = xs) -> Array:
                return observe_inverse_np(xs[:, None, :], zz)

            zz = np.broadcast_to(z[j], (rows.size, 2))
            mn, smn = dd2.dd2_time_update(finv, zz, np.broadcast_to(srt, (rows.size, 2, 2)), np.zeros((0, 0)), h)
            lm_mean[rows, s] = mn
            lm_sqrt[rows, s] = smn
    return loglik, nis


# --------------------------------------------------------------------------------------------
# the estimator
# --------------------------------------------------------------------------------------------


class SOFastSLAM(ParticleEstimator):
    """SOFastSLAM (see the module docstring); ``SOFastSLAM(config, rng)``."""

    name = "sofastslam"

    def __init__(self, config: FilterConfig, rng: np.random.Generator) -> None:
        opts = dict(config.options)
        self.backend = str(opts.get("backend", "numba"))
        if self.backend not in ("numba", "numpy"):
            raise ValueError(f"backend must be 'numba' or 'numpy', got {self.backend!r}")
        self.h = float(opts.get("h", dd2.H_DEFAULT))
        if not self.h > 1.0:
            raise ValueError("DD2 step h must be > 1")
        self._nw = int(np.asarray(config.control_noise).shape[0])
        self._sw = np.ascontiguousarray(config.control_noise, dtype=np.float64)
        self._u = np.zeros(3)
        if self.backend == "numba":
            self._code = kn.motion_code(config.motion_model)
            self._prm = kn.motion_params(config.motion_model, config.motion_params)
            self._work = np.zeros((3, 2 * (3 + self._nw)))
        super().__init__(config, rng)

    def _extra_arrays(self, m: int) -> dict[str, np.ndarray]:
        # Particles start as points: exactly at the initial pose, or drawn from the prior.
        return {"pose_sqrt": np.zeros((m, 3, 3))}

    def predict(self, control: Array, dt: float) -> None:
        """DD2 time update per particle (paper eqs. 9, 10, 13, 14, 17-19)."""
        if dt <= 0.0 and self.config.motion_model != "odometry":
            return
        ps = self.ps
        sx = ps.extra["pose_sqrt"]
        if self.backend == "numba":
            u = self._u
            u[: self._nw] = control
            _predict_kernel(ps.poses, sx, self._code, self._prm, u, self._sw, float(dt), self.h, self._work)
        else:
            c = self.config
            ps.poses, ps.extra["pose_sqrt"] = predict_numpy(
                ps.poses, sx, c.motion_model, c.motion_params, np.asarray(control, float), self._sw, float(dt), self.h
            )

    def update(self, z: Array, ids: NDArray[np.int64] | None) -> None:
        """Proposal, sampling, weight (eq. 27), landmark updates (eqs. 28-37), resampling."""
        c = self.config
        ps = self.ps
        z = np.ascontiguousarray(np.asarray(z, dtype=np.float64).reshape(-1, 2))
        k = z.shape[0]
        if k == 0:
            self._last_nis = np.zeros(0)
            if c.prune_misses > 0:
                e = np.zeros((ps.m, 0), dtype=np.int8)
                da.update_misses(ps, e, e.astype(np.int64), c.max_range_m, c.fov_rad, c.prune_misses, c.prune_max_count)
            pc.record_history(ps)
            return
        known = self.use_known(ids)
        if known:
            kind, slot = da.associate_known(ps, np.asarray(ids, dtype=np.int64))
        else:
            kind, slot = da.associate_ml(
                ps, z, c.sigma_range_m, c.sigma_bearing_rad, c.gate_chi2, c.new_landmark_chi2, ps.extra["pose_sqrt"]
            )
        full = (kind == da.NEW) & (ps.n_lm[:, None] >= c.max_landmarks)
        if full.any():
            kind[full] = da.OUTLIER
        slot = da.allocate_new(ps, kind, slot, np.asarray(ids, dtype=np.int64) if known else None)
        normals = self.rng.standard_normal((ps.m, 3))
        # The NIS is reported for the particle that had the highest weight *before* this epoch: the
        # highest-weight one after weighting by the same innovations is selected for small ones
        # (mean NIS ~1.4 instead of 2 on the test bed, for every estimator).
        best = pc.best_index(ps)
        if self.backend == "numba":
            loglik = np.empty(ps.m)
            nis = np.empty((ps.m, k))
            _update_kernel(
                ps.poses, ps.extra["pose_sqrt"], ps.lm_mean, ps.lm_sqrt, ps.lm_count, kind, slot, z,
                c.sigma_range_m, c.sigma_bearing_rad, normals, self.h, loglik, nis,
            )  # fmt: skip
        else:
            loglik, nis = update_numpy(
                ps.poses, ps.extra["pose_sqrt"], ps.lm_mean, ps.lm_sqrt, ps.lm_count, kind, slot, z,
                c.sigma_range_m, c.sigma_bearing_rad, normals, self.h,
            )  # fmt: skip
        ps.log_weights += loglik
        pc.normalise(ps)
        self._last_nis = nis[best][kind[best] == da.KNOWN]
        if c.prune_misses > 0:
            da.update_misses(ps, kind, slot, c.max_range_m, c.fov_rad, c.prune_misses, c.prune_max_count)
        pc.maybe_resample(ps, self.rng, c.resample_threshold, c.resampler)
        pc.record_history(ps)
