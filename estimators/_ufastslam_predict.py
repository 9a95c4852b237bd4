"""Compiled UFastSLAM time update (Kim, Sakthivel & Chung, IEEE T-RO 24(4), 2008), split out of
``estimators._ufastslam_kernels`` (which re-exports :func:`ut_predict`): the unscented transform of
each particle's pose through the motion model, in place (Kim et al. sec. III-A; sigma points eqs.
9-11; weights and wrapped-deviation means as described there). The numpy reference is
``estimators.ufastslam`` (``*_numpy``); ``tests/test_ufastslam.py`` checks that both agree.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

from . import kernels as kn

__all__ = ["ut_predict"]


@njit(cache=True, nogil=True)
def _moments3(ys: np.ndarray, ns: int, wm: np.ndarray, wc: np.ndarray, mean: np.ndarray, cov: np.ndarray, dev: np.ndarray) -> None:
    """Mean (heading wrapped) and covariance of ``ns`` pose images ``ys (ns, 3)``; deviations into ``dev``."""
    for s in range(ns):
        dev[s, 0] = ys[s, 0] - ys[0, 0]
        dev[s, 1] = ys[s, 1] - ys[0, 1]
        dev[s, 2] = kn.wrap(ys[s, 2] - ys[0, 2])
    d0 = 0.0
    d1 = 0.0
    d2 = 0.0
    for s in range(ns):
        d0 += wm[s] * dev[s, 0]
        d1 += wm[s] * dev[s, 1]
        d2 += wm[s] * dev[s, 2]
    mean[0] = ys[0, 0] + d0
    mean[1] = ys[0, 1] + d1
    mean[2] = kn.wrap(ys[0, 2] + d2)
    for a in range(3):
        for b in range(3):
            cov[a, b] = 0.0
    for s in range(ns):
        e0 = dev[s, 0] - d0
        e1 = dev[s, 1] - d1
        e2 = dev[s, 2] - d2
        dev[s, 0] = e0
        dev[s, 1] = e1
        dev[s, 2] = e2
        w = wc[s]
        cov[0, 0] += w * e0 * e0
        cov[0, 1] += w * e0 * e1
        cov[0, 2] += w * e0 * e2
        cov[1, 1] += w * e1 * e1
        cov[1, 2] += w * e1 * e2
        cov[2, 2] += w * e2 * e2
    cov[1, 0] = cov[0, 1]
    cov[2, 0] = cov[0, 2]
    cov[2, 1] = cov[1, 2]


@njit(cache=True, nogil=True)
def ut_predict(
    poses: np.ndarray,
    pcov: np.ndarray,
    code: int,
    prm: np.ndarray,
    u: np.ndarray,
    dt: float,
    sq_q: np.ndarray,
    gamma: float,
    wm: np.ndarray,
    wc: np.ndarray,
) -> None:
    """Unscented time update of every particle's pose Gaussian, in place (Kim et al. sec. III-A).

    The pose is augmented with the control noise, ``[x; 0]`` with ``blkdiag(P, Q)``, ``Q = sq_q sq_q^T``
    (n = 3 + k sigma-point dimensions), and the ``2n + 1`` sigma points go through the motion
    model with the perturbed control ``u + w``. ``poses (M, 3)`` and ``pcov (M, 3, 3)`` are
    overwritten with the predicted mean (heading wrapped) and covariance. The bicycle model
    (``code == 0``) takes a specialised path with the shared sines/cosines of the control
    hoisted out of the particle loop (same result to rounding).
    """
    if code == 0 and u.shape[0] == 2:
        _ut_predict_bicycle(poses, pcov, prm[0], u, dt, sq_q, gamma, wm, wc)
        return
    m = poses.shape[0]
    k = u.shape[0]
    n = 3 + k
    ns = 2 * n + 1
    ys = np.empty((ns, 3))
    dev = np.empty((ns, 3))
    lp = np.zeros((3, 3))
    mean = np.empty(3)
    cov = np.empty((3, 3))
    # control sigma offsets, shared by every particle
    up = np.zeros((k, 3))
    un = np.zeros((k, 3))
    for j in range(k):
        for r in range(k):
            up[j, r] = u[r] + gamma * sq_q[r, j]
            un[j, r] = u[r] - gamma * sq_q[r, j]
    u0 = u[0]
    u1 = u[1] if k > 1 else 0.0
    u2 = u[2] if k > 2 else 0.0
    for i in range(m):
        x = poses[i, 0]
        y = poses[i, 1]
        th = poses[i, 2]
        kn.chol3(pcov[i], lp)
        a0, a1, a2 = kn.motion(code, prm, x, y, th, u0, u1, u2, dt)
        ys[0, 0] = a0
        ys[0, 1] = a1
        ys[0, 2] = a2
        for j in range(3):
            c0 = gamma * lp[0, j]
            c1 = gamma * lp[1, j]
            c2 = gamma * lp[2, j]
            if c0 == 0.0 and c1 == 0.0 and c2 == 0.0:  # singular direction (e.g. P = 0 after sampling)
                for r in range(3):
                    ys[1 + j, r] = ys[0, r]
                    ys[1 + n + j, r] = ys[0, r]
                continue
            a0, a1, a2 = kn.motion(code, prm, x + c0, y + c1, th + c2, u0, u1, u2, dt)
            ys[1 + j, 0] = a0
            ys[1 + j, 1] = a1
            ys[1 + j, 2] = a2
            a0, a1, a2 = kn.motion(code, prm, x - c0, y - c1, th - c2, u0, u1, u2, dt)
            ys[1 + n + j, 0] = a0
            ys[1 + n + j, 1] = a1
            ys[1 + n + j, 2] = a2
        for j in range(k):
            a0, a1, a2 = kn.motion(code, prm, x, y, th, up[j, 0], up[j, 1], up[j, 2], dt)
            ys[4 + j, 0] = a0
            ys[4 + j, 1] = a1
            ys[4 + j, 2] = a2
            a0, a1, a2 = kn.motion(code, prm, x, y, th, un[j, 0], un[j, 1], un[j, 2], dt)
            ys[4 + n + j, 0] = a0
            ys[4 + n + j, 1] = a1
            ys[4 + n + j, 2] = a2
        _moments3(ys, ns, wm, wc, mean, cov, dev)
        poses[i, 0] = mean[0]
        poses[i, 1] = mean[1]
        poses[i, 2] = mean[2]
        for a in range(3):
            for b in range(3):
                pcov[i, a, b] = cov[a, b]


@njit(cache=True, nogil=True)
def _ut_predict_bicycle(
    poses: np.ndarray,
    pcov: np.ndarray,
    wb: float,
    u: np.ndarray,
    dt: float,
    sq_q: np.ndarray,
    gamma: float,
    wm: np.ndarray,
    wc: np.ndarray,
) -> None:
    """``ut_predict`` for Bailey's bicycle, ``x += V dt cos(G + th)``, ``th += V dt sin(G) / WB``.

    The 5 control variants of the sigma points (centre, ``u +- gamma sq_q[:, j]``) are shared by
    all particles: their ``V dt``, ``cos G``, ``sin G`` and heading increments are computed once;
    per particle ``cos/sin(G + th)`` come from the angle-addition formulas with ``cos/sin th``
    and ``cos/sin`` of the 3 heading offsets of the pose sigma points (8 trigonometric calls per
    particle instead of 33).
    """
    m = poses.shape[0]
    n = 5
    ns = 2 * n + 1
    ys = np.empty((ns, 3))
    dev = np.empty((ns, 3))
    lp = np.zeros((3, 3))
    mean = np.empty(3)
    cov = np.empty((3, 3))
    # control variants: 0 = centre, 1 + j = u + gamma sq_q[:, j], 3 + j = u - gamma sq_q[:, j]
    vdt = np.empty(5)
    cg = np.empty(5)
    sg = np.empty(5)
    dth = np.empty(5)
    for c in range(5):
        v = u[0]
        g = u[1]
        if c >= 1:
            j = (c - 1) % 2
            sgn = 1.0 if c <= 2 else -1.0
            v = u[0] + sgn * gamma * sq_q[0, j]
            g = u[1] + sgn * gamma * sq_q[1, j]
        vdt[c] = v * dt
        cg[c] = math.cos(g)
        sg[c] = math.sin(g)
        dth[c] = v * dt * sg[c] / wb
    for i in range(m):
        x = poses[i, 0]
        y = poses[i, 1]
        th = poses[i, 2]
        kn.chol3(pcov[i], lp)
        ct = math.cos(th)
        st = math.sin(th)
        # centre and control sigma points (pose at the centre)
        for c in range(5):
            ca = cg[c] * ct - sg[c] * st  # cos(G + th)
            sa = sg[c] * ct + cg[c] * st  # sin(G + th)
            if c == 0:
                s = 0
            elif c <= 2:
                s = 3 + c  # 4, 5
            else:
                s = n + c + 1  # 9, 10  (= 4 + n + j)
            ys[s, 0] = x + vdt[c] * ca
            ys[s, 1] = y + vdt[c] * sa
            ys[s, 2] = th + dth[c]
        # pose sigma points with the centre control
        ca0 = cg[0] * ct - sg[0] * st
        sa0 = sg[0] * ct + cg[0] * st
        for j in range(3):
            c0 = gamma * lp[0, j]
            c1 = gamma * lp[1, j]
            c2 = gamma * lp[2, j]
            if c0 == 0.0 and c1 == 0.0 and c2 == 0.0:
                for r in range(3):
                    ys[1 + j, r] = ys[0, r]
                    ys[1 + n + j, r] = ys[0, r]
                continue
            cc = math.cos(c2)
            sc = math.sin(c2)
            # cos/sin(G + th + c2) and (G + th - c2)
            cp = ca0 * cc - sa0 * sc
            sp = sa0 * cc + ca0 * sc
            cm = ca0 * cc + sa0 * sc
            sm = sa0 * cc - ca0 * sc
            ys[1 + j, 0] = x + c0 + vdt[0] * cp
            ys[1 + j, 1] = y + c1 + vdt[0] * sp
            ys[1 + j, 2] = th + c2 + dth[0]
            ys[1 + n + j, 0] = x - c0 + vdt[0] * cm
            ys[1 + n + j, 1] = y - c1 + vdt[0] * sm
            ys[1 + n + j, 2] = th - c2 + dth[0]
        _moments3(ys, ns, wm, wc, mean, cov, dev)
        poses[i, 0] = mean[0]
        poses[i, 1] = mean[1]
        poses[i, 2] = mean[2]
        for a in range(3):
            for b in range(3):
                pcov[i, a, b] = cov[a, b]
