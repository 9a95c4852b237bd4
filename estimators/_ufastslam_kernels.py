"""Compiled per-particle kernels of UFastSLAM (Kim, Sakthivel & Chung, IEEE T-RO 24(4), 2008).

Each kernel loops over particles with scalar arithmetic and small preallocated work arrays
(no allocation inside the loop), using the shared helpers of ``estimators.kernels``. They
update the estimator's own state arrays **in place** (documented per kernel) and take every
random number pre-drawn from the injected ``numpy.random.Generator``. The plain-numpy
reference implementation of the same steps is in ``estimators.ufastslam`` (``*_numpy``),
built on ``estimators.unscented``; ``tests/test_ufastslam.py`` checks that both agree.

Sigma points follow Julier 2002 / Kim et al. eqs. 9-11 (``X_0 = mu``, ``X_i = mu + gamma S_i``,
``X_{n+i} = mu - gamma S_i``); the weights ``wm``, ``wc`` and ``gamma`` come from
``estimators.unscented.ut_weights``. Angle components of sigma-point images are taken as
deviations from the centre image ``Y_0``, wrapped (``Y_0 + wrap(Y_i - Y_0)``), before the
weighted sums: an unwrapped mean, never an arithmetic mean of raw angles. The time update
(:func:`ut_predict`) is in ``estimators._ufastslam_predict``, re-exported here.
"""

from __future__ import annotations

import numpy as np
from numba import njit

from . import kernels as kn
from ._ufastslam_predict import ut_predict

__all__ = ["ut_predict", "ut_proposal", "ut_landmark_update", "ut_new_landmarks"]


@njit(cache=True, nogil=True)
def _moments2(zs: np.ndarray, ns: int, wm: np.ndarray, wc: np.ndarray, angle: bool, dev: np.ndarray):
    """Mean ``(m0, m1)`` and covariance ``(c00, c01, c11)`` of 2-d images ``zs (ns, 2)``.

    Component 1 is an angle (bearing) when ``angle``. ``dev`` receives the deviations from the mean.
    """
    for s in range(ns):
        dev[s, 0] = zs[s, 0] - zs[0, 0]
        dev[s, 1] = kn.wrap(zs[s, 1] - zs[0, 1]) if angle else zs[s, 1] - zs[0, 1]
    d0 = 0.0
    d1 = 0.0
    for s in range(ns):
        d0 += wm[s] * dev[s, 0]
        d1 += wm[s] * dev[s, 1]
    m0 = zs[0, 0] + d0
    m1 = kn.wrap(zs[0, 1] + d1) if angle else zs[0, 1] + d1
    c00 = 0.0
    c01 = 0.0
    c11 = 0.0
    for s in range(ns):
        e0 = dev[s, 0] - d0
        e1 = dev[s, 1] - d1
        dev[s, 0] = e0
        dev[s, 1] = e1
        w = wc[s]
        c00 += w * e0 * e0
        c01 += w * e0 * e1
        c11 += w * e1 * e1
    return m0, m1, c00, c01, c11


