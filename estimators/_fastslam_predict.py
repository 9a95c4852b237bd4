"""Compiled time updates of FastSLAM 1.0 and 2.0 (numba, ``cache=True``), split out of
``estimators._fastslam_kernels`` (which re-exports them): the motion Jacobians of every motion model,
FastSLAM 1.0's sampled motion (Bailey's ``predict`` with ``SWITCH_PREDICT_NOISE``) and FastSLAM 2.0's
EKF prediction of each particle's pose and covariance (``fastslam2_sim.m``'s ``predict``;
docs/simulator.md). Random numbers come pre-drawn from the injected Generator as standard normals.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

from . import kernels as kn

__all__ = ["motion_jacobians", "fs1_predict", "fs2_predict"]


@njit(cache=True, nogil=True)
def motion_jacobians(
    code: int, prm: np.ndarray, th: float, u0: float, u1: float, dt: float, fx: np.ndarray, fu: np.ndarray
) -> None:
    """Jacobians of motion model ``code`` w.r.t. pose ``fx`` (3, 3) and control ``fu`` (3, k) (see ``ekf.motion_jacobians``)."""
    fx[0, 0] = 1.0
    fx[0, 1] = 0.0
    fx[1, 0] = 0.0
    fx[1, 1] = 1.0
    fx[2, 0] = 0.0
    fx[2, 1] = 0.0
    fx[2, 2] = 1.0
    fu[:, :] = 0.0
    if code == 0:  # bicycle, Bailey predict.m (Gv, Gu)
        a = u1 + th
        ca = math.cos(a)
        sa = math.sin(a)
        vdt = u0 * dt
        fx[0, 2] = -vdt * sa
        fx[1, 2] = vdt * ca
        fu[0, 0] = dt * ca
        fu[0, 1] = -vdt * sa
        fu[1, 0] = dt * sa
        fu[1, 1] = vdt * ca
        fu[2, 0] = dt * math.sin(u1) / prm[0]
        fu[2, 1] = vdt * math.cos(u1) / prm[0]
    elif code == 1:  # unicycle, midpoint rule
        mid = th + 0.5 * u1 * dt
        cm = math.cos(mid)
        sm = math.sin(mid)
        vdt = u0 * dt
        fx[0, 2] = -vdt * sm
        fx[1, 2] = vdt * cm
        fu[0, 0] = dt * cm
        fu[0, 1] = -0.5 * vdt * dt * sm
        fu[1, 0] = dt * sm
        fu[1, 1] = 0.5 * vdt * dt * cm
        fu[2, 1] = dt
    elif code == 3:  # acfr (see ekf.motion_jacobians): laser point of the ACFR vehicle
        big_l = prm[0]
        big_h = prm[1]
        a1 = prm[2] + big_l
        b = prm[3]
        t = math.tan(u1)
        sec2 = 1.0 + t * t
        den = 1.0 - t * big_h / big_l
        vc = u0 / den
        w = vc * t / big_l
        dvc0 = 1.0 / den
        dvc1 = u0 * sec2 * big_h / (big_l * den * den)
        dw0 = dvc0 * t / big_l
        dw1 = (dvc1 * t + vc * sec2) / big_l
        bx = (vc - w * b) * dt
        by = w * a1 * dt
        ct = math.cos(th)
        st = math.sin(th)
        fx[0, 2] = -bx * st - by * ct
        fx[1, 2] = bx * ct - by * st
        dbx = (dvc0 - b * dw0) * dt
        dby = a1 * dw0 * dt
        fu[0, 0] = dbx * ct - dby * st
        fu[1, 0] = dbx * st + dby * ct
        fu[2, 0] = dw0 * dt
        dbx = (dvc1 - b * dw1) * dt
        dby = a1 * dw1 * dt
        fu[0, 1] = dbx * ct - dby * st
        fu[1, 1] = dbx * st + dby * ct
        fu[2, 1] = dw1 * dt
    else:  # odometry increments (u0, u1) = (dx, dy)
        ct = math.cos(th)
        st = math.sin(th)
        fx[0, 2] = -u0 * st - u1 * ct
        fx[1, 2] = u0 * ct - u1 * st
        fu[0, 0] = ct
        fu[0, 1] = -st
        fu[1, 0] = st
        fu[1, 1] = ct
        fu[2, 2] = 1.0


@njit(cache=True, nogil=True)
def fs1_predict(
    poses: np.ndarray, u: np.ndarray, sig: np.ndarray, noise: np.ndarray, code: int, prm: np.ndarray, dt: float
) -> None:
    """FastSLAM 1.0 prediction: each particle moves with its own sampled control ``u + sig * noise[i]``.

    Bailey fastslam1 ``predict.m`` with ``SWITCH_PREDICT_NOISE = 1``; ``noise`` (M, k) standard normals.
    """
    k = u.shape[0]
    for i in range(poses.shape[0]):
        u0 = u[0] + sig[0] * noise[i, 0]
        u1 = u[1] + sig[1] * noise[i, 1]
        u2 = u[2] + sig[2] * noise[i, 2] if k > 2 else 0.0
        x, y, th = kn.motion(code, prm, poses[i, 0], poses[i, 1], poses[i, 2], u0, u1, u2, dt)
        poses[i, 0] = x
        poses[i, 1] = y
        poses[i, 2] = kn.wrap(th)


@njit(cache=True, nogil=True)
def fs2_predict(
    poses: np.ndarray,
    cov: np.ndarray,
    u: np.ndarray,
    q: np.ndarray,
    noise: np.ndarray,
    use_noise: bool,
    code: int,
    prm: np.ndarray,
    dt: float,
) -> None:
    """FastSLAM 2.0 prediction: ``P = F_x P F_x^T + F_u Q F_u^T`` (Jacobians at the shared control), then move.

    Bailey fastslam2 ``predict.m``: the covariance uses the control ``u``; the state moves with ``u``
    (``SWITCH_PREDICT_NOISE = 0``, the default) or, if ``use_noise``, with ``u + sqrt(diag q) * noise[i]``.
    ``q`` (k, k) is the (diagonal) control covariance. Every model here has
    ``F_x = [[1, 0, a], [0, 1, b], [0, 0, 1]]``, so the update is written out in closed form; for the
    bicycle the sines and cosines of the shared control are hoisted out of the particle loop.
    """
    m = poses.shape[0]
    k = u.shape[0]
    fx = np.empty((3, 3))
    fu = np.zeros((3, k))
    qd = np.empty(k)
    for c in range(k):
        qd[c] = q[c, c]
    u2 = u[2] if k > 2 else 0.0
    bicycle_fast = code == 0 and not use_noise
    vdt = u[0] * dt
    if code == 0:
        sg = math.sin(u[1])
        cg = math.cos(u[1])
        dth = vdt * sg / prm[0]
        f20 = dt * sg / prm[0]
        f21 = vdt * cg / prm[0]
    else:
        dth = f20 = f21 = 0.0
    for i in range(m):
        th0 = poses[i, 2]
        if bicycle_fast:
            ca = math.cos(u[1] + th0)
            sa = math.sin(u[1] + th0)
            a = -vdt * sa
            b = vdt * ca
            fu[0, 0] = dt * ca
            fu[0, 1] = a
            fu[1, 0] = dt * sa
            fu[1, 1] = b
            fu[2, 0] = f20
            fu[2, 1] = f21
        else:
            motion_jacobians(code, prm, th0, u[0], u[1], dt, fx, fu)
            a = fx[0, 2]
            b = fx[1, 2]
        p00 = cov[i, 0, 0]
        p01 = cov[i, 0, 1]
        p02 = cov[i, 0, 2]
        p11 = cov[i, 1, 1]
        p12 = cov[i, 1, 2]
        p22 = cov[i, 2, 2]
        n00 = p00 + 2.0 * a * p02 + a * a * p22
        n01 = p01 + a * p12 + b * p02 + a * b * p22
        n02 = p02 + a * p22
        n11 = p11 + 2.0 * b * p12 + b * b * p22
        n12 = p12 + b * p22
        n22 = p22
        for c in range(k):
            w = qd[c]
            g0 = fu[0, c]
            g1 = fu[1, c]
            g2 = fu[2, c]
            n00 += w * g0 * g0
            n01 += w * g0 * g1
            n02 += w * g0 * g2
            n11 += w * g1 * g1
            n12 += w * g1 * g2
            n22 += w * g2 * g2
        cov[i, 0, 0] = n00
        cov[i, 0, 1] = n01
        cov[i, 1, 0] = n01
        cov[i, 0, 2] = n02
        cov[i, 2, 0] = n02
        cov[i, 1, 1] = n11
        cov[i, 1, 2] = n12
        cov[i, 2, 1] = n12
        cov[i, 2, 2] = n22
        if bicycle_fast:
            poses[i, 0] += vdt * ca
            poses[i, 1] += vdt * sa
            poses[i, 2] = kn.wrap(th0 + dth)
            continue
        if use_noise:
            u0 = u[0] + math.sqrt(qd[0]) * noise[i, 0]
            u1 = u[1] + math.sqrt(qd[1]) * noise[i, 1]
            v2 = u2 + math.sqrt(qd[2]) * noise[i, 2] if k > 2 else 0.0
        else:
            u0 = u[0]
            u1 = u[1]
            v2 = u2
        x, y, th = kn.motion(code, prm, poses[i, 0], poses[i, 1], th0, u0, u1, v2, dt)
        poses[i, 0] = x
        poses[i, 1] = y
        poses[i, 2] = kn.wrap(th)
