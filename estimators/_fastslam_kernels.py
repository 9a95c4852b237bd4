"""Compiled per-particle kernels of FastSLAM 1.0 and 2.0 (numba, ``cache=True``).

Each kernel loops over the particles of a :class:`estimators.particles.ParticleSet`'s arrays and
updates them in place; random numbers are drawn by the caller from the injected Generator and
passed in as standard normals. The math is that of Tim Bailey's FastSLAM simulator
(``fastslam1_sim.m`` / ``fastslam2_sim.m`` and their ``predict``, ``compute_jacobians``,
``compute_weight``, ``sample_proposal``, ``likelihood_given_xv``, ``feature_update``,
``KF_cholesky_update`` and ``add_feature``; see ``docs/simulator.md``), written in
square-root (array) form:

- landmark update: ``S = H_m P_m H_m^T + R = C C^T`` from the factor ``L`` (``A = H_m L``), whose
  Gaussian gives the FastSLAM 1.0 weight; gain by triangular solves with ``C``; the updated factor is
  the Cholesky factor of the Joseph form written as a sum of squares (same mean and covariance as
  ``KF_cholesky_update``; closed-form 2x2 arithmetic);
- FastSLAM 2.0 proposal, per known landmark, re-linearised at the running mean: triangularise
  ``[[S_R, H_m L_m, H_v S_P], [0, 0, S_P]]`` (5x7) into ``[[S_T, 0], [K', S_P+]]`` with
  ``S_T S_T^T = H_v P H_v^T + H_m P_m H_m^T + R``; this is Bailey's
  ``P = (H_v^T S^-1 H_v + P^-1)^-1``, ``x += P H_v^T S^-1 v`` in covariance-free form.

The plain-numpy reference path of ``estimators.fastslam1`` / ``fastslam2`` implements the same
steps in Bailey's covariance form; ``tests/test_fastslam*.py`` checks both agree. The time updates
(``motion_jacobians``, ``fs1_predict``, ``fs2_predict``) are in ``estimators._fastslam_predict``,
re-exported here.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

from . import kernels as kn
from ._fastslam_predict import fs1_predict, fs2_predict, motion_jacobians

__all__ = [
    "motion_jacobians",
    "fs1_predict",
    "fs2_predict",
    "landmark_update_epoch",
    "new_landmarks",
    "fs2_proposal",
    "fs2_sample_prior",
]

LOG_2PI = math.log(2.0 * math.pi)


@njit(cache=True, nogil=True)
def _landmark_update(
    px: float,
    py: float,
    pth: float,
    mean: np.ndarray,
    lsq: np.ndarray,
    z0: float,
    z1: float,
    sr: float,
    sb: float,
    hv: np.ndarray,
    hm: np.ndarray,
) -> tuple[float, float]:
    """Square-root EKF update of one landmark (``mean`` (2,), ``lsq`` (2, 2) lower, in place).

    Returns ``(log N(v; 0, S), v^T S^-1 v)`` with ``S = H_m P_m H_m^T + R`` evaluated before the update
    (Bailey ``compute_weight.m`` / ``likelihood_given_xv.m``, then ``KF_cholesky_update.m``). Closed
    form for 2x2: ``A = H_m L``, ``S = A A^T + R = C C^T``, gain ``K = L A^T C^-T C^-1`` (triangular
    solves), and the updated factor is the Cholesky factor of the Joseph form
    ``(I - K H_m) L L^T (I - K H_m)^T + K R K^T`` (a sum of squares, positive semi-definite by
    construction), the same as ``estimators.ekf.landmark_update_sqrt``.
    """
    zr, zb = kn.observe_jacobians(px, py, pth, mean[0], mean[1], hv, hm)
    v0 = z0 - zr
    v1 = kn.wrap(z1 - zb)
    l00 = lsq[0, 0]
    l10 = lsq[1, 0]
    l11 = lsq[1, 1]
    h00 = hm[0, 0]
    h01 = hm[0, 1]
    h10 = hm[1, 0]
    h11 = hm[1, 1]
    a00 = h00 * l00 + h01 * l10
    a01 = h01 * l11
    a10 = h10 * l00 + h11 * l10
    a11 = h11 * l11
    c00, c10, c11 = kn.chol2(a00 * a00 + a01 * a01 + sr * sr, a00 * a10 + a01 * a11, a10 * a10 + a11 * a11 + sb * sb)
    # B = P H^T = L A^T; Kbar = B C^-T (rows solved forward), K = Kbar C^-1.
    b00 = l00 * a00
    b01 = l00 * a10
    b10 = l10 * a00 + l11 * a01
    b11 = l10 * a10 + l11 * a11
    kb00, kb01 = kn.solve_lower2(c00, c10, c11, b00, b01)
    kb10, kb11 = kn.solve_lower2(c00, c10, c11, b10, b11)
    e0, e1 = kn.solve_lower2(c00, c10, c11, v0, v1)
    ll = -0.5 * (e0 * e0 + e1 * e1) - math.log(c00 * c11) - LOG_2PI
    mean[0] += kb00 * e0 + kb01 * e1
    mean[1] += kb10 * e0 + kb11 * e1
    # K = Kbar C^-1: solve K C = Kbar, i.e. C^T K^T = Kbar^T (back substitution per row of K).
    k01 = kb01 / c11
    k00 = (kb00 - c10 * k01) / c00
    k11 = kb11 / c11
    k10 = (kb10 - c10 * k11) / c00
    # D = (I - K H) L, E = K diag(sr, sb)
    i00 = 1.0 - (k00 * h00 + k01 * h10)
    i01 = -(k00 * h01 + k01 * h11)
    i10 = -(k10 * h00 + k11 * h10)
    i11 = 1.0 - (k10 * h01 + k11 * h11)
    d00 = i00 * l00 + i01 * l10
    d01 = i01 * l11
    d10 = i10 * l00 + i11 * l10
    d11 = i11 * l11
    e00 = k00 * sr
    e01 = k01 * sb
    e10 = k10 * sr
    e11 = k11 * sb
    n00, n10, n11 = kn.chol2(
        d00 * d00 + d01 * d01 + e00 * e00 + e01 * e01,
        d00 * d10 + d01 * d11 + e00 * e10 + e01 * e11,
        d10 * d10 + d11 * d11 + e10 * e10 + e11 * e11,
    )
    lsq[0, 0] = n00
    lsq[0, 1] = 0.0
    lsq[1, 0] = n10
    lsq[1, 1] = n11
    return ll, e0 * e0 + e1 * e1


@njit(cache=True, nogil=True)
def landmark_update_epoch(
    poses: np.ndarray,
    log_weights: np.ndarray,
    lm_mean: np.ndarray,
    lm_sqrt: np.ndarray,
    lm_count: np.ndarray,
    lm_misses: np.ndarray,
    slots: np.ndarray,
    z: np.ndarray,
    sr: float,
    sb: float,
    nis: np.ndarray,
) -> None:
    """Weight each particle by ``prod N(z - zhat; 0, H_m P_m H_m^T + R)`` and EKF-update its known landmarks.

    Bailey ``fastslam1_sim.m`` (``compute_weight`` then ``feature_update``); also the post-sampling
    landmark step of FastSLAM 2.0 (whose weight the caller takes from ``fs2_proposal`` instead: pass a
    scratch ``log_weights``). ``slots`` (M, k): landmark slot per observation, < 0 = not a known
    landmark (skipped). ``nis`` (M, k) receives ``v^T S^-1 v`` (NaN where skipped).
    """
    hv = np.empty((2, 3))
    hm = np.empty((2, 2))
    k = z.shape[0]
    for i in range(poses.shape[0]):
        acc = 0.0
        for j in range(k):
            s = slots[i, j]
            if s < 0:
                nis[i, j] = np.nan
                continue
            ll, d2 = _landmark_update(
                poses[i, 0], poses[i, 1], poses[i, 2], lm_mean[i, s], lm_sqrt[i, s], z[j, 0], z[j, 1], sr, sb, hv, hm
            )
            acc += ll
            nis[i, j] = d2
            lm_count[i, s] += 1
            lm_misses[i, s] = 0
        log_weights[i] += acc


@njit(cache=True, nogil=True)
def new_landmarks(
    poses: np.ndarray, rows: np.ndarray, cols: np.ndarray, z: np.ndarray, sr: float, sb: float
) -> tuple[np.ndarray, np.ndarray]:
    """New landmarks ``m = g^-1(x_i, z_j)``, ``P = G_z R G_z^T`` as lower factors (Bailey ``add_feature.m``).

    ``rows[p]`` is the particle and ``cols[p]`` the observation of new landmark ``p``.
    """
    n = rows.shape[0]
    means = np.empty((n, 2))
    sq = np.zeros((n, 2, 2))
    for p in range(n):
        i = rows[p]
        j = cols[p]
        r = z[j, 0]
        a = poses[i, 2] + z[j, 1]
        c = math.cos(a)
        s = math.sin(a)
        means[p, 0] = poses[i, 0] + r * c
        means[p, 1] = poses[i, 1] + r * s
        # G_z diag(sr, sb) = [[c sr, -r s sb], [s sr, r c sb]]; its Gram matrix, then Cholesky.
        g00 = c * sr
        g01 = -r * s * sb
        g10 = s * sr
        g11 = r * c * sb
        l00, l10, l11 = kn.chol2(g00 * g00 + g01 * g01, g00 * g10 + g01 * g11, g10 * g10 + g11 * g11)
        sq[p, 0, 0] = l00
        sq[p, 1, 0] = l10
        sq[p, 1, 1] = l11
    return means, sq


@njit(cache=True, nogil=True)
def _chol3_logdet(p: np.ndarray, out: np.ndarray) -> float:
    """Lower Cholesky factor of 3x3 SPD ``p`` into ``out``; returns ``sum log diag`` (-inf if singular)."""
    kn.chol3(p, out)
    d = out[0, 0] * out[1, 1] * out[2, 2]
    if d <= 0.0:
        return -np.inf
    return math.log(out[0, 0]) + math.log(out[1, 1]) + math.log(out[2, 2])


@njit(cache=True, nogil=True)
def _quad3(l: np.ndarray, d0: float, d1: float, d2: float) -> float:
    """``d^T (L L^T)^-1 d`` by forward substitution."""
    y0 = d0 / l[0, 0]
    y1 = (d1 - l[1, 0] * y0) / l[1, 1]
    y2 = (d2 - l[2, 0] * y0 - l[2, 1] * y1) / l[2, 2]
    return y0 * y0 + y1 * y1 + y2 * y2


@njit(cache=True, nogil=True)
def fs2_proposal(
    poses: np.ndarray,
    cov: np.ndarray,
    log_weights: np.ndarray,
    lm_mean: np.ndarray,
    lm_sqrt: np.ndarray,
    slots: np.ndarray,
    z: np.ndarray,
    sr: float,
    sb: float,
    jitter: float,
    noise: np.ndarray,
    has_known: np.ndarray,
) -> None:
    """FastSLAM 2.0 proposal, sample and weight, per particle (Bailey ``sample_proposal.m``).

    For each particle with at least one known landmark (``slots[i, j] >= 0``): starting at the
    predicted pose ``x0`` with covariance ``P0 = cov[i] + jitter I``, refine the proposal one landmark
    at a time, re-linearising at the running mean ``x``; sample ``x_s = x + S_P noise[i]``; add
    ``log p(z | x_s) + log N(x_s; x0, P0) - log N(x_s; x, P)`` to the log weight, with
    ``p(z | x_s) = prod N(z - h(x_s, m); 0, H_m P_m H_m^T + R)`` (``likelihood_given_xv.m``);
    set the pose to ``x_s`` and the covariance to zero. Particles without a known landmark are left
    untouched (``has_known[i] = False``). ``jitter`` keeps ``P0`` positive definite when the accumulated
    covariance is singular (Bailey resets it to ``eps I``, we reset to 0 and add ``jitter I`` here).
    """
    m = poses.shape[0]
    k = z.shape[0]
    pre = np.empty((5, 7))
    hv = np.empty((2, 3))
    hm = np.empty((2, 2))
    p0 = np.empty((3, 3))
    l0 = np.empty((3, 3))
    sp = np.empty((3, 3))
    for i in range(m):
        any_known = False
        for j in range(k):
            if slots[i, j] >= 0:
                any_known = True
                break
        has_known[i] = any_known
        if not any_known:
            continue
        for a in range(3):
            for b in range(3):
                p0[a, b] = cov[i, a, b]
            p0[a, a] += jitter
        logdet0 = _chol3_logdet(p0, l0)
        for a in range(3):
            for b in range(3):
                sp[a, b] = l0[a, b]
        x0 = poses[i, 0]
        y0 = poses[i, 1]
        t0 = poses[i, 2]
        x = x0
        y = y0
        t = t0
        for j in range(k):
            s = slots[i, j]
            if s < 0:
                continue
            zr, zb = kn.observe_jacobians(x, y, t, lm_mean[i, s, 0], lm_mean[i, s, 1], hv, hm)
            v0 = z[j, 0] - zr
            v1 = kn.wrap(z[j, 1] - zb)
            ls = lm_sqrt[i, s]
            pre[:, :] = 0.0
            pre[0, 0] = sr
            pre[1, 1] = sb
            for a in range(2):
                pre[a, 2] = hm[a, 0] * ls[0, 0] + hm[a, 1] * ls[1, 0]
                pre[a, 3] = hm[a, 1] * ls[1, 1]
                for b in range(3):
                    acc = 0.0
                    for c in range(b, 3):
                        acc += hv[a, c] * sp[c, b]
                    pre[a, 4 + b] = acc
            for a in range(3):
                for b in range(a + 1):
                    pre[2 + a, 4 + b] = sp[a, b]
            kn.tria_inplace(pre, 5)
            e0, e1 = kn.solve_lower2(pre[0, 0], pre[1, 0], pre[1, 1], v0, v1)
            x += pre[2, 0] * e0 + pre[2, 1] * e1
            y += pre[3, 0] * e0 + pre[3, 1] * e1
            t += pre[4, 0] * e0 + pre[4, 1] * e1
            for a in range(3):
                for b in range(3):
                    sp[a, b] = pre[2 + a, 2 + b] if b <= a else 0.0
        # Sample x_s = x + S_P n.
        n0 = noise[i, 0]
        n1 = noise[i, 1]
        n2 = noise[i, 2]
        xs = x + sp[0, 0] * n0
        ys = y + sp[1, 0] * n0 + sp[1, 1] * n1
        ts = t + sp[2, 0] * n0 + sp[2, 1] * n1 + sp[2, 2] * n2
        d = sp[0, 0] * sp[1, 1] * sp[2, 2]
        if d > 0.0:
            logprop = -0.5 * (n0 * n0 + n1 * n1 + n2 * n2) - (
                math.log(sp[0, 0]) + math.log(sp[1, 1]) + math.log(sp[2, 2])
            )
        else:
            logprop = np.inf
        logprior = -0.5 * _quad3(l0, xs - x0, ys - y0, kn.wrap(ts - t0)) - logdet0
        # Likelihood at the sample, before the landmark update (likelihood_given_xv.m).
        ll = 0.0
        for j in range(k):
            s = slots[i, j]
            if s < 0:
                continue
            zr, zb = kn.observe_jacobians(xs, ys, ts, lm_mean[i, s, 0], lm_mean[i, s, 1], hv, hm)
            v0 = z[j, 0] - zr
            v1 = kn.wrap(z[j, 1] - zb)
            ls = lm_sqrt[i, s]
            a00 = hm[0, 0] * ls[0, 0] + hm[0, 1] * ls[1, 0]
            a01 = hm[0, 1] * ls[1, 1]
            a10 = hm[1, 0] * ls[0, 0] + hm[1, 1] * ls[1, 0]
            a11 = hm[1, 1] * ls[1, 1]
            c00, c10, c11 = kn.chol2(
                a00 * a00 + a01 * a01 + sr * sr, a00 * a10 + a01 * a11, a10 * a10 + a11 * a11 + sb * sb
            )
            ll += kn.gauss_loglik2(c00, c10, c11, v0, v1)
        # The (2 pi)^(-3/2) factors of prior and proposal cancel.
        log_weights[i] += ll + logprior - logprop
        poses[i, 0] = xs
        poses[i, 1] = ys
        poses[i, 2] = kn.wrap(ts)
        for a in range(3):
            for b in range(3):
                cov[i, a, b] = 0.0


@njit(cache=True, nogil=True)
def fs2_sample_prior(poses: np.ndarray, cov: np.ndarray, rows: np.ndarray, jitter: float, noise: np.ndarray) -> None:
    """Sample the pose of particles ``rows`` from their predicted ``N(x, P + jitter I)`` and zero ``P``.

    ``noise`` (len(rows), 3) standard normals, row ``r`` for particle ``rows[r]``.

    Bailey ``fastslam2_sim.m``: when an epoch sees only new landmarks, ``xv = multivariate_gauss(xv, Pv)``
    before ``add_feature``; the weight is unchanged.
    """
    p = np.empty((3, 3))
    l = np.empty((3, 3))
    for r in range(rows.shape[0]):
        i = rows[r]
        for a in range(3):
            for b in range(3):
                p[a, b] = cov[i, a, b]
            p[a, a] += jitter
        kn.chol3(p, l)
        n0 = noise[r, 0]
        n1 = noise[r, 1]
        n2 = noise[r, 2]
        poses[i, 0] += l[0, 0] * n0
        poses[i, 1] += l[1, 0] * n0 + l[1, 1] * n1
        poses[i, 2] = kn.wrap(poses[i, 2] + l[2, 0] * n0 + l[2, 1] * n1 + l[2, 2] * n2)
        for a in range(3):
            for b in range(3):
                cov[i, a, b] = 0.0