@njit(cache=True, nogil=True)
def ut_proposal(
    poses: np.ndarray,
    pcov: np.ndarray,
    lm_mean: np.ndarray,
    lm_sqrt: np.ndarray,
    slots: np.ndarray,
    z: np.ndarray,
    r_cov: np.ndarray,
    gamma: float,
    wm: np.ndarray,
    wc: np.ndarray,
    normals: np.ndarray,
    log_w: np.ndarray,
    nis: np.ndarray,
) -> None:
    """Unscented proposal, weight and pose sample for every particle, in place (Kim et al. sec. III-B).

    For particle ``i`` and each observation ``q`` with ``slots[i, q] >= 0`` (a known landmark), in
    order: augment ``[x; m]`` with ``blkdiag(P, P_m)`` (n = 5), push the sigma points through
    the range-bearing model, ``z_hat``, ``S = P_zz + R``, ``P_xz``; Kalman update of the pose
    ``x += K v``, ``P -= K S K^T`` with ``K = P_xz S^-1`` and ``v = wrap(z - z_hat)``; add
    ``log N(v; 0, S)`` to ``log_w[i]`` (sequential updates at the running mean give the chain
    rule ``p(z_1..z_q) = prod p(z_j | z_<j)``) and the NIS ``v^T S^-1 v`` to ``nis[i, q]``
    (NaN for new landmarks). Finally the pose is sampled, ``x_s = x + chol(P) normals[i]``,
    and the pose covariance reset to zero (a sample has none). Overwrites ``poses``, ``pcov``,
    ``log_w`` (added to) and ``nis``.
    """
    m = poses.shape[0]
    nq = slots.shape[1]
    n = 5
    ns = 2 * n + 1
    zs = np.empty((ns, 2))
    dz = np.empty((ns, 2))
    lp = np.zeros((3, 3))
    xs = np.empty(3)
    p = np.empty((3, 3))
    pxz = np.empty((3, 2))
    r00 = r_cov[0, 0]
    r01 = r_cov[0, 1]
    r11 = r_cov[1, 1]
    for i in range(m):
        xs[0] = poses[i, 0]
        xs[1] = poses[i, 1]
        xs[2] = poses[i, 2]
        for a in range(3):
            for b in range(3):
                p[a, b] = pcov[i, a, b]
        ll = 0.0
        for q in range(nq):
            s = slots[i, q]
            if s < 0:
                nis[i, q] = np.nan
                continue
            kn.chol3(p, lp)
            mx = lm_mean[i, s, 0]
            my = lm_mean[i, s, 1]
            l00 = lm_sqrt[i, s, 0, 0]
            l10 = lm_sqrt[i, s, 1, 0]
            l11 = lm_sqrt[i, s, 1, 1]
            a0, a1 = kn.observe(xs[0], xs[1], xs[2], mx, my)
            zs[0, 0] = a0
            zs[0, 1] = a1
            for j in range(3):
                c0 = gamma * lp[0, j]
                c1 = gamma * lp[1, j]
                c2 = gamma * lp[2, j]
                a0, a1 = kn.observe(xs[0] + c0, xs[1] + c1, xs[2] + c2, mx, my)
                zs[1 + j, 0] = a0
                zs[1 + j, 1] = a1
                a0, a1 = kn.observe(xs[0] - c0, xs[1] - c1, xs[2] - c2, mx, my)
                zs[1 + n + j, 0] = a0
                zs[1 + n + j, 1] = a1
            # landmark directions: columns of the lower factor [[l00, 0], [l10, l11]]
            g0 = gamma * l00
            g1 = gamma * l10
            g2 = gamma * l11
            a0, a1 = kn.observe(xs[0], xs[1], xs[2], mx + g0, my + g1)
            zs[4, 0] = a0
            zs[4, 1] = a1
            a0, a1 = kn.observe(xs[0], xs[1], xs[2], mx - g0, my - g1)
            zs[4 + n, 0] = a0
            zs[4 + n, 1] = a1
            a0, a1 = kn.observe(xs[0], xs[1], xs[2], mx, my + g2)
            zs[5, 0] = a0
            zs[5, 1] = a1
            a0, a1 = kn.observe(xs[0], xs[1], xs[2], mx, my - g2)
            zs[5 + n, 0] = a0
            zs[5 + n, 1] = a1
            zh0, zh1, c00, c01, c11 = _moments2(zs, ns, wm, wc, True, dz)
            s00 = c00 + r00
            s01 = c01 + r01
            s11 = c11 + r11
            # cross covariance pose/measurement: only the pose sigma points deviate in x
            for a in range(3):
                pxz[a, 0] = 0.0
                pxz[a, 1] = 0.0
            for j in range(3):
                w = wc[1 + j]
                wn = wc[1 + n + j]
                for a in range(3):
                    c = gamma * lp[a, j]
                    pxz[a, 0] += w * c * dz[1 + j, 0] - wn * c * dz[1 + n + j, 0]
                    pxz[a, 1] += w * c * dz[1 + j, 1] - wn * c * dz[1 + n + j, 1]
            det = s00 * s11 - s01 * s01
            i00 = s11 / det
            i01 = -s01 / det
            i11 = s00 / det
            v0 = z[q, 0] - zh0
            v1 = kn.wrap(z[q, 1] - zh1)
            for a in range(3):
                k0 = pxz[a, 0] * i00 + pxz[a, 1] * i01
                k1 = pxz[a, 0] * i01 + pxz[a, 1] * i11
                xs[a] += k0 * v0 + k1 * v1
                # P -= K P_xz^T  (= K S K^T)
                for b in range(3):
                    p[a, b] -= k0 * pxz[b, 0] + k1 * pxz[b, 1]
            xs[2] = kn.wrap(xs[2])
            for a in range(3):
                for b in range(a + 1, 3):
                    t = 0.5 * (p[a, b] + p[b, a])
                    p[a, b] = t
                    p[b, a] = t
            sl00, sl10, sl11 = kn.chol2(s00, s01, s11)
            ll += kn.gauss_loglik2(sl00, sl10, sl11, v0, v1)
            nis[i, q] = v0 * (i00 * v0 + i01 * v1) + v1 * (i01 * v0 + i11 * v1)
        kn.chol3(p, lp)
        e0 = normals[i, 0]
        e1 = normals[i, 1]
        e2 = normals[i, 2]
        poses[i, 0] = xs[0] + lp[0, 0] * e0
        poses[i, 1] = xs[1] + lp[1, 0] * e0 + lp[1, 1] * e1
        poses[i, 2] = kn.wrap(xs[2] + lp[2, 0] * e0 + lp[2, 1] * e1 + lp[2, 2] * e2)
        for a in range(3):
            for b in range(3):
                pcov[i, a, b] = 0.0
        log_w[i] += ll


@njit(cache=True, nogil=True)
def ut_landmark_update(
    poses: np.ndarray,
    lm_mean: np.ndarray,
    lm_sqrt: np.ndarray,
    lm_count: np.ndarray,
    slots: np.ndarray,
    z: np.ndarray,
    sq_r: np.ndarray,
    gamma: float,
    wm: np.ndarray,
    wc: np.ndarray,
) -> None:
    """Unscented Kalman update of the observed known landmarks given the sampled poses, in place.

    Kim et al. sec. III-C: the landmark is augmented with the measurement noise, ``[m; 0]``
    with ``blkdiag(P_m, R)`` (n = 4), ``z_s = h(x_s, m_s) + v_s``; ``K = P_mz S^-1``,
    ``m += K wrap(z - z_hat)``, ``P_m -= K S K^T``, stored as its lower Cholesky factor.
    Overwrites ``lm_mean``, ``lm_sqrt`` and increments ``lm_count`` at ``(i, slots[i, q] >= 0)``.
    """
    m = poses.shape[0]
    nq = slots.shape[1]
    n = 4
    ns = 2 * n + 1
    zs = np.empty((ns, 2))
    dz = np.empty((ns, 2))
    q00 = gamma * sq_r[0, 0]
    q10 = gamma * sq_r[1, 0]
    q11 = gamma * sq_r[1, 1]
    for i in range(m):
        x = poses[i, 0]
        y = poses[i, 1]
        th = poses[i, 2]
        for q in range(nq):
            s = slots[i, q]
            if s < 0:
                continue
            mx = lm_mean[i, s, 0]
            my = lm_mean[i, s, 1]
            l00 = lm_sqrt[i, s, 0, 0]
            l10 = lm_sqrt[i, s, 1, 0]
            l11 = lm_sqrt[i, s, 1, 1]
            g0 = gamma * l00
            g1 = gamma * l10
            g2 = gamma * l11
            a0, a1 = kn.observe(x, y, th, mx, my)
            zs[0, 0] = a0
            zs[0, 1] = a1
            a0, a1 = kn.observe(x, y, th, mx + g0, my + g1)
            zs[1, 0] = a0
            zs[1, 1] = a1
            a0, a1 = kn.observe(x, y, th, mx - g0, my - g1)
            zs[1 + n, 0] = a0
            zs[1 + n, 1] = a1
            a0, a1 = kn.observe(x, y, th, mx, my + g2)
            zs[2, 0] = a0
            zs[2, 1] = a1
            a0, a1 = kn.observe(x, y, th, mx, my - g2)
            zs[2 + n, 0] = a0
            zs[2 + n, 1] = a1
            # measurement-noise directions (columns of the lower factor of R)
            zs[3, 0] = zs[0, 0] + q00
            zs[3, 1] = zs[0, 1] + q10
            zs[3 + n, 0] = zs[0, 0] - q00
            zs[3 + n, 1] = zs[0, 1] - q10
            zs[4, 0] = zs[0, 0]
            zs[4, 1] = zs[0, 1] + q11
            zs[4 + n, 0] = zs[0, 0]
            zs[4 + n, 1] = zs[0, 1] - q11
            zh0, zh1, s00, s01, s11 = _moments2(zs, ns, wm, wc, True, dz)
            # cross covariance landmark/measurement (landmark sigma points 1, 2 and 1+n, 2+n)
            w = wc[1]
            p00 = w * (g0 * dz[1, 0] - g0 * dz[1 + n, 0])
            p01 = w * (g0 * dz[1, 1] - g0 * dz[1 + n, 1])
            p10 = w * (g1 * dz[1, 0] - g1 * dz[1 + n, 0] + g2 * dz[2, 0] - g2 * dz[2 + n, 0])
            p11 = w * (g1 * dz[1, 1] - g1 * dz[1 + n, 1] + g2 * dz[2, 1] - g2 * dz[2 + n, 1])
            det = s00 * s11 - s01 * s01
            i00 = s11 / det
            i01 = -s01 / det
            i11 = s00 / det
            k00 = p00 * i00 + p01 * i01
            k01 = p00 * i01 + p01 * i11
            k10 = p10 * i00 + p11 * i01
            k11 = p10 * i01 + p11 * i11
            v0 = z[q, 0] - zh0
            v1 = kn.wrap(z[q, 1] - zh1)
            lm_mean[i, s, 0] = mx + k00 * v0 + k01 * v1
            lm_mean[i, s, 1] = my + k10 * v0 + k11 * v1
            # P_m - K P_mz^T
            c00 = l00 * l00 - (k00 * p00 + k01 * p01)
            c01 = l00 * l10 - (k00 * p10 + k01 * p11)
            c10 = l10 * l00 - (k10 * p00 + k11 * p01)
            c11 = l10 * l10 + l11 * l11 - (k10 * p10 + k11 * p11)
            n00, n10, n11 = kn.chol2(c00, 0.5 * (c01 + c10), c11)
            lm_sqrt[i, s, 0, 0] = n00
            lm_sqrt[i, s, 0, 1] = 0.0
            lm_sqrt[i, s, 1, 0] = n10
            lm_sqrt[i, s, 1, 1] = n11
            lm_count[i, s] += 1


@njit(cache=True, nogil=True)
def ut_new_landmarks(
    poses: np.ndarray,
    rows: np.ndarray,
    z: np.ndarray,
    sq_r: np.ndarray,
    gamma: float,
    wm: np.ndarray,
    wc: np.ndarray,
    out_mean: np.ndarray,
    out_sqrt: np.ndarray,
) -> None:
    """New landmarks by the UT of the inverse observation model (Kim et al. sec. III-C).

    For each ``p``: sigma points of ``z[p]`` with ``R = sq_r sq_r^T`` (n = 2) through
    ``m = x + r (cos(th + b), sin(th + b))`` at the pose of particle ``rows[p]``; writes the
    mean into ``out_mean[p]`` and the lower Cholesky factor of the covariance into ``out_sqrt[p]``.
    """
    n = 2
    ns = 2 * n + 1
    ms = np.empty((ns, 2))
    dm = np.empty((ns, 2))
    q00 = gamma * sq_r[0, 0]
    q10 = gamma * sq_r[1, 0]
    q11 = gamma * sq_r[1, 1]
    for p in range(rows.shape[0]):
        i = rows[p]
        x = poses[i, 0]
        y = poses[i, 1]
        th = poses[i, 2]
        r = z[p, 0]
        b = z[p, 1]
        a0, a1 = kn.observe_inverse(x, y, th, r, b)
        ms[0, 0] = a0
        ms[0, 1] = a1
        a0, a1 = kn.observe_inverse(x, y, th, r + q00, b + q10)
        ms[1, 0] = a0
        ms[1, 1] = a1
        a0, a1 = kn.observe_inverse(x, y, th, r - q00, b - q10)
        ms[1 + n, 0] = a0
        ms[1 + n, 1] = a1
        a0, a1 = kn.observe_inverse(x, y, th, r, b + q11)
        ms[2, 0] = a0
        ms[2, 1] = a1
        a0, a1 = kn.observe_inverse(x, y, th, r, b - q11)
        ms[2 + n, 0] = a0
        ms[2 + n, 1] = a1
        m0, m1, c00, c01, c11 = _moments2(ms, ns, wm, wc, False, dm)
        out_mean[p, 0] = m0
        out_mean[p, 1] = m1
        l00, l10, l11 = kn.chol2(c00, c01, c11)
        out_sqrt[p, 0, 0] = l00
        out_sqrt[p, 0, 1] = 0.0
        out_sqrt[p, 1, 0] = l10
        out_sqrt[p, 1, 1] = l11
